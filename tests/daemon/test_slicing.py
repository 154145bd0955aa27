"""Slicing on its own (daemon.slicing): queued jobs through a stand-in worker (or the
in-process G-code check) to ready, done, failed, cancelled or queued again; copies; the
printer a job is sliced for."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from parts import Bench

from daemon.config import build_config
from daemon.job_store import JobState
from daemon.printers import PrinterSlot
from daemon.settings import PrinterEntry
from daemon.slicing import Slicing
from daemon.worker import CANCELLED, INPUT, OK, WorkOutcome
from gcode.progress import StageProgress

CONFIG = build_config({"printers": []})


class FakeWorker:
    """Stands in for daemon.worker.Worker: reports ``stages``, writes the G-code and
    answers ``outcome``; records the job's state at each stage."""

    def __init__(self, store, outcome=None, stages=()):
        self.store = store
        self.outcome = outcome or WorkOutcome(OK, result={"estimated_time_s": 12.0},
                                              seconds=0.5)
        self.stages = stages
        self.requests = []
        self.states = []
        self.cancelled = []

    def run(self, request, on_progress):
        self.requests.append(request)
        for i, stage in enumerate(self.stages):
            on_progress(StageProgress(stage, None, i / len(self.stages), float(i), None))
            self.states.append(self.store.get(request.job_id).state)
        Path(request.gcode_path).write_text("G28\nG1 X1\n")
        return self.outcome

    def cancel(self, job_id):
        self.cancelled.append(job_id)


@pytest.fixture
def bench(tmp_path):
    bench = Bench(tmp_path)
    yield bench
    bench.close()


def slots(*names):
    return [PrinterSlot(PrinterEntry(name=name, port="virtual"), CONFIG, i)
            for i, name in enumerate(names)]


def slicing(bench, printers=(), worker=None) -> tuple[Slicing, list[int]]:
    woken: list[int] = []
    bench.run.wake = lambda: woken.append(1)
    part = Slicing(bench.store, list(printers), CONFIG, bench.outcomes, worker, bench.delivery,
                   bench.events, bench.run)
    return part, woken


def test_a_gcode_file_with_no_printer_is_checked_in_process_and_done(bench):
    part, _ = slicing(bench)               # no worker: a small .gcode file needs no child
    job = bench.job("part.gcode")
    assert part.next_job() == job
    part.slice(job)
    done = bench.store.get(job.id)
    assert (done.state, done.attempts, done.printer) == (JobState.DONE, 1, None)
    assert done.outcome_path == str(bench.paths.done / "part")
    assert bench.seen == [("done", job.id)]
    assert part.job_id is None and part.stage is None and part.next_job() is None


def test_a_model_goes_through_its_stages_to_ready_for_its_printer(bench):
    worker = FakeWorker(bench.store, stages=("loading", "optimizing", "slicing", "toolpaths"))
    part, woken = slicing(bench, slots("vp"), worker)
    job = bench.job("cube.stl", "solid cube\n")
    part.slice(job)
    assert worker.states == [JobState.OPTIMIZING, JobState.OPTIMIZING, JobState.SLICING,
                             JobState.SLICING]
    request = worker.requests[0]
    assert request.config is CONFIG and request.orientation == "optimize"
    ready = bench.store.get(job.id)
    assert (ready.state, ready.printer, ready.gcode_path) == (
        JobState.READY, "vp", request.gcode_path)
    assert ready.result == {"estimated_time_s": 12.0}
    # each report goes to the event stream's listeners (not to daemon.on_event)
    assert woken == [1] and bench.seen == [("slicing", job.id)] * 4
    assert part.progress is None        # the job is no longer being sliced


def test_a_copy_takes_its_first_job_s_gcode_as_a_hard_link(bench):
    part, _ = slicing(bench, slots("vp"), FakeWorker(bench.store))
    first = bench.job("cube.stl", "solid cube\n", copies=2, copy_index=1)
    copy = bench.job("cube-copy2.stl", "solid cube\n", parent_id=first.id, copies=2,
                     copy_index=2)
    assert part.next_job() == first
    part.slice(first)
    first = bench.store.get(first.id)
    ready = bench.store.get(copy.id)
    assert (ready.state, ready.printer) == (JobState.READY, "vp")
    assert os.stat(ready.gcode_path).st_ino == os.stat(first.gcode_path).st_ino
    assert ready.result_json == first.result_json
    assert part.next_job() is None


def test_a_copy_of_a_job_that_failed_fails_with_it(bench):
    part, _ = slicing(bench)
    first = bench.store.transition(bench.job("a.stl", "x\n").id, JobState.FAILED,
                                   reason="a.stl: not an STL")
    copy = bench.job("a-copy2.stl", "x\n", parent_id=first.id, copies=2, copy_index=2)
    assert part.next_job() is None
    failed = bench.store.get(copy.id)
    assert failed.state == JobState.FAILED
    assert failed.reason == f"copy 2 of 2 of job {first.id}, which failed: a.stl: not an STL"
    assert bench.seen == [("failed", copy.id)]


@pytest.mark.parametrize("stopping", [False, True])
def test_a_cancelled_child_cancels_its_job_or_a_stop_queues_it_again(bench, stopping):
    part, _ = slicing(bench, worker=FakeWorker(bench.store, WorkOutcome(CANCELLED, "cancelled")))
    job = bench.job("cube.stl", "solid cube\n")
    if stopping:
        bench.run.stopping.set()
    part.slice(job)
    after = bench.store.get(job.id)
    if stopping:
        assert (after.state, after.gcode_path, after.attempts) == (JobState.QUEUED, None, 1)
        assert bench.seen == []
    else:
        assert after.state == JobState.CANCELLED
        assert after.reason == "cube.stl: cancelled while slicing"
        assert bench.seen == [("cancelled", job.id)]


def test_a_model_that_fails_fails_its_own_job_with_the_reason(bench):
    part, _ = slicing(bench, worker=FakeWorker(bench.store, WorkOutcome(INPUT, "bad.stl: not "
                                                                               "an STL")))
    job = bench.job("bad.stl", "nonsense\n")
    part.slice(job)
    failed = bench.store.get(job.id)
    assert (failed.state, failed.reason) == (JobState.FAILED, "bad.stl: not an STL")
    assert (bench.paths.failed / "bad" / "bad.error.txt").is_file()
    assert bench.seen == [("failed", job.id)]


def test_cancel_reaches_the_worker(bench):
    worker = FakeWorker(bench.store)
    part, _ = slicing(bench, worker=worker)
    part.cancel(7)
    assert worker.cancelled == [7]
    slicing(bench)[0].cancel(7)             # no worker: nothing to cancel


def test_a_job_goes_to_its_folder_s_printer_else_the_one_with_least_work(bench):
    a, b, c = slots("a", "b", "c")
    part, _ = slicing(bench, [a, b, c])
    busy = bench.job("busy.gcode")
    bench.store.transition(busy.id, JobState.READY, printer="a")
    assert part.pick_printer(bench.job("x.gcode")).name == "b"      # a has a job ready
    b.offline_reason = "serial port /dev/x: no such device"
    c.bed_wait = {"job": 1, "since": 0.0, "note": ""}
    assert part.pick_printer(bench.job("y.gcode")).name == "a"      # b offline; a, c: one each
    assert part.pick_printer(bench.job("z.gcode", inbox_printer="b")).name == "b"
    assert slicing(bench)[0].pick_printer(busy) is None
