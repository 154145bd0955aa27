"""The run loop: inbox in, printed part (or a reason) out.

The service is the wiring: it opens the job store, makes the parts that own
the work, runs their threads, and stops them. Threads, each with one job:

* the inbox watcher (:mod:`daemon.watcher`) claims complete files and
  :meth:`daemon.intake.Intake.take` records each as a job (or refuses it);
* the slicer (:class:`daemon.slicing.Slicing`) takes queued jobs in queue
  order and makes each ready for its printer in a child process;
* one thread per printer (:class:`daemon.printing.Printing`) streams its
  ready jobs in queue order while its bed-clear gate is open;
* the delivery thread (:class:`daemon.delivery.Delivery`) puts in place the
  outcomes that could not be written when their job ended;
* the control socket (:mod:`daemon.control`) and the faces the command line
  adds (the HTTP face, :mod:`daemon.http`) hand every request to the one
  request path, :class:`daemon.commands.Commands`;
* the notifier (:mod:`daemon.notify`) runs ``daemon.on_event`` and sends
  apprise messages, in order, off the run loop.

The job store (:mod:`daemon.job_store`) is the truth. Each printer is a
:class:`daemon.printers.PrinterSlot`; every outcome is delivered whole or not
at all (:mod:`daemon.outcomes`), so a kill at any moment leaves either no
outcome or a whole one, and a restart finishes what was cut off
(:meth:`Service.recover`). A loop that crashes (a bug) is logged with its
traceback and started again; a printer's goes through the one stop path
first.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Callable

from daemon.api import Request
from daemon.commands import Commands
from daemon.config import Config, folder_profile_config, folder_profiles, printer_config
from daemon.control import ControlServer
from daemon.delivery import Delivery
from daemon.farm import Farm
from daemon.farm_store import open_store
from daemon.intake import Intake
from daemon.job_store import JobState, JobStore
from daemon.notify import JobEvents, Notifier
from daemon.outcomes import Outcomes
from daemon.printers import LinkError, PrinterSlot
from daemon.printing import Printing
from daemon.run_state import RunState
from daemon.settings import resolve_paths
from daemon.slicing import Slicing
from daemon.watcher import SHARED, Inbox, InboxWatcher
from daemon.worker import KERNELS_SLOW_NOTE, Worker
from gcode import SAMPLE_MODEL

log = logging.getLogger("slicerd")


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
        self.events = JobEvents(self.notifier)
        self.run = RunState()
        self.started_at = time.time()
        # the parts, made by start() once the job store is open (see assemble)
        self.store: JobStore | None = None
        self.delivery: Delivery | None = None
        self.intake: Intake | None = None
        self.slicing: Slicing | None = None
        self.printing: Printing | None = None
        self.commands: Commands | None = None
        self.worker: Worker | None = None
        self.watcher: InboxWatcher | None = None
        self.control: ControlServer | None = None
        self.farm: Farm | None = None           # the farm's heartbeat (daemon.store: postgresql)
        self._threads: list[threading.Thread] = []
        self._signals: list[int] = []
        # faces besides the control socket (the HTTP server: daemon.http), added by the
        # command line: each ``make(commands)`` gives a face with start() and close()
        self.faces: list[Callable[[Commands], object]] = []
        self._faces: list = []

    # -- start and stop --------------------------------------------------------

    def assemble(self, store: JobStore, worker: Worker | None) -> None:
        """Make the parts over ``store`` (no thread starts; ``worker`` runs the
        slicing children, None for a service that only takes and recovers)."""
        p, run, events = self.paths, self.run, self.events
        self.store, self.worker = store, worker
        self.delivery = Delivery(store, self.outcomes, events, run.stopping)
        self.intake = Intake(self.settings, p.inbox, p.claimed, store, self.printers,
                             self.config, self.outcomes, self.delivery, events, run)
        self.slicing = Slicing(store, self.printers, self.config, self.outcomes, worker,
                               self.delivery, events, run)
        self.printing = Printing(self.settings, p.work, store, self.outcomes, self.delivery,
                                 events, run)
        self.commands = Commands(
            settings=self.settings, config=self.config, paths=p, store=store,
            printers=self.printers, outcomes=self.outcomes, intake=self.intake,
            slicing=self.slicing, printing=self.printing, delivery=self.delivery,
            events=events, run=run, started_at=self.started_at,
            watching=lambda: self.watcher.mode if self.watcher else None)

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
        self.control = ControlServer(p.socket, self._answer)
        self.control.check_free()
        store = open_store(self.settings, p)
        self.store = store
        if store.shared:        # a farm: this host and its printers join it (names checked)
            store.give_up = self.run.stopping
            self.farm = Farm(store, self.printers, self.settings, self.run, self.events)
            self.farm.register()
        inbox = Inbox(p.inbox, p.claimed, [s.name for s in self.printers],
                      self.settings.stable_time_s,
                      profiles={s.name: tuple(s.profiles) for s in self.printers})
        if inbox.prepare():
            log.info("inbox %s created; drop a model into it, e.g. cp %s %s/", p.inbox,
                     SAMPLE_MODEL, p.inbox)
        self.notifier.start()
        self.assemble(store, None)
        # prints a kill cut off: each printer is made safe as soon as it can be reached
        cut_off = {job.printer: job.id for job in store.list(states=[JobState.PRINTING])
                   if job.printer and store.is_local(job)}
        if self.farm is not None:
            cut_off.update(self.farm.reaped_prints())
        self.recover()
        beds = store.beds_waiting()
        for slot in self.printers:
            if slot.name in cut_off:
                slot.unsafe = f"interrupted job {cut_off[slot.name]}"
            slot.bed_wait = beds.get(slot.name)
            if slot.bed_wait is not None:
                log.info("printer %s: waiting for bed clear (since job %s ended); "
                         "slicerd ready %s when it is clear", slot.name, slot.bed_wait["job"],
                         slot.name)
        self.worker = self.slicing.worker = Worker(self.settings.job_timeout_s,
                                                   self.settings.job_memory_mb)
        threading.Thread(target=self._warm_up, name="kernels", daemon=True).start()
        self._spawn(self.slicing.loop, "slicer")
        self._spawn(self.delivery.loop, "delivery")
        if self.farm is not None:
            self._spawn(self.farm.loop, "farm")
        for slot in self.printers:
            slot.thread = self._spawn(self.printing.loop, f"printer-{slot.name}", slot,
                                      on_crash=lambda exc, slot=slot:
                                      self.printing.crashed(slot, exc))
        self.watcher = InboxWatcher(inbox, self.intake.take, watch=self.settings.watch,
                                    poll_interval_s=self.settings.poll_interval_s)
        self.watcher.start()
        self.control.start()
        for make in self.faces:
            face = make(self.commands)
            self._faces.append(face)
            face.start()
        names = ", ".join(f"{s.name} ({s.entry.port})" for s in self.printers) or "none (slice only)"
        log.info("slicerd running: pid %d, printers: %s, job store %s", os.getpid(), names,
                 f"{store.path} (farm host {self.settings.host})" if store.shared else p.db)

    def _answer(self, request: Request) -> dict:
        """The control socket's handler: the one request path (made after the
        socket's check, so through here)."""
        return self.commands.reply(request)

    def recover(self) -> None:
        """Finish what a kill cut off: requeue work, interrupt prints, complete
        outcomes (:meth:`daemon.delivery.Delivery.recover`), and take claimed
        files that never became jobs (:meth:`daemon.intake.Intake.recover_claims`)."""
        self.intake.recover_claims(self.delivery.recover())

    def _warm_up(self) -> None:
        """Say so once when the job children's kernels take long to load
        (numba compiling them on the first run after an install)."""
        said = []
        try:
            state = self.worker.warm_up(lambda: (said.append(True), log.info(KERNELS_SLOW_NOTE)))
        finally:
            self.slicing.models_ready.set()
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
        while not self.run.stopping.is_set() or name.startswith("printer-"):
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
                if self.run.stopping.wait(2):
                    return

    def request_stop(self, signum: int | None = None) -> None:
        """SIGTERM/SIGINT: stop taking files; stop or finish the current print."""
        run = self.run
        first = not run.stopping.is_set()
        how = self.settings.on_sigterm
        if not first:
            how = "stop"
        slicing = self.slicing.job_id if self.slicing is not None else None
        if first:
            printing = [f"job {s.job_id} on {s.name}" for s in self.printers
                        if s.job_id is not None]
            doing = []
            if printing:
                doing.append(f"current print ({', '.join(printing)}): " +
                             ("stopped safely" if how == "stop" else "finished first"))
            if slicing is not None:
                doing.append(f"job {slicing} (slicing) is queued again for the next start")
            log.info("stopping (%s): no new files or prints%s",
                     signal.Signals(signum).name if signum else "request",
                     "; " + "; ".join(doing) if doing else "; nothing was printing")
        elif not run.stop_prints.is_set():
            log.info("second stop request: cancelling the current print")
        run.stopping.set()
        if self.watcher is not None:
            self.watcher.stop_taking()
        if slicing is not None:
            self.slicing.cancel(slicing)
        if how == "stop" and not run.stop_prints.is_set():
            run.stop_prints.set()
            for slot in self.printers:
                slot.cancel_print()
        run.wake()

    def signal_handler(self, signum: int, frame=None) -> None:
        """For signal.signal: only records the signal (a handler must take no
        lock); :meth:`wait` acts on it in the main thread."""
        self._signals.append(signum)

    def wait(self) -> None:
        """Block until stopped and every thread has ended (main thread)."""
        while True:
            while self._signals:
                self.request_stop(self._signals.pop(0))
            if self.run.stopping.is_set() and not any(t.is_alive() for t in self._threads):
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
        for face in self._faces:
            face.close()
        self.notifier.close()
        if self.farm is not None:
            self.farm.leave()
        if self.store is not None:
            self.store.close()
        log.info("slicerd stopped")
