"""Firmware dialects: how each firmware the virtual printer imitates talks, in one table.

A :class:`Dialect` is data: the boot lines, the M115 reply, the words of the
line errors and of the halt, the form of a resend request, whether an ``ok``
follows it, what a repeated line number gets, the ``busy`` line and the
temperature report. :data:`DIALECTS` holds every one by name;
:class:`daemon.link.virtual_printer.VirtualPrinter` answers in the dialect it
is given (``--firmware NAME``), and the tests run a job through each.

The wordings are taken from the firmwares' sources and docs where the
project could read them (Marlin's ``language.h`` and ``queue.cpp``, Klipper's
``gcode.py``, Smoothieware's ``SerialConsole``/``GcodeDispatch``); where a
detail was not found, the entry follows the firmware's documented behaviour
and says so in its ``notes``.

After a halt the host leaves it as the firmware says (:func:`restart_command`):
its ``restart`` command (M999, Klipper's FIRMWARE_RESTART) and a fresh
handshake, or, where only a reset leaves it (Marlin's ``kill()``), the port
opened again (a board that resets on open reboots).

Line-error templates get ``last`` (the last line taken), ``got`` (the number
received) and ``expected`` (``last + 1``). The halt line must be one the host
knows (:data:`daemon.link.protocol.HALTS`); the tests check it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

# The line checks' outcomes (daemon.link.line_check): which rule refused a line.
LINE_NUMBER, CHECKSUM, NO_CHECKSUM, NO_LINE_NUMBER = ("line-number", "checksum", "no-checksum",
                                                      "no-line-number")
# What a line numbered at or below the last one taken gets.
REPEAT_REFUSED, REPEAT_SKIPPED = "refused", "skipped"


def _marlin_caps(advanced_ok: bool) -> tuple[tuple[str, int], ...]:
    return (("SERIAL_XON_XOFF", 0), ("BINARY_FILE_TRANSFER", 0), ("EEPROM", 0),
            ("VOLUMETRIC", 1), ("AUTOREPORT_POS", 0), ("AUTOREPORT_TEMP", 1), ("PROGRESS", 0),
            ("PRINT_JOB", 1), ("AUTOLEVEL", 1), ("Z_PROBE", 1), ("LEVELING_DATA", 0),
            ("BUILD_PERCENT", 0), ("SOFTWARE_POWER", 0), ("TOGGLE_LIGHTS", 0),
            ("CASE_LIGHT_BRIGHTNESS", 0), ("EMERGENCY_PARSER", 1), ("HOST_ACTION_COMMANDS", 0),
            ("PROMPT_SUPPORT", 0), ("SDCARD", 0), ("AUTOREPORT_SD_STATUS", 0),
            ("THERMAL_PROTECTION", 1), ("ADVANCED_OK", int(advanced_ok)))


@dataclass(frozen=True)
class Dialect:
    name: str
    firmware_name: str                       # M115 FIRMWARE_NAME (also how the host knows it)
    boot: tuple[str, ...]                    # lines after a reset
    m115: str                                # M115's first line ({extra}: added fields)
    line_errors: Mapping[str, str]           # check outcome -> error line template
    resend: str                              # resend request template ({n})
    halt: str                                # the line M112 / a kill prints
    restart: str = ""                        # the command that leaves the halt ("": only a
                                             # reset does: the host opens the port again)
    ok_after_resend: bool = True             # an ok follows the resend request
    checks_line_numbers: bool = True         # False: N and *checksum are skipped (Klipper)
    repeat: str = REPEAT_REFUSED             # a repeated line number: refused or skipped
    skip: str = ""                           # REPEAT_SKIPPED: the reply ({n})
    ok_numbered: str = ""                    # a job line's ok with its number ({n}), else "ok"
    capabilities: bool = True                # M115 sends Cap: lines
    m115_in_ok: bool = False                 # the M115 line is the ok's text (Klipper)
    busy: str = "echo:busy: processing"      # host keepalive ("" for none)
    temperature: str = ("T:{t:.2f} /{tt:.2f} B:{b:.2f} /{bt:.2f} @:{tp} B@:{bp}")
    wait_suffix: str = " W:?"                # appended to M109/M190 wait reports
    unknown: str = 'echo:Unknown command: "{command}"'   # a command it does not know
    notes: str = ""
    caps: tuple[tuple[str, int], ...] = field(default_factory=tuple)

    def temperature_report(self, t: float, tt: float, b: float, bt: float,
                           t_power: int, b_power: int) -> str:
        return self.temperature.format(t=t, tt=tt, b=b, bt=bt, tp=t_power, bp=b_power)

    def line_error(self, outcome: str, last: int, got: int | None) -> str:
        return self.line_errors[outcome].format(last=last, expected=last + 1,
                                                got=got if got is not None else "")

    def capability_lines(self, advanced_ok: bool) -> list[str]:
        if not self.capabilities:
            return []
        caps = self.caps or _marlin_caps(advanced_ok)
        return [f"Cap:{name}:{int(advanced_ok) if name == 'ADVANCED_OK' else value}"
                for name, value in caps]


_MARLIN_ERRORS = MappingProxyType({
    LINE_NUMBER: "Error:Line Number is not Last Line Number+1, Last Line: {last}",
    CHECKSUM: "Error:checksum mismatch, Last Line: {last}",
    NO_CHECKSUM: "Error:No Checksum with line number, Last Line: {last}",
    NO_LINE_NUMBER: "Error:No Line Number with checksum, Last Line: {last}",
})
_MARLIN_M115 = ("FIRMWARE_NAME:{firmware} SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin "
                "PROTOCOL_VERSION:1.0 MACHINE_TYPE:slicerd virtual printer EXTRUDER_COUNT:1 "
                "UUID:00000000-0000-4000-8000-000000000000{extra}")

# Boards that answer a resend request without an ok, list no capabilities and send
# no busy line (RepRapFirmware over USB, Smoothieware).
_RS_WITHOUT_OK = dict(ok_after_resend=False, capabilities=False, busy="", wait_suffix="")

DIALECTS: Mapping[str, Dialect] = MappingProxyType({d.name: d for d in (
    Dialect(
        "marlin2", "Marlin 2.1.2 (slicerd virtual printer)",
        boot=("start", "echo:Marlin 2.1.2 (slicerd virtual printer)",
              "echo: Last Updated: 2026-01-01 | Author: slicerd", "echo:Compiled: virtual",
              "echo: Free Memory: 4096  PlannerBufferBytes: 1024"),
        m115=_MARLIN_M115, line_errors=_MARLIN_ERRORS, resend="Resend: {n}",
        halt="Error:Printer halted. kill() called!",
        notes="Marlin 2.x: language.h words, queue.cpp order (number, then checksum)."),
    Dialect(
        "marlin1", "Marlin 1.1.9.1 (slicerd virtual printer)",
        boot=("start", "echo:Marlin 1.1.9.1", "echo: Last Updated: 2018-12-31 | Author: slicerd",
              "Compiled: Jan  1 2026", "echo: Free Memory: 2048  PlannerBufferBytes: 1232"),
        m115=_MARLIN_M115, line_errors=_MARLIN_ERRORS, resend="Resend: {n}",
        halt="Error:Printer halted. kill() called!",
        notes="Marlin 1.1.x: the same line words; Cap: lines since 1.1.0."),
    Dialect(
        "prusa", "Prusa-Firmware 3.13.3 based on Marlin",
        boot=("start", "echo: 3.13.3-7094", "echo: Last Updated: Jan  1 2026 | Author: (none)",
              "Compiled: Jan  1 2026", "echo: Free Memory: 2185  PlannerBufferBytes: 1392"),
        m115=("FIRMWARE_NAME:Prusa-Firmware 3.13.3 based on Marlin "
              "FIRMWARE_URL:https://github.com/prusa3d/Prusa-Firmware PROTOCOL_VERSION:1.0 "
              "MACHINE_TYPE:Prusa i3 MK3S EXTRUDER_COUNT:1 "
              "UUID:00000000-0000-0000-0000-000000000000{extra}"),
        line_errors=_MARLIN_ERRORS, resend="Resend: {n}",
        halt="Error:Printer stopped due to errors. Fix the error and use M999 to restart. "
             "(Temperature is reset. Set it after restarting)", restart="M999",
        temperature="T:{t:.1f} /{tt:.1f} B:{b:.1f} /{bt:.1f} T0:{t:.1f} /{tt:.1f} @:{tp} "
                    "B@:{bp} P:0.0 A:26.2",
        wait_suffix=" E:0 W:?",
        caps=(("AUTOREPORT_TEMP", 1), ("AUTOREPORT_FANS", 1), ("AUTOREPORT_POSITION", 1),
              ("EXTENDED_M20", 1), ("PRUSA_MMU2", 1)),
        notes="Prusa-Firmware (MK3): Marlin 1.x line handling; M105 with P (PINDA) and A "
              "(ambient); its M115 and its Cap: set; a stop (its halt) is left with M999."),
    Dialect(
        "reprapfirmware", "RepRapFirmware for Duet 3 MB6HC",
        boot=(),
        m115=("FIRMWARE_NAME: RepRapFirmware for Duet 3 MB6HC FIRMWARE_VERSION: 3.5.1 "
              "ELECTRONICS: Duet 3 MB6HC v1.01 FIRMWARE_DATE: 2024-04-19 14:21:41{extra}"),
        line_errors=MappingProxyType({
            LINE_NUMBER: "Error: Line number out of sequence, expected {expected} got {got}",
            CHECKSUM: "Error: Checksum mismatch, line {got}",
            NO_CHECKSUM: "Error: Missing checksum, line {got}",
            NO_LINE_NUMBER: "Error: Missing line number",
        }),
        resend="rs {n}", halt="Error: Emergency stop, attempting to reboot", restart="M999",
        temperature="T:{t:.1f} /{tt:.1f} B:{b:.1f} /{bt:.1f}", **_RS_WITHOUT_OK,
        notes="RRF 3 over USB: 'rs n' asks for a line, with no ok after it; no Cap: lines; "
              "no boot banner on USB (the board does not reset when the port opens). The "
              "error words are modelled, not quoted."),
    Dialect(
        "smoothie", "Smoothieware",
        boot=("Smoothie", "ok"),
        m115=("FIRMWARE_NAME:Smoothieware, FIRMWARE_URL:http%3A//smoothieware.org, "
              "X-SOURCE_CODE_URL:https://github.com/Smoothieware/Smoothieware, "
              "FIRMWARE_VERSION:edge-0e5c9d6, X-FIRMWARE_BUILD_DATE:Jan  1 2026 00:00:00, "
              "X-SYSTEM_CLOCK:100MHz, X-AXES:5, X-GRBL_MODE:0, X-ARCS:1{extra}"),
        line_errors=MappingProxyType({
            LINE_NUMBER: "!! line number mismatch, expected {expected} got {got}",
            CHECKSUM: "Error: checksum mismatch",
            NO_CHECKSUM: "Error: checksum mismatch",
            NO_LINE_NUMBER: "Error: checksum mismatch",
        }),
        resend="rs N{n}", halt="HALTED, M999 or $X to exit HALT state", restart="M999",
        temperature="T:{t:.1f} /{tt:.1f} @{tp} B:{b:.1f} /{bt:.1f} @{bp}", **_RS_WITHOUT_OK,
        notes="Smoothieware: 'rs N<n>' asks for a line, no ok after it; once halted every "
              "line gets '!!' until M999."),
    Dialect(
        "repetier", "Repetier_1.0.4",
        boot=("start", "Info:External Reset", "Info:Free RAM:3078", "Info:Power Up"),
        m115=("FIRMWARE_NAME:Repetier_1.0.4 COMPILED:Jan  1 2026 FIRMWARE_URL:"
              "https://github.com/repetier/Repetier-Firmware/ PROTOCOL_VERSION:1.0 "
              "MACHINE_TYPE:Mendel EXTRUDER_COUNT:1 REPETIER_PROTOCOL:3{extra}"),
        line_errors=MappingProxyType({
            LINE_NUMBER: "Error:expected line {expected} got {got}",
            CHECKSUM: "Error:Wrong checksum",
            NO_CHECKSUM: "Error:Missing checksum",
            NO_LINE_NUMBER: "Error:Missing linenumber",
        }),
        resend="Resend:{n}", repeat=REPEAT_SKIPPED, skip="skip {n}", ok_numbered="ok {n}",
        halt="fatal:Printer halted by M112", busy="",
        caps=(("PROGRESS", 1), ("AUTOREPORT_TEMP", 1), ("EEPROM", 1), ("AUTOLEVEL", 1),
              ("Z_PROBE", 1), ("SOFTWARE_POWER", 0), ("TOGGLE_LIGHTS", 0), ("PAUSESTOP", 1),
              ("PREHEAT", 1)),
        temperature="T:{t:.2f} /{tt:.0f} B:{b:.2f} /{bt:.0f} B@:{bp} @:{tp}", wait_suffix="",
        notes="Repetier-Firmware: 'Resend:n' then ok; an ok carries the line number "
              "('ok 123'); a line number already taken is answered 'skip n' and ok, not run."),
    Dialect(
        "klipper", "Klipper",
        boot=(),
        m115="FIRMWARE_NAME:Klipper FIRMWARE_VERSION:v0.12.0-slicerd{extra}",
        line_errors=MappingProxyType({}), resend="", ok_after_resend=False,
        checks_line_numbers=False, capabilities=False, m115_in_ok=True,
        halt="!! Shutdown due to M112 command", restart="FIRMWARE_RESTART", busy="",
        temperature="B:{b:.1f} /{bt:.1f} T0:{t:.1f} /{tt:.1f}", wait_suffix="",
        unknown='// Unknown command: "{command}"',
        notes="Klipper's pseudo-tty (klippy's gcode.py): a leading N word and a *checksum "
              "are skipped, not checked; unknown commands get '// Unknown command:\"X\"'; "
              "errors are '!! ' lines followed by ok; M115's answer is the ok's text; no "
              "reset when the port opens; a shutdown is left with FIRMWARE_RESTART."),
)})

DEFAULT = "marlin2"


def dialect(name: str) -> Dialect:
    """The dialect called ``name``; ValueError naming the known ones."""
    try:
        return DIALECTS[name]
    except KeyError:
        raise ValueError(f"firmware {name!r}: expected one of "
                         f"{', '.join(sorted(DIALECTS))}") from None


# Restart commands a halt line may name (Marlin's stop(): "... use M999 to restart").
_NAMED_RESTARTS = ("M999", "FIRMWARE_RESTART")


def restart_command(dialect_name: str | None, halt_text: str = "") -> str:
    """The command that leaves a halt: the dialect's ``restart``, else one the halt's
    words name (Marlin's "use M999 to restart"); "" when only a reset leaves it (the
    host opens the port again)."""
    known = DIALECTS.get(dialect_name or "")
    if known is not None and known.restart:
        return known.restart
    upper = halt_text.upper()
    return next((command for command in _NAMED_RESTARTS if command in upper), "")


# M115's FIRMWARE_NAME -> dialect; the first match wins (Prusa's name says "based on
# Marlin", so it comes before Marlin; Marlin 1.x before Marlin 2).
_RECOGNISED_BY = (("Prusa-Firmware", "prusa"), ("RepRapFirmware", "reprapfirmware"),
                  ("Smoothieware", "smoothie"), ("Repetier", "repetier"),
                  ("Klipper", "klipper"), ("Marlin 1.", "marlin1"), ("Marlin", "marlin2"))


def recognise(firmware: Mapping[str, str]) -> str | None:
    """The dialect of a firmware from its M115 fields (``FIRMWARE_NAME``), or None."""
    name = firmware.get("FIRMWARE_NAME", "")
    for prefix, dialect_name in _RECOGNISED_BY:
        if name.startswith(prefix):
            return dialect_name
    return None


# A boot banner line -> dialect, for a firmware that does not answer M115 (the
# first match wins; "start" alone says nothing).
_BANNERS = (("echo:Marlin 1.", "marlin1"), ("echo:Marlin", "marlin2"),
            ("echo: 3.", "prusa"), ("Smoothie", "smoothie"), ("Info:External Reset", "repetier"),
            ("Info:Power Up", "repetier"))


def recognise_banner(lines) -> str | None:
    """The dialect a board's boot lines name, or None."""
    for line in lines:
        for prefix, dialect_name in _BANNERS:
            if line.startswith(prefix):
                return dialect_name
    return None
