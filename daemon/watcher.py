"""The inbox: find complete files and claim them by an atomic rename.

Layout: files at the top of the inbox are for the first idle printer; a
subfolder named after a printer (``inbox/<printer>/``) holds files for that
printer only, and its subfolders named after a profile
(``inbox/<printer>/<profile>/``) files to slice with that profile. Other
subfolders are left alone (a warning is logged once).

A sidecar ``NAME.yaml`` (or ``.yml``) beside ``NAME.stl`` is never taken by
itself: the model waits until its sidecar is complete too, and the two are
claimed into the same folder (the sidecar second). A sidecar with no model of
its name stays where it is, unless a model of its name was taken from that
folder without a sidecar before it came (remembered while the daemon runs,
the last :data:`MAX_TAKEN_REMEMBERED`): then it is late, claimed alone with
``late_for`` set, and refused by the caller, never kept for the next model
of that name.

A file is taken only when it is complete: its size and mtime have not changed
for ``stable_time_s``. Names that writers use while a file is still coming
(``*.part``, ``*.tmp``, ``*.crdownload``, ``*.partial``, ``*~``, ``*.swp``) and
dotfiles are never taken. A complete file is claimed by ``os.rename`` into a new
folder of its own, ``WORK/claimed/<printer or _shared>/<unique>/NAME``; rename is atomic on one file system, so when
two daemons share an inbox exactly one rename succeeds and the other sees
``FileNotFoundError`` and moves on. NAME is the file's :func:`display_name`
(one printable line, never longer), so nothing below sees a raw name.

Symbolic links are claimed (the link itself is moved, never followed) so
the caller can refuse them with a reason: nothing outside the inbox is read.
What the claim reports is what was renamed (looked at again after the
rename): a file swapped for a link after the completeness check is a link.

Folder events come from watchdog (inotify on Linux). Events only wake the
scanner early; a full rescan every ``poll_interval_s`` is the fallback for
file systems that send no events (network shares) and the safety net for
missed ones. With ``watch: poll`` no observer is started at all.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import stat
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from gcode.errors import safe_text

log = logging.getLogger("slicerd.watcher")

SHARED = "_shared"   # claim folder for the shared inbox (never a printer's name)
MAX_TAKEN_REMEMBERED = 1000   # models taken without a sidecar, for late sidecars
IGNORED_SUFFIXES = (".part", ".tmp", ".crdownload", ".partial", ".download", ".swp", "~")
SIDECAR_SUFFIXES = (".yaml", ".yml")


def is_sidecar(name: str) -> bool:
    return name.lower().endswith(SIDECAR_SUFFIXES)


def holder_profile(holder_name: str) -> str | None:
    """The folder profile a claim folder was made for (``<unique>+<profile>``)."""
    return holder_name.partition("+")[2] or None


def is_ignored(name: str) -> bool:
    """Temporary, partial and hidden names are never taken."""
    lower = name.lower()
    return name.startswith(".") or lower.endswith(IGNORED_SUFFIXES)


def display_name(name: str) -> str:
    """A file name as the daemon shows and keeps it: undecodable bytes
    (surrogate escapes), control and format characters each ``_``
    (:func:`gcode.errors.safe_text`), so it is safe for SQLite, JSON, logs and
    G-code comments; never longer in bytes than the name itself."""
    return safe_text(name)


@dataclass(frozen=True)
class Candidate:
    path: Path                 # in the inbox
    printer: str | None        # subfolder name, None = shared inbox
    size_bytes: int
    mtime_ns: int
    profile: str | None = None     # inbox/<printer>/<profile>/


@dataclass(frozen=True)
class Claimed:
    source_name: str           # display name as dropped
    printer: str | None
    work_path: Path            # where it is now (ours alone)
    is_symlink: bool
    link_target: str | None
    size_bytes: int
    profile: str | None = None     # the folder profile it was dropped in
    sidecar: Path | None = None    # NAME.yaml, claimed with it (beside work_path)
    origin: str = "inbox"          # or "upload" (the HTTP face): never refused as a duplicate
    late_for: str | None = None    # a sidecar that came after its model (this one) was taken


class StabilityTracker:
    """Remembers (size, mtime) per path and since when they are unchanged."""

    def __init__(self, stable_time_s: float, clock: Callable[[], float] = time.monotonic):
        self.stable_time_s = stable_time_s
        self.clock = clock
        self._seen: dict[Path, tuple[int, int, float]] = {}

    def observe(self, found: Iterable[Candidate]) -> tuple[list[Candidate], float | None]:
        """Feed one scan; returns the candidates stable long enough and the
        time (clock) at which the next one may become stable."""
        now = self.clock()
        present = set()
        ready, next_due = [], None
        for cand in found:
            present.add(cand.path)
            prev = self._seen.get(cand.path)
            if prev is None or prev[:2] != (cand.size_bytes, cand.mtime_ns):
                self._seen[cand.path] = (cand.size_bytes, cand.mtime_ns, now)
                since = now
            else:
                since = prev[2]
            due = since + self.stable_time_s
            if due <= now:
                ready.append(cand)
            else:
                next_due = due if next_due is None else min(next_due, due)
        for gone in set(self._seen) - present:
            del self._seen[gone]
        return ready, next_due

    def forget(self, path: Path) -> None:
        self._seen.pop(path, None)


class Inbox:
    """Scanning and claiming (no threads here; :class:`InboxWatcher` drives it)."""

    def __init__(self, inbox: Path, claim_dir: Path, printer_names: Iterable[str],
                 stable_time_s: float, profiles: dict[str, Iterable[str]] | None = None):
        self.inbox = Path(inbox)
        self.claim_dir = Path(claim_dir)
        self.printer_names = tuple(printer_names)
        # printer -> the profile folder names it serves
        self.profiles = {k: frozenset(v) for k, v in (profiles or {}).items()}
        self._sidecars: dict[Path, Candidate] = {}
        # (folder, stem) -> name of the models taken without a sidecar, latest last
        self._taken: dict[tuple[Path, str], str] = {}
        self.tracker = StabilityTracker(stable_time_s)
        self._warned: set[str] = set()
        self._counter = 0

    def prepare(self) -> bool:
        """Create the inbox, the per-printer subfolders and the claim folder.
        Returns True when the inbox itself was new."""
        created = not self.inbox.exists()
        self.inbox.mkdir(parents=True, exist_ok=True)
        for name in self.printer_names:
            sub = self.inbox / name
            if not sub.is_symlink():
                sub.mkdir(exist_ok=True)
        self.claim_dir.mkdir(parents=True, exist_ok=True)
        if os.stat(self.inbox).st_dev != os.stat(self.claim_dir).st_dev:
            raise OSError(f"work folder {self.claim_dir} is not on the inbox's file system "
                          f"({self.inbox}); claims are atomic renames and need one")
        return created

    def scan(self) -> list[Candidate]:
        """Every file that could be taken, with its size and mtime (lstat)."""
        found = []
        folders: list[tuple[Path, str | None, str | None]] = [(self.inbox, None, None)]
        try:
            entries = list(os.scandir(self.inbox))
        except FileNotFoundError:
            return []
        for entry in entries:
            if is_ignored(entry.name):
                continue
            if entry.is_dir(follow_symlinks=False):
                if entry.name in self.printer_names:
                    folders.append((Path(entry.path), entry.name, None))
                elif entry.name not in self._warned:
                    self._warned.add(entry.name)
                    log.warning("inbox: ignoring folder %s/ (not a printer's name; printers: %s)",
                                display_name(entry.name), ", ".join(self.printer_names) or "none")
        for folder, printer, profile in folders:
            try:
                listing = entries if printer is None else list(os.scandir(folder))
            except (FileNotFoundError, NotADirectoryError):
                continue
            for entry in listing:
                if is_ignored(entry.name):
                    continue
                if printer is not None and profile is None \
                        and entry.is_dir(follow_symlinks=False):
                    if entry.name in self.profiles.get(printer, ()):
                        folders.append((Path(entry.path), printer, entry.name))
                    elif f"{printer}/{entry.name}" not in self._warned:
                        self._warned.add(f"{printer}/{entry.name}")
                        log.warning("inbox: ignoring folder %s/%s/ (not a profile's name; "
                                    "profiles: %s)", printer, display_name(entry.name),
                                    ", ".join(sorted(self.profiles.get(printer, ()))) or "none")
                    continue
                try:
                    st = entry.stat(follow_symlinks=False)
                except FileNotFoundError:
                    continue
                if stat.S_ISREG(st.st_mode) or stat.S_ISLNK(st.st_mode):
                    found.append(Candidate(Path(entry.path), printer, st.st_size, st.st_mtime_ns,
                                           profile))
        return found

    def ready(self) -> tuple[list[Candidate], float | None]:
        """Complete files to claim: sidecars are held back (they go with their
        model), and a model waits while its sidecar is still changing."""
        found = self.scan()
        ready, next_due = self.tracker.observe(found)
        stable = {c.path for c in ready}
        stems = {}
        for cand in found:
            if not is_sidecar(cand.path.name):
                stems.setdefault((cand.path.parent, os.path.splitext(cand.path.name)[0]), cand)
        self._sidecars = {}
        waiting, late = set(), set()
        for cand in found:
            if is_sidecar(cand.path.name):
                key = (cand.path.parent, os.path.splitext(cand.path.name)[0])
                model = stems.get(key)
                if model is None:
                    if key in self._taken and cand.path in stable:
                        late.add(cand.path)     # its model was taken before it came
                    continue                    # else a sidecar alone waits for its model
                if cand.path in stable:
                    self._sidecars[model.path] = cand
                else:
                    waiting.add(model.path)
        return [c for c in ready if (not is_sidecar(c.path.name) or c.path in late)
                and c.path not in waiting], next_due

    def claim(self, cand: Candidate) -> Claimed | None:
        """Rename the file into the claim folder; None if someone else took it
        (or it changed since the scan and must settle again). It is claimed
        under its :func:`display_name` (a safe one), and what was renamed is
        what counts: a file swapped for a link after the check is a link."""
        try:
            st = os.lstat(cand.path)
        except FileNotFoundError:
            self.tracker.forget(cand.path)
            return None
        if (st.st_size, st.st_mtime_ns) != (cand.size_bytes, cand.mtime_ns):
            return None
        self._counter += 1
        shown = display_name(cand.path.name)
        holder = (self.claim_dir / (cand.printer or SHARED)
                  / (f"{time.time_ns():x}-{os.getpid()}-{self._counter}"
                     + (f"+{cand.profile}" if cand.profile else "")))
        holder.mkdir(parents=True)
        target = holder / shown
        try:
            os.rename(cand.path, target)
        except FileNotFoundError:
            holder.rmdir()
            self.tracker.forget(cand.path)
            return None
        self.tracker.forget(cand.path)
        key = (cand.path.parent, os.path.splitext(cand.path.name)[0])
        sidecar = late_for = None
        if is_sidecar(cand.path.name):          # a late one (see ready)
            late_for = self._taken.pop(key, None) or "its model"
        else:
            side = self._sidecars.pop(cand.path, None)
            if side is not None:
                try:
                    os.rename(side.path, holder / display_name(side.path.name))
                    sidecar = holder / display_name(side.path.name)
                except OSError:
                    pass                        # gone (or not ours to move): the model alone
                self.tracker.forget(side.path)
            self._taken.pop(key, None)
            if sidecar is None:                 # a sidecar coming after it is late
                self._taken[key] = shown
                while len(self._taken) > MAX_TAKEN_REMEMBERED:
                    del self._taken[next(iter(self._taken))]
        is_link, link_target = stat.S_ISLNK(st.st_mode), None
        try:
            st = os.lstat(target)
            is_link = stat.S_ISLNK(st.st_mode)
            link_target = os.readlink(target) if is_link else None
        except OSError:
            pass                                # changed under us: _on_claimed reads it again
        return Claimed(source_name=shown, printer=cand.printer, work_path=target,
                       is_symlink=is_link, link_target=link_target, size_bytes=st.st_size,
                       profile=cand.profile, sidecar=sidecar, late_for=late_for)


class InboxWatcher:
    """A thread that claims complete files and hands each to ``on_claimed``."""

    def __init__(self, inbox: Inbox, on_claimed: Callable[[Claimed], None], *,
                 watch: str = "auto", poll_interval_s: float = 1.0):
        self.inbox = inbox
        self.on_claimed = on_claimed
        self.watch = watch
        self.poll_interval_s = poll_interval_s
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._observer = None
        self._thread: threading.Thread | None = None
        self.mode = "poll"

    def start(self) -> None:
        if self.watch in ("auto", "inotify"):
            try:
                self._observer = self._start_observer()
                self.mode = "events"
            except Exception as exc:  # inotify limits, unsupported file systems
                if self.watch == "inotify":
                    raise OSError(f"cannot watch {self.inbox.inbox} for events: {exc}") from None
                log.warning("inbox: no folder events (%s); polling every %gs", exc,
                            self.poll_interval_s)
        self._thread = threading.Thread(target=self._run, name="inbox-watcher", daemon=True)
        self._thread.start()
        log.info("inbox: watching %s (%s, rescan every %gs, stable after %gs)",
                 self.inbox.inbox, self.mode, self.poll_interval_s,
                 self.inbox.tracker.stable_time_s)

    def _start_observer(self):
        from watchdog.events import FileSystemEventHandler
        from watchdog.observers import Observer

        wake = self._wake

        class Handler(FileSystemEventHandler):
            def on_any_event(self, event):
                wake.set()

        observer = Observer()
        observer.schedule(Handler(), str(self.inbox.inbox), recursive=True)
        observer.daemon = True
        observer.start()
        return observer

    def stop_taking(self) -> None:
        """Stop claiming files (SIGTERM); the thread ends."""
        self._stop.set()
        self._wake.set()

    def join(self, timeout: float | None = None) -> None:
        if self._observer is not None:
            self._observer.stop()
            self._observer.join(timeout)
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        next_due = None
        while not self._stop.is_set():
            try:
                ready, next_due = self.inbox.ready()
                for cand in ready:
                    if self._stop.is_set():
                        break
                    claimed = self.inbox.claim(cand)
                    if claimed is not None:
                        self.on_claimed(claimed)
            except Exception:
                log.exception("inbox: scan failed; retrying")
            timeout = self.poll_interval_s
            if next_due is not None:
                timeout = max(0.02, min(timeout, next_due - time.monotonic() + 0.01))
            self._wake.wait(timeout)
            self._wake.clear()


def sha256_nofollow(path: Path) -> str:
    """The SHA-256 of a claimed file, read without following a link (and
    without waiting on a FIFO: only a regular file is read)."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OSError(errno.EINVAL, "not a regular file", str(path))
    os.set_blocking(fd, True)
    digest = hashlib.sha256()
    with os.fdopen(fd, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()

