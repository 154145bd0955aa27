"""The one request path: every command and read that either face makes of the daemon.

The control socket hands each :class:`daemon.api.Request` to
:meth:`Commands.reply` (the reply as a dict, its wire form); the HTTP face
calls :meth:`Commands.handle` (an :class:`daemon.api.Answer`, or an
:class:`daemon.api.ApiError` whose kind it maps to a status code) and the
reads below, and nothing else of the daemon. Commands: ``status``, ``pause``,
``resume``, ``cancel``, ``ready`` (the bed is clear; a halted printer is
reset), ``queue``, ``move``, ``retry``, and a client's manual ``gcode``
(lines for an idle printer), ``connect`` and ``disconnect``.

A request runs on its face's thread (a control connection's, an HTTP worker
thread); what a printer's link does is left to that printer's thread
(:meth:`daemon.printing.Printing.request_reset`).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable

from daemon.api import Answer, ApiError, ErrorKind, Request
from daemon.config import Config
from daemon.delivery import Delivery
from daemon.intake import Intake
from daemon.job_store import ACTIVE, TERMINAL, Job, JobState, JobStore, TransitionError
from daemon.notify import JobEvents
from daemon.outcomes import Outcomes, iso_utc
from daemon.link.protocol import clean_command, command_words, temperature_problem
from daemon.printers import ManualRequest, PrinterSlot, find_slot
from daemon.printing import Printing
from daemon.queueing import history_rows, queue_rows, retry_job
from daemon.run_state import RunState
from daemon.settings import DaemonSettings, Paths
from daemon.slicing import Slicing, slicing_config
from daemon.watcher import Claimed

log = logging.getLogger("slicerd")

# `slicerd ready` on a halted printer waits this long for the reset's outcome (the
# control socket's clients give up after 10 s)
RESET_WAIT_S = 8.0
MANUAL_WAIT_S = 8.0      # a manual request's answer waits this long for the printer's thread


class Commands:
    """The request API over the service's parts (see :class:`daemon.service.Service`)."""

    def __init__(self, *, settings: DaemonSettings, config: Config, paths: Paths,
                 store: JobStore, printers: list[PrinterSlot], outcomes: Outcomes,
                 intake: Intake, slicing: Slicing, printing: Printing, delivery: Delivery,
                 events: JobEvents, run: RunState, watching: Callable[[], str | None],
                 started_at: float):
        self.settings = settings
        self._config = config
        self._paths = paths
        self._store = store
        self._printers = printers
        self._outcomes = outcomes
        self._intake = intake
        self._slicing = slicing
        self._printing = printing
        self._delivery = delivery
        self._events = events
        self._run = run
        self._watching = watching
        self._started_at = started_at

    # -- requests ------------------------------------------------------------------

    def reply(self, request: Request) -> dict[str, Any]:
        """:meth:`handle` in the control socket's words: the answer's or the
        refusal's dict."""
        try:
            return self.handle(request).as_dict()
        except ApiError as exc:
            return exc.as_dict()

    def handle(self, request: Request) -> Answer:
        """One request (read by :func:`daemon.api.parse_request`); an
        :class:`ApiError` with its kind when it is refused."""
        cmd, job_id = request.cmd, request.job
        if job_id is not None:
            self.job(job_id)
        if cmd == "status":
            return Answer(status=self.status())
        if cmd in ("pause", "resume"):
            return self._pause_resume(cmd, job_id)
        if cmd == "cancel":
            return self._cancel(job_id)
        if cmd == "ready":
            return self._ready(request.printer, job_id)
        if cmd == "queue":
            return Answer(queue=self.queue())
        if cmd == "move":
            where = self._store.move(job_id, request.position)
            self._run.wake()
            log.info("job %d: moved to queue position %d", job_id, where)
            return Answer(f"job {job_id} is now at queue position {where}")
        if cmd == "retry":
            old = self._store.get(job_id)
            job = retry_job(self._store, self._paths.claimed, job_id,
                            self._intake.base_config(old.inbox_printer, old.profile))
            log.info("job %d queued: %s, a retry of job %d", job.id, job.source_name, job_id)
            self._events.emit("queued", job)
            self._run.wake()
            return Answer(f"job {job_id} queued again as job {job.id}", job=job.id)
        if cmd in ("gcode", "connect", "disconnect"):
            return self._manual(cmd, request.printer, request.lines or ())
        raise ApiError(ErrorKind.BAD_INPUT, f"unknown command {cmd!r}")

    def _one_slot(self, name: str | None) -> PrinterSlot:
        """The printer named, or the only one there is."""
        if name:
            return self._slot(name)
        if len(self._printers) != 1:
            raise ApiError(ErrorKind.BAD_INPUT if self._printers else ErrorKind.NOT_FOUND,
                           f"name the printer: {', '.join(s.name for s in self._printers)}"
                           if self._printers else "no printer is configured")
        return self._printers[0]

    def _manual(self, cmd: str, name: str | None, lines: tuple[str, ...]) -> Answer:
        """A client's manual request (G-code lines for an idle printer, connect,
        disconnect): checked here, run by the printer's thread
        (:meth:`daemon.printing.Printing.manual`). Lines are refused while a job
        prints, when a command is not in ``daemon.manual_gcode_allow``, and when
        a temperature is above the printer profile's maximum; none is sent then."""
        slot = self._one_slot(name)
        if slot.job_id is not None or self._printing.busy(slot):
            raise ApiError(ErrorKind.CONFLICT,
                           f"printer {slot.name} is printing job {slot.job_id}; "
                           + ("manual G-code waits until the print has ended" if cmd == "gcode"
                              else f"{cmd} acts on a printer that is not printing "
                                   f"(cancel the print first)"))
        if cmd == "gcode":
            if slot.halted is not None:
                raise ApiError(ErrorKind.CONFLICT, f"printer {slot.name} is halted "
                               f"({slot.halted['reason']}); slicerd ready {slot.name} resets it")
            if slot.link is None:
                raise ApiError(ErrorKind.CONFLICT, f"printer {slot.name} is not connected ("
                               f"{slot.offline_reason or 'disconnected'})")
            allowed = {c.upper() for c in self.settings.manual_gcode_allow}
            for line in lines:
                code, _ = command_words(clean_command(line))
                if code not in allowed:
                    raise ApiError(ErrorKind.BAD_INPUT,
                                   f"{line!r}: {code or 'not a G-code command'} is not in "
                                   f"daemon.manual_gcode_allow; nothing sent")
                problem = temperature_problem(clean_command(line), slot.config.printer)
                if problem:
                    raise ApiError(ErrorKind.BAD_INPUT, f"{line!r}: {problem}; nothing sent")
        request = ManualRequest(cmd, lines)
        if not self._printing.manual(slot, request, MANUAL_WAIT_S):
            return Answer(f"printer {slot.name}: {cmd} handed to its thread; slicerd status "
                          f"shows how it went")
        if request.error:
            raise ApiError(ErrorKind.CONFLICT, f"printer {slot.name}: {cmd}: {request.error}")
        return Answer(f"printer {slot.name}: " + (f"{len(lines)} G-code line(s) sent"
                                                  if cmd == "gcode" else f"{cmd}ed"))

    def _slot(self, name: str) -> PrinterSlot:
        """The printer called ``name``; not found, naming the printers there are."""
        slot = find_slot(self._printers, name)
        if slot is None:
            raise ApiError(ErrorKind.NOT_FOUND,
                           f"no printer {name!r}; printers: "
                           f"{', '.join(s.name for s in self._printers) or 'none'}")
        return slot

    def _ready(self, name: str | None, job_id: int | None = None) -> Answer:
        """``slicerd ready [PRINTER]``: a person says the bed is clear (and, for a
        halted printer, that it may be reset: :meth:`_reset`); with ``job_id``
        (a client's "print this file"), that held job is the one released."""
        printing = self._printing
        if job_id is not None and not name:
            name = self.job(job_id).printer
        if name:
            slot = self._slot(name)
        else:
            waiting = [s for s in self._printers
                       if (s.bed_wait is not None or s.halted is not None or printing.held(s))
                       and s.job_id is None and not printing.busy(s)]
            if not waiting:
                return Answer("no printer is waiting for bed clear")
            if len(waiting) > 1:
                raise ApiError(ErrorKind.BAD_INPUT,
                               f"name the printer: {', '.join(s.name for s in waiting)} wait "
                               f"for bed clear")
            slot = waiting[0]
        if slot.job_id is not None or printing.busy(slot):
            job = slot.job_id or (slot.bed_wait or {}).get("job")
            raise ApiError(ErrorKind.CONFLICT,
                           f"printer {slot.name} is printing job {job}; say ready once that "
                           f"print has ended and its bed is clear")
        reset = ""
        if slot.halted is not None:
            answer = self._reset(slot)
            if slot.halted is not None:
                return answer
            reset = answer.message
        held = printing.release(slot, job_id)
        if not printing.open_gate(slot) and held is None:
            return Answer(reset or f"printer {slot.name} was not waiting for bed clear")
        log.info("printer %s: bed clear (slicerd ready); the next job may start", slot.name)
        return Answer((f"{reset}; " if reset else "") +
                      f"printer {slot.name}: bed clear; the next job may start"
                      + (f" (job {held.id} released)" if held else ""))

    def _reset(self, slot: PrinterSlot) -> Answer:
        """A halted printer reset by its thread (the one that owns its link), the
        answer once it has tried (or after RESET_WAIT_S: status tells the rest)."""
        if not self._printing.request_reset(slot, RESET_WAIT_S):
            return Answer(f"printer {slot.name}: resetting after its halt; slicerd status "
                          f"shows when it is back")
        if slot.halted is not None:
            why = slot.halted.get("reset_error") or slot.halted["reason"]
            raise ApiError(ErrorKind.CONFLICT, f"printer {slot.name}: still halted: {why}")
        log.info("printer %s: reset after its halt (slicerd ready)", slot.name)
        return Answer(f"printer {slot.name}: reset and connected; its jobs go on")

    def _pause_resume(self, cmd: str, job_id: int | None) -> Answer:
        slots = self._printers
        if job_id is not None:
            slots = [s for s in self._printers if s.job_id == job_id]
            if not slots:
                state = self._store.get(job_id).state
                raise ApiError(ErrorKind.CONFLICT,
                               f"job {job_id} is {state}, not printing; only a print can be "
                               f"{cmd}d")
        for slot in slots:
            slot.set_paused(cmd == "pause")
        self._run.wake()
        names = ", ".join(s.name for s in slots) or "no printer"
        log.info("%s: %s", cmd, names)
        return Answer(f"{cmd}d {names}")

    def _cancel(self, job_id: int | None) -> Answer:
        if job_id is None:
            printing = [s for s in self._printers if s.job_id is not None]
            if len(printing) != 1:
                if printing or self._store.list(states=ACTIVE):
                    raise ApiError(ErrorKind.BAD_INPUT, "name the job to cancel (slicerd "
                                                        "status lists them)")
                raise ApiError(ErrorKind.CONFLICT, "nothing to cancel")
            job_id = printing[0].job_id
        job = self._store.get(job_id)
        if job.state in TERMINAL:
            raise ApiError(ErrorKind.CONFLICT, f"job {job_id} is {job.state}; nothing to cancel")
        if job.state in (JobState.QUEUED, JobState.READY):
            before = "printing" if job.state == JobState.READY else "slicing"
            try:
                job = self._store.transition(
                    job_id, JobState.CANCELLED, expect=[JobState.QUEUED, JobState.READY],
                    reason=f"{job.source_name}: cancelled before {before}")
                self._delivery.end(job)
                return Answer(f"cancelled job {job_id}")
            except TransitionError:
                job = self._store.get(job_id)
        if job.state in (JobState.OPTIMIZING, JobState.SLICING, JobState.QUEUED):
            self._slicing.cancel(job_id)
            log.info("job %d %s: cancel requested while %s", job_id, job.source_name, job.state)
            return Answer(f"cancelling job {job_id} (slicing)")
        for slot in self._printers:
            if slot.cancel_print(job_id):
                return Answer(f"cancelling job {job_id} (printing on {slot.name})")
        raise ApiError(ErrorKind.CONFLICT, f"job {job_id} is {job.state}; try again")

    # -- reads ---------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """``slicerd status``: the daemon, its printers (with each print's
        ETA), the active jobs, the recent ones and the counts."""
        printers = [dict(slot.status(), auto_start=slot.entry.auto_start,
                         bed_wait=slot.bed_wait) for slot in self._printers]
        for slot, p in zip(self._printers, printers):
            # the ETA from the G-code's own estimate (daemon.progress)
            estimate = self._printing.estimate(slot)
            if estimate is not None and p.get("progress"):
                p["progress"] = dict(p["progress"], eta_s=estimate.eta_s, layer=estimate.layer,
                                     layers=estimate.layers)
        undelivered = self._store.undelivered()
        active = [j.summary() for j in self._store.list(states=ACTIVE) + undelivered]
        slicing = self.slicing_progress()
        for item in active:
            if item["id"] == self._slicing.job_id:
                item["stage"] = self._slicing.stage
                item["slicing_progress"] = slicing
        for p in printers:
            # the job being sliced for this printer, with its stage and ETA
            p["slicing"] = None
            if slicing is not None and slicing["printer"] == p["name"]:
                p["slicing"] = slicing
        return {"pid": os.getpid(), "started_at": iso_utc(self._started_at),
                "stopping": self._run.stopping.is_set(), "inbox": str(self._paths.inbox),
                "watch": self._watching(),
                "printers": printers, "queue": active,
                "recent": [j.summary() for j in self._store.recent(10)
                           if j.state in TERMINAL and not j.delivery_error],
                "counts": self._store.counts(),
                # a farm (daemon.store: postgresql): every host and printer of it
                **({"farm": self._store.farm()} if self._store.shared else {})}

    def slicing_progress(self) -> dict[str, Any] | None:
        """The job being optimized or sliced: ``job``, ``file``, ``printer`` and
        its pipeline's last report (:meth:`gcode.progress.StageProgress.as_dict`:
        ``stage``, ``fraction``, ``overall``, ``elapsed_s``, ``eta_s``); None
        when no model is being sliced or it has not reported yet."""
        job_id, progress = self._slicing.job_id, self._slicing.progress
        if job_id is None or progress is None:
            return None
        job = self._store.get(job_id)
        report = progress.as_dict()
        # a stage without a fraction reports once: its clock goes on since
        age = max(time.monotonic() - self._slicing.progress_at, 0.0)
        report["elapsed_s"] += age
        if report["eta_s"] is not None:
            report["eta_s"] = max(report["eta_s"] - age, 0.0)
        return dict(report, job=job_id, file=job.source_name,
                    printer=job.printer or job.inbox_printer)

    def queue(self, printers: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
        """``slicerd queue``: the queue's rows (:func:`daemon.queueing.queue_rows`),
        each ETA from ``printers`` (the status's printers; None: each printer's
        own status); the job being sliced has its ``slicing_progress``
        (:meth:`slicing_progress`), the others None."""
        if printers is None:
            printers = [s.status() for s in self._printers]
        rows = queue_rows(self._store, printers)
        slicing = self.slicing_progress()
        for row in rows:
            row["slicing_progress"] = slicing if slicing and row["id"] == slicing["job"] else None
        return rows

    def history(self) -> list[dict[str, Any]]:
        """``slicerd history``: every finished job, oldest first."""
        return history_rows(self._store)

    def job(self, job_id: int) -> Job:
        """One job; not found when there is none of that id."""
        try:
            return self._store.get(job_id)
        except KeyError:
            raise ApiError(ErrorKind.NOT_FOUND, f"no job {job_id}") from None

    def events(self, job_id: int) -> list[tuple[float, str, str | None]]:
        """The job's events: ``(at, state, note)``, oldest first."""
        return self._store.events(job_id)

    def jobs(self, states: Iterable[JobState] | None = None) -> list[Job]:
        """The jobs in ``states`` (None: every job), by id."""
        return self._store.list(states=states)

    def recent(self, limit: int) -> list[Job]:
        """The last ``limit`` jobs, newest first."""
        return self._store.recent(limit)

    def printer(self, name: str) -> dict[str, Any]:
        """The printer's status (``job``: the job it prints); not found,
        naming the printers there are."""
        return self._slot(name).status()

    def printer_settings(self, name: str):
        """The printer's profile (its ``printer:`` section: bed, volume, limits)."""
        return self._slot(name).config.printer

    # -- files ---------------------------------------------------------------------

    def open_file(self, path: str | os.PathLike) -> BinaryIO:
        """A file the daemon keeps (a job's G-code), read without following a
        link (:meth:`daemon.outcomes.Outcomes.open`); OSError when it is not there."""
        return self._outcomes.open(path)

    def open_gcode(self, job: Job) -> BinaryIO | None:
        """The job's G-code, wherever it is kept now (its work folder, its
        outcome folder, the file itself for a G-code job), or None."""
        candidates = [Path(job.gcode_path)] if job.gcode_path else []
        if job.outcome_path:
            out = Path(job.outcome_path)
            candidates += [p for p in sorted(out.glob("*.gcode"))]
            if job.kind == "gcode":
                candidates.append(out / job.source_name)
        if job.kind == "gcode":
            candidates.append(Path(job.work_path))
        return self._first_kept(candidates)

    def open_model(self, job: Job) -> BinaryIO:
        """The job's model as it was dropped; not found when it is no longer kept."""
        candidates = [Path(job.outcome_path) / job.source_name] if job.outcome_path else []
        candidates.append(Path(job.work_path))
        model = self._first_kept(candidates)
        if model is None:
            raise ApiError(ErrorKind.NOT_FOUND,
                           f"job {job.id}: its model {job.source_name} is no longer kept")
        return model

    def _first_kept(self, candidates: list[Path]) -> BinaryIO | None:
        for path in candidates:
            try:
                return self._outcomes.open(path)
            except OSError:
                continue
        return None

    def slicing_config(self, job: Job) -> Config:
        """The profile ``job`` was sliced with on its printer, its sidecar
        applied (:func:`daemon.slicing.slicing_config`; SidecarError when the
        profile refuses it)."""
        return slicing_config(find_slot(self._printers, job.printer), self._config, job)

    def preview_path(self, job: Job) -> Path:
        """Where the job's layer preview is kept once made."""
        return self._outcomes.job_dir(job.id) / "preview.svg"

    # -- uploads -------------------------------------------------------------------

    @property
    def work(self) -> Path:
        """The work folder (the HTTP face's key and address files)."""
        return self._paths.work

    @property
    def inbox(self) -> Path:
        """The inbox (an upload is written into a hidden folder of it)."""
        return self._paths.inbox

    @property
    def claimed(self) -> Path:
        """The claim folders (a whole upload is renamed into them)."""
        return self._paths.claimed

    def in_inbox(self, relative: str) -> bool:
        """Whether ``relative`` names a file waiting in the inbox (never one outside it)."""
        path = Path(relative)
        return (not path.is_absolute() and ".." not in path.parts
                and (self._paths.inbox / relative).is_file())

    def folders(self) -> dict[str, tuple[str, ...]]:
        """The inbox's printer folders and each one's profile folders."""
        return {s.name: tuple(s.profiles) for s in self._printers}

    def take(self, claimed: Claimed) -> Job | None:
        """Record a file the face claimed (an upload) as a job, now
        (:meth:`daemon.intake.Intake.take`)."""
        return self._intake.take(claimed)

    def add_listener(self, listener: Callable[[str, dict[str, Any]], None]) -> None:
        """``listener(kind, fields)`` gets every job event, on the thread
        that emits it (it must not block)."""
        self._events.listeners.append(listener)
