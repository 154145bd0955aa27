"""When quiet on the line means a lost ``ok`` or a printer that has stopped.

Part of the link's state machine (:class:`daemon.link.engine.LinkEngine`, with
:class:`daemon.link.window.Window` and the wire model): what was last heard and when,
and what to do about a silence. No I/O and no clock: the engine passes ``now`` and
its window, and does what :meth:`Silence.on_quiet` answers.

- Nothing heard for the limit (``response_timeout_s``; ``blocking_timeout_s``
  while a blocking command is in flight) is a timeout: the first is answered
  by a probe (:data:`PROBE`), the second by another
  (:data:`RESEND`, named for what it once was), the third ends the job (:data:`GIVE_UP`). Anything that
  proves the printer reads resets the count.
- A stall: quiet for :meth:`Silence.stall_s` (:data:`STALL_GAPS` times the smoothed
  gap between oks, at least :data:`STALL_MIN_S`, at most a quarter of the response
  timeout, doubling with each stall probe until an ok comes) while a probe fits the
  window looks like a lost ok: :data:`STALL_PROBE`.
- A blocking command may be silent, but so is one whose ok was lost: one probe
  (:data:`WAIT_PROBE`) after ``response_timeout_s`` when a sync may go
  (:meth:`daemon.link.window.Window.can_sync`); it is answered after the wait
  ends, or at once if it already has.
"""

from __future__ import annotations

import ctypes
import math

PROBE, RESEND, GIVE_UP = "probe", "resend", "give-up"       # the timeout steps
STALL_PROBE, WAIT_PROBE = "stall-probe", "wait-probe"
TIMEOUT_STEPS = (PROBE, RESEND, GIVE_UP)

OK_GAP_S = 0.01             # the smoothed gap between oks at the start
OK_GAP_GAIN = 0.05          # how much of each new gap it takes
MAX_GAP_S = 1.0             # a longer gap counts as this
STALL_GAPS = 20             # a stall: quiet for this many gaps...
STALL_MIN_S = 0.01          # ...at least this long...
STALL_SHARE = 4             # ...at most this fraction (a quarter) of the response timeout
MAX_STALL_LEVEL = 16        # the stall limit doubles per probe, this many times at most
INF = math.inf              # no deadline


class Silence(ctypes.Structure):
    """The silence watch's state: a record with named fields (a ``ctypes`` structure,
    read as attributes here and as a numpy record over the same memory by the compiled
    steady state, :mod:`daemon.link.steady`), its rules the functions below."""

    _fields_ = [
        ("response_timeout_s", ctypes.c_double),
        ("blocking_timeout_s", ctypes.c_double),
        ("last_rx", ctypes.c_double),       # the last line that proves the printer reads
        ("last_ok", ctypes.c_double),
        ("ok_gap_s", ctypes.c_double),      # smoothed time between oks
        ("stall_level", ctypes.c_int64),    # stall probes since the last ok
        ("step", ctypes.c_int64),           # timeout steps since a line was heard
    ]

    def __init__(self, response_timeout_s: float, blocking_timeout_s: float,
                 now: float) -> None:
        """``now``: the start, as if a line was heard then."""
        super().__init__(response_timeout_s, blocking_timeout_s, now, now, OK_GAP_S, 0, 0)

    def heard(self, now: float, *, proves: bool = True, ok: bool = False,
              oks: int = 1) -> None:
        """A line came; ``proves``: it shows the printer reads (an autoreport does
        not, unless a blocking command runs); ``ok``: it was an ok (``oks`` of
        them, read at once)."""
        heard_at(self, now, proves, ok, oks)

    def limit_s(self, window) -> float:
        return limit_s_of(self, window.blocking)

    def stall_s(self) -> float:
        """Quiet this long with lines in flight looks like a lost ok (doubling per probe)."""
        return stall_s_of(self)

    def deadline(self, window) -> float | None:
        """When :meth:`on_quiet` next has something to do; None with nothing in flight."""
        deadline = self.deadline_s(window)
        return None if deadline == INF else deadline

    def deadline_s(self, window) -> float:
        """:meth:`deadline`, :data:`INF` for none."""
        unanswered = window.unanswered
        if not unanswered:
            return INF
        blocking = window.blocking
        fits, wait_probe = self._probes_may(window, blocking)
        return deadline_of(self, unanswered, blocking, fits, wait_probe)

    def on_quiet(self, now: float, window) -> str | None:
        """Nothing came before the deadline: what to do (None: keep waiting)."""
        if not window.unanswered:
            return None
        quiet = now - self.last_rx
        if quiet >= self.limit_s(window):
            self.step += 1
            self.last_rx = now
            return TIMEOUT_STEPS[min(self.step, 3) - 1]
        fits, wait_probe = self._probes_may(window, window.blocking)
        if fits and quiet >= self.stall_s():
            self.stall_level += 1
            return STALL_PROBE
        if wait_probe and quiet >= self.response_timeout_s:
            return WAIT_PROBE
        return None

    @staticmethod
    def _probes_may(window, blocking: int) -> tuple[bool, bool]:
        """Whether a stall probe may go (a sync fits, nothing blocks), and whether a
        blocking wait's one probe may (none out yet, a sync may go); ``blocking``: the
        window's blocking commands in flight."""
        return (not blocking and window.can_sync(),
                bool(blocking) and not window.probes_out and window.can_sync())


# The rules, written once: the methods above call them, and the compiled steady state
# calls the same functions compiled (numbers and the record only).
def heard_at(st, now, proves, ok, oks):
    """:meth:`Silence.heard`."""
    if proves:
        st.last_rx = now
        st.step = 0
    if ok:
        st.stall_level = 0
        gap = (now - st.last_ok) / oks
        st.last_ok = now
        st.ok_gap_s += OK_GAP_GAIN * (min(gap, MAX_GAP_S) - st.ok_gap_s)


def limit_s_of(st, blocking):
    """The silence that is a timeout: the blocking limit while a blocking command is in
    flight."""
    return st.blocking_timeout_s if blocking else st.response_timeout_s


def stall_s_of(st):
    """:meth:`Silence.stall_s`: ``STALL_GAPS`` smoothed gaps between oks, at least
    ``STALL_MIN_S``, at most a ``STALL_SHARE``-th of the response timeout, doubled per
    stall probe."""
    base = min(st.response_timeout_s / STALL_SHARE, max(STALL_MIN_S, STALL_GAPS * st.ok_gap_s))
    return base * (2 ** min(st.stall_level, MAX_STALL_LEVEL))


def deadline_of(st, unanswered, blocking, sync_fits, wait_probe):
    """When the silence watch next has something to do (:data:`INF`: never), given what
    the window says: ``unanswered`` sends, ``blocking`` commands among them, whether a
    sync fits (``sync_fits``: a stall probe may go) and whether a blocking wait's one
    probe may go (``wait_probe``)."""
    if unanswered <= 0:
        return INF
    deadline = st.last_rx + limit_s_of(st, blocking)
    if sync_fits:
        deadline = min(deadline, st.last_rx + stall_s_of(st))
    elif wait_probe:
        deadline = min(deadline, st.last_rx + st.response_timeout_s)
    return deadline


# What the compiled steady state compiles (daemon.link.steady).
RULES = (heard_at, limit_s_of, stall_s_of, deadline_of)
