"""When quiet on the line means a lost ``ok`` or a printer that has stopped.

The host's other state machine beside :class:`daemon.link.window.Window`: what
was last heard and when, and what to do about a silence. No I/O and no clock:
the host passes ``now`` and its window, and does what :meth:`Silence.on_quiet`
answers.

- Nothing heard for the limit (``response_timeout_s``; ``blocking_timeout_s``
  while a blocking command is in flight) is a timeout: the first is answered
  by a probe (:data:`PROBE`), the second by another
  (:data:`RESEND`, named for what it once was), the third ends the job (:data:`GIVE_UP`). Anything that
  proves the printer reads resets the count.
- A stall: quiet for :meth:`Silence.stall_s` (20 times the smoothed gap between
  oks, at least 10 ms, at most a quarter of the response timeout, doubling with
  each stall probe until an ok comes) while a probe fits the window looks like
  a lost ok: :data:`STALL_PROBE`.
- A blocking command may be silent, but so is one whose ok was lost: one probe
  (:data:`WAIT_PROBE`) after ``response_timeout_s`` when a sync may go
  (:meth:`daemon.link.window.Window.can_sync`); it is answered after the wait
  ends, or at once if it already has.
"""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field

PROBE, RESEND, GIVE_UP = "probe", "resend", "give-up"       # the timeout steps
STALL_PROBE, WAIT_PROBE = "stall-probe", "wait-probe"
TIMEOUT_STEPS = (PROBE, RESEND, GIVE_UP)


@dataclass
class Silence:
    response_timeout_s: float
    blocking_timeout_s: float
    now: InitVar[float]                      # the start: as if a line was heard then
    last_rx: float = field(init=False)       # the last line that proves the printer reads
    last_ok: float = field(init=False)
    ok_gap_s: float = field(init=False, default=0.01)   # smoothed time between oks
    stall_level: int = field(init=False, default=0)     # stall probes since the last ok
    step: int = field(init=False, default=0)            # timeout steps since a line was heard

    def __post_init__(self, now: float) -> None:
        self.last_rx = self.last_ok = now

    def heard(self, now: float, *, proves: bool = True, ok: bool = False,
              oks: int = 1) -> None:
        """A line came; ``proves``: it shows the printer reads (an autoreport does
        not, unless a blocking command runs); ``ok``: it was an ok (``oks`` of
        them, read at once)."""
        if proves:
            self.last_rx = now
            self.step = 0
        if ok:
            self.stall_level = 0
            gap = (now - self.last_ok) / oks
            self.last_ok = now
            self.ok_gap_s += 0.05 * (min(gap, 1.0) - self.ok_gap_s)

    def limit_s(self, window) -> float:
        return self.blocking_timeout_s if window.blocking else self.response_timeout_s

    def stall_s(self) -> float:
        """Quiet this long with lines in flight looks like a lost ok (doubling per probe)."""
        base = min(self.response_timeout_s / 4, max(0.01, 20 * self.ok_gap_s))
        return base * (2 ** min(self.stall_level, 16))

    def deadline(self, window) -> float | None:
        """When :meth:`on_quiet` next has something to do; None with nothing in flight."""
        if not window.unanswered:
            return None
        deadline = self.last_rx + self.limit_s(window)
        if window.sync_fits():
            deadline = min(deadline, self.last_rx + self.stall_s())
        elif window.blocking and not window.probes_out and window.can_sync():
            deadline = min(deadline, self.last_rx + self.response_timeout_s)
        return deadline

    def on_quiet(self, now: float, window) -> str | None:
        """Nothing came before the deadline: what to do (None: keep waiting)."""
        if not window.unanswered:
            return None
        quiet = now - self.last_rx
        if quiet >= self.limit_s(window):
            self.step += 1
            self.last_rx = now
            return TIMEOUT_STEPS[min(self.step, 3) - 1]
        if window.sync_fits() and quiet >= self.stall_s():
            self.stall_level += 1
            return STALL_PROBE
        if window.blocking and not window.probes_out and window.can_sync() and \
                quiet >= self.response_timeout_s:
            return WAIT_PROBE
        return None
