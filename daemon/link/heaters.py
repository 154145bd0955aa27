"""The virtual printer's heaters: temperatures that move toward their targets.

Pure state advanced by simulated seconds given by the caller (no clock, no
threads, no port): :class:`daemon.link.virtual_printer.VirtualPrinter` turns
its real time into simulated time and asks. Each heater heats at a fixed rate
toward its target, or cools at a fixed rate toward ambient when it is off, so
from ``t0`` it reaches a target ``t1 > t0`` after ``(t1 - t0) / heat_rate`` s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# M109/M190 S: done once within this of the target from below; R: within it either way.
REACHED_WITHIN_C = 1.0


@dataclass
class Heater:
    name: str
    temp_c: float
    heat_rate_c_s: float
    cool_rate_c_s: float
    ambient_c: float
    target_c: float = 0.0

    def advance(self, dt_s: float) -> None:
        goal = self.target_c if self.target_c > 0 else self.ambient_c
        if self.temp_c < goal:
            self.temp_c = min(goal, self.temp_c + self.heat_rate_c_s * dt_s)
        elif self.temp_c > goal:
            self.temp_c = max(goal, self.temp_c - self.cool_rate_c_s * dt_s)

    def reached(self, exact: bool = False) -> bool:
        """What ends M109/M190: ``S`` (heat only) or ``R`` (``exact``: heat or cool)."""
        if exact:
            return abs(self.temp_c - self.target_c) <= REACHED_WITHIN_C
        return self.temp_c >= self.target_c - REACHED_WITHIN_C

    @property
    def heating(self) -> bool:
        return self.temp_c < self.target_c


class Heaters:
    """Hotend ``T`` and bed ``B``, starting at ambient, off."""

    def __init__(self, ambient_c: float = 25.0, hotend_heat_rate_c_s: float = 2.0,
                 bed_heat_rate_c_s: float = 1.0, cool_rate_c_s: float = 1.0) -> None:
        self.by_name = {
            "T": Heater("T", ambient_c, hotend_heat_rate_c_s, cool_rate_c_s, ambient_c),
            "B": Heater("B", ambient_c, bed_heat_rate_c_s, cool_rate_c_s, ambient_c),
        }

    def __getitem__(self, name: str) -> Heater:
        return self.by_name[name]

    def advance(self, dt_s: float) -> None:
        """``dt_s`` simulated seconds pass (``math.inf``: every heater at its goal)."""
        for heater in self.by_name.values():
            heater.advance(dt_s)

    def set_target(self, name: str, target_c: float) -> None:
        self.by_name[name].target_c = max(0.0, target_c)

    def all_off(self) -> None:
        for heater in self.by_name.values():
            heater.target_c = 0.0

    def report(self) -> str:
        """Marlin's temperature report (M105's ``ok`` text, M155, M109 waits)."""
        t, b = self.by_name["T"], self.by_name["B"]
        return (f"T:{t.temp_c:.2f} /{t.target_c:.2f} B:{b.temp_c:.2f} /{b.target_c:.2f} "
                f"@:{127 if t.heating else 0} B@:{127 if b.heating else 0}")


def sim_seconds(dt_real_s: float, time_scale: float) -> float:
    """Simulated seconds in ``dt_real_s`` real ones (``time_scale`` 0: instant, inf)."""
    return math.inf if time_scale == 0 else dt_real_s / time_scale
