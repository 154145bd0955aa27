"""Printing: one thread per printer streams its ready jobs in queue order.

Each printer thread keeps its printer connected (again every
``LINK_RETRY_S`` when it is lost), makes it safe as soon as it can be reached
when a kill or a lost link left it as a job's lines left it, resets it after
a halt when a person (``slicerd ready``) or ``printers.on_halt: reset`` says
so, and prints its ready jobs one by one (``printing -> done``) while its
bed-clear gate is open. After every job the safe stop goes out (heaters, fan
and motors off) unless the host sent it already, or
``printers.keep_heaters_on`` keeps the heaters for the next job, ready now.

The bed-clear gate: a printer that is ``gated()`` (``auto_start: false``, or
one that ejects its own parts) is recorded in the job store as waiting for
bed clear when a print *starts* on it, so a kill during the print leaves it
waiting; after the print it stays so until ``slicerd ready`` (an ejecting
printer opens again by itself once its eject G-code has run after a print
that ended done). Jobs keep being sliced meanwhile and wait ``ready``.

A printer thread that crashes (a bug) goes through the one stop path
(:meth:`Printing.crashed`) and is started again by the service.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

from daemon.delivery import Delivery
from daemon.job_store import FileUnavailable, Job, JobState, JobStore, TransitionError
from daemon.notify import JobEvents
from daemon.outcomes import Outcomes
from daemon.printers import (IDLE_TEMPERATURE_S, LINK_RETRY_S, WAITING_FOR_BED_CLEAR, LinkError,
                             ManualRequest, PrinterSlot)
from daemon.progress import Estimate, EtaTracker, StepReporter, progress_line, read_time_marks
from daemon.run_state import RunState
from daemon.settings import DaemonSettings

log = logging.getLogger("slicerd")

PROGRESS_LOG_PERCENT = 10.0     # a log line per this much of a print


class Printing:
    """The printer threads' part: which printers are inside a print (from the
    gate's shutting to the eject's end) and each print's ETA."""

    def __init__(self, settings: DaemonSettings, work: Path, store: JobStore,
                 outcomes: Outcomes, delivery: Delivery, events: JobEvents, run: RunState):
        self.settings = settings
        self.work = work
        self.store = store
        self.outcomes = outcomes
        self.delivery = delivery
        self.events = events
        self.run = run
        self._busy: set[str] = set()                # printers inside _print
        self._estimates: dict[str, Estimate] = {}   # printer -> its print's estimate

    # -- what the requests read and ask ------------------------------------------------

    def busy(self, slot: PrinterSlot) -> bool:
        """Whether ``slot`` is inside a print (its eject included)."""
        return slot.name in self._busy

    def estimate(self, slot: PrinterSlot) -> Estimate | None:
        """The ETA of ``slot``'s print from the G-code's own estimate
        (:mod:`daemon.progress`), while it prints."""
        return self._estimates.get(slot.name)

    def held(self, slot: PrinterSlot, job_id: int | None = None) -> Job | None:
        """The first ready job on ``slot`` held for ``slicerd ready`` (a sidecar's
        ``hold: true``, an upload's ``print=false``); only job ``job_id``, when given."""
        return next((job for job in self.store.queue([JobState.READY])
                     if job.printer == slot.name and job.options.get("hold")
                     and job_id in (None, job.id)), None)

    def release(self, slot: PrinterSlot, job_id: int | None = None) -> Job | None:
        """``slicerd ready``: the first held job on ``slot`` (or job ``job_id``,
        when it is held there) may print (the others wait for their own ready);
        None when none is held (or it was cancelled meanwhile)."""
        held = self.held(slot, job_id)
        if held is None:
            return None
        try:
            self.store.transition(held.id, JobState.READY, expect=[JobState.READY],
                                  note=f"released (slicerd ready {slot.name})",
                                  options_json=json.dumps(
                                      {k: v for k, v in held.options.items() if k != "hold"}))
        except TransitionError:
            return None         # cancelled meanwhile
        log.info("job %d %s: released (slicerd ready %s)", held.id, held.source_name,
                 slot.name)
        return held

    def open_gate(self, slot: PrinterSlot) -> bool:
        """The printer's bed is clear; False if it was not waiting."""
        was = self.store.clear_bed(slot.name) or slot.bed_wait is not None
        slot.bed_wait = None
        self.run.wake()
        return was

    def request_reset(self, slot: PrinterSlot, timeout_s: float) -> bool:
        """Ask ``slot``'s thread (the one that owns its link) to reset the
        halted printer; whether it has tried within ``timeout_s``."""
        slot.reset_done.clear()
        slot.reset_requested = True
        self.run.wake()
        return slot.reset_done.wait(timeout_s)

    def manual(self, slot: PrinterSlot, request: ManualRequest, timeout_s: float) -> bool:
        """Hand ``slot``'s thread (the one that owns its link) a manual request
        (:meth:`_run_manual` runs it between jobs); whether it ran within
        ``timeout_s`` (its ``error`` says how it went)."""
        with slot.manual_lock:
            slot.manual.append(request)
        self.run.wake()
        return request.done.wait(timeout_s)

    def _run_manual(self, slot: PrinterSlot) -> None:
        """The manual requests waiting for ``slot``, in order, between jobs: a
        disconnect makes the printer safe and closes the link (kept closed until a
        connect); G-code lines go out on the open link, and what they heat is kept
        hot for ``daemon.manual_heat_timeout_s`` (then the safe stop)."""
        while True:
            with slot.manual_lock:
                if not slot.manual:
                    return
                request = slot.manual.pop(0)
            try:
                if request.action == "connect":
                    slot.held_offline = False
                    if slot.halted is None and not slot.connect(self.work):
                        request.error = f"cannot connect: {slot.offline_reason}"
                elif request.action == "disconnect":
                    if slot.needs_safe_stop():
                        self._heaters_off(slot, None, "a client's disconnect")
                    slot.manual_heat_until = None
                    slot.held_offline = True
                    slot.disconnect()
                    log.info("printer %s: disconnected (a client's disconnect)", slot.name)
                elif slot.link is None:
                    request.error = f"not connected ({slot.offline_reason or 'disconnected'})"
                else:
                    result = slot.link.send_lines(list(request.lines))
                    if result.get("state") != JobState.DONE:
                        request.error = result.get("message") or str(result.get("state"))
                    if result.get("link_lost"):
                        slot.drop_lost_link("a client's G-code lines, cut off by a lost link")
                    elif slot.needs_safe_stop():
                        slot.manual_heat_until = (time.monotonic()
                                                  + self.settings.manual_heat_timeout_s)
                    log.info("printer %s: %d manual G-code line(s): %s%s", slot.name,
                             len(request.lines), "; ".join(request.lines)[:200],
                             f" ({request.error})" if request.error else "")
            finally:
                request.done.set()

    def _manual_heat_held(self, slot: PrinterSlot) -> bool:
        """Whether a client's heater command keeps the heaters on now."""
        until = slot.manual_heat_until
        return until is not None and time.monotonic() < until

    # -- the printer thread ----------------------------------------------------------

    def loop(self, slot: PrinterSlot) -> None:
        """One printer: connected from the start (and again whenever it is lost,
        every LINK_RETRY_S), so that status has its temperatures before the first
        job; made safe at once when a kill cut off its print; reset when halted
        and a person or ``printers.on_halt`` says so; then its ready jobs, one by
        one."""
        retry_at = 0.0
        read_at = 0.0
        while True:
            now = time.monotonic()
            if slot.reset_requested or (slot.halted is not None and slot.entry.on_halt == "reset"
                                        and now >= retry_at):
                slot.reset_requested = False
                if slot.halted is not None and not slot.reset(self.work):
                    retry_at = time.monotonic() + LINK_RETRY_S
                slot.reset_done.set()
                self.run.wake()
            elif (slot.halted is None and slot.link is None and now >= retry_at
                  and not slot.held_offline and not self.run.stopping.is_set()):
                if not slot.connect(self.work):
                    retry_at = time.monotonic() + LINK_RETRY_S
            slot.make_safe_pending()
            self._run_manual(slot)
            if slot.link is not None and time.monotonic() >= read_at:
                # an idle printer's temperatures stay fresh (status shows their age)
                read_at = time.monotonic() + IDLE_TEMPERATURE_S
                slot.read_temperatures()
            with self.run.cv:
                if self.run.stopping.is_set():
                    return
                job = (self._next_ready(slot) if slot.takes_jobs() and slot.link is not None
                       else None)
                # heaters kept on for a next job that cannot start now (paused, gone),
                # or by a client's command for longer than it may keep them
                kept_hot = (job is None and slot.needs_safe_stop()
                            and not self._manual_heat_held(slot))
                if job is None and not kept_hot:
                    if not slot.reset_requested and not slot.manual:
                        self.run.cv.wait(1.0)
                    continue
            if kept_hot:
                if slot.manual_heat_until is not None:
                    slot.manual_heat_until = None
                    self._heaters_off(slot, None, "a client's heater command, after "
                                      "daemon.manual_heat_timeout_s")
                else:
                    self._heaters_off(slot, slot.kept_hot_after,
                                      "; the next job cannot start now")
                continue
            slot.manual_heat_until = None       # the job's own lines from here
            self._print(slot, job)

    def crashed(self, slot: PrinterSlot, exc: Exception) -> None:
        """A printer loop that crashed (a bug; the service restarts it) goes
        through the one stop path: the printer made safe on the link it had (then
        dropped: its state is not known), and a job left ``printing`` fails with
        the error."""
        from daemon.link.host import internal_error

        slot.stop_after_bug("the printer loop's internal error")
        slot.job_id = None
        reason = internal_error(exc)
        for job in self.store.list(states=[JobState.PRINTING]):
            if job.printer != slot.name:
                continue
            try:
                job = self.store.transition(job.id, JobState.FAILED,
                                            expect=[JobState.PRINTING],
                                            reason=f"{job.source_name}: print failed: {reason}")
            except TransitionError:
                continue
            self.delivery.finalize(job)
            log.warning("job %d %s: failed (%s)%s", job.id, job.source_name, job.reason,
                        self.delivery.where(job))
            self.events.emit(JobState.FAILED, self.store.get(job.id))

    def _next_ready(self, slot: PrinterSlot) -> Job | None:
        for job in self.store.queue([JobState.READY]):
            if job.printer == slot.name and not job.options.get("hold") \
                    and self.store.is_local(job):
                return job
        return None

    def _print(self, slot: PrinterSlot, job: Job) -> None:
        self._busy.add(slot.name)       # from the gate's shutting to the eject's end
        try:
            self._print_one(slot, job)
        finally:
            self._busy.discard(slot.name)

    def _print_one(self, slot: PrinterSlot, job: Job) -> None:
        try:        # in a farm, read from the store (and checked) when it is not here
            job = dataclasses.replace(job, gcode_path=self.store.local_file(job, "gcode"))
        except FileUnavailable as exc:
            try:
                failed = self.store.transition(job.id, JobState.FAILED, expect=[JobState.READY],
                                               reason=str(exc))
            except TransitionError:
                return
            log.warning("job %d %s: failed (%s)", job.id, job.source_name, failed.reason)
            self.delivery.end(failed)
            return
        if slot.gated():
            # shut the gate before the first line: a kill during the print
            # leaves the printer waiting (a part is on the bed)
            note = f"job {job.id} {job.source_name} printed on it"
            self.store.set_bed_waiting(slot.name, job.id, note)
            slot.bed_wait = {"job": job.id, "since": time.time(), "note": note}
        try:
            job = self.store.transition(job.id, JobState.PRINTING, expect=[JobState.READY])
        except TransitionError:
            self.open_gate(slot)
            return
        log.info("job %d %s: printing on %s", job.id, job.source_name, slot.name)
        self.events.emit("printing", job)
        step = self.settings.progress_percent
        passed = [0]
        show = self._progress_log(slot, job)

        def on_progress(percent: float) -> None:
            show(percent)
            # one event per step crossed, each with its own percentage (0 < k * step < 100)
            while step > 0 and (passed[0] + 1) * step <= percent and (passed[0] + 1) * step < 100:
                passed[0] += 1
                self.events.emit("progress", job, progress_percent=round(passed[0] * step, 6))

        try:
            result = slot.print_job(job.id, job.gcode_path, self.outcomes.printer_log(job),
                                    on_progress, progress_to=self.outcomes.print_progress(job))
        finally:
            self._estimates.pop(slot.name, None)
        new, reason = self._ended_as(job, result)
        job = self.store.transition(job.id, new, reason=reason, print_json=json.dumps(result))
        self.delivery.finalize(job)
        job = self.store.get(job.id)
        log.info("job %d %s: %s%s%s", job.id, job.source_name, new,
                 f" ({reason})" if reason and new != JobState.DONE else
                 f" in {result.get('seconds', 0):.1f} s", self.delivery.where(job))
        self.events.emit(new, job)
        if result.get("link_lost"):
            slot.drop_lost_link(f"job {job.id}, cut off by a lost link")
        if new == JobState.DONE and slot.entry.eject_gcode:
            self._eject(slot, job)
        self._heaters_after(slot, job, new)
        if slot.bed_wait is not None:
            log.info("printer %s: waiting for bed clear; slicerd ready %s when it is clear",
                     slot.name, slot.name)
            self.events.emit(WAITING_FOR_BED_CLEAR, job)

    def _ended_as(self, job: Job, result: dict) -> tuple[JobState, str | None]:
        """The state a print's result (``state``: the link's word for how it
        ended) leaves its job in, and the reason."""
        state = result.get("state")
        message = result.get("message") or ""
        if state == JobState.DONE:
            return JobState.DONE, None
        if state == JobState.CANCELLED and self.run.stop_prints.is_set():
            return JobState.INTERRUPTED, (f"{job.source_name}: print stopped because the "
                                          f"daemon was stopped (daemon.on_sigterm: stop)")
        if state == JobState.CANCELLED:
            return JobState.CANCELLED, f"{job.source_name}: print cancelled"
        if state == JobState.INTERRUPTED:
            return JobState.INTERRUPTED, f"{job.source_name}: print interrupted: {message}"
        return JobState.FAILED, f"{job.source_name}: print failed: {message}"

    def _heaters_after(self, slot: PrinterSlot, job: Job, state: JobState) -> None:
        """After every job, whatever its G-code did (an end G-code that leaves the
        heaters on, none at all): the safe stop, unless the host sent it already
        (a job that did not end done) or ``printers.keep_heaters_on`` keeps them
        for the next job, ready to start on this printer now."""
        if not slot.needs_safe_stop():
            return
        if slot.entry.keep_heaters_on and state == JobState.DONE and slot.takes_jobs():
            following = self._next_ready(slot)
            if following is not None:
                # until it starts; the printer loop switches them off if it cannot
                slot.kept_hot_after = job.id
                log.info("printer %s: heaters kept on after job %d for job %d "
                         "(printers.keep_heaters_on)", slot.name, job.id, following.id)
                return
        self._heaters_off(slot, job.id, "; no job ready to follow"
                          if slot.entry.keep_heaters_on else "")

    def _heaters_off(self, slot: PrinterSlot, job_id: int | None, why: str = "") -> None:
        """The safe stop after job ``job_id``'s lines (None: after ``why``, a
        client's manual lines), said in the log; a printer that cannot take it
        now gets it once it is back."""
        after = f"job {job_id}" if job_id is not None else why
        try:
            answered = slot.make_safe()
        except LinkError as exc:
            log.warning("printer %s: heaters not switched off after %s: %s; trying again "
                        "once it is back", slot.name, after, exc)
            slot.unsafe = f"{after}, which left its heaters on"
            slot.disconnect()
            return
        log.info("printer %s: heaters off after %s (serial.safe_stop_gcode%s)%s", slot.name,
                 after, why if job_id is not None else "",
                 "" if answered else ": sent, not confirmed by the printer")

    def _progress_log(self, slot: PrinterSlot, job: Job):
        """``show(percent)`` for the print's callback: a log line every
        PROGRESS_LOG_PERCENT of the G-code's estimated time, with the layer and
        an ETA from the G-code's own estimate (:mod:`daemon.progress`)."""
        tracker = EtaTracker(read_time_marks(job.gcode_path), slot.entry.time_scale)
        steps = StepReporter(PROGRESS_LOG_PERCENT)
        started = time.monotonic()

        def show(percent: float) -> None:
            total = tracker.marks.commands
            estimate = tracker.update(int(round(percent * total / 100.0)),
                                      time.monotonic() - started)
            self._estimates[slot.name] = estimate
            if steps.due(estimate.percent):
                log.info("job %d %s: printing %s", job.id, job.source_name,
                         progress_line(estimate))
        return show

    def _eject(self, slot: PrinterSlot, job: Job) -> None:
        """Stream the printer's ``eject_gcode`` after ``job``; with
        ``auto_start`` the gate opens when it ran to its end, and stays shut
        otherwise (a person looks first)."""
        height = (job.result or {}).get("height_mm")
        path = self.work / f"eject-{slot.name}.gcode"
        path.write_text(slot.eject_text(height) + "\n", encoding="utf-8")
        if slot.link is None and not slot.connect(self.work):
            log.warning("printer %s: eject G-code not sent (printer unreachable); waiting for "
                        "bed clear", slot.name)
            return
        log.info("printer %s: ejecting job %d's part (printers.eject_gcode)", slot.name, job.id)
        result = slot.print_job(job.id, str(path), self.work / f"eject-{slot.name}.log")
        ejected = result.get("state") == JobState.DONE
        if ejected and slot.entry.auto_start:
            self.open_gate(slot)
        elif ejected:
            log.info("printer %s: part ejected; waiting for bed clear (auto_start: false)",
                     slot.name)
        else:
            log.warning("printer %s: eject G-code %s: %s; waiting for bed clear", slot.name,
                        result.get("state"), result.get("message") or "")
        if result.get("link_lost"):
            slot.drop_lost_link(f"job {job.id}'s eject G-code, cut off by a lost link")
