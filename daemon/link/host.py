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
and sent again, never run damaged. What to send and when is one state machine
without I/O, :class:`daemon.link.engine.LinkEngine` (the flow control,
:class:`daemon.link.window.Window`; the silence watch,
:class:`daemon.link.silence.Silence`; the wire model, :mod:`daemon.link.wire`);
this module is the port and the loop that does what it answers (write these
bytes, sleep until t, wait for input until t). Their docstrings say how:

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
  (:func:`daemon.link.wire.wake_due`). The steady state of such a job (plain
  oks and probe answers in, the chunk formatted ahead out) runs compiled,
  :func:`daemon.link.steady.run`: the same engine, state and rules, driven in
  machine code (:meth:`PrintHost._run_steady` hands it the port).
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
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from typing import Callable, Iterable, Mapping

import serial

from daemon.link import dialects, protocol
from daemon.link.engine import (CANCELLED, DONE, FAILED, INTERRUPTED,  # noqa: F401 (importable)
                                LinkEngine, Stop as _Stop)
from daemon.link.job_lines import JobLines
from daemon.link.settings import SerialSettings
# BLOCKING_CODES stays importable from here.
from daemon.link.window import BARRIER_LINE, BLOCKING_CODES, Window, rx_holds  # noqa: F401
from gcode.errors import InputError  # noqa: F401 (load_job raises it; importable from here)

log = logging.getLogger("slicerd.link")

# The special characters a terminal in canonical mode acts on: all disabled in line mode.
_SPECIAL_CHARS = ("VEOF", "VEOL", "VEOL2", "VERASE", "VKILL", "VWERASE", "VREPRINT", "VLNEXT",
                  "VINTR", "VQUIT", "VSUSP", "VSTART", "VSTOP", "VDISCARD", "VSWTC")
_STEADY_MISSES = 8                  # steady-state tries that took no ok before it gives up
# The compiled steady state returns to Python at least this often, for the signal handlers
# (a return costs 30-50 us of cold Python: at 0.05 s that was 2-3 us a line at 115200).
_STEADY_SLICE_S = 0.25
_STEADY: list = []                  # daemon.link.steady once loaded (None: it cannot be)


def _steady_state():
    """The compiled steady state (:mod:`daemon.link.steady`), loaded and warmed up on
    first use: numba and its cached machine code take about a second to load, so only
    a paced window-mode link pays that, at connect. None where it cannot compile: the
    general loop then streams every line."""
    if not _STEADY:
        try:
            from daemon.link import steady
            steady.warm_up()
        except Exception as exc:            # numba missing or failing: no steady state
            log.warning("the compiled steady state is not available (%s); every line "
                        "takes the general loop", exc)
            steady = None
        _STEADY.append(steady)
    return _STEADY[0]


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
    coasted_lines: int = 0      # lines sent by the compiled steady state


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


def _note_temperatures(lock: threading.Lock, temps: dict, temps_at: dict,
                       reply: protocol.Reply) -> None:
    """The readings a reply carries, into ``temps`` (and when, into ``temps_at``). A
    function of the host's dicts, not a method: the job's engine holds it, and a bound
    method would make a reference cycle (the host, its engine) that keeps a job's
    buffers alive until the cyclic collector runs."""
    if reply.temperatures:
        now = time.monotonic()
        with lock:
            temps.update(reply.temperatures)
            temps_at.update(dict.fromkeys(reply.temperatures, now))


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
        # The compiled steady state (connect(): a paced window-mode link): its module,
        # the loop, the port's argument for its primitives, its receive buffer.
        self._steady = None
        self._steady_run = None
        self._steady_io = None
        self._steady_rx = None
        self.info: PrinterInfo | None = None
        self._temps: dict[str, protocol.Temperature] = {}
        self._temps_at: dict[str, float] = {}       # when each was read (monotonic)
        self._autoreport = False                    # M155 asked for in connect()
        self._state = "idle"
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

    # The port's primitives (a test's fake port and clock replace them: the loop and
    # the engine know the port by these alone).
    _now = staticmethod(time.monotonic)

    def _write_bytes(self, data: bytes) -> int:
        """All of ``data`` in as few ``write`` calls as the port takes (one, unless
        the port's buffer is full)."""
        if self._ser is None:
            raise PortClosed("port is closed")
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

    def _receive(self, deadline: float | None) -> bool:
        """Wait until ``deadline`` for bytes (None or ``inf``: no limit) and add them to
        the receive buffer; False when the wait ended without any (the deadline, or a
        control call woke it). In line mode (:meth:`_line_mode`) the port is
        readable once a whole line has come, and every line that has is taken."""
        if self._ser is None:
            raise PortClosed("port is closed")
        fd = self._fd
        self.counts.waits += 1
        timeout_ms = None if deadline is None or deadline == math.inf else \
            max(0.0, deadline - time.monotonic()) * 1000.0
        try:
            events = self._poller.poll(timeout_ms)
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
            if not self._receive(deadline):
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
            # The halt's words still owed to what was sent before it are passed over.
            # Bytes an earlier session left in flight can overrun the board's RX
            # buffer and cut ``first`` short, so a command not answered is sent again
            # (three times at most), after a newline that ends the cut line.
            for attempt in range(3):
                self._write_or_fail(first if attempt == 0 else "\n" + first)
                if self._await_ok(time.monotonic() + min(s.response_timeout_s, 2.0),
                                  on_start="return", halts=False) is not None:
                    break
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
        self._steady = self._steady_run = None
        if self._batching():
            steady = _steady_state()
            if steady is not None:
                self._steady, self._steady_run = steady, steady.run
                self._steady_rx = steady.rx_buffer()
                self._steady_io = steady.port_io(self._fd, self._wake_r)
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
        self._bytes_written = 0
        self.counts = LinkCounts()
        self._started = self._now()
        self._engine = LinkEngine(self._window, s.response_timeout_s, s.blocking_timeout_s,
                                  self._started, baud=self.baud if self._batching() else 0,
                                  note_temperatures=partial(_note_temperatures, self._lock,
                                                            self._temps, self._temps_at))
        self._ended: float | None = None        # when the job's result was made

    def _progress_locked(self) -> Progress:
        # a print's time stops at its end (its result), not when the next one starts
        end = self._ended if self._ended is not None else self._now()
        elapsed = end - self._started if self._state != "idle" else 0.0
        w = self._window
        done, total = w.confirmed, self._job_total
        percent = 100.0 * done / total if total else 0.0
        eta = elapsed / done * (total - done) if done else None
        return Progress(self._state, done, total, self._bytes_written, percent, elapsed, eta,
                        w.resends, self._engine.timeouts, dict(self._temps), w.planner_free,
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
                self._engine.end(self._window)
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
        """The streaming loop (:meth:`_stream_loop`) with the port in line mode when
        asked, put back however the job ends."""
        if self.settings.line_mode:
            self._line_mode(True)
        try:
            self._stream_loop(self._engine, progress_callback)
        finally:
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

    def _stream_loop(self, e: LinkEngine, progress_callback) -> None:
        """The general driver of the link's state machine (:class:`LinkEngine`): ask
        it what to do, do it on the port, tell it what came; until it says finished
        or a :class:`_Stop`. Per wake-up: one ``poll``, one ``read`` of every answer
        that came (a read of nothing but plain oks is counted, not parsed), one
        ``write`` of every line the window then allows (a batch is bounded by the RX
        buffer, so a cancel or a pause never waits behind one). What to wait for is
        worked out before the write: a write wakes the printer, which may take this
        CPU from the host until it sleeps. On a paced link the wake-ups are
        coalesced (:func:`daemon.link.wire.wake_due`), and the steady state runs
        compiled (:meth:`_run_steady`)."""
        interval = self.settings.progress_interval_s
        callback_due = self._now() if progress_callback is not None else math.inf
        buf = self._rxbuf
        # The compiled steady state on a paced link; not with ADVANCED_OK, whose every
        # ok carries counts for the general loop.
        steady = e.batching and not e.window.advanced_ok and self._steady_run is not None
        misses = 0
        clock, fill, plan, take = self._now, e.fill, e.plan, e.take
        while True:
            if self._controls:
                self._check_controls()
            if steady and not buf and not self._pause_req:
                # The steady state: plain oks in, the chunk formatted ahead out.
                took, quiet = self._run_steady(e, callback_due)
                if took is False:
                    misses += 1
                    # a printer whose oks are not plain ("ok 12", "ok\r\n"): the
                    # general loop's, without a try a wake-up
                    steady = misses < _STEADY_MISSES
                elif took:
                    misses = 0
                if quiet:
                    self._write_some(e.quiet(self._now()))
                    continue
                if self._controls:
                    self._check_controls()
            if b"\n" in buf:
                take(clock(), buf)      # what the steady state handed back
                continue
            data = fill(self._pause_req)
            if data is None:
                return
            now = clock()
            callback = now >= callback_due
            if callback:
                callback_due = now + interval
            due, deadline = plan(now, data, callback_due)
            if callback:
                progress_callback(self.progress)
            if data:
                self._write_bytes(data)
            if due >= 0.0:
                # Sleep through the oks (a control call still wakes it), then take
                # what came; none: the next turn waits for the port.
                self._sleep_until(due)
                over_s = clock() - due
                before = len(buf)
                came = self._receive_now()
                e.slept(over_s, len(buf) - before)
                if not came:
                    continue
            elif not self._receive(deadline):
                if clock() >= deadline:
                    self._write_some(e.quiet(clock()))
                continue
            else:
                e.answered(clock())
            if b"\n" in buf:
                take(clock(), buf)

    def _write_some(self, data: bytes | None) -> None:
        if data:
            self._write_bytes(data)

    def _run_steady(self, e: LinkEngine, until: float) -> tuple[bool | None, bool]:
        """The compiled driver (:func:`daemon.link.steady.run`) while the engine is in
        the steady state of a paced job (:meth:`LinkEngine.steady_begin`): a wake-up
        is a ``read``, a look at what came (plain oks), a slice of the chunk and one
        ``write``. A probe's ``ok T:`` is taken here (:meth:`LinkEngine.take`, the
        window told first what was sent and answered) and the steady state goes on.
        It hands back to the general loop at anything else: another answer (left in
        the receive buffer), the chunk's stop, a control call (the wake pipe), a wait
        that reached its deadline, ``until`` (the progress callback's time). Returns
        ``(took, quiet)``: took True when it took oks, False when its first answer
        was none it could take, None when it read nothing; quiet when a wait on the
        port reached its deadline (the caller's :meth:`LinkEngine.quiet`)."""
        if not e.steady_begin(until, min(until, self._now() + _STEADY_SLICE_S)):
            return None, False
        st, run, arrays, rx = self._steady, e.run, e.steady_arrays(), self._steady_rx
        took = None                     # what it returns: True once it took oks
        try:
            while True:
                status = self._steady_run(self._steady_io, *arrays, rx)
                if run.took:
                    took = True
                if status == st.WRITE_SHORT:
                    self._write_rest(memoryview(e.steady_chunk)[run.wstart:run.wend])
                    continue
                if status == st.INTERRUPTED:
                    continue            # a signal: its Python handler has run by now
                if status == st.UNTIL_DUE and run.slice_end < until:
                    # a slice's end: back in Python for a moment, so that a signal that
                    # came while the loop ran has its handler run (Ctrl-C: a cancel)
                    run.slice_end = min(until, self._now() + _STEADY_SLICE_S)
                    continue
                if status == st.READ_ERROR or status == st.WRITE_ERROR:
                    err = st.port_errno(self._steady_io)
                    raise PortClosed(str(OSError(err, os.strerror(err))))
                if status == st.EOF:
                    raise PortClosed("the device reports data but returned none "
                                     "(disconnected)")
                if status != st.OTHER:
                    return took, status == st.QUIET
                # Not only plain oks: a probe's ok T: is taken here, anything else by
                # the general loop. The window first learns what was sent and answered.
                got = rx[:run.nread].tobytes()
                if not got.endswith(b"\n") or any(
                        line != b"ok" and not line.startswith(b"ok T:")
                        for line in got[:-1].split(b"\n")):
                    self._rxbuf += got
                    return bool(took), False    # False: not one ok it could take
                e.steady_sync()
                e.take(run.now, bytearray(got))
                took = True
                if not e.steady_resume():
                    return took, False
        finally:
            # The window told what happened; the counts.
            lines, written, writes, sleeps, waits = e.steady_end()
            self._bytes_written += written
            counts = self.counts
            counts.coasted_lines += lines
            counts.writes += writes
            counts.sleeps += sleeps
            counts.waits += waits

    def _batching(self) -> bool:
        """Whether a job's wake-ups may be coalesced: window mode on a paced link of
        known baud (the engine's wire model then runs)."""
        return self.mode == "window" and bool(self.baud) and self._paced()

    def _sleep_until(self, t: float) -> None:
        """Sleep until ``t``, woken early by a control call only (not by the port)."""
        seconds = t - self._now()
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
        self._ended = self._now()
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
                           seconds, w.resends, self._engine.timeouts, w.probes,
                           lines / seconds, utilization, self.baud, self.mode,
                           bool(stop and stop.link_lost), self._engine.printer_errors,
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
            deadline = self._now() + min(self.settings.response_timeout_s, 2.0)
            refused = False
            while True:
                line = self._read_line(deadline)
                if line is None:
                    if self._now() >= deadline:
                        self._engine.timeouts += 1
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

    # receiving
    def _note_temperatures(self, reply: protocol.Reply) -> None:
        _note_temperatures(self._lock, self._temps, self._temps_at, reply)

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
        lines = {number: protocol.format_line(number, line) for number, line in
                 enumerate(["M108", f"M110 N{base + 1}", *stop_lines], base)}
        last = base + len(lines) - 1
        deadline = time.monotonic() + self.settings.response_timeout_s
        self._next_number = last + 1

        holds = rx_holds(self.settings.rx_buffer_size)
        # The bytes each awaited ok frees from the printer's RX buffer, in send order:
        # the job's lines in flight (freed, to be safe, by the last of their oks), then
        # each stop line. A line is written only when it fits beside them, as the
        # job's were (the window's rule): a stop written at once on top of a full
        # window overflows the buffer, and its last line, lost whole, is never
        # answered nor asked for again.
        awaited: deque[int] = deque()
        if live and w.unanswered:
            awaited.extend([0] * (w.unanswered - 1))
            awaited.append(w.inflight_bytes)
        to_send: deque[int] = deque()

        def write(number: int) -> None:
            awaited.append(self._write(lines[number]))

        def pump() -> None:
            while to_send:
                size = len(lines[to_send[0]]) + 1
                if awaited and sum(awaited) + size > holds:
                    return
                write(to_send.popleft())
            self._job_since_stop = False        # every line of the stop is on its way

        try:
            if renumber:
                awaited.append(self._write(protocol.format_line(0, "M110 N0")))
            write(base)     # M108 at once: the emergency parser acts on it as it arrives
            to_send.extend(range(base + 1, last + 1))
            if not listening:           # a halted or reset board: all at once, unwaited
                while to_send:
                    write(to_send.popleft())
                self._job_since_stop = False
                return False
            pump()
            resends = 0
            # a printer that answers nothing for stall_s may still run what it reads (its
            # TX lost): the lines still waiting for room then go at once, best effort
            stall_s = min(1.0, self.settings.response_timeout_s / 3.0)
            stall_at = time.monotonic() + stall_s
            while awaited or to_send:
                line = self._read_line(min(deadline, stall_at) if to_send else deadline)
                if line is None:
                    now = time.monotonic()
                    if now >= deadline:
                        return False
                    if to_send and now >= stall_at:
                        while to_send:
                            write(to_send.popleft())
                        self._job_since_stop = False
                    continue
                reply = protocol.parse_reply(line)
                self._note_temperatures(reply)
                if reply.kind == protocol.OK:
                    stall_at = time.monotonic() + stall_s
                    if awaited:
                        awaited.popleft()
                elif reply.kind == protocol.RESEND and reply.line_number == base:
                    # "the M108 next": the printer has every line before the stop (a
                    # sync's answer, or a damaged M108: the M110 after it renumbers
                    # anyway). Sending the stop again would run it twice.
                    continue
                elif reply.kind == protocol.RESEND and resends < 2 * len(lines):
                    resends += 1
                    number = reply.line_number
                    to_send.extend(range(number if number in lines and number > base + 1
                                         else base + 1, last + 1))
                elif reply.kind == protocol.START or (reply.kind == protocol.ERROR
                                                      and reply.fatal):
                    return False
                pump()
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
