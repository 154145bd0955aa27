"""Printing on its own (daemon.printing): ready jobs through a stand-in link to their end,
the safe stop after each, heaters kept for a next job, the bed-clear gate, held jobs, a
crashed loop's stop path, and the printer loop itself."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import pytest
from parts import Bench
from test_printers import FakeLink

from daemon.config import build_config
from daemon.job_store import JobState
from daemon.printers import PrinterSlot
from daemon.printing import Printing
from daemon.settings import PrinterEntry

CONFIG = build_config({"printers": []})
DONE = {"state": "done", "message": "printed 3 lines", "seconds": 1.5}


class Link(FakeLink):
    """A stand-in link whose prints answer the next of ``results`` after reporting half
    way and the end; a print leaves its job's lines on the printer until the safe stop."""

    def __init__(self, *results):
        super().__init__()
        self.results = list(results) or [DONE]
        self.needs_safe_stop = False

    def print_file(self, path, record_to=None, on_progress=None, progress_to=None):
        self.calls.append(f"print {Path(path).name}")
        if on_progress is not None:
            on_progress(50.0)
            on_progress(100.0)
        self.needs_safe_stop = True
        return dict(self.results.pop(0))

    def safe_stop(self):
        self.needs_safe_stop = False
        return super().safe_stop()

    def poll_temperatures(self):
        pass


@pytest.fixture
def bench(tmp_path):
    bench = Bench(tmp_path)
    yield bench
    bench.close()


def printer(link: Link | None = None, **entry) -> PrinterSlot:
    entry = {"auto_start": True, **entry}
    slot = PrinterSlot(PrinterEntry(name="vp", port="virtual", **entry), CONFIG, 0,
                       open_link=lambda *args, **kw: link)
    slot.link = link
    return slot


def printing(bench: Bench) -> Printing:
    return Printing(bench.settings, bench.paths.work, bench.store, bench.outcomes,
                    bench.delivery, bench.events, bench.run)


def ready(bench: Bench, name: str, **fields):
    job = bench.job(name)
    return bench.store.transition(job.id, JobState.READY, gcode_path=job.work_path,
                                  printer="vp", **fields)


def test_a_ready_job_prints_to_done_and_the_safe_stop_follows(bench, caplog):
    link = Link()
    slot, part = printer(link), printing(bench)
    job = ready(bench, "a.gcode")
    with caplog.at_level(logging.INFO, logger="slicerd"):
        part._print(slot, job)
    done = bench.store.get(job.id)
    assert done.state == JobState.DONE and done.print_result == DONE
    assert done.outcome_path == str(bench.paths.done / "a")
    assert bench.seen == [("printing", job.id), ("progress", job.id), ("progress", job.id),
                          ("progress", job.id), ("done", job.id)]
    assert link.calls == ["print a.gcode", "safe stop"]
    assert f"printer vp: heaters off after job {job.id} (serial.safe_stop_gcode)" in caplog.text
    assert not part.busy(slot) and part.estimate(slot) is None


def test_heaters_kept_on_for_the_next_ready_job_and_off_when_none_follows(bench):
    link = Link(DONE, DONE)
    slot, part = printer(link, keep_heaters_on=True), printing(bench)
    first, second = ready(bench, "a.gcode"), ready(bench, "b.gcode")
    part._print(slot, first)
    assert link.calls == ["print a.gcode"] and slot.kept_hot_after == first.id
    part._print(slot, second)
    assert link.calls == ["print a.gcode", "print b.gcode", "safe stop"]


@pytest.mark.parametrize("result, stopping, state, reason", [
    ({"state": "cancelled"}, False, JobState.CANCELLED, "a.gcode: print cancelled"),
    ({"state": "cancelled"}, True, JobState.INTERRUPTED,
     "a.gcode: print stopped because the daemon was stopped (daemon.on_sigterm: stop)"),
    ({"state": "interrupted", "message": "link lost"}, False, JobState.INTERRUPTED,
     "a.gcode: print interrupted: link lost"),
    ({"state": "failed", "message": "printer halted"}, False, JobState.FAILED,
     "a.gcode: print failed: printer halted"),
])
def test_a_print_that_does_not_end_done_ends_its_job_with_the_reason(bench, result, stopping,
                                                                     state, reason):
    slot, part = printer(Link(result)), printing(bench)
    if stopping:
        bench.run.stop_prints.set()
    job = ready(bench, "a.gcode")
    part._print(slot, job)
    ended = bench.store.get(job.id)
    assert (ended.state, ended.reason) == (state, reason)
    assert bench.seen[-1] == (state, job.id)


def test_a_gated_printer_waits_for_bed_clear_after_a_print_until_the_gate_opens(bench):
    slot, part = printer(Link(), auto_start=False), printing(bench)
    job = ready(bench, "a.gcode")
    part._print(slot, job)
    assert slot.bed_wait["job"] == job.id and not slot.takes_jobs()
    assert bench.store.beds_waiting()["vp"]["job"] == job.id
    assert bench.seen[-1] == ("waiting for bed clear", job.id)
    assert part.open_gate(slot) is True
    assert slot.bed_wait is None and bench.store.beds_waiting() == {}
    assert part.open_gate(slot) is False


def test_a_held_job_waits_until_it_is_released(bench):
    slot, part = printer(Link()), printing(bench)
    held = ready(bench, "a.gcode", options_json='{"hold": true, "priority": 2}')
    assert part._next_ready(slot) is None and part.held(slot) == held
    assert part.release(slot) == held
    released = bench.store.get(held.id)
    assert released.options == {"priority": 2} and released.state == JobState.READY
    assert part.held(slot) is None and part._next_ready(slot) == released
    assert part.release(slot) is None


def test_a_crashed_loop_stops_the_printer_and_fails_its_print(bench):
    link = Link()
    link.needs_safe_stop = True
    slot, part = printer(link), printing(bench)
    job = bench.store.transition(ready(bench, "a.gcode").id, JobState.PRINTING)
    slot.job_id = job.id
    part.crashed(slot, RuntimeError("injected"))
    failed = bench.store.get(job.id)
    assert failed.state == JobState.FAILED
    assert failed.reason == "a.gcode: print failed: internal error: RuntimeError: injected"
    assert link.calls == ["safe stop", "close"] and slot.link is None and slot.job_id is None
    assert bench.seen == [("failed", job.id)]


def test_the_printer_loop_connects_prints_its_ready_jobs_and_ends_when_stopped(bench):
    link = Link(DONE, DONE)
    slot, part = printer(link), printing(bench)
    slot.link = None                        # opened by the loop
    jobs = [ready(bench, "a.gcode"), ready(bench, "b.gcode")]
    loop = threading.Thread(target=part.loop, args=(slot,))
    loop.start()
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(
                bench.store.get(j.id).state != JobState.DONE for j in jobs):
            time.sleep(0.02)
    finally:
        bench.run.stopping.set()
        bench.run.wake()
        loop.join(5)
    assert not loop.is_alive()
    assert [bench.store.get(j.id).state for j in jobs] == [JobState.DONE, JobState.DONE]
    assert link.calls == ["print a.gcode", "safe stop", "print b.gcode", "safe stop"]
