"""The queue and the history as the command line shows them, and ``slicerd retry``.

Functions over the job store (:mod:`daemon.job_store`), used by the daemon's
request path (:class:`daemon.commands.Commands`) and, when no
daemon runs, by the command line on the store itself.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from daemon.api import ErrorKind
from daemon.config import Config
from daemon.job_store import TERMINAL, WAITING, Job, JobState, JobStore, QueueError
from daemon.outcomes import iso_utc, open_kept
from daemon.sidecar import SidecarError, read_sidecar
from daemon.watcher import SHARED, sha256_nofollow


def retry_job(store: JobStore, claimed: Path, job_id: int, sidecar_base: Config) -> Job:
    """``slicerd retry JOB``: a failed, cancelled or interrupted job queued
    again, as a new job, from its own file (the one kept in its outcome
    folder) and its sidecar (read again: it may have been fixed). A retry
    prints once, whatever ``copies`` said."""
    try:
        old = store.get(job_id)
    except KeyError:
        raise QueueError(ErrorKind.NOT_FOUND, f"no job {job_id}") from None
    if old.state not in (JobState.FAILED, JobState.CANCELLED, JobState.INTERRUPTED):
        raise QueueError(ErrorKind.CONFLICT,
                         f"job {job_id} is {old.state}; only failed, cancelled or interrupted "
                         f"jobs can be retried")
    if old.kind not in ("model", "gcode"):
        raise QueueError(ErrorKind.REFUSED,
                         f"job {job_id}: {old.source_name} is not a model or a G-code file; "
                         f"nothing to retry (drop the file it belongs with)")
    candidates = [Path(old.outcome_path) / old.source_name] if old.outcome_path else []
    candidates.append(Path(old.work_path))
    roots = [Path(old.outcome_path).parent] if old.outcome_path else []
    source = kept = None
    for candidate in candidates:        # read without following a link (open_kept)
        try:
            kept = open_kept(candidate, roots + [claimed.parent])
        except OSError:
            continue
        source = candidate
        break
    if source is None:
        raise QueueError(ErrorKind.REFUSED,
                         f"job {job_id}: its file {old.source_name} is no longer in "
                         f"{old.outcome_path or old.work_path}; drop it again")
    options = old.options
    side = next((source.parent / (os.path.splitext(old.source_name)[0] + suffix)
                 for suffix in (".yaml", ".yml")
                 if (source.parent / (os.path.splitext(old.source_name)[0] + suffix)).is_file()),
                None)
    if side is not None:
        try:
            options = read_sidecar(side, side.name, sidecar_base)
        except SidecarError as exc:
            kept.close()
            raise QueueError(ErrorKind.REFUSED, f"job {job_id}: {exc}") from None
    if options:
        options = dict(options, copies=1)
    holder = claimed / (old.inbox_printer or SHARED) / (
        f"{time.time_ns():x}-{os.getpid()}-retry" + (f"+{old.profile}" if old.profile else ""))
    holder.mkdir(parents=True)
    target = holder / old.source_name
    with kept, open(target, "wb") as copy:
        shutil.copyfileobj(kept, copy)
    if side is not None:
        shutil.copy2(side, holder / side.name)
    return store.add(name=old.name, source_name=old.source_name, kind=old.kind,
                     work_path=str(target), sha256=sha256_nofollow(target),
                     size_bytes=target.stat().st_size, inbox_printer=old.inbox_printer,
                     profile=old.profile, options_json=json.dumps(options) if options else None,
                     priority=options.get("priority", 0) if options else 0, retry_of=old.id)


def queue_rows(store: JobStore, printers: list[dict]) -> list[dict[str, Any]]:
    """``slicerd queue``: the jobs printing (position 0) and then the waiting
    ones in queue order (position 1 = next), each with its printer, state and
    ETA: ``eta_s``, the estimated seconds until its print ends (the current
    print's remaining time plus the estimates of the prints before it on its
    printer, each at the printer's ``time_scale``, taking every bed clear as
    immediate), None when one of them has no estimate yet (not sliced, G-code
    file) or the job has no printer yet."""
    live = {p["name"]: p for p in printers}
    if store.shared:            # a farm: the other hosts' printers as they last beat
        for p in store.farm()["printers"]:
            live.setdefault(p["name"], p)
    ahead: dict[str, float | None] = {}
    rows = []
    for job in store.queue([JobState.PRINTING]):
        progress = (live.get(job.printer) or {}).get("progress") or {}
        eta = progress.get("eta_s")
        ahead[job.printer] = eta
        rows.append(_queue_row(0, job, eta, live))
    for position, job in enumerate(store.queue(WAITING), 1):
        printer = job.printer or job.inbox_printer
        estimate = (job.result or {}).get("estimated_time_s")
        if estimate is None and job.parent_id is not None:
            try:
                estimate = (store.get(job.parent_id).result or {}).get("estimated_time_s")
            except KeyError:
                pass
        before = ahead.get(printer, 0.0)
        scale = (live.get(printer) or {}).get("time_scale", 1.0)
        eta = None if printer is None or before is None or estimate is None else \
            before + estimate * scale
        if printer is not None:
            ahead[printer] = eta
        rows.append(_queue_row(position, job, eta, live))
    return rows


def _queue_row(position: int, job: Job, eta: float | None, live: dict) -> dict[str, Any]:
    printer = job.printer or job.inbox_printer
    return {"position": position, "id": job.id, "file": job.source_name, "printer": printer,
            "state": job.state, "eta_s": eta, "priority": job.priority,
            "copy": f"{job.copy_index}/{job.copies}" if job.copies else None,
            "profile": job.profile,
            "printer_state": (live.get(printer) or {}).get("state"), **job.farm_fields()}


def history_rows(store: JobStore, since: float | None = None) -> list[dict[str, Any]]:
    """``slicerd history``: every finished job (ended at or after ``since``),
    oldest first: file, printer, state, started (the print's start, else the
    job's creation) and ended (UTC ISO), print seconds real and estimated,
    filament, layer height, direction, reason."""
    rows = []
    for job in store.list(states=TERMINAL):
        ended = job.finished_at or job.updated_at
        if since is not None and ended < since:
            continue
        printing = [at for at, state, _ in store.events(job.id) if state == JobState.PRINTING]
        result = job.result or {}
        printed = job.print_result or {}
        direction = result.get("direction")
        rows.append({
            "id": job.id, "file": job.source_name, "printer": job.printer or job.inbox_printer,
            "state": job.state,
            "started": iso_utc(printing[-1] if printing else job.created_at),
            "ended": iso_utc(ended),
            "print_seconds": printed.get("seconds"),
            "estimated_seconds": result.get("estimated_time_s"),
            "filament_mm": result.get("filament_mm"), "filament_g": result.get("filament_g"),
            "layer_height_mm": result.get("layer_height_mm"),
            "direction": list(direction) if direction else None,
            "profile": job.profile,
            "copy": f"{job.copy_index}/{job.copies}" if job.copies else None,
            "retry_of": job.retry_of, "reason": job.reason, **job.farm_fields()})
    return rows
