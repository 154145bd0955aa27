"""Outcome delivery: a finished job's folder, put together and moved into place once.

Every job has a work folder ``WORK/jobs/<id>/`` for what it makes on the way
(the G-code of each slicing attempt, the printer's log of the print). When the
job ends, :meth:`Outcomes.deliver` puts its outcome together in
``WORK/jobs/<id>/out`` and moves it into ``done/NAME`` or ``failed/NAME`` by
one rename, so a kill at any moment leaves either no outcome or a whole one.
Each step can run again after a kill: files already moved are not looked for
again, the folder reserved for the job is kept in the job store (the
``remember`` callback) before anything moves into it, and an outcome already
in place is not replaced.

Outcome folders: ``done/NAME/`` holds ``NAME.gcode``, ``NAME.json`` and the
file as dropped; ``failed/NAME/`` holds ``NAME.error.txt`` (one line),
``NAME.json`` and the file as dropped (a symbolic link is not kept: it is
removed, its target is in the reason). With a virtual printer both hold the
commands the printer accepted, ``NAME.printer.log``. A print that started and
did not end done also keeps its ``NAME.gcode`` in ``failed/NAME/``, and how
far it got (:func:`stopped_at`: ``stopped_at`` in ``NAME.json``, and the
reason's end). NAME is the file's stem
made safe (:func:`safe_stem`: one printable line, at most
:data:`MAX_NAME_BYTES` bytes); when taken, ``NAME-<job id>``
(:func:`reserve`). Files that could not become a job at all go to
``failed/NAME/`` the same way (:meth:`Outcomes.set_aside`).

What is kept is read back (the HTTP job view, ``slicerd retry``) only through
:func:`open_kept`, which follows no link: ``done/`` and ``failed/`` are the
users' folders, and a link put there must not make the daemon read elsewhere.

Works on paths and a :class:`daemon.job_store.Job` record only; the job store is
the caller's.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import stat
import time
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable

from daemon.job_store import TERMINAL, Job, JobState, one_line
from daemon.link import protocol
from gcode.errors import safe_text

log = logging.getLogger("slicerd")

Event = tuple[float, str, str | None]     # (at, state, note), as JobStore.events gives


class Outcomes:
    """The jobs' work folders (under ``jobs``) and their delivery into
    ``done`` or ``failed``."""

    def __init__(self, done: Path, failed: Path, jobs: Path):
        self.done = done
        self.failed = failed
        self.jobs = jobs

    def job_dir(self, job_id: int) -> Path:
        """The job's work folder (it may not exist)."""
        return self.jobs / str(job_id)

    def printer_log(self, job: Job) -> Path:
        """Where the print of ``job`` records the printer's accepted commands."""
        return self.job_dir(job.id) / f"{job.name}.printer.log"

    def print_progress(self, job: Job) -> Path:
        """Where the print of ``job`` keeps the last line the printer
        acknowledged (see :meth:`daemon.printers.PrinterLink.print_file`)."""
        return self.job_dir(job.id) / "print-progress.json"

    def deliver(self, job: Job, events: Iterable[Event],
                remember: Callable[[Path], Any]) -> Path:
        """Put the outcome of ``job`` (terminal) together and move it into
        place; the outcome folder.

        ``events`` is the job's history for ``NAME.json``; ``remember(folder)``
        must keep the folder reserved for the job (``job.outcome_path`` on
        the next call) before it returns.
        """
        assert job.state in TERMINAL, job.state
        staged = self.stage(job, events)
        target = self._target(job, remember)
        self._place(job, staged, target)
        return target

    def stage(self, job: Job, events: Iterable[Event]) -> Path:
        """``WORK/jobs/<id>/out`` with everything the outcome holds."""
        job_dir = self.job_dir(job.id)
        staged = job_dir / "out"
        staged.mkdir(parents=True, exist_ok=True)
        name = job.name
        source = Path(job.work_path)
        if os.path.lexists(source):
            _keep(source, staged / job.source_name)
        if source.parent.is_dir() and source.parent.parent.parent.name == "claimed":
            for other in source.parent.iterdir():     # its sidecar, claimed with it
                if not os.path.lexists(staged / other.name):
                    _keep(other, staged / other.name)
        try:
            source.parent.rmdir()       # its claim folder
        except OSError:
            pass
        # the G-code goes with the outcome of a model that was sliced, whatever
        # the end: a print cut off is judged (and maybe finished) from it
        printed = job.print_result is not None or self.print_progress(job).exists()
        if job.kind == "model" and job.gcode_path and os.path.exists(job.gcode_path) and (
                job.state == JobState.DONE or printed):
            os.rename(job.gcode_path, staged / f"{name}.gcode")
        elif job.state == JobState.DONE and job.kind == "gcode":
            kept = staged / job.source_name
            if job.source_name != f"{name}.gcode" and kept.exists():
                os.rename(kept, staged / f"{name}.gcode")
        printer_log = self.printer_log(job)
        if printer_log.exists():
            os.rename(printer_log, staged / printer_log.name)
        stopped = None
        if job.state != JobState.DONE and printed:
            gcode = staged / (f"{name}.gcode" if job.kind == "model" else job.source_name)
            stopped = stopped_at(gcode, self._lines_done(job)) if gcode.exists() else None
        if job.state != JobState.DONE:
            where = f"; {describe_stop(stopped)}" if stopped else ""
            (staged / f"{name}.error.txt").write_text(
                one_line((job.reason or job.state) + where) + "\n", encoding="utf-8")
        (staged / f"{name}.json").write_text(
            json.dumps(record(job, events, stopped), indent=2, ensure_ascii=False) + "\n",
            encoding="utf-8")
        return staged

    def set_aside(self, files: Iterable[Path], name: str, reason: str, file: str) -> Path:
        """Files that could not become a job (a claim the daemon cannot
        read or record) into ``failed/NAME/``, put together and moved as one
        like any outcome: the files (links dropped, never kept), ``NAME.error.txt``
        (``reason``, one line) and ``NAME.json`` (``"job": null``). ``file``
        is the name the files came as. Returns the folder."""
        name = safe_stem(name)
        staged = self.jobs / f"aside-{time.time_ns():x}-{os.getpid()}" / "out"
        staged.mkdir(parents=True)
        for path in files:
            if os.path.lexists(path):
                _keep(path, staged / safe_text(path.name))
        reason = one_line(reason)
        (staged / f"{name}.error.txt").write_text(reason + "\n", encoding="utf-8")
        now = time.time()
        (staged / f"{name}.json").write_text(json.dumps(
            {"job": None, "file": file, "state": JobState.FAILED, "reason": reason, "kind": "claim",
             "events": [{"at": iso_utc(now), "state": JobState.FAILED, "note": reason}]},
            indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
        target = reserve(self.failed, name, f"{now:.0f}")
        os.rename(staged, target)
        shutil.rmtree(staged.parent, ignore_errors=True)
        return target

    def open(self, path: str | os.PathLike) -> BinaryIO:
        """A job's file (in ``done/``, ``failed/`` or the work folder) opened
        for reading without following a link (:func:`open_kept`)."""
        return open_kept(path, (self.done, self.failed, self.jobs.parent))

    def _lines_done(self, job: Job) -> int:
        """The last line the printer acknowledged: the print's result, else
        (a kill cut the print off) what the print wrote down as it went."""
        lines = (job.print_result or {}).get("lines")
        if lines is None:
            try:
                lines = json.loads(self.print_progress(job).read_text())["lines_done"]
            except (OSError, ValueError, KeyError, TypeError):
                lines = 0
        return int(lines)

    def _target(self, job: Job, remember: Callable[[Path], Any]) -> Path:
        """The folder reserved for the job: the one remembered, else a new one."""
        if job.outcome_path is not None and Path(job.outcome_path).is_dir():
            return Path(job.outcome_path)
        target = reserve(self.done if job.state == JobState.DONE else self.failed, job.name, job.id)
        remember(target)
        return target

    def _place(self, job: Job, staged: Path, target: Path) -> None:
        try:
            os.rename(staged, target)   # replaces the empty reserved folder
        except OSError:
            if any(target.iterdir()):
                log.info("job %d: outcome %s was already in place", job.id, target)
            else:
                raise
        shutil.rmtree(self.job_dir(job.id), ignore_errors=True)


def _keep(path: Path, target: Path) -> None:
    """Move a claimed file into an outcome; a symbolic link is removed
    instead (a refused link is never kept as a link: its target is in the
    reason)."""
    if os.path.islink(path):
        os.unlink(path)
    else:
        os.rename(path, target)


def open_kept(path: str | os.PathLike, roots: Iterable[Path]) -> BinaryIO:
    """``path`` opened for reading without following a symbolic link: not
    its own name (``O_NOFOLLOW``) nor any folder between it and the one of
    ``roots`` it lies in (each opened in turn, ``O_NOFOLLOW``, from the one
    before); only a regular file is opened (a FIFO or a device is refused
    without waiting on it). :class:`OSError` otherwise (``ELOOP`` for a
    link), naming the path."""
    path = Path(os.path.abspath(path))
    root = next((Path(r) for r in roots if path.is_relative_to(r) and path != Path(r)), None)
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    if root is None:
        fd = os.open(path, flags)
    else:
        parts = path.relative_to(root).parts
        folder = os.open(root, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            for part in parts[:-1]:
                inner = os.open(part, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC,
                                dir_fd=folder)
                os.close(folder)
                folder = inner
            fd = os.open(parts[-1], flags, dir_fd=folder)
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        finally:
            os.close(folder)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OSError(errno.EINVAL, "not a regular file", str(path))
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def record(job: Job, events: Iterable[Event], stopped: dict | None = None) -> dict[str, Any]:
    """NAME.json: what was chosen, how long it took, how the print went
    (``stopped_at``, see :func:`stopped_at`, for a print that did not end done)."""
    result = job.result or {}
    out = {
        "job": job.id, "file": job.source_name, "state": job.state, "reason": job.reason,
        "kind": job.kind, "printer": job.printer or job.inbox_printer, "sha256": job.sha256,
        "size_bytes": job.size_bytes, "attempts": job.attempts,
        "profile": job.profile, "options": job.options or None,
        "copy": f"{job.copy_index}/{job.copies}" if job.copies else None,
        "retry_of": job.retry_of,
    }
    out.update(summary(result))
    out["slicing"] = result or None
    out["print"] = job.print_result
    out["stopped_at"] = stopped
    out["events"] = [{"at": iso_utc(at), "state": state, "note": note}
                     for at, state, note in events]
    return out


def stopped_at(gcode: Path, lines_done: int) -> dict[str, Any]:
    """How far a print got: ``{line, lines_total, command, layer, z_mm}``.

    ``line`` is the last job line the printer acknowledged (the host numbers
    the file's commands from 1, comments and blank lines dropped, as
    :func:`daemon.link.host.load_job` does) and ``command`` that line;
    ``layer`` is the layer it belongs to (the last ``;LAYER:n`` comment
    before it, else the count of ``;LAYER_CHANGE`` comments; None when the
    file marks no layers) and ``z_mm`` the nozzle height then (the last
    ``G0``/``G1`` Z, relative moves added up; None before any).
    """
    count = 0
    layer: int | None = None
    changes = 0
    z_mm: float | None = None
    relative = False
    command = None
    with open(gcode, encoding="utf-8", errors="replace") as lines:
        for raw in lines:
            text = raw.strip()
            if text.startswith(";"):
                if count >= lines_done:
                    continue
                upper = text.upper()
                if upper.startswith(";LAYER:"):
                    try:
                        layer = int(text[7:].strip())
                    except ValueError:
                        pass
                elif upper.startswith(";LAYER_CHANGE"):
                    changes += 1
                continue
            cmd = protocol.clean_command(raw)
            if not cmd:
                continue
            count += 1
            if count > lines_done:
                continue        # counted for lines_total only
            command = cmd
            if "Z" not in cmd.upper() and cmd[:3].upper() not in ("G90", "G91", "G28"):
                continue        # neither a Z move, a homing nor a change of mode
            code, words = protocol.command_words(cmd)
            if code == "G90":
                relative = False
            elif code == "G91":
                relative = True
            elif code in ("G0", "G1") and words.get("Z") is not None:
                z_mm = (z_mm or 0.0) + words["Z"] if relative else words["Z"]
            elif code == "G28":
                z_mm = 0.0 if not words or "Z" in words else z_mm
    if layer is None and changes:
        layer = changes
    return {"line": min(lines_done, count), "lines_total": count, "command": command,
            "layer": layer, "z_mm": None if z_mm is None else round(z_mm, 4)}


def describe_stop(stopped: dict[str, Any]) -> str:
    """``stopped_at`` in words, for the one-line reason."""
    text = f"the printer acknowledged line {stopped['line']} of {stopped['lines_total']}"
    if stopped["layer"] is not None:
        text += f", layer {stopped['layer']}"
    if stopped["z_mm"] is not None:
        text += f", Z {stopped['z_mm']:g} mm"
    return text


def summary(result: dict) -> dict[str, Any]:
    """The headline figures of a slicing result, under stable names (None
    where the result does not have one)."""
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
    out["support_estimated_mm3"] = pick("orientation_terms.support_estimated_mm3")
    out["bed_contact_mm2"] = pick("printability.first_layer_contact_mm2")
    return out


def reserve(base: Path, name: str, job_id: int | str) -> Path:
    """A new, empty folder in ``base`` for the job's outcome: ``NAME``, else
    ``NAME-<job id>``, else ``NAME-<job id>-2``, ``-3``, ...; an existing
    folder is never reused."""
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


# a NAME's UTF-8 bytes at most: the longest file an outcome makes of it,
# NAME-<job id>-<n>/NAME.printer.log or NAME.a<n>.gcode.tmp, stays well within
# the 255 bytes a file name may have
MAX_NAME_BYTES = 200


def safe_stem(stem: str) -> str:
    """A file's stem as a job's NAME: one printable path component
    (:func:`gcode.errors.safe_text`) of at most :data:`MAX_NAME_BYTES` UTF-8
    bytes, cut at a character, ``job`` when nothing usable is left."""
    stem = safe_text(stem).strip().replace(os.sep, "_")
    stem = cut_utf8(stem, MAX_NAME_BYTES).rstrip()
    if not stem or stem in (".", ".."):
        stem = "job"
    return stem


def cut_utf8(text: str, max_bytes: int) -> str:
    """``text`` cut to at most ``max_bytes`` UTF-8 bytes, at a character."""
    data = text.encode("utf-8", "surrogatepass")
    if len(data) <= max_bytes:
        return text
    return data[:max_bytes].decode("utf-8", "ignore")


def iso_utc(t: float) -> str:
    """A time stamp (seconds since the epoch) as ISO 8601 UTC with milliseconds."""
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"
