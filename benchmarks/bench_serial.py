"""Serial link figures: link utilization at 115200 baud, ping-pong vs window, and
the host's CPU time per line.

    python benchmarks/bench_serial.py [--lines N] [--baud 115200] [--gcode FILE] [--busy N]
        [--advanced-ok]

The printer is ``slicerd virtual-printer --baud B --time-scale 0`` in its own
process: bytes are paced as a UART at B baud 8N1 both ways and moves take no
time, so the wire is the only bottleneck and the figure measures the host.
The G-code is a dense spiral of short G1 segments (0.25 mm, like a slicer's
curved perimeters) unless ``--gcode`` names a slicer output.

Figures printed:
- link utilization = bytes written x 10 bits / (baud x seconds) per mode; the
  anchor is the wire time of the same bytes (utilization is their ratio);
- host CPU time per line (``time.process_time`` of the streaming process) per
  mode, against the anchor: a naive pyserial ping-pong loop
  (``write(line)``, ``readline()`` until ``ok``) streaming the same lines to
  the same printer, and the ratio.
"""

from __future__ import annotations

import argparse
import math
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


def spiral(path: Path, n_lines: int) -> None:
    commands = ["G28", "G90", "M83", "G1 Z0.2 F3000"]
    radius, angle = 5.0, 0.0
    while len(commands) < n_lines:
        angle += 0.25 / radius
        radius += 0.0005
        commands.append(f"G1 X{100 + radius * math.cos(angle):.3f} "
                        f"Y{100 + radius * math.sin(angle):.3f} E0.01234 F1800")
    path.write_text("\n".join(commands) + "\n")


PRINTER_ARGS: list[str] = []      # extra virtual-printer options (--advanced-ok)


class Printer:
    def __init__(self, baud: int):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daemon.cli", "virtual-printer", "--baud", str(baud),
             "--time-scale", "0", *PRINTER_ARGS], cwd=REPO, stdout=subprocess.PIPE, text=True)
        self.port = self.proc.stdout.readline().split(" ", 1)[1].strip()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(10)


def run_host(gcode: Path, baud: int, mode: str) -> tuple[object, float]:
    with Printer(baud) as printer:
        host = PrintHost(printer.port, replace(SerialSettings(), baud=baud, mode=mode))
        host.connect()
        cpu = time.process_time()
        result = host.stream(gcode)
        cpu = time.process_time() - cpu
        host.close()
    assert result.state == "done", result.message
    return result, cpu


def run_naive(commands: list[str], baud: int) -> tuple[float, float, int]:
    """The anchor: the obvious pyserial loop (no resend handling at all)."""
    with Printer(baud) as printer:
        ser = serial.Serial(printer.port, baud, timeout=5)
        deadline = time.monotonic() + 5
        ser.write(b"M110 N0\n")
        while time.monotonic() < deadline and not ser.readline().startswith(b"ok"):
            pass
        sent = 0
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
        ser.close()
    return cpu, wall, sent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lines", type=int, default=2000)
    parser.add_argument("--baud", type=int, default=115200)
    parser.add_argument("--gcode", type=Path, help="stream this file instead of a spiral")
    parser.add_argument("--advanced-ok", action="store_true",
                        help="the printer answers ok N<n> P<n> B<n> (ADVANCED_OK)")
    parser.add_argument("--busy", type=int, default=0, metavar="N",
                        help="start N CPU-bound processes for the run (a loaded machine)")
    args = parser.parse_args()
    if args.advanced_ok:
        PRINTER_ARGS.append("--advanced-ok")
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(args.busy)]
    if hogs:
        print(f"load: {len(hogs)} CPU-bound processes started by this benchmark "
              f"(pids {', '.join(str(h.pid) for h in hogs)})")
    print(f"load average at start: {Path('/proc/loadavg').read_text().strip()}")
    try:
        return run(args)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
        print(f"load average at end: {Path('/proc/loadavg').read_text().strip()}")


def run(args) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        gcode = args.gcode or Path(tmp) / "spiral.gcode"
        if args.gcode is None:
            spiral(gcode, args.lines)
        commands = load_job(gcode)
        source = str(args.gcode) if args.gcode else "dense spiral, 0.25 mm G1 segments"
        print(f"G-code: {source}: {len(commands)} lines; printer: virtual Marlin at "
              f"{args.baud} baud, BUFSIZE 4, RX 128 B, moves instant")
        results = {}
        for mode in ("ping-pong", "window"):
            result, cpu = run_host(gcode, args.baud, mode)
            results[mode] = (result, cpu)
            wire_s = result.bytes * 10 / args.baud
            print(f"{mode:9s}: {result.lines} lines, {result.bytes} B in {result.seconds:.2f} s; "
                  f"wire time of those bytes (anchor) {wire_s:.2f} s; link utilization "
                  f"{100 * result.link_utilization:.1f} %; {result.lines_per_s:.0f} lines/s; "
                  f"host CPU {1e6 * cpu / result.lines:.0f} us/line")
        naive_cpu, naive_wall, naive_bytes = run_naive(commands, args.baud)
        naive_util = naive_bytes * 10 / args.baud / naive_wall
        print(f"anchor   : naive pyserial readline ping-pong: {naive_wall:.2f} s, link "
              f"{100 * naive_util:.1f} %, host CPU {1e6 * naive_cpu / len(commands):.0f} us/line")
        for mode, (result, cpu) in results.items():
            per_line = cpu / result.lines
            print(f"ratio    : {mode} host CPU per line / naive = "
                  f"{per_line / (naive_cpu / len(commands)):.2f}; "
                  f"link utilization / naive = {result.link_utilization / naive_util:.2f}")
        window = results["window"][0].link_utilization
        print(f"window-mode link utilization {100 * window:.1f} % (target >= 95 %): "
              f"{'met' if window >= 0.95 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
