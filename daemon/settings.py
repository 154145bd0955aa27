"""Typed settings for the daemon side (serial link, folders, printers).

Same convention as :mod:`gcode.settings`: one frozen dataclass per YAML
section, bounds declared with :func:`gcode.settings.setting`.
"""

from __future__ import annotations

from dataclasses import dataclass

from gcode.settings import setting


@dataclass(frozen=True)
class SerialSettings:
    port: str = setting("virtual", doc="'virtual' (built-in virtual printer) or a device path")
    baud: int = setting(115200, min=0, doc="0 leaves the port's speed alone (ptys)")
    mode: str = setting("window", choices=("ping-pong", "window"))
    connect_timeout_s: float = setting(10.0, above=0)
    response_timeout_s: float = setting(10.0, above=0, doc="silence before an M105 probe")
    safe_stop_gcode: str = setting("M104 S0\nM140 S0\nM107\nM84",
                                   doc="sent on cancel and failure while the printer listens")
