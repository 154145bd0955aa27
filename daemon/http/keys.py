"""The API key: made on first start, kept in ``WORK/api-key`` (mode 0600)."""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path

KEY_FILE = "api-key"
_KEY = re.compile(r"^[A-Za-z0-9_-]{16,128}$")


class ApiKeyError(RuntimeError):
    """The key file cannot be read or written (one line)."""


def key_path(work: Path) -> Path:
    return Path(work) / KEY_FILE


def load_or_create(work: Path) -> tuple[str, bool]:
    """The API key and whether it was made now. The file is read only when it
    is the user's own and nobody else may read it; a new key is written to a
    temporary name (mode 0600) and renamed, so a reader never sees half a key."""
    work = Path(work)
    path = key_path(work)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        fd = None
    except OSError as exc:
        raise ApiKeyError(f"{path}: cannot read the API key: {exc.strerror or exc}") from None
    if fd is not None:
        with os.fdopen(fd, encoding="ascii", errors="replace") as fh:
            if os.fstat(fh.fileno()).st_mode & 0o077:
                os.fchmod(fh.fileno(), 0o600)       # keep it the user's alone
            key = fh.read(256).strip()
        if not _KEY.match(key):
            raise ApiKeyError(f"{path}: not an API key (16-128 letters, digits, '_' or '-'); "
                            f"delete the file and a new key is made on the next start")
        return key, False
    work.mkdir(parents=True, exist_ok=True, mode=0o700)
    key = secrets.token_hex(16).upper()         # 32 hex digits, like OctoPrint's
    tmp = work / f".{KEY_FILE}.{os.getpid()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(key + "\n")
    os.replace(tmp, path)
    return key, True
