"""Intake: a claimed file becomes a job, or a refusal with its reason.

The inbox watcher (:mod:`daemon.watcher`) and an HTTP upload claim files;
:meth:`Intake.take` records each as a job (or refuses it at once: symlink,
hard link to a private file, not a regular file, too large, unknown type, bad
or late sidecar, duplicate). A claim it cannot record (a bug) is set aside
into ``failed/`` (:meth:`Intake.set_aside`), never left in ``claimed/``.

Copies (a sidecar's ``copies: N``) are N jobs; the first is sliced and the
others take its G-code when it is ready (:mod:`daemon.slicing`), each with a
claim folder of its own holding its file as a hard link.

At start-up, :meth:`Intake.recover_claims` takes the claim folders a kill
left: files claimed but not yet recorded become jobs (or refusals), and
whatever cannot be read goes to ``failed/`` with the reason.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import stat
import time
from pathlib import Path

from daemon.config import Config
from daemon.delivery import Delivery
from daemon.job_store import Job, JobState, JobStore
from daemon.notify import JobEvents
from daemon.outcomes import Outcomes, safe_stem
from daemon.printers import PrinterSlot, find_slot
from daemon.run_state import RunState
from daemon.settings import DaemonSettings
from daemon.sidecar import SidecarError, read_sidecar
from daemon.watcher import (SHARED, Claimed, display_name, holder_profile, is_sidecar,
                            sha256_nofollow)
from gcode.errors import quote

log = logging.getLogger("slicerd")

MODEL_SUFFIXES = (".stl", ".obj", ".ply", ".3mf")
GCODE_SUFFIXES = (".gcode", ".gco", ".g")

# claim folders made by the daemon itself (copies, retries), not by the inbox
_DERIVED_HOLDER = re.compile(r"-(copy\d+|retry)$")


class Intake:
    """Claims into jobs: ``inbox`` is where files are dropped (a link's
    target is said to be inside or outside it), ``claimed`` the claim folders."""

    def __init__(self, settings: DaemonSettings, inbox: Path, claimed: Path, store: JobStore,
                 printers: list[PrinterSlot], config: Config, outcomes: Outcomes,
                 delivery: Delivery, events: JobEvents, run: RunState):
        self.settings = settings
        self.inbox = inbox
        self.claimed = claimed
        self.store = store
        self.printers = printers
        self.config = config
        self.outcomes = outcomes
        self.delivery = delivery
        self.events = events
        self.run = run

    def take(self, claimed: Claimed) -> Job | None:
        """Record a claimed file as a job, now: the job, failed with its
        reason when it is refused. For a claim it could not record (a bug: the
        traceback is logged) the claimed files are set aside into ``failed/``
        with the reason, and the job is None (or the one recorded before the
        bug): a claim never stays behind in ``claimed/``."""
        try:
            return self._record(claimed)
        except Exception as exc:
            log.exception("%s: internal error while taking it", claimed.source_name)
            try:
                recorded = self.store.job_for_path(str(claimed.work_path))
            except Exception:
                recorded = None
            if recorded is None:
                self.set_aside([p for p in (claimed.work_path, claimed.sidecar) if p],
                               f"{claimed.source_name}: internal error while taking it "
                               f"({type(exc).__name__}); the daemon's log has the traceback")
            return recorded

    def base_config(self, printer: str | None, profile: str | None) -> Config:
        """The profile a job of the inbox folder (printer, profile) slices
        with before its sidecar: the folder's, the printer's, or the main one."""
        slot = find_slot(self.printers, printer)
        if slot is None:
            return self.printers[0].config if self.printers else self.config
        return slot.profile_config(profile)

    def set_aside(self, paths: list[Path], reason: str) -> None:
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
            if folder.parent.parent == self.claimed:
                try:
                    folder.rmdir()
                except OSError:
                    pass
        log.warning("%s: set aside -> %s", reason, target)

    # -- one claim ---------------------------------------------------------------

    def _record(self, claimed: Claimed) -> Job:
        """Record a claimed file as a job, or refuse it with a one-line reason."""
        path = claimed.work_path
        name = claimed.source_name
        stem, suffix = os.path.splitext(name)
        suffix = suffix.lower()
        kind = ("sidecar" if claimed.late_for is not None else "model" if suffix in MODEL_SUFFIXES
                else "gcode" if suffix in GCODE_SUFFIXES else None)
        digest = ""
        reason = self._refusal(claimed, kind, suffix)
        if reason is None:
            try:
                digest = sha256_nofollow(path)
            except OSError as exc:
                reason = f"{name}: cannot read: {exc.strerror or exc}"
        options: dict = {}
        if reason is None:
            options, reason = self._options(claimed, kind)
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
                      inbox_printer=options.get("printer") or claimed.printer,
                      profile=claimed.profile,
                      options_json=json.dumps(options) if options else None,
                      priority=options.get("priority", 0))
        job = self.store.add(work_path=str(path), state=state, reason=reason,
                             copies=copies if copies > 1 else None,
                             copy_index=1 if copies > 1 else None, **fields)
        if reason:
            log.warning("job %d refused: %s", job.id, reason)
            self.delivery.finalize(job)
            return job
        log.info("job %d queued: %s (%s, %d bytes%s%s%s)", job.id, name, kind,
                 claimed.size_bytes,
                 f", for {fields['inbox_printer']}" if fields["inbox_printer"] else "",
                 f", profile {claimed.profile}" if claimed.profile else "",
                 f", copy 1 of {copies}" if copies > 1 else "")
        self.events.emit("queued", job)
        for index in range(2, copies + 1):
            self._add_copy(job, claimed, index, fields)
        self.run.wake()
        return job

    def _options(self, claimed: Claimed, kind: str | None) -> tuple[dict, str | None]:
        """The options of the claim's sidecar ({} without one), and why the
        claim is refused for it (None: it is not)."""
        if claimed.sidecar is None:
            return {}, None
        shown = display_name(claimed.sidecar.name)
        try:
            options = read_sidecar(claimed.sidecar, shown,
                                   self.base_config(claimed.printer, claimed.profile))
            pinned = options.get("printer")
            if pinned is not None:
                why = self._pin_refusal(pinned, claimed)
                if why:
                    return options, f"{shown}: printer = {quote(pinned)}: {why}"
                if claimed.printer is None and find_slot(self.printers, pinned) is not None:
                    # checked again against the profile of the printer it names
                    options = read_sidecar(claimed.sidecar, shown,
                                           self.base_config(pinned, claimed.profile))
        except SidecarError as exc:
            return {}, str(exc)
        if kind == "gcode" and (options["orientation"] != "optimize"
                                or options["layer_height_mm"] or options["set"]):
            return options, (f"{shown}: {claimed.source_name} is G-code, already sliced; its "
                             f"sidecar may only set copies, priority, hold and printer")
        return options, None

    def _pin_refusal(self, pinned: str, claimed: Claimed) -> str | None:
        """Why a sidecar's ``printer:`` cannot pin its job (None: it can): a printer
        that is not one of this host's (or, in a farm, of any host's), or another
        than the printer folder the file was dropped in names."""
        if claimed.printer is not None and claimed.printer != pinned:
            return f"the file is in the folder of printer {quote(claimed.printer)}"
        names = [slot.name for slot in self.printers]
        if self.store.shared:
            names += [p["name"] for p in self.store.farm()["printers"] if p["name"] not in names]
        if pinned not in names:
            return f"no such printer (printers: {', '.join(names) or 'none'})"
        return None

    def _add_copy(self, first: Job, claimed: Claimed, index: int, fields: dict) -> Job:
        """Copy ``index`` of ``first`` (a sidecar's ``copies``): a queued job
        of its own, with a claim folder of its own."""
        work = self._claim_copy(claimed.work_path, claimed.sidecar, claimed.printer,
                                claimed.profile, index)
        stem = os.path.splitext(claimed.source_name)[0]
        copy = self.store.add(work_path=str(work), parent_id=first.id, copies=first.copies,
                              copy_index=index,
                              **dict(fields, name=safe_stem(f"{stem}-copy{index}")))
        log.info("job %d queued: %s, copy %d of %d (prints job %d's G-code)", copy.id,
                 claimed.source_name, index, first.copies, first.id)
        self.events.emit("queued", copy)
        return copy

    def _refusal(self, claimed: Claimed, kind: str | None, suffix: str) -> str | None:
        """Why a claimed file is refused before its content is read (None:
        it is not). A hard link to a private file is unlinked here: the file
        itself stays where it was linked from."""
        name = claimed.source_name
        if claimed.late_for is not None:
            taken = next((j for j in self.store.recent(100) if j.source_name == claimed.late_for
                          and j.inbox_printer == claimed.printer), None)
            return (f"{name}: came after {claimed.late_for} was taken"
                    + (f" (job {taken.id})" if taken else "")
                    + f"; it was applied to no job and is not kept for a later "
                      f"{claimed.late_for}: drop a sidecar with its model, or before it")
        if claimed.is_symlink:
            target = claimed.link_target or "?"
            resolved = os.path.normpath(os.path.join(str(self.inbox), target))
            where = ("outside the inbox" if not resolved.startswith(str(self.inbox) + os.sep)
                     else "inside the inbox")
            return (f"{name}: symbolic link to {quote(display_name(target))} ({where}) "
                    f"refused, and not kept; drop the file itself (nothing outside the inbox "
                    f"is read)")
        refused = _not_taken(claimed.work_path, name)
        if refused is not None:
            reason, keep = refused
            if not keep:            # the file itself stays where it was linked from
                os.unlink(claimed.work_path)
            return reason
        if claimed.size_bytes > self.settings.max_file_size_mb * 1048576:
            return (f"{name}: file is {claimed.size_bytes / 1048576:.1f} MB, above the "
                    f"{self.settings.max_file_size_mb:g} MB cap (daemon.max_file_size_mb)")
        if claimed.size_bytes == 0:
            return f"{name}: empty file (0 bytes)"
        if kind is None:
            return (f"{name}: unsupported file type {suffix or '(none)'!r}; expected one of "
                    f"{', '.join(MODEL_SUFFIXES + GCODE_SUFFIXES)}")
        return None

    def _claim_copy(self, path: Path, sidecar: Path | None, printer: str | None,
                    profile: str | None, index: int) -> Path:
        """A claim folder of its own for a copy, holding the file (and its
        sidecar) as hard links, copies where links cannot be made."""
        holder = self.claimed / (printer or SHARED) / (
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

    # -- start-up: the claim folders a kill left ------------------------------------

    def recover_claims(self, known: set[str]) -> None:
        """Take the claimed files that never became jobs (``known``: the work
        paths the job store has); anything that is not a claim folder, or a
        claim that cannot be taken (a bug), goes to ``failed/``."""
        names = {s.name for s in self.printers}
        for sub in sorted(self.claimed.iterdir()):
            if sub.is_symlink() or not sub.is_dir():
                self.set_aside([sub], f"{display_name(sub.name)}: found in "
                                      f"{self.claimed}, which holds only claim folders")
                continue
            printer = None if sub.name == SHARED or sub.name not in names else sub.name
            for holder in sorted(sub.iterdir()):
                try:
                    self._recover_claim(holder, printer, known)
                except Exception as exc:    # a bug: the claim goes to failed/, the rest on
                    log.exception("claim folder %s: cannot take it", holder)
                    files = ([f for f in holder.iterdir() if str(f) not in known]
                             if holder.is_dir() and not holder.is_symlink() else [holder])
                    self.set_aside(files, f"{display_name(holder.name)}: internal error while "
                                          f"taking the claim ({type(exc).__name__}); the "
                                          f"daemon's log has the traceback")

    def _recover_claim(self, holder: Path, printer: str | None, known: set[str]) -> None:
        """Take a claim folder the daemon stopped with: files claimed but not
        yet recorded become jobs (or refusals); whatever cannot be read goes to
        ``failed/`` with the reason. Never raises for what the folder holds."""
        if holder.is_symlink() or not holder.is_dir():
            self.set_aside([holder], f"{display_name(holder.name)}: not a claim folder (a "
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
            self.take(Claimed(
                source_name=path.name, printer=printer, work_path=path,
                is_symlink=is_link, link_target=os.readlink(path) if is_link else None,
                size_bytes=st.st_size, profile=holder_profile(holder.name),
                sidecar=side, late_for=late_for))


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
