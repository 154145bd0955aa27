"""The keys of the HTTP API: the daemon's own (admin) key, made on first start
and kept in ``WORK/api-key`` (mode 0600), and one key per application that
asked through OctoPrint's appkeys flow and a person allowed, kept hashed in
``WORK/app-keys.json`` (mode 0600); and the instance's UUID."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import time
import uuid
from dataclasses import asdict, dataclass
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


# -- application keys (OctoPrint's appkeys plugin) ------------------------------------

APP_KEYS_FILE = "app-keys.json"
UUID_FILE = "instance-uuid"


@dataclass(frozen=True)
class AppKey:
    """One application's key, as kept: only its SHA-256 (the key itself is
    shown once, to the application that asked for it)."""

    id: str                 # short, for --revoke: the hash's first 12 hex digits
    app: str
    user: str
    created_at: float
    sha256: str


def _digest(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8", "replace")).hexdigest()


def app_keys_path(work: Path) -> Path:
    return Path(work) / APP_KEYS_FILE


def load_app_keys(work: Path) -> list[AppKey]:
    """The application keys kept in ``WORK/app-keys.json`` (none when it is
    not there); :class:`ApiKeyError` naming the file when it cannot be read."""
    path = app_keys_path(work)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise ApiKeyError(f"{path}: cannot read the application keys: "
                          f"{exc.strerror or exc}") from None
    with os.fdopen(fd, encoding="utf-8", errors="replace") as fh:
        text = fh.read()
    try:
        rows = json.loads(text)["keys"]
        return [AppKey(id=str(r["id"]), app=str(r["app"]), user=str(r.get("user", "")),
                       created_at=float(r["created_at"]), sha256=str(r["sha256"]))
                for r in rows]
    except (ValueError, KeyError, TypeError):
        raise ApiKeyError(f"{path}: not slicerd's application keys (JSON with a 'keys' list); "
                          f"delete it to revoke every application's key") from None


def _write_text(path: Path, text: str) -> None:
    """Whole or not there (a temporary name, then renamed), mode 0600."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _save_app_keys(work: Path, keys: list[AppKey]) -> None:
    _write_text(app_keys_path(work),
                json.dumps({"keys": [asdict(k) for k in keys]}, indent=1) + "\n")


def add_app_key(work: Path, app: str, user: str = "") -> tuple[str, AppKey]:
    """A new key for ``app``: the key (to hand to the application once) and
    its record (kept hashed, mode 0600). An application that asks again gets a
    new key and its old one is revoked (one key per application and user)."""
    key = secrets.token_hex(16).upper()
    digest = _digest(key)
    record = AppKey(id=digest[:12], app=app, user=user, created_at=time.time(), sha256=digest)
    kept = [k for k in load_app_keys(work) if (k.app, k.user) != (app, user)]
    _save_app_keys(work, [*kept, record])
    return key, record


def revoke_app_key(work: Path, which: str) -> list[AppKey]:
    """Revoke the keys whose id or application name is ``which``; those revoked."""
    keys = load_app_keys(work)
    gone = [k for k in keys if which in (k.id, k.app)]
    if gone:
        _save_app_keys(work, [k for k in keys if k not in gone])
    return gone


def find_app_key(keys: list[AppKey], given: str) -> AppKey | None:
    """The application key ``given`` is, compared by its hash in constant time."""
    digest = _digest(given)
    return next((k for k in keys if hmac.compare_digest(k.sha256, digest)), None)


def instance_uuid(work: Path) -> str:
    """This daemon's UUID (the discovery plugin's ``upnpUuid``): made once and
    kept in ``WORK/instance-uuid``, so a client that knows the printer by it
    finds it again after a restart."""
    path = Path(work) / UUID_FILE
    try:
        return str(uuid.UUID(path.read_text(encoding="ascii").strip()))
    except FileNotFoundError:
        pass
    except (ValueError, OSError) as exc:
        raise ApiKeyError(f"{path}: not a UUID ({exc}); delete it and a new one is made") \
            from None
    made = str(uuid.uuid4())
    _write_text(path, made + "\n")
    return made
