"""A recorded serial session -> the dialect of the printer in it (pure functions).

``slicerd virtual-printer --replay SERIAL.LOG`` (``PrinterOptions(replay=PATH)``)
answers like the printer of a recorded session. Two formats are read, line by
line, and may be mixed:

- OctoPrint's ``serial.log`` (what users attach to bug reports):
  ``2024-05-01 10:12:03,250 - Send: N1 M115*39`` and ``... - Recv: ok``; its
  other lines (``Changing monitoring state ...``, ``Connected to: ...``) are
  skipped.
- slicerd's link log (the virtual printer's transcript,
  :meth:`daemon.link.virtual_printer.VirtualPrinter.transcript`,
  ``transcript_path``, the plugin's failure report): seconds since the port
  opened, then the same words: ``   12.3456 Send: N1 M115*39`` /
  ``   12.3460 Recv: ok``.

``Send`` is what the host wrote, ``Recv`` what the printer answered. From the
printer's lines :func:`recording_from_text` takes what a host can see of its
firmware: the boot banner, the M115 line and its ``Cap:`` lines (and whether
ADVANCED_OK's ``ok N P B`` is on), the temperature report's layout and the
heating waits' tail, the ``busy`` line, the line-error and resend words (and
whether an ``ok`` follows a resend), the halt line, the restart command that
left it, the unknown-command words. Each goes over the dialect the firmware
name (or banner) is recognised as (:func:`daemon.link.dialects.recognise`), so
what the recording never showed is that dialect's default. With timestamps it
also keeps the timing: the gaps between boot lines and, per command, the delay
from a command to its first answer (commands whose time the virtual printer
models itself, moves, dwells, homing, heating waits, are left to the model).
"""

from __future__ import annotations

import functools
import os
import re
import statistics
from dataclasses import dataclass, field, replace
from datetime import datetime
from types import MappingProxyType
from typing import Mapping

from daemon.link import protocol
from daemon.link.dialects import (CHECKSUM, DEFAULT, LINE_NUMBER, NO_CHECKSUM, NO_LINE_NUMBER,
                                  Dialect, dialect, recognise, recognise_banner)

SEND, RECV = "Send", "Recv"
_OCTOPRINT_RE = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) - (Send|Recv):(?: (.*))?$")
_LINK_LOG_RE = re.compile(r"^\s*(\d+(?:\.\d+)?) (Send|Recv):(?: (.*))?$")
# commands whose time the virtual printer models (moves, dwell, homing, probing, waits)
_MODELLED = frozenset({"G0", "G1", "G2", "G3", "G4", "G28", "G29", "M109", "M190", "M400"})
# a reply delay longer than this is the recording's host or printer stalling, not its pace
_MAX_DELAY_S = 2.0
# how many lines after an M115 its answer may come
_M115_REACH = 60
# the first answer-like line ends the banner
_NOT_BANNER = (protocol.OK, protocol.RESEND, protocol.ERROR, protocol.BUSY, protocol.CAPABILITY,
               protocol.FIRMWARE, protocol.TEMPERATURE, protocol.SKIP)


@dataclass(frozen=True)
class Exchange:
    """One line of a recorded session: who wrote it, when (seconds, None when the
    log has no time), its text."""

    t_s: float | None
    direction: str          # SEND (host -> printer) or RECV (printer -> host)
    text: str


@dataclass(frozen=True)
class Recording:
    """What a recorded session says about its printer."""

    dialect: Dialect
    advanced_ok: bool = False
    boot_gaps_s: tuple[float, ...] = ()                 # before each boot line
    reply_delays_s: Mapping[str, float] = field(default_factory=dict)   # command -> s
    found: tuple[str, ...] = ()                         # what the recording showed


def link_log_line(t_s: float, direction: str, text: str) -> str:
    """One line of slicerd's link log (the format :func:`parse_log` reads)."""
    return f"{t_s:10.4f} {direction}: {text}"


def parse_log(text: str) -> list[Exchange]:
    """The Send/Recv lines of an OctoPrint ``serial.log`` or a slicerd link log."""
    out: list[Exchange] = []
    for raw in text.splitlines():
        line = raw.rstrip("\r\n")
        match = _OCTOPRINT_RE.match(line)
        if match:
            stamp = datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f")
            t_s: float | None = stamp.timestamp()
        else:
            match = _LINK_LOG_RE.match(line)
            if not match:
                continue
            t_s = float(match.group(1))
        body = (match.group(3) or "").strip()
        if body:
            out.append(Exchange(t_s, match.group(2), body))
    return out


def _command(text: str) -> str:
    """A sent line's command without its N word, checksum or comment."""
    text = text.partition(";")[0].strip()
    if text[:1] in "Nn":
        text = protocol.parse_numbered_line(text).command
    return text.split("*")[0].strip()


def _code(text: str) -> str:
    return _command(text).split(" ")[0].upper()


def _escape(text: str) -> str:
    return text.replace("{", "{{").replace("}", "}}")


def _decimals(number: str) -> int:
    return len(number.partition(".")[2])


_TEMP_WORD_RE = re.compile(r"(?<![\w@])(T0|T|B)(\s*:\s*)(-?\d+(?:\.\d+)?)"
                           r"(?:(\s*/\s*)(-?\d+(?:\.\d+)?))?")
_POWER_RE = re.compile(r"(?<![\w])(B@|@)(\s*:?\s*)(-?\d+)")
_WAIT_TAIL_RE = re.compile(r"(\s+(?:E:\d+\s+)?W:)\S+\s*$")


def temperature_template(report: str) -> str:
    """A recorded temperature report (without ``ok``) as a dialect's template:
    ``T:210.0 /210.0 B:60.0 /60.0 @:45 B@:12 P:0.0 A:26.2`` ->
    ``T:{t:.1f} /{tt:.1f} B:{b:.1f} /{bt:.1f} @:{tp} B@:{bp} P:0.0 A:26.2``
    (other words kept as recorded)."""
    pieces: list[tuple[int, int, str]] = []
    seen: set[str] = set()
    for m in _TEMP_WORD_RE.finditer(report):
        name = m.group(1)
        actual, target = ("t", "tt") if name.startswith("T") else ("b", "bt")
        if name == "T" and "T" in seen:     # a second hotend is not modelled
            continue
        seen.add(name)
        text = f"{name}{m.group(2)}{{{actual}:.{_decimals(m.group(3))}f}}"
        if m.group(5) is not None:
            text += f"{m.group(4)}{{{target}:.{_decimals(m.group(5))}f}}"
        pieces.append((m.start(), m.end(), text))
    heaters = [(start, text[:1]) for start, _, text in pieces]
    for m in _POWER_RE.finditer(report):
        # "B@:" is the bed's, Marlin's "@:" the hotend's; Smoothie's bare "@" (no colon)
        # follows the heater it is the power of
        before = [name for start, name in heaters if start < m.start()]
        bed = m.group(1) == "B@" or (":" not in m.group(2) and before[-1:] == ["B"])
        pieces.append((m.start(), m.end(),
                       f"{m.group(1)}{m.group(2)}{{{'bp' if bed else 'tp'}}}"))
    pieces.sort()
    out, at = [], 0
    for start, end, text in pieces:
        if start < at:
            continue
        out.append(_escape(report[at:start]))
        out.append(text)
        at = end
    out.append(_escape(report[at:]))
    return "".join(out)


def _line_error_template(text: str) -> tuple[str, str] | None:
    """A recorded line error -> (the check it names, its template), or None."""
    low = text.lower()
    if "checksum" in low:
        outcome = NO_CHECKSUM if ("no checksum" in low or "missing checksum" in low) else CHECKSUM
    elif "line" in low:
        outcome = NO_LINE_NUMBER if ("no line" in low or "missing line" in low) else LINE_NUMBER
    else:
        return None
    template = _escape(text)
    template = re.sub(r"(Last Line:\s*)\d+", r"\1{last}", template, flags=re.IGNORECASE)
    template = re.sub(r"(expected\s+(?:line\s+)?)\d+", r"\1{expected}", template,
                      flags=re.IGNORECASE)
    template = re.sub(r"(got\s+)\d+", r"\1{got}", template, flags=re.IGNORECASE)
    template = re.sub(r"(line\s+)\d+\s*$", r"\1{got}", template, flags=re.IGNORECASE)
    return outcome, template


def _banner(exchanges: list[Exchange]) -> list[Exchange]:
    """The printer's boot lines: from its last ``start`` before the first M115 (or
    its first lines, before anything was sent) to its first answer-like line (an
    ``ok`` before the host sent anything is the banner's)."""
    first_m115 = next((i for i, e in enumerate(exchanges)
                       if e.direction == SEND and _code(e.text) == "M115"), len(exchanges))
    starts = [i for i, e in enumerate(exchanges[:first_m115])
              if e.direction == RECV and e.text.strip().lower() == "start"]
    if starts:
        begin = starts[-1]
    else:
        begin = next((i for i, e in enumerate(exchanges) if e.direction == RECV), 0)
        if any(e.direction == SEND for e in exchanges[:begin]):
            return []
    banner: list[Exchange] = []
    sent = False            # a host line the printer may be answering
    for e in exchanges[begin:first_m115]:
        if e.direction == SEND:
            sent = True
            continue
        reply = protocol.parse_reply(e.text)
        # an ok that answers no line is the banner's (Smoothie boots with one)
        if reply.kind in _NOT_BANNER and not (e.text == "ok" and not sent):
            break
        banner.append(e)
    return banner


def _answers(exchanges: list[Exchange], i: int) -> list[Exchange]:
    """The printer's lines after the host's line ``i``, up to and with the first ok."""
    out: list[Exchange] = []
    for e in exchanges[i + 1:]:
        if e.direction == SEND:
            continue
        out.append(e)
        if protocol.parse_reply(e.text).kind == protocol.OK:
            break
    return out


def recording_from_text(text: str, source: str = "the log") -> Recording:
    """The :class:`Recording` of a session log's text; ValueError (naming ``source``)
    when it holds no Send/Recv line, or no line from the printer."""
    exchanges = parse_log(text)
    if not exchanges:
        raise ValueError(f"{source}: no 'Send:'/'Recv:' lines (an OctoPrint serial.log or a "
                         f"slicerd link log)")
    received = [e for e in exchanges if e.direction == RECV]
    if not received:
        raise ValueError(f"{source}: the printer says nothing in it (no 'Recv:' line)")
    found: list[str] = []
    changes: dict = {}

    banner = _banner(exchanges)
    boot_gaps: list[float] = []
    if banner:
        changes["boot"] = tuple(e.text for e in banner)
        found.append("banner")
        stamps = [e.t_s for e in banner]
        if None not in stamps:
            boot_gaps = [0.0] + [round(max(0.0, b - a), 4) for a, b in zip(stamps, stamps[1:])]

    # M115: its firmware line (or an ok carrying it: Klipper) and its Cap: lines
    firmware_fields: dict[str, str] = {}
    caps: list[tuple[str, int]] = []
    for i, e in enumerate(exchanges):
        if e.direction != SEND or _code(e.text) != "M115":
            continue
        # the answer may come after the ok of a line sent before (a host that does not
        # wait): the firmware line, then its Cap: lines
        for answer in (a for a in exchanges[i + 1:i + 1 + _M115_REACH] if a.direction == RECV):
            reply = protocol.parse_reply(answer.text)
            if reply.info and not firmware_fields:
                firmware_fields = dict(reply.info)
                line = answer.text[3:] if reply.kind == protocol.OK else answer.text
                changes["m115"] = _escape(line.strip()) + "{extra}"
                changes["m115_in_ok"] = reply.kind == protocol.OK
            elif firmware_fields and reply.kind == protocol.CAPABILITY:
                caps.append((reply.message, int(bool(reply.enabled))))
            elif firmware_fields:
                break
        if firmware_fields:
            break
    base_name = recognise(firmware_fields) or recognise_banner(changes.get("boot", ())) \
        or DEFAULT
    base = dialect(base_name)
    found.append(f"firmware {base_name}")
    if firmware_fields:
        found.append("M115")
        changes["firmware_name"] = firmware_fields.get("FIRMWARE_NAME", base.firmware_name)
        changes["capabilities"] = bool(caps)
        if caps:
            changes["caps"] = tuple(caps)
            found.append("capabilities")

    advanced_ok = dict(caps).get("ADVANCED_OK") == 1
    errors: dict[str, str] = {}
    halt_run = False
    for k, e in enumerate(received):
        if halt_run and protocol.known_halt(e.text) is None:
            halt_run = False        # the first run of halt lines is over
        reply = protocol.parse_reply(e.text)
        nxt = received[k + 1] if k + 1 < len(received) else None
        if reply.kind == protocol.OK:
            if reply.planner_free is not None and reply.buffer_free is not None:
                advanced_ok = True
            elif reply.temperatures and "temperature" not in changes:
                changes["temperature"] = temperature_template(e.text[3:].strip())
                found.append("temperature report")
            elif reply.line_number is not None and e.text[3:].strip().isdigit() \
                    and "ok_numbered" not in changes:
                changes["ok_numbered"] = "ok {n}"
        elif reply.kind in (protocol.TEMPERATURE, protocol.OTHER) and "wait_suffix" not in changes:
            tail = _WAIT_TAIL_RE.search(e.text)
            if tail and protocol.parse_temperatures(e.text):
                changes["wait_suffix"] = tail.group(1) + "?"
                found.append("heating wait")
        elif reply.kind == protocol.BUSY and "busy" not in changes:
            changes["busy"] = e.text
            found.append("busy line")
        elif reply.kind == protocol.ERROR:
            if reply.fatal:
                # the last line of the first run of halt lines (Marlin's kill() line
                # follows the reason: "Thermal Runaway ...", then "Printer halted")
                previous = received[k - 1] if k else None
                if "halt" not in changes or (halt_run and previous is not None
                                             and protocol.known_halt(previous.text)):
                    changes["halt"] = e.text
                    halt_run = True
                    if "halt" not in found:
                        found.append("halt")
                continue
            if nxt is not None and protocol.parse_reply(nxt.text).kind == protocol.RESEND:
                classified = _line_error_template(e.text)
                if classified is not None:
                    errors.setdefault(*classified)
            if "unknown command" in e.text.lower():
                changes.setdefault("unknown", _unknown_template(e.text))
        elif reply.kind == protocol.RESEND and "resend" not in changes:
            changes["resend"] = re.sub(r"\d+\s*$", "{n}", _escape(e.text.strip()))
            after = received[k + 1] if k + 1 < len(received) else None
            changes["ok_after_resend"] = after is not None and after.text.strip() == "ok"
            found.append("resend")
        if reply.kind != protocol.ERROR and "unknown command" in e.text.lower():
            changes.setdefault("unknown", _unknown_template(e.text))
    if errors:
        changes["line_errors"] = MappingProxyType({**base.line_errors, **errors})
        found.append("line errors")
    if "unknown" in changes:
        found.append("unknown command")
    restart = _restart_after_halt(exchanges)
    if restart:
        changes["restart"] = restart
    recorded = replace(base, name=f"replay:{base_name}", notes=f"replayed from {source}",
                       **changes)
    return Recording(recorded, advanced_ok=advanced_ok, boot_gaps_s=tuple(boot_gaps),
                     reply_delays_s=MappingProxyType(_reply_delays(exchanges)),
                     found=tuple(found))


def _unknown_template(text: str) -> str:
    """``echo:Unknown command: "M999"`` -> ``echo:Unknown command: "{command}"``."""
    match = re.search(r'"([^"]*)"', text)
    if not match:
        return _escape(text)
    return _escape(text[:match.start(1)]) + "{command}" + _escape(text[match.end(1):])


def _restart_after_halt(exchanges: list[Exchange]) -> str:
    """The command the host sent after the halt that the printer answered with ok."""
    halted = False
    for i, e in enumerate(exchanges):
        if e.direction == RECV and protocol.known_halt(e.text) is not None:
            halted = True
        elif halted and e.direction == SEND:
            command = _command(e.text).upper()
            answers = _answers(exchanges, i)
            if answers and answers[-1].text.strip().lower().startswith("ok") \
                    and command in ("M999", "FIRMWARE_RESTART"):
                return command
    return ""


def _reply_delays(exchanges: list[Exchange]) -> dict[str, float]:
    """Per command, the median time from the host's line to the printer's first
    answer (only where the log has times; modelled commands left out)."""
    delays: dict[str, list[float]] = {}
    for i, e in enumerate(exchanges):
        if e.direction != SEND or e.t_s is None:
            continue
        code = _code(e.text)
        if not code or code in _MODELLED:
            continue
        nxt = exchanges[i + 1] if i + 1 < len(exchanges) else None
        if nxt is None or nxt.direction != RECV or nxt.t_s is None:
            continue        # another line was sent first: the delay is not this one's
        delay = nxt.t_s - e.t_s
        if 0.0 <= delay <= _MAX_DELAY_S:
            delays.setdefault(code, []).append(delay)
    return {code: round(statistics.median(values), 4) for code, values in delays.items()}


@functools.lru_cache(maxsize=32)
def _load(path: str, mtime_ns: int, size: int) -> Recording:
    with open(path, encoding="utf-8", errors="replace") as f:
        return recording_from_text(f.read(), source=path)


def recording(path: str | os.PathLike) -> Recording:
    """The :class:`Recording` of a session log file (read once while unchanged);
    ValueError naming the file when it cannot be read or holds no session."""
    path = os.fspath(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ValueError(f"{path}: {exc.strerror}") from None
    return _load(path, st.st_mtime_ns, st.st_size)
