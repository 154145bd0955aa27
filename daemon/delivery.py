"""Delivery and recovery: every ended job's outcome put in place, and what a kill cut off finished.

:meth:`Delivery.finalize` delivers a job's outcome folder once
(:class:`daemon.outcomes.Outcomes`: put together in ``WORK/jobs/<id>/out``,
moved into ``done/NAME`` or ``failed/NAME`` by one rename); one that cannot be
written now shows as ``delivering`` with the reason, and the delivery thread
(:meth:`Delivery.loop`) tries again every ``DELIVERY_RETRY_S`` until it is in
place. :meth:`Delivery.recover`, at start-up, puts back what a kill cut off:
work before printing is queued again, a print is interrupted (never started
again by itself), and every outcome that was not whole is delivered. The
claim folders a kill left are the intake's (:meth:`daemon.intake.Intake.recover_claims`).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from daemon.job_store import TERMINAL, Job, JobState, JobStore
from daemon.notify import JobEvents
from daemon.outcomes import Outcomes

log = logging.getLogger("slicerd")

# an outcome that could not be written is tried again this often
DELIVERY_RETRY_S = 5.0


def delivery_reason(exc: OSError) -> str:
    """Why an outcome could not be written, in one line naming the path."""
    where = exc.filename or "the outcome folder"
    return f"cannot write {where}: {exc.strerror or exc}"


class Delivery:
    """The outcomes of one job store's jobs (one delivery at a time)."""

    def __init__(self, store: JobStore, outcomes: Outcomes, events: JobEvents,
                 stopping: threading.Event):
        self.store = store
        self.outcomes = outcomes
        self.events = events
        self._stopping = stopping
        self._lock = threading.Lock()

    def finalize(self, job: Job) -> bool:
        """Deliver the job's outcome folder (once; see :mod:`daemon.outcomes`);
        False when it cannot be written now. The job then shows as
        ``delivering`` with the one-line reason (``delivery_error``) and
        :meth:`loop` tries again every ``DELIVERY_RETRY_S``."""
        with self._lock:
            job = self.store.get(job.id)
            try:
                target = self.outcomes.deliver(
                    job, self.store.events(job.id),
                    lambda target: self.store.update(job.id, outcome_path=str(target)))
            except OSError as exc:
                reason = delivery_reason(exc)
                if reason != job.delivery_error:
                    log.warning("job %d %s: %s; outcome not delivered, retrying every %g s",
                                job.id, job.source_name, reason, DELIVERY_RETRY_S)
                    self.store.transition(job.id, job.state, expect=[job.state],
                                          delivery_error=reason,
                                          note=f"outcome not delivered: {reason}")
                return False
            if job.delivery_error:
                log.info("job %d %s: outcome delivered to %s", job.id, job.source_name, target)
                self.store.transition(job.id, job.state, expect=[job.state],
                                      delivery_error=None, note=f"outcome delivered to {target}")
            return True

    def end(self, job: Job, kind: str | None = None) -> Job:
        """A job that has just ended: its outcome delivered, then the event
        ``kind`` (the state it ended in unless given) with the job as it is
        now; the job as it is now."""
        self.finalize(job)
        job = self.store.get(job.id)
        self.events.emit(kind or job.state, job)
        return job

    def loop(self) -> None:
        """The delivery thread: outcomes that could not be written are tried
        again until they are (or the daemon stops)."""
        while not self._stopping.wait(DELIVERY_RETRY_S):
            for job in self.store.undelivered():
                if self._stopping.is_set():
                    return
                if not self.store.is_local(job):
                    continue        # a farm: another host's outcome
                self.finalize(job)

    def where(self, job: Job) -> str:
        """``' -> done/NAME'``: where the job's outcome folder is (for the log)."""
        job = self.store.get(job.id)
        if not job.outcome_path:
            return ""
        path = Path(job.outcome_path)
        try:
            return f" -> {path.relative_to(Path.cwd())}"
        except ValueError:
            return f" -> {path}"

    def recover(self) -> set[str]:
        """Finish what a kill cut off in the store: requeue work, interrupt
        prints, complete outcomes. The claimed files the store knows (their
        work paths), for :meth:`daemon.intake.Intake.recover_claims`."""
        store = self.store
        for job, old in store.recover():
            if job.state == JobState.INTERRUPTED:
                log.warning("job %d %s: was printing when the daemon stopped: interrupted, "
                            "not printed again", job.id, job.source_name)
                self.events.emit("interrupted", job)
            else:
                log.info("job %d %s: cut off during %s; queued again", job.id, job.source_name,
                         old)
        known = set()
        for job in store.list():
            known.add(job.work_path)
            if job.state in TERMINAL and store.is_local(job) and (
                    self.outcomes.job_dir(job.id).exists() or not job.outcome_path
                    or job.delivery_error):
                try:
                    self.finalize(job)
                except Exception:   # a bug: the job shows as it is, the others go on
                    log.exception("job %d: outcome not delivered (internal error)", job.id)
        return known
