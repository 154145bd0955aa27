"""``slicerd virtual-printer`` and ``slicerd print``: both ends of the serial link.

``slicerd virtual-printer [--firmware NAME | --replay SERIAL.LOG] [--baud N] [--log FILE]
[--transcript FILE] [fault options]``
opens a pty, prints ``PTY /dev/pts/N`` as the first line of stdout and answers like
the firmware NAME (Marlin 2 by default; ``daemon.link.dialects``)
until it is stopped (SIGINT/SIGTERM) or a ``--disconnect-after-lines`` fault
pulls the cable.

``slicerd print FILE.gcode --port PATH [--baud N] [--mode ping-pong|window]
[--json]`` streams a file; ``--port virtual`` starts an in-process virtual
printer. Exit status 0 when the job is done, 1 when it failed, was cancelled
(Ctrl-C) or interrupted. While it prints, stdout shows the progress: a live
bar when it is a terminal, else a line every 10 %; the ETA comes from the
G-code's own time estimate (:mod:`daemon.progress`). ``--json`` prints only
the result.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from dataclasses import replace

from daemon.cli import config_from_args
from daemon.link.dialects import DIALECTS
from daemon.link.host import DONE, PrintHost, Progress
from daemon.link.virtual_printer import PrinterOptions, VirtualPrinter
from daemon.progress import (EtaTracker, StepReporter, progress_bar, progress_line,
                             read_time_marks)
from gcode.errors import InputError

PROGRESS_STEP_PERCENT = 10.0


def register(subparsers, common) -> None:
    vp = subparsers.add_parser(
        "virtual-printer", parents=[common],
        help="run a virtual Marlin printer on a pseudo-terminal",
        description="Open a pty and answer on it like a Marlin printer. The first line of "
                    "stdout is 'PTY <device path>'.")
    d = PrinterOptions()
    vp.add_argument("--firmware", default=d.firmware, choices=sorted(DIALECTS),
                    help="the firmware to imitate: its banner, M115, error words, resends, "
                         "temperature reports (default: %(default)s)")
    vp.add_argument("--baud", type=int, default=0, help="pace bytes like a UART at N baud "
                                                        "(default 0: as fast as the pty)")
    vp.add_argument("--log", metavar="FILE", help="write every executed command here")
    vp.add_argument("--bufsize", type=int, default=d.bufsize, help="command queue (BUFSIZE)")
    vp.add_argument("--rx-buffer-size", type=int, default=d.rx_buffer_size,
                    help="UART RX buffer bytes (RX_BUFFER_SIZE); more is lost")
    vp.add_argument("--time-scale", type=float, default=d.time_scale,
                    help="real seconds per simulated second for moves, waits and heating "
                         "(0 = instant)")
    vp.add_argument("--advanced-ok", action="store_true", help="answer ok N<n> P<n> B<n>")
    vp.add_argument("--no-reset-on-open", action="store_true",
                    help="do not reboot when a host opens the port (no DTR reset)")
    vp.add_argument("--seed", type=int, default=0, help="seed of every random fault")
    vp.add_argument("--corrupt-rate", type=float, default=0.0,
                    help="fraction of received lines with one byte damaged")
    vp.add_argument("--drop-ok-rate", type=float, default=0.0, help="fraction of oks lost")
    vp.add_argument("--spurious-resend-rate", type=float, default=0.0,
                    help="fraction of accepted lines answered with a Resend for themselves")
    for name, what in (("reset", "reboot (prints 'start')"),
                       ("halt", "halt with 'Error:Printer halted. kill() called!'"),
                       ("disconnect", "close the pty")):
        vp.add_argument(f"--{name}-after-lines", type=int, default=0, metavar="N",
                        help=f"{what} after N executed numbered lines")
    vp.add_argument("--thermal-runaway-after-s", type=float, default=0.0, metavar="S",
                    help="thermal runaway S seconds after a heater is first switched on")
    vp.add_argument("--replay", metavar="SERIAL.LOG",
                    help="answer like the printer of a recorded session (OctoPrint's "
                         "serial.log or a slicerd link log): its banner, M115, temperature "
                         "report, busy, error, resend and halt words; what it never showed "
                         "gets the recognised firmware's default (docs/testing.md)")
    vp.add_argument("--replay-timing", action="store_true",
                    help="with --replay: also its boot line gaps and reply delays")
    vp.add_argument("--transcript", metavar="FILE",
                    help="write every line exchanged here (slicerd's link log; "
                         "--replay reads it)")
    vp.set_defaults(func=run_virtual_printer)

    pr = subparsers.add_parser(
        "print", parents=[common], help="stream a G-code file to a Marlin printer",
        description="Stream a G-code file over a serial port with line numbers, checksums, "
                    "resends and flow control.")
    pr.add_argument("gcode", metavar="FILE.gcode")
    pr.add_argument("--port", help="device path, or 'virtual' (default: serial.port)")
    pr.add_argument("--baud", type=int, help="default: serial.baud (0 leaves a pty alone)")
    pr.add_argument("--mode", choices=("ping-pong", "window"), help="default: serial.mode")
    pr.add_argument("--json", action="store_true", help="print one JSON object")
    pr.set_defaults(func=run_print)


def _options_from_args(args) -> PrinterOptions:
    options = PrinterOptions(
        firmware=args.firmware, baud=args.baud, bufsize=args.bufsize, rx_buffer_size=args.rx_buffer_size,
        time_scale=args.time_scale, advanced_ok=args.advanced_ok,
        reset_on_open=not args.no_reset_on_open, seed=args.seed,
        corrupt_rate=args.corrupt_rate, drop_ok_rate=args.drop_ok_rate,
        spurious_resend_rate=args.spurious_resend_rate,
        reset_after_lines=args.reset_after_lines, halt_after_lines=args.halt_after_lines,
        disconnect_after_lines=args.disconnect_after_lines,
        thermal_runaway_after_s=args.thermal_runaway_after_s, replay=args.replay or "",
        replay_timing=args.replay_timing)
    if args.replay_timing and not args.replay:
        raise InputError("virtual-printer: --replay-timing needs --replay SERIAL.LOG")
    try:
        options.check()
    except ValueError as exc:
        raise InputError(f"virtual-printer: {exc}") from None
    return options


def run_virtual_printer(args) -> int:
    options = _options_from_args(args)
    printer = VirtualPrinter(options, log_path=args.log, transcript_path=args.transcript)
    done = threading.Event()

    def on_signal(signum, frame):
        done.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        path = printer.start()
        print(f"PTY {path}", flush=True)
        watcher = threading.Thread(target=lambda: (printer.wait_closed(), done.set()),
                                   daemon=True)
        watcher.start()
        done.wait()
    finally:
        printer.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


class ProgressShow:
    """The terminal side of a print's progress: on a terminal one live bar
    (rewritten in place), elsewhere a line per ``step_percent``."""

    def __init__(self, gcode_path: str, out, live: bool, time_scale: float = 1.0,
                 step_percent: float = PROGRESS_STEP_PERCENT):
        self.tracker = EtaTracker(read_time_marks(gcode_path), time_scale)
        self.steps = StepReporter(step_percent)
        self.out = out
        self.live = live
        self._width = 0

    def __call__(self, p: Progress) -> None:
        e = self.tracker.update(p.lines_done, p.elapsed_s, p.lines_total)
        if self.live:
            temps = " ".join(f"{k}:{t.actual_c:.0f}/{(t.target_c or 0):.0f}"
                             for k, t in sorted(p.temperatures.items()))
            state = "" if p.state == "printing" else f"  {p.state}"
            text = f"{progress_bar(e)}  {temps}{state}".rstrip()
            pad = max(self._width - len(text), 0)
            self._width = len(text)
            print(f"\r{text}{' ' * pad}", end="", file=self.out, flush=True)
        elif p.state in ("printing", "paused") and self.steps.due(e.percent):
            print(f"printing: {progress_line(e)}", file=self.out, flush=True)

    def end(self) -> None:
        if self.live and self._width:
            print(file=self.out, flush=True)


def run_print(args) -> int:
    config = config_from_args(args)
    settings = config.serial
    if args.baud is not None:
        if args.baud < 0:
            raise InputError(f"--baud {args.baud}: expected 0 or more")
        settings = replace(settings, baud=args.baud)
    if args.mode:
        settings = replace(settings, mode=args.mode)
    port = args.port or settings.port
    printer = None
    options = PrinterOptions(time_scale=0.0)
    if port == "virtual":
        printer = VirtualPrinter(options)
        port = printer.start()
    host = PrintHost(port, settings)
    previous = signal.signal(signal.SIGINT, lambda signum, frame: host.cancel())
    show = None if args.json else ProgressShow(
        args.gcode, sys.stdout, live=sys.stdout.isatty(),
        time_scale=options.time_scale if printer is not None else 1.0)
    try:
        result = host.stream(args.gcode, show)
    finally:
        signal.signal(signal.SIGINT, previous)
        host.close()
        if printer is not None:
            printer.stop()
    if show is not None:
        show.end()
    if args.json:
        record = {"result": result.state, "message": result.message, "lines": result.lines,
                  "lines_total": result.lines_total, "bytes": result.bytes,
                  "seconds": round(result.seconds, 4), "lines_per_s": round(result.lines_per_s, 1),
                  "link_utilization": (None if result.link_utilization is None
                                       else round(result.link_utilization, 4)),
                  "baud": result.baud, "mode": result.mode, "resends": result.resends,
                  "timeouts": result.timeouts, "probes": result.probes,
                  "printer_errors": result.printer_errors}
        print(json.dumps(record))
    else:
        util = "" if result.link_utilization is None else \
            f", link {100 * result.link_utilization:.1f} % of {result.baud} baud"
        print(f"{result.state}: {result.message}; {result.lines}/{result.lines_total} lines, "
              f"{result.bytes} bytes, {result.seconds:.2f} s, {result.lines_per_s:.0f} lines/s"
              f"{util}, {result.resends} resends, {result.timeouts} timeouts")
    return 0 if result.state == DONE else 1
