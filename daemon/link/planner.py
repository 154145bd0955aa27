"""The virtual printer's motion: the position state, the move-time model and
the planner's block buffer.

Pure state; times are given by the caller (no clock, no threads, no port).
:class:`daemon.link.virtual_printer.VirtualPrinter` waits on its own clock
when the buffer is full or must drain, and asks these objects.

- :class:`Position`: absolute/relative axes (G90/G91, M82/M83), G92, the
  feedrate (``F`` in mm/min), and the model: a move takes its XYZ distance (or,
  for an E-only move, its E distance) divided by the feedrate, in simulated
  seconds; acceleration is not modelled.
- :class:`Planner`: ``block_buffer_size`` moves queued back to back, each
  finishing ``duration`` after the previous one (or after ``now`` when the
  buffer ran empty).
"""

from __future__ import annotations

import math
from collections import deque

AXES = ("X", "Y", "Z", "E")


class Position:
    def __init__(self, feedrate_mm_s: float = 50.0) -> None:
        self.axes = {axis: 0.0 for axis in AXES}
        self.relative = False
        self.relative_e = False
        self.feedrate_mm_s = feedrate_mm_s

    def move(self, words: dict) -> float:
        """G0-G3: go to the words' target; the move's simulated seconds (0: none)."""
        if words.get("F"):
            self.feedrate_mm_s = words["F"] / 60.0
        sq = 0.0
        e_dist = 0.0
        for axis in AXES:
            value = words.get(axis)
            if value is None:
                continue
            relative = self.relative_e if axis == "E" else self.relative
            target = self.axes[axis] + value if relative else value
            delta = target - self.axes[axis]
            self.axes[axis] = target
            if axis == "E":
                e_dist = abs(delta)
            else:
                sq += delta * delta
        dist = math.sqrt(sq) or e_dist
        if dist > 0 and self.feedrate_mm_s > 0:
            return dist / self.feedrate_mm_s
        return 0.0

    def home(self) -> None:
        """G28: X, Y and Z at 0 (E stays)."""
        for axis in ("X", "Y", "Z"):
            self.axes[axis] = 0.0

    def set_position(self, words: dict) -> None:
        """G92: the named axes are now at the given values."""
        for axis in AXES:
            if words.get(axis) is not None:
                self.axes[axis] = words[axis]

    def set_relative(self, relative: bool) -> None:
        """G91 (True) / G90 (False): every axis, E included."""
        self.relative = self.relative_e = relative

    def apply(self, code: str, words: dict) -> bool:
        """The modal commands' effect (G90/G91, M82/M83, G92, G28); True when
        ``code`` is one of them. The one dispatch of these rules: the virtual
        printer, the dashboard's layer view and the tests' timing model use it."""
        if code in ("G90", "G91"):
            self.set_relative(code == "G91")
        elif code in ("M82", "M83"):
            self.relative_e = code == "M83"
        elif code == "G92":
            self.set_position(words)
        elif code == "G28":
            self.home()
        else:
            return False
        return True


class Planner:
    """Marlin's block buffer: the finishing time of each queued move."""

    def __init__(self, block_buffer_size: int = 16) -> None:
        self.block_buffer_size = block_buffer_size
        self._ends: deque[float] = deque()

    def __len__(self) -> int:
        return len(self._ends)

    @property
    def full(self) -> bool:
        return len(self._ends) >= self.block_buffer_size

    @property
    def next_end(self) -> float:
        """When the oldest queued move finishes (a full buffer takes a move then)."""
        return self._ends[0]

    @property
    def last_end(self) -> float | None:
        """When every queued move has finished; None when the buffer is empty."""
        return self._ends[-1] if self._ends else None

    def purge(self, now: float) -> None:
        """Moves finished by ``now`` leave the buffer."""
        while self._ends and self._ends[0] <= now:
            self._ends.popleft()

    def free(self, now: float) -> int:
        """Free blocks at ``now`` (ADVANCED_OK's ``P``)."""
        self.purge(now)
        return self.block_buffer_size - len(self._ends)

    def queued(self, now: float) -> int:
        """Moves not finished by ``now``, without changing the buffer (safe to ask
        from another thread)."""
        return sum(1 for end in tuple(self._ends) if end > now)

    def add(self, now: float, duration: float) -> float:
        """Queue a move of ``duration`` (the caller checks :attr:`full`); its end."""
        end = max(now, self._ends[-1] if self._ends else 0.0) + duration
        self._ends.append(end)
        return end

    def clear(self) -> None:
        self._ends.clear()
