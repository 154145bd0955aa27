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
