"""The virtual printer's fault injection: seeded, each count-fault fired once.

Pure state (one ``random.Random(seed)`` and the set of faults already fired);
no clock, no port. :class:`daemon.link.virtual_printer.VirtualPrinter` asks at
each point where a fault may strike and does what the answer says. The random
draws come in the order the printer asks, so a seed gives one run.
"""

from __future__ import annotations

import random

DAMAGE_CHARS = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ .-*"
# What :meth:`Faults.after_line` answers, in the order they are checked.
DISCONNECT, HALT, RESET = "disconnect", "halt", "reset"


class Faults:
    def __init__(self, *, seed: int = 0, corrupt_rate: float = 0.0, drop_ok_rate: float = 0.0,
                 spurious_resend_rate: float = 0.0, reset_after_lines: int = 0,
                 halt_after_lines: int = 0, disconnect_after_lines: int = 0,
                 thermal_runaway_after_s: float = 0.0) -> None:
        self.rng = random.Random(seed)
        self.corrupt_rate = corrupt_rate
        self.drop_ok_rate = drop_ok_rate
        self.spurious_resend_rate = spurious_resend_rate
        self.after_lines = ((DISCONNECT, disconnect_after_lines), (HALT, halt_after_lines),
                            (RESET, reset_after_lines))
        self.thermal_runaway_after_s = thermal_runaway_after_s
        self.fired: set[str] = set()

    @classmethod
    def from_options(cls, options) -> "Faults":
        """From anything with :class:`~daemon.link.virtual_printer.PrinterOptions`' fields."""
        return cls(seed=options.seed, corrupt_rate=options.corrupt_rate,
                   drop_ok_rate=options.drop_ok_rate,
                   spurious_resend_rate=options.spurious_resend_rate,
                   reset_after_lines=options.reset_after_lines,
                   halt_after_lines=options.halt_after_lines,
                   disconnect_after_lines=options.disconnect_after_lines,
                   thermal_runaway_after_s=options.thermal_runaway_after_s)

    def _strikes(self, rate: float) -> bool:
        return bool(rate) and self.rng.random() < rate

    def corrupt(self, text: str) -> str | None:
        """A received line with one character replaced, or None when it arrives whole."""
        if not self._strikes(self.corrupt_rate):
            return None
        chars = list(text)
        at = self.rng.randrange(len(chars))
        chars[at] = self.rng.choice([c for c in DAMAGE_CHARS if c != chars[at]])
        return "".join(chars)

    def drop_ok(self) -> bool:
        return self._strikes(self.drop_ok_rate)

    def spurious_resend(self) -> bool:
        return self._strikes(self.spurious_resend_rate)

    def after_line(self, done: int) -> str | None:
        """After ``done`` executed numbered lines: :data:`DISCONNECT`, :data:`HALT`,
        :data:`RESET` (the first due and not yet fired), or None."""
        for name, after in self.after_lines:
            if after and done >= after and name not in self.fired:
                self.fired.add(name)
                return name
        return None

    def runaway_after_s(self, target_c: float) -> float | None:
        """A heater is switched on: seconds until the thermal runaway, once; else None."""
        if target_c > 0 and self.thermal_runaway_after_s and "runaway" not in self.fired:
            self.fired.add("runaway")
            return self.thermal_runaway_after_s
        return None
