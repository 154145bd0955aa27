"""Notifications: a command (``daemon.on_event``) and apprise URLs on job events.

Events: ``queued``, ``printing``, ``progress`` (every ``daemon.progress_percent``
of a print), ``done``, ``failed``, ``cancelled``, ``interrupted`` and
``waiting for bed clear``. Each is handed to one thread that delivers them in
the order they happened, so the run loop never waits for a notification (the
slicing's progress, ``slicing`` a few times a second, goes to the listeners,
the event stream, only: :meth:`JobEvents.emit_live`):

* ``on_event`` runs through ``/bin/sh -c`` in a session of its own (stdin
  from /dev/null, output to the daemon's log at debug), with the job in
  ``SLICERD_*`` environment variables (:func:`event_environment`); one running
  longer than ``daemon.on_event_timeout_s`` is killed with its process group.
  A command that fails, hangs or cannot start is logged as a warning, never
  more.
* ``apprise_urls`` go to the apprise library (``pip install 'slicerd[notify]'``)
  with a title such as ``slicerd: cube.stl done on mk3`` and the reason or
  figures as the body. Without the library the daemon logs one warning at
  start and sends nothing.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import subprocess
import threading
from dataclasses import dataclass
from typing import Any, Callable

from daemon.job_store import Job
from daemon.settings import DaemonSettings

log = logging.getLogger("slicerd.notify")


@dataclass(frozen=True)
class Event:
    kind: str                   # one of the events above
    fields: dict[str, Any]      # job_id, file, printer, reason, progress_percent, ...


def event_environment(event: Event) -> dict[str, str]:
    """``SLICERD_STATE`` (the event), ``SLICERD_JOB_ID``, ``SLICERD_FILE``,
    ``SLICERD_PRINTER``, ``SLICERD_REASON`` and every other field, upper-cased
    (``SLICERD_PROGRESS_PERCENT``, ``SLICERD_OUTCOME``, ...); empty when unknown."""
    env = {"SLICERD_STATE": event.kind}
    for key, value in event.fields.items():
        env[f"SLICERD_{key.upper()}"] = "" if value is None else str(value)
    for key in ("JOB_ID", "FILE", "PRINTER", "REASON"):
        env.setdefault(f"SLICERD_{key}", "")
    return env


def event_title(event: Event) -> str:
    f = event.fields
    where = f" on {f['printer']}" if f.get("printer") else ""
    what = event.kind
    if event.kind == "progress":
        what = f"{f.get('progress_percent')} %"
    if event.kind == "waiting for bed clear":
        return f"slicerd: {f.get('printer') or 'printer'} is waiting for bed clear " \
               f"(after {f.get('file')})"
    return f"slicerd: {f.get('file') or 'job'} {what}{where}"


class Notifier:
    """Delivers events in order from one thread (:meth:`emit` never blocks)."""

    def __init__(self, settings: DaemonSettings):
        self.command = settings.on_event
        self.timeout_s = settings.on_event_timeout_s
        self.urls = settings.apprise_urls
        self._apprise = None
        self._queue: queue.Queue[Event | None] = queue.Queue()
        self._thread: threading.Thread | None = None

    @property
    def enabled(self) -> bool:
        return bool(self.command or self._apprise is not None)

    def start(self) -> None:
        if self.urls:
            try:
                import apprise
            except ImportError:
                log.warning("daemon.apprise_urls is set but the apprise library is not "
                            "installed (pip install 'slicerd[notify]'); not sending them")
            else:
                self._apprise = apprise.Apprise()
                for url in self.urls:
                    if not self._apprise.add(url):
                        log.warning("daemon.apprise_urls: apprise does not take %r; skipped",
                                    url.split("://", 1)[0] + "://...")
        if self.enabled:
            self._thread = threading.Thread(target=self._run, name="notify", daemon=True)
            self._thread.start()

    def emit(self, kind: str, **fields: Any) -> None:
        if self._thread is not None:
            self._queue.put(Event(kind, fields))

    def close(self, timeout_s: float = 5.0) -> None:
        """Deliver what is queued (waiting at most ``timeout_s``), then stop."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            event = self._queue.get()
            if event is None:
                return
            try:
                if self.command:
                    self._run_command(event)
                if self._apprise is not None:
                    self._send_apprise(event)
            except Exception:  # a notification never takes the daemon down
                log.exception("notify: %s event failed", event.kind)

    def _run_command(self, event: Event) -> None:
        env = dict(os.environ)
        env.update(event_environment(event))
        try:
            proc = subprocess.Popen(["/bin/sh", "-c", self.command], env=env,
                                    stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            log.warning("daemon.on_event: cannot run %r: %s", self.command, exc)
            return
        try:
            output, _ = proc.communicate(timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.communicate()
            log.warning("daemon.on_event: %s event for job %s: killed after %g s "
                        "(daemon.on_event_timeout_s)", event.kind, event.fields.get("job_id"),
                        self.timeout_s)
            return
        text = output.decode("utf-8", "replace").strip()
        if text:
            log.debug("daemon.on_event (%s): %s", event.kind, text[-2000:])
        if proc.returncode != 0:
            last = text.splitlines()[-1] if text else ""
            log.warning("daemon.on_event: %s event for job %s: exit status %d%s", event.kind,
                        event.fields.get("job_id"), proc.returncode,
                        f": {last[:200]}" if last else "")

    def _send_apprise(self, event: Event) -> None:
        f = event.fields
        body = f.get("reason") or " ".join(
            f"{k}={v}" for k, v in f.items() if v is not None and k not in ("file", "printer"))
        if not self._apprise.notify(title=event_title(event), body=body or event.kind):
            log.warning("apprise: %s event for job %s was not delivered", event.kind,
                        f.get("job_id"))


class JobEvents:
    """Where the run loop's parts say what happened to a job: each event goes
    to the :class:`Notifier` and to every listener (the HTTP face's event
    stream), as ``(kind, fields)`` on the thread that emits it; a listener
    must not block."""

    def __init__(self, notifier: Notifier):
        self.notifier = notifier
        self.listeners: list[Callable[[str, dict[str, Any]], None]] = []

    def emit(self, kind: str, job: Job, **extra: Any) -> None:
        """One event for ``job`` (``extra``: ``progress_percent``); ``kind`` is
        one of the events above."""
        kind, fields = str(kind), self._fields(job, extra)    # a JobState: its word
        self.notifier.emit(kind, **fields)
        for listener in self.listeners:
            listener(kind, fields)

    def emit_live(self, kind: str, job: Job, **extra: Any) -> None:
        """An event for the listeners only (the event stream), not for
        ``daemon.on_event`` or apprise: ``slicing``, the slicing's progress a few
        times a second (``extra``: :meth:`gcode.progress.StageProgress.as_dict`)."""
        fields = self._fields(job, extra)
        for listener in self.listeners:
            listener(kind, fields)

    @staticmethod
    def _fields(job: Job, extra: dict[str, Any]) -> dict[str, Any]:
        result = job.result or {}
        fields = dict(
            job_id=job.id, file=job.source_name, printer=job.printer or job.inbox_printer,
            reason=job.reason, job_state=job.state, outcome=job.outcome_path,
            profile=job.profile, copy=f"{job.copy_index}/{job.copies}" if job.copies else None,
            layer_height_mm=result.get("layer_height_mm"),
            estimated_time_s=result.get("estimated_time_s"), **extra)
        return fields
