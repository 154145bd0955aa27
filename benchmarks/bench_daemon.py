"""What isolating each job in its own process costs, and the daemon's throughput.

1. Per-job isolation: the daemon runs every job in a fresh child with its own
   time and memory limits (daemon.worker.Worker: a forkserver that has
   imported numpy/trimesh/the pipeline, one fork per job). Anchor: the obvious
   way, a ``spawn`` child per job that imports the pipeline itself. Both run
   the same small job (checking a .gcode file) N times; the figure is the
   wall time per job and the ratio.

2. Throughput: ``slicerd run`` as a process with the virtual printer
   (time scale 0) takes a drop of M small .gcode files; the figure is files
   per second from the drop to the last outcome folder.

    python benchmarks/bench_daemon.py [--jobs 20] [--files 100]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from daemon.worker import Worker, WorkRequest, check_gcode  # noqa: E402


def _spawn_child(path: str, queue) -> None:
    import gcode.pipeline  # noqa: F401  (what a model job needs)
    queue.put(check_gcode(path, os.path.basename(path)))


def per_job_isolation(n: int, folder: Path) -> tuple[float, float]:
    job = folder / "job.gcode"
    job.write_text("G28\n" + "".join(f"G1 X{i % 200} Y{i // 200} F3000\n" for i in range(200)))
    worker = Worker(timeout_s=60, memory_mb=4096)
    worker.run(WorkRequest(0, "gcode", str(job), job.name, "", None))  # start the forkserver
    t = time.perf_counter()
    for i in range(n):
        out = worker.run(WorkRequest(i + 1, "gcode", str(job), job.name, "", None))
        assert out.status == "ok", out
    forkserver_s = (time.perf_counter() - t) / n

    ctx = multiprocessing.get_context("spawn")
    t = time.perf_counter()
    for _ in range(n):
        queue = ctx.Queue()
        proc = ctx.Process(target=_spawn_child, args=(str(job), queue))
        proc.start()
        assert queue.get(timeout=60)["commands"] == 201
        proc.join()
    spawn_s = (time.perf_counter() - t) / n
    return forkserver_s, spawn_s


def throughput(files: int, folder: Path) -> float:
    (folder / "slicerd.yaml").write_text(
        "daemon:\n  stable_time_s: 0.2\n  poll_interval_s: 0.2\n"
        "printers:\n  - name: vp\n    port: virtual\n    virtual_time_scale: 0\n")
    exe = shutil.which("slicerd") or "slicerd"
    log = open(folder / "daemon.log", "wb")
    proc = subprocess.Popen([exe, "run", "--config", "slicerd.yaml", "--log-level", "warning"],
                            cwd=folder, stdout=log, stderr=subprocess.STDOUT)
    try:
        inbox = folder / "inbox"
        deadline = time.monotonic() + 30
        while not (folder / "work" / "control.sock").exists():
            if time.monotonic() > deadline:
                raise SystemExit("daemon did not start; see " + str(folder / "daemon.log"))
            time.sleep(0.05)
        staging = folder / "staging"
        staging.mkdir()
        for i in range(files):
            (staging / f"f{i:04d}.gcode").write_text(
                f"G28\nG1 X{i % 200} Y{(3 * i) % 200} F3000\nG1 X{(7 * i) % 200} Y5 E1\nM84\n")
        t = time.perf_counter()
        for p in sorted(staging.iterdir()):
            os.rename(p, inbox / p.name)
        done = folder / "done"
        while len(list(done.iterdir())) < files:
            time.sleep(0.05)
        return files / (time.perf_counter() - t)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        log.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=20)
    parser.add_argument("--files", type=int, default=100)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        fork_s, spawn_s = per_job_isolation(args.jobs, Path(tmp))
        print(f"per-job child, forkserver (slicerd): {fork_s * 1000:8.1f} ms/job")
        print(f"per-job child, spawn (anchor):       {spawn_s * 1000:8.1f} ms/job")
        print(f"ratio slicerd / anchor: {fork_s / spawn_s:.3f}")
    with tempfile.TemporaryDirectory() as tmp:
        rate = throughput(args.files, Path(tmp))
        print(f"slicerd run, {args.files} .gcode files dropped at once, virtual printer: "
              f"{rate:.1f} files/s (drop to last outcome)")


if __name__ == "__main__":
    main()
