"""The local control socket: JSON lines over a Unix socket only the user can use.

The daemon listens on ``daemon.socket_path`` (default ``WORK_DIR/control.sock``):
the socket file is created mode 0600 inside a 0700 folder, and every
connection's peer credentials (``SO_PEERCRED``) must be the daemon's own user
or root. It has no network side (the HTTP face, :mod:`daemon.http`, is the
network one, and calls the same handler).

Protocol: the client sends one JSON object on one line, the daemon answers
with one JSON object on one line and closes::

    -> {"cmd": "status"}
    <- {"ok": true, "status": {...}}
    -> {"cmd": "cancel", "job": 12}
    <- {"ok": false, "error": "job 12 is done; nothing to cancel"}

Commands: ``status``, ``pause``, ``resume``, ``cancel`` (``job`` optional),
``ready`` (``printer`` optional: its bed is clear; ``job`` optional: the held
job to release), ``queue`` (the queue with positions and ETA), ``move``
(``job``, ``position``), ``retry`` (``job``), and a client's manual ``gcode``
(``lines``, ``printer`` optional), ``connect`` and ``disconnect`` (``printer``
optional).

A line is read once into a typed :class:`daemon.api.Request`
(:func:`daemon.api.parse_request`, pure): a line that is not JSON (or nests
too deep), an unknown command or field, a job id that is not a whole number
from 1 to ``MAX_JOB_ID`` (``true`` is not job 1) gets ``{"ok": false, "error":
"bad request: ..."}`` of one line, never a closed connection. The request
then takes the one path the HTTP face's requests take too
(:meth:`daemon.commands.Commands.reply`).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import struct
import threading
from pathlib import Path
from typing import Any, Callable

from daemon.api import Request, RequestError, parse_request, read_json

log = logging.getLogger("slicerd.control")

MAX_REQUEST_BYTES = 64 * 1024


class ControlError(RuntimeError):
    """No daemon answers, or it refused the request: one line for the user."""


class ControlRefused(ControlError):
    """The socket is another user's: its folder or file does not let us in, or
    the daemon closed the connection on our uid. Nothing to fall back on."""


def _peer_uid(conn: socket.socket) -> int | None:
    try:
        creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    except OSError:
        return None
    _pid, uid, _gid = struct.unpack("3i", creds)
    return uid


class ControlServer:
    """Serves requests with ``handler(request) -> reply`` (a
    :class:`daemon.api.Request`, the reply as a dict)."""

    def __init__(self, path: str | Path, handler: Callable[[Request], dict]):
        self.path = Path(path)
        self.handler = handler
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()

    def check_free(self) -> None:
        """OSError if the path is too long or another daemon answers on it."""
        if len(os.fsencode(str(self.path))) > 107:
            raise OSError(f"control socket path {self.path} is longer than 107 bytes; "
                          f"set daemon.socket_path to a shorter one")
        if (self.path.exists() or self.path.is_symlink()) and _answers(self.path):
            raise OSError(f"another slicerd is running: its control socket {self.path} answers")

    def start(self) -> None:
        self.check_free()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()      # left by a daemon that was killed
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old = os.umask(0o177)
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        sock.listen(16)
        sock.settimeout(0.5)
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        me = os.getuid()
        while not self._closing.is_set():
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            uid = _peer_uid(conn)
            if uid is not None and uid not in (me, 0):
                log.warning("control: refused a connection from uid %d", uid)
                conn.close()
                continue
            threading.Thread(target=self._answer, args=(conn,), daemon=True,
                             name="control-conn").start()

    def _answer(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(5)
            try:
                data = b""
                while not data.endswith(b"\n") and len(data) < MAX_REQUEST_BYTES:
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    data += chunk
                try:
                    request = parse_request(read_json(data))
                except RequestError as exc:
                    reply = {"ok": False, "error": f"bad request: {exc}"}
                else:
                    try:
                        reply = self.handler(request)
                    except Exception as exc:  # a bug in a handler must not kill the server
                        log.exception("control: %s failed", request.cmd)
                        reply = {"ok": False, "error": f"internal error: {exc}"}
                conn.sendall(json.dumps(reply).encode() + b"\n")
            except OSError:
                pass

    def close(self) -> None:
        self._closing.set()
        if self._sock is None:
            return              # never bound: the path may be another daemon's
        self._sock.close()
        if self._thread is not None:
            self._thread.join(2)
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def _answers(path: Path) -> bool:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(1)
    try:
        sock.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        sock.close()


def request(path: str | Path, message: dict[str, Any], timeout_s: float = 10.0) -> dict:
    """Send one request to the daemon; its reply (``ControlError`` if none)."""
    path = Path(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError):
            raise ControlError(f"no slicerd is running (nothing answers on {path})") from None
        except PermissionError:
            raise ControlRefused(f"not allowed to use {path} (it belongs to another user; "
                                 f"run slicerd as that user)") from None
        except OSError as exc:      # not a socket, path too long, ...
            raise ControlError(f"cannot connect to {path}: {exc.strerror or exc}") from None
        sock.sendall(json.dumps(message).encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    except socket.timeout:
        raise ControlError(f"slicerd did not answer on {path} within {timeout_s:g} s") from None
    except (ConnectionResetError, BrokenPipeError):
        # the daemon closes a connection from another uid without a word
        raise ControlRefused(f"slicerd on {path} closed the connection: it answers only its "
                             f"own user (uid {_owner(path)}) and root") from None
    except OSError as exc:
        raise ControlError(f"lost the connection to slicerd on {path}: "
                           f"{exc.strerror or exc}") from None
    finally:
        sock.close()
    if not data:
        raise ControlRefused(f"slicerd on {path} closed the connection without an answer (it "
                             f"answers only its own user, uid {_owner(path)}, and root)")
    try:
        return json.loads(data.decode("utf-8"))
    except ValueError:
        raise ControlError(f"slicerd sent an unreadable reply on {path}") from None


def _owner(path: Path) -> str:
    try:
        return str(path.stat().st_uid)
    except OSError:
        return "?"
