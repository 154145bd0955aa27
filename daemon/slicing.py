"""Slicing: the slicer thread takes queued jobs in queue order and makes each ready to print.

Queue order is priority, then arrival (``slicerd queue move`` reorders). Each
job gets a printer (its inbox subfolder's, or for the shared inbox the
printer with the least work, first in list order on a tie) and runs in a
child process (:mod:`daemon.worker`): ``optimizing -> slicing -> ready``; a
``.gcode`` file is checked (in the daemon when it is small) and is ready as
it is; with no printer a job is ``done`` once sliced. A copy waits for its
first job's G-code and takes it (a hard link) when it is there.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import stat
import threading
import time
from pathlib import Path

from daemon.config import Config
from daemon.delivery import Delivery
from daemon.job_store import (TERMINAL, FileUnavailable, Job, JobState, JobStore,
                               TransitionError)
from daemon.notify import JobEvents
from daemon.outcomes import Outcomes
from daemon.printers import PrinterSlot
from daemon.run_state import RunState
from daemon.sidecar import SidecarError, job_config
from daemon.worker import (CANCELLED, OK, Worker, WorkOutcome, WorkRequest,
                           check_gcode_file)
from gcode.progress import StageProgress

log = logging.getLogger("slicerd")

# .gcode files up to this size are checked in the daemon; larger ones in a
# limited child like models (the check holds the file's commands in memory)
_INPROCESS_GCODE_BYTES = 16 * 1024 * 1024

# a farm host claims a job for a printer of its own with fewer jobs on it than this
FARM_AHEAD = 2

# gcode.pipeline's stage names -> job states
_STAGE_STATES = {"loading": JobState.OPTIMIZING, "optimizing": JobState.OPTIMIZING,
                 "slicing": JobState.SLICING, "measuring": JobState.SLICING,
                 "supports": JobState.SLICING, "toolpaths": JobState.SLICING,
                 "writing": JobState.SLICING}


def slicing_config(slot: PrinterSlot | None, default: Config, job: Job) -> Config:
    """The profile ``job`` slices with on ``slot`` (None: no printer, the
    main profile): the printer's, or its folder profile's, with the job's
    sidecar applied; :class:`daemon.sidecar.SidecarError` when that printer's
    profile refuses the sidecar."""
    base = slot.profile_config(job.profile) if slot is not None else default
    return job_config(base, job.options, f"{job.name}.yaml") if job.options else base


class Slicing:
    """The slicer thread's part: which job it is slicing (:attr:`job_id`,
    :attr:`stage`, :attr:`progress`, read by status) and the children it runs
    (``worker``)."""

    def __init__(self, store: JobStore, printers: list[PrinterSlot], config: Config,
                 outcomes: Outcomes, worker: Worker | None, delivery: Delivery,
                 events: JobEvents, run: RunState):
        self.store = store
        self.printers = printers
        self.config = config
        self.outcomes = outcomes
        self.worker = worker
        self.delivery = delivery
        self.events = events
        self.run = run
        self.job_id: int | None = None          # the job being sliced, and its state
        self.stage: JobState | None = None
        # its pipeline's last report (gcode.progress.StageProgress), read by status
        self.progress: StageProgress | None = None
        self.progress_at = 0.0                  # time.monotonic() when it came
        # set once the job children's kernels are loaded: until then a farm host
        # claims no model (another host slices it now)
        self.models_ready = threading.Event()

    def loop(self) -> None:
        """The slicer thread: one job after the other until the daemon stops."""
        while not self.run.stopping.is_set():
            with self.run.cv:
                job = self.next_job()
                if job is None:
                    self.run.cv.wait(1.0)
                    continue
            self.slice(job)

    def cancel(self, job_id: int) -> None:
        """Cancel ``job_id``'s child, when it is running one."""
        if self.worker is not None:
            self.worker.cancel(job_id)

    def next_job(self) -> Job | None:
        """The first queued job in queue order that can go now: a copy waits
        for its first job's G-code (and takes it when it is there). In a farm
        (a shared store), the first this host can print, claimed for it."""
        if self.store.shared:
            return self.store.claim(self.free_printers(), models=self.models_ready.is_set())
        for job in self.store.queue([JobState.QUEUED]):
            if job.parent_id is None:
                return job
            parent = self.store.get(job.parent_id)
            if parent.state in (JobState.QUEUED, JobState.OPTIMIZING, JobState.SLICING):
                continue
            if parent.state == JobState.FAILED and parent.print_json is None:
                failed = self.store.transition(
                    job.id, JobState.FAILED, expect=[JobState.QUEUED],
                    reason=f"copy {job.copy_index} of {job.copies} of job {parent.id}, which "
                           f"failed: {parent.reason}")
                self.delivery.end(failed)
                continue
            if self._take_parent_gcode(job, parent):
                continue
            return job          # its first job's G-code is gone: slice its own file
        return None

    def _take_parent_gcode(self, copy: Job, parent: Job) -> bool:
        """Make ``copy`` ready with a hard link to ``parent``'s G-code; False
        when that G-code is not (or no longer) there."""
        if not parent.gcode_path or not os.path.isfile(parent.gcode_path):
            return False
        job_dir = self.outcomes.job_dir(copy.id)
        job_dir.mkdir(exist_ok=True)
        target = job_dir / f"{copy.name}.copy.gcode"
        if parent.kind == "gcode":
            target = Path(copy.work_path)       # the file itself, linked with the claim
        else:
            try:
                target.unlink(missing_ok=True)
                os.link(parent.gcode_path, target)
            except OSError:
                shutil.copy2(parent.gcode_path, target)
        try:
            self.store.transition(copy.id, JobState.READY, expect=[JobState.QUEUED],
                                  gcode_path=str(target), result_json=parent.result_json,
                                  printer=parent.printer,
                                  note=f"copy {copy.copy_index} of {copy.copies}: prints job "
                                       f"{parent.id}'s G-code")
        except TransitionError:
            return True         # cancelled meanwhile
        log.info("job %d %s: copy %d of %d ready for %s (job %d's G-code)", copy.id,
                 copy.source_name, copy.copy_index, copy.copies, parent.printer, parent.id)
        return True

    def _load(self) -> dict[str, int]:
        """printer -> its jobs being sliced, ready or printing."""
        load = {s.name: 0 for s in self.printers}
        for other in self.store.list(states=(JobState.OPTIMIZING, JobState.SLICING,
                                             JobState.READY, JobState.PRINTING)):
            if other.printer in load:
                load[other.printer] += 1
        return load

    def free_printers(self) -> list[str]:
        """A farm host's printers that may take another job now: reachable, not
        halted or waiting for bed clear, and fewer than FARM_AHEAD jobs on them
        (one printing, one ready behind it), so that a job waits in the farm's
        queue for the first printer of any host that has room."""
        load = self._load()
        return [s.name for s in self.printers
                if s.offline_reason is None and s.halted is None and s.bed_wait is None
                and not s.held_offline and load[s.name] < FARM_AHEAD]

    def pick_printer(self, job: Job) -> PrinterSlot | None:
        """The printer ``job`` is sliced for: its inbox folder's, else the one
        with the least work (an offline or halted one last), first in list
        order on a tie; None with no printer."""
        if not self.printers:
            return None
        if job.inbox_printer:
            for slot in self.printers:
                if slot.name == job.inbox_printer:
                    return slot
        load = self._load()
        return min(self.printers, key=lambda s: (load[s.name] + (s.job_id is not None)
                                                 + (s.bed_wait is not None)
                                                 + (s.offline_reason is not None
                                                    or s.halted is not None) * 1000,
                                                 s.index))

    def slice(self, job: Job) -> None:
        """Slice (or check) one queued job: ready for its printer, done with
        no printer, failed with the reason, cancelled, or queued again when
        the daemon stops meanwhile."""
        slot = self.pick_printer(job)
        try:
            config = slicing_config(slot, self.config, job)
        except SidecarError as exc:     # checked at intake; this printer's profile refuses it
            failed = self.store.transition(job.id, JobState.FAILED, expect=[JobState.QUEUED],
                                           reason=str(exc), printer=slot.name if slot else None)
            self.delivery.end(failed)
            return
        options = job.options
        try:        # the file as dropped: in a farm maybe another host's, from the store
            source = self.store.local_file(job, "source")
        except FileUnavailable as exc:
            failed = self.store.transition(job.id, JobState.FAILED, expect=[JobState.QUEUED],
                                           reason=str(exc), printer=slot.name if slot else None)
            self.delivery.end(failed)
            return
        first = JobState.OPTIMIZING if job.kind == "model" else JobState.QUEUED
        try:
            job = self.store.transition(job.id, first, expect=[JobState.QUEUED],
                                        printer=slot.name if slot else None,
                                        attempts=job.attempts + 1)
        except TransitionError:
            return  # cancelled meanwhile
        job_dir = self.outcomes.job_dir(job.id)
        job_dir.mkdir(exist_ok=True)
        gcode_path = (job_dir / f"{job.name}.a{job.attempts}.gcode" if job.kind == "model"
                      else Path(source))
        request = WorkRequest(job_id=job.id, kind=job.kind, input_path=source,
                              display_name=job.source_name, gcode_path=str(gcode_path),
                              config=config,
                              orientation=options.get("orientation", "optimize"),
                              layer_height_mm=options.get("layer_height_mm"),
                              quote_content=_readable_by_all(source))
        self.job_id, self.stage = job.id, first
        log.info("job %d %s: %s%s", job.id, job.source_name,
                 "optimizing" if job.kind == "model" else "checking G-code",
                 f" for printer {slot.name}" if slot else "")
        try:
            outcome = self._run(job, request)
        finally:
            self.job_id = self.stage = self.progress = None
        if self.store.get(job.id).state not in TERMINAL:
            self._ended(job, slot, gcode_path, outcome)

    def _run(self, job: Job, request: WorkRequest) -> WorkOutcome:
        """The job's slicing (a model's, in a child) or check (a G-code file's:
        a small one in the daemon), its stages moving the job's state; each
        progress report is kept for status and goes to the event stream's
        listeners (a ``slicing`` event: not to ``daemon.on_event``)."""
        current = [job]

        def on_progress(progress: StageProgress) -> None:
            state = _STAGE_STATES.get(progress.stage)
            if state and state != self.stage:
                try:
                    current[0] = self.store.transition(
                        job.id, state, expect=[JobState.OPTIMIZING, JobState.SLICING])
                    self.stage = state
                except TransitionError:
                    pass
            self.progress, self.progress_at = progress, time.monotonic()
            self.events.emit_live("slicing", current[0], **progress.as_dict())

        if job.kind == "gcode" and job.size_bytes <= _INPROCESS_GCODE_BYTES:
            return check_gcode_file(request)   # a text scan: no child needed
        return self.worker.run(request, on_progress)

    def _ended(self, job: Job, slot: PrinterSlot | None, gcode_path: Path,
               outcome: WorkOutcome) -> None:
        """What the slicing's outcome makes of a job that was not ended meanwhile."""
        if outcome.status == OK:
            self._sliced(job, slot, gcode_path, outcome)
        elif outcome.status == CANCELLED and self.run.stopping.is_set():
            # cut off by a stop: slice again on the next start
            self.store.transition(job.id, JobState.QUEUED,
                                  note="stopped while slicing; queued again", gcode_path=None)
            log.info("job %d %s: stopped while slicing; queued again for the next start",
                     job.id, job.source_name)
        elif outcome.status == CANCELLED:
            job = self.store.transition(job.id, JobState.CANCELLED,
                                        reason=f"{job.source_name}: cancelled while slicing")
            log.info("job %d %s: cancelled while slicing", job.id, job.source_name)
            self.delivery.end(job)
        else:
            job = self.store.transition(job.id, JobState.FAILED, reason=outcome.reason)
            self.delivery.finalize(job)
            log.warning("job %d failed: %s%s", job.id, job.reason, self.delivery.where(job))
            self.events.emit("failed", self.store.get(job.id))

    def _sliced(self, job: Job, slot: PrinterSlot | None, gcode_path: Path,
                outcome: WorkOutcome) -> None:
        """A job whose slicing (or check) went through: done with no printer,
        else ready for ``slot``, its waiting copies with it."""
        result = json.dumps(outcome.result)
        if slot is None:
            job = self.store.transition(job.id, JobState.DONE, gcode_path=str(gcode_path),
                                        result_json=result)
            self.delivery.finalize(job)
            log.info("job %d %s: sliced in %.1f s (no printer): done%s", job.id,
                     job.source_name, outcome.seconds, self.delivery.where(job))
            self.events.emit("done", self.store.get(job.id))
            return
        self.store.transition(job.id, JobState.READY, gcode_path=str(gcode_path),
                              result_json=result)
        log.info("job %d %s: ready for %s (%.1f s)", job.id, job.source_name, slot.name,
                 outcome.seconds)
        parent = self.store.get(job.id)
        for copy in self.store.queue([JobState.QUEUED]):
            if copy.parent_id == job.id:
                self._take_parent_gcode(copy, parent)
        self.run.wake()


def _readable_by_all(path: str) -> bool:
    """Whether every user may read the file, so a message may quote its text."""
    try:
        return bool(os.stat(path).st_mode & stat.S_IROTH)
    except OSError:
        return False
