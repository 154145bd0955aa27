"""The run loop: inbox in, printed part (or a reason) out.

Threads, each with one job:

* the inbox watcher (:mod:`daemon.watcher`) claims complete files and
  :meth:`Service._on_claimed` records each as a job (or refuses it at once:
  symlink, too large, unknown type, duplicate);
* the slicer takes queued jobs oldest first, gives each a printer (its inbox
  subfolder's, or for the shared inbox the printer with the least work,
  first in list order on a tie), and runs it in a child process
  (:mod:`daemon.worker`): ``optimizing -> slicing -> ready``;
* one thread per printer streams its ready jobs (``printing -> done``);
* the control socket (:mod:`daemon.control`) answers status, pause, resume
  and cancel (:meth:`Service.handle_request`).

The job store (:mod:`daemon.jobs`) is the truth. Each printer is a
:class:`daemon.printers.PrinterSlot`; every outcome is delivered by
:class:`daemon.outcomes.Outcomes` (put together in ``WORK/jobs/<id>/out``,
moved into ``done/NAME`` or ``failed/NAME`` by one rename), so a kill at any
moment leaves either no outcome or a whole one, and a restart finishes what
was cut off (:meth:`Service.recover`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import signal
import stat
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon import jobs as J
from daemon.config import Config, printer_config
from daemon.control import ControlServer
from daemon.jobs import Job, JobStore, TransitionError
from daemon.outcomes import Outcomes, iso_utc, safe_stem
from daemon.printers import LINK_RETRY_S, PrinterSlot
from daemon.settings import DaemonSettings
from daemon.watcher import SHARED, Claimed, Inbox, InboxWatcher, display_name
from daemon.worker import OK, CANCELLED, WorkRequest, Worker, check_gcode_file

log = logging.getLogger("slicerd")

MODEL_SUFFIXES = (".stl", ".obj", ".ply", ".3mf")
GCODE_SUFFIXES = (".gcode", ".gco", ".g")


@dataclass(frozen=True)
class Paths:
    inbox: Path
    done: Path
    failed: Path
    work: Path
    claimed: Path
    jobs: Path
    db: Path
    socket: Path


def resolve_paths(settings: DaemonSettings, base: str | Path | None = None) -> Paths:
    """Absolute folders from the ``daemon`` section (relative to ``base``, the
    directory the daemon runs in)."""
    base = Path(base or os.getcwd()).absolute()

    def abs_(p: str) -> Path:
        return Path(os.path.normpath(base / Path(p).expanduser()))

    work = abs_(settings.work_dir)
    return Paths(inbox=abs_(settings.inbox), done=abs_(settings.done_dir),
                 failed=abs_(settings.failed_dir), work=work, claimed=work / "claimed",
                 jobs=work / "jobs",
                 db=abs_(settings.db_path) if settings.db_path else work / "slicerd.db",
                 socket=abs_(settings.socket_path) if settings.socket_path
                 else work / "control.sock")


class Service:
    def __init__(self, config: Config, overrides: tuple[str, ...] = (),
                 base_dir: str | Path | None = None):
        self.config = config
        self.settings = config.daemon
        self.paths = resolve_paths(self.settings, base_dir)
        self.outcomes = Outcomes(self.paths.done, self.paths.failed, self.paths.jobs)
        self.printers = [PrinterSlot(entry, printer_config(config, entry, overrides), i)
                         for i, entry in enumerate(config.printer_entries())]
        self._cv = threading.Condition()
        self._stopping = threading.Event()
        self._stop_prints = threading.Event()
        self._slicing_job: int | None = None
        self._slicing_stage: str | None = None
        self.started_at = time.time()
        self.store: JobStore | None = None
        self.worker: Worker | None = None
        self.watcher: InboxWatcher | None = None
        self.control: ControlServer | None = None
        self._threads: list[threading.Thread] = []
        self._signals: list[int] = []

    # -- start and stop --------------------------------------------------------

    def start(self) -> None:
        p = self.paths
        for folder in (p.work, p.claimed, p.jobs):
            folder.mkdir(parents=True, exist_ok=True)
        os.chmod(p.work, 0o700)
        p.done.mkdir(parents=True, exist_ok=True)
        p.failed.mkdir(parents=True, exist_ok=True)
        for slot in self.printers:
            (p.claimed / slot.name).mkdir(exist_ok=True)
        (p.claimed / SHARED).mkdir(exist_ok=True)
        # refuse to start beside a running daemon before touching its job store
        self.control = ControlServer(p.socket, self.handle_request)
        self.control.check_free()
        self.store = JobStore(p.db)
        inbox = Inbox(p.inbox, p.claimed, [s.name for s in self.printers],
                      self.settings.stable_time_s)
        if inbox.prepare():
            sample = Path(__file__).resolve().parents[1] / "gcode" / "samples" / "tilted-cube.stl"
            log.info("inbox %s created; drop a model into it, e.g. cp %s %s/", p.inbox, sample,
                     p.inbox)
        self.recover()
        self.worker = Worker(self.settings.job_timeout_s, self.settings.job_memory_mb)
        self._spawn(self._slicer_loop, "slicer")
        for slot in self.printers:
            slot.thread = self._spawn(self._printer_loop, f"printer-{slot.name}", slot)
        self.watcher = InboxWatcher(inbox, self._on_claimed, watch=self.settings.watch,
                                    poll_interval_s=self.settings.poll_interval_s)
        self.watcher.start()
        self.control.start()
        names = ", ".join(f"{s.name} ({s.entry.port})" for s in self.printers) or "none (slice only)"
        log.info("slicerd running: pid %d, printers: %s, job store %s", os.getpid(), names, p.db)

    def _spawn(self, target, name: str, *args) -> threading.Thread:
        thread = threading.Thread(target=self._guard, args=(target, name, *args), name=name,
                                  daemon=True)
        thread.start()
        self._threads.append(thread)
        return thread

    def _guard(self, target, name: str, *args) -> None:
        while not self._stopping.is_set() or name.startswith("printer-"):
            try:
                target(*args)
                return
            except Exception:
                log.exception("%s: internal error; restarting the loop in 2 s", name)
                if self._stopping.wait(2):
                    return

    def request_stop(self, signum: int | None = None) -> None:
        """SIGTERM/SIGINT: stop taking files; stop or finish the current print."""
        first = not self._stopping.is_set()
        how = self.settings.on_sigterm
        if not first:
            how = "stop"
        if first:
            log.info("stopping (%s): no new files or prints; current print: %s",
                     signal.Signals(signum).name if signum else "request",
                     "stopped safely" if how == "stop" else "finished first")
        elif not self._stop_prints.is_set():
            log.info("second stop request: cancelling the current print")
        self._stopping.set()
        if self.watcher is not None:
            self.watcher.stop_taking()
        if self.worker is not None and self._slicing_job is not None:
            self.worker.cancel(self._slicing_job)
        if how == "stop" and not self._stop_prints.is_set():
            self._stop_prints.set()
            for slot in self.printers:
                slot.cancel_print()
        with self._cv:
            self._cv.notify_all()

    def signal_handler(self, signum: int, frame=None) -> None:
        """For signal.signal: only records the signal (a handler must take no
        lock); :meth:`wait` acts on it in the main thread."""
        self._signals.append(signum)

    def wait(self) -> None:
        """Block until stopped and every thread has ended (main thread)."""
        while True:
            while self._signals:
                self.request_stop(self._signals.pop(0))
            if self._stopping.is_set() and not any(t.is_alive() for t in self._threads):
                break
            time.sleep(0.2)
        self.shutdown()

    def shutdown(self) -> None:
        if self.watcher is not None:
            self.watcher.stop_taking()
            self.watcher.join(5)
        if self.worker is not None:
            self.worker.kill_all()
        for slot in self.printers:
            try:
                slot.disconnect()
            except Exception:
                log.exception("printer %s: error while closing", slot.name)
        if self.control is not None:
            self.control.close()
        if self.store is not None:
            self.store.close()
        log.info("slicerd stopped")

    # -- recovery ----------------------------------------------------------------

    def recover(self) -> None:
        """Finish what a kill cut off: requeue work, interrupt prints, complete
        outcomes, and take claimed files that never became jobs."""
        store = self.store
        for job, old in store.recover():
            if job.state == J.INTERRUPTED:
                log.warning("job %d %s: was printing when the daemon stopped: interrupted, "
                            "not printed again", job.id, job.source_name)
            else:
                log.info("job %d %s: cut off during %s; queued again", job.id, job.source_name,
                         old)
        known = set()
        for job in store.list():
            known.add(job.work_path)
            if job.state in J.TERMINAL and self.outcomes.job_dir(job.id).exists() or (
                    job.state in J.TERMINAL and not job.outcome_path):
                self._finalize(job)
        names = {s.name for s in self.printers}
        for sub in sorted(self.paths.claimed.iterdir()):
            if not sub.is_dir():
                continue
            printer = None if sub.name == SHARED or sub.name not in names else sub.name
            for holder in sorted(sub.iterdir()):
                files = [p for p in holder.iterdir()] if holder.is_dir() else []
                if not files:
                    if holder.is_dir():
                        holder.rmdir()      # a claim that lost the race, or finished
                    continue
                for path in files:
                    if str(path) in known:
                        continue
                    st = os.lstat(path)
                    log.info("claimed file %s has no job yet (the daemon stopped after claiming "
                             "it); taking it now", display_name(path.name))
                    is_link = stat.S_ISLNK(st.st_mode)
                    self._on_claimed(Claimed(
                        source_name=display_name(path.name), printer=printer, work_path=path,
                        is_symlink=is_link, link_target=os.readlink(path) if is_link else None,
                        size_bytes=st.st_size))

    # -- intake ------------------------------------------------------------------

    def _on_claimed(self, claimed: Claimed) -> None:
        """Record a claimed file as a job, or refuse it with a one-line reason."""
        path = claimed.work_path
        name = claimed.source_name
        stem, suffix = os.path.splitext(name)
        suffix = suffix.lower()
        kind = "model" if suffix in MODEL_SUFFIXES else "gcode" if suffix in GCODE_SUFFIXES else None
        reason = None
        digest = ""
        if claimed.is_symlink:
            target = claimed.link_target or "?"
            resolved = os.path.normpath(os.path.join(str(self.paths.inbox), target))
            where = ("outside the inbox" if not resolved.startswith(str(self.paths.inbox) + os.sep)
                     else "inside the inbox")
            reason = (f"{name}: symbolic link to {display_name(target)} ({where}) refused; "
                      f"drop the file itself (nothing outside the inbox is read)")
        elif claimed.size_bytes > self.settings.max_file_size_mb * 1048576:
            reason = (f"{name}: file is {claimed.size_bytes / 1048576:.1f} MB, above the "
                      f"{self.settings.max_file_size_mb:g} MB cap (daemon.max_file_size_mb)")
        elif claimed.size_bytes == 0:
            reason = f"{name}: empty file (0 bytes)"
        elif kind is None:
            reason = (f"{name}: unsupported file type {suffix or '(none)'!r}; expected one of "
                      f"{', '.join(MODEL_SUFFIXES + GCODE_SUFFIXES)}")
        if reason is None:
            try:
                digest = _sha256_nofollow(path)
            except OSError as exc:
                reason = f"{name}: cannot read: {exc.strerror or exc}"
        if reason is None and not self.settings.reprocess_duplicates:
            dup = self.store.find_duplicate(digest)
            if dup is not None:
                reason = (f"{name}: same content as job {dup.id} ({dup.source_name}, {dup.state}); "
                          f"not processed again (set daemon.reprocess_duplicates: true to do so)")
        state = J.FAILED if reason else J.QUEUED
        job = self.store.add(name=safe_stem(stem), source_name=name, kind=kind or "unknown",
                             work_path=str(path), sha256=digest, size_bytes=claimed.size_bytes,
                             inbox_printer=claimed.printer, state=state, reason=reason)
        if reason:
            log.warning("job %d refused: %s", job.id, reason)
            self._finalize(job)
        else:
            log.info("job %d queued: %s (%s, %d bytes%s)", job.id, name, kind,
                     claimed.size_bytes, f", for {claimed.printer}" if claimed.printer else "")
            with self._cv:
                self._cv.notify_all()

    # -- slicing -----------------------------------------------------------------

    def _pick_printer(self, job: Job) -> PrinterSlot | None:
        if not self.printers:
            return None
        if job.inbox_printer:
            for slot in self.printers:
                if slot.name == job.inbox_printer:
                    return slot
        load = {s.name: 0 for s in self.printers}
        for other in self.store.list(states=(J.OPTIMIZING, J.SLICING, J.READY, J.PRINTING)):
            if other.printer in load:
                load[other.printer] += 1
        return min(self.printers, key=lambda s: (load[s.name] + (s.job_id is not None)
                                                 + (s.offline_reason is not None) * 1000,
                                                 s.index))

    def _slicer_loop(self) -> None:
        while not self._stopping.is_set():
            with self._cv:
                queued = self.store.list(states=[J.QUEUED], limit=1)
                if not queued:
                    self._cv.wait(1.0)
                    continue
            self._slice(queued[0])

    def _slice(self, job: Job) -> None:
        slot = self._pick_printer(job)
        config = slot.config if slot else self.config
        first = J.OPTIMIZING if job.kind == "model" else J.QUEUED
        try:
            job = self.store.transition(job.id, first, expect=[J.QUEUED],
                                        printer=slot.name if slot else None,
                                        attempts=job.attempts + 1)
        except TransitionError:
            return  # cancelled meanwhile
        job_dir = self.outcomes.job_dir(job.id)
        job_dir.mkdir(exist_ok=True)
        gcode_path = (job_dir / f"{job.name}.a{job.attempts}.gcode" if job.kind == "model"
                      else Path(job.work_path))
        request = WorkRequest(job_id=job.id, kind=job.kind, input_path=job.work_path,
                              display_name=job.source_name, gcode_path=str(gcode_path),
                              config=config)
        self._slicing_job, self._slicing_stage = job.id, first
        log.info("job %d %s: %s%s", job.id, job.source_name,
                 "optimizing" if job.kind == "model" else "checking G-code",
                 f" for printer {slot.name}" if slot else "")

        def on_stage(stage: str) -> None:
            state = _STAGE_STATES.get(stage)
            if state and state != self._slicing_stage:
                try:
                    self.store.transition(job.id, state, expect=[J.OPTIMIZING, J.SLICING])
                    self._slicing_stage = state
                except TransitionError:
                    pass

        try:
            if job.kind == "gcode" and job.size_bytes <= _INPROCESS_GCODE_BYTES:
                outcome = check_gcode_file(request)   # a text scan: no child needed
            else:
                outcome = self.worker.run(request, on_stage)
        finally:
            self._slicing_job = self._slicing_stage = None
        current = self.store.get(job.id)
        if current.state in J.TERMINAL:
            return
        if outcome.status == OK:
            result = json.dumps(outcome.result)
            if slot is None:
                job = self.store.transition(job.id, J.DONE, gcode_path=str(gcode_path),
                                            result_json=result)
                log.info("job %d %s: sliced in %.1f s (no printer): done", job.id,
                         job.source_name, outcome.seconds)
                self._finalize(job)
            else:
                self.store.transition(job.id, J.READY, gcode_path=str(gcode_path),
                                      result_json=result)
                log.info("job %d %s: ready for %s (%.1f s)", job.id, job.source_name, slot.name,
                         outcome.seconds)
                with self._cv:
                    self._cv.notify_all()
        elif outcome.status == CANCELLED and self._stopping.is_set():
            # cut off by a stop: slice again on the next start
            self.store.transition(job.id, J.QUEUED, note="stopped while slicing; queued again",
                                  gcode_path=None)
        elif outcome.status == CANCELLED:
            job = self.store.transition(job.id, J.CANCELLED, reason=f"{job.source_name}: "
                                                                    f"cancelled while slicing")
            self._finalize(job)
        else:
            job = self.store.transition(job.id, J.FAILED, reason=outcome.reason)
            log.warning("job %d failed: %s", job.id, job.reason)
            self._finalize(job)

    # -- printing ----------------------------------------------------------------

    def _next_ready(self, slot: PrinterSlot) -> Job | None:
        for job in self.store.list(states=[J.READY]):
            if job.printer == slot.name:
                return job
        return None

    def _printer_loop(self, slot: PrinterSlot) -> None:
        retry_at = 0.0
        while True:
            with self._cv:
                if self._stopping.is_set():
                    return
                job = self._next_ready(slot) if slot.takes_jobs() else None
                if job is None or time.monotonic() < retry_at:
                    self._cv.wait(1.0)
                    continue
            if not slot.connect(self.paths.work):
                retry_at = time.monotonic() + LINK_RETRY_S
                continue
            self._print(slot, job)

    def _print(self, slot: PrinterSlot, job: Job) -> None:
        try:
            job = self.store.transition(job.id, J.PRINTING, expect=[J.READY])
        except TransitionError:
            return
        log.info("job %d %s: printing on %s", job.id, job.source_name, slot.name)
        result = slot.print_job(job.id, job.gcode_path, self.outcomes.printer_log(job))
        state = result.get("state")
        message = result.get("message") or ""
        if state == "done":
            new, reason = J.DONE, None
        elif state == "cancelled" and self._stop_prints.is_set():
            new, reason = J.INTERRUPTED, (f"{job.source_name}: print stopped because the daemon "
                                          f"was stopped (daemon.on_sigterm: stop)")
        elif state == "cancelled":
            new, reason = J.CANCELLED, f"{job.source_name}: print cancelled"
        elif state == "interrupted":
            new, reason = J.INTERRUPTED, f"{job.source_name}: print interrupted: {message}"
        else:
            new, reason = J.FAILED, f"{job.source_name}: print failed: {message}"
        job = self.store.transition(job.id, new, reason=reason, print_json=json.dumps(result))
        log.info("job %d %s: %s%s", job.id, job.source_name, new,
                 f" ({reason})" if reason and new != J.DONE else
                 f" in {result.get('seconds', 0):.1f} s")
        self._finalize(job)
        if result.get("link_lost"):
            slot.disconnect()

    # -- outcomes ----------------------------------------------------------------

    def _finalize(self, job: Job) -> None:
        """Deliver the job's outcome folder (once; see :mod:`daemon.outcomes`)."""
        job = self.store.get(job.id)
        self.outcomes.deliver(job, self.store.events(job.id),
                              lambda target: self.store.update(job.id, outcome_path=str(target)))

    # -- control -----------------------------------------------------------------

    def handle_request(self, request: dict) -> dict:
        cmd = request.get("cmd")
        job_id = request.get("job")
        if job_id is not None:
            try:
                job_id = int(job_id)
                self.store.get(job_id)
            except (TypeError, ValueError, KeyError):
                return {"ok": False, "error": f"no job {request.get('job')!r}"}
        if cmd == "status":
            return {"ok": True, "status": self.status()}
        if cmd in ("pause", "resume"):
            return self._pause_resume(cmd, job_id)
        if cmd == "cancel":
            return self._cancel(job_id)
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def status(self) -> dict[str, Any]:
        printers = [slot.status() for slot in self.printers]
        active = [j.summary() for j in self.store.list(states=J.ACTIVE)]
        for item in active:
            if item["id"] == self._slicing_job:
                item["stage"] = self._slicing_stage
        return {"pid": os.getpid(), "started_at": iso_utc(self.started_at),
                "stopping": self._stopping.is_set(), "inbox": str(self.paths.inbox),
                "watch": self.watcher.mode if self.watcher else None,
                "printers": printers, "queue": active,
                "recent": [j.summary() for j in self.store.recent(10) if j.state in J.TERMINAL],
                "counts": self.store.counts()}

    def _pause_resume(self, cmd: str, job_id: int | None) -> dict:
        slots = self.printers
        if job_id is not None:
            slots = [s for s in self.printers if s.job_id == job_id]
            if not slots:
                state = self.store.get(job_id).state
                return {"ok": False, "error": f"job {job_id} is {state}, not printing; only a "
                                              f"print can be {cmd}d"}
        for slot in slots:
            slot.set_paused(cmd == "pause")
        with self._cv:
            self._cv.notify_all()
        names = ", ".join(s.name for s in slots) or "no printer"
        log.info("%s: %s", cmd, names)
        return {"ok": True, "message": f"{cmd}d {names}"}

    def _cancel(self, job_id: int | None) -> dict:
        if job_id is None:
            printing = [s for s in self.printers if s.job_id is not None]
            if len(printing) != 1:
                return {"ok": False, "error": "name the job to cancel (slicerd status lists "
                                              "them)" if printing or self.store.list(
                                                  states=J.ACTIVE) else "nothing to cancel"}
            job_id = printing[0].job_id
        job = self.store.get(job_id)
        if job.state in J.TERMINAL:
            return {"ok": False, "error": f"job {job_id} is {job.state}; nothing to cancel"}
        if job.state in (J.QUEUED, J.READY):
            try:
                job = self.store.transition(job_id, J.CANCELLED, expect=[J.QUEUED, J.READY],
                                            reason=f"{job.source_name}: cancelled before "
                                                   f"{'printing' if job.state == J.READY else 'slicing'}")
                self._finalize(job)
                return {"ok": True, "message": f"cancelled job {job_id}"}
            except TransitionError:
                job = self.store.get(job_id)
        if job.state in (J.OPTIMIZING, J.SLICING, J.QUEUED):
            self.worker.cancel(job_id)
            return {"ok": True, "message": f"cancelling job {job_id} (slicing)"}
        for slot in self.printers:
            if slot.cancel_print(job_id):
                return {"ok": True, "message": f"cancelling job {job_id} (printing on "
                                               f"{slot.name})"}
        return {"ok": False, "error": f"job {job_id} is {job.state}; try again"}


# .gcode files up to this size are checked in the daemon; larger ones in a
# limited child like models (the check holds the file's commands in memory)
_INPROCESS_GCODE_BYTES = 16 * 1024 * 1024

# gcode.pipeline's stage names -> job states
_STAGE_STATES = {"loading": J.OPTIMIZING, "optimizing": J.OPTIMIZING, "slicing": J.SLICING,
                 "measuring": J.SLICING, "toolpaths": J.SLICING, "writing": J.SLICING}


def _sha256_nofollow(path: Path) -> str:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    digest = hashlib.sha256()
    with os.fdopen(fd, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()

