"""What the dashboard reads from a job's G-code file: its largest thumbnail,
and which layer a printed line belongs to. Pure functions over lines of text.

Thumbnails are PrusaSlicer's format (gcode.thumbnail_format, which reads them
without matplotlib). Only PNG blocks are taken (``thumbnail_JPG`` and
``thumbnail_QOI`` blocks are other formats); a broken block is skipped.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Iterable

from daemon.link.protocol import clean_command
from gcode.thumbnail_format import read_thumbnails

LAYER_MARK = ";LAYER_CHANGE"        # slicerd's writer and PrusaSlicer both write it


@dataclass(frozen=True)
class Thumbnail:
    width_px: int
    height_px: int
    png: bytes


def thumbnails(lines: Iterable[str]) -> list[Thumbnail]:
    """Every well-formed PNG thumbnail block, in file order
    (:func:`gcode.thumbnail_format.read_thumbnails`, broken blocks skipped).
    Reading stops at the first layer (thumbnails are in the header)."""
    header: list[str] = []
    for raw in lines:
        line = raw.strip()
        if line.startswith(LAYER_MARK):
            break
        header.append(line)
    return [Thumbnail(t.width, t.height, t.png)
            for t in read_thumbnails("\n".join(header), strict=False)]


def largest_thumbnail(lines: Iterable[str]) -> Thumbnail | None:
    """The thumbnail with the most pixels (the first of equals), or None."""
    best = None
    for thumb in thumbnails(lines):
        if best is None or thumb.width_px * thumb.height_px > best.width_px * best.height_px:
            best = thumb
    return best


@dataclass(frozen=True)
class LayerIndex:
    """``starts[i]``: how many commands (the lines the host sends: comments and
    blanks dropped) come before layer ``i + 1`` begins."""

    starts: tuple[int, ...]
    commands: int

    @property
    def layers(self) -> int:
        return len(self.starts)

    def layer_at(self, commands_done: int) -> int | None:
        """The layer (1-based) the printer is on after ``commands_done``
        commands; None for a file without layer marks or before the first."""
        if not self.starts or commands_done < self.starts[0]:
            return None
        return bisect.bisect_right(self.starts, commands_done)


def layer_index(lines: Iterable[str]) -> LayerIndex:
    starts = []
    commands = 0
    for raw in lines:
        if raw.lstrip().startswith(LAYER_MARK):
            starts.append(commands)
        elif clean_command(raw):
            commands += 1
    return LayerIndex(tuple(starts), commands)


@dataclass(frozen=True)
class LayerMoves:
    """One layer's moves in the XY plane: ``segments`` are ``(x0, y0, x1, y1,
    command, extruding)``, ``command`` the move's index among the file's
    commands (as :class:`LayerIndex` counts them), so that what the printer has
    done (``lines_done``) splits them."""

    layer: int
    layers: int
    segments: tuple[tuple[float, float, float, float, int, bool], ...]


_MOVES = ("G0", "G1", "G2", "G3")


def layer_moves(lines: Iterable[str], layer: int, max_segments: int = 50000) -> LayerMoves:
    """The moves of layer ``layer`` (1-based) of a G-code file, its position
    followed through ``G90``/``G91``, ``G92``, ``G28`` and ``M82``/``M83`` from the
    start (arcs drawn as their chords); at most ``max_segments`` of them."""
    from daemon.link.planner import Position
    from daemon.link.protocol import command_words

    lines = iter(lines)
    pos = Position()            # the printer's modal state, as the virtual printer keeps it
    axes = pos.axes
    current = 0
    commands = 0
    segments: list[tuple[float, float, float, float, int, bool]] = []
    for raw in lines:
        if raw.lstrip().startswith(LAYER_MARK):
            current += 1
            continue
        text = clean_command(raw)
        if not text:
            continue
        index = commands
        commands += 1
        code, words = command_words(text)
        if pos.apply(code, words):
            pass
        elif code in _MOVES:
            x, y, e = axes["X"], axes["Y"], axes["E"]
            pos.move(words)
            nx, ny = axes["X"], axes["Y"]
            if current == layer and (nx, ny) != (x, y) and len(segments) < max_segments:
                segments.append((round(x, 3), round(y, 3), round(nx, 3), round(ny, 3), index,
                                 axes["E"] > e))
        if current > layer:
            break
    total = current
    for raw in lines:       # the rest of the file: how many layers there are
        if raw.lstrip().startswith(LAYER_MARK):
            total += 1
    return LayerMoves(layer, total, tuple(segments))
