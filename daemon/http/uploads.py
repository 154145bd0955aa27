"""An uploaded file, claimed as the watcher claims a dropped one.

:func:`safe_name` turns the name a client sends into one file name (no
folders, no ``..``, no hidden or control characters); :func:`inbox_folder`
maps OctoPrint's ``path`` field onto the inbox's printer and profile folders.
:class:`Upload` streams the body into a hidden folder of its own in the inbox
(which the watcher never takes) and, when it is whole, renames that folder
into the claim folders (``WORK/claimed/<printer or _shared>/<unique>``, the
model and, with ``hold``, a sidecar ``NAME.yaml`` saying ``hold: true``), so
the job is recorded at once (:meth:`daemon.commands.Commands.take`) and the
reply can say what became of it. Nothing of an upload is ever in the inbox
where the watcher looks: a file waiting there, or a sidecar of the same
name, is not touched.
"""

from __future__ import annotations

import os
import secrets
import shutil
import time
import unicodedata
from pathlib import Path

from daemon.watcher import SHARED, Claimed

MAX_NAME_BYTES = 200
HOLD_SIDECAR = "hold: true      # uploaded with print=false: waits for `slicerd ready`\n"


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


def too_large(max_bytes: int) -> UploadError:
    """The refusal of an upload above ``max_bytes`` (413)."""
    return UploadError(413, f"upload larger than {max_bytes / 1048576:g} MB "
                            f"(daemon.http_max_upload_mb)")


class Upload:
    """One file on its way in: ``write`` its chunks, then ``claim`` (or
    ``discard``)."""

    def __init__(self, inbox: Path, max_bytes: int):
        self.max_bytes = max_bytes
        self.size_bytes = 0
        # a hidden folder in the inbox (the watcher takes no dotfile): on the claim
        # folders' file system, so the claim is one rename
        self.folder = Path(inbox) / f".slicerd-upload-{secrets.token_hex(8)}.part"
        self.folder.mkdir(parents=True)
        self.tmp = self.folder / "upload.part"
        fd = os.open(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        self._fh = os.fdopen(fd, "wb")

    def write(self, chunk: bytes) -> None:
        self.size_bytes += len(chunk)
        if self.size_bytes > self.max_bytes:
            self.discard()
            raise too_large(self.max_bytes)
        self._fh.write(chunk)

    def claim(self, claim_dir: Path, folder: tuple[str, ...], name: str, hold: bool) -> Claimed:
        """The whole upload as a claim: ``NAME`` (and its ``hold`` sidecar) in
        ``CLAIM_DIR/<printer or _shared>/<unique>-upload[+PROFILE]/``, put
        there by one rename of its folder, so a claim folder never holds half
        an upload."""
        self._fh.close()
        if self.size_bytes == 0:
            self.discard()
            raise UploadError(400, f"{name}: empty file (0 bytes)")
        printer = folder[0] if folder else None
        profile = folder[1] if len(folder) > 1 else None
        os.replace(self.tmp, self.folder / name)
        sidecar = None
        if hold:
            sidecar = self.folder / f"{os.path.splitext(name)[0]}.yaml"
            sidecar.write_text(HOLD_SIDECAR, encoding="utf-8")
        parent = Path(claim_dir) / (printer or SHARED)
        parent.mkdir(parents=True, exist_ok=True)
        holder = parent / (f"{time.time_ns():x}-{os.getpid()}-upload{secrets.token_hex(4)}"
                           + (f"+{profile}" if profile else ""))
        os.rename(self.folder, holder)
        return Claimed(source_name=name, printer=printer, work_path=holder / name,
                       is_symlink=False, link_target=None, size_bytes=self.size_bytes,
                       profile=profile, sidecar=holder / sidecar.name if sidecar else None,
                       origin="upload")

    def discard(self) -> None:
        if not self._fh.closed:
            self._fh.close()
        shutil.rmtree(self.folder, ignore_errors=True)
