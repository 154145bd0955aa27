"""The wire and the coalesced wake-ups of a paced link: a model, no I/O, no clock.

On a paced link (a real serial port, or the virtual printer with ``--baud``) every ok
frees room for one line, so waking for each costs a wake-up a line. This model keeps
when each send's last byte leaves (the wire takes bytes in order at the baud, from when
it is free: a wire is never faster than its baud, so the model can only be early, never
late), and the host sleeps, not watching the port, through the oks of the oldest ``k``
lines in flight (k >= 2, as many as allow) while the lines behind them keep the wire
busy for the slack, then takes them all in one wake-up: one wake-up for ``k`` lines
(:func:`wake_due`). How late the printer's oks have lately been (``late_s``) lengthens
the wait and the slack: oks that are late (fewer came) double it, up to
:data:`BATCH_MAX_LATE_S`; a host that wakes late adds its own lateness; wake-ups on time
shrink it again. A printer slower than the wire so turns the coalescing off by itself.

The state is :class:`Wire`, a record with named fields (a ``ctypes`` structure: the
general driver, :class:`daemon.link.host.PrintHost`, reads its fields as attributes; the
compiled steady state, :mod:`daemon.link.steady`, as a numpy record over the same
memory), and a ring of the sends' times. Every rule is a function here, written once:
the general driver calls it as Python, the compiled steady state calls the same function
compiled by numba (so it uses only numbers, the record and arrays: ``cum`` is a running
byte count, the window's ``cum_bytes`` or the steady state's chunk ``ends``, whose index
``i`` is send ``i + seq0``).
"""

from __future__ import annotations

import ctypes
import math

# The slack: sleep through the oks of the oldest lines in flight while the lines behind
# them keep the wire busy this long...
BATCH_SLACK_S = 0.002
# ...but at most the wire time of this many bytes (two thirds of a sliced job's numbered
# line), so that a fast link (250000 baud: 1.5 ms a line) still coalesces.
BATCH_SLACK_BYTES = 24
# How long after its due time an ok is looked for: the printer's own delay in answering.
# 1 ms, not 0.3: with the steady state compiled the host wakes on time, and the virtual
# printer's oks came 0.3-0.6 ms after their bytes often enough that a wake-up found one
# of two oks (a second wake-up for it) 10-50 % of the time at 250000 baud.
BATCH_MARGIN_S = 0.001
BATCH_MAX_LATE_S = 0.005     # the most lateness the wait allows for
MIN_SLEEP_S = 0.0002         # a wait due sooner than this is not slept: the port's instead
LATE_GROWTH = 2.0            # oks that were late: the lateness doubles...
LATE_STEP_S = 0.0002         # ...and grows by this
ANSWER_GAIN = 0.25           # an answer that woke a wait on the port: its lateness, smoothed
WAKE_GAIN = 0.1              # a coalesced wake-up on time: how late the host itself woke
PLAIN_OK = b"ok\n"            # the printer's plain ok (most answers)...
OK_BYTES = len(PLAIN_OK)     # ...and its bytes back on the wire
RING = 4096                  # sends whose times are kept (a power of two)
_MASK = RING - 1
NONE = -1.0                  # no time (no wake-up due, a send not kept)
INF = math.inf               # no deadline


class Wire(ctypes.Structure):
    """The wire model's state (one job's, on a paced link)."""

    _fields_ = [
        ("spb", ctypes.c_double),       # seconds a byte takes on the wire (10 bits at the baud)
        ("slack_s", ctypes.c_double),   # the slack before lateness (BATCH_SLACK_S or _BYTES)
        ("late_s", ctypes.c_double),    # how late the printer's oks have been lately
        ("free_t", ctypes.c_double),    # when the last byte written leaves (monotonic)
        ("sent", ctypes.c_int64),       # sends noted (the ring holds the last RING of them)
        ("batch_k", ctypes.c_int64),    # the oks the coalesced wait is for
    ]

    def __init__(self, baud: int = 0) -> None:
        spb = 10.0 / baud if baud else 0.0
        super().__init__(spb, min(BATCH_SLACK_S, BATCH_SLACK_BYTES * spb), 0.0, 0.0, 0, 0)


def note_write(st, ring, cum, first, end, seq0, now):
    """Sends ``first .. end - 1`` (their bytes ``cum[first:end + 1]``) written at ``now``:
    when each one's last byte leaves."""
    spb = st.spb
    free = st.free_t
    if free < now:
        free = now
    top = cum[end]
    free += (top - cum[first]) * spb
    st.free_t = free
    for i in range(first, end):
        ring[(i + seq0) & _MASK] = free - (top - cum[i + 1]) * spb
    st.sent = end + seq0


def done_at(st, ring, seq):
    """When send ``seq``'s last byte left; :data:`NONE` when not written yet or no longer
    kept."""
    if seq >= st.sent or seq < 0 or seq < st.sent - RING:
        return NONE
    return ring[seq & _MASK]


def wake_due(st, ring, cum, start, sent, seq0, now):
    """When a coalesced wake-up is due for the oks of the oldest ``k`` of the sends
    ``start .. sent - 1`` in flight (the ``k``-th's last byte on the wire, the ok's bytes
    back, :data:`BATCH_MARGIN_S` and the lateness), ``k`` (:attr:`Wire.batch_k`) as many
    as leave the wire busy for the slack behind them, at least 2; :data:`NONE` when there
    is none (the wire too short behind, the send not kept, the ok overdue). The caller
    knows that no static read proof and no blocking command is in flight."""
    if sent - start < 3:
        return NONE
    spb = st.spb
    total = cum[sent]
    slack_s = st.slack_s + st.late_s
    k = 0
    while start + k + 1 < sent and (total - cum[start + k + 1]) * spb >= slack_s:
        k += 1
    if k < 2:
        return NONE
    done = done_at(st, ring, start + k - 1 + seq0)
    if done < 0.0:
        return NONE
    st.batch_k = k
    due = done + OK_BYTES * spb + BATCH_MARGIN_S + st.late_s
    return due if due > now + MIN_SLEEP_S else NONE


def wait_plan(st, ring, cum, start, sent, seq0, now, coalesce, deadline, until):
    """What to do after the write: ``(due, deadline)``. ``due`` >= 0: sleep until then
    (:func:`wake_due`, with ``coalesce``), else wait for the port until ``deadline``, the
    silence watch's (:data:`INF`: none) or the caller's ``until`` if sooner; a wake-up due
    at or after the deadline is not slept."""
    due = wake_due(st, ring, cum, start, sent, seq0, now) if coalesce else NONE
    if until < deadline:
        deadline = until
    if due >= deadline:
        due = NONE
    return due, deadline


def late_after_answer(st, ring, seq, now):
    """An answer woke a wait on the port at ``now``: how late it came after send ``seq``
    (the oldest unanswered) left, for :func:`wake_due`'s wait."""
    done = done_at(st, ring, seq)
    if done < 0.0:
        return
    late = min(max(now - done - OK_BYTES * st.spb, 0.0), BATCH_MAX_LATE_S)
    st.late_s += ANSWER_GAIN * (late - st.late_s)


def late_after_sleep(st, nbytes, over_s):
    """After a coalesced wake-up: were the oks it waited for late (fewer came: less than
    the :attr:`Wire.batch_k` plain oks' bytes in the ``nbytes`` read; an ``ok T:`` is
    longer), and how late did the host itself wake (``over_s``, a busy machine)? Either
    makes the wait longer, up to :data:`BATCH_MAX_LATE_S`, and the wire kept busy behind
    it as much longer (at worst too long to coalesce: a wake-up an ok, as without);
    wake-ups on time shorten it again."""
    if nbytes < OK_BYTES * st.batch_k:
        st.late_s = min(LATE_GROWTH * st.late_s + LATE_STEP_S, BATCH_MAX_LATE_S)
    else:
        st.late_s += WAKE_GAIN * (min(max(over_s, 0.0), BATCH_MAX_LATE_S) - st.late_s)


# What the compiled steady state compiles (daemon.link.steady): every rule above.
RULES = (note_write, done_at, wake_due, wait_plan, late_after_answer, late_after_sleep)
