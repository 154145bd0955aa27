"""The streaming host: one object owns the serial port and streams a job.

API
---
``PrintHost(port_path, settings: SerialSettings = SerialSettings(), *, baud=None,
mode=None)``
    ``connect(first="") -> PrinterInfo``  open the port (pyserial), wait for the
        ``start`` banner of a board that resets on open or for an answer,
        ``M110 N0``, ``M115`` capabilities, ``M155`` autoreport when offered
        (``first`` before them: a restart that leaves a halt, M108);
        :class:`PrinterHalted` when the printer answers with a halt.
    ``stream(job, progress_callback=None) -> PrintResult``  ``job`` is a
        G-code path or an iterable of lines; blocks until the job ends. The
        callback gets a :class:`Progress` every ``progress_interval_s``.
    ``pause()``, ``resume()``, ``cancel()``  from any thread; they wake the
        streaming loop through a pipe.
    ``progress`` (property) a :class:`Progress` snapshot: lines, bytes,
        percent, ETA, state and the last parsed temperatures.
    ``poll_temperatures()``  between jobs: read the autoreports, or ask with
        ``M105``; ``temperature_ages_s`` how old each reading is.
    ``safe_stop() -> bool``  between jobs: heaters, fan and motors off
        (``serial.safe_stop_gcode``); ``needs_safe_stop`` whether job lines ran
        since the last one.
    ``close()``  close the port (idempotent). Usable as a context manager.
``load_job(job) -> list[str]``  the commands of a G-code file or lines
    (comments and blanks dropped); :class:`gcode.errors.InputError` for a file
    that cannot be sent.

How the stream works
--------------------
Every line sent while a job runs is ``N<n> <cmd>*<xor>``: ``M110 N0`` and the
barrier ``N1 M105``, then the job from line 2, its status probes, syncs and
end-of-job no-op, all numbered and checksummed, so a damaged one is refused
and sent again, never run damaged. Flow control is an explicit state machine,
:class:`daemon.link.window.Window` (no I/O; the host writes what it allows and
hands it every reply; its docstring says how):

- a history of what each number carried (``Resend: n`` is served from it
  exactly, probes included) and a cursor, the next line to send. Repeats of
  the same request caused by lines already on the wire when the first one came
  are recognised and ignored; the same line asked for ``max_resend_repeats``
  times in a row ends the job.
- lower bounds of how many sent lines the printer has read (one per ``ok``;
  the line an ``ok N<n>`` or Repetier's ``ok <n>`` names; the M105 an ``ok
  T:`` is from; ADVANCED_OK's ``B`` and ``Resend: last+1`` for the RX buffer
  alone). Window mode sends while the bytes after that bound fit what the RX
  buffer holds, ``rx_buffer_size - 1`` (less one sync line once the link has
  shown a loss); ping-pong one job line at a time.
- Lost ``ok``: a numbered M105 every ``sync_probe_lines`` lines in window mode
  without ADVANCED_OK, and a sync when the window stays stuck with nothing
  heard (a fresh M105, or, once the link has shown a loss, the barrier again:
  on a clean link no line goes that the printer refuses, the window's rule).
  A job ends with a numbered no-op (M105); it is done when the printer proved
  it has it (its ``ok T:``, ``ok N`` at or beyond it, or ``Resend: last+1``),
  else a fresh M105 asks. No job line is sent twice on purpose.
- The port is read and written through its descriptor (pyserial opens and
  configures it): one ``write`` for every line the window allows at once (a
  run of lines formatted ahead is one slice of one buffer), one ``read`` for
  every answer that came (nothing but plain oks: counted, not parsed). With
  ``serial.line_mode`` the port is in line mode while a job streams
  (:meth:`PrintHost._line_mode`: canonical, every special character disabled,
  restored after), so a wait on the port ends only once a whole line has
  come. On a paced link the host
  sleeps through the oks of the oldest lines in flight while the lines behind
  them keep the wire busy, by a model of the wire (when each write's last byte
  leaves at the baud), and takes them all in one wake-up
  (:meth:`PrintHost._batch_due`). The steady state of such a job (plain oks
  and probe answers in, the chunk formatted ahead out) runs in one tight loop,
  :meth:`PrintHost._coast`, that tells the window what it sent and what was
  answered when it hands back (:meth:`Window.run_ahead`,
  :meth:`Window.took_ahead`).
- Silence (:class:`daemon.link.silence.Silence`: nothing heard for
  ``response_timeout_s``; ``busy:`` and ``T:`` reports count as heard, and
  while M109/M190/G28/G29/G4/M400 runs the limit is ``blocking_timeout_s``,
  with one uncounted sync after ``response_timeout_s`` in case the wait's ok
  was lost) is probed with a sync, then another, then the job fails. Each step
  counts as a timeout.
- ``start`` during a job: interrupted at once. A known halt
  (``protocol.HALTS``: kill, thermal runaway, Klipper's shutdown, Smoothie's
  HALT, ...): failed with the firmware's words. Any other ``Error:`` is
  counted (``printer_errors``) and logged, never fatal by itself: followed by
  a resend request it is a line error, whatever its words; a port that closes:
  failed, ``link_lost``. A bug anywhere while a job streams (the window, the
  loop, the progress callback): failed, "internal error: ...", its traceback
  logged, ``link_lost`` (the port is opened anew).
- Every way out of a job but done goes through one stop path
  (:meth:`PrintHost._end`): ``safe_stop_gcode`` (after ``M108`` to break a
  heating wait, and an ``M110``), numbered and checksummed like the job, sent
  while the port is open; waited for when the printer listens, only written
  after a halt or a reset. :meth:`PrintHost.safe_stop` sends the same between
  jobs (the daemon: after a job that ended done, after a restart that found a
  print cut off).
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import select
import stat
import termios
import threading
import time
from array import array
from bisect import bisect_left, bisect_right
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Iterable, Mapping

import numpy as np
import serial

from daemon.link import dialects, protocol
from daemon.link.job import MAX_LINE_BYTES, JobLines  # noqa: F401 (MAX_LINE_BYTES: importable)
from daemon.link.settings import SerialSettings
from daemon.link.silence import (PROBE, RESEND, STALL_PROBE, TIMEOUT_STEPS, WAIT_PROBE,
                                 Silence)
# BLOCKING_CODES stays importable from here.
from daemon.link.window import (BARRIER_LINE, BLOCKING_CODES,  # noqa: F401
                                FINISHED, SYNC_DUE, Window, WindowError)
from gcode.errors import InputError  # noqa: F401 (load_job raises it; importable from here)

DONE = "done"
FAILED = "failed"
INTERRUPTED = "interrupted"
CANCELLED = "cancelled"

log = logging.getLogger("slicerd.link")



# Coalesced wake-ups on a paced link (PrintHost._batch_due): sleep through the oks of
# the oldest lines in flight while the lines behind them keep the wire busy this long,
# and wake this long after the last of those oks is due (its line's last byte on the
# wire, the ok's own bytes back).
BATCH_SLACK_S = 0.002
# ...but at most the wire time of this many bytes (two thirds of a sliced job's numbered
# line), so that a fast link (250000 baud: 1.5 ms a line) still coalesces.
BATCH_SLACK_BYTES = 24
# How long after its due time an ok is looked for: the printer's own delay in answering.
# 1 ms, not 0.3: with the steady state compiled the host wakes on time, and the virtual
# printer's oks came 0.3-0.6 ms after their bytes often enough that a wake-up found one
# of two oks (a second wake-up for it) 10-50 % of the time at 250000 baud.
BATCH_MARGIN_S = 0.001
BATCH_MAX_LATE_S = 0.005
# The special characters a terminal in canonical mode acts on: all disabled in line mode.
_SPECIAL_CHARS = ("VEOF", "VEOL", "VEOL2", "VERASE", "VKILL", "VWERASE", "VREPRINT", "VLNEXT",
                  "VINTR", "VQUIT", "VSUSP", "VSTART", "VSTOP", "VDISCARD", "VSWTC")
_OK_BYTES = 3                       # "ok\n"
_COAST_MISSES = 8                   # _coast tries that took no ok before it gives up
# The compiled loop returns to Python at least this often, for the signal handlers
# (a return costs 30-50 us of cold Python: at 0.05 s that was 2-3 us a line at 115200).
_PUMP_SLICE_S = 0.25
_PUMP: list = []                    # daemon.link.pump once loaded (None: it cannot be)


def _pump():
    """The compiled steady state (:mod:`daemon.link.pump`), loaded and warmed up on
    first use: numba and its cached machine code take about a second to load, so only
    a paced window-mode link pays that, at connect. None where it cannot compile: the
    general loop then streams every line."""
    if not _PUMP:
        try:
            from daemon.link import pump
            pump.warm_up()
        except Exception as exc:            # numba missing or failing: no steady state
            log.warning("the compiled steady state is not available (%s); every line "
                        "takes the general loop", exc)
            pump = None
        _PUMP.append(pump)
    return _PUMP[0]


class PortClosed(Exception):
    """The serial port went away (cable pulled, device gone)."""


class HostError(RuntimeError):
    """The printer could not be reached or answered nonsense (one line)."""


class PrinterHalted(HostError):
    """The printer answered with a halt (``protocol.HALTS``: kill, thermal runaway,
    Klipper's shutdown, ...): it takes nothing until it is reset (one line)."""


def internal_error(exc: BaseException) -> str:
    """A bug's one line for a job's reason (its traceback goes to the log)."""
    text = " ".join(str(exc).split())
    return f"internal error: {type(exc).__name__}" + (f": {text}" if text else "")


@dataclass
class LinkCounts:
    """What the streaming loop did during the last job (:attr:`PrintHost.counts`)."""

    writes: int = 0             # write calls that sent lines
    sleeps: int = 0             # coalesced waits that did not watch the port
    waits: int = 0              # waits on the port
    coasted_lines: int = 0      # lines sent by the steady state (PrintHost._coast)


@dataclass(frozen=True)
class PrinterInfo:
    firmware: Mapping[str, str]
    capabilities: Mapping[str, bool]
    reset_on_open: bool
    dialect: str | None = None      # recognised from M115 (daemon.link.dialects.recognise)


@dataclass(frozen=True)
class Progress:
    state: str
    lines_done: int
    lines_total: int
    bytes_sent: int
    percent: float
    elapsed_s: float
    eta_s: float | None
    resends: int
    timeouts: int
    temperatures: Mapping[str, protocol.Temperature] = field(default_factory=dict)
    planner_free: int | None = None     # ADVANCED_OK: the printer's last P<p> and B<b>
    buffer_free: int | None = None


@dataclass(frozen=True)
class PrintResult:
    state: str                  # done, failed, interrupted, cancelled
    message: str
    lines: int                  # job lines the printer confirmed
    lines_total: int
    bytes: int                  # bytes written to the port during the job (resends included)
    seconds: float
    resends: int                # resend requests served
    timeouts: int               # silence steps (probe, re-send, give up)
    probes: int                 # M105 probes for lost oks
    lines_per_s: float
    link_utilization: float | None   # bytes x 10 bits / (baud x seconds); None without a baud
                                     # or on an unpaced pty
    baud: int
    mode: str
    link_lost: bool = False     # the port closed or the board reset: reconnect before reuse
    printer_errors: int = 0     # Error: lines that were not a known halt (line errors included)
    halted: bool = False        # the printer halted (a known halt): it needs a reset

    def as_dict(self) -> dict:
        return asdict(self)


def load_job(job: str | os.PathLike | Iterable[str]) -> list[str]:
    """The commands to send: comments and blank lines dropped, lengths checked
    (:class:`gcode.errors.InputError` naming the file and the line otherwise)."""
    return load_job_lines(job).commands()


def load_job_lines(job: str | os.PathLike | Iterable[str]) -> JobLines:
    """:func:`load_job`'s commands held compactly (what :meth:`PrintHost.stream` sends)."""
    return JobLines.load(job, BLOCKING_CODES)


_PTY_MAJORS = range(136, 144)      # Unix98 pseudo-terminal slaves (/dev/pts/N)


def is_pty(port_path: str) -> bool:
    """True for a pseudo-terminal (whose baud rate paces nothing)."""
    try:
        st = os.stat(port_path)
    except OSError:
        return False
    return stat.S_ISCHR(st.st_mode) and os.major(st.st_rdev) in _PTY_MAJORS


class _Stop(Exception):
    def __init__(self, state: str, message: str, *, listening: bool = True,
                 link_lost: bool = False, halted: bool = False, bug: bool = False):
        super().__init__(message)
        self.state, self.message = state, message
        self.listening, self.link_lost, self.halted = listening, link_lost, halted
        self.bug = bug          # a bug ended it: the window's counts are not trusted


class PrintHost:
    def __init__(self, port_path: str, settings: SerialSettings = SerialSettings(), *,
                 baud: int | None = None, mode: str | None = None) -> None:
        self.port_path = port_path
        self.settings = settings
        self.baud = settings.baud if baud is None else baud
        self.mode = mode or settings.mode
        if self.mode not in ("ping-pong", "window"):
            raise ValueError(f"mode {self.mode!r}: expected ping-pong or window")
        self._ser: serial.Serial | None = None
        self._rxbuf = bytearray()
        self._wake_r, self._wake_w = os.pipe()
        self._banner: list[str] = []        # lines seen while connecting (the boot banner)
        self._lock = threading.Lock()
        self._pause_req = False
        self._cancel_req = False
        self._controls = False          # a control call came: the loop looks at them
        self._fd = -1
        self._pump_state = None         # the compiled steady state's arrays (connect())
        self._pump_chunk = None         # the chunk whose arrays these are
        self._pump_arrays = None
        self.info: PrinterInfo | None = None
        self._temps: dict[str, protocol.Temperature] = {}
        self._temps_at: dict[str, float] = {}       # when each was read (monotonic)
        self._autoreport = False                    # M155 asked for in connect()
        self._state = "idle"
        self._seconds_per_byte = 0.0    # of the wire, on a paced link
        # The wire model while a job streams on a paced link: after each write, the
        # window's byte count and when its last byte leaves (monotonic).
        self._wire_on = False
        self._wire_free_t = 0.0
        self._wire_cum: list[int] = []
        self._wire_t: list[float] = []
        self._wire_base = 0
        self._late_s = 0.0              # how late the printer's oks have been lately
        self._batch_k = 0               # the oks a coalesced wake-up waits for
        self._termios: list | None = None    # the port's termios before line mode
        self._canonical = False
        self._inq = array("i", [0])         # FIONREAD's answer
        # the number the printer expects next between jobs (the safe stop's first)
        self._next_number = 1
        self._job_since_stop = False    # job lines sent since the last safe stop
        self._reset_job_counters([])

    # ------------------------------------------------------------- control
    def pause(self) -> None:
        with self._lock:
            self._pause_req = True
            self._controls = True
        self._wake()

    def resume(self) -> None:
        with self._lock:
            self._pause_req = False
            self._controls = True
        self._wake()

    def cancel(self) -> None:
        with self._lock:
            self._cancel_req = True
            self._controls = True
        self._wake()

    def _wake(self) -> None:
        with self._lock:
            if self._wake_w < 0:
                return
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass

    @property
    def progress(self) -> Progress:
        with self._lock:
            return self._progress_locked()

    @property
    def temperatures(self) -> dict[str, protocol.Temperature]:
        with self._lock:
            return dict(self._temps)

    @property
    def temperature_ages_s(self) -> dict[str, float]:
        """Seconds since each reading of :attr:`temperatures` was read."""
        now = time.monotonic()
        with self._lock:
            return {name: now - at for name, at in self._temps_at.items()}

    def poll_temperatures(self, timeout_s: float = 1.0) -> None:
        """Between jobs (never while :meth:`stream` runs): read the reports
        of M155 autoreport, or ask with ``M105`` when there is none (or its
        reports stopped: a board that reset forgets M155); the readings go to
        :attr:`temperatures`. :class:`HostError` when the port is gone."""
        if self._ser is None:
            raise HostError(f"serial port {self.port_path}: not connected")
        newest_s = min(self.temperature_ages_s.values(), default=math.inf)
        fresh = self._autoreport and newest_s < 2 * self.settings.autoreport_interval_s + 1
        if not fresh:
            self._write_or_fail("M105")
        self._await_ok(time.monotonic() + (0.05 if fresh else timeout_s))

    def close(self) -> None:
        """Close the port (and the wake pipe); connect() or stream() opens it again."""
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (OSError, serial.SerialException):
                pass
        with self._lock:
            pipe, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), -1, -1
        for fd in pipe:
            if fd >= 0:
                os.close(fd)

    def __enter__(self) -> "PrintHost":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- port
    def _open(self) -> None:
        self.close()
        self._rxbuf.clear()
        self._wake_r, self._wake_w = os.pipe()
        try:
            self._ser = serial.serial_for_url(self.port_path, baudrate=self.baud or 115200,
                                              timeout=0, write_timeout=None)
            # pyserial opens and configures the port; the stream reads and writes its
            # descriptor directly (one system call each, no per-call wrapper).
            self._fd = self._ser.fileno()
            self._poller = select.poll()
            self._poller.register(self._fd, select.POLLIN)
            self._poller.register(self._wake_r, select.POLLIN)
        except (serial.SerialException, OSError, ValueError, AttributeError) as exc:
            self._ser = None
            raise HostError(f"serial port {self.port_path}: cannot open: {exc}") from None

    def _write(self, text: str) -> int:
        """One line (the newline added); the bytes written."""
        return self._write_bytes((text + "\n").encode("ascii"))

    def _write_bytes(self, data: bytes, *, wire_noted: bool = False) -> int:
        """All of ``data`` in as few ``write`` calls as the port takes (one, unless
        the port's buffer is full). ``wire_noted``: the wire model has it already."""
        if self._ser is None:
            raise PortClosed("port is closed")
        if self._wire_on and not wire_noted:
            self._note_wire(len(data), time.monotonic())
        self.counts.writes += 1
        try:
            written = os.write(self._fd, data)
        except BlockingIOError:
            written = 0
        except (OSError, ValueError) as exc:
            raise PortClosed(str(exc)) from None
        if written < len(data):
            self._write_rest(memoryview(data)[written:])
        self._bytes_written += len(data)
        return len(data)

    def _write_rest(self, view: memoryview) -> None:
        """The rest of a write the port did not take at once: wait for room."""
        fd = self._fd
        try:
            while view:
                try:
                    view = view[os.write(fd, view):]
                except BlockingIOError:
                    select.select([], [fd], [], 1.0)
        except (OSError, ValueError) as exc:
            raise PortClosed(str(exc)) from None

    def _receive(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` for bytes (None: no limit) and add them to the
        receive buffer; False when the wait ended without any (the deadline, or a
        control call woke it). In line mode (:meth:`_line_mode`) the port is
        readable once a whole line has come, and every line that has is taken."""
        if self._ser is None:
            raise PortClosed("port is closed")
        fd = self._fd
        self.counts.waits += 1
        try:
            events = self._poller.poll(None if timeout is None else timeout * 1000.0)
        except (OSError, ValueError) as exc:
            raise PortClosed(str(exc)) from None
        readable = False
        for ready_fd, _ in events:
            if ready_fd == fd:
                readable = True
            else:
                os.read(self._wake_r, 512)
        if not readable:
            return False
        if self._canonical and self._receive_now():
            return True
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return False
        except OSError as exc:
            raise PortClosed(str(exc)) from None
        if not data:
            raise PortClosed("the device reports data but returned none (disconnected)")
        self._rxbuf += data
        return True

    def _receive_now(self) -> bool:
        """Take whatever has come, without waiting; False for nothing. In line mode
        a read takes one line: the port says (``FIONREAD``) how many bytes of
        whole lines it holds, and they are read line by line."""
        fd = self._fd
        try:
            if not self._canonical:
                data = os.read(fd, 4096)
                if not data:
                    return False
                self._rxbuf += data
                return True
            inq = self._inq
            fcntl.ioctl(fd, termios.FIONREAD, inq, True)
            left = inq[0]
            if left <= 0:
                return False
            buf = self._rxbuf
            while left > 0:
                data = os.read(fd, 4096)
                if not data:
                    break
                buf += data
                left -= len(data)
            return True
        except BlockingIOError:
            return False
        except (OSError, ValueError) as exc:
            raise PortClosed(str(exc)) from None

    def _read_line(self, deadline: float | None) -> str | None:
        """The next line, or None at the deadline or when woken by a control call."""
        while True:
            end = self._rxbuf.find(b"\n")
            if end >= 0:
                raw = bytes(self._rxbuf[:end])
                del self._rxbuf[:end + 1]
                return raw.decode("ascii", "replace").strip("\r")
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not self._receive(timeout):
                return None

    # ----------------------------------------------------------- handshake
    def connect(self, first: str = "") -> PrinterInfo:
        """Open the port and learn the firmware; :class:`HostError` when it stays silent,
        :class:`PrinterHalted` when it answers with a halt. ``first``: a command sent
        before the handshake, its answer awaited a moment (a restart that leaves a
        halt, M999; M108, whose emergency parser breaks a heating wait)."""
        self._open()
        self._banner = []
        self._job_since_stop = False
        s = self.settings
        if first:
            # the halt's words still owed to what was sent before it are passed over
            self._write_or_fail(first)
            self._await_ok(time.monotonic() + min(s.response_timeout_s, 2.0), on_start="return",
                           halts=False)
        deadline = time.monotonic() + s.connect_timeout_s
        m110 = protocol.format_line(0, "M110 N0")
        saw_start = False
        while True:
            self._write_or_fail(m110)
            answer = self._await_ok(min(deadline, time.monotonic() + 1.0), on_start="return")
            if answer == "ok":
                self._next_number = 1
                break
            if answer == "start":
                saw_start = True
                continue
            if time.monotonic() >= deadline:
                raise HostError(f"serial port {self.port_path}: no answer from the printer in "
                                f"{s.connect_timeout_s:g} s")
        firmware: dict[str, str] = {}
        caps: dict[str, bool] = {}
        # An ok owed to an M110 sent while the board was booting may still come:
        # the M115 answer is the one after the FIRMWARE_NAME line. A damaged M115
        # is asked again; a firmware that never answers it can still print.
        for _ in range(3):
            self._write_or_fail("M115")
            reply_deadline = time.monotonic() + min(s.response_timeout_s, 1.0)
            while not firmware:
                if self._await_ok(reply_deadline, firmware=firmware, caps=caps) is None:
                    break
            if firmware:
                break
        self._autoreport = bool(caps.get("AUTOREPORT_TEMP") and s.autoreport_interval_s > 0)
        if self._autoreport:
            self._write_or_fail(f"M155 S{s.autoreport_interval_s}")
            self._await_ok(time.monotonic() + min(s.response_timeout_s, 1.0))
        recognised = dialects.recognise(firmware) or dialects.recognise_banner(self._banner)
        self.info = PrinterInfo(firmware, caps, saw_start, recognised)
        if self.mode == "window" and self.baud and self._paced():
            pump = _pump()
            if pump is not None:
                self._pump_state = pump.buffers()     # the steady state's, compiled
        return self.info

    def _write_or_fail(self, text: str) -> None:
        try:
            self._write(text)
        except PortClosed as exc:
            raise HostError(f"serial port {self.port_path}: closed: {exc}") from None

    def _await_ok(self, deadline: float, *, on_start: str = "raise",
                  firmware: dict | None = None, caps: dict | None = None,
                  halts: bool = True) -> str | None:
        """Outside a job: read until an ``ok`` (or ``start``), noting what came; a
        halt raises :class:`PrinterHalted` (with ``halts``; else it is passed over)."""
        while True:
            try:
                line = self._read_line(deadline)
            except PortClosed as exc:
                raise HostError(f"serial port {self.port_path}: closed: {exc}") from None
            if line is None:
                if time.monotonic() >= deadline:
                    return None
                continue
            reply = protocol.parse_reply(line)
            self._note_temperatures(reply)
            if reply.kind == protocol.OK:
                if reply.info and firmware is not None:
                    firmware.update(reply.info)
                return "ok"
            if reply.kind == protocol.START:
                if on_start == "return":
                    return "start"
                raise HostError(f"serial port {self.port_path}: the printer reset")
            if reply.kind == protocol.ERROR and reply.fatal and halts:
                raise PrinterHalted(f"printer error: {reply.message}")
            if reply.kind == protocol.FIRMWARE and firmware is not None:
                firmware.update(reply.info)
            if reply.kind in (protocol.ECHO, protocol.OTHER):
                self._banner.append(reply.text)
            if reply.kind == protocol.CAPABILITY and caps is not None:
                caps[reply.message] = bool(reply.enabled)

    # ------------------------------------------------------------- the job
    def _reset_job_counters(self, commands: list[str], advanced_ok: bool = False,
                            total: int | None = None) -> None:
        s = self.settings
        self._job_total = len(commands) if total is None else total
        # What the recognised firmware does (an unknown one is taken for a Marlin):
        # whether an ok follows a resend request, whether it checks line numbers.
        known = dialects.DIALECTS.get(self.info.dialect or "") if self.info else None
        self._window = Window(commands, ping_pong=self.mode == "ping-pong",
                              rx_buffer_size=s.rx_buffer_size, advanced_ok=advanced_ok,
                              sync_probe_lines=s.sync_probe_lines,
                              max_resend_repeats=s.max_resend_repeats,
                              resend_has_ok=known.ok_after_resend if known else True,
                              checks_numbers=known.checks_line_numbers if known else True)
        self._silence = Silence(s.response_timeout_s, s.blocking_timeout_s, time.monotonic())
        self._timeouts = 0
        self._probes = 0
        self._printer_errors = 0
        self._last_error = ""
        self._bytes_written = 0
        self.counts = LinkCounts()
        self._started = time.monotonic()
        self._ended: float | None = None        # when the job's result was made

    def _progress_locked(self) -> Progress:
        # a print's time stops at its end (its result), not when the next one starts
        end = self._ended if self._ended is not None else time.monotonic()
        elapsed = end - self._started if self._state != "idle" else 0.0
        w = self._window
        done, total = w.confirmed, self._job_total
        percent = 100.0 * done / total if total else 0.0
        eta = elapsed / done * (total - done) if done else None
        return Progress(self._state, done, total, self._bytes_written, percent, elapsed, eta,
                        w.resends, self._timeouts, dict(self._temps), w.planner_free,
                        w.buffer_free)

    def stream(self, job, progress_callback: Callable[[Progress], None] | None = None
               ) -> PrintResult:
        commands = load_job_lines(job)
        with self._lock:
            self._reset_job_counters([], total=len(commands))   # its window: once connected
        if self._ser is None:
            try:
                self.connect()
            except HostError as exc:
                return self._result(_Stop(FAILED, str(exc), listening=False, link_lost=True))
        stop: _Stop | None = None
        try:
            advanced = bool(self.info and self.info.capabilities.get("ADVANCED_OK"))
            with self._lock:
                self._reset_job_counters(commands, advanced)
                self._state = "printing"
                self._cancel_req = False
            self._job_since_stop = True
            self._reset_line_numbers()
            self._run(progress_callback)
        except _Stop as exc:
            # without its traceback: frames that hold the job's window would otherwise
            # stay alive in a cycle (this frame, the exception) until a collection
            stop = exc.with_traceback(None)
        except PortClosed as exc:
            stop = _Stop(FAILED, f"printer disconnected: serial port {self.port_path} closed "
                                 f"({exc})", listening=False, link_lost=True)
        except Exception as exc:        # a bug: the window, the loop, the progress callback
            stop = self._internal_error(exc)
        return self._end(stop, progress_callback)

    def _internal_error(self, exc: Exception) -> _Stop:
        """A bug while a job streams (called where it was caught): its traceback to
        the log; the job fails, the printer is stopped safely and the port opened
        anew for the next job (whatever state the bug left the host in)."""
        log.error("%s on %s (a bug); stopping the printer safely", internal_error(exc),
                  self.port_path, exc_info=exc)
        return _Stop(FAILED, internal_error(exc), link_lost=True, bug=True)

    def _end(self, stop: _Stop | None, progress_callback) -> PrintResult:
        """The one way out of a job, whatever ended it (done, cancel, a failure, a
        halt, the port gone, a bug): a job that did not end done is stopped safely
        (:meth:`_safe_stop`) while the port is open, whether the printer listens or
        not; the port is closed when the link was lost; the last progress goes to
        the callback (a bug there fails the job and stops the printer too)."""
        w = self._window
        live = isinstance(w, Window)
        if live:
            self._next_number = w.highest_sent + 1
        if stop is not None:
            self._safe_stop(listening=stop.listening, renumber=stop.bug)
            if stop.link_lost:
                self.close()
        result = self._result(stop)
        with self._lock:
            self._state = result.state
            if live:
                self._window = w.ended()    # the job's lines are not held past its end
        if progress_callback is not None:
            try:
                progress_callback(self.progress)
            except Exception as exc:
                bug = self._internal_error(exc)
                if stop is None:
                    self._safe_stop(renumber=True)
                self.close()
                result = replace(result, state=FAILED, message=bug.message,
                                 link_lost=True)
                with self._lock:
                    self._state = FAILED
        return result

    def _run(self, progress_callback) -> None:
        """The streaming loop: fill the window, wait for the printer, hand over what
        it said; until the window is finished or a :class:`_Stop`. Per wake-up:
        one ``poll``, one ``read`` of every answer that came (a read of nothing but
        plain oks is counted, not parsed), one ``write`` of every line the window
        then allows (a batch is bounded by the RX buffer, so a cancel or a pause
        never waits behind one). On a paced link the wake-ups are coalesced
        (:meth:`_batch_due`)."""
        w, silence = self._window, self._silence
        batching = self._start_batching()      # on a paced link (_batch_due)
        if self.settings.line_mode:
            self._line_mode(True)
        try:
            self._stream_loop(w, silence, progress_callback, batching)
        finally:
            self._wire_on = False
            self._line_mode(False)

    def _line_mode(self, on: bool) -> None:
        """With ``serial.line_mode``, while a job streams, the port's line
        discipline assembles the printer's lines (canonical mode: ``ICANON``,
        every special character disabled, no echo, no signals, no CR/NL
        translation either way), so a wait on the port ends once a whole line has
        come, however its bytes were cut up on the way (a UART's bytes, USB
        packets), and a read takes one line. ``on=False`` puts back the port's
        settings as they were. Not a terminal: nothing."""
        if on:
            self._canonical = False
            try:
                self._termios = termios.tcgetattr(self._fd)
            except (termios.error, OSError, ValueError):
                self._termios = None
                return
            iflag, oflag, cflag, lflag, ispeed, ospeed, cc = self._termios
            cc = list(cc)
            for name in _SPECIAL_CHARS:
                index = getattr(termios, name, None)
                if index is not None:
                    cc[index] = b"\0"          # _POSIX_VDISABLE
            iflag &= ~(termios.ICRNL | termios.INLCR | termios.IGNCR | termios.ISTRIP |
                       termios.IXON | termios.IXOFF | getattr(termios, "IUCLC", 0))
            oflag &= ~termios.OPOST
            lflag = (lflag | termios.ICANON) & ~(termios.ECHO | termios.ECHOE | termios.ECHOK |
                                                 termios.ECHONL | termios.ISIG | termios.IEXTEN)
            try:
                termios.tcsetattr(self._fd, termios.TCSANOW,
                                  [iflag, oflag, cflag, lflag, ispeed, ospeed, cc])
                self._canonical = True
            except (termios.error, OSError, ValueError):
                pass
            return
        saved, self._termios = self._termios, None
        was, self._canonical = self._canonical, False
        if saved is not None and was and self._ser is not None:
            try:
                termios.tcsetattr(self._fd, termios.TCSANOW, saved)
            except (termios.error, OSError, ValueError):
                pass

    def _stream_loop(self, w: Window, silence: Silence, progress_callback,
                     batching: bool) -> None:
        interval = self.settings.progress_interval_s
        callback_due = time.monotonic()
        buf = self._rxbuf
        # The silence deadline is never sooner than this after the last line heard
        # (Silence.stall_s's floor): a coalesced wake-up due before it needs no look.
        quiet_floor_s = min(0.01, self.settings.response_timeout_s / 4)
        # The steady state (_coast) on a paced link; not with ADVANCED_OK, whose every
        # ok carries counts for the general loop.
        coasting = batching and not w.advanced_ok and self._pump_state is not None
        misses = 0
        while True:
            if self._controls:
                self._check_controls()
            if coasting and not buf and not self._pause_req:
                # The steady state: plain oks in, the chunk formatted ahead out.
                took = self._coast(w, silence, callback_due if progress_callback else
                                   math.inf)
                if took is False:
                    misses += 1
                    # a printer whose oks are not plain ("ok 12", "ok\r\n"): the
                    # general loop's, without a try a wake-up
                    coasting = misses < _COAST_MISSES
                elif took:
                    misses = 0
                if self._controls:
                    self._check_controls()
            data = w.fill() if not self._pause_req else b""
            if not data and self._finished():
                return
            # What to wait for is worked out before the write: a write wakes the
            # printer, which may take this CPU from the host until it sleeps.
            now = time.monotonic()
            if data and batching:
                self._note_wire(len(data), now)
            due = self._batch_due(w, now) if batching and b"\n" not in buf else None
            if due is not None and progress_callback is None and \
                    due < silence.last_rx + quiet_floor_s:
                deadline = None             # the wake-up comes before any deadline
            else:
                deadline = silence.deadline(w)
                if progress_callback is not None:
                    if now >= callback_due:
                        callback_due = now + interval
                        progress_callback(self.progress)
                    deadline = callback_due if deadline is None else min(deadline,
                                                                          callback_due)
                if due is not None and deadline is not None and due >= deadline:
                    due = None
            if data:
                self._write_bytes(data, wire_noted=batching)
            if b"\n" not in buf:
                if due is not None:
                    # Sleep through the oks (a control call still wakes it), then
                    # take what came; none: the next turn waits for the port.
                    self._sleep(due - time.monotonic())
                    over_s = time.monotonic() - due
                    if not self._receive_now():
                        self._ok_late(True, over_s)
                        continue
                    self._ok_late(buf.count(b"\n") < self._batch_k, over_s)
                else:
                    timeout = None if deadline is None else \
                        max(0.0, deadline - time.monotonic())
                    if not self._receive(timeout):
                        if deadline is not None and time.monotonic() >= deadline:
                            self._on_quiet()
                        continue
                    if batching:
                        self._ok_came(w)
                if b"\n" not in buf:
                    continue
            now = time.monotonic()
            size = len(buf)
            if buf[-1] == 10 and buf.count(b"ok\n") * 3 == size:
                # Nothing but plain oks (most wake-ups): count them.
                oks = size // 3
                buf.clear()
                w.on_plain_oks(oks)
                silence.heard(now, ok=True, oks=oks)
                continue
            # Every complete line that came; a plain ok takes the short way.
            end = buf.rfind(b"\n")
            lines = bytes(buf[:end]).split(b"\n")
            del buf[:end + 1]
            for raw in lines:
                if raw == b"ok" or raw == b"ok\r":
                    w.on_plain_ok()
                    silence.heard(now, ok=True)
                else:
                    self._on_line(raw.decode("ascii", "replace").strip("\r"), now)

    def _coast(self, w: Window, silence: Silence, until: float) -> bool | None:
        """The steady state of a paced job, with as little work a wake-up as it takes:
        while the answers are oks and the next lines are the chunk formatted ahead
        (:meth:`Window.run_ahead`), the compiled loop :func:`daemon.link.pump.coast`
        streams them: a wake-up is a ``read``, a look at what came (plain oks), a
        slice of the chunk and one ``write``, with the wire model, the coalesced wait
        (the rules of :meth:`_batch_due`, :meth:`_ok_came`, :meth:`_ok_late`) and the
        silence bookkeeping in its state arrays. An ``ok T:`` (a probe's answer) is
        handed to :meth:`_on_line` here, with the window told first what was sent and
        answered (:meth:`Window.took_ahead`, :meth:`Window.on_plain_oks`), and the
        steady state goes on. It hands back to the general loop at anything else:
        another answer (left in the receive buffer), a blocking command or the chunk's
        end next, a control call (the wake pipe), the quiet floor of the silence
        watch, ``until`` (the progress callback's time). True when it took oks, False
        when its first answer was none it could take, None when it read nothing."""
        ahead = w.run_ahead()
        if ahead is None:
            return None
        pump = _pump()
        chunk, ends, k0, stop = ahead
        base_seq = w.answered                   # send base_seq + j - base_j is chunk line j
        inflight = len(w.send_number) - base_seq
        base_j = a = k0 - inflight              # chunk index of the oldest line unanswered
        j0 = k0                                 # chunk index of the next line to send
        done = np.zeros(len(ends))      # when each line's last byte leaves (the wire model)
        cum = w.cum_bytes
        for j in range(a, k0):
            t = self._wire_done_at(cum[base_seq + 1 + j - a])
            if t is None:
                return None
            done[j] = t
        if self._pump_chunk is not chunk:
            self._pump_chunk = chunk
            self._pump_arrays = (np.frombuffer(chunk, dtype=np.uint8),
                                 np.array(ends, dtype=np.int64))
        chunk_u8, ends_i = self._pump_arrays
        rx, ist, fst, pfd, ts = self._pump_state
        spb = self._seconds_per_byte
        ist[:] = 0
        ist[pump.A], ist[pump.S], ist[pump.STOP], ist[pump.LIMIT] = a, k0, stop, w.limit
        fst[pump.WIRE_FREE], fst[pump.LATE] = self._wire_free_t, self._late_s
        fst[pump.LAST_RX], fst[pump.LAST_OK] = silence.last_rx, silence.last_ok
        # The silence watch's deadline is never sooner than this after the last line
        # heard (Silence.stall_s at its lowest level, below the response timeout).
        fst[pump.QUIET_S] = min(self.settings.response_timeout_s / 4,
                                max(0.01, 20 * silence.ok_gap_s))
        fst[pump.UNTIL] = min(until, time.monotonic() + _PUMP_SLICE_S)
        fst[pump.SPB] = spb
        fst[pump.OK_S] = _OK_BYTES * spb + BATCH_MARGIN_S
        fst[pump.OK_LATE_S], fst[pump.SLACK0_S] = _OK_BYTES * spb, self._slack_s
        fst[pump.MAX_LATE_S] = BATCH_MAX_LATE_S
        first_ok = silence.last_ok
        fd, wake_r = self._fd, self._wake_r
        all_oks = 0
        took = None                     # what it returns: True once it took oks
        try:
            while True:
                status = pump.coast(fd, wake_r, chunk_u8, ends_i, done, rx, ist, fst, pfd, ts)
                if ist[pump.TOOK]:
                    took = True
                if status == pump.WRITE_SHORT:
                    self._write_rest(memoryview(chunk)[ist[pump.WSTART]:ist[pump.WEND]])
                    continue
                if status == pump.INTERRUPTED:
                    continue            # a signal: its Python handler has run by now
                if status == pump.UNTIL_DUE and fst[pump.UNTIL] < until:
                    # a slice's end: back in Python for a moment, so that a signal that
                    # came while the loop ran has its handler run (Ctrl-C: a cancel)
                    fst[pump.UNTIL] = min(until, time.monotonic() + _PUMP_SLICE_S)
                    continue
                if status == pump.READ_ERROR or status == pump.WRITE_ERROR:
                    err = int(ist[pump.ERRNO])
                    raise PortClosed(str(OSError(err, os.strerror(err))))
                if status == pump.EOF:
                    raise PortClosed("the device reports data but returned none "
                                     "(disconnected)")
                if status != pump.OTHER:
                    return took         # the deadline, idle, a control call, quiet
                # Not only plain oks: a probe's ok T: goes on here, anything else to
                # the general loop. The window first learns what was sent and answered.
                got = rx[:ist[pump.NREAD]].tobytes()
                if not got.endswith(b"\n") or any(
                        line != b"ok" and not line.startswith(b"ok T:")
                        for line in got[:-1].split(b"\n")):
                    self._rxbuf += got
                    return bool(took)   # False: not one ok it could take
                now = fst[pump.NOW]
                s = int(ist[pump.S])
                w.took_ahead(s - k0, int(ist[pump.MOST]))
                k0 = s
                ist[pump.MOST] = 0
                oks = int(ist[pump.OKS])
                for line in got[:-1].split(b"\n"):
                    if line == b"ok":
                        oks += 1
                        continue
                    if oks:
                        w.on_plain_oks(oks)
                        all_oks += oks
                        oks = 0
                    silence.last_rx, silence.last_ok = fst[pump.LAST_RX], fst[pump.LAST_OK]
                    self._on_line(line.decode("ascii", "replace"), now)
                if oks:
                    w.on_plain_oks(oks)
                    all_oks += oks
                ist[pump.OKS] = 0
                fst[pump.LAST_RX] = fst[pump.LAST_OK] = now
                ist[pump.OK_WAKES] += 1
                took = True
                ist[pump.A] = base_j + w.answered - base_seq
                ist[pump.LIMIT] = w.limit
                if w.all_accepted or w.cursor <= w.highest_sent or w.read > w.answered:
                    return took
        finally:
            # The window, the silence watch and the wire model told what happened.
            s = int(ist[pump.S])
            w.took_ahead(s - k0, int(ist[pump.MOST]))
            oks = int(ist[pump.OKS])
            if oks:
                w.on_plain_oks(oks)
                all_oks += oks
            last_ok = float(fst[pump.LAST_OK])
            ok_wakes = int(ist[pump.OK_WAKES])
            if ok_wakes:
                # the smoothed gap between oks (Silence.heard's), for the wake-ups at once
                gap = min((last_ok - first_ok) / max(all_oks, 1), 1.0)
                silence.ok_gap_s += (1.0 - 0.95 ** ok_wakes) * (gap - silence.ok_gap_s)
                silence.last_rx = silence.last_ok = last_ok
                silence.step = silence.stall_level = 0
            self._bytes_written += int(ist[pump.WRITTEN])
            self._late_s = float(fst[pump.LATE])
            self._wire_free_t = float(fst[pump.WIRE_FREE])
            answered = w.answered
            self._wire_base = w.cum_bytes[answered]
            self._wire_cum[:] = w.cum_bytes[answered + 1:]
            first = base_j + answered - base_seq
            self._wire_t[:] = done[first:first + len(self._wire_cum)].tolist()
            counts = self.counts
            counts.coasted_lines += s - j0
            counts.sleeps += int(ist[pump.SLEEPS])
            counts.waits += int(ist[pump.POLLS])
            counts.writes += int(ist[pump.WRITES])

    # coalesced wake-ups
    def _start_batching(self) -> bool:
        """Whether this job's wake-ups may be coalesced: window mode on a paced link
        of known baud (the wire model, :meth:`_note_wire`, then runs)."""
        self._wire_cum.clear()
        self._wire_t.clear()
        self._wire_free_t = 0.0
        self._wire_base = 0             # the window's byte count before the writes kept
        self._late_s = 0.0
        self._batch_k = 0
        if self.mode != "window" or not self.baud or not self._paced():
            return False
        self._seconds_per_byte = 10.0 / self.baud
        self._slack_s = min(BATCH_SLACK_S, BATCH_SLACK_BYTES * self._seconds_per_byte)
        self._wire_on = True
        return True

    def _note_wire(self, nbytes: int, now: float) -> None:
        """A write of ``nbytes`` at ``now`` during a paced job: when its last byte
        leaves (the wire takes bytes in order at the baud, from when it is free).
        The model can only be early, never late (a wire is never faster than its
        baud): a wake-up it times finds the oks not yet come at worst, and the
        next wait is on the port."""
        free = self._wire_free_t
        if now > free:
            free = now
        self._wire_free_t = free + nbytes * self._seconds_per_byte
        cum = self._wire_cum
        if len(cum) > 64:
            # only the writes that hold lines still in flight are looked up
            self._wire_base = cum[31]
            del cum[:32], self._wire_t[:32]
        cum.append(self._window.cum_bytes[-1])
        self._wire_t.append(self._wire_free_t)

    def _wire_done_at(self, end_bytes: int) -> float | None:
        """When the byte that ends at the window's count ``end_bytes`` has left (None:
        not written yet, or before the writes the model keeps)."""
        cum = self._wire_cum
        i = bisect_left(cum, end_bytes)
        if i >= len(cum) or end_bytes <= self._wire_base:
            return None
        return self._wire_t[i] - (cum[i] - end_bytes) * self._seconds_per_byte

    def _batch_due(self, w: Window, now: float) -> float | None:
        """On a paced link every ok frees room for one line, so waking for each
        costs a wake-up a line. When the lines in flight behind the oldest ``k``
        (k >= 2, as many as allow) keep the wire busy for :data:`BATCH_SLACK_S`,
        the host sleeps, not watching the port, until the ``k``-th ok is due (its
        line's last byte on the wire, the ok's bytes back, :data:`BATCH_MARGIN_S`),
        then takes every answer that came and writes the lines they free in one
        write: one wake-up for ``k`` lines. None: wait for the port as usual (the
        wire too short behind, a blocking command, the ok overdue)."""
        start = w.answered
        sent = len(w.send_number)
        if sent - start < 3 or w.read > start or w.blocking:
            return None
        cum = w.cum_bytes
        spb = self._seconds_per_byte
        total = cum[sent]
        k = 0
        slack_s = self._slack_s + self._late_s
        while start + k + 1 < sent and (total - cum[start + k + 1]) * spb >= slack_s:
            k += 1
        if k < 2:
            return None
        done = self._wire_done_at(cum[start + k])
        if done is None:
            return None
        self._batch_k = k
        due = done + _OK_BYTES * spb + BATCH_MARGIN_S + self._late_s
        return due if due > now + 0.0002 else None

    def _ok_came(self, w: Window) -> None:
        """An answer woke the port's wait: how late it came after its line left
        (the oldest line unanswered), for :meth:`_batch_due`'s wait."""
        sent = len(w.send_number)
        if w.answered >= sent:
            return
        done = self._wire_done_at(w.cum_bytes[w.answered + 1])
        if done is None:
            return
        late = time.monotonic() - done - _OK_BYTES * self._seconds_per_byte
        late = min(max(late, 0.0), BATCH_MAX_LATE_S)
        self._late_s += 0.25 * (late - self._late_s)

    def _ok_late(self, late: bool, over_s: float) -> None:
        """After a coalesced wake-up: were the oks it waited for late (fewer came),
        and how late did the host itself wake (``over_s``, a busy machine)? Either
        makes the wait longer, up to :data:`BATCH_MAX_LATE_S`, and the wire kept
        busy behind it as much longer (at worst too long to coalesce: a wake-up
        an ok, as without); wake-ups on time shorten it again."""
        if late:
            self._late_s = min(2.0 * self._late_s + 0.0002, BATCH_MAX_LATE_S)
        else:
            over_s = min(max(over_s, 0.0), BATCH_MAX_LATE_S)
            self._late_s += 0.1 * (over_s - self._late_s)

    def _sleep(self, seconds: float) -> None:
        """Sleep, woken early by a control call only (not by the port)."""
        if seconds <= 0:
            return
        self.counts.sleeps += 1
        try:
            ready, _, _ = select.select([self._wake_r], [], [], seconds)
        except (OSError, ValueError) as exc:
            raise PortClosed(str(exc)) from None
        if ready:
            os.read(self._wake_r, 512)

    def _result(self, stop: _Stop | None) -> PrintResult:
        self._ended = time.monotonic()
        seconds = max(self._ended - self._started, 1e-9)
        w = self._window
        if stop is None:
            state, message = DONE, f"printed {self._job_total} lines in {seconds:.1f} s"
            lines = self._job_total
        else:
            state, message = stop.state, stop.message
            lines = w.confirmed
        utilization = (self._bytes_written * 10.0 / (self.baud * seconds)) \
            if self.baud and self._paced() else None
        return PrintResult(state, message, lines, self._job_total, self._bytes_written,
                           seconds, w.resends, self._timeouts, w.probes,
                           lines / seconds, utilization, self.baud, self.mode,
                           bool(stop and stop.link_lost), self._printer_errors,
                           bool(stop and stop.halted))

    def _paced(self) -> bool:
        """Whether bytes go at the baud rate: a real serial port, or a printer
        that says it paces its pty (slicerd's virtual printer with ``--baud``
        reports ``UART_BAUD:<n>`` in M115). On a bare pty the baud rate means
        nothing, and a link utilization would be a made-up figure."""
        if self.info is not None and self.info.firmware.get("UART_BAUD"):
            return True
        return not is_pty(self.port_path)

    # controls
    def _check_controls(self) -> None:
        with self._lock:
            cancel, pause = self._cancel_req, self._pause_req
            self._controls = pause
            if not cancel:
                self._state = "paused" if pause else "printing"
        if cancel:
            raise _Stop(CANCELLED, f"cancelled at line {self._window.confirmed} of "
                                   f"{self._window.job_total}")

    def _paused(self) -> bool:
        with self._lock:
            return self._pause_req

    # sending
    def _reset_line_numbers(self, attempts: int = 5) -> None:
        """``M110 N0`` then the barrier ``N1 M105`` (numbered like the job, which
        starts at line 2), before any job line.

        The barrier's ``ok T:...`` is recognisable, so every ok still owed to
        the handshake (or to a damaged line) has arrived when it comes; a
        refused M110 or barrier, or no barrier answer, sends both again.
        """
        m110 = (protocol.format_line(0, "M110 N0") + "\n").encode("ascii")
        for _ in range(attempts):
            self._write_bytes(m110 + BARRIER_LINE)
            deadline = time.monotonic() + min(self.settings.response_timeout_s, 2.0)
            refused = False
            while True:
                line = self._read_line(deadline)
                if line is None:
                    if time.monotonic() >= deadline:
                        self._timeouts += 1
                        break
                    self._check_controls()
                    continue
                reply = protocol.parse_reply(line)
                self._note_temperatures(reply)
                if reply.kind == protocol.START:
                    raise _Stop(INTERRUPTED, "the printer reset ('start') before the job began",
                                listening=False)
                if reply.kind == protocol.ERROR and reply.fatal:
                    raise _Stop(FAILED, f"printer error: {reply.message}", listening=False,
                                halted=True)
                if reply.kind in (protocol.RESEND, protocol.ERROR):
                    refused = True
                elif reply.kind == protocol.OK and reply.temperatures:
                    if not refused:
                        return
                    break
        raise _Stop(FAILED, f"the printer did not take M110 N0 in {attempts} attempts")

    def _finished(self) -> bool:
        """The printer proved it has every line (the end's no-op ran, or it asked
        for the line after the last); with every line answered and no proof, a
        fresh M105 asks it."""
        step = self._window.finish_step()
        if step == SYNC_DUE and not self._paused():
            data = self._window.sync()
            if data is not None:
                self._write_bytes(data)
        return step == FINISHED

    # receiving
    def _on_quiet(self) -> None:
        w = self._window
        action = self._silence.on_quiet(time.monotonic(), w)
        if action in TIMEOUT_STEPS:
            self._timeouts += 1
            w.keep_reserve()        # silent for a response timeout: a loss shown
        if action == STALL_PROBE:
            self._probe()
        elif action == WAIT_PROBE:
            # A fresh M105 when it fits: it runs after the wait, and its ok T: also
            # answers the wait's ok if that was lost.
            self._probe()
        elif action in (PROBE, RESEND):
            # Probes, not a job line again: a firmware that skips line numbers would
            # run it twice. A line lost on the way is asked for when the next
            # numbered line arrives. After two response timeouts of silence the
            # probe goes even if the RX buffer may look full.
            self._probe(force=action == RESEND)
        elif action is not None:
            last = f"; its last error: {self._last_error}" if self._last_error else ""
            raise _Stop(FAILED, f"printer stopped answering: nothing for "
                                f"{self._silence.limit_s(w):g} s after an M105 probe and a "
                                f"second probe (line {w.confirmed} of {w.job_total}){last}")

    def _probe(self, force: bool = False) -> None:
        """A sync (:meth:`Window.sync`), numbered like every line, when it fits the
        RX buffer; with ``force`` (the printer has said nothing for two response
        timeouts) room or not, and with lines sent before still to send again, the
        next of them instead."""
        w = self._window
        data = w.sync()
        if data is None and force:
            data = w.sync(force=True) if w.cursor > w.highest_sent else w.force_next()
        if data is not None:
            self._write_bytes(data)

    def _on_line(self, line: str, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        reply = protocol.parse_reply(line)
        kind = reply.kind
        self._note_temperatures(reply)
        # Autoreports come whatever the queue does: they prove nothing (but during a wait).
        proves = kind != protocol.TEMPERATURE or bool(self._window.blocking)
        self._silence.heard(now, proves=proves, ok=kind == protocol.OK)
        if kind == protocol.OK:
            self._window.on_ok(reply.line_number, bool(reply.temperatures),
                               reply.planner_free, reply.buffer_free)
        elif kind == protocol.SKIP:
            self._window.on_skip(reply.line_number)
        elif kind == protocol.RESEND:
            if self._window.lost_its_place(reply.line_number):
                raise _Stop(INTERRUPTED, f"the printer asked for line 1 again at line "
                                         f"{self._window.confirmed} of "
                                         f"{self._window.job_total}: it was reset",
                            listening=False, link_lost=True)
            try:
                self._window.on_resend(reply.line_number)
            except WindowError as exc:
                raise _Stop(FAILED, str(exc)) from None
        elif kind == protocol.ERROR:
            if reply.fatal:
                raise _Stop(FAILED, f"printer error: {reply.message} (at line "
                                    f"{self._window.confirmed} of {self._window.job_total})",
                            listening=False, halted=True)
            # A line error (its resend request follows) or an error the printer
            # carries on after: noted, not fatal.
            self._printer_errors += 1
            self._last_error = reply.message
            log.info("printer: %s", reply.text)
        elif kind == protocol.START:
            raise _Stop(INTERRUPTED, f"the printer reset ('start') at line "
                                     f"{self._window.confirmed} of {self._window.job_total}",
                        listening=False)

    def _note_temperatures(self, reply: protocol.Reply) -> None:
        if reply.temperatures:
            now = time.monotonic()
            with self._lock:
                self._temps.update(reply.temperatures)
                self._temps_at.update(dict.fromkeys(reply.temperatures, now))

    # safe stop
    def safe_stop(self) -> bool:
        """Between jobs (never while :meth:`stream` runs): the safe stop a job that
        did not end done gets (:meth:`_safe_stop`), on the open port: after a job
        that ended done with its heaters on, or after a restart that found a job cut
        off. True when the printer answered every line; :class:`HostError` when the
        port is not open or will not take the lines."""
        if self._ser is None:
            raise HostError(f"serial port {self.port_path}: not connected")
        answered = self._safe_stop()
        if answered is None:
            raise HostError(f"serial port {self.port_path}: closed before the safe stop "
                            f"was sent")
        return answered

    @property
    def needs_safe_stop(self) -> bool:
        """Whether job lines ran since the last safe stop (or since connect): the
        printer may be as the job left it (hot)."""
        return self._job_since_stop

    def _safe_stop(self, listening: bool = True, renumber: bool = False) -> bool | None:
        """Heaters, fan and motors off; best effort, bounded by response_timeout_s.
        True when the printer answered every line, False when not (or it is not
        ``listening``: a halted or reset board, sent the lines all the same and not
        waited for), None when the port would not take them. With ``renumber`` (a
        bug ended the job: what the window numbered may not all have been written)
        an ``M110 N0`` goes first and the stop is numbered from 1, and only the
        stop's own answers are waited for.

        Numbered and checksummed like the job, so a damaged line is refused,
        not run damaged: ``M108`` first (the emergency parser acts on it
        whatever its number), then ``M110`` (exempt from the line number check)
        so that the stop's numbers are the printer's next whatever it expected,
        then ``serial.safe_stop_gcode``. A refused line is sent again from the
        one asked for (from the M110 when the request is for a job line).
        """
        w = self._window
        live = isinstance(w, Window) and not renumber   # a job's in flight, or none
        base = 1 if renumber else self._next_number     # the job's next, or after it
        stop_lines = [line for line in (protocol.clean_command(raw) for raw in
                                        self.settings.safe_stop_gcode.splitlines()) if line]
        lines = dict(enumerate(["M108", f"M110 N{base + 1}", *stop_lines], base))
        last = base + len(lines) - 1
        deadline = time.monotonic() + self.settings.response_timeout_s
        self._next_number = last + 1

        def send_from(number: int) -> int:
            for n in range(number, last + 1):
                self._write(protocol.format_line(n, lines[n]))
            return last + 1 - number

        try:
            owed = w.unanswered if live else 0
            if renumber:
                self._write(protocol.format_line(0, "M110 N0"))
                owed += 1
            owed += send_from(base)
            self._job_since_stop = False        # the stop is on its way
            if not listening:
                return False
            resends = 0
            while owed > 0:
                line = self._read_line(deadline)
                if line is None:
                    if time.monotonic() >= deadline:
                        return False
                    continue
                reply = protocol.parse_reply(line)
                self._note_temperatures(reply)
                if reply.kind == protocol.OK:
                    owed -= 1
                elif reply.kind == protocol.RESEND and reply.line_number == base:
                    # "the M108 next": the printer has every line before the stop (a
                    # sync's answer, or a damaged M108: the M110 after it renumbers
                    # anyway). Sending the stop again would run it twice.
                    continue
                elif reply.kind == protocol.RESEND and resends < 2 * len(lines):
                    resends += 1
                    number = reply.line_number
                    owed += send_from(number if number in lines and number > base + 1
                                      else base + 1)
                elif reply.kind == protocol.START or (reply.kind == protocol.ERROR
                                                      and reply.fatal):
                    return False
            return True
        except PortClosed:
            return None
        except Exception as exc:        # a bug: the lines as they are, unnumbered
            log.error("the safe stop failed (%s); sending its lines unnumbered",
                      internal_error(exc), exc_info=exc)
            try:
                os.write(self._fd, "".join(f"{line}\n" for line in
                                           ["M108", *stop_lines]).encode("ascii"))
            except (OSError, ValueError):
                return None
            self._job_since_stop = False
            return False
