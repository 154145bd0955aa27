"""A slicing run's progress: which stage, how far through it, and how long still.

The pipeline (:func:`gcode.pipeline.run_pipeline`) goes through :data:`STAGES`;
a :class:`ProgressTracker` is told each stage as it starts and hands its
caller's callback a :class:`StageProgress` (a small frozen record: plain
numbers and a stage name, so it crosses a pipe to the daemon as it is).

Where a stage knows how far it is, the fraction is layers done of layers: the
per-layer passes of the supports, toolpaths and writer stages go through
:func:`gcode.parallel.layer_map`, which tells the tracker active in this
context (:func:`track`) as each chunk of layers comes back from the worker
processes (or each layer, with one worker). A stage makes a known number of
such passes over its layers (:data:`STAGE_PASSES`); its fraction is the passes
done plus the current pass's share, never going back. The loading, optimizing
(one compiled call), slicing (one vectorized pass) and measuring stages have
no fraction (``None``).

Reports are throttled: a new stage is reported at once (after the stage it
ends, with that stage's last fraction), a fraction at most every ``interval_s`` (:data:`REPORT_INTERVAL_S`), so a callback that writes a
terminal line or a pipe message costs nothing next to the stage's work
(``benchmarks/bench_progress.py`` measures it).

The run's overall fraction weights each stage by its usual share of a run's
wall time (:data:`STAGE_SHARE`, measured on the shared models); stages that
were skipped (no optimizing for a given direction) drop out. The ETA is the
elapsed time scaled by what is left of that fraction.
"""

from __future__ import annotations

import contextvars
import os
import time
from dataclasses import dataclass
from typing import Callable

# the pipeline's stages, in their order
STAGES = ("loading", "optimizing", "slicing", "supports", "toolpaths", "writing", "measuring")

# each stage's usual share of a run's wall time (the bunny: 0.2 s load, 0.1 s optimize,
# 0.5 s plan and slice, 1.9 s supports, 8.4 s toolpaths, 1.4 s thumbnails and write; the
# measured volume error runs alongside and is rarely waited for)
STAGE_SHARE = {"loading": 0.02, "optimizing": 0.03, "slicing": 0.05, "supports": 0.15,
               "toolpaths": 0.63, "writing": 0.10, "measuring": 0.02}

# the per-layer passes (gcode.parallel.layer_map) each stage makes over its layers:
# supports: each layer's overhang, then each layer's body and interface; toolpaths: walls,
# skin regions, islands; writing: the G-code text in blocks of rows
STAGE_PASSES = {"supports": 2, "toolpaths": 3, "writing": 1}

REPORT_INTERVAL_S = 0.25        # a fraction is reported at most this often
ETA_AFTER_FRACTION = 0.03       # no ETA before this much of the run is done


@dataclass(frozen=True)
class StageProgress:
    """One report: the stage (one of :data:`STAGES`), its fraction done (0..1,
    None where the stage knows none), the whole run's fraction by
    :data:`STAGE_SHARE`, the seconds since the run began and the estimated
    seconds left (None early on)."""

    stage: str
    fraction: float | None
    overall: float
    elapsed_s: float
    eta_s: float | None

    def as_dict(self) -> dict:
        return {"stage": self.stage, "fraction": self.fraction, "overall": self.overall,
                "elapsed_s": self.elapsed_s, "eta_s": self.eta_s}


class ProgressTracker:
    """Turns stage starts and layers done into throttled :class:`StageProgress`
    reports to ``on_progress`` (called in the thread that runs the stages).

    ``stages``, ``shares`` and ``passes``: the pipeline's (:data:`STAGES`,
    :data:`STAGE_SHARE`, :data:`STAGE_PASSES`) unless a caller with other
    stages (``slicerd compare``'s methods) gives its own.

    Only the process that made the tracker reports: a forked child (a layer
    worker, the measuring child) that inherits it stays silent."""

    def __init__(self, on_progress: Callable[[StageProgress], None] | None,
                 interval_s: float = REPORT_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic,
                 stages: tuple[str, ...] = STAGES, shares: dict[str, float] | None = None,
                 passes: dict[str, int] | None = None):
        self._callback = on_progress
        self.stages = stages
        self._shares = STAGE_SHARE if shares is None else shares
        self._stage_passes = STAGE_PASSES if passes is None else passes
        self._interval_s = interval_s
        self._clock = clock
        self._pid = os.getpid()
        self._t0 = clock()
        self._last = float("-inf")
        self.stage_name: str | None = None
        self._visited: list[str] = []
        self._passes = 1
        self._passes_done = 0
        self._pass_total = 0
        self._pass_done = 0
        self._fraction: float | None = None
        self._reported: float | None = None     # the fraction last reported
        self.passes_seen: dict[str, int] = {}     # per stage, the passes it made (for tests)

    @property
    def enabled(self) -> bool:
        return self._callback is not None and os.getpid() == self._pid

    def stage(self, name: str) -> None:
        """Stage ``name`` starts (reported at once, after the stage before it
        with its last fraction, where that was not reported yet)."""
        if name not in self._shares:
            raise ValueError(f"unknown stage {name!r}; expected one of {', '.join(self.stages)}")
        if self._fraction is not None and self._fraction != self._reported:
            self._report(force=True)
        self.stage_name = name
        self._visited.append(name)
        self._passes = self._stage_passes.get(name, 0)
        self._passes_done = self._pass_total = self._pass_done = 0
        self._fraction = 0.0 if self._passes else None
        self.passes_seen.setdefault(name, 0)
        self._report(force=True)

    def begin_pass(self, layers: int) -> None:
        """A per-layer pass over ``layers`` layers starts in the current stage."""
        if self.stage_name is None or not self._passes:
            return
        if self._pass_total and self._pass_done >= self._pass_total:
            self._passes_done += 1
        self._pass_total, self._pass_done = layers, 0
        self.passes_seen[self.stage_name] += 1

    def layers_done(self, count: int) -> None:
        """``count`` more layers of the current pass are done."""
        if self.stage_name is None or not self._passes or not self._pass_total:
            return
        self._pass_done = min(self._pass_done + count, self._pass_total)
        done = self._passes_done + self._pass_done / self._pass_total
        # a pass beyond the stage's known ones (a repair's second try) never sends it back
        fraction = min(done / self._passes, 1.0)
        if fraction > (self._fraction or 0.0):
            self._fraction = fraction
        self._report()

    def current(self) -> StageProgress:
        """The report as it stands."""
        elapsed = self._clock() - self._t0
        shares = self._shares
        name = self.stage_name or self.stages[0]
        order = self.stages.index(name)
        total = sum(shares.values())
        skipped = sum(shares[s] for s in self.stages[:order] if s not in self._visited)
        done = sum(shares[s] for s in self.stages[:order] if s in self._visited)
        done += shares[name] * (self._fraction or 0.0)
        overall = min(done / (total - skipped), 1.0) if skipped < total else 0.0
        eta = (elapsed * (1.0 - overall) / overall
               if overall >= ETA_AFTER_FRACTION else None)
        return StageProgress(stage=name, fraction=self._fraction, overall=overall,
                             elapsed_s=elapsed, eta_s=eta)

    def _report(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = self._clock()
        if not force and now - self._last < self._interval_s:
            return
        self._last = now
        report = self.current()
        self._reported = report.fraction
        self._callback(report)


_ACTIVE: contextvars.ContextVar[ProgressTracker | None] = contextvars.ContextVar(
    "slicerd_progress", default=None)


def active() -> ProgressTracker | None:
    """The tracker of the run in this context (None: nobody is listening)."""
    tracker = _ACTIVE.get()
    return tracker if tracker is not None and tracker.enabled else None


def track(tracker: ProgressTracker | None) -> contextvars.Token:
    """Make ``tracker`` the one :func:`active` gives in this context, until
    :func:`untrack` with the token this returns."""
    return _ACTIVE.set(tracker)


def untrack(token: contextvars.Token) -> None:
    _ACTIVE.reset(token)
