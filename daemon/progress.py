"""A print's progress for a person: how far, which layer, how long still.

The host counts confirmed lines; what a person wants is the time left, and the
lines of a print are far from evenly spread over its time (a skin layer has
many short moves, an infill layer few long ones; heating waits have one line).
So the ETA starts from the G-code's own time estimate, read once from the file:

- ``M73 P<percent> R<minutes>`` (slicerd and PrusaSlicer at every layer): the
  fraction of the estimated time done at that line;
- ``;TIME_ELAPSED:<s>`` (Cura, at every layer) with ``;TIME:<s>``;
- the header's total: ``; estimated printing time: 15m 8s (908 s)`` (slicerd),
  ``; estimated printing time (normal mode) = 1h 2m 3s`` (PrusaSlicer),
  ``;TIME:908`` (Cura); the first ``M73 R`` otherwise;
- ``;LAYER:<n>`` (or ``;LAYER_CHANGE``) for the layer shown.

Between two marks the time fraction is interpolated by lines.
:class:`EtaTracker` turns (lines confirmed, seconds elapsed) into an
:class:`Estimate`: before the first printing line (homing, heating: not in any
slicer's estimate) the ETA is the whole estimate; afterwards the estimate's
remaining time is scaled by how fast the printer really goes against the
estimate since printing began, shrunk toward 1 by a prior worth 5 % of the
estimate (so the first seconds, with little evidence, stay on the estimate). A
file with no estimate falls back to the elapsed time per line.

:class:`StepReporter` says when a line is due (every ``step_percent``), and
:func:`progress_line` / :func:`progress_bar` format one.
"""

from __future__ import annotations

import bisect
import re
from dataclasses import dataclass
from pathlib import Path

from daemon.link.protocol import clean_command

_M73_WORD = re.compile(r"([PR])\s*(\d+(?:\.\d*)?)", re.IGNORECASE)
_DURATION = re.compile(r"(\d+(?:\.\d+)?)\s*([dhms])", re.IGNORECASE)
_SECONDS_IN_PARENS = re.compile(r"\((\d+(?:\.\d+)?)\s*s\)")
_UNIT_S = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0}


def parse_duration(text: str) -> float | None:
    """``'1d 2h 3m 4s'`` (any of the parts) as seconds; None if none is there."""
    parts = _DURATION.findall(text)
    if not parts:
        return None
    return sum(float(value) * _UNIT_S[unit.lower()] for value, unit in parts)


@dataclass(frozen=True)
class TimeMarks:
    """What a G-code file says of its own timing.

    ``marks``: (commands before the mark, fraction of the estimated time done
    there), increasing in both; ``layers``: the number of commands before each
    layer's first one; ``commands``: how many commands the host sends (comments
    and blanks dropped, as :func:`daemon.link.host.load_job` does).
    """

    commands: int
    total_s: float | None
    marks: tuple[tuple[int, float], ...]
    layers: tuple[int, ...]

    def time_fraction(self, lines_done: int) -> float | None:
        """Fraction of the estimated time done after ``lines_done`` commands;
        None without marks."""
        if not self.marks:
            return None
        lines_done = min(max(lines_done, 0), self.commands)
        points = [(0, 0.0), *self.marks, (self.commands, 1.0)]
        xs = [p[0] for p in points]
        i = bisect.bisect_right(xs, lines_done) - 1
        if i >= len(points) - 1:
            return 1.0
        (x0, f0), (x1, f1) = points[i], points[i + 1]
        if x1 <= x0:
            return f1
        return f0 + (f1 - f0) * (lines_done - x0) / (x1 - x0)

    def layer_at(self, lines_done: int) -> int:
        """The 1-based layer being printed after ``lines_done`` commands (0 before the first)."""
        return bisect.bisect_right(self.layers, lines_done)


def read_time_marks(path: str | Path) -> TimeMarks:
    """The :class:`TimeMarks` of a G-code file (one pass; an unreadable file
    gives empty marks: the host reports that one itself)."""
    commands = 0
    total_s = None
    m73_total = None
    marks: list[tuple[int, float]] = []
    elapsed: list[tuple[int, float]] = []
    layers: list[int] = []
    layer_changes: list[int] = []
    try:
        fh = open(path, encoding="utf-8", errors="replace")
    except OSError:
        return TimeMarks(0, None, (), ())
    with fh:
        for raw in fh:
            command = clean_command(raw)
            if command:
                if command[:3].upper() == "M73" and not command[3:4].isdigit():
                    words = {k.upper(): float(v) for k, v in _M73_WORD.findall(command[3:])}
                    if "P" in words:
                        marks.append((commands, min(words["P"] / 100.0, 1.0)))
                    if "R" in words and m73_total is None:
                        m73_total = words["R"] * 60.0
                commands += 1
                continue
            comment = raw.strip().lstrip(";").strip()
            if not comment:
                continue
            upper = comment.upper()
            if upper.startswith("LAYER:"):
                layers.append(commands)
            elif upper.startswith("LAYER_CHANGE"):
                layer_changes.append(commands)
            elif upper.startswith("TIME_ELAPSED:"):
                value = _number(comment.split(":", 1)[1])
                if value is not None:
                    elapsed.append((commands, value))
            elif upper.startswith("TIME:") and total_s is None:
                total_s = _number(comment.split(":", 1)[1])
            elif upper.startswith("ESTIMATED PRINTING TIME") and total_s is None:
                inner = _SECONDS_IN_PARENS.search(comment)
                total_s = (float(inner.group(1)) if inner else
                           parse_duration(re.split(r"[:=]", comment, maxsplit=1)[-1]))
    if total_s is None or total_s <= 0:
        total_s = m73_total if m73_total else None
    if not marks and elapsed and total_s:
        marks = [(line, min(value / total_s, 1.0)) for line, value in elapsed]
    return TimeMarks(commands, total_s, _increasing(marks), tuple(layers or layer_changes))


def _number(text: str) -> float | None:
    try:
        value = float(text.strip())
    except ValueError:
        return None
    return value if value == value and value >= 0 else None


def _increasing(marks: list[tuple[int, float]]) -> tuple[tuple[int, float], ...]:
    """The marks with the time fraction never going back (a repeated or
    rounded mark keeps the largest so far)."""
    out: list[tuple[int, float]] = []
    best = 0.0
    for line, fraction in marks:
        best = max(best, fraction)
        if out and out[-1][0] == line:
            out[-1] = (line, best)
        else:
            out.append((line, best))
    return tuple(out)


@dataclass(frozen=True)
class Estimate:
    percent: float              # of the estimated time (of the lines, without an estimate)
    eta_s: float | None
    layer: int                  # 1-based; 0 before the first layer
    layers: int
    lines_done: int
    lines_total: int


class EtaTracker:
    """(lines confirmed, seconds elapsed) -> :class:`Estimate` for one print.

    ``time_scale``: real seconds per estimated second (a virtual printer's
    ``virtual_time_scale``; 1 for a real printer).
    """

    PRIOR = 0.05        # the estimate's weight, as a fraction of its total

    def __init__(self, marks: TimeMarks, time_scale: float = 1.0):
        self.marks = marks
        self.time_scale = time_scale
        self._print_start: tuple[float, float] | None = None    # (elapsed, estimated done)

    def update(self, lines_done: int, elapsed_s: float, lines_total: int | None = None
               ) -> Estimate:
        m = self.marks
        total_lines = lines_total if lines_total else m.commands
        line_fraction = min(lines_done / total_lines, 1.0) if total_lines else 0.0
        fraction = m.time_fraction(lines_done)
        layer = m.layer_at(lines_done)
        if fraction is None or not m.total_s:
            eta = (elapsed_s / line_fraction * (1.0 - line_fraction)
                   if line_fraction > 0 else None)
            return Estimate(100.0 * line_fraction, eta, layer, len(m.layers), lines_done,
                            total_lines)
        expected_s = m.total_s * self.time_scale
        done_s = fraction * expected_s
        left_s = expected_s - done_s
        if done_s <= 0:
            eta = left_s            # homing and heating: not in the estimate
        else:
            if self._print_start is None:
                self._print_start = (elapsed_s, done_s)
            t0, d0 = self._print_start
            prior = self.PRIOR * expected_s
            rate = ((elapsed_s - t0) + prior) / ((done_s - d0) + prior) if prior > 0 else 1.0
            eta = left_s * min(max(rate, 0.1), 10.0)
        return Estimate(100.0 * fraction, max(eta, 0.0), layer, len(m.layers), lines_done,
                        total_lines)


class StepReporter:
    """Says when a progress line is due: once for each ``step_percent`` crossed."""

    def __init__(self, step_percent: float = 10.0):
        self.step_percent = step_percent
        self._passed = 0

    def due(self, percent: float) -> bool:
        if self.step_percent <= 0:
            return False
        steps = int(min(percent, 100.0) // self.step_percent + 1e-9)
        if steps > self._passed and percent < 100.0:
            self._passed = steps
            return True
        return False


def duration(seconds: float | None) -> str:
    """``h:mm:ss`` or ``m:ss``; ``?`` when unknown."""
    if seconds is None:
        return "?"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def progress_line(e: Estimate) -> str:
    """``'40 % (layer 34/84), 9:05 left'``."""
    layer = f" (layer {e.layer}/{e.layers})" if e.layers else ""
    return f"{e.percent:.0f} %{layer}, {duration(e.eta_s)} left"


def progress_bar(e: Estimate, width: int = 30) -> str:
    """``'[############------------------]  40 % layer 34/84  9:05 left'``."""
    filled = int(round(width * min(max(e.percent, 0.0), 100.0) / 100.0))
    layer = f"  layer {e.layer}/{e.layers}" if e.layers else ""
    return (f"[{'#' * filled}{'-' * (width - filled)}] {e.percent:3.0f} %{layer}  "
            f"{duration(e.eta_s)} left")


def stage_text(report: dict) -> str:
    """A slicing's progress (:meth:`gcode.progress.StageProgress.as_dict`) for a
    person: ``'toolpaths 43 %, 0:05 left'``, ``'optimizing'`` (a stage with no
    fraction, no ETA yet)."""
    text = report["stage"]
    if report.get("fraction") is not None:
        text += f" {100 * report['fraction']:.0f} %"
    if report.get("eta_s") is not None:
        text += f", {duration(report['eta_s'])} left"
    return text
