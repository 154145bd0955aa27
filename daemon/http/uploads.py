"""An uploaded file into the inbox, exactly like a dropped one.

:func:`safe_name` turns the name a client sends into one file name inside the
inbox (no folders, no ``..``, no hidden or control characters);
:func:`inbox_folder` maps OctoPrint's ``path`` field onto the inbox's printer
and profile folders. :class:`Upload` streams the body to a hidden temporary
name in the inbox (which the watcher never takes) and renames it into place
when it is whole, so the watcher sees a complete file or none. With
``hold`` a sidecar ``NAME.yaml`` saying ``hold: true`` is put beside it first
(the watcher takes a model together with its sidecar).
"""

from __future__ import annotations

import os
import secrets
import unicodedata
from pathlib import Path

MAX_NAME_BYTES = 200


class UploadError(ValueError):
    """A refused upload: an HTTP status and one line for the client."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def safe_name(name: str, suffixes: tuple[str, ...]) -> str:
    """``'../../x.stl'`` -> ``'x.stl'``: the last path component (``/`` or
    ``\\``), control and format characters dropped, leading dots and blanks
    stripped; 400 when nothing is left, 415 for a suffix not in ``suffixes``."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(c for c in base if unicodedata.category(c)[0] != "C")
    base = base.strip().lstrip(". ").strip()
    while len(base.encode("utf-8")) > MAX_NAME_BYTES:
        stem, dot, suffix = base.rpartition(".")
        base = (stem[:-1] + dot + suffix) if stem else base[:-1]
    if not base or base.startswith("."):
        raise UploadError(400, f"file name {name!r}: no usable name left (hidden or empty "
                               f"names are refused)")
    suffix = os.path.splitext(base)[1].lower()
    if suffix not in suffixes:
        raise UploadError(415, f"{base}: unsupported file type {suffix or '(none)'!r}; "
                               f"expected one of {', '.join(suffixes)}")
    return base


def inbox_folder(path: str, printers: dict[str, tuple[str, ...]]) -> tuple[str, ...]:
    """OctoPrint's ``path`` field (a folder) as inbox subfolders: ``''`` (the
    shared inbox), ``'PRINTER'`` or ``'PRINTER/PROFILE'``; ``printers`` maps
    each printer to its profile folder names. 400 naming what is allowed."""
    parts = tuple(p for p in (path or "").replace("\\", "/").split("/") if p)
    if not parts:
        return ()
    printer = parts[0]
    if printer in printers and (len(parts) == 1 or (len(parts) == 2
                                                    and parts[1] in printers[printer])):
        return parts
    allowed = [""] + [f"{p}{'/' + q if q else ''}" for p, qs in printers.items()
                      for q in ("",) + tuple(qs)]
    raise UploadError(400, f"path {path!r}: not an inbox folder; path may be "
                           + ", ".join(repr(a) for a in allowed))


class Upload:
    """One file on its way into ``inbox``: ``write`` its chunks, then
    ``commit`` (or ``discard``)."""

    def __init__(self, inbox: Path, max_bytes: int):
        self.inbox = Path(inbox)
        self.max_bytes = max_bytes
        self.size_bytes = 0
        self.tmp = self.inbox / f".slicerd-upload-{secrets.token_hex(8)}.part"
        self.inbox.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        self._fh = os.fdopen(fd, "wb")

    def write(self, chunk: bytes) -> None:
        self.size_bytes += len(chunk)
        if self.size_bytes > self.max_bytes:
            self.discard()
            raise UploadError(413, f"upload larger than {self.max_bytes / 1048576:g} MB "
                                   f"(daemon.http_max_upload_mb)")
        self._fh.write(chunk)

    def commit(self, folder: tuple[str, ...], name: str, hold: bool) -> Path:
        """Rename into ``inbox/FOLDER/NAME`` (after its ``hold`` sidecar)."""
        self._fh.close()
        if self.size_bytes == 0:
            self.discard()
            raise UploadError(400, f"{name}: empty file (0 bytes)")
        target_dir = self.inbox.joinpath(*folder)
        target_dir.mkdir(parents=True, exist_ok=True)
        target = target_dir / name
        if hold:
            stem = os.path.splitext(name)[0]
            side = target_dir / f"{stem}.yaml"
            if side.exists() or (target_dir / f"{stem}.yml").exists():
                self.discard()
                raise UploadError(409, f"{side.name} already waits in the inbox beside "
                                       f"{name}; upload with print=true or another name")
            tmp_side = target_dir / f".slicerd-upload-{secrets.token_hex(8)}.part"
            tmp_side.write_text("hold: true      # uploaded with print=false: waits for "
                                "`slicerd ready`\n", encoding="utf-8")
            os.replace(tmp_side, side)
        os.replace(self.tmp, target)
        return target

    def discard(self) -> None:
        if not self._fh.closed:
            self._fh.close()
        self.tmp.unlink(missing_ok=True)
