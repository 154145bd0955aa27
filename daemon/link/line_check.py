"""The virtual printer's line intake: Marlin's ``GCodeQueue`` rules for a
received line, with the one piece of state they need (the last line number).

Pure: a line's text in, the verdict out; no port. The printer sends the
replies (``Error:<words><last>``, ``Resend: <last+1>``, ``ok`` for a refused
line). The rules, in Marlin's order: a numbered line must be the last line
number + 1 (``M110`` is exempt and sets it), must carry a checksum, and the
checksum must match; a checksum without a line number is refused with the
Marlin 1.x words; an unnumbered line is taken as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.link import protocol

ERR_NO_LINE_NUMBER = "No Line Number with checksum, Last Line: "


@dataclass(frozen=True)
class Verdict:
    number: int | None           # the accepted line's number (None: unnumbered)
    command: str
    error: str | None = None     # the words of the refusal (then number/command are moot)


class LineChecker:
    def __init__(self) -> None:
        self.last_n = 0

    def reset(self) -> None:
        """A reboot: the next line is 1."""
        self.last_n = 0

    def check(self, text: str) -> Verdict:
        """``text`` without comment and surrounding blanks, not empty."""
        line = protocol.parse_numbered_line(text)
        if line.number is None:
            if line.has_checksum:
                return Verdict(None, line.command, ERR_NO_LINE_NUMBER)
            return Verdict(None, line.command)
        is_m110 = line.command.upper().startswith("M110")
        if line.number != self.last_n + 1 and not is_m110:
            return Verdict(line.number, line.command, protocol.ERR_LINE_NUMBER)
        if not line.has_checksum:
            return Verdict(line.number, line.command, protocol.ERR_NO_CHECKSUM)
        if not line.checksum_ok:
            return Verdict(line.number, line.command, protocol.ERR_CHECKSUM)
        if is_m110:
            _, words = protocol.command_words(line.command)
            value = words.get("N")
            # Marlin reads the N word as a long: clamped, never an overflow
            self.last_n = (int(min(max(value, -protocol.LONG_MAX - 1), protocol.LONG_MAX))
                           if value is not None else line.number)
        else:
            self.last_n = line.number
        return Verdict(line.number, line.command)
