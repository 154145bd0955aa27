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
  and cancel.

The job store (:mod:`daemon.jobs`) is the truth; every outcome is put
together in ``WORK/jobs/<id>/out`` and moved into ``done/NAME`` or
``failed/NAME`` by one rename, so a kill at any moment leaves either no
outcome or a whole one, and a restart finishes what was cut off
(:meth:`Service.recover`).

Outcome folders: ``done/NAME/`` holds ``NAME.gcode``, ``NAME.json`` and the
file as dropped; ``failed/NAME/`` holds ``NAME.error.txt`` (one line),
``NAME.json`` and the file as dropped. NAME is the file's stem; when taken,
``NAME-<job id>``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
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
from daemon.jobs import Job, JobStore, TransitionError, one_line
from daemon.settings import DaemonSettings, PrinterEntry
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


class LinkError(RuntimeError):
    """The printer cannot be reached (one line); its jobs wait."""


class PrinterLink:
    """The serial side of one printer: the streaming host that owns the port
    (:class:`daemon.link.host.PrintHost`) and, for ``port: virtual``, an
    in-process virtual Marlin printer on a real pty
    (:class:`daemon.link.virtual_printer.VirtualPrinter`).

    With a virtual printer each job's accepted commands (the printer's own
    record, ``N<n> <command>``) are kept beside its outcome as
    ``NAME.printer.log``; the whole session's go to ``WORK/virtual-NAME.log``.
    """

    def __init__(self, entry: PrinterEntry, host, virtual=None):
        self.entry = entry
        self.host = host
        self.virtual = virtual
        self._lock = threading.Lock()
        self._cancel_pending = False
        self.info = None

    @classmethod
    def open(cls, entry: PrinterEntry, config: Config, work: Path) -> "PrinterLink":
        from daemon.link.host import HostError, PrintHost

        virtual = None
        port = entry.port
        if port == "virtual":
            from daemon.link.virtual_printer import PrinterOptions, VirtualPrinter

            virtual = VirtualPrinter(PrinterOptions(time_scale=entry.virtual_time_scale),
                                     log_path=work / f"virtual-{entry.name}.log")
            port = virtual.start()
            log.info("printer %s: virtual Marlin printer on %s (time scale %g)", entry.name,
                     port, entry.virtual_time_scale)
        elif not os.path.exists(port):
            raise LinkError(f"serial port {port}: no such device")
        # a virtual printer's pty has no UART: no baud, so no link utilization that
        # would compare its speed with one
        host = PrintHost(port, config.serial, baud=0 if virtual is not None else entry.baud)
        link = cls(entry, host, virtual)
        try:
            link.info = host.connect()
        except (HostError, OSError) as exc:
            link.close()
            raise LinkError(str(exc)) from None
        firmware = (link.info.firmware or {}).get("FIRMWARE_NAME", "unknown firmware")
        log.info("printer %s: connected on %s (%s)", entry.name, port, firmware)
        return link

    def print_file(self, path: str, record_to: Path | None = None) -> dict:
        """Stream one G-code file; the print result as a dict (``state`` is
        done, failed, interrupted or cancelled)."""
        from gcode.errors import InputError

        with self._lock:
            if self._cancel_pending:
                self._cancel_pending = False
                return {"state": "cancelled", "message": "cancelled before the first line"}
        start = len(self.virtual.accepted_log) if self.virtual is not None else 0
        try:
            result = self.host.stream(path).as_dict()
        except InputError as exc:
            result = {"state": "failed", "message": str(exc)}
        if self.virtual is not None and record_to is not None:
            accepted = self.virtual.accepted_log[start:]
            record_to.write_text("".join(line + "\n" for line in accepted), encoding="ascii")
        return result

    def pause(self) -> None:
        self.host.pause()

    def resume(self) -> None:
        self.host.resume()

    def cancel(self) -> None:
        with self._lock:
            self._cancel_pending = self.host.progress.state not in ("printing", "paused")
        self.host.cancel()

    def status(self) -> dict:
        from daemon.worker import to_jsonable

        progress = self.host.progress
        return {"progress": {"state": progress.state, "lines_done": progress.lines_done,
                             "lines_total": progress.lines_total, "percent": progress.percent,
                             "elapsed_s": progress.elapsed_s, "eta_s": progress.eta_s,
                             "resends": progress.resends, "timeouts": progress.timeouts},
                "temperatures": to_jsonable(dict(self.host.temperatures))}

    def close(self) -> None:
        try:
            self.host.close()
        finally:
            if self.virtual is not None:
                self.virtual.stop()


class PrinterSlot:
    """One configured printer: its profile, its link and what it is doing."""

    def __init__(self, entry: PrinterEntry, config: Config, index: int):
        self.entry = entry
        self.name = entry.name
        self.config = config
        self.index = index
        self.link = None              # daemon.printing link, opened on first use
        self.job_id: int | None = None
        self.paused = False
        self.offline_reason: str | None = None
        self.thread: threading.Thread | None = None

    def state(self) -> str:
        if self.offline_reason:
            return "offline"
        if self.job_id is not None:
            return "paused" if self.paused else "printing"
        return "paused" if self.paused else "idle"


class Service:
    def __init__(self, config: Config, overrides: tuple[str, ...] = (),
                 base_dir: str | Path | None = None):
        self.config = config
        self.settings = config.daemon
        self.paths = resolve_paths(self.settings, base_dir)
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
                if slot.link is not None and slot.job_id is not None:
                    slot.link.cancel()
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
            if slot.link is not None:
                try:
                    slot.link.close()
                except Exception:
                    log.exception("printer %s: error while closing", slot.name)
                slot.link = None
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
            if job.state in J.TERMINAL and (self.paths.jobs / str(job.id)).exists() or (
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
        job = self.store.add(name=_safe_stem(stem), source_name=name, kind=kind or "unknown",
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
        job_dir = self.paths.jobs / str(job.id)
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
                job = None if slot.paused else self._next_ready(slot)
                if job is None or time.monotonic() < retry_at:
                    self._cv.wait(1.0)
                    continue
            if slot.link is None:
                try:
                    slot.link = PrinterLink.open(slot.entry, slot.config, self.paths.work)
                    slot.offline_reason = None
                except LinkError as exc:
                    slot.offline_reason = one_line(str(exc))
                    log.error("printer %s: %s; retrying in 10 s", slot.name, slot.offline_reason)
                    retry_at = time.monotonic() + 10
                    continue
            self._print(slot, job)

    def _print(self, slot: PrinterSlot, job: Job) -> None:
        try:
            job = self.store.transition(job.id, J.PRINTING, expect=[J.READY])
        except TransitionError:
            return
        slot.job_id = job.id
        log.info("job %d %s: printing on %s", job.id, job.source_name, slot.name)
        try:
            if slot.paused:
                slot.link.pause()
            job_dir = self.paths.jobs / str(job.id)
            job_dir.mkdir(exist_ok=True)
            result = slot.link.print_file(job.gcode_path, job_dir / f"{job.name}.printer.log")
        except Exception as exc:
            log.exception("job %d: printing failed", job.id)
            result = {"state": "failed", "message": f"internal error: {exc}"}
            try:
                slot.link.close()
            finally:
                slot.link = None
        finally:
            slot.job_id = None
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
        if result.get("link_lost") and slot.link is not None:
            slot.link.close()
            slot.link = None

    # -- outcomes ----------------------------------------------------------------

    def _finalize(self, job: Job) -> None:
        """Put the job's outcome folder together and move it into place (once)."""
        job = self.store.get(job.id)
        assert job.state in J.TERMINAL, job.state
        job_dir = self.paths.jobs / str(job.id)
        staged = job_dir / "out"
        staged.mkdir(parents=True, exist_ok=True)
        name = job.name
        source = Path(job.work_path)
        if os.path.lexists(source):
            os.rename(source, staged / job.source_name)
        try:
            source.parent.rmdir()       # its claim folder
        except OSError:
            pass
        if job.state == J.DONE and job.kind == "model" and job.gcode_path \
                and os.path.exists(job.gcode_path):
            os.rename(job.gcode_path, staged / f"{name}.gcode")
        elif job.state == J.DONE and job.kind == "gcode":
            kept = staged / job.source_name
            if job.source_name != f"{name}.gcode" and kept.exists():
                os.rename(kept, staged / f"{name}.gcode")
        printer_log = job_dir / f"{name}.printer.log"
        if printer_log.exists():
            os.rename(printer_log, staged / printer_log.name)
        if job.state != J.DONE:
            (staged / f"{name}.error.txt").write_text(
                one_line(job.reason or job.state) + "\n", encoding="utf-8")
        (staged / f"{name}.json").write_text(
            json.dumps(self._record(job), indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
        base = self.paths.done if job.state == J.DONE else self.paths.failed
        if job.outcome_path is None or not Path(job.outcome_path).is_dir():
            target = _reserve(base, name, job.id)
            job = self.store.update(job.id, outcome_path=str(target))
        target = Path(job.outcome_path)
        try:
            os.rename(staged, target)   # replaces the empty reserved folder
        except OSError:
            if any(target.iterdir()):
                log.info("job %d: outcome %s was already in place", job.id, target)
            else:
                raise
        shutil.rmtree(job_dir, ignore_errors=True)

    def _record(self, job: Job) -> dict[str, Any]:
        """NAME.json: what was chosen, how long it took, how the print went."""
        result = job.result or {}
        record = {
            "job": job.id, "file": job.source_name, "state": job.state, "reason": job.reason,
            "kind": job.kind, "printer": job.printer or job.inbox_printer, "sha256": job.sha256,
            "size_bytes": job.size_bytes, "attempts": job.attempts,
        }
        record.update(_summary(result))
        record["slicing"] = result or None
        record["print"] = job.print_result
        record["events"] = [{"at": _iso(at), "state": state, "note": note}
                            for at, state, note in self.store.events(job.id)]
        return record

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
        printers = []
        for slot in self.printers:
            info: dict[str, Any] = {"name": slot.name, "port": slot.entry.port,
                                    "state": slot.state(), "job": slot.job_id,
                                    "offline_reason": slot.offline_reason}
            if slot.link is not None:
                try:
                    info.update(slot.link.status())
                except Exception as exc:
                    info["status_error"] = str(exc)
            printers.append(info)
        active = [j.summary() for j in self.store.list(states=J.ACTIVE)]
        for item in active:
            if item["id"] == self._slicing_job:
                item["stage"] = self._slicing_stage
        return {"pid": os.getpid(), "started_at": _iso(self.started_at),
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
            slot.paused = cmd == "pause"
            if slot.link is not None:       # the host keeps the flag between jobs
                getattr(slot.link, cmd)()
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
            if slot.job_id == job_id and slot.link is not None:
                slot.link.cancel()
                return {"ok": True, "message": f"cancelling job {job_id} (printing on "
                                               f"{slot.name})"}
        return {"ok": False, "error": f"job {job_id} is {job.state}; try again"}


# .gcode files up to this size are checked in the daemon; larger ones in a
# limited child like models (the check holds the file's commands in memory)
_INPROCESS_GCODE_BYTES = 16 * 1024 * 1024

# gcode.pipeline's stage names -> job states
_STAGE_STATES = {"loading": J.OPTIMIZING, "optimizing": J.OPTIMIZING, "slicing": J.SLICING,
                 "measuring": J.SLICING, "supports": J.SLICING, "toolpaths": J.SLICING,
                 "writing": J.SLICING}


def _summary(result: dict) -> dict[str, Any]:
    """The headline figures of a slicing result, under stable names."""
    out: dict[str, Any] = {}

    def pick(*names):
        for key in names:
            node = result
            for part in key.split("."):
                if not isinstance(node, dict) or part not in node:
                    break
                node = node[part]
            else:
                return node
        return None

    out["direction"] = pick("direction")
    out["layer_height_mm"] = pick("layer_height_mm")
    out["objective_Y"] = pick("objective")
    out["volume_error_modelled_mm3"] = pick("volume_error_modelled_mm3")
    out["volume_error_measured_mm3"] = pick("volume_error_measured_mm3")
    out["seconds"] = pick("seconds")
    out["support_volume_mm3"] = pick("printability.support_volume_mm3")
    out["brim"] = pick("printability.brim")
    return out


def _reserve(base: Path, name: str, job_id: int) -> Path:
    base.mkdir(parents=True, exist_ok=True)
    for candidate in (name, f"{name}-{job_id}"):
        try:
            os.mkdir(base / candidate)
            return base / candidate
        except FileExistsError:
            continue
    n = 2
    while True:
        try:
            os.mkdir(base / f"{name}-{job_id}-{n}")
            return base / f"{name}-{job_id}-{n}"
        except FileExistsError:
            n += 1


def _safe_stem(stem: str) -> str:
    stem = stem.strip().replace(os.sep, "_")
    if not stem or stem in (".", ".."):
        stem = "job"
    return stem[:200]


def _sha256_nofollow(path: Path) -> str:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    digest = hashlib.sha256()
    with os.fdopen(fd, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"
