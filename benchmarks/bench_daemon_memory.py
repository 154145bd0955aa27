"""The daemon's memory does not grow with the jobs it prints (issue 14, item 2).

``slicerd run`` as a process with the built-in virtual printer (time scale 0:
printing is instant, so the run measures the daemon's side of printing: the
host streaming every line, the printer's record of it, the outcome) takes N
bunny-sized pre-sliced ``.gcode`` files one after the other (888,000 lines
each, the size of the bunny sliced with the default profile). After each
outcome folder appears the daemon's resident set (``VmRSS`` of its own
process, not the job children) is read. The figure: RSS after the first job,
after the last, and the difference; the target is a difference within 30 MB.

    python benchmarks/bench_daemon_memory.py [--jobs 10] [--lines 888000]
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_MB = 30.0


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def body(lines: int) -> str:
    """A layered print of ``lines`` commands: per layer a Z move and
    extruding moves around a square (a bunny-sized job's line count)."""
    out = ["M104 S210", "M140 S60", "M190 S60", "M109 S210", "G28", "G90", "M83"]
    per_layer = 400
    layer = 0
    while len(out) < lines - 3:
        layer += 1
        out.append(f";LAYER:{layer}")
        out.append(f"G1 Z{0.2 * layer:.2f} F600")
        for i in range(min(per_layer, lines - 3 - len(out))):
            x = 50 + (i % 100) * 0.5
            y = 50 + (i // 100) * 10 + (layer % 7) * 0.1
            out.append(f"G1 X{x:.2f} Y{y:.2f} E0.0213 F1800")
    out += ["M104 S0", "M140 S0", "M84"]
    return "\n".join(out) + "\n"


def wait_for(predicate, timeout_s: float, what: str, proc: subprocess.Popen):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the daemon exited ({proc.returncode}) while waiting for {what}")
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise RuntimeError(f"timed out waiting for {what}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=10)
    parser.add_argument("--lines", type=int, default=888_000)
    args = parser.parse_args()
    # a SIGTERM (a run stopped early) still stops the daemon and removes the folder
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(1))
    root = Path(tempfile.mkdtemp(prefix="slicerd-bench-mem-"))
    try:
        (root / "slicerd.yaml").write_text(
            "daemon:\n  stable_time_s: 0.5\n  poll_interval_s: 0.5\n"
            "printers:\n  - name: vp\n    port: virtual\n    virtual_time_scale: 0\n")
        text = body(args.lines)
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        env.pop("JOURNAL_STREAM", None)
        log = open(root / "daemon.log", "wb")
        proc = subprocess.Popen([sys.executable, "-m", "daemon.cli", "run", "--config",
                                 str(root / "slicerd.yaml")], cwd=root, stdout=log,
                                stderr=subprocess.STDOUT, env=env)
        try:
            inbox = root / "inbox"
            wait_for(lambda: (root / "work" / "control.sock").exists(), 120, "the daemon",
                     proc)
            rss = []
            started = time.perf_counter()
            for k in range(1, args.jobs + 1):
                tmp = inbox / f".job{k:02d}.gcode"
                # a distinct first line: each file's content differs (no duplicate refusal)
                tmp.write_text(f"; bench job {k}\n" + text)
                os.rename(tmp, inbox / f"job{k:02d}.gcode")
                done = root / "done" / f"job{k:02d}" / f"job{k:02d}.json"
                failed = root / "failed" / f"job{k:02d}"
                wait_for(lambda: done.exists() or failed.exists(), 1800, f"job {k}", proc)
                if failed.exists():
                    raise RuntimeError(f"job {k} failed: "
                                       f"{(failed / f'job{k:02d}.error.txt').read_text()}")
                time.sleep(1.0)     # let the outcome's last steps settle
                rss.append(rss_mb(proc.pid))
                print(f"after job {k:2d}: daemon RSS {rss[-1]:7.1f} MB", flush=True)
            elapsed = time.perf_counter() - started
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
            log.close()
        growth = rss[-1] - rss[0]
        load = os.getloadavg()
        print(f"{args.jobs} jobs of {args.lines} lines on the instant virtual printer in "
              f"{elapsed:.0f} s")
        print(f"daemon RSS after job 1: {rss[0]:.1f} MB, after job {args.jobs}: "
              f"{rss[-1]:.1f} MB, growth {growth:+.1f} MB (target: within {TARGET_MB:g} MB)"
              f"  load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
        print(f"after every job: lowest {min(rss):.1f} MB, highest {max(rss):.1f} MB; "
              f"highest after job 2 on minus job 1: {max(rss[1:] or rss) - rss[0]:+.1f} MB")
        return 0 if abs(growth) <= TARGET_MB else 1
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
