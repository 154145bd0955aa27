"""Serial link figures: link utilization of a paced virtual printer, window mode against
ping-pong and a naive loop, and the host's CPU time per line, at 115200 and 250000 baud,
on a quiet machine and beside two CPU-bound processes.

    python benchmarks/bench_serial.py [--gcode FILE] [--lines N] [--baud B] [--busy N]
        [--advanced-ok]

Without ``--baud``/``--busy`` it runs four configurations: 115200 and 250000 baud, each
alone and with two CPU-bound processes that the benchmark starts itself (and says so).

The printer is ``slicerd virtual-printer --baud B --time-scale 0`` in its own process:
bytes are paced as a UART at B baud 8N1 both ways and moves take no time, so the wire
is the only bottleneck and the figure measures the host. The G-code is the first
``--lines`` commands (3,000) of a sliced job: ``slicerd slice`` of the shared
xyz-cube at 0.1 mm (made by the benchmark, about 30 s), or ``--gcode FILE``.

Figures printed, each with the load average (``os.getloadavg``) before and after it:
- link utilization = bytes written x 10 bits / (baud x seconds) per mode; the anchor
  is the wire time of the same bytes (utilization is their ratio);
- host CPU time per line = ``time.process_time`` of the streaming process over
  ``PrintHost.stream`` (reading the file, numbering, the window, the port) / lines,
  against the anchor: a naive pyserial ping-pong loop (``write(line)``,
  ``readline()`` until ``ok``) streaming the same lines to the same printer, and
  the ratio;
- wake-ups per line = the streaming process's voluntary context switches
  (``getrusage``: each wait that slept) over the same span / lines.
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import serial

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from daemon.link import protocol  # noqa: E402
from daemon.link.host import PrintHost, load_job  # noqa: E402
from daemon.link.settings import SerialSettings  # noqa: E402

MODEL = REPO / "tests" / "models" / "xyz-cube.stl"
PRINTER_ARGS: list[str] = []      # extra virtual-printer options (--advanced-ok)


def load() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def first_commands(full: Path, n_lines: int, out: Path) -> int:
    """Write the first ``n_lines`` commands of G-code file ``full`` to ``out`` (comments
    kept in place; all of it when it has fewer); how many commands were kept."""
    lines, kept = [], 0
    for raw in full.read_text().splitlines():
        lines.append(raw)
        if protocol.clean_command(raw):
            kept += 1
            if kept >= n_lines:
                break
    out.write_text("\n".join(lines) + "\n")
    return kept


def sliced_job(tmp: Path, n_lines: int) -> tuple[Path, str]:
    """The first ``n_lines`` commands of the sliced xyz-cube (comments kept in place)."""
    full = tmp / "xyz-cube.gcode"
    subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(MODEL), "--no-optimize",
                    "--layer-height", "0.1", "-o", str(full)], cwd=REPO, check=True,
                   capture_output=True, timeout=600)
    path = tmp / "first.gcode"
    kept = first_commands(full, n_lines, path)
    return path, f"slicerd slice {MODEL.name} --no-optimize --layer-height 0.1, first {kept} commands"


class Printer:
    """``slicerd virtual-printer --baud B`` in its own process (by default with
    ``--time-scale 0`` and :data:`PRINTER_ARGS`, else with ``args``); ``.port``."""

    def __init__(self, baud: int, *args: str):
        options = args or ("--time-scale", "0", *PRINTER_ARGS)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daemon.cli", "virtual-printer", "--baud", str(baud),
             *options], cwd=REPO, stdout=subprocess.PIPE, text=True)
        self.port = self.proc.stdout.readline().split(" ", 1)[1].strip()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(10)


def wakeups() -> int:
    """This process's voluntary context switches so far: each wait that slept and woke."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw


def run_host(gcode: Path, baud: int, mode: str) -> tuple[object, float, int]:
    with Printer(baud) as printer:
        host = PrintHost(printer.port, replace(SerialSettings(), baud=baud, mode=mode))
        host.connect()
        woke = wakeups()
        cpu = time.process_time()
        result = host.stream(gcode)
        cpu = time.process_time() - cpu
        woke = wakeups() - woke
        host.close()
    assert result.state == "done", result.message
    return result, cpu, woke


def run_naive(commands: list[str], baud: int) -> tuple[float, float, int, int]:
    """The anchor: the obvious pyserial loop (no resend handling at all)."""
    with Printer(baud) as printer:
        ser = serial.Serial(printer.port, baud, timeout=5)
        deadline = time.monotonic() + 5
        ser.write(b"M110 N0\n")
        while time.monotonic() < deadline and not ser.readline().startswith(b"ok"):
            pass
        sent = 0
        woke = wakeups()
        cpu, wall = time.process_time(), time.monotonic()
        for number, command in enumerate(commands, 1):
            data = (protocol.format_line(number, command) + "\n").encode()
            ser.write(data)
            sent += len(data)
            while True:
                line = ser.readline()
                if not line:
                    raise RuntimeError("naive loop: no answer")
                if line.startswith(b"ok"):
                    break
        cpu, wall = time.process_time() - cpu, time.monotonic() - wall
        woke = wakeups() - woke
        ser.close()
    return cpu, wall, sent, woke


def configuration(gcode: Path, commands: list[str], baud: int, busy: int) -> float:
    """One configuration: both modes and the anchor; the window mode's utilization."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
    try:
        extra = (f"{busy} CPU-bound processes started by this benchmark "
                 f"(pids {', '.join(str(h.pid) for h in hogs)})") if hogs else "nothing else started"
        print(f"\n== {baud} baud, {extra}; {load()}")
        results = {}
        for mode in ("window", "ping-pong"):
            before = load()
            result, cpu, woke = run_host(gcode, baud, mode)
            results[mode] = (result, cpu)
            wire_s = result.bytes * 10 / baud
            print(f"{mode:9s}: {result.lines} lines, {result.bytes} B in {result.seconds:.2f} s; "
                  f"wire time of those bytes (anchor) {wire_s:.2f} s; link utilization "
                  f"{100 * result.link_utilization:.1f} %; {result.lines_per_s:.0f} lines/s; "
                  f"host CPU {1e6 * cpu / result.lines:.1f} us/line; "
                  f"{woke / result.lines:.2f} wake-ups/line; {before} -> {load()}")
        before = load()
        naive_cpu, naive_wall, naive_bytes, naive_woke = run_naive(commands, baud)
        naive_util = naive_bytes * 10 / baud / naive_wall
        print(f"anchor   : naive pyserial readline ping-pong: {naive_wall:.2f} s, link "
              f"{100 * naive_util:.1f} %, host CPU {1e6 * naive_cpu / len(commands):.1f} "
              f"us/line; {naive_woke / len(commands):.2f} wake-ups/line; {before} -> {load()}")
        for mode, (result, cpu) in results.items():
            print(f"ratio    : {mode} host CPU per line / naive = "
                  f"{cpu / result.lines / (naive_cpu / len(commands)):.2f}; "
                  f"link utilization / naive = {result.link_utilization / naive_util:.2f}")
        window, cpu = results["window"]
        per_line = 1e6 * cpu / window.lines
        print(f"window   : link utilization {100 * window.link_utilization:.1f} % (target "
              f">= 95 %: {'met' if window.link_utilization >= 0.95 else 'NOT met'}), host CPU "
              f"{per_line:.1f} us/line (target <= 40: {'met' if per_line <= 40 else 'NOT met'})"
              f"; {load()}")
        return window.link_utilization
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lines", type=int, default=3000,
                        help="commands of the sliced job to stream (default 3000)")
    parser.add_argument("--baud", type=int, help="one baud rate (default: 115200 and 250000)")
    parser.add_argument("--gcode", type=Path, help="stream this file instead of the sliced job")
    parser.add_argument("--advanced-ok", action="store_true",
                        help="the printer answers ok N<n> P<n> B<n> (ADVANCED_OK)")
    parser.add_argument("--busy", type=int, metavar="N",
                        help="start N CPU-bound processes for the runs (default: 0, then 2)")
    args = parser.parse_args()
    if args.advanced_ok:
        PRINTER_ARGS.append("--advanced-ok")
    print(f"machine: {os.cpu_count()} cores; {load()}")
    with tempfile.TemporaryDirectory() as tmp:
        if args.gcode:
            gcode, source = args.gcode, str(args.gcode)
        else:
            gcode, source = sliced_job(Path(tmp), args.lines)
        commands = load_job(gcode)
        print(f"G-code: {source}: {len(commands)} commands, "
              f"{sum(len(c) for c in commands) / len(commands):.1f} characters on average; "
              f"printer: virtual Marlin, BUFSIZE 4, RX 128 B, moves instant"
              f"{', ADVANCED_OK' if args.advanced_ok else ''}")
        bauds = [args.baud] if args.baud else [115200, 250000]
        busies = [args.busy] if args.busy is not None else [0, 2]
        for baud in bauds:
            for busy in busies:
                configuration(gcode, commands, baud, busy)
    print(f"\nend: {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
