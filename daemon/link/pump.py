"""The steady state of a paced job, compiled: :func:`coast` is the inner loop of
:meth:`daemon.link.host.PrintHost._coast` in machine code.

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

The loop keeps to plain oks. Anything else (another answer, a control call on the
wake pipe, silence past the quiet floor, the caller's deadline, a short write, an
error) ends the call with a status and the state in ``ist`` / ``fst``, and the
caller, in Python, does what the general loop does, then calls again or hands back.
Every rule here is the Python loop's it replaced, with the same names: the wire
model (``done``: when each line's last byte leaves), the coalesced wait (``k`` oks
when the lines behind them keep the wire busy for the slack) and the adaptive
lateness of the oks (``late``).
"""

from __future__ import annotations

import errno
import select
import time

from gcode.compiled import ensure_cache_dir

ensure_cache_dir(__file__)

import numpy as np                  # noqa: E402
from numba import njit, types       # noqa: E402

# ist: the integer state
A, S, STOP, LIMIT, OKS, OK_WAKES, WRITTEN, MOST, SLEEPS, POLLS, WRITES, TOOK, NREAD, \
    WSTART, WEND, ERRNO = range(16)
IST_SIZE = 16
# fst: the float state and the constants of the wait
WIRE_FREE, LATE, LAST_RX, LAST_OK, UNTIL, QUIET_S, SPB, OK_S, OK_LATE_S, SLACK0_S, \
    MAX_LATE_S, NOW = range(12)
FST_SIZE = 12

# how a call ended
UNTIL_DUE = 0       # the caller's deadline
IDLE = 1            # nothing in flight, or the chunk's stop reached: the general loop's turn
CONTROL = 2         # the wake pipe is readable (or the port and the pipe both)
QUIET = 3           # no answer until the silence watch's floor
OTHER = 4           # ist[NREAD] bytes in rx that are not only plain oks (fst[NOW]: when)
EOF = 5             # the port reported data and returned none
READ_ERROR = 6      # read failed (ist[ERRNO])
WRITE_SHORT = 7     # the port took only part of a write: chunk[ist[WSTART]:ist[WEND]] is left
WRITE_ERROR = 8     # write failed (ist[ERRNO])
INTERRUPTED = 9     # ppoll was interrupted by a signal: the caller lets Python run it

# the C constants, frozen into the machine code when it compiles
_EAGAIN = errno.EAGAIN
_POLLIN = select.POLLIN
_CLOCK_MONOTONIC = time.CLOCK_MONOTONIC     # what time.monotonic reads

_read = types.ExternalFunction("read", types.intp(types.int32, types.intp, types.uintp))
_write = types.ExternalFunction("write", types.intp(types.int32, types.intp, types.uintp))
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.intp))
_ppoll = types.ExternalFunction(
    "ppoll", types.int32(types.intp, types.uintp, types.intp, types.intp))
_errno_location = types.ExternalFunction("__errno_location", types.CPointer(types.int32)())


@njit(cache=True, nogil=True)
def _monotonic(ts):
    _clock_gettime(_CLOCK_MONOTONIC, ts.ctypes.data)
    return ts[0] + ts[1] * 1e-9


@njit(cache=True, nogil=True)
def _wait(pfd, nfds, timeout_s, ts):
    """ppoll on the first ``nfds`` of ``pfd`` (fd, events | revents << 16 pairs)."""
    if timeout_s < 0.0:
        timeout_s = 0.0
    whole = int(timeout_s)
    ts[0] = whole
    ts[1] = int((timeout_s - whole) * 1e9)
    return _ppoll(pfd.ctypes.data, nfds, ts.ctypes.data, 0)


@njit(cache=True, nogil=True)
def _failed(ist):
    """After a call returned -1: whether it failed (errno in ``ist[ERRNO]``), not
    merely found the port not ready (EAGAIN)."""
    err = _errno_location()[0]
    if err == _EAGAIN:
        return False
    ist[ERRNO] = err
    return True


@njit(cache=True, nogil=True)
def _clamp(x, top):
    return 0.0 if x < 0.0 else x if x < top else top


@njit(cache=True, nogil=True)
def coast(fd, wake_fd, chunk, ends, done, rx, ist, fst, pfd, ts):
    """Stream chunk lines ``ist[S]`` .. ``ist[STOP]`` while the answers are plain oks;
    the state in and out in ``ist`` / ``fst``; returns how it ended."""
    a, s, stop, limit = ist[A], ist[S], ist[STOP], ist[LIMIT]
    oks, ok_wakes, written, most = ist[OKS], ist[OK_WAKES], ist[WRITTEN], ist[MOST]
    sleeps, polls, writes, took = ist[SLEEPS], ist[POLLS], ist[WRITES], ist[TOOK]
    wire_free, late, last_rx, last_ok = fst[WIRE_FREE], fst[LATE], fst[LAST_RX], fst[LAST_OK]
    until, quiet_s, spb = fst[UNTIL], fst[QUIET_S], fst[SPB]
    ok_s, ok_late_s, slack0_s, max_late = fst[OK_S], fst[OK_LATE_S], fst[SLACK0_S], \
        fst[MAX_LATE_S]
    base = chunk.ctypes.data
    rx_ptr, rx_size = rx.ctypes.data, rx.size
    now = 0.0
    status = IDLE
    while True:
        # What fits the RX buffer now (bisect_right of ends[a] + limit in ends[s:stop + 1]),
        # and the wait, worked out before the write.
        x = ends[a] + limit
        lo, up = s, stop + 1
        while lo < up:
            mid = (lo + up) // 2
            if x < ends[mid]:
                up = mid
            else:
                lo = mid + 1
        hi = lo - 1
        now = _monotonic(ts)
        if now >= until:
            status = UNTIL_DUE
            break
        nbytes = 0
        wstart = 0
        if hi > s:
            if wire_free < now:
                wire_free = now
            nbytes = ends[hi] - ends[s]
            wire_free += nbytes * spb
            for j in range(s, hi):
                done[j] = wire_free - (ends[hi] - ends[j + 1]) * spb
            wstart = ends[s]
            s = hi
        elif a >= s or s >= stop:
            status = IDLE
            break
        due = -1.0
        if s - a >= 3:
            slack_s = slack0_s + late
            k = 0
            while a + k + 1 < s and (ends[s] - ends[a + k + 1]) * spb >= slack_s:
                k += 1
            if k >= 2:
                due = done[a + k - 1] + ok_s + late
                if due <= now + 0.0002 or due >= last_rx + quiet_s:
                    due = -1.0      # overdue, or the silence watch may be due first
        else:
            k = 0
        if nbytes > 0:
            n = _write(fd, base + wstart, nbytes)
            written += nbytes
            writes += 1
            if ends[s] - ends[a] > most:
                most = ends[s] - ends[a]
            if n < nbytes:
                if n < 0:
                    if _failed(ist):
                        status = WRITE_ERROR
                        break
                    n = 0
                ist[WSTART] = wstart + n
                ist[WEND] = wstart + nbytes
                status = WRITE_SHORT
                break
        if due >= 0.0:
            # Sleep through the oks (a control call still wakes it).
            sleeps += 1
            pfd[0] = wake_fd
            pfd[1] = _POLLIN
            r = _wait(pfd, 1, due - _monotonic(ts), ts)
            if r > 0:
                status = CONTROL
                break
            if r < 0:
                status = INTERRUPTED
                break
            now = _monotonic(ts)
            n = _read(fd, rx_ptr, rx_size)
            if n < 0:
                if _failed(ist):
                    status = READ_ERROR
                    break
                n = 0
            if n == 0:              # the oks are late
                late = min(2.0 * late + 0.0002, max_late)
                continue
            if n < 3 * k:
                late = min(2.0 * late + 0.0002, max_late)
            else:
                late += 0.1 * (_clamp(now - due, max_late) - late)
        else:
            polls += 1
            pfd[0] = fd
            pfd[1] = _POLLIN
            pfd[2] = wake_fd
            pfd[3] = _POLLIN
            r = _wait(pfd, 2, last_rx + quiet_s - _monotonic(ts), ts)
            if r < 0:
                status = INTERRUPTED
                break
            if r == 0:
                status = QUIET
                break
            if (pfd[3] >> 16) != 0 or (pfd[1] >> 16) == 0:
                status = CONTROL
                break
            now = _monotonic(ts)
            n = _read(fd, rx_ptr, rx_size)
            if n < 0:
                if not _failed(ist):
                    continue
                status = READ_ERROR
                break
            if n == 0:
                status = EOF
                break
            # how late the oldest line's ok came after its line left
            late += 0.25 * (_clamp(now - done[a] - ok_late_s, max_late) - late)
        m = n // 3
        plain = n == 3 * m
        i = 0
        while plain and i < n:
            plain = rx[i] == 111 and rx[i + 1] == 107 and rx[i + 2] == 10     # b"ok\n"
            i += 3
        if plain:
            # m plain oks: m lines read (the silence watch hears them too)
            a += m
            oks += m
            ok_wakes += 1
            took = 1
            last_rx = now
            last_ok = now
            continue
        ist[NREAD] = n
        status = OTHER
        break
    ist[A], ist[S], ist[OKS], ist[OK_WAKES], ist[WRITTEN], ist[MOST] = \
        a, s, oks, ok_wakes, written, most
    ist[SLEEPS], ist[POLLS], ist[WRITES], ist[TOOK] = sleeps, polls, writes, took
    fst[WIRE_FREE], fst[LATE], fst[LAST_RX], fst[LAST_OK], fst[NOW] = \
        wire_free, late, last_rx, last_ok, now
    return status


def buffers() -> tuple[np.ndarray, ...]:
    """The arrays one host passes each call: rx (4096 B), ist, fst, the pollfd pairs,
    a timespec."""
    return (np.zeros(4096, dtype=np.uint8), np.zeros(IST_SIZE, dtype=np.int64),
            np.zeros(FST_SIZE, dtype=np.float64), np.zeros(4, dtype=np.int32),
            np.zeros(2, dtype=np.int64))


def warm_up() -> None:
    """Compile (or load from the cache) before a job's first line: a call that ends at
    once (its deadline has passed)."""
    rx, ist, fst, pfd, ts = buffers()
    ends = np.zeros(2, dtype=np.int64)
    ist[STOP] = 1
    fst[UNTIL] = -1.0
    coast(-1, -1, np.frombuffer(b"\0", dtype=np.uint8), ends, np.zeros(2), rx, ist, fst, pfd,
          ts)
