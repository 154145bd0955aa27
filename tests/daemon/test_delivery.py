"""Delivery and recovery on their own (daemon.delivery): a job store, outcome folders and
the events, no service and no thread but the delivery loop's where it is the subject."""

from __future__ import annotations

import json
import threading

import pytest
from parts import Bench

import daemon.delivery as D
from daemon.job_store import JobState


@pytest.fixture
def bench(tmp_path):
    bench = Bench(tmp_path)
    yield bench
    bench.close()


def test_an_ended_job_is_delivered_once_and_where_says_where(bench):
    job = bench.job("part.gcode", "G28\n", JobState.READY, JobState.DONE)
    assert bench.delivery.finalize(job) is True
    folder = bench.paths.done / "part"
    assert bench.store.get(job.id).outcome_path == str(folder)
    assert sorted(p.name for p in folder.iterdir()) == ["part.gcode", "part.json"]
    assert bench.delivery.where(job) == f" -> {folder}"
    assert bench.delivery.finalize(bench.store.get(job.id)) is True      # again: nothing moves
    assert sorted(p.name for p in folder.iterdir()) == ["part.gcode", "part.json"]
    assert bench.seen == []                 # finalize alone says nothing


def test_end_delivers_then_tells_the_state_the_job_ended_in(bench):
    job = bench.job("bad.gcode", "nonsense\n")
    job = bench.store.transition(job.id, JobState.FAILED, reason="bad.gcode: line 1: no")
    ended = bench.delivery.end(job)
    assert ended.outcome_path == str(bench.paths.failed / "bad")
    assert (bench.paths.failed / "bad" / "bad.error.txt").read_text() == "bad.gcode: line 1: no\n"
    assert bench.seen == [("failed", job.id)]
    bench.delivery.end(ended, "cancelled")
    assert bench.seen[-1] == ("cancelled", job.id)


def test_an_outcome_that_cannot_be_written_shows_delivering_until_the_loop_puts_it_in_place(
        bench, monkeypatch):
    bench.paths.done.rmdir()
    bench.paths.done.write_text("a file where done/ should be\n")
    job = bench.job("part.gcode", "G28\n", JobState.READY, JobState.DONE)
    assert bench.delivery.finalize(job) is False
    shown = bench.store.get(job.id)
    assert shown.shown_state == "delivering" and shown.state == JobState.DONE
    assert shown.delivery_error.startswith(f"cannot write {bench.paths.done}")
    assert "\n" not in shown.delivery_error
    assert bench.store.undelivered() == [shown]
    # the loop tries again until it can; then the job is done and its outcome whole
    monkeypatch.setattr(D, "DELIVERY_RETRY_S", 0.05)
    loop = threading.Thread(target=bench.delivery.loop)
    loop.start()
    try:
        bench.paths.done.unlink()
        bench.paths.done.mkdir()
        for _ in range(200):
            if not bench.store.undelivered():
                break
            threading.Event().wait(0.05)
    finally:
        bench.run.stopping.set()
        loop.join(5)
    assert not loop.is_alive()
    delivered = bench.store.get(job.id)
    assert delivered.delivery_error is None and delivered.shown_state == JobState.DONE
    assert (bench.paths.done / "part" / "part.json").is_file()
    notes = [note for _, _, note in bench.store.events(job.id)]
    assert notes[-1] == f"outcome delivered to {bench.paths.done / 'part'}"


def test_recover_requeues_work_interrupts_prints_and_completes_outcomes(bench):
    slicing = bench.job("a.stl", "solid a\n", JobState.OPTIMIZING, JobState.SLICING)
    printing = bench.job("b.gcode", "G28\n", JobState.READY, JobState.PRINTING)
    ended = bench.job("c.gcode", "G28\n", JobState.READY)
    ended = bench.store.transition(ended.id, JobState.CANCELLED, reason="c.gcode: cancelled")
    queued = bench.job("d.gcode")
    known = bench.delivery.recover()
    assert known == {j.work_path for j in (slicing, printing, ended, queued)}
    assert bench.store.get(slicing.id).state == JobState.QUEUED
    interrupted = bench.store.get(printing.id)
    assert interrupted.state == JobState.INTERRUPTED
    assert "not restarted (a half-printed part may be on the bed)" in interrupted.reason
    assert bench.seen == [("interrupted", printing.id)]
    # the ended jobs' outcomes (the interrupted one's too) are whole
    for job, folder in ((interrupted, "b"), (ended, "c")):
        record = json.loads((bench.paths.failed / folder / f"{folder}.json").read_text())
        assert record["job"] == job.id
    assert bench.store.get(queued.id).state == JobState.QUEUED


def test_a_bug_while_delivering_at_recovery_leaves_that_job_and_delivers_the_others(
        bench, monkeypatch, caplog):
    first = bench.store.transition(bench.job("a.gcode").id, JobState.FAILED, reason="a: no")
    second = bench.store.transition(bench.job("b.gcode").id, JobState.FAILED, reason="b: no")
    deliver = bench.outcomes.deliver

    def broken(job, events, remember):
        if job.id == first.id:
            raise RuntimeError("injected")
        return deliver(job, events, remember)
    monkeypatch.setattr(bench.outcomes, "deliver", broken)
    bench.delivery.recover()
    assert bench.store.get(first.id).outcome_path is None
    assert bench.store.get(second.id).outcome_path == str(bench.paths.failed / "b")
    assert f"job {first.id}: outcome not delivered (internal error)" in caplog.text
