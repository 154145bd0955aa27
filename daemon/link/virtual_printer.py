"""A virtual printer on a real pseudo-terminal.

It stands in for the board in tests, benchmarks and ``slicerd virtual-printer``:
it opens a pty, and answers on the master side the way Marlin 2.x answers on
its USB serial port, or another firmware: ``PrinterOptions(firmware=NAME)``
picks a dialect from :data:`daemon.link.dialects.DIALECTS` (its boot lines,
M115, line-error words, resend form, ok after a resend, repeated line
numbers, busy line, temperature report, halt line). The Marlin words below
are the default dialect's.

API
---
``VirtualPrinter(options: PrinterOptions = PrinterOptions(), log_path=None,
keep_accepted=True)``
    ``.start() -> str``   opens the pty, starts the firmware, returns the
                          device path for the host (``/dev/pts/N``).
    ``.stop()``           stops the threads and closes the pty (idempotent).
    ``.accepted_log``     list of the commands the firmware executed, in order:
                          ``'N12 G1 X5'`` for numbered lines, ``'- M105'`` for
                          unnumbered ones (kept in memory only with
                          ``keep_accepted``; a long-lived printer passes False
                          and reads the files). ``log_path`` gets the same lines,
                          but those written to a ``record_to`` file.
    ``.record_to(path)``  the commands executed from now on go to ``path`` (a
                          job's record, written as they run, not held in
                          memory) instead of ``log_path``; ``None`` closes it.
    ``.wait_closed(timeout_s)``  True once the printer is gone (disconnect fault
                          or stop()).
    ``.stats``            counters: lines received/accepted/damaged, RX bytes
                          lost to overrun, oks dropped, resets.
    ``.executed``         the same as ``Executed(number, command)`` records;
                          ``.wait_for(command)`` waits for one.
    ``.temperatures``, ``.position``, ``.planner_queue``, ``.fan_pwm``,
    ``.halted``           the firmware's state now.
    ``.transcript()``     the last lines exchanged (slicerd's link log format,
                          :mod:`daemon.link.replay`); ``transcript_path`` gets all.
    ``.disconnect()``, ``.halt(reason)``, ``.reset()``, ``.drop_oks(n)``,
    ``.thermal_runaway()``  faults at run time.
    Usable as a context manager; all methods are safe from any thread. The
    public face (stable import path, pytest plugin) is :mod:`daemon.testing`
    (docs/testing.md).

Model
-----
- Line numbers and checksums are checked as ``GCodeQueue`` does (line number
  first, then checksum): ``Error:Line Number is not Last Line Number+1, Last
  Line: n`` / ``Error:checksum mismatch, Last Line: n`` /
  ``Error:No Checksum with line number, Last Line: n``, then ``Resend: n+1``
  and ``ok``. Errors are answered when a line is read from the RX buffer, oks
  when a command has been executed (so error replies can overtake the oks of
  queued commands, as on the real firmware). A line with ``*`` but no leading
  ``N`` is refused with ``No Line Number with checksum`` (Marlin 1.x words).
- A command queue of ``bufsize`` entries, read from the RX buffer only while
  it has room and only between commands (blocking commands do not read).
- An RX buffer of ``rx_buffer_size`` bytes filled by a receive thread as the
  bytes arrive; it holds one byte less (a ring that keeps a slot free:
  :func:`daemon.link.window.rx_holds`), and a byte arriving while it is full is
  lost, as in the UART ISR.
- An emergency parser in the receive thread for M112 (kill), M108 (break a
  heating wait) and M410 (quick stop). A halt (M112, a fault) turns the heaters
  off and ignores every line until a reset (a reopen of the port when
  ``reset_on_open``), or, for a firmware with a restart command
  (:attr:`daemon.link.dialects.Dialect.restart`: Prusa's and Smoothie's M999,
  Klipper's FIRMWARE_RESTART), answers every line with the halt's words until
  that command comes.
- A planner of ``block_buffer_size`` moves that take their real time
  (distance / feedrate x ``time_scale``; 0 makes them instant). ``time_scale``
  scales all simulated time: moves, dwells, homing, probing and heating.
- Heaters (hotend ``T``, bed ``B``) heat and cool at fixed rates toward their
  targets; M109/M190 print ``T:`` reports each simulated second and
  ``echo:busy: processing`` every ``keepalive_s`` simulated seconds;
  M105, M155 autoreport (interval in real seconds).
- ``baud`` > 0 paces both directions as a UART at that rate (10 bits a byte);
  a receive thread hands bytes over when they would have arrived. With
  ``baud`` 0 the firmware thread reads the pty itself (one thread hop less).
- Opening the port (pyserial flushes its input, which a pty master in packet
  mode sees) reboots the board like a DTR reset when ``reset_on_open``.
- Faults, seeded by ``seed`` and each fired at most once where it is a count:
  ``corrupt_rate`` (fraction of received lines with one byte damaged),
  ``drop_ok_rate``, ``spurious_resend_rate`` (``Resend: n`` for a line that
  was accepted), ``reset_after_lines``, ``halt_after_lines``,
  ``disconnect_after_lines`` (executed numbered lines since start; 0 = never),
  ``thermal_runaway_after_s`` (real seconds after a heater is first switched
  on; 0 = never).
- ``replay``: a recorded session (:mod:`daemon.link.replay`) gives the dialect
  (its words over the recognised firmware's), ``replay_timing`` its pace.

Parts with their own state live beside it, each usable alone: the line
intake's checks (:mod:`daemon.link.line_check`), the heaters
(:mod:`daemon.link.heaters`), the position and the planner
(:mod:`daemon.link.planner`), the faults (:mod:`daemon.link.faults`). This
module owns the pty, the threads and the clock, and answers in Marlin's words
(``_HANDLERS``: one function per G-code).
"""

from __future__ import annotations

import fcntl
import math
import os
import select
import struct
import termios
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

from daemon.link import protocol
from daemon.link.dialects import (CHECKSUM, DEFAULT, LINE_NUMBER, NO_CHECKSUM, NO_LINE_NUMBER,
                                  REPEAT_SKIPPED, Dialect, dialect)
from daemon.link.faults import DISCONNECT, HALT, RESET, Faults
from daemon.link.heaters import Heaters, sim_seconds
from daemon.link.line_check import ERR_NO_LINE_NUMBER, LineChecker
from daemon.link.planner import Planner, Position
from daemon.link.replay import RECV, SEND, link_log_line, recording
from daemon.link.window import rx_holds

_TIOCPKT_FLUSHREAD = 1
# the logs are written through at least this often while commands run (and when idle)
_LOG_FLUSH_S = 0.5
# The line checker's refusal (Marlin's words) -> the check that refused it.
_OUTCOMES = {protocol.ERR_LINE_NUMBER: LINE_NUMBER, protocol.ERR_CHECKSUM: CHECKSUM,
             protocol.ERR_NO_CHECKSUM: NO_CHECKSUM, ERR_NO_LINE_NUMBER: NO_LINE_NUMBER}


@dataclass(frozen=True)
class PrinterOptions:
    firmware: str = DEFAULT             # the dialect (daemon.link.dialects.DIALECTS)
    baud: int = 0                       # 0 = no pacing (a bare pty)
    bufsize: int = 4                    # Marlin BUFSIZE (command queue)
    rx_buffer_size: int = 128           # Marlin RX_BUFFER_SIZE (bytes)
    block_buffer_size: int = 16         # planner moves
    time_scale: float = 1.0             # real seconds per simulated second
    advanced_ok: bool = False           # ok N<n> P<planner free> B<queue free>
    reset_on_open: bool = True          # a host opening the port reboots the board
    seed: int = 0
    corrupt_rate: float = 0.0
    drop_ok_rate: float = 0.0
    spurious_resend_rate: float = 0.0
    reset_after_lines: int = 0
    halt_after_lines: int = 0
    disconnect_after_lines: int = 0
    thermal_runaway_after_s: float = 0.0
    ambient_c: float = 25.0
    hotend_heat_rate_c_s: float = 2.0
    bed_heat_rate_c_s: float = 1.0
    cool_rate_c_s: float = 1.0
    home_time_s: float = 3.0
    probe_time_s: float = 20.0
    keepalive_s: float = 2.0
    default_feedrate_mm_s: float = 50.0
    line_end: str = "\n"                # "\r\n" for a firmware that ends its replies so
    bytewise_replies: bool = False      # each reply byte its own write (a UART's bytes
                                        # as a driver hands them over), 0.5 ms apart at least
    replay: str = ""                    # a recorded session (OctoPrint serial.log or a
                                        # slicerd link log): answer in its words
    replay_timing: bool = False         # ...and at its pace (boot lines, reply delays)
    transcript_lines: int = 200         # the last lines exchanged, kept for a report

    def check(self) -> None:
        dialect(self.firmware)
        for name in ("corrupt_rate", "drop_ok_rate", "spurious_resend_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} = {value}: expected a fraction in [0, 1]")
        if self.bufsize < 1 or self.rx_buffer_size < 8 or self.block_buffer_size < 1:
            raise ValueError("bufsize >= 1, rx_buffer_size >= 8, block_buffer_size >= 1")
        if self.baud < 0 or self.time_scale < 0:
            raise ValueError("baud and time_scale must not be negative")
        if self.line_end not in ("\n", "\r\n"):
            raise ValueError(f"line_end {self.line_end!r}: expected '\\n' or '\\r\\n'")
        if self.transcript_lines < 0:
            raise ValueError("transcript_lines must not be negative")
        if self.replay:
            recording(self.replay)


@dataclass
class PrinterStats:
    lines_received: int = 0
    lines_accepted: int = 0
    lines_damaged: int = 0
    line_errors: int = 0
    rx_bytes_lost: int = 0
    oks_dropped: int = 0
    spurious_resends: int = 0
    resets: int = 0


class Executed(NamedTuple):
    """A command the firmware executed: its line number (None: sent unnumbered)."""

    number: int | None
    command: str

    def __str__(self) -> str:
        return f"N{self.number} {self.command}" if self.number is not None else f"- {self.command}"


class HeaterState(NamedTuple):
    temp_c: float
    target_c: float


def _poke(fd: int) -> None:
    """One byte down a wake-up pipe (nothing when it is closed)."""
    if fd >= 0:
        try:
            os.write(fd, b"x")
        except OSError:
            pass


class _Abort(Exception):
    """Unwinds the command being executed (kill, reboot, stop)."""


class VirtualPrinter:
    def __init__(self, options: PrinterOptions = PrinterOptions(),
                 log_path: str | os.PathLike | None = None, *,
                 keep_accepted: bool = True,
                 transcript_path: str | os.PathLike | None = None) -> None:
        options.check()
        self.options = options
        self.dialect: Dialect = dialect(options.firmware)
        self._advanced_ok = options.advanced_ok
        self._boot_gaps_s: tuple[float, ...] = ()
        self._reply_delays_s: dict[str, float] = {}
        self.recording = None
        if options.replay:
            self.recording = recording(options.replay)
            self.dialect = self.recording.dialect
            self._advanced_ok = options.advanced_ok or self.recording.advanced_ok
            if options.replay_timing:
                self._boot_gaps_s = self.recording.boot_gaps_s
                self._reply_delays_s = dict(self.recording.reply_delays_s)
        self._transcript: deque[tuple[float, str, str]] = deque(maxlen=options.transcript_lines)
        self._transcript_path = transcript_path
        self._transcript_file = None
        self._t0 = time.monotonic()
        self.stats = PrinterStats()
        self.path: str | None = None
        self._log_path = log_path
        self._log_file = None
        self._record_file = None        # record_to(): a job's record, written as it runs
        self._keep_accepted = keep_accepted
        self._flush_due = 0.0
        self._accepted: list[Executed] = []
        self._halt_requested: str | None = None
        self._oks_to_drop = 0
        self._fan_pwm = 0
        self._faults = Faults.from_options(options)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._closed = threading.Event()
        self._master = self._slave = -1
        self._stop_r = self._stop_w = -1
        self._wake_r = self._wake_w = -1
        self._heat_lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        # State shared with the receive thread (under _cond).
        self._rx = bytearray()
        self._reboot_requested = False
        self._kill_requested = False
        self._break_wait = False
        self._quickstop = False
        self._ep_line = bytearray()
        # Firmware state (firmware thread only).
        self._queue: deque[tuple[int | None, str]] = deque()
        self._lines = LineChecker()
        self._halted = False
        self._planner = Planner(options.block_buffer_size)
        self._pos = Position(feedrate_mm_s=options.default_feedrate_mm_s)
        self._heaters = Heaters(options.ambient_c, options.hotend_heat_rate_c_s,
                                options.bed_heat_rate_c_s, options.cool_rate_c_s)
        self._heat_clock = time.monotonic()
        self._autoreport_s = 0.0
        self._autoreport_due = math.inf
        self._runaway_due = math.inf
        self._tx_free_at = 0.0
        self._numbered_done = 0
        self._inline_rx = options.baud == 0

    # ------------------------------------------------------------------ API
    def start(self) -> str:
        if self.path is not None:
            return self.path
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        fcntl.ioctl(self._master, termios.TIOCPKT, struct.pack("i", 1))
        flags = fcntl.fcntl(self._master, fcntl.F_GETFL)
        fcntl.fcntl(self._master, fcntl.F_SETFL, flags | os.O_NONBLOCK)
        self._stop_r, self._stop_w = os.pipe()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self.path = os.ttyname(self._slave)
        self._t0 = time.monotonic()
        if self._log_path is not None:
            self._log_file = open(self._log_path, "w", encoding="ascii", buffering=1 << 16)
        if self._transcript_path is not None:
            self._transcript_file = open(self._transcript_path, "w", encoding="utf-8",
                                         buffering=1 << 16)
        self._threads = [threading.Thread(target=self._firmware_loop, name="vp-fw", daemon=True)]
        if not self._inline_rx:
            self._threads.append(threading.Thread(target=self._rx_loop, name="vp-rx",
                                                  daemon=True))
        for thread in self._threads:
            thread.start()
        return self.path

    def stop(self) -> None:
        self._stop.set()
        _poke(self._stop_w)
        with self._cond:
            self._cond.notify_all()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=5)
        self._close_fds()

    def wait_closed(self, timeout_s: float | None = None) -> bool:
        return self._closed.wait(timeout_s)

    def wait_drained(self, timeout_s: float) -> bool:
        """Wait until every line received has been executed (the queue and the RX
        buffer empty); False if that took longer than ``timeout_s``.

        A host may finish a job before its last lines ran: Marlin answers the
        end's repeated no-op with ``Resend:`` as it arrives, while the lines before
        it still wait in the queue. Whoever reads :attr:`accepted_log` as the
        job's record waits for this first."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._has_line_locked():
                left = deadline - time.monotonic()
                if left <= 0 or self._closed.is_set():
                    return False
                self._cond.wait(min(left, 0.02))
        return True

    @property
    def accepted_log(self) -> list[str]:
        if not self._keep_accepted:
            raise RuntimeError("this virtual printer keeps no accepted log in memory "
                               "(keep_accepted=False): read its log_path or record_to files")
        with self._cond:
            return [str(entry) for entry in self._accepted]

    @property
    def executed(self) -> list[Executed]:
        """The commands executed so far, in order, with their line numbers."""
        self.accepted_log       # the same refusal without keep_accepted
        with self._cond:
            return list(self._accepted)

    def wait_for(self, command: str, timeout_s: float = 10.0, start: int = 0) -> Executed:
        """Wait until the firmware has executed ``command``: a command that is it
        or begins with its words (``"M104"`` matches ``M104 S200``, ``"G1 X5"``
        matches ``G1 X5 F3000``; case does not matter), looking at the executed
        commands from index ``start`` on; the entry. TimeoutError (with the last
        commands) if none comes in ``timeout_s``."""
        self.accepted_log
        want = " ".join(command.upper().split())
        deadline = time.monotonic() + timeout_s
        at = start
        with self._cond:
            while True:
                while at < len(self._accepted):
                    entry = self._accepted[at]
                    text = entry.command.upper()
                    if text == want or text.startswith(want + " "):
                        return entry
                    at += 1
                left = deadline - time.monotonic()
                if left <= 0 or self._closed.is_set():
                    last = ", ".join(str(e) for e in self._accepted[-5:]) or "nothing"
                    raise TimeoutError(f"the virtual printer did not execute {command!r} in "
                                       f"{timeout_s:g} s (last executed: {last})")
                self._cond.wait(min(left, 0.05))

    # state, read from any thread
    @property
    def temperatures(self) -> dict[str, HeaterState]:
        """Hotend ``T`` and bed ``B``: temperature and target now."""
        self._advance_heaters()
        return {name: HeaterState(h.temp_c, h.target_c)
                for name, h in self._heaters.by_name.items()}

    @property
    def position(self) -> dict[str, float]:
        """X, Y, Z, E of the last move taken (the planner's target, as M114 says)."""
        return dict(self._pos.axes)

    @property
    def planner_queue(self) -> int:
        """Moves in the planner's buffer now (taken, not yet finished)."""
        return self._planner.queued(time.monotonic())

    @property
    def fan_pwm(self) -> int:
        """The part fan's duty, 0..255 (M106 S, M107)."""
        return self._fan_pwm

    @property
    def halted(self) -> bool:
        return self._halted

    def transcript(self, last: int | None = None) -> list[str]:
        """The last lines exchanged (up to ``transcript_lines``), oldest first, in
        slicerd's link log format (:func:`daemon.link.replay.link_log_line`):
        ``Send:`` what the host wrote, ``Recv:`` what the printer answered."""
        with self._cond:
            entries = list(self._transcript)
        if last is not None:
            entries = entries[-last:] if last > 0 else []
        return [link_log_line(t, direction, text) for t, direction, text in entries]

    # faults at run time
    def disconnect(self) -> None:
        """Pull the USB cable now: the pty goes away under the host."""
        self._disconnect()

    def halt(self, reason: str | None = None) -> None:
        """Halt as the firmware's kill does: ``Error:<reason>`` first when given,
        then the dialect's halt line; the heaters go off."""
        with self._cond:
            self._halt_requested = reason or ""
        self._wake()

    def reset(self) -> None:
        """Reboot the board now (its banner again, line numbers from 0)."""
        with self._cond:
            self._reboot_requested = True
        self._wake()

    def drop_oks(self, count: int) -> None:
        """The next ``count`` oks are lost on the way to the host."""
        with self._cond:
            self._oks_to_drop += count

    def thermal_runaway(self) -> None:
        """A heater's thermal runaway now: the firmware's words, then its halt."""
        with self._cond:
            self._runaway_due = time.monotonic()
        self._wake()

    def record_to(self, path: str | os.PathLike | None) -> None:
        """Write every command executed from now on to ``path`` (replaced),
        as it runs, instead of ``log_path``; ``None`` closes the file (the
        commands go to ``log_path`` again). Call :meth:`wait_drained` first
        for a record that holds every line received."""
        opened = open(path, "w", encoding="ascii", buffering=1 << 16) \
            if path is not None else None
        with self._cond:
            old, self._record_file = self._record_file, opened
            if old is not None:
                old.close()

    def __enter__(self) -> "VirtualPrinter":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ plumbing
    def _close_fds(self) -> None:
        with self._cond:
            for name in ("_master", "_slave", "_stop_r", "_stop_w", "_wake_r", "_wake_w"):
                fd = getattr(self, name)
                if fd >= 0:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
                    setattr(self, name, -1)
            for name in ("_log_file", "_record_file", "_transcript_file"):
                sink = getattr(self, name)
                if sink is not None:
                    sink.close()
                    setattr(self, name, None)
        self._closed.set()

    def _wake(self) -> None:
        """Wake the firmware thread (waiting on the port or the condition)."""
        with self._cond:
            self._cond.notify_all()
        _poke(self._wake_w)

    def _disconnect(self) -> None:
        """The USB cable is pulled: the pty goes away under the host."""
        self._stop.set()
        _poke(self._stop_w)
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=5)
        self._close_fds()

    def _byte_time_s(self) -> float:
        return 10.0 / self.options.baud if self.options.baud else 0.0

    def _note(self, direction: str, text: str) -> None:
        """One line exchanged, for the transcript (and its file)."""
        if not self._transcript.maxlen and self._transcript_file is None:
            return
        entry = (time.monotonic() - self._t0, direction, text)
        self._transcript.append(entry)
        sink = self._transcript_file
        if sink is not None:
            try:
                sink.write(link_log_line(*entry) + "\n")
            except ValueError:          # closed under us by stop()
                pass

    def _send(self, text: str) -> None:
        """Write one reply line, paced like a UART when a baud rate is set."""
        self._note(RECV, text)
        data = (text + self.options.line_end).encode("ascii", "replace")
        if self.options.bytewise_replies:
            self._send_bytewise(data)
            return
        if self.options.baud:
            now = time.monotonic()
            due = max(now, self._tx_free_at) + len(data) * self._byte_time_s()
            self._tx_free_at = due
            if due > now and self._stop.wait(due - now):
                return
        while data:
            fd = self._master
            if fd < 0 or self._stop.is_set():
                return
            try:
                written = os.write(fd, data)
                data = data[written:]
            except BlockingIOError:
                # Nobody reads the port: wait for room a while, then drop it.
                _, ready, _ = select.select([], [fd], [], 1.0)
                if not ready:
                    return
            except OSError:
                return

    def _send_bytewise(self, data: bytes) -> None:
        """A reply a byte a write, each when a UART would deliver it (0.5 ms apart
        at least, so that a reader waiting on the port sees them one by one)."""
        gap_s = max(self._byte_time_s(), 0.0005)
        for i in range(len(data)):
            fd = self._master
            if fd < 0 or self._stop.wait(gap_s):
                return
            try:
                os.write(fd, data[i:i + 1])
            except OSError:
                return

    def _send_ok(self, number: int | None = None, text: str = "ok") -> None:
        if self._oks_to_drop > 0:
            with self._cond:
                self._oks_to_drop -= 1
            self.stats.oks_dropped += 1
            return
        if self._faults.drop_ok():
            self.stats.oks_dropped += 1
            return
        if self._advanced_ok and text == "ok":
            free = self._planner.free(time.monotonic())
            numbered = f" N{number}" if number is not None else ""
            text = f"ok{numbered} P{free} B{self.options.bufsize - len(self._queue)}"
        elif text == "ok" and number is not None and self.dialect.ok_numbered:
            text = self.dialect.ok_numbered.format(n=number)
        self._send(text)

    def _log(self, number: int | None, command: str) -> None:
        entry = Executed(number, command)
        with self._cond:
            if self._keep_accepted:
                self._accepted.append(entry)
                self._cond.notify_all()
            sink = self._record_file if self._record_file is not None else self._log_file
            if sink is not None:
                sink.write(str(entry) + "\n")
                now = time.monotonic()
                if now >= self._flush_due:      # a kill of the process loses little
                    self._flush_due = now + _LOG_FLUSH_S
                    sink.flush()

    def _flush_logs_locked(self) -> None:
        for sink in (self._log_file, self._record_file, self._transcript_file):
            if sink is not None:
                sink.flush()

    # --------------------------------------------------------- receive side
    def _read_packet(self, timeout: float | None) -> bytes | None:
        """One read from the pty master (packet mode); None when stopping."""
        try:
            ready, _, _ = select.select([self._master, self._stop_r, self._wake_r], [], [],
                                        timeout)
        except (OSError, ValueError):
            return None
        if self._stop_r in ready or self._stop.is_set():
            return None
        if self._wake_r in ready:
            try:
                os.read(self._wake_r, 64)
            except OSError:
                pass
            if self._master not in ready:
                return b""
        if not ready:
            return b""
        try:
            packet = os.read(self._master, 4096)
        except BlockingIOError:
            return b""
        except OSError:
            return None
        if packet and packet[0] != 0:
            if packet[0] & _TIOCPKT_FLUSHREAD and self.options.reset_on_open:
                with self._cond:
                    self._reboot_requested = True
                    self._cond.notify_all()
            return b""
        return packet[1:]

    def _idle_wait(self, timeout: float | None) -> None:
        """Wait (lock held) for bytes or a timer. Without baud pacing the firmware
        thread reads the pty itself, which saves a thread hand-off per line."""
        if not self._inline_rx:
            self._cond.wait(timeout=timeout)
            return
        self._cond.release()
        try:
            data = self._read_packet(timeout)
            if data:
                self._arrive(data)
        finally:
            self._cond.acquire()

    def _pump(self) -> None:
        """Inline receive: take what has arrived without waiting."""
        if self._inline_rx:
            data = self._read_packet(0)
            if data:
                self._arrive(data)

    def _rx_loop(self) -> None:
        byte_s = self._byte_time_s()
        arrival = 0.0
        while not self._stop.is_set():
            # Bytes already waiting when the previous ones finished were on the wire
            # right behind them; only bytes that find the line idle start "now".
            data = self._read_packet(0)
            if data:
                start = arrival
            else:
                data = self._read_packet(None)
                start = max(time.monotonic(), arrival)
            if data is None:
                return
            if not data:
                continue
            # Hand the bytes over in pieces of at most 16, cut after each newline so a
            # line is complete exactly when its last byte would have arrived.
            i = 0
            while i < len(data):
                end = data.find(b"\n", i, i + 16)
                end = i + 16 if end < 0 else end + 1
                piece = data[i:end]
                arrival = start + min(end, len(data)) * byte_s
                delay = arrival - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
                self._arrive(piece)
                i = end

    def _arrive(self, data: bytes) -> None:
        """Bytes reach the UART: emergency parser, then the RX ring (or loss)."""
        room_total = rx_holds(self.options.rx_buffer_size)
        with self._cond:
            for byte in data:
                if byte in (10, 13):
                    self._emergency_parse()
                else:
                    self._ep_line.append(byte)
                if len(self._rx) < room_total:
                    self._rx.append(byte)
                else:
                    self.stats.rx_bytes_lost += 1
            self._cond.notify_all()

    def _emergency_parse(self) -> None:
        text = self._ep_line.decode("ascii", "replace").strip()
        self._ep_line.clear()
        if text[:1] == "N":
            text = protocol.parse_numbered_line(text).command
        code = text.split("*")[0].strip().upper()
        if code == "M112":
            self._kill_requested = True
        elif code == "M108":
            self._break_wait = True
        elif code == "M410":
            self._quickstop = True

    # -------------------------------------------------------- firmware side
    def _firmware_loop(self) -> None:
        try:
            if not self.options.reset_on_open:
                self._boot()   # otherwise the board boots when a host opens the port
            while not self._stop.is_set():
                try:
                    self._step()
                except _Abort:
                    continue
        finally:
            with self._cond:
                self._flush_logs_locked()

    def _boot(self) -> None:
        self._queue.clear()
        self._planner.clear()
        self._lines.reset()
        self._halted = False
        self._pos = Position(feedrate_mm_s=self.options.default_feedrate_mm_s)
        self._heaters.all_off()
        self._autoreport_s, self._autoreport_due = 0.0, math.inf
        self._fan_pwm = 0
        gaps = self._boot_gaps_s
        for i, line in enumerate(self.dialect.boot):
            if i < len(gaps) and gaps[i] > 0 and self._stop.wait(gaps[i]):
                return
            self._send(line)

    def _step(self) -> None:
        self._pump()
        with self._cond:
            self._service_locked()
            if self._halted:
                raw = self._pop_line_locked() if self.dialect.restart else None
                if raw is None:
                    self._idle_wait(self._next_timer())
                    return
        if self._halted:
            self._take_halted(raw)
            return
        # Marlin's get_available_commands(): read lines while the queue has room.
        while len(self._queue) < self.options.bufsize:
            with self._cond:
                raw = self._pop_line_locked()
            if raw is None:
                break
            self._take_line(raw)
        if not self._queue:
            with self._cond:
                if self._has_line_locked() or self._reboot_requested or self._kill_requested:
                    return
                self._flush_logs_locked()
                self._idle_wait(self._next_timer())
            return
        number, command = self._queue[0]
        self._execute(number, command)

    def _next_timer(self) -> float | None:
        due = min(self._autoreport_due, self._runaway_due)
        if due == math.inf:
            return None
        return max(0.0, due - time.monotonic())

    def _service_locked(self) -> None:
        """What Marlin's idle() does: emergencies, reboots, timers."""
        if self._reboot_requested:
            self._reboot_requested = False
            self._rx.clear()
            self.stats.resets += 1
            self._cond.release()
            try:
                self._boot()
            finally:
                self._cond.acquire()
            raise _Abort
        if self._halted:
            return
        if self._kill_requested:
            self._kill_requested = False
            self._kill()
        if self._halt_requested is not None:
            reason, self._halt_requested = self._halt_requested, None
            if reason:
                self._send("Error:" + reason)
            self._kill()
        now = time.monotonic()
        if now >= self._runaway_due:
            self._runaway_due = math.inf
            self._send("Error:" + protocol.ERR_THERMAL_RUNAWAY + "0")
            self._kill()
        if now >= self._autoreport_due:
            self._autoreport_due = now + self._autoreport_s
            self._send(" " + self._heater_report())

    def _take_halted(self, raw: bytes) -> None:
        """A line read while halted, on a firmware that leaves its halt with a
        command (:attr:`Dialect.restart`: M999, FIRMWARE_RESTART): that command
        ends the halt (the heaters stay off); any other is refused with the halt's
        words. A firmware that only a reset revives (Marlin's kill) reads nothing."""
        self._note(SEND, raw.decode("ascii", "replace"))
        text = raw.decode("ascii", "replace").partition(";")[0].strip()
        if not text:
            return
        command = protocol.parse_numbered_line(text).command if text[:1] in "Nn" else text
        if command.split("*")[0].strip().upper() != self.dialect.restart:
            self._send(self.dialect.halt)
            return
        self._log(None, command)
        self._halted = False
        self._send_ok()

    def _kill(self, message: str | None = None) -> None:
        """Halt: ``message`` (an ``Error:`` line's words) or the dialect's halt line.
        The heaters go off and the board halts before the words go out (Marlin's
        ``kill()`` disables the heaters first), so a host that has read them sees
        :attr:`halted` and the targets at 0."""
        self._halted = True
        self._queue.clear()
        self._planner.clear()
        self._heaters.all_off()
        self._send("Error:" + message if message else self.dialect.halt)
        raise _Abort

    def _wait_until(self, deadline: float, until=None, keepalive: bool = False) -> None:
        """Block (servicing timers) until ``deadline`` or ``until()`` is true.

        With ``keepalive`` the wait is a command that is still being processed
        (a move waiting for the planner): ``echo:busy: processing`` every
        ``keepalive_s`` simulated seconds, as Marlin's host keepalive does.
        """
        busy_every = self.options.keepalive_s * self.options.time_scale
        busy_at = time.monotonic() + busy_every if keepalive and busy_every > 0 else math.inf
        with self._cond:
            while not self._stop.is_set():
                self._service_locked()
                if until is not None and until():
                    return
                now = time.monotonic()
                if now >= deadline:
                    return
                if now >= busy_at:
                    busy_at = now + busy_every
                    self._busy()
                timer = self._next_timer()
                timeout = min(deadline, busy_at) - now
                if timer is not None:
                    timeout = min(timeout, timer)
                self._idle_wait(timeout)
            raise _Abort

    # --------------------------------------------------------- line intake
    def _has_line_locked(self) -> bool:
        return self._rx.find(b"\n") >= 0 or self._rx.find(b"\r") >= 0

    def _pop_line_locked(self) -> bytes | None:
        end = self._rx.find(b"\n")
        cr = self._rx.find(b"\r", 0, end if end >= 0 else len(self._rx))
        if cr >= 0:
            end = cr
        if end < 0:
            return None
        raw = bytes(self._rx[:end])
        del self._rx[:end + 1]
        return raw

    def _take_line(self, raw: bytes) -> None:
        text = raw.decode("ascii", "replace")
        if not text.strip():
            return
        self.stats.lines_received += 1
        damaged = self._faults.corrupt(text)
        if damaged is not None:
            text = damaged
            self.stats.lines_damaged += 1
        self._note(SEND, text)
        cut = text.find(";")
        if cut >= 0:
            text = text[:cut]
        text = text.strip()
        if not text:
            return
        if not self.dialect.checks_line_numbers:
            # Klipper: a leading N word and a *checksum are skipped, not checked.
            line = protocol.parse_numbered_line(text)
            self._queue.append((line.number, line.command))
            if line.number is not None:
                self.stats.lines_accepted += 1
            return
        verdict = self._lines.check(text)
        if verdict.error is not None:
            if (self.dialect.repeat == REPEAT_SKIPPED and verdict.error == protocol.ERR_LINE_NUMBER
                    and verdict.number is not None and verdict.number <= self._lines.last_n):
                self._send(self.dialect.skip.format(n=verdict.number))
                self._send_ok()
                return
            return self._line_error(verdict.error, verdict.number)
        self._queue.append((verdict.number, verdict.command))
        if verdict.number is None:
            return
        self.stats.lines_accepted += 1
        if self._faults.spurious_resend():
            self.stats.spurious_resends += 1
            self._send(self.dialect.resend.format(n=verdict.number))

    def _line_error(self, words: str, got: int | None) -> None:
        self.stats.line_errors += 1
        last_n = self._lines.last_n
        self._send(self.dialect.line_error(_OUTCOMES[words], last_n, got))
        self._send(self.dialect.resend.format(n=last_n + 1))
        if self.dialect.ok_after_resend:
            self._send_ok()

    # ------------------------------------------------------------ commands
    def _execute(self, number: int | None, command: str) -> None:
        code, words = protocol.command_words(command)
        handler = _HANDLERS.get(code)
        reply_ok = True
        # logged as execution starts: a handler that answers itself (M105's "ok T:")
        # may release the host before it returns, and the log must already hold it
        self._log(number, command)
        delay_s = self._reply_delays_s.get(code) if self._reply_delays_s else None
        if delay_s:
            self._wait_until(time.monotonic() + delay_s)
        if handler is None:
            self._send(self.dialect.unknown.format(command=command))
        else:
            reply_ok = handler(self, words) is not False
        with self._cond:
            if self._queue:
                self._queue.popleft()
        if number is not None:
            self._numbered_done += 1
        if reply_ok:
            self._send_ok(number)
        if number is not None:
            self._line_faults()

    def _line_faults(self) -> None:
        fault = self._faults.after_line(self._numbered_done)
        if fault == DISCONNECT:
            self._disconnect()
            raise _Abort
        if fault == HALT:
            self._kill()
        if fault == RESET:
            with self._cond:
                self._reboot_requested = True
                self._service_locked()

    # heaters
    def _advance_heaters(self) -> None:
        with self._heat_lock:       # also read from other threads (temperatures)
            now = time.monotonic()
            dt_real, self._heat_clock = now - self._heat_clock, now
            self._heaters.advance(sim_seconds(dt_real, self.options.time_scale))

    def _heater_report(self) -> str:
        self._advance_heaters()
        t, b = self._heaters["T"], self._heaters["B"]
        return self.dialect.temperature_report(t.temp_c, t.target_c, b.temp_c, b.target_c,
                                               127 if t.heating else 0, 127 if b.heating else 0)

    def _busy(self) -> None:
        if self.dialect.busy:
            self._send(self.dialect.busy)

    def _set_target(self, name: str, target_c: float) -> None:
        self._advance_heaters()
        self._heaters.set_target(name, target_c)
        runaway_s = self._faults.runaway_after_s(target_c)
        if runaway_s is not None:
            self._runaway_due = time.monotonic() + runaway_s

    def _wait_heater(self, name: str, words: dict) -> None:
        target = words.get("S") if words.get("S") is not None else words.get("R")
        if target is not None:
            self._set_target(name, target)
        heater = self._heaters[name]
        if heater.target_c <= 0:
            return
        exact = words.get("R") is not None
        with self._cond:
            self._break_wait = False
        sim_s = 0.0
        scale = self.options.time_scale
        start = time.monotonic()
        while True:
            self._advance_heaters()
            if heater.reached(exact):
                return
            self._send(" " + self._heater_report() + self.dialect.wait_suffix)
            sim_s += 1.0
            if sim_s % self.options.keepalive_s < 1.0:
                self._busy()
            self._wait_until(start + sim_s * scale, until=lambda: self._break_wait)
            if self._break_wait:
                self._break_wait = False
                return

    def _busy_for(self, sim_s: float) -> None:
        """A long command (homing, probing, dwell) with host keepalive."""
        self._planner_drain()
        scale = self.options.time_scale
        start = time.monotonic()
        elapsed = 0.0
        while elapsed < sim_s:
            self._busy()
            elapsed = min(sim_s, elapsed + self.options.keepalive_s)
            self._wait_until(start + elapsed * scale)

    # planner
    def _planner_drain(self) -> None:
        end = self._planner.last_end
        if end is not None:
            self._wait_until(end, keepalive=True)
        self._planner.clear()

    def _plan_move(self, duration_s: float) -> None:
        real_s = duration_s * self.options.time_scale
        if real_s <= 0:
            return
        self._planner.purge(time.monotonic())
        while self._planner.full:
            self._wait_until(self._planner.next_end, keepalive=True)
            if self._quickstop:
                break
            self._planner.purge(time.monotonic())
        if self._quickstop:
            self._quickstop = False
            self._planner.clear()
            return
        self._planner.add(time.monotonic(), real_s)

    def _move(self, words: dict) -> None:
        duration_s = self._pos.move(words)
        if duration_s > 0:
            self._plan_move(duration_s)


def _g_move(p: VirtualPrinter, w: dict) -> None:
    p._move(w)


def _g4(p: VirtualPrinter, w: dict) -> None:
    seconds = (w.get("P") or 0.0) / 1000.0 + (w.get("S") or 0.0)
    p._busy_for(seconds)


def _g28(p: VirtualPrinter, w: dict) -> None:
    p._busy_for(p.options.home_time_s)
    p._pos.apply("G28", w)


def _g29(p: VirtualPrinter, w: dict) -> None:
    p._busy_for(p.options.probe_time_s)


def _modal(code: str):
    """G90/G91, M82/M83 and G92: the position's own rule (``Position.apply``)."""
    def command(p: VirtualPrinter, w: dict) -> None:
        p._pos.apply(code, w)
    return command


def _m104(p, w):
    if w.get("S") is not None:
        p._set_target("T", w["S"])


def _m140(p, w):
    if w.get("S") is not None:
        p._set_target("B", w["S"])


def _m109(p, w):
    p._wait_heater("T", w)


def _m190(p, w):
    p._wait_heater("B", w)


def _m105(p, w):
    p._send_ok(text="ok " + p._heater_report())
    return False


def _m110(p, w):
    return None


def _m112(p, w):
    p._kill()


def _m115(p, w):
    d = p.dialect
    extra = f" UART_BAUD:{p.options.baud}" if p.options.baud else ""
    line = d.m115.format(firmware=d.firmware_name, extra=extra)
    if d.m115_in_ok:
        p._send_ok(text="ok " + line)
        return False
    p._send(line)
    for cap in d.capability_lines(p._advanced_ok):
        p._send(cap)


def _m106(p, w):
    speed = w.get("S")
    p._fan_pwm = int(max(0.0, min(255.0, 255.0 if speed is None else speed)))


def _m107(p, w):
    p._fan_pwm = 0


def _m155(p, w):
    seconds = w.get("S") or 0.0
    p._autoreport_s = seconds
    p._autoreport_due = time.monotonic() + seconds if seconds > 0 else math.inf


def _m400(p, w):
    p._planner_drain()


def _m410(p, w):
    p._planner.clear()


def _noop(p, w):
    return None


_HANDLERS = {
    "G0": _g_move, "G1": _g_move, "G2": _g_move, "G3": _g_move, "G4": _g4, "G28": _g28,
    "G29": _g29, "G90": _modal("G90"), "G91": _modal("G91"), "G92": _modal("G92"), "G21": _noop,
    "M82": _modal("M82"), "M83": _modal("M83"), "M84": _noop, "M18": _noop, "M104": _m104, "M105": _m105,
    "M106": _m106, "M107": _m107, "M108": _noop, "M109": _m109, "M110": _m110, "M112": _m112,
    "M114": _noop, "M115": _m115, "M117": _noop, "M140": _m140, "M155": _m155,
    "M190": _m190, "M201": _noop, "M203": _noop, "M204": _noop, "M205": _noop,
    "M220": _noop, "M221": _noop, "M400": _m400, "M410": _m410, "M73": _noop,
    "T0": _noop,
}
