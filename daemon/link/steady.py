"""The compiled steady state of a paced job: :func:`run` drives the link's state machine
(:class:`daemon.link.engine.LinkEngine`) in machine code while the answers are plain oks.

On a paced link the host wakes about once for every two lines (Marlin's 128-byte RX
buffer holds three sliced-job lines, and it waits for two oks at once). What a
wake-up costs is the kernel's (the sleep, a ``read``, a ``write``) plus the host's
own work in between. Written in Python that work was a few dozen bytecodes, but run
once a wake-up on cold caches it cost 30-40 us, as much as the system calls
themselves at 250000 baud. Here it is a few hundred machine instructions, and the
loop calls ``ppoll``, ``read``, ``write`` and ``clock_gettime`` directly.

Why numba: it is already the project's compiler for inner loops (``gcode.kernels``),
it caches the machine code next to the sources, and with ``nogil`` the loop sleeps
without holding the interpreter, so the daemon's other threads run meanwhile. The
libc functions are declared as external symbols (``types.ExternalFunction``), which
keeps the function cacheable (a ctypes pointer would not be).

One engine, two drivers. An iteration here is the general driver's
(:meth:`daemon.link.host.PrintHost._stream_loop`) in the steady state: what fits the
RX buffer from the chunk the window formatted ahead, the wait worked out before the
write (:func:`daemon.link.wire.wait_plan` over the silence watch's deadline), one
write, a sleep or a wait on the port, the plain oks taken. The state is the engine's,
in place: the silence watch and the wire model are records (numpy views of the
engine's ``ctypes`` structures), and every rule is the engine's own function
(``RULES`` of ``silence``, ``wire`` and ``window``), compiled here, not written again:
a pacing constant lives once, in its module. Anything else ends the call with a
status, where the general driver goes on as if it had run that far itself: another
answer (``OTHER``: the bytes in ``rx``), the fill reaching the chunk's stop or a line
that goes alone (``IDLE``), a wait that reached its deadline (``QUIET``), a control
call on the wake pipe, the caller's deadline, a short write, an error.

The port is five primitives (:func:`port_now`, :func:`port_write`, :func:`port_sleep`,
:func:`port_poll`, :func:`port_read`); :func:`compile_with` compiles the same loop
over other ones (a test's fake clock and port: ``tests/link/test_link_replay.py``).

numba caches a function's machine code by its own file only (callees in other files
are not looked at), so :func:`warm_up` drops the cache when a rule's module changed
(:data:`_RULES_DIGEST`), else an edited constant would go on running in the old copy.
"""

from __future__ import annotations

import errno
import hashlib
import select
import time
import types as _pytypes

from gcode.compiled import ensure_cache_dir

ensure_cache_dir(__file__)

import numpy as np                  # noqa: E402
from numba import njit, types       # noqa: E402
from numba.extending import register_jitable  # noqa: E402

from daemon.link import silence as _silence, window as _window, wire as _wire  # noqa: E402
from daemon.link.silence import deadline_of, heard_at  # noqa: E402
from daemon.link.window import can_sync_at  # noqa: E402
from daemon.link.wire import OK_BYTES, PLAIN_OK, late_after_answer, late_after_sleep, \
    note_write, wait_plan  # noqa: E402

for _rule in (*_silence.RULES, *_window.RULES, *_wire.RULES):
    register_jitable(_rule)     # the plain function, compiled where this code calls it

# how a call ended
UNTIL_DUE = 0       # the caller's deadline, or the slice's end
IDLE = 1            # the fill reaches the chunk's stop, or a line goes alone: the general driver's
CONTROL = 2         # the wake pipe is readable (or the port and the pipe both)
QUIET = 3           # a wait on the port reached its deadline: the general driver's quiet()
OTHER = 4           # run.nread bytes in rx that are not only plain oks (run.now: when)
EOF = 5             # the port reported data and returned none
READ_ERROR = 6      # read failed (the errno in the port's record)
WRITE_SHORT = 7     # the port took only part of a write: chunk[run.wstart:run.wend] is left
WRITE_ERROR = 8     # write failed (the errno in the port's record)
INTERRUPTED = 9     # ppoll was interrupted by a signal: the caller lets Python run it

# what the port primitives answer
READY = 1           # port_poll: the port is readable
WOKEN = 2           # port_poll, port_sleep: the wake pipe is readable
SIGNAL = -1         # port_poll, port_sleep: interrupted
NOT_READY = -1      # port_read: nothing to read (EAGAIN)
FAILED = -2         # port_read, port_write: failed (the errno in the port's record)

_O, _K, _NL = PLAIN_OK      # its bytes' codes

# the C constants, frozen into the machine code when it compiles
_EAGAIN = errno.EAGAIN
_POLLIN = select.POLLIN
_CLOCK_MONOTONIC = time.CLOCK_MONOTONIC     # what time.monotonic reads
_NS = 1e-9                                  # a nanosecond
_NS_PER_S = 1_000_000_000
_FOREVER_S = 1e9                            # a timeout this long: none (a NULL timespec)

_read = types.ExternalFunction("read", types.intp(types.int32, types.intp, types.uintp))
_write = types.ExternalFunction("write", types.intp(types.int32, types.intp, types.uintp))
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.intp))
_ppoll = types.ExternalFunction(
    "ppoll", types.int32(types.intp, types.uintp, types.intp, types.intp))
_errno_location = types.ExternalFunction("__errno_location", types.CPointer(types.int32)())

# The real port: its record, the pollfd pairs (fd, events | revents << 16), a timespec.
PORT = np.dtype([("fd", np.int64), ("wake_fd", np.int64), ("canonical", np.bool_),
                 ("errno", np.int64)], align=True)


def port_io(fd: int, wake_fd: int, canonical: bool = False) -> tuple:
    """The real port's primitives' argument: the port's descriptor and the wake pipe's
    (``canonical``: the port is in line mode, a read takes a line)."""
    rec = np.zeros(1, dtype=PORT)
    rec[0]["fd"], rec[0]["wake_fd"], rec[0]["canonical"] = fd, wake_fd, canonical
    return rec, np.zeros(4, dtype=np.int32), np.zeros(2, dtype=np.int64)


def port_errno(io) -> int:
    """Why the real port's last call failed (after READ_ERROR, WRITE_ERROR)."""
    return int(io[0][0]["errno"])


@njit(cache=True, nogil=True)
def port_now(io):
    """The monotonic clock (what ``time.monotonic`` reads)."""
    ts = io[2]
    _clock_gettime(_CLOCK_MONOTONIC, ts.ctypes.data)
    return ts[0] + ts[1] * _NS


@njit(cache=True, nogil=True)
def _failed(io):
    """After a call returned -1: whether it failed (errno in the port's record), not
    merely found the port not ready (EAGAIN)."""
    err = _errno_location()[0]
    if err == _EAGAIN:
        return False
    io[0][0].errno = err
    return True


@njit(cache=True, nogil=True)
def _ppoll_until(io, nfds, until):
    ts = io[2]
    timeout_s = until - port_now(io)
    if timeout_s < 0.0:
        timeout_s = 0.0
    if timeout_s >= _FOREVER_S:
        return _ppoll(io[1].ctypes.data, nfds, 0, 0)
    whole = int(timeout_s)
    ts[0] = whole
    ts[1] = int((timeout_s - whole) * _NS_PER_S)
    return _ppoll(io[1].ctypes.data, nfds, ts.ctypes.data, 0)


@njit(cache=True, nogil=True)
def port_sleep(io, until):
    """Sleep until ``until``, woken early by a control call only: 0, :data:`WOKEN` or
    :data:`SIGNAL`."""
    pfd = io[1]
    pfd[0] = io[0][0].wake_fd
    pfd[1] = _POLLIN
    r = _ppoll_until(io, 1, until)
    return WOKEN if r > 0 else SIGNAL if r < 0 else 0


@njit(cache=True, nogil=True)
def port_poll(io, deadline):
    """Wait for input until ``deadline``: 0 at the deadline, :data:`READY`,
    :data:`WOKEN` (a control call) or :data:`SIGNAL`."""
    pfd = io[1]
    pfd[0] = io[0][0].fd
    pfd[1] = _POLLIN
    pfd[2] = io[0][0].wake_fd
    pfd[3] = _POLLIN
    r = _ppoll_until(io, 2, deadline)
    if r < 0:
        return SIGNAL
    if r == 0:
        return 0
    if (pfd[3] >> 16) != 0 or (pfd[1] >> 16) == 0:
        return WOKEN
    return READY


@njit(cache=True, nogil=True)
def port_read(io, rx):
    """What has come, into ``rx``: its length, :data:`NOT_READY` or :data:`FAILED`. In
    line mode a read takes a line, so it reads on while whole lines are there."""
    fd = io[0][0].fd
    n = _read(fd, rx.ctypes.data, rx.size)
    if n < 0:
        return FAILED if _failed(io) else NOT_READY
    while io[0][0].canonical and 0 < n < rx.size:
        more = _read(fd, rx.ctypes.data + n, rx.size - n)
        if more <= 0:
            break
        n += more
    return n


@njit(cache=True, nogil=True)
def port_write(io, data, start, nbytes):
    """``data[start:start + nbytes]`` written: how much the port took, or :data:`FAILED`."""
    n = _write(io[0][0].fd, data.ctypes.data + start, nbytes)
    if n < 0:
        return FAILED if _failed(io) else 0
    return n


@njit(cache=True, nogil=True)
def _fits_up_to(ends, x, lo, hi):
    """bisect_right of ``x`` in ``ends[lo:hi]``, less one: the last line end at most ``x``."""
    while lo < hi:
        mid = (lo + hi) // 2
        if x < ends[mid]:
            hi = mid
        else:
            lo = mid + 1
    return lo - 1


@njit(cache=True, nogil=True)
def _plain_oks(rx, n):
    """``rx[:n]`` is ``ok\\n`` repeated: how many; -1 when it is anything else."""
    m = n // OK_BYTES
    if n != OK_BYTES * m:
        return -1
    for i in range(0, n, OK_BYTES):
        if rx[i] != _O or rx[i + 1] != _K or rx[i + 2] != _NL:
            return -1
    return m


def _run(io, chunk, ends, ring, wire_a, silence_a, run_a, rx):
    """Stream chunk lines ``run.s`` .. ``run.stop - 1`` while the answers are plain oks;
    returns how it ended (the state in the records)."""
    wire, silence, run = wire_a[0], silence_a[0], run_a[0]
    a, s, stop, seq0 = run.a, run.s, run.stop, run.seq0
    status = IDLE
    while True:
        now = port_now(io)
        if now >= run.callback_due or now >= run.slice_end:
            status = UNTIL_DUE
            break
        # What fits the RX buffer now: the window's limit after the oldest line unread.
        hi = _fits_up_to(ends, ends[a] + run.limit, s, stop + 1)
        if hi == stop or (hi == s and a >= s):
            status = IDLE       # the general driver's fill goes past the stop (or alone)
            break
        nbytes = ends[hi] - ends[s]
        wstart = ends[s]
        if hi > s:
            note_write(wire, ring, ends, s, hi, seq0, now)
            s = hi
        # The wait, worked out before the write (the window's facts, in the steady state:
        # nothing blocks, nothing is sent again).
        inflight = ends[s] - ends[a]
        fits = can_sync_at(True, inflight, run.first_number + s, run.holds, run.loss_seen,
                           run.checks_numbers)
        due, deadline = wait_plan(wire, ring, ends, a, s, seq0, now, True,
                                  deadline_of(silence, s - a, 0, fits, False),
                                  run.callback_due)
        if nbytes > 0:
            n = port_write(io, chunk, wstart, nbytes)
            run.written += nbytes
            run.writes += 1
            if inflight > run.most:
                run.most = inflight
            if n < nbytes:
                if n < 0:
                    status = WRITE_ERROR
                    break
                run.wstart = wstart + n
                run.wend = wstart + nbytes
                status = WRITE_SHORT
                break
        if due >= 0.0:
            # Sleep through the oks (a control call still wakes it), then take what came.
            run.sleeps += 1
            r = port_sleep(io, due)
            if r != 0:
                status = CONTROL if r == WOKEN else INTERRUPTED
                break
        else:
            run.waits += 1
            r = port_poll(io, deadline)
            if r != READY:
                status = QUIET if r == 0 else CONTROL if r == WOKEN else INTERRUPTED
                break
        now = port_now(io)
        n = port_read(io, rx)
        if n == FAILED:
            status = READ_ERROR
            break
        if due >= 0.0:
            if n < 0:
                n = 0
            late_after_sleep(wire, n, now - due)
            if n == 0:
                continue
        else:
            if n == NOT_READY:
                continue
            if n == 0:
                status = EOF
                break
            late_after_answer(wire, ring, a + seq0, now)
        m = _plain_oks(rx, n)
        if m > 0:
            # m plain oks: m lines read (the silence watch hears them too)
            a += m
            run.oks += m
            run.took = True
            heard_at(silence, now, True, True, m)
            continue
        run.nread = n
        run.now = now
        status = OTHER
        break
    run.a = a
    run.s = s
    return status


run = njit(cache=True, nogil=True)(_run)


def compile_with(**primitives):
    """The same loop (:func:`run`) over other port primitives (``port_now=...``, compiled
    functions of the same signatures), compiled anew and not cached: a test's fake clock
    and port."""
    unknown = set(primitives) - {"port_now", "port_sleep", "port_poll", "port_read",
                                 "port_write"}
    if unknown:
        raise ValueError(f"not a port primitive: {sorted(unknown)}")
    scope = dict(globals())
    scope.update(primitives)
    clone = _pytypes.FunctionType(_run.__code__, scope, "_run", _run.__defaults__,
                                  _run.__closure__)
    return njit(nogil=True)(clone)


# What the cached machine code was built from: the rules' modules (numba looks at this
# file only).
_RULES_DIGEST = int.from_bytes(hashlib.sha256(b"".join(
    open(module.__file__, "rb").read() for module in (_silence, _window, _wire))
).digest()[:7], "little")


@njit(cache=True)
def _built_from():
    return _RULES_DIGEST


_CACHED = (_built_from, run, port_now, _failed, _ppoll_until, port_sleep, port_poll, port_read,
           port_write, _fits_up_to, _plain_oks)


def warm_up() -> None:
    """Compile (or load from the cache) before a job's first line: a call that ends at
    once (its deadline has passed). A cache built from other rules is dropped first."""
    if _built_from() != _RULES_DIGEST:
        for dispatcher in _CACHED:
            dispatcher.recompile()
    from daemon.link.engine import SteadyRun, record_view
    from daemon.link.silence import Silence
    from daemon.link.wire import RING, Wire
    runs = SteadyRun()
    runs.stop, runs.callback_due, runs.slice_end = 1, -1.0, -1.0
    run(port_io(-1, -1), np.frombuffer(b"\0", dtype=np.uint8), np.zeros(2, dtype=np.int64),
        np.zeros(RING), record_view(Wire(115200)), record_view(Silence(1.0, 1.0, 0.0)),
        record_view(runs), rx_buffer())


def rx_buffer() -> np.ndarray:
    """The receive buffer a host passes (4096 bytes)."""
    return np.zeros(4096, dtype=np.uint8)
