"""The ``serial:`` section: how the host talks to a printer.

Same convention as :mod:`gcode.settings`: one frozen dataclass, bounds declared
with :func:`gcode.settings.setting`. It lives with the link so that the link
needs nothing from the run loop.
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.link.protocol import clean_command, command_words
from gcode.settings import SettingsError, setting

# What the safe stop must never do: move or home. It also runs where the head's
# position and what is under it are not known (after a bug, after a restart that
# found a print cut off): moves, arcs, homing, probing, leveling, parking, a
# filament change. A code with a subcode (G38.2) is refused by its whole code.
SAFE_STOP_REFUSED = frozenset({
    "G0", "G1", "G2", "G3", "G5", "G12", "G26", "G27", "G28", "G29", "G30", "G33", "G34",
    "G35", "G38", "G76", "G425", "M48", "M125", "M600", "M701", "M702"})


@dataclass(frozen=True)
class SerialSettings:
    port: str = setting("virtual", doc="'virtual' (built-in virtual printer) or a device path")
    baud: int = setting(115200, min=0, doc="0 leaves the port's speed alone (ptys)")
    mode: str = setting("window", choices=("ping-pong", "window"),
                        doc="window: lines in flight up to the printer's RX buffer; ping-pong: one line per ok")
    connect_timeout_s: float = setting(10.0, above=0,
                                       doc="how long the printer may take to answer after the port opens")
    response_timeout_s: float = setting(10.0, above=0, doc="silence before an M105 probe")
    safe_stop_gcode: str = setting(
        "M104 S0\nM140 S0\nM107\nM84",
        doc="heaters, fan and motors off: sent on every way out of a print but done (cancel, "
            "failure, halt, a bug), after a job that left its heaters on, and at start to a "
            "printer whose print a kill cut off; no move or homing (refused)")
    rx_buffer_size: int = setting(128, min=16, max=65536,
                                  doc="the printer's RX_BUFFER_SIZE; a ring buffer holds one byte less: the most bytes window mode keeps in flight")
    blocking_timeout_s: float = setting(
        1800.0, above=0, doc="silence allowed while M109/M190/G28/G29/G4/M400 runs")
    max_resend_repeats: int = setting(
        10, min=1, doc="the same line requested this often in a row ends the job")
    autoreport_interval_s: int = setting(
        2, min=0, max=60, doc="M155 temperature autoreport when offered; 0 = off")
    progress_interval_s: float = setting(0.25, above=0, doc="progress callback period")
    sync_probe_lines: int = setting(
        50, min=0, doc="window mode without ADVANCED_OK: an M105 probe every N lines "
                       "re-synchronises the count of oks after one was lost; 0 = off")
    line_mode: bool = setting(
        False, doc="while a job streams, the port in canonical mode: a wait ends only once a "
                   "whole line has come (for an adapter that hands a line over in pieces)")

    def check(self) -> None:
        for raw in self.safe_stop_gcode.splitlines():
            command = clean_command(raw)
            code = command_words(command)[0].split(".")[0] if command else ""
            if code in SAFE_STOP_REFUSED:
                raise SettingsError(
                    f"serial.safe_stop_gcode: {command!r} would move the printer; the safe "
                    f"stop also runs when where the head is and what is under it are not known "
                    f"(after a crash): heaters, fan and motors only")
