"""The compiled steady state (daemon.link.steady.run) on a real socket pair: what it
writes, what it takes as plain oks, and how each way out of it is reported. Its state
is the engine's records (the wire model, the silence watch, the run), its rules and
constants the engine's own (the margin after an ok is due: the wire model's)."""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from daemon.link import steady, wire as wire_rules
from daemon.link.engine import SteadyRun, record_view
from daemon.link.silence import Silence
from daemon.link.wire import RING, Wire

LINE = b"N%d G1 X101.234 Y98.765 E0.01234*71\n"
BAUD = 115200
SPB = 10.0 / BAUD                   # seconds a byte at 115200 baud


def chunk_of(n: int) -> tuple[bytes, np.ndarray]:
    lines = [LINE % (1000 + i) for i in range(n)]
    ends = np.concatenate([[0], np.cumsum([len(x) for x in lines])]).astype(np.int64)
    return b"".join(lines), ends


class State:
    """The records one call is passed (as the engine sets them up, steady_begin)."""

    def __init__(self, stop: int, until_s: float = 5.0, response_s: float = 1.0,
                 limit: int = 128, holds: int = 127) -> None:
        now = time.monotonic()
        self.wire = Wire(BAUD)
        self.silence = Silence(response_s, 1800.0, now)
        self.run = SteadyRun()
        self.run.stop, self.run.limit, self.run.holds = stop, limit, holds
        self.run.first_number, self.run.checks_numbers = 1000, True
        self.run.callback_due = self.run.slice_end = now + until_s
        self.ring = np.zeros(RING)
        self.rx = steady.rx_buffer()


@pytest.fixture(scope="module", autouse=True)
def compiled():
    steady.warm_up()        # compiled (or loaded from the cache) before any timing


@pytest.fixture
def link():
    host, printer = socket.socketpair()
    host.setblocking(False)
    wake_r, wake_w = os.pipe()
    yield host, printer, wake_r, wake_w
    for s in (host, printer):
        s.close()
    os.close(wake_r)
    os.close(wake_w)


def answer(printer: socket.socket, lines: int, replies) -> threading.Thread:
    """A printer that answers each of ``lines`` lines with ``replies(i)`` and keeps
    what it read in ``thread.read``."""
    def run():
        buf = b""
        for i in range(lines):
            while b"\n" not in buf:
                try:
                    got = printer.recv(4096)
                except OSError:
                    return
                if not got:
                    return
                buf += got
            line, _, buf = buf.partition(b"\n")
            thread.read.append(line + b"\n")
            printer.sendall(replies(i))
    thread = threading.Thread(target=run, daemon=True)
    thread.read = []
    thread.start()
    return thread


def call(link, chunk, ends, state: State) -> int:
    host, _, wake_r, _ = link
    state.io = steady.port_io(host.fileno(), wake_r)
    return steady.run(state.io,
                      np.frombuffer(chunk, dtype=np.uint8), ends, state.ring,
                      record_view(state.wire), record_view(state.silence),
                      record_view(state.run), state.rx)


def wait_for(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.01)


def test_it_streams_the_chunk_in_order_within_the_rx_buffer_on_plain_oks(link):
    chunk, ends = chunk_of(40)
    printer = answer(link[1], 40, lambda i: b"ok\n")
    state = State(40)
    status = call(link, chunk, ends, state)
    run = state.run
    # it hands back when the fill would reach the chunk's stop: the general driver's
    # fill sends the last lines (and whatever follows the stop)
    assert status == steady.IDLE and 40 - 4 <= run.s < 40
    wait_for(lambda: len(printer.read) >= run.s)
    assert b"".join(printer.read) == chunk[:ends[run.s]]     # every line once, in order
    assert run.written == ends[run.s] and run.took
    assert run.s - 4 <= run.a == run.oks <= run.s
    # never more unanswered than the RX buffer: 3 lines of 38 bytes
    assert run.most <= 128 and run.most == ends[3] - ends[0]
    assert run.writes < run.s                               # several lines a write
    # the wire model (the ring): each line's last byte leaves a line's bytes after the
    # one before, and the wire record says where it stands
    gaps = np.diff(state.ring[:run.s])
    assert np.all(gaps >= (ends[1:run.s] - ends[:run.s - 1]) * SPB - 1e-9)
    assert state.wire.sent == run.s and state.wire.free_t == pytest.approx(state.ring[run.s - 1])
    # the silence watch heard the oks (its own rule: the smoothed gap moved off its start)
    assert state.silence.last_ok == state.silence.last_rx > 0
    assert state.silence.ok_gap_s != pytest.approx(0.01)


def test_a_coalesced_wake_up_is_due_the_wire_models_margin_after_the_ok(link):
    # The one rule of the wait: the k-th line's last byte, the ok's bytes back, the
    # margin (the host's, BATCH_MARGIN_S) and the lateness. With oks that never come
    # the first sleep ends at that time, and the late oks grow the lateness.
    chunk, ends = chunk_of(20)
    state = State(20, response_s=0.2, holds=200)
    started = time.monotonic()
    call(link, chunk, ends, state)
    assert state.run.sleeps >= 1 and state.wire.batch_k >= 2
    assert state.wire.late_s == pytest.approx(wire_rules.LATE_STEP_S)   # one late wake-up
    # the due time it slept to, by the rule with the host's margin
    due = state.ring[state.wire.batch_k - 1] + wire_rules.OK_BYTES * SPB + \
        wire_rules.BATCH_MARGIN_S
    assert started < due < time.monotonic()


def test_an_answer_that_is_not_only_plain_oks_is_handed_back_unread(link):
    chunk, ends = chunk_of(20)
    reply = b"Error:checksum mismatch, Last Line: 1004\nResend: 1005\nok\n"
    printer = answer(link[1], 6, lambda i: reply if i == 5 else b"ok\n")
    state = State(20)
    status = call(link, chunk, ends, state)
    printer.join(5)
    run = state.run
    assert status == steady.OTHER
    assert state.rx[:run.nread].tobytes().endswith(reply)
    assert run.a <= 5 and run.now >= state.silence.last_rx


def test_silence_ends_at_the_silence_watchs_deadline(link):
    # a probe fits (holds): the deadline is the stall's, a quarter of the response
    # timeout here (Silence.stall_s), not a floor of its own
    chunk, ends = chunk_of(20)
    state = State(20, response_s=0.2, holds=200)
    started = time.monotonic()
    status = call(link, chunk, ends, state)
    took = time.monotonic() - started
    assert status == steady.QUIET and 0.045 < took < 2.0
    assert state.run.s == 3                              # the RX buffer's worth went out
    assert state.silence.stall_s() == pytest.approx(0.05)


def test_without_room_for_a_probe_silence_waits_for_the_response_timeout(link):
    chunk, ends = chunk_of(20)
    state = State(20, response_s=0.3)                    # 3 lines + a probe > 127 bytes
    started = time.monotonic()
    status = call(link, chunk, ends, state)
    took = time.monotonic() - started
    assert status == steady.QUIET and 0.29 < took < 2.5


def test_a_control_call_wakes_it(link):
    chunk, ends = chunk_of(20)
    state = State(20, response_s=10.0)
    threading.Timer(0.1, os.write, (link[3], b"x")).start()
    started = time.monotonic()
    status = call(link, chunk, ends, state)
    assert status == steady.CONTROL and time.monotonic() - started < 5.0


def test_the_deadline_ends_it_before_anything_is_written(link):
    chunk, ends = chunk_of(5)
    state = State(5, until_s=-1.0)
    status = call(link, chunk, ends, state)
    assert status == steady.UNTIL_DUE and state.run.written == 0


def test_a_closed_port_is_end_of_file_or_an_error(link):
    chunk, ends = chunk_of(5)
    link[1].close()
    state = State(5)
    status = call(link, chunk, ends, state)
    assert status in (steady.EOF, steady.WRITE_ERROR, steady.READ_ERROR)
    if status != steady.EOF:
        assert steady.port_errno(state.io) > 0            # the port's record says why


def test_a_write_the_port_takes_only_part_of_is_reported_with_the_rest(link):
    host, printer, _, _ = link
    host.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    chunk, ends = chunk_of(20001)                       # 760 kB: more than the buffers
    state = State(20001, limit=int(ends[20000]))        # all but the stop line fit
    status = call(link, chunk, ends, state)
    run = state.run
    assert status == steady.WRITE_SHORT
    assert 0 <= run.wstart < run.wend == ends[run.s] == ends[20000]
    got = b""
    while len(got) < run.wstart:
        got += printer.recv(1 << 20)
    assert got == chunk[:run.wstart]                    # what it wrote, and no more
