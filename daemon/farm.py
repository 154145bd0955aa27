"""A farm host's heartbeat: this host and its printers in the shared job store.

With ``daemon.store: postgresql://…`` (:mod:`daemon.farm_store`) the service
registers this host and its printers when it starts (a printer's name is the
farm's: a name another live host has stops the start with one line), and the
``farm`` thread beats every ``daemon.heartbeat_s`` with each printer's state.
On each beat it also looks for hosts silent for ``daemon.host_timeout_s``
(:meth:`daemon.farm_store.FarmStore.reap`): their prints become
``interrupted``, their other jobs go back to the queue for any host.
"""

from __future__ import annotations

import logging
from typing import Any

from daemon.farm_store import FarmStore, StoreUnavailable
from daemon.job_store import JobState
from daemon.notify import JobEvents
from daemon.printers import PrinterSlot
from daemon.run_state import RunState
from daemon.settings import DaemonSettings

log = logging.getLogger("slicerd")


class Farm:
    def __init__(self, store: FarmStore, printers: list[PrinterSlot],
                 settings: DaemonSettings, run: RunState, events: JobEvents):
        self.store = store
        self.printers = printers
        self.settings = settings
        self.run = run
        self.events = events

    def rows(self) -> list[dict[str, Any]]:
        """This host's printers as the farm's ``printers`` table holds them."""
        return [{"name": s.name, "profile": s.entry.profile or None, "port": s.entry.port,
                 "state": s.state()} for s in self.printers]

    def register(self) -> None:
        self.store.register(self.rows())
        log.info("farm host %s: %d printer(s) registered in %s", self.store.host,
                 len(self.printers), self.store.path)

    def leave(self) -> None:
        """The daemon stops: this host leaves the farm (its waiting jobs to the others)."""
        try:
            released = self.store.leave()
        except StoreUnavailable:
            return
        log.info("farm host %s: left the farm; %d waiting job(s) back in the queue",
                 self.store.host, len(released))

    def reaped_prints(self) -> dict[str, int]:
        """printer -> job for this host's prints another host marked interrupted
        while this one was down (not delivered yet): those printers are made
        safe as soon as they can be reached, as after a kill."""
        names = {s.name for s in self.printers}
        return {job.printer: job.id for job in self.store.list(states=[JobState.INTERRUPTED])
                if job.printer in names and self.store.is_local(job) and not job.outcome_path}

    def loop(self) -> None:
        """The farm thread: a beat every ``daemon.heartbeat_s`` until the daemon stops."""
        while not self.run.stopping.wait(self.settings.heartbeat_s):
            self.beat()

    def beat(self) -> None:
        """One heartbeat, then the silent hosts' jobs (interrupted or released)."""
        try:
            self.store.beat(self.rows())
            changed = self.store.reap(self.settings.host_timeout_s)
        except StoreUnavailable:
            return              # the store said so once; the next beat tries again
        for job, old in changed:
            if job.state == JobState.INTERRUPTED:
                log.warning("job %d %s: interrupted (%s)", job.id, job.source_name, job.reason)
                self.events.emit(JobState.INTERRUPTED, job)
            else:
                log.info("job %d %s: back in the queue (its host stopped during %s)", job.id,
                         job.source_name, old)
        if changed:
            self.run.wake()
