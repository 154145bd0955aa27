"""The run loop: inbox in, printed part (or a reason) out.

Threads, each with one job:

* the inbox watcher (:mod:`daemon.watcher`) claims complete files and
  :meth:`Service._on_claimed` records each as a job (or refuses it at once:
  symlink, hard link to a private file, not a regular file, too large,
  unknown type, bad or late sidecar, duplicate); a claim it cannot record
  (a bug) is set aside into ``failed/`` (:meth:`Service._take`), never left
  in ``claimed/``;
* the slicer takes queued jobs in queue order (priority, then arrival;
  ``slicerd queue move`` reorders), gives each a printer (its inbox
  subfolder's, or for the shared inbox the printer with the least work,
  first in list order on a tie), and runs it in a child process
  (:mod:`daemon.worker`): ``optimizing -> slicing -> ready``;
* one thread per printer streams its ready jobs in queue order
  (``printing -> done``) while its bed-clear gate is open;
* the control socket (:mod:`daemon.control`) answers status, pause, resume,
  cancel, ready, move and retry (:meth:`Service.handle_request`);
* the notifier (:mod:`daemon.notify`) runs ``daemon.on_event`` and sends
  apprise messages, in order, off the run loop.

The bed-clear gate: a printer that is ``gated()`` (``auto_start: false``, or
one that ejects its own parts) is recorded in the job store as waiting for
bed clear when a print *starts* on it, so a kill during the print leaves it
waiting; after the print it stays so until ``slicerd ready`` (an ejecting
printer opens again by itself once its eject G-code has run after a print
that ended done). Jobs keep being sliced meanwhile and wait ``ready``.

Copies (a sidecar's ``copies: N``) are N jobs; the first is sliced and the
others take its G-code when it is ready (hard links), so the part is sliced
once and each copy is printed behind the gate like any job.

The job store (:mod:`daemon.job_store`) is the truth. Each printer is a
:class:`daemon.printers.PrinterSlot`; every outcome is delivered by
:class:`daemon.outcomes.Outcomes` (put together in ``WORK/jobs/<id>/out``,
moved into ``done/NAME`` or ``failed/NAME`` by one rename), so a kill at any
moment leaves either no outcome or a whole one, and a restart finishes what
was cut off (:meth:`Service.recover`).
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import signal
import stat
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon.config import Config, folder_profile_config, folder_profiles, printer_config
from daemon.control import ControlServer, Request
from daemon.job_store import ACTIVE, TERMINAL, Job, JobState, JobStore, QueueError, TransitionError
from daemon.notify import Notifier
from daemon.outcomes import Outcomes, iso_utc, safe_stem
from daemon.printers import (IDLE_TEMPERATURE_S, LINK_RETRY_S, WAITING_FOR_BED_CLEAR,
                             LinkError, PrinterSlot)
from daemon.progress import EtaTracker, StepReporter, progress_line, read_time_marks
from daemon.settings import DaemonSettings
from daemon.sidecar import SidecarError, job_config, read_sidecar
from daemon.queueing import queue_rows, retry_job
from daemon.watcher import (SHARED, Claimed, Inbox, InboxWatcher, display_name, holder_profile,
                            is_sidecar, sha256_nofollow)
from daemon.worker import (KERNELS_SLOW_NOTE, OK, CANCELLED, WorkRequest, Worker,
                           check_gcode_file)
from gcode import SAMPLE_MODEL
from gcode.errors import quote

log = logging.getLogger("slicerd")

MODEL_SUFFIXES = (".stl", ".obj", ".ply", ".3mf")
GCODE_SUFFIXES = (".gcode", ".gco", ".g")
PROGRESS_LOG_PERCENT = 10.0     # a log line per this much of a print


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
        for slot in self.printers:      # every folder profile read and checked once, here
            slot.profiles = {name: folder_profile_config(slot.config, path, overrides)
                             for name, path in folder_profiles(slot.entry).items()}
        self.notifier = Notifier(self.settings)
        self._busy: set[str] = set()    # printers inside _print (see _ready)
        self._cv = threading.Condition()
        self._stopping = threading.Event()
        self._stop_prints = threading.Event()
        self._deliver_lock = threading.Lock()
        self._slicing_job: int | None = None
        self._slicing_stage: str | None = None
        self._estimates: dict[str, Any] = {}    # printer -> its print's daemon.progress.Estimate
        self.started_at = time.time()
        self.store: JobStore | None = None
        self.worker: Worker | None = None
        self.watcher: InboxWatcher | None = None
        self.control: ControlServer | None = None
        self._threads: list[threading.Thread] = []
        self._signals: list[int] = []
        # faces besides the control socket (the HTTP server: daemon.http), each with
        # start() and close(), added by the command line; listeners get every
        # event as (kind, fields) on the thread that emits it and must not block
        self.faces: list = []
        self.listeners: list = []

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
                      self.settings.stable_time_s,
                      profiles={s.name: tuple(s.profiles) for s in self.printers})
        if inbox.prepare():
            log.info("inbox %s created; drop a model into it, e.g. cp %s %s/", p.inbox,
                     SAMPLE_MODEL, p.inbox)
        self.notifier.start()
        # prints a kill cut off: each printer is made safe as soon as it can be reached
        cut_off = {job.printer: job.id for job in self.store.list(states=[JobState.PRINTING])
                   if job.printer}
        self.recover()
        beds = self.store.beds_waiting()
        for slot in self.printers:
            if slot.name in cut_off:
                slot.unsafe = f"interrupted job {cut_off[slot.name]}"
            slot.bed_wait = beds.get(slot.name)
            if slot.bed_wait is not None:
                log.info("printer %s: waiting for bed clear (since job %s ended); "
                         "slicerd ready %s when it is clear", slot.name, slot.bed_wait["job"],
                         slot.name)
        self.worker = Worker(self.settings.job_timeout_s, self.settings.job_memory_mb)
        threading.Thread(target=self._warm_up, name="kernels", daemon=True).start()
        self._spawn(self._slicer_loop, "slicer")
        self._spawn(self._delivery_loop, "delivery")
        for slot in self.printers:
            slot.thread = self._spawn(self._printer_loop, f"printer-{slot.name}", slot,
                                      on_crash=lambda exc, slot=slot:
                                      self._printer_crashed(slot, exc))
        self.watcher = InboxWatcher(inbox, self._take, watch=self.settings.watch,
                                    poll_interval_s=self.settings.poll_interval_s)
        self.watcher.start()
        self.control.start()
        for face in self.faces:
            face.start()
        names = ", ".join(f"{s.name} ({s.entry.port})" for s in self.printers) or "none (slice only)"
        log.info("slicerd running: pid %d, printers: %s, job store %s", os.getpid(), names, p.db)

    def _warm_up(self) -> None:
        """Say so once when the job children's kernels take long to load
        (numba compiling them on the first run after an install)."""
        said = []
        state = self.worker.warm_up(lambda: (said.append(True), log.info(KERNELS_SLOW_NOTE)))
        if state is None or not (said or state.get("compiled") or state.get("error")):
            return
        if state.get("error"):
            log.warning("the optimizer's kernels could not be preloaded (%s); each job loads "
                        "them itself", state["error"])
        else:
            log.info("the optimizer's kernels are %s (%.0f s); models are sliced now",
                     "compiled and cached" if state.get("compiled") else "loaded",
                     state.get("seconds", 0.0))

    def _spawn(self, target, name: str, *args, on_crash=None) -> threading.Thread:
        thread = threading.Thread(target=self._guard, args=(target, name, *args), name=name,
                                  kwargs={"on_crash": on_crash}, daemon=True)
        thread.start()
        self._threads.append(thread)
        return thread

    def _guard(self, target, name: str, *args, on_crash=None) -> None:
        """Run a loop; a bug in it is logged with its traceback, ``on_crash(exc)``
        cleans up after it (a printer's: the one stop path), and the loop starts
        again."""
        while not self._stopping.is_set() or name.startswith("printer-"):
            try:
                target(*args)
                return
            except Exception as exc:
                log.exception("%s: internal error; restarting the loop in 2 s", name)
                if on_crash is not None:
                    try:
                        on_crash(exc)
                    except Exception:
                        log.exception("%s: cleaning up after the error failed", name)
                if self._stopping.wait(2):
                    return

    def request_stop(self, signum: int | None = None) -> None:
        """SIGTERM/SIGINT: stop taking files; stop or finish the current print."""
        first = not self._stopping.is_set()
        how = self.settings.on_sigterm
        if not first:
            how = "stop"
        if first:
            printing = [f"job {s.job_id} on {s.name}" for s in self.printers
                        if s.job_id is not None]
            doing = []
            if printing:
                doing.append(f"current print ({', '.join(printing)}): " +
                             ("stopped safely" if how == "stop" else "finished first"))
            if self._slicing_job is not None:
                doing.append(f"job {self._slicing_job} (slicing) is queued again for the "
                             f"next start")
            log.info("stopping (%s): no new files or prints%s",
                     signal.Signals(signum).name if signum else "request",
                     "; " + "; ".join(doing) if doing else "; nothing was printing")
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
                if slot.needs_safe_stop():      # heaters kept on for a job that never came
                    slot.make_safe()
                    log.info("printer %s: heaters off (the daemon stops)", slot.name)
            except LinkError as exc:
                log.warning("printer %s: heaters not switched off: %s", slot.name, exc)
            try:
                slot.disconnect()
            except Exception:
                log.exception("printer %s: error while closing", slot.name)
        if self.control is not None:
            self.control.close()
        for face in self.faces:
            face.close()
        self.notifier.close()
        if self.store is not None:
            self.store.close()
        log.info("slicerd stopped")

    # -- recovery ----------------------------------------------------------------

    def recover(self) -> None:
        """Finish what a kill cut off: requeue work, interrupt prints, complete
        outcomes, and take claimed files that never became jobs."""
        store = self.store
        for job, old in store.recover():
            if job.state == JobState.INTERRUPTED:
                log.warning("job %d %s: was printing when the daemon stopped: interrupted, "
                            "not printed again", job.id, job.source_name)
                self._emit("interrupted", job)
            else:
                log.info("job %d %s: cut off during %s; queued again", job.id, job.source_name,
                         old)
        known = set()
        for job in store.list():
            known.add(job.work_path)
            if job.state in TERMINAL and (self.outcomes.job_dir(job.id).exists()
                                            or not job.outcome_path or job.delivery_error):
                try:
                    self._finalize(job)
                except Exception:   # a bug: the job shows as it is, the others go on
                    log.exception("job %d: outcome not delivered (internal error)", job.id)
        names = {s.name for s in self.printers}
        for sub in sorted(self.paths.claimed.iterdir()):
            if sub.is_symlink() or not sub.is_dir():
                self._set_aside([sub], f"{display_name(sub.name)}: found in "
                                       f"{self.paths.claimed}, which holds only claim folders")
                continue
            printer = None if sub.name == SHARED or sub.name not in names else sub.name
            for holder in sorted(sub.iterdir()):
                try:
                    self._recover_claim(holder, printer, known)
                except Exception as exc:    # a bug: the claim goes to failed/, the rest on
                    log.exception("claim folder %s: cannot take it", holder)
                    files = ([f for f in holder.iterdir() if str(f) not in known]
                             if holder.is_dir() and not holder.is_symlink() else [holder])
                    self._set_aside(files, f"{display_name(holder.name)}: internal error while "
                                           f"taking the claim ({type(exc).__name__}); the "
                                           f"daemon's log has the traceback")

    def _recover_claim(self, holder: Path, printer: str | None, known: set[str]) -> None:
        """Take a claim folder the daemon stopped with: files claimed but not
        yet recorded become jobs (or refusals); whatever cannot be read goes to
        ``failed/`` with the reason. Never raises for what the folder holds."""
        if holder.is_symlink() or not holder.is_dir():
            self._set_aside([holder], f"{display_name(holder.name)}: not a claim folder (a "
                                      f"{'link' if holder.is_symlink() else 'file'} in "
                                      f"{holder.parent})")
            return
        files = []
        for path in sorted(holder.iterdir()):
            shown = display_name(path.name)
            if str(path) not in known and shown != path.name:
                # a name claimed before names were made safe: under its display name
                safe = holder / shown
                n = 1
                while os.path.lexists(safe):
                    n += 1
                    stem, suffix = os.path.splitext(shown)
                    safe = holder / f"{stem}-{n}{suffix}"
                os.rename(path, safe)
                path = safe
            files.append(path)
        if not files:
            holder.rmdir()      # a claim that lost the race, or finished
            return
        models = [f for f in files if not is_sidecar(f.name)]
        if _DERIVED_HOLDER.search(holder.name.partition("+")[0]) and not any(
                str(f) in known for f in files):
            # a copy or retry whose job was never recorded: its first job (or
            # the retried one) is in the store; taking it would start it anew
            log.info("claim folder %s: a copy or retry cut off before it was "
                     "recorded; dropped", holder.name)
            shutil.rmtree(holder, ignore_errors=True)
            return
        if not models:          # a late sidecar cut off before it was recorded
            models, late_for = files, "its model"
        else:
            late_for = None
        for path in models:
            if str(path) in known:
                continue
            st = os.lstat(path)
            log.info("claimed file %s has no job yet (the daemon stopped after claiming "
                     "it); taking it now", path.name)
            is_link = stat.S_ISLNK(st.st_mode)
            stem = os.path.splitext(path.name)[0]
            side = None if late_for else next(
                (f for f in files if f is not path and is_sidecar(f.name)
                 and os.path.splitext(f.name)[0] == stem), None)
            self._take(Claimed(
                source_name=path.name, printer=printer, work_path=path,
                is_symlink=is_link, link_target=os.readlink(path) if is_link else None,
                size_bytes=st.st_size, profile=holder_profile(holder.name),
                sidecar=side, late_for=late_for))

    # -- intake ------------------------------------------------------------------

    def take(self, claimed: Claimed) -> Job | None:
        """Record a file another face claimed (an HTTP upload) as a job, now:
        the job, failed with its reason when it is refused (None: a bug, the
        claim set aside, see :meth:`_take`)."""
        return self._take(claimed)

    def _take(self, claimed: Claimed) -> Job | None:
        """:meth:`_on_claimed`, and for a claim it could not record (a bug:
        the traceback is logged) the claimed files set aside into ``failed/``
        with the reason: a claim never stays behind in ``claimed/``."""
        try:
            return self._on_claimed(claimed)
        except Exception as exc:
            log.exception("%s: internal error while taking it", claimed.source_name)
            try:
                recorded = self.store.job_for_path(str(claimed.work_path))
            except Exception:
                recorded = None
            if recorded is None:
                self._set_aside([p for p in (claimed.work_path, claimed.sidecar) if p],
                                f"{claimed.source_name}: internal error while taking it "
                                f"({type(exc).__name__}); the daemon's log has the traceback")
            return recorded

    def _set_aside(self, paths: list[Path], reason: str) -> None:
        """Files that cannot become a job into ``failed/`` (see
        :meth:`daemon.outcomes.Outcomes.set_aside`), their claim folder removed
        when it is empty; the reason is logged. Its first word is the name."""
        if not paths:
            return
        first = paths[0]
        name = display_name(first.name)
        try:
            target = self.outcomes.set_aside(paths, os.path.splitext(name)[0], reason, name)
        except OSError as exc:
            log.error("%s; and it could not be set aside: %s", reason, exc)
            return
        for folder in {p.parent for p in paths}:
            if folder.parent.parent == self.paths.claimed:
                try:
                    folder.rmdir()
                except OSError:
                    pass
        log.warning("%s: set aside -> %s", reason, target)

    def _on_claimed(self, claimed: Claimed) -> Job:
        """Record a claimed file as a job, or refuse it with a one-line reason."""
        path = claimed.work_path
        name = claimed.source_name
        stem, suffix = os.path.splitext(name)
        suffix = suffix.lower()
        kind = "model" if suffix in MODEL_SUFFIXES else "gcode" if suffix in GCODE_SUFFIXES else None
        reason = None
        digest = ""
        if claimed.late_for is not None:
            kind = "sidecar"
            taken = next((j for j in self.store.recent(100) if j.source_name == claimed.late_for
                          and j.inbox_printer == claimed.printer), None)
            reason = (f"{name}: came after {claimed.late_for} was taken"
                      + (f" (job {taken.id})" if taken else "")
                      + f"; it was applied to no job and is not kept for a later "
                        f"{claimed.late_for}: drop a sidecar with its model, or before it")
        elif claimed.is_symlink:
            target = claimed.link_target or "?"
            resolved = os.path.normpath(os.path.join(str(self.paths.inbox), target))
            where = ("outside the inbox" if not resolved.startswith(str(self.paths.inbox) + os.sep)
                     else "inside the inbox")
            reason = (f"{name}: symbolic link to {quote(display_name(target))} ({where}) "
                      f"refused, and not kept; drop the file itself (nothing outside the inbox "
                      f"is read)")
        elif (refused := _not_taken(path, name)) is not None:
            reason, keep = refused
            if not keep:            # the file itself stays where it was linked from
                os.unlink(path)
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
                digest = sha256_nofollow(path)
            except OSError as exc:
                reason = f"{name}: cannot read: {exc.strerror or exc}"
        options: dict = {}
        if reason is None and claimed.sidecar is not None:
            try:
                options = read_sidecar(claimed.sidecar, display_name(claimed.sidecar.name),
                                       self._base_config(claimed.printer, claimed.profile))
            except SidecarError as exc:
                reason = str(exc)
            if reason is None and kind == "gcode" and (
                    options["orientation"] != "optimize" or options["layer_height_mm"]
                    or options["set"]):
                reason = (f"{display_name(claimed.sidecar.name)}: {name} is G-code, already "
                          f"sliced; its sidecar may only set copies, priority and hold")
        if reason is None and not self.settings.reprocess_duplicates \
                and claimed.origin == "inbox":      # an upload asks for another copy
            dup = self.store.find_duplicate(digest)
            if dup is not None:
                reason = (f"{name}: same content as job {dup.id} ({dup.source_name}, {dup.state}); "
                          f"not processed again (set daemon.reprocess_duplicates: true to do so)")
        state = JobState.FAILED if reason else JobState.QUEUED
        copies = options.get("copies", 1)
        fields = dict(name=safe_stem(stem), source_name=name, kind=kind or "unknown",
                      sha256=digest, size_bytes=claimed.size_bytes,
                      inbox_printer=claimed.printer, profile=claimed.profile,
                      options_json=json.dumps(options) if options else None,
                      priority=options.get("priority", 0))
        job = self.store.add(work_path=str(path), state=state, reason=reason,
                             copies=copies if copies > 1 else None,
                             copy_index=1 if copies > 1 else None, **fields)
        if reason:
            log.warning("job %d refused: %s", job.id, reason)
            self._finalize(job)
            return job
        log.info("job %d queued: %s (%s, %d bytes%s%s%s)", job.id, name, kind,
                 claimed.size_bytes, f", for {claimed.printer}" if claimed.printer else "",
                 f", profile {claimed.profile}" if claimed.profile else "",
                 f", copy 1 of {copies}" if copies > 1 else "")
        self._emit("queued", job)
        for index in range(2, copies + 1):
            work = self._claim_copy(path, claimed.sidecar, claimed.printer, claimed.profile,
                                    index)
            copy = self.store.add(work_path=str(work), parent_id=job.id, copies=copies,
                                  copy_index=index,
                                  **dict(fields, name=safe_stem(f"{stem}-copy{index}")))
            log.info("job %d queued: %s, copy %d of %d (prints job %d's G-code)", copy.id, name,
                     index, copies, job.id)
            self._emit("queued", copy)
        with self._cv:
            self._cv.notify_all()
        return job

    def _claim_copy(self, path: Path, sidecar: Path | None, printer: str | None,
                    profile: str | None, index: int) -> Path:
        """A claim folder of its own for a copy, holding the file (and its
        sidecar) as hard links, copies where links cannot be made."""
        holder = self.paths.claimed / (printer or SHARED) / (
            f"{time.time_ns():x}-{os.getpid()}-copy{index}" + (f"+{profile}" if profile else ""))
        holder.mkdir(parents=True)
        for item in (path, sidecar):
            if item is None:
                continue
            try:
                os.link(item, holder / item.name)
            except OSError:
                shutil.copy2(item, holder / item.name)
        return holder / path.name

    def _base_config(self, printer: str | None, profile: str | None) -> Config:
        """The profile a job of the inbox folder (printer, profile) slices
        with before its sidecar: the folder's, the printer's, or the main one."""
        slot = next((s for s in self.printers if s.name == printer), None)
        if slot is None:
            return self.printers[0].config if self.printers else self.config
        return slot.profiles.get(profile, slot.config) if profile else slot.config

    def _emit(self, kind: str, job: Job, **extra) -> None:
        """One notification event (see :mod:`daemon.notify`) for ``job``."""
        result = job.result or {}
        fields = dict(
            job_id=job.id, file=job.source_name, printer=job.printer or job.inbox_printer,
            reason=job.reason, job_state=job.state, outcome=job.outcome_path,
            profile=job.profile, copy=f"{job.copy_index}/{job.copies}" if job.copies else None,
            layer_height_mm=result.get("layer_height_mm"),
            estimated_time_s=result.get("estimated_time_s"), **extra)
        self.notifier.emit(kind, **fields)
        for listener in self.listeners:
            listener(kind, fields)

    # -- slicing -----------------------------------------------------------------

    def _pick_printer(self, job: Job) -> PrinterSlot | None:
        if not self.printers:
            return None
        if job.inbox_printer:
            for slot in self.printers:
                if slot.name == job.inbox_printer:
                    return slot
        load = {s.name: 0 for s in self.printers}
        for other in self.store.list(states=(JobState.OPTIMIZING, JobState.SLICING, JobState.READY, JobState.PRINTING)):
            if other.printer in load:
                load[other.printer] += 1
        return min(self.printers, key=lambda s: (load[s.name] + (s.job_id is not None)
                                                 + (s.bed_wait is not None)
                                                 + (s.offline_reason is not None
                                                    or s.halted is not None) * 1000,
                                                 s.index))

    def _slicer_loop(self) -> None:
        while not self._stopping.is_set():
            with self._cv:
                job = self._next_to_slice()
                if job is None:
                    self._cv.wait(1.0)
                    continue
            self._slice(job)

    def _next_to_slice(self) -> Job | None:
        """The first queued job in queue order that can go now: a copy waits
        for its first job's G-code (and takes it when it is there)."""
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
                self._finalize(failed)
                self._emit("failed", self.store.get(job.id))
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
            self.store.transition(copy.id, JobState.READY, expect=[JobState.QUEUED], gcode_path=str(target),
                                  result_json=parent.result_json, printer=parent.printer,
                                  note=f"copy {copy.copy_index} of {copy.copies}: prints job "
                                       f"{parent.id}'s G-code")
        except TransitionError:
            return True         # cancelled meanwhile
        log.info("job %d %s: copy %d of %d ready for %s (job %d's G-code)", copy.id,
                 copy.source_name, copy.copy_index, copy.copies, parent.printer, parent.id)
        return True

    def _slice(self, job: Job) -> None:
        slot = self._pick_printer(job)
        config = slot.config if slot else self.config
        if slot is not None and job.profile:
            config = slot.profiles.get(job.profile, config)
        options = job.options
        try:
            config = job_config(config, options, f"{job.name}.yaml") if options else config
        except SidecarError as exc:     # checked at intake; this printer's profile refuses it
            failed = self.store.transition(job.id, JobState.FAILED, expect=[JobState.QUEUED], reason=str(exc),
                                           printer=slot.name if slot else None)
            self._finalize(failed)
            self._emit("failed", self.store.get(job.id))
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
                      else Path(job.work_path))
        request = WorkRequest(job_id=job.id, kind=job.kind, input_path=job.work_path,
                              display_name=job.source_name, gcode_path=str(gcode_path),
                              config=config,
                              orientation=options.get("orientation", "optimize"),
                              layer_height_mm=options.get("layer_height_mm"),
                              quote_content=_readable_by_all(job.work_path))
        self._slicing_job, self._slicing_stage = job.id, first
        log.info("job %d %s: %s%s", job.id, job.source_name,
                 "optimizing" if job.kind == "model" else "checking G-code",
                 f" for printer {slot.name}" if slot else "")

        def on_stage(stage: str) -> None:
            state = _STAGE_STATES.get(stage)
            if state and state != self._slicing_stage:
                try:
                    self.store.transition(job.id, state, expect=[JobState.OPTIMIZING, JobState.SLICING])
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
        if current.state in TERMINAL:
            return
        if outcome.status == OK:
            result = json.dumps(outcome.result)
            if slot is None:
                job = self.store.transition(job.id, JobState.DONE, gcode_path=str(gcode_path),
                                            result_json=result)
                self._finalize(job)
                log.info("job %d %s: sliced in %.1f s (no printer): done%s", job.id,
                         job.source_name, outcome.seconds, self._where(job))
                self._emit("done", self.store.get(job.id))
            else:
                self.store.transition(job.id, JobState.READY, gcode_path=str(gcode_path),
                                      result_json=result)
                log.info("job %d %s: ready for %s (%.1f s)", job.id, job.source_name, slot.name,
                         outcome.seconds)
                parent = self.store.get(job.id)
                for copy in self.store.queue([JobState.QUEUED]):
                    if copy.parent_id == job.id:
                        self._take_parent_gcode(copy, parent)
                with self._cv:
                    self._cv.notify_all()
        elif outcome.status == CANCELLED and self._stopping.is_set():
            # cut off by a stop: slice again on the next start
            self.store.transition(job.id, JobState.QUEUED, note="stopped while slicing; queued again",
                                  gcode_path=None)
            log.info("job %d %s: stopped while slicing; queued again for the next start",
                     job.id, job.source_name)
        elif outcome.status == CANCELLED:
            job = self.store.transition(job.id, JobState.CANCELLED, reason=f"{job.source_name}: "
                                                                    f"cancelled while slicing")
            log.info("job %d %s: cancelled while slicing", job.id, job.source_name)
            self._finalize(job)
            self._emit("cancelled", self.store.get(job.id))
        else:
            job = self.store.transition(job.id, JobState.FAILED, reason=outcome.reason)
            self._finalize(job)
            log.warning("job %d failed: %s%s", job.id, job.reason, self._where(job))
            self._emit("failed", self.store.get(job.id))

    # -- printing ----------------------------------------------------------------

    def _next_ready(self, slot: PrinterSlot) -> Job | None:
        for job in self.store.queue([JobState.READY]):
            if job.printer == slot.name and not job.options.get("hold"):
                return job
        return None

    def _held(self, slot: PrinterSlot) -> Job | None:
        """The first ready job on ``slot`` held for ``slicerd ready`` (a sidecar's
        ``hold: true``, an upload's ``print=false``)."""
        return next((job for job in self.store.queue([JobState.READY])
                     if job.printer == slot.name and job.options.get("hold")), None)

    def _printer_loop(self, slot: PrinterSlot) -> None:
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
                if slot.halted is not None and not slot.reset(self.paths.work):
                    retry_at = time.monotonic() + LINK_RETRY_S
                slot.reset_done.set()
                with self._cv:
                    self._cv.notify_all()
            elif (slot.halted is None and slot.link is None and now >= retry_at
                  and not self._stopping.is_set()):
                if not slot.connect(self.paths.work):
                    retry_at = time.monotonic() + LINK_RETRY_S
            slot.make_safe_pending()
            if slot.link is not None and time.monotonic() >= read_at:
                # an idle printer's temperatures stay fresh (status shows their age)
                read_at = time.monotonic() + IDLE_TEMPERATURE_S
                slot.read_temperatures()
            with self._cv:
                if self._stopping.is_set():
                    return
                job = (self._next_ready(slot) if slot.takes_jobs() and slot.link is not None
                       else None)
                # heaters kept on for a next job that cannot start now (paused, gone)
                kept_hot = job is None and slot.needs_safe_stop()
                if job is None and not kept_hot:
                    if not slot.reset_requested:
                        self._cv.wait(1.0)
                    continue
            if kept_hot:
                self._heaters_off(slot, slot.kept_hot_after, "; the next job cannot start now")
                continue
            self._print(slot, job)

    def _printer_crashed(self, slot: PrinterSlot, exc: Exception) -> None:
        """A printer loop that crashed (a bug; :meth:`_guard` restarts it) goes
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
                job = self.store.transition(job.id, JobState.FAILED, expect=[JobState.PRINTING],
                                            reason=f"{job.source_name}: print failed: {reason}")
            except TransitionError:
                continue
            self._finalize(job)
            log.warning("job %d %s: failed (%s)%s", job.id, job.source_name, job.reason,
                        self._where(job))
            self._emit(JobState.FAILED, self.store.get(job.id))

    def _print(self, slot: PrinterSlot, job: Job) -> None:
        self._busy.add(slot.name)       # from the gate's shutting to the eject's end
        try:
            self._print_one(slot, job)
        finally:
            self._busy.discard(slot.name)

    def _print_one(self, slot: PrinterSlot, job: Job) -> None:
        if slot.gated():
            # shut the gate before the first line: a kill during the print
            # leaves the printer waiting (a part is on the bed)
            note = f"job {job.id} {job.source_name} printed on it"
            self.store.set_bed_waiting(slot.name, job.id, note)
            slot.bed_wait = {"job": job.id, "since": time.time(), "note": note}
        try:
            job = self.store.transition(job.id, JobState.PRINTING, expect=[JobState.READY])
        except TransitionError:
            self._open_gate(slot)
            return
        log.info("job %d %s: printing on %s", job.id, job.source_name, slot.name)
        self._emit("printing", job)
        step = self.settings.progress_percent
        passed = [0]
        show = self._progress_log(slot, job)

        def on_progress(percent: float) -> None:
            show(percent)
            # one event per step crossed, each with its own percentage (0 < k * step < 100)
            while step > 0 and (passed[0] + 1) * step <= percent and (passed[0] + 1) * step < 100:
                passed[0] += 1
                self._emit("progress", job, progress_percent=round(passed[0] * step, 6))

        try:
            result = slot.print_job(job.id, job.gcode_path, self.outcomes.printer_log(job),
                                    on_progress, progress_to=self.outcomes.print_progress(job))
        finally:
            self._estimates.pop(slot.name, None)
        state = result.get("state")
        message = result.get("message") or ""
        if state == "done":
            new, reason = JobState.DONE, None
        elif state == "cancelled" and self._stop_prints.is_set():
            new, reason = JobState.INTERRUPTED, (f"{job.source_name}: print stopped because the daemon "
                                          f"was stopped (daemon.on_sigterm: stop)")
        elif state == "cancelled":
            new, reason = JobState.CANCELLED, f"{job.source_name}: print cancelled"
        elif state == "interrupted":
            new, reason = JobState.INTERRUPTED, f"{job.source_name}: print interrupted: {message}"
        else:
            new, reason = JobState.FAILED, f"{job.source_name}: print failed: {message}"
        job = self.store.transition(job.id, new, reason=reason, print_json=json.dumps(result))
        self._finalize(job)
        job = self.store.get(job.id)
        log.info("job %d %s: %s%s%s", job.id, job.source_name, new,
                 f" ({reason})" if reason and new != JobState.DONE else
                 f" in {result.get('seconds', 0):.1f} s", self._where(job))
        self._emit(new, job)
        if result.get("link_lost"):
            slot.drop_lost_link(f"job {job.id}, cut off by a lost link")
        if new == JobState.DONE and slot.entry.eject_gcode:
            self._eject(slot, job)
        self._heaters_after(slot, job, new)
        if slot.bed_wait is not None:
            log.info("printer %s: waiting for bed clear; slicerd ready %s when it is clear",
                     slot.name, slot.name)
            self._emit(WAITING_FOR_BED_CLEAR, job)

    def _heaters_after(self, slot: PrinterSlot, job: Job, state: str) -> None:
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
        """The safe stop after job ``job_id``'s lines, said in the log; a printer
        that cannot take it now gets it once it is back."""
        try:
            answered = slot.make_safe()
        except LinkError as exc:
            log.warning("printer %s: heaters not switched off after job %s: %s; trying again "
                        "once it is back", slot.name, job_id, exc)
            slot.unsafe = f"job {job_id}, which left its heaters on"
            slot.disconnect()
            return
        log.info("printer %s: heaters off after job %s (serial.safe_stop_gcode%s)%s", slot.name,
                 job_id, why, "" if answered else ": sent, not confirmed by the printer")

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

    def _where(self, job: Job) -> str:
        """``' -> done/NAME'``: where the job's outcome folder is (for the log)."""
        job = self.store.get(job.id)
        if not job.outcome_path:
            return ""
        path = Path(job.outcome_path)
        try:
            return f" -> {path.relative_to(Path.cwd())}"
        except ValueError:
            return f" -> {path}"

    def _eject(self, slot: PrinterSlot, job: Job) -> None:
        """Stream the printer's ``eject_gcode`` after ``job``; with
        ``auto_start`` the gate opens when it ran to its end, and stays shut
        otherwise (a person looks first)."""
        height = (job.result or {}).get("height_mm")
        path = self.paths.work / f"eject-{slot.name}.gcode"
        path.write_text(slot.eject_text(height) + "\n", encoding="utf-8")
        if slot.link is None and not slot.connect(self.paths.work):
            log.warning("printer %s: eject G-code not sent (printer unreachable); waiting for "
                        "bed clear", slot.name)
            return
        log.info("printer %s: ejecting job %d's part (printers.eject_gcode)", slot.name, job.id)
        result = slot.print_job(job.id, str(path), self.paths.work / f"eject-{slot.name}.log")
        if result.get("state") == "done" and slot.entry.auto_start:
            self._open_gate(slot)
        elif result.get("state") == "done":
            log.info("printer %s: part ejected; waiting for bed clear (auto_start: false)",
                     slot.name)
        else:
            log.warning("printer %s: eject G-code %s: %s; waiting for bed clear", slot.name,
                        result.get("state"), result.get("message") or "")
        if result.get("link_lost"):
            slot.drop_lost_link(f"job {job.id}'s eject G-code, cut off by a lost link")

    def _open_gate(self, slot: PrinterSlot) -> bool:
        """The printer's bed is clear; False if it was not waiting."""
        was = self.store.clear_bed(slot.name) or slot.bed_wait is not None
        slot.bed_wait = None
        with self._cv:
            self._cv.notify_all()
        return was

    # -- outcomes ----------------------------------------------------------------

    def _finalize(self, job: Job) -> bool:
        """Deliver the job's outcome folder (once; see :mod:`daemon.outcomes`);
        False when it cannot be written now. The job then shows as
        ``delivering`` with the one-line reason (``delivery_error``) and
        :meth:`_delivery_loop` tries again every ``DELIVERY_RETRY_S``."""
        with self._deliver_lock:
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

    def _delivery_loop(self) -> None:
        """Outcomes that could not be written are tried again until they are."""
        while not self._stopping.wait(DELIVERY_RETRY_S):
            for job in self.store.undelivered():
                if self._stopping.is_set():
                    return
                self._finalize(job)

    # -- control -----------------------------------------------------------------

    def handle_request(self, request: Request) -> dict:
        """One control request (read by :func:`daemon.control.parse_request`)."""
        cmd, job_id = request.cmd, request.job
        if job_id is not None:
            try:
                self.store.get(job_id)
            except KeyError:
                return {"ok": False, "error": f"no job {job_id}"}
        if cmd == "status":
            return {"ok": True, "status": self.status()}
        if cmd in ("pause", "resume"):
            return self._pause_resume(cmd, job_id)
        if cmd == "cancel":
            return self._cancel(job_id)
        if cmd == "ready":
            return self._ready(request.printer)
        if cmd == "queue":
            return {"ok": True, "queue": queue_rows(self.store, [s.status() for s in self.printers])}
        if cmd == "move":
            try:
                where = self.store.move(job_id, request.position)
            except QueueError as exc:
                return {"ok": False, "error": str(exc)}
            with self._cv:
                self._cv.notify_all()
            log.info("job %d: moved to queue position %d", job_id, where)
            return {"ok": True, "message": f"job {job_id} is now at queue position {where}"}
        if cmd == "retry":
            old = self.store.get(job_id)
            try:
                job = retry_job(self.store, self.paths.claimed, job_id,
                                self._base_config(old.inbox_printer, old.profile))
            except QueueError as exc:
                return {"ok": False, "error": str(exc)}
            log.info("job %d queued: %s, a retry of job %d", job.id, job.source_name, job_id)
            self._emit("queued", job)
            with self._cv:
                self._cv.notify_all()
            return {"ok": True, "message": f"job {job_id} queued again as job {job.id}",
                    "job": job.id}
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def _ready(self, name: str | None) -> dict:
        """``slicerd ready [PRINTER]``: a person says the bed is clear (and, for a
        halted printer, that it may be reset: :meth:`_reset`)."""
        if name:
            slot = next((s for s in self.printers if s.name == name), None)
            if slot is None:
                return {"ok": False, "error": f"no printer {name!r}; printers: "
                                              f"{', '.join(s.name for s in self.printers) or 'none'}"}
        else:
            waiting = [s for s in self.printers
                       if (s.bed_wait is not None or s.halted is not None or self._held(s))
                       and s.job_id is None and s.name not in self._busy]
            if not waiting:
                return {"ok": True, "message": "no printer is waiting for bed clear"}
            if len(waiting) > 1:
                return {"ok": False, "error": "name the printer: "
                                              f"{', '.join(s.name for s in waiting)} wait for "
                                              f"bed clear"}
            slot = waiting[0]
        if slot.job_id is not None or slot.name in self._busy:
            job = slot.job_id or (slot.bed_wait or {}).get("job")
            return {"ok": False, "error": f"printer {slot.name} is printing job {job}; say "
                                          f"ready once that print has ended and its bed is "
                                          f"clear"}
        reset = ""
        if slot.halted is not None:
            reply = self._reset(slot)
            if not reply.get("ok") or slot.halted is not None:
                return reply
            reset = reply["message"]
        held = self._held(slot)
        if held is not None:        # one held job goes, the others wait for their ready
            try:
                self.store.transition(held.id, JobState.READY, expect=[JobState.READY],
                                      note=f"released (slicerd ready {slot.name})",
                                      options_json=json.dumps(
                                          {k: v for k, v in held.options.items() if k != "hold"}))
            except TransitionError:
                held = None         # cancelled meanwhile
        if held is not None:
            log.info("job %d %s: released (slicerd ready %s)", held.id, held.source_name,
                     slot.name)
        if not self._open_gate(slot) and held is None:
            return {"ok": True, "message": reset or f"printer {slot.name} was not waiting for "
                                                    f"bed clear"}
        log.info("printer %s: bed clear (slicerd ready); the next job may start", slot.name)
        return {"ok": True, "message": (f"{reset}; " if reset else "") +
                f"printer {slot.name}: bed clear; the next job may start"
                + (f" (job {held.id} released)" if held else "")}

    def _reset(self, slot: PrinterSlot) -> dict:
        """A halted printer reset by its thread (the one that owns its link), the
        reply once it has tried (or after RESET_WAIT_S: status tells the rest)."""
        slot.reset_done.clear()
        slot.reset_requested = True
        with self._cv:
            self._cv.notify_all()
        if not slot.reset_done.wait(RESET_WAIT_S):
            return {"ok": True, "message": f"printer {slot.name}: resetting after its halt; "
                                           f"slicerd status shows when it is back"}
        if slot.halted is not None:
            why = slot.halted.get("reset_error") or slot.halted["reason"]
            return {"ok": False, "error": f"printer {slot.name}: still halted: {why}"}
        log.info("printer %s: reset after its halt (slicerd ready)", slot.name)
        return {"ok": True, "message": f"printer {slot.name}: reset and connected; its jobs "
                                       f"go on"}

    def status(self) -> dict[str, Any]:
        printers = [dict(slot.status(), auto_start=slot.entry.auto_start,
                         bed_wait=slot.bed_wait) for slot in self.printers]
        for p in printers:      # the ETA from the G-code's own estimate (daemon.progress)
            estimate = self._estimates.get(p["name"])
            if estimate is not None and p.get("progress"):
                p["progress"] = dict(p["progress"], eta_s=estimate.eta_s, layer=estimate.layer,
                                     layers=estimate.layers)
        undelivered = self.store.undelivered()
        active = [j.summary() for j in self.store.list(states=ACTIVE) + undelivered]
        for item in active:
            if item["id"] == self._slicing_job:
                item["stage"] = self._slicing_stage
        return {"pid": os.getpid(), "started_at": iso_utc(self.started_at),
                "stopping": self._stopping.is_set(), "inbox": str(self.paths.inbox),
                "watch": self.watcher.mode if self.watcher else None,
                "printers": printers, "queue": active,
                "recent": [j.summary() for j in self.store.recent(10)
                           if j.state in TERMINAL and not j.delivery_error],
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
                                                  states=ACTIVE) else "nothing to cancel"}
            job_id = printing[0].job_id
        job = self.store.get(job_id)
        if job.state in TERMINAL:
            return {"ok": False, "error": f"job {job_id} is {job.state}; nothing to cancel"}
        if job.state in (JobState.QUEUED, JobState.READY):
            try:
                job = self.store.transition(job_id, JobState.CANCELLED, expect=[JobState.QUEUED, JobState.READY],
                                            reason=f"{job.source_name}: cancelled before "
                                                   f"{'printing' if job.state == JobState.READY else 'slicing'}")
                self._finalize(job)
                self._emit("cancelled", self.store.get(job_id))
                return {"ok": True, "message": f"cancelled job {job_id}"}
            except TransitionError:
                job = self.store.get(job_id)
        if job.state in (JobState.OPTIMIZING, JobState.SLICING, JobState.QUEUED):
            self.worker.cancel(job_id)
            log.info("job %d %s: cancel requested while %s", job_id, job.source_name, job.state)
            return {"ok": True, "message": f"cancelling job {job_id} (slicing)"}
        for slot in self.printers:
            if slot.cancel_print(job_id):
                return {"ok": True, "message": f"cancelling job {job_id} (printing on "
                                               f"{slot.name})"}
        return {"ok": False, "error": f"job {job_id} is {job.state}; try again"}


# an outcome that could not be written is tried again this often
DELIVERY_RETRY_S = 5.0

# `slicerd ready` on a halted printer waits this long for the reset's outcome (the
# control socket's clients give up after 10 s)
RESET_WAIT_S = 8.0


def delivery_reason(exc: OSError) -> str:
    """Why an outcome could not be written, in one line naming the path."""
    where = exc.filename or "the outcome folder"
    return f"cannot write {where}: {exc.strerror or exc}"


def _readable_by_all(path: str) -> bool:
    """Whether every user may read the file, so a message may quote its text."""
    try:
        return bool(os.stat(path).st_mode & stat.S_IROTH)
    except OSError:
        return False


def _not_taken(path: Path, name: str) -> tuple[str, bool] | None:
    """Why a claimed file is refused before it is read, whatever its name
    says, and whether it is kept in the outcome: it is not a regular file (a
    swap after the stable check; kept), or it is a hard link to a file not
    every user may read (the daemon would expose what the dropper may not
    see: nothing outside the inbox is read; not kept, the file is where it
    was linked from); None when it may be read."""
    try:
        st = os.lstat(path)
    except OSError as exc:
        return f"{name}: cannot read: {exc.strerror or exc}", True
    if not stat.S_ISREG(st.st_mode):
        return f"{name}: not a regular file; drop the file itself", True
    if st.st_nlink > 1 and not st.st_mode & stat.S_IROTH:
        return (f"{name}: a hard link ({st.st_nlink} links) to a file not every user may read "
                f"(mode {stat.S_IMODE(st.st_mode):04o}) refused, and not kept; drop a copy of "
                f"the file itself (nothing outside the inbox is read)"), False
    return None


# claim folders made by the daemon itself (copies, retries), not by the inbox
_DERIVED_HOLDER = re.compile(r"-(copy\d+|retry)$")

# .gcode files up to this size are checked in the daemon; larger ones in a
# limited child like models (the check holds the file's commands in memory)
_INPROCESS_GCODE_BYTES = 16 * 1024 * 1024

# gcode.pipeline's stage names -> job states
_STAGE_STATES = {"loading": JobState.OPTIMIZING, "optimizing": JobState.OPTIMIZING, "slicing": JobState.SLICING,
                 "measuring": JobState.SLICING, "supports": JobState.SLICING, "toolpaths": JobState.SLICING,
                 "writing": JobState.SLICING}
