"""The Marlin serial protocol as pure functions (no I/O, no state).

Both ends of the wire use these: the streaming host (:mod:`daemon.link.host`)
formats numbered lines and classifies the printer's replies; the virtual
printer (:mod:`daemon.link.virtual_printer`) parses numbered lines and formats
Marlin's replies. Every parser is tested against a table of real firmware
lines (``tests/link/test_serial_protocol.py``).

Host side
---------
``checksum(text) -> int``
    XOR of the bytes, as Marlin computes it over everything before ``*``.
``format_line(number, command) -> str``
    ``'N12 G1 X5*87'`` (no newline).
``clean_command(raw) -> str``
    A G-code file line without its ``;`` comment and surrounding blanks
    (``''`` when nothing is left to send).
``parse_reply(line) -> Reply``
    One printer line classified: ``ok`` (with ADVANCED_OK ``N``/``P``/``B``
    and temperatures when present), ``resend``, ``error`` (``fatal`` when it
    is a known halt), ``start``, ``busy``, ``temperature``
    (autoreport and M109/M190 wait reports), ``capability`` (M115 ``Cap:``),
    ``firmware`` (M115 first line), ``echo``, ``skip`` (Repetier's ``skip n``)
    and ``other``. Repetier's ``ok 123`` carries the line number like
    ADVANCED_OK's ``ok N123``.
``xor_each(pieces) -> list[int]``
    The XOR of each byte string, vectorised (a job's checksums at once).
``parse_temperatures(line) -> dict[str, Temperature]``
    ``{'T': Temperature(210.0, 215.0), 'B': ...}`` from ``T:210 /215 B:60 /60``.

Printer side
------------
``parse_numbered_line(text) -> NumberedLine``
    Line number (signed, read like C's ``strtol``: :func:`strtol`), command
    and whether the checksum is present and right.
``command_words(command) -> (code, words)``
    ``'G1 X5 Y-2.5 F3000'`` -> ``('G1', {'X': 5.0, 'Y': -2.5, 'F': 3000.0})``.

Either side
-----------
``heater_targets(command) -> [(heater, temp_c)]``
    ``'M109 S999'`` -> ``[('nozzle', 999.0)]``: the temperatures a command sets.
``temperature_problem(command, printer) -> str | None``
    Whether one of them is above the printer profile's maximum, in words.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

import numpy as np

from gcode.settings import PrinterSettings

# Reply kinds.
OK = "ok"
RESEND = "resend"
ERROR = "error"
START = "start"
BUSY = "busy"
TEMPERATURE = "temperature"
CAPABILITY = "capability"
FIRMWARE = "firmware"
ECHO = "echo"
SKIP = "skip"
OTHER = "other"

# Marlin's own words (Marlin/src/core/language.h), used by the virtual printer.
ERR_LINE_NUMBER = "Line Number is not Last Line Number+1, Last Line: "
ERR_CHECKSUM = "checksum mismatch, Last Line: "
ERR_NO_CHECKSUM = "No Checksum with line number, Last Line: "
ERR_KILLED = "Printer halted. kill() called!"
ERR_THERMAL_RUNAWAY = "Thermal Runaway, system stopped! Heater_ID: "


@dataclass(frozen=True)
class Halt:
    """How a firmware says it has stopped (a known halt): its heaters are off
    and it takes no more job lines, so the host neither streams on nor sends a
    safe stop. ``pattern`` is searched, case-insensitively, in the message (the
    text after ``Error:``, ``!!`` or ``fatal:``, or a whole Smoothie line);
    ``example`` is a real line of that firmware, and the tests check each
    example is found by its own entry."""

    firmware: str
    pattern: str
    example: str


# Every known halt, in one place. An ``Error:`` that is none of these is not
# fatal: followed by a resend request it is a line error (whatever its words,
# e.g. Repetier's ``expected line 14 got 15``); otherwise it is logged and
# counted, and only a printer that then stops answering ends the job.
HALTS: tuple[Halt, ...] = (
    Halt("marlin, prusa", r"printer halted|kill\(\) called", "Error:Printer halted. kill() called!"),
    Halt("marlin, prusa", r"printer stopped due to errors",
         "Error:Printer stopped due to errors. Fix the error and use M999 to restart. "
         "(Temperature is reset. Set it after restarting)"),
    Halt("marlin, prusa", r"thermal runaway",
         "Error:Thermal Runaway, system stopped! Heater_ID: 0"),
    Halt("marlin, prusa, smoothie", r"mintemp|maxtemp",
         "Error:MINTEMP triggered, system stopped! Heater_ID: bed"),
    Halt("marlin", r"heating failed|system stopped",
         "Error:Heating failed, system stopped! Heater_ID: 0"),
    Halt("reprapfirmware, prusa", r"emergency stop", "Error: Emergency stop, attempting to reboot"),
    Halt("reprapfirmware", r"heater \d+ fault",
         "Error: Heater 1 fault: temperature rising much more slowly than the expected 3.0°C/sec"),
    Halt("smoothie", r"^halted|halt asserted|kill button pressed|^alarm:",
         "HALTED, M999 or $X to exit HALT state"),
    Halt("smoothie", r"^$", "!!"),                       # every line once halted
    Halt("klipper", r"shutdown due to|printer is shutdown|printer is not ready",
         "!! Shutdown due to M112 command"),
    Halt("repetier", r"", "fatal:Heater/sensor failure"),  # "fatal:" is a halt whatever follows
)
_FATAL_PREFIX = next(halt for halt in HALTS if halt.example.startswith("fatal:"))
_HALT_RES = tuple((re.compile(halt.pattern, re.IGNORECASE), halt) for halt in HALTS
                  if halt is not _FATAL_PREFIX)
_ERROR_PREFIXES = ("error:", "!!", "fatal:")
_SMOOTHIE_HALT_STARTS = ("halted", "halt asserted", "alarm:")


def error_message(line: str) -> str | None:
    """The message of an error line (``Error:``, ``!!``, ``fatal:``, Smoothie's
    unprefixed HALT lines), or None when ``line`` is no error."""
    text = line.strip()
    low = text.lower()
    for prefix in _ERROR_PREFIXES:
        if low.startswith(prefix):
            return text[len(prefix):].strip()
    if low.startswith(_SMOOTHIE_HALT_STARTS):
        return text
    return None


def known_halt(line: str) -> Halt | None:
    """The :class:`Halt` an error line is (None: not an error, or not a halt)."""
    message = error_message(line)
    if message is None:
        return None
    if line.strip().lower().startswith("fatal:"):
        return _FATAL_PREFIX
    for regex, halt in _HALT_RES:
        if regex.search(message):
            return halt
    return None


_EMPTY: Mapping = MappingProxyType({})


@dataclass(frozen=True)
class Temperature:
    actual_c: float
    target_c: float | None = None


@dataclass(frozen=True)
class Reply:
    """One line from the printer, classified."""

    kind: str
    text: str
    line_number: int | None = None      # ok N<n> (ADVANCED_OK) or Resend: <n>
    planner_free: int | None = None     # ok ... P<n>
    buffer_free: int | None = None      # ok ... B<n>
    message: str = ""                   # error text, busy reason, capability name
    fatal: bool = False                 # a known halt (:data:`HALTS`): the job is over
    enabled: bool | None = None         # capability value
    temperatures: Mapping[str, Temperature] = field(default_factory=lambda: _EMPTY)
    info: Mapping[str, str] = field(default_factory=lambda: _EMPTY)   # firmware: M115 fields


@dataclass(frozen=True)
class NumberedLine:
    """A received command line as the firmware sees it."""

    number: int | None          # None when the line carries no N word
    command: str                # without N word and checksum
    has_checksum: bool
    checksum_ok: bool           # True when there is no checksum to check


LONG_MAX = 2 ** 31 - 1      # a firmware's ``long`` (32 bits on its boards)


def to_long(digits: str, sign: int = 1) -> int:
    """A run of decimal digits as C's ``strtol`` reads it: clamped to
    ``[-LONG_MAX - 1, LONG_MAX]`` (Python's ``int()`` refuses texts of more than
    4300 digits, and a noisy line can hold any number of them)."""
    significant = digits.lstrip("0")
    value = int(significant) if 0 < len(significant) <= 12 else (0 if not significant
                                                                  else LONG_MAX + 1)
    value *= sign
    return min(max(value, -LONG_MAX - 1), LONG_MAX)


def checksum(text: str | bytes) -> int:
    """XOR of all bytes of ``text`` (Marlin's line checksum)."""
    data = text.encode("ascii", "replace") if isinstance(text, str) else text
    value = 0
    for byte in data:
        value ^= byte
    return value


def xor_of(data: bytes) -> int:
    """XOR of the bytes of ``data`` (a short piece: a line number's ``N<n> ``)."""
    value = 0
    for byte in data:
        value ^= byte
    return value


def xor_each(pieces: list[bytes]) -> list[int]:
    """The XOR of each of many non-empty byte strings, in one vectorised pass (the
    checksum of every command of a job, computed once)."""
    if not pieces:
        return []
    joined = np.frombuffer(b"".join(pieces), dtype=np.uint8)
    starts = np.zeros(len(pieces), dtype=np.int64)
    np.cumsum([len(p) for p in pieces[:-1]], out=starts[1:])
    return np.bitwise_xor.reduceat(joined, starts).tolist()


def format_line(number: int, command: str) -> str:
    """``N<number> <command>*<checksum>`` without the newline."""
    body = f"N{number} {command}"
    return f"{body}*{checksum(body)}"


def clean_command(raw: str) -> str:
    """A G-code file line stripped of its ``;`` comment and blanks."""
    cut = raw.find(";")
    if cut >= 0:
        raw = raw[:cut]
    return raw.strip()


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)"
_TEMP_RE = re.compile(r"(?<![\w@])([TB]\d*|C|P|A|R|W(?=:\d))\s*:\s*(" + _NUM + r")(?:\s*/\s*(" + _NUM + r"))?")
_OK_WORD_RE = re.compile(r"(?<![\w@])([NPB])(\d+)(?![\d.:])")
_RESEND_RE = re.compile(r"^(?:resend|rs)\s*:?\s*N?\s*(\d+)", re.IGNORECASE)
_FIRMWARE_RE = re.compile(r"([A-Z_]+):(.*?)(?=\s+[A-Z_]+:|$)")


def parse_temperatures(line: str) -> dict[str, Temperature]:
    """Heater readings of a Marlin temperature report.

    ``'ok T:210.0 /215.0 B:60.0 /60.0 @:127 B@:0'`` gives ``T`` and ``B``;
    ``T0:``/``T1:`` per extruder, ``C:`` chamber; power words (``@:``,
    ``B@:``) and Marlin 1.x's wait countdown (``W:?``) are not heaters.
    """
    result: dict[str, Temperature] = {}
    for name, actual, target in _TEMP_RE.findall(line):
        if name.startswith("W"):
            continue
        result[name] = Temperature(float(actual), float(target) if target else None)
    return result


def firmware_fields(text: str) -> dict[str, str]:
    """The ``KEY:value`` fields of an M115 line (``FIRMWARE_NAME:Marlin 2.1.2 ...``;
    Smoothie's trailing commas and RRF's blank after the colon dropped)."""
    return {key: value.strip().rstrip(",").strip() for key, value in _FIRMWARE_RE.findall(text)}


def _parse_ok(line: str) -> Reply:
    rest = line[2:]
    if "FIRMWARE_NAME:" in rest:        # Klipper answers M115 in its ok
        return Reply(OK, line, info=MappingProxyType(firmware_fields(rest)))
    words: dict[str, int] = {}
    bare = rest.strip()
    if bare.isdigit():                  # Repetier: "ok 123", the line's number
        return Reply(OK, line, line_number=int(bare))
    for letter, value in _OK_WORD_RE.findall(rest):
        words.setdefault(letter, to_long(value))
    temps = parse_temperatures(rest) if ":" in rest else {}
    return Reply(OK, line, line_number=words.get("N"), planner_free=words.get("P"),
                 buffer_free=words.get("B"),
                 temperatures=MappingProxyType(temps) if temps else _EMPTY)


def parse_reply(line: str) -> Reply:
    """Classify one line received from the printer (without its newline)."""
    text = line.strip()
    low = text.lower()
    if low == "ok" or low.startswith("ok ") or low.startswith("ok:"):
        return _parse_ok(text)
    match = _RESEND_RE.match(text)
    if match:
        return Reply(RESEND, text, line_number=to_long(match.group(1)))
    message = error_message(text)
    if message is not None:
        return Reply(ERROR, text, message=message or text, fatal=known_halt(text) is not None)
    if low == "start":
        return Reply(START, text)
    if low.startswith("skip "):         # Repetier: a line number it already has
        number = text[5:].strip()
        return Reply(SKIP, text, line_number=int(number) if number.isdigit() else None)
    if low.startswith("echo:busy:") or low.startswith("busy:"):
        return Reply(BUSY, text, message=text.split("busy:", 1)[1].strip())
    if text.startswith("Cap:"):
        name, _, value = text[4:].partition(":")
        return Reply(CAPABILITY, text, message=name.strip(), enabled=value.strip() == "1")
    if text.startswith("FIRMWARE_NAME:"):
        return Reply(FIRMWARE, text, info=MappingProxyType(firmware_fields(text)))
    if low.startswith("echo:"):
        return Reply(ECHO, text, message=text[5:].strip())
    if text.startswith(("T:", "T0:", "B:")):
        temps = parse_temperatures(text)
        if temps:
            return Reply(TEMPERATURE, text, temperatures=MappingProxyType(temps))
    return Reply(OTHER, text)


def strtol(text: str, start: int = 0) -> tuple[int, int]:
    """C's ``strtol(text + start, &end, 10)``: blanks, an optional sign, digits.

    ``(value, end)``; ``(0, start)`` when no digits follow, as in C. Firmwares
    read the ``N`` word this way, so ``N-1`` is line -1 (Printrun's
    ``N-1 M110 N-1``)."""
    i, n = start, len(text)
    while i < n and text[i] in " \t":
        i += 1
    sign = 1
    if i < n and text[i] in "+-":
        sign = -1 if text[i] == "-" else 1
        i += 1
    digits = i
    while i < n and "0" <= text[i] <= "9":
        i += 1
    if i == digits:
        return 0, start
    return to_long(text[digits:i], sign), i


def parse_numbered_line(text: str) -> NumberedLine:
    """Split ``N<n> <command>*<checksum>`` the way Marlin's queue does.

    The checksum covers every byte before the last ``*``; a line without an
    ``N`` word is an ordinary unnumbered command. The number is read with
    :func:`strtol` (signed, as Marlin does), so ``N`` without digits is line 0.
    """
    text = text.strip()
    star = text.rfind("*")
    has_checksum = star >= 0
    checksum_ok = True
    body = text
    if has_checksum:
        body = text[:star]
        digits = text[star + 1:].strip()
        # ASCII digits only: str.isdigit() is true for '²', which int() refuses
        checksum_ok = digits.isascii() and digits.isdigit() and to_long(digits) == checksum(body)
    number = None
    command = body.strip()
    if command[:1] in ("N", "n"):
        number, end = strtol(command, 1)
        command = command[end:].strip()
    return NumberedLine(number, command, has_checksum, checksum_ok)


_WORD_RE = re.compile(r"([A-Za-z])\s*(" + _NUM + r")?")


def command_words(command: str) -> tuple[str, dict[str, float | None]]:
    """The command code and its letter words (value None when a word is bare)."""
    command = command.strip()
    if not command:
        return "", {}
    words = _WORD_RE.findall(command)
    if not words or not words[0][1]:
        return command.split()[0].upper(), {}
    letter, number = words[0]
    try:
        code = f"{letter.upper()}{int(float(number))}" if float(number).is_integer() \
            else f"{letter.upper()}{number}"
    except ValueError:  # pragma: no cover - the regex only matches numbers
        code = command.split()[0].upper()
    values: dict[str, float | None] = {}
    for letter, number in words[1:]:
        values[letter.upper()] = float(number) if number else None
    return code, values


# The commands that set a heater's target and the words that carry a
# temperature (Marlin's): M104/M109 the nozzle's S, R (wait either way) and B
# (autotemp's top); M140/M190 the bed's S and R; M303 (PID autotune) S, for the
# bed when E is -1 (E -2, the chamber, has no limit in a printer profile).
_HEATER_WORDS = {"M104": ("nozzle", "SRB"), "M109": ("nozzle", "SRB"),
                 "M140": ("bed", "SR"), "M190": ("bed", "SR"), "M303": ("nozzle", "S")}
_LINE_NUMBER_RE = re.compile(r"^[Nn]\s*[-+]?\d+\s*")


def heater_targets(command: str) -> list[tuple[str, float]]:
    """``[('nozzle', 999.0)]`` for ``'M109 S999'``: every temperature a
    command (a line's command, a line number in front and a checksum behind
    allowed) sets, each ``'nozzle'`` or ``'bed'``; empty for other commands.
    A word given twice counts twice (firmwares differ in which one wins)."""
    text = _LINE_NUMBER_RE.sub("", command.split("*", 1)[0].strip())
    code, values = command_words(text)
    if code not in _HEATER_WORDS:
        return []
    heater, letters = _HEATER_WORDS[code]
    if code == "M303" and (values.get("E") or 0) < 0:
        if values["E"] != -1:
            return []
        heater = "bed"
    return [(heater, float(number)) for letter, number in _WORD_RE.findall(text)[1:]
            if number and letter.upper() in letters]


def temperature_problem(command: str, printer: PrinterSettings) -> str | None:
    """What is wrong with ``command`` when it sets a heater above the
    printer profile's maximum (:meth:`PrinterSettings.over_limit`); None when
    it does not."""
    for heater, temp_c in heater_targets(command):
        problem = printer.over_limit(heater, temp_c)
        if problem:
            return problem
    return None
