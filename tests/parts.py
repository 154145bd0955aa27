"""What the tests of the run loop's parts share: a job store, outcome folders, the events
they emit and the run state, in a temp folder, with no thread started."""

from __future__ import annotations

import hashlib
from pathlib import Path

from daemon.delivery import Delivery
from daemon.job_store import Job, JobState, JobStore
from daemon.notify import JobEvents, Notifier
from daemon.outcomes import Outcomes
from daemon.run_state import RunState
from daemon.settings import DaemonSettings, resolve_paths

GCODE = "G28\nG1 X5 Y5 F3000\nG1 X10 Y10\n"


class Bench:
    """A job store, outcomes, events and run state under ``root``; ``seen``
    records every event as ``(kind, job id)``."""

    def __init__(self, root: Path, settings: DaemonSettings | None = None):
        self.settings = settings or DaemonSettings()
        self.paths = resolve_paths(self.settings, root)
        p = self.paths
        for folder in (p.work, p.claimed / "_shared", p.jobs, p.done, p.failed, p.inbox):
            folder.mkdir(parents=True, exist_ok=True)
        self.store = JobStore(p.db)
        self.outcomes = Outcomes(p.done, p.failed, p.jobs)
        self.events = JobEvents(Notifier(self.settings))
        self.seen: list[tuple[str, int]] = []
        self.events.listeners.append(lambda kind, fields: self.seen.append((kind,
                                                                           fields["job_id"])))
        self.run = RunState()
        self.delivery = Delivery(self.store, self.outcomes, self.events, self.run.stopping)

    def claim(self, name: str, text: str = GCODE, holder: str = "18f0-1-1",
              printer: str = "_shared") -> Path:
        """A claimed file, as the watcher leaves it."""
        folder = self.paths.claimed / printer / holder
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / name
        path.write_text(text)
        return path

    def job(self, name: str, text: str = GCODE, *states: JobState, **fields) -> Job:
        """A queued job in the store for a claimed file ``name``, moved on
        through ``states``."""
        path = self.claim(name, text, holder=f"h-{name}")
        kind = "gcode" if name.endswith(".gcode") else "model"
        job = self.store.add(name=Path(name).stem, source_name=name, kind=kind,
                             work_path=str(path), sha256=hashlib.sha256(text.encode()).hexdigest(),
                             size_bytes=len(text), **fields)
        for state in states:
            job = self.store.transition(job.id, state)
        return job

    def close(self) -> None:
        self.store.close()
