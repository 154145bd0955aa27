"""A job's commands held compactly: one bytes buffer and numpy offsets.

A bunny-sized job has about 900,000 commands. Held as a list of strings (or
of bytes, checksums and flags per line) that is millions of small Python
objects, whose freed memory the allocator keeps, fragmented, job after job;
here a job is a handful of large buffers (the commands, their offsets, their
checksums and two flags per line) that are given back whole when the job ends.

``JobLines.load(job)``  a G-code path or an iterable of lines: comments and
    blank lines dropped, each command checked (ASCII, no ``*``, at most
    ``MAX_LINE_BYTES - 16`` characters so that ``N<n> ...*<cs>`` fits Marlin's
    ``MAX_CMD_SIZE``); :class:`gcode.errors.InputError` naming the file and
    the line otherwise. The file is cleaned with whole-buffer operations (no
    per-line Python objects).
``JobLines.from_commands(commands)``  the same from commands already cleaned.
``len(job)``, ``job.data(i) -> bytes``, ``job.command(i) -> str``,
``job.commands() -> list[str]``, ``job.xor[i]`` (XOR of command ``i``'s bytes),
``job.blocking[i]`` / ``job.m105[i]`` (1 when its code is a blocking command
or M105).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterable

import numpy as np

from gcode.errors import InputError

MAX_LINE_BYTES = 96          # Marlin MAX_CMD_SIZE: longer lines are cut by the firmware
LONGEST_COMMAND = MAX_LINE_BYTES - 16

_COMMENT = re.compile(rb";[^\n]*")
_EDGE_BLANKS = re.compile(rb"[ \t\v\f]+$|^[ \t\v\f]+", re.MULTILINE)
_BLANK_LINES = re.compile(rb"\n{2,}")
_TOO_LONG = re.compile(rb"^[^\n]{%d,}$" % (LONGEST_COMMAND + 1), re.MULTILINE)
_NOT_ASCII = re.compile(rb"[\x80-\xff]")


def _codes_pattern(codes: Iterable[str]) -> re.Pattern:
    """Lines whose first word (up to a space) is one of ``codes``, any case."""
    alternatives = b"|".join(re.escape(code.encode("ascii")) for code in sorted(codes))
    return re.compile(rb"^(?:%s)(?= |$)" % alternatives, re.MULTILINE | re.IGNORECASE)


class JobLines:
    """The commands of a job: ``body`` (commands joined by newlines), their
    ``starts``/``ends`` in it (int32 below 2 GB), ``xor`` (uint8 per command, as bytes),
    ``blocking`` and ``m105`` (one byte per command)."""

    __slots__ = ("body", "starts", "ends", "xor", "blocking", "m105", "name", "__weakref__")

    def __init__(self, body: bytes, blocking_codes: Iterable[str], name: str = "job") -> None:
        self.name = name
        self.body = body
        if not body:
            empty = np.zeros(0, dtype=np.int64)
            self.starts = self.ends = empty
            self.xor = self.blocking = self.m105 = b""
            return
        raw = np.frombuffer(body, dtype=np.uint8)
        newlines = np.flatnonzero(raw == 10)
        width = np.int32 if len(body) < 2**31 else np.int64
        self.starts = np.concatenate(([0], newlines + 1)).astype(width)
        self.ends = np.concatenate((newlines, [len(body)])).astype(width)
        # XOR of each command without its newline: the newline's 10 is XORed into
        # every command but the last by reduceat, and taken out again.
        xor = np.bitwise_xor.reduceat(raw, self.starts)
        xor[:-1] ^= 10
        self.xor = xor.tobytes()
        self.blocking = self._flags(_codes_pattern(blocking_codes))
        self.m105 = self._flags(_codes_pattern(["M105"]))

    def _flags(self, pattern: re.Pattern) -> bytes:
        flags = np.zeros(len(self.starts), dtype=np.uint8)
        found = [m.start() for m in pattern.finditer(self.body)]
        if found:
            flags[np.searchsorted(self.starts, found, side="right") - 1] = 1
        return flags.tobytes()

    def __len__(self) -> int:
        return len(self.starts)

    def data(self, index: int) -> bytes:
        return self.body[self.starts[index]:self.ends[index]]

    def command(self, index: int) -> str:
        return self.data(index).decode("ascii")

    def commands(self) -> list[str]:
        return self.body.decode("ascii").split("\n") if self.body else []

    # ------------------------------------------------------------ loading
    @classmethod
    def from_commands(cls, commands: Iterable[str], blocking_codes: Iterable[str],
                      name: str = "job") -> "JobLines":
        return cls("\n".join(commands).encode("ascii"), blocking_codes, name)

    @classmethod
    def load(cls, job: str | os.PathLike | Iterable[str],
             blocking_codes: Iterable[str]) -> "JobLines":
        if isinstance(job, (str, os.PathLike)):
            path = Path(job)
            try:
                data = path.read_bytes()
            except FileNotFoundError:
                raise InputError(f"{path}: no such G-code file") from None
            except OSError as exc:
                raise InputError(f"{path}: cannot read: {exc.strerror}") from None
            name = str(path)
        else:
            name = "job"
            data = "\n".join(job).encode("utf-8", "surrogateescape")
        return cls(clean(data, name), blocking_codes, name)


def clean(data: bytes, name: str) -> bytes:
    """The commands of G-code text ``data``, one a line: comments, blanks at the
    ends of a line and blank lines dropped; :class:`InputError` (naming ``name``
    and the line) for a command that cannot be sent. Comments may hold any
    bytes (slicers write UTF-8 ``°C`` in them); commands must be ASCII."""
    data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    # Line k of the text stays line k until the blank lines go: errors can say where.
    data = _EDGE_BLANKS.sub(b"", _COMMENT.sub(b"", data))
    problems = [(m.start(), "star") for m in [re.search(rb"\*", data)] if m]
    problems += [(m.start(), "long") for m in [_TOO_LONG.search(data)] if m]
    problems += [(m.start(), "ascii") for m in [_NOT_ASCII.search(data)] if m]
    if problems:
        at, what = min(problems)
        line = data.count(b"\n", 0, at) + 1
        start = data.rfind(b"\n", 0, at) + 1
        end = data.find(b"\n", at)
        command = data[start:end if end >= 0 else len(data)]
        if what == "star" or b"*" in command:
            raise InputError(f"{name}: line {line}: '*' is reserved for the checksum")
        if what == "long" or len(command) > LONGEST_COMMAND:
            raise InputError(f"{name}: line {line}: command of {len(command)} characters; "
                             f"Marlin takes lines of at most {MAX_LINE_BYTES} bytes")
        raise InputError(f"{name}: line {line}: not ASCII")
    return _BLANK_LINES.sub(b"\n", data).strip(b"\n")
