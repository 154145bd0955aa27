"""One engine, two drivers: a recorded reply trace fed to both must give the same writes
and the same wake-ups.

The link's state machine (:class:`daemon.link.engine.LinkEngine`) is driven by the
general driver in Python (:meth:`daemon.link.host.PrintHost._stream_loop`) and, in the
steady state of a paced job, by the compiled one (:func:`daemon.link.steady.run`). Both
here run over one fake port and clock (the primitives below, called as Python by the
general driver and compiled by numba for the other: :func:`daemon.link.steady.compile_with`),
where time moves only when a driver sleeps or waits, so every write and every wake-up
has an exact time.

The trace is recorded once from a deterministic printer (a Marlin on a 115200-baud wire:
each line's bytes at the baud, an ok a line, its bytes back at the baud) with a checksum
error and the resend requests it causes, a blocking G4 with ``busy:`` reports, lost oks
(the periodic sync's and a stall probe's ``ok T:`` answers find them) at the general
driver alone, then fed, as recorded, to the general driver alone again and to both
drivers together: the writes (bytes and times) and the wake-ups (sleep or wait, and
until when) must be the recording's, exactly.
"""

from __future__ import annotations

import gc
import math
import weakref

import numpy as np
import pytest
from numba import njit

from daemon.link import host as host_module, protocol, steady
from daemon.link.host import DONE, PrintHost, PrinterInfo
from daemon.link.settings import SerialSettings

BAUD = 115200
SPB = 10.0 / BAUD
PROCESS_S = 0.0004          # the printer's time for a line once it has come
DWELL_S = 0.05              # the job's G4: the printer is busy this long
BUSY_EVERY_S = 0.02         # ...and says so this often
TEMPS = b"ok T:21.0 /0.0 B:20.5 /0.0 @:0 B@:0\n"

# The fake port: a clock, the replies (arrival times, bytes), a log of the writes and one
# of the wake-ups. One tuple of arrays, which the compiled primitives are passed as ``io``.
CLOCK, ARRIVE, REPLY, REPLY_ENDS, REPLIES, WRITE_T, WRITE_ENDS, WRITTEN, WRITES, \
    WAKE_KIND, WAKE_T, WAKES = range(12)
SLEEP, WAIT = 1, 2


def fake_io(replies: int = 20000, written: int = 1 << 20, wakes: int = 40000) -> tuple:
    return (np.zeros(1), np.full(replies, math.inf), np.zeros(replies * 48, dtype=np.uint8),
            np.zeros(replies + 1, dtype=np.int64), np.zeros(2, dtype=np.int64),
            np.zeros(written // 16), np.zeros(written // 16 + 1, dtype=np.int64),
            np.zeros(written, dtype=np.uint8), np.zeros(1, dtype=np.int64),
            np.zeros(wakes, dtype=np.int64), np.zeros(wakes), np.zeros(1, dtype=np.int64))


def fake_now(io):
    return io[CLOCK][0]


def fake_sleep(io, until):
    """Sleep until ``until`` (the clock goes there); no control call comes."""
    n = io[WAKES][0]
    io[WAKE_KIND][n], io[WAKE_T][n] = SLEEP, until
    io[WAKES][0] = n + 1
    if until > io[CLOCK][0]:
        io[CLOCK][0] = until
    return 0


def fake_poll(io, deadline):
    """Wait for the next reply until ``deadline``: 1 when it came (the clock at its
    arrival), 0 at the deadline."""
    n = io[WAKES][0]
    io[WAKE_KIND][n], io[WAKE_T][n] = WAIT, deadline
    io[WAKES][0] = n + 1
    replies = io[REPLIES]
    arrive = io[ARRIVE][replies[0]] if replies[0] < replies[1] else math.inf
    if arrive <= deadline:
        if arrive > io[CLOCK][0]:
            io[CLOCK][0] = arrive
        return 1
    if deadline > io[CLOCK][0]:
        io[CLOCK][0] = deadline
    return 0


def fake_read(io, rx):
    """Every reply that has come by now, into ``rx``: its length, or -1 for none."""
    replies, ends = io[REPLIES], io[REPLY_ENDS]
    first = replies[0]
    last = first
    while last < replies[1] and io[ARRIVE][last] <= io[CLOCK][0] and \
            ends[last + 1] - ends[first] <= rx.size:
        last += 1
    if last == first:
        return -1
    n = ends[last] - ends[first]
    rx[:n] = io[REPLY][ends[first]:ends[last]]
    replies[0] = last
    return n


def fake_write(io, data, start, nbytes):
    """``data[start:start + nbytes]`` written now (the port takes it all)."""
    n = io[WRITES][0]
    ends = io[WRITE_ENDS]
    io[WRITTEN][ends[n]:ends[n] + nbytes] = data[start:start + nbytes]
    ends[n + 1] = ends[n] + nbytes
    io[WRITE_T][n] = io[CLOCK][0]
    io[WRITES][0] = n + 1
    return nbytes


_compiled_port: list = []


def compiled_steady():
    """:func:`daemon.link.steady.run` over the fake port (compiled once a session)."""
    if not _compiled_port:
        jit = njit(nogil=True)
        _compiled_port.append(steady.compile_with(
            port_now=jit(fake_now), port_sleep=jit(fake_sleep), port_poll=jit(fake_poll),
            port_read=jit(fake_read), port_write=jit(fake_write)))
    return _compiled_port[0]


class Trace:
    """A deterministic printer on a paced wire, recording what it says (the trace):
    Marlin's line numbers and resend requests, an ok a line (an ``ok T:`` for M105),
    ``busy:`` while the G4 dwells; ``damaged``: line numbers whose first copy arrives
    damaged (a checksum error); ``lost``: line numbers whose ok is lost on the way."""

    def __init__(self, damaged=(), lost=()) -> None:
        self.damaged, self.lost = set(damaged), set(lost)
        self.to_printer_free = 0.0      # when the host's last byte reaches the printer
        self.ready = 0.0                # when the printer is done with what it has read
        self.to_host_free = 0.0         # when the printer's last byte reaches the host
        self.expected = 0               # the line number the printer expects next
        self.pending = b""
        self.replies: list[tuple[float, bytes]] = []

    def on_write(self, t: float, data: bytes) -> None:
        self.pending += data
        free = max(self.to_printer_free, t)
        while b"\n" in self.pending:
            line, _, self.pending = self.pending.partition(b"\n")
            free += (len(line) + 1) * SPB
            self._line(free, line.decode("ascii"))
        free += len(self.pending) * SPB
        self.to_printer_free = free

    def _say(self, t: float, text: bytes) -> None:
        arrive = max(self.to_host_free, t) + len(text) * SPB
        self.to_host_free = arrive
        self.replies.append((arrive, text))

    def _line(self, came: float, line: str) -> None:
        start = max(self.ready, came)
        self.ready = start + PROCESS_S
        number_text, _, rest = line[1:].partition(" ")
        number, command = int(number_text), rest.rpartition("*")[0]
        if command.startswith("M110"):
            self.expected = int(command.split("N")[1]) + 1
            self._say(self.ready, b"ok\n")
            return
        if number in self.damaged or number != self.expected:
            self.damaged.discard(number)
            why = "checksum mismatch" if number == self.expected else \
                "Line Number is not Last Line Number+1"
            self._say(self.ready, f"Error:{why}, Last Line: {self.expected - 1}\n"
                                  f"Resend: {self.expected}\nok\n".encode("ascii"))
            return
        self.expected = number + 1
        if command.startswith("G4"):
            for i in range(1, int(DWELL_S / BUSY_EVERY_S) + 1):
                self._say(self.ready + i * BUSY_EVERY_S, b"echo:busy: processing\n")
            self.ready += DWELL_S
        if number in self.lost:
            return
        self._say(self.ready, TEMPS if command.startswith("M105") else b"ok\n")

    def publish(self, io: tuple) -> None:
        """The replies recorded since the last call, into a fake port's arrays (the
        port's reader takes them from there)."""
        first, last = io[REPLIES][1], len(self.replies)
        for i in range(first, last):
            t, text = self.replies[i]
            start = io[REPLY_ENDS][i]
            io[ARRIVE][i] = t
            io[REPLY][start:start + len(text)] = np.frombuffer(text, dtype=np.uint8)
            io[REPLY_ENDS][i + 1] = start + len(text)
        io[REPLIES][1] = last


class FakeHost(PrintHost):
    """The host over the fake port: its primitives, and the compiled steady state's
    (``compiled``) over the same; ``recording``: the printer answers as it reads."""

    def __init__(self, io: tuple, *, compiled: bool, recording: Trace | None = None):
        self.io, self.compiled, self.recording = io, compiled, recording
        super().__init__("fake", SerialSettings(baud=BAUD, mode="window"))
        self.steady_statuses: list[int] = []

    def _now(self):
        return fake_now(self.io)

    def connect(self, first: str = "") -> PrinterInfo:
        self._ser = object()             # "open" (close() closes nothing)
        self.info = PrinterInfo({"FIRMWARE_NAME": "Marlin", "UART_BAUD": str(BAUD)}, {},
                                False, "marlin")
        if self.compiled:
            run = compiled_steady()

            def logged(*args):
                status = run(*args)
                self.steady_statuses.append(status)
                return status
            self._steady, self._steady_run = steady, logged
            self._steady_io, self._steady_rx = self.io, steady.rx_buffer()
        return self.info

    def close(self) -> None:
        self._ser = None

    def _write_bytes(self, data: bytes) -> int:
        self.counts.writes += 1
        fake_write(self.io, np.frombuffer(data, dtype=np.uint8), 0, len(data))
        if self.recording is not None:
            self.recording.on_write(fake_now(self.io), data)
            self.recording.publish(self.io)
        self._bytes_written += len(data)
        return len(data)

    def _sleep_until(self, t: float) -> None:
        self.counts.sleeps += 1
        fake_sleep(self.io, t)

    def _receive(self, deadline: float | None) -> bool:
        self.counts.waits += 1
        if fake_poll(self.io, math.inf if deadline is None else deadline) != 1:
            return False
        return self._receive_now()

    def _receive_now(self) -> bool:
        rx = np.zeros(4096, dtype=np.uint8)
        n = fake_read(self.io, rx)
        if n <= 0:
            return False
        self._rxbuf += rx[:n].tobytes()
        return True


def job(lines: int = 900) -> list[str]:
    """A sliced job's moves (about 30 bytes a line numbered), a G4 in the middle."""
    commands = [f"G1 X{100 + (i % 50) * 0.25:.3f} Y{100 - (i % 30) * 0.5:.3f} E{i * 0.031:.4f}"
                for i in range(lines)]
    commands.insert(lines // 2, "G4 P50")
    return commands


def drive(commands, trace: Trace, *, compiled: bool, record: bool = False):
    io = fake_io()
    if not record:
        trace.publish(io)               # the recording, as it was
    host = FakeHost(io, compiled=compiled, recording=trace if record else None)
    host.connect()
    result = host.stream(commands)
    n, ends = io[WRITES][0], io[WRITE_ENDS]
    writes = [(io[WRITE_T][i], io[WRITTEN][ends[i]:ends[i + 1]].tobytes()) for i in range(n)]
    wakes = list(zip(io[WAKE_KIND][:io[WAKES][0]].tolist(), io[WAKE_T][:io[WAKES][0]].tolist()))
    return result, writes, wakes, host


# Job lines are numbered from 2 (N1 is the barrier); the G4 is line 452.
DAMAGED = (200,)
LOST = (101, 102, 640, 641, 642, 903)


@pytest.fixture(scope="module")
def recorded():
    trace = Trace(damaged=DAMAGED, lost=LOST)
    result, writes, wakes, host = drive(job(), trace, compiled=False, record=True)
    assert result.state == DONE, result.message
    return trace, result, writes, wakes


def test_the_trace_holds_every_kind_of_answer(recorded):
    trace, result, writes, wakes = recorded
    said = b"".join(text for _, text in trace.replies)
    assert said.count(b"Resend: 200") >= 2          # the damaged line, and the echoes
    assert b"busy: processing" in said
    assert said.count(b"ok T:") >= 3                # the barrier, probes, the end
    sent = b"".join(data for _, data in writes)
    assert sent.count(b"N200 ") == 2                # sent again once
    # the lost oks were found by probes: the job is done, every line confirmed
    assert result.lines == result.lines_total == len(job())
    assert result.probes >= 2 and result.resends >= 1
    assert {kind for kind, _ in wakes} == {SLEEP, WAIT}     # coalesced wake-ups too


def test_the_general_driver_replays_the_recording(recorded):
    trace, result, writes, wakes = recorded
    again, writes2, wakes2, _ = drive(job(), trace, compiled=False)
    assert (again.state, again.lines, again.bytes) == (result.state, result.lines,
                                                       result.bytes)
    assert writes2 == writes and wakes2 == wakes


def test_the_compiled_steady_state_writes_and_wakes_as_the_general_driver(recorded):
    trace, result, writes, wakes = recorded
    both, writes2, wakes2, host = drive(job(), trace, compiled=True)
    # the compiled driver did most of it, and handed back at every kind of end
    assert host.counts.coasted_lines > 0.5 * len(job())
    ends = set(host.steady_statuses)
    assert {steady.OTHER, steady.QUIET, steady.IDLE} <= ends, ends
    assert (both.state, both.lines, both.bytes, both.resends, both.probes) == \
        (result.state, result.lines, result.bytes, result.resends, result.probes)
    first = next((i for i, (a, b) in enumerate(zip(writes2, writes)) if a != b), None)
    assert first is None and len(writes2) == len(writes), \
        f"write {first}: {writes2[first] if first is not None else ''} != " \
        f"{writes[first] if first is not None else ''}"
    first = next((i for i, (a, b) in enumerate(zip(wakes2, wakes)) if a != b), None)
    assert first is None and len(wakes2) == len(wakes), \
        f"wake-up {first}: {wakes2[first - 2:first + 2] if first else ''} != " \
        f"{wakes[first - 2:first + 2] if first else ''}"


def test_the_fake_port_is_the_hosts_port(recorded):
    # the general driver knows the port by these primitives alone: the fake host
    # replaces nothing else of the loop
    for name in ("_stream_loop", "_run_steady", "stream", "_end"):
        assert getattr(FakeHost, name) is getattr(host_module.PrintHost, name)
    assert protocol.parse_reply(TEMPS.decode().strip()).kind == protocol.OK


def test_a_finished_job_leaves_no_window_and_no_cycle_behind():
    # The job's window (its lines, history and chunks) is freed when the job ends, and
    # the host when it is let go, without the cyclic collector (the daemon's memory must
    # not wait for it): the engine holds no bound method of its host.
    trace = Trace()
    io = fake_io()
    host = FakeHost(io, compiled=False, recording=trace)
    host.connect()
    windows = []
    run = host._run

    def keep(callback):
        windows.append(weakref.ref(host._window))
        run(callback)
    host._run = keep
    enabled = gc.isenabled()
    gc.disable()
    try:
        assert host.stream(job(200)).state == DONE
        assert windows and windows[0]() is None             # the job's window: gone
        del host._run, run, keep
        ref = weakref.ref(host)
        del host
        assert ref() is None
    finally:
        if enabled:
            gc.enable()
