"""What the dashboard reads from a job's G-code file: its largest thumbnail,
and which layer a printed line belongs to. Pure functions over lines of text.

Thumbnails are PrusaSlicer's format, in the file's comments::

    ; thumbnail begin 300x300 12345
    ; iVBORw0KGgoAAAANSUhEUgAA...
    ; thumbnail end

(``12345`` is the number of base64 characters). Only PNG blocks are taken
(``thumbnail_JPG`` and ``thumbnail_QOI`` blocks are other formats); a block
whose text does not decode to a PNG of the stated length is skipped.
"""

from __future__ import annotations

import base64
import binascii
import bisect
import re
from dataclasses import dataclass
from typing import Iterable

from daemon.link.protocol import clean_command

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_BEGIN = re.compile(r"^;\s*thumbnail begin\s+(\d+)x(\d+)\s+(\d+)\s*$")
_END = re.compile(r"^;\s*thumbnail end\s*$")
LAYER_MARK = ";LAYER_CHANGE"        # slicerd's writer and PrusaSlicer both write it


@dataclass(frozen=True)
class Thumbnail:
    width_px: int
    height_px: int
    png: bytes


def thumbnails(lines: Iterable[str]) -> list[Thumbnail]:
    """Every well-formed PNG thumbnail block, in file order. Reading stops at
    the first layer (thumbnails are in the header)."""
    found: list[Thumbnail] = []
    block: list[str] | None = None
    size = (0, 0, 0)
    for raw in lines:
        line = raw.strip()
        if line.startswith(LAYER_MARK):
            break
        if block is None:
            match = _BEGIN.match(line)
            if match:
                block, size = [], tuple(int(g) for g in match.groups())
            continue
        if _END.match(line):
            text = "".join(block)
            block = None
            if len(text) != size[2]:
                continue
            try:
                png = base64.b64decode(text, validate=True)
            except (binascii.Error, ValueError):
                continue
            if png.startswith(PNG_SIGNATURE):
                found.append(Thumbnail(size[0], size[1], png))
            continue
        if not line.startswith(";"):
            block = None            # a command inside a block: not a thumbnail
            continue
        block.append(line[1:].strip())
    return found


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
