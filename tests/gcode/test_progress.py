"""The pipeline's progress (issue 32): stages as they start, layers done of layers from
the layer workers, a few reports a second at most.

Before: the pipeline said only each stage's name (``on_stage``), no fraction, no ETA,
and nothing from the per-layer workers."""

from __future__ import annotations

import dataclasses

import pytest

from conftest import MODELS
from daemon.config import load_config
from gcode.progress import (STAGE_PASSES, STAGES, ProgressTracker, StageProgress, track,
                            untrack)

CUBE = MODELS / "xyz-cube.stl"


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_stage_is_reported_at_once_a_fraction_at_most_every_interval():
    clock, seen = Clock(), []
    tracker = ProgressTracker(seen.append, interval_s=0.25, clock=clock)
    tracker.stage("loading")
    tracker.stage("toolpaths")           # 3 passes over the layers
    assert [r.stage for r in seen] == ["loading", "toolpaths"]
    assert seen[0].fraction is None and seen[1].fraction == 0.0
    for _ in range(3):
        tracker.begin_pass(100)
        for _ in range(100):             # 100 layers in no time: no report
            tracker.layers_done(1)
    assert len(seen) == 2
    clock.now += 0.3
    tracker.begin_pass(100)              # a fourth pass (a repair's retry) ...
    tracker.layers_done(1)
    assert len(seen) == 3 and seen[-1].fraction == 1.0      # ... never sends it back
    clock.now += 0.1
    tracker.stage("writing")
    assert [r.stage for r in seen[3:]] == ["writing"]       # 1.0 was reported already
    # the run's fraction: loading and toolpaths done, the stages between them skipped
    assert seen[-1].overall == pytest.approx((0.02 + 0.63) / (1 - 0.03 - 0.05 - 0.15))
    assert seen[-1].elapsed_s == pytest.approx(0.4)
    assert seen[-1].eta_s == pytest.approx(0.4 * (1 - seen[-1].overall) / seen[-1].overall)


def test_a_stage_s_last_fraction_is_reported_before_the_next_stage():
    clock, seen = Clock(), []
    tracker = ProgressTracker(seen.append, clock=clock)
    tracker.stage("supports")
    tracker.begin_pass(10)
    tracker.layers_done(10)              # within the interval: held back
    tracker.stage("toolpaths")
    assert [(r.stage, r.fraction) for r in seen] == [
        ("supports", 0.0), ("supports", 0.5), ("toolpaths", 0.0)]


def test_a_forked_child_that_inherits_the_tracker_stays_silent(monkeypatch):
    import os

    seen = []
    tracker = ProgressTracker(seen.append)
    token = track(tracker)
    try:
        from gcode import progress
        assert progress.active() is tracker
        monkeypatch.setattr(os, "getpid", lambda: -1)        # as in a forked worker
        assert progress.active() is None
        tracker.stage("loading")
    finally:
        untrack(token)
    assert seen == []
    with pytest.raises(ValueError, match="unknown stage 'baking'"):
        tracker.stage("baking")


@pytest.mark.parametrize("workers", [1, 2])
def test_the_cube_through_the_pipeline_reports_every_stage_in_order(tmp_path, workers):
    """With 2 workers the layers come back in chunks from forked processes; with 1,
    one by one; both give the stages in order and each per-layer stage's fraction
    rising to 1, from as many passes as the stage is known to make."""
    from gcode import pipeline

    config = load_config()
    config = dataclasses.replace(config, toolpaths=dataclasses.replace(config.toolpaths,
                                                                       workers=workers))
    made, seen = [], []

    class Recording(ProgressTracker):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    original = pipeline.ProgressTracker
    pipeline.ProgressTracker = Recording
    try:
        pipeline.run_pipeline(CUBE, config, tmp_path / "cube.gcode", on_progress=seen.append)
    finally:
        pipeline.ProgressTracker = original
    assert all(isinstance(r, StageProgress) for r in seen)
    names = list(dict.fromkeys(r.stage for r in seen))
    assert names == list(STAGES)
    assert made[0].passes_seen == {s: STAGE_PASSES.get(s, 0) for s in STAGES}
    for stage in STAGES:
        fractions = [r.fraction for r in seen if r.stage == stage]
        if stage in STAGE_PASSES:
            assert fractions == sorted(fractions) and fractions[0] == 0.0 and \
                fractions[-1] == 1.0, (stage, fractions)
        else:
            assert set(fractions) == {None}, stage
    overall = [r.overall for r in seen]
    assert overall == sorted(overall) and overall[-1] >= 0.95
    elapsed = [r.elapsed_s for r in seen]
    assert elapsed == sorted(elapsed)
