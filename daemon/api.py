"""The request API both faces speak: typed requests, answers and errors.

The control socket (:mod:`daemon.control`) and the HTTP face
(:mod:`daemon.http`) read a request into a :class:`Request` and hand it to
the one handler, :meth:`daemon.commands.Commands.handle`, which answers with
an :class:`Answer` or raises an :class:`ApiError` of one line that carries
its :class:`ErrorKind`. Each face says that in its own words: the control
socket as ``{"ok": true, ...}`` / ``{"ok": false, "error": "..."}``
(:meth:`Answer.as_dict`, :meth:`ApiError.as_dict`), the HTTP face as a status
code chosen by the kind (``daemon.http.server.STATUS``), never by the wording.

A request is read once (:func:`parse_request`, pure): a value that is not
JSON (or nests too deep), an unknown command or field, a job id that is not a
whole number from 1 to ``MAX_JOB_ID`` (``true`` is not job 1) is a
:class:`RequestError` (kind ``bad input``) of one line.

Imports nothing of the daemon but the config's quoting: every part may raise
these errors, and both faces read these records.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from daemon.config import _q

COMMANDS = ("status", "pause", "resume", "cancel", "ready", "queue", "move", "retry",
            "gcode", "connect", "disconnect")
# the fields each command takes, and those it needs
FIELDS = {"status": (), "queue": (), "pause": ("job",), "resume": ("job",),
          "cancel": ("job",), "ready": ("printer", "job"), "move": ("job", "position"),
          "retry": ("job",), "gcode": ("printer", "lines"), "connect": ("printer",),
          "disconnect": ("printer",)}
REQUIRED = {"move": ("job", "position"), "retry": ("job",), "gcode": ("lines",)}
MAX_GCODE_LINES = 64            # a ``gcode`` request's lines (a client's manual commands)
MAX_JOB_ID = 2 ** 63 - 1        # SQLite's INTEGER: job ids are rowids


class ErrorKind(StrEnum):
    """What kind of refusal an :class:`ApiError` is (the HTTP face's status
    code follows from it)."""

    BAD_INPUT = "bad input"     # the request cannot be read, or does not say enough
    NOT_FOUND = "not found"     # no such job, printer or file
    CONFLICT = "conflict"       # the job's or printer's state does not allow it now
    REFUSED = "refused"         # the daemon does not do it: a file it does not take, a job
                                # it cannot retry


class ApiError(Exception):
    """A request the daemon does not carry out: its kind and one line."""

    def __init__(self, kind: ErrorKind, message: str):
        super().__init__(message)
        self.kind = ErrorKind(kind)

    def as_dict(self) -> dict[str, Any]:
        """The control socket's reply."""
        return {"ok": False, "error": str(self)}


class RequestError(ApiError, ValueError):
    """A request that cannot be read: one line (kind ``bad input``)."""

    def __init__(self, message: str):
        super().__init__(ErrorKind.BAD_INPUT, message)


@dataclass(frozen=True)
class Request:
    """One request, its fields checked and typed."""

    cmd: str
    job: int | None = None          # a job id, 1 .. MAX_JOB_ID
    printer: str | None = None      # a printer's name (``ready``)
    position: int | None = None     # ``move``: 1 = next
    lines: tuple[str, ...] | None = None    # ``gcode``: G-code lines for an idle printer


@dataclass(frozen=True)
class Answer:
    """What a request did or read: a line for the user (and the job a retry
    made), the status, or the queue."""

    message: str | None = None
    job: int | None = None          # ``retry``: the new job's id
    status: dict[str, Any] | None = None
    queue: list[dict[str, Any]] | None = None

    def as_dict(self) -> dict[str, Any]:
        """The control socket's reply: ``ok`` and the fields that are set."""
        reply: dict[str, Any] = {"ok": True}
        for name in ("status", "queue", "message", "job"):
            value = getattr(self, name)
            if value is not None:
                reply[name] = value
        return reply


def read_json(data: bytes | str, what: str = "the request") -> Any:
    """JSON text -> its value; :class:`RequestError` for text that is not
    JSON, not UTF-8, or nests deeper than the parser can go."""
    try:
        return json.loads(data)
    except RecursionError:
        raise RequestError(f"{what} is not JSON this daemon reads: nested too deeply") from None
    except ValueError:          # JSONDecodeError, UnicodeDecodeError
        raise RequestError(f"{what} is not JSON") from None


def job_id(value: Any) -> int:
    """A job id: an integer (not a bool) from 1 to ``MAX_JOB_ID``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_JOB_ID:
        raise RequestError(f"job {_q(value)}: expected a job id, a whole number from 1 to "
                           f"{MAX_JOB_ID}")
    return value


def queue_position(value: Any) -> int:
    """A queue position: an integer (not a bool), 1 or more (1 = next; past
    the end means last)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise RequestError(f"position {_q(value)}: expected a whole number, 1 or more "
                           f"(1 = next)")
    return value


def parse_request(value: Any) -> Request:
    """A decoded JSON request -> :class:`Request`; :class:`RequestError`
    naming the field and what is allowed. ``null`` is as if the field were
    not given."""
    if not isinstance(value, dict):
        raise RequestError(f"expected a JSON object with cmd one of {', '.join(COMMANDS)}")
    cmd = value.get("cmd")
    if not isinstance(cmd, str) or cmd not in COMMANDS:
        raise RequestError(f"cmd {_q(cmd)}: expected one of {', '.join(COMMANDS)}")
    given = {k: v for k, v in value.items() if k != "cmd" and v is not None}
    unknown = [k for k in given if k not in FIELDS[cmd]]
    if unknown:
        raise RequestError(f"{cmd}: unknown field {_q(unknown[0])}; {cmd} takes "
                           + (", ".join(FIELDS[cmd]) or "no fields"))
    for name in REQUIRED.get(cmd, ()):
        if name not in given:
            raise RequestError(f"{cmd}: name the {name}" if name in ("position", "lines") else
                               f"name the job to {cmd}")
    printer = given.get("printer")
    if printer is not None and not isinstance(printer, str):
        raise RequestError(f"printer {_q(printer)}: expected a printer's name")
    return Request(cmd, job=job_id(given["job"]) if "job" in given else None, printer=printer,
                   position=queue_position(given["position"]) if "position" in given else None,
                   lines=gcode_lines(given["lines"]) if "lines" in given else None)


def gcode_lines(value: Any) -> tuple[str, ...]:
    """G-code lines for an idle printer: a string (one or more lines) or a
    list of strings; blank lines dropped; 1 to MAX_GCODE_LINES of them."""
    if isinstance(value, str):
        value = value.splitlines()
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise RequestError(f"lines {_q(value)}: expected G-code lines (a string or a list of "
                           f"strings)")
    lines = tuple(v.strip() for v in value if v.strip())
    if not 1 <= len(lines) <= MAX_GCODE_LINES:
        raise RequestError(f"lines: expected 1 to {MAX_GCODE_LINES} G-code lines, got "
                           f"{len(lines)}")
    return lines
