"""The compiled steady state (daemon.link.pump.coast) on a real socket pair: what it
writes, what it takes as plain oks, and how each way out of it is reported."""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from daemon.link import pump

LINE = b"N%d G1 X101.234 Y98.765 E0.01234*71\n"
SPB = 10.0 / 115200                 # seconds a byte at 115200 baud


def chunk_of(n: int) -> tuple[bytes, np.ndarray]:
    lines = [LINE % (1000 + i) for i in range(n)]
    ends = np.concatenate([[0], np.cumsum([len(x) for x in lines])]).astype(np.int64)
    return b"".join(lines), ends


def start_state(stop: int, until_s: float = 5.0, quiet_s: float = 1.0,
                limit: int = 128):
    rx, ist, fst, pfd, ts = pump.buffers()
    ist[pump.STOP], ist[pump.LIMIT] = stop, limit
    now = time.monotonic()
    fst[pump.LAST_RX] = fst[pump.LAST_OK] = now
    fst[pump.UNTIL], fst[pump.QUIET_S], fst[pump.SPB] = now + until_s, quiet_s, SPB
    fst[pump.OK_S], fst[pump.OK_LATE_S] = 3 * SPB + 0.0003, 3 * SPB
    fst[pump.SLACK0_S], fst[pump.MAX_LATE_S] = 24 * SPB, 0.005
    return rx, ist, fst, pfd, ts


@pytest.fixture(scope="module", autouse=True)
def compiled():
    pump.warm_up()          # compiled (or loaded from the cache) before any timing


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
                got = printer.recv(4096)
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


def call(link, chunk, ends, state, done=None):
    host, _, wake_r, _ = link
    rx, ist, fst, pfd, ts = state
    done = np.zeros(len(ends)) if done is None else done
    status = pump.coast(host.fileno(), wake_r, np.frombuffer(chunk, dtype=np.uint8), ends,
                        done, rx, ist, fst, pfd, ts)
    return status, done


def test_it_streams_the_chunk_in_order_within_the_rx_buffer_on_plain_oks(link):
    chunk, ends = chunk_of(40)
    printer = answer(link[1], 40, lambda i: b"ok\n")
    state = start_state(40)
    status, done = call(link, chunk, ends, state)
    rx, ist, fst, _, _ = state
    # it stops once the last line is written: the general loop takes the last oks
    assert status == pump.IDLE and ist[pump.S] == 40
    printer.join(5)
    assert b"".join(printer.read) == chunk              # every line once, in order
    assert ist[pump.WRITTEN] == len(chunk) and ist[pump.TOOK] == 1
    assert 40 - 3 <= ist[pump.A] == ist[pump.OKS] <= 40
    # never more unanswered than the RX buffer: 3 lines of 38 bytes
    assert ist[pump.MOST] <= 128 and ist[pump.MOST] == ends[3] - ends[0]
    assert ist[pump.WRITES] < 40                        # several lines a write
    # the wire model: each line's last byte leaves a line's bytes after the one before
    gaps = np.diff(done[:40])
    assert np.all(gaps >= (ends[1:40] - ends[:39]) * SPB - 1e-9)


def test_an_answer_that_is_not_only_plain_oks_is_handed_back_unread(link):
    chunk, ends = chunk_of(20)
    reply = b"Error:checksum mismatch, Last Line: 1004\nResend: 1005\nok\n"
    printer = answer(link[1], 6, lambda i: reply if i == 5 else b"ok\n")
    state = start_state(20)
    status, _ = call(link, chunk, ends, state)
    rx, ist, fst, _, _ = state
    printer.join(5)
    assert status == pump.OTHER
    assert rx[:ist[pump.NREAD]].tobytes().endswith(reply)
    assert ist[pump.A] <= 5 and fst[pump.NOW] >= fst[pump.LAST_RX]


def test_silence_ends_at_the_quiet_floor(link):
    chunk, ends = chunk_of(20)
    state = start_state(20, quiet_s=0.05)
    started = time.monotonic()
    status, _ = call(link, chunk, ends, state)
    took = time.monotonic() - started
    assert status == pump.QUIET and 0.04 < took < 2.0
    assert state[1][pump.S] == 3                        # the RX buffer's worth went out


def test_a_control_call_wakes_it(link):
    chunk, ends = chunk_of(20)
    state = start_state(20, quiet_s=10.0)
    threading.Timer(0.1, os.write, (link[3], b"x")).start()
    started = time.monotonic()
    status, _ = call(link, chunk, ends, state)
    assert status == pump.CONTROL and time.monotonic() - started < 5.0


def test_the_deadline_ends_it_before_anything_is_written(link):
    chunk, ends = chunk_of(5)
    state = start_state(5, until_s=-1.0)
    status, _ = call(link, chunk, ends, state)
    assert status == pump.UNTIL_DUE and state[1][pump.WRITTEN] == 0


def test_a_closed_port_is_end_of_file_or_an_error(link):
    chunk, ends = chunk_of(5)
    link[1].close()
    state = start_state(5)
    status, _ = call(link, chunk, ends, state)
    assert status in (pump.EOF, pump.WRITE_ERROR, pump.READ_ERROR)
    if status != pump.EOF:
        assert state[1][pump.ERRNO] > 0


def test_a_write_the_port_takes_only_part_of_is_reported_with_the_rest(link):
    host, printer, _, _ = link
    host.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    chunk, ends = chunk_of(20000)                       # 760 kB: more than the buffers
    state = start_state(20000, limit=1 << 30)
    status, _ = call(link, chunk, ends, state)
    ist = state[1]
    assert status == pump.WRITE_SHORT
    assert 0 <= ist[pump.WSTART] < ist[pump.WEND] == ends[ist[pump.S]] == len(chunk)
    got = b""
    while len(got) < ist[pump.WSTART]:
        got += printer.recv(1 << 20)
    assert got == chunk[:ist[pump.WSTART]]              # what it wrote, and no more
