"""PrusaSlicer's G-code thumbnail blocks, written and read: pure text and bytes,
no drawing (gcode.thumbnails draws the pictures), so that a reader such as the
dashboard needs no matplotlib::

    ;
    ; thumbnail begin 300x300 12345
    ; iVBORw0KGgoAAAANSUhEUgAA...
    ; thumbnail end
    ;

(``12345`` is the number of base64 characters, lines of at most 78 of them).
"""

from __future__ import annotations

import base64
import binascii
import re
from dataclasses import dataclass

BASE64_LINE_CHARS = 78          # PrusaSlicer's max_row_length


@dataclass(frozen=True)
class Thumbnail:
    """One picture read from a G-code file."""

    width: int
    height: int
    png: bytes


def thumbnail_block(png: bytes, width_px: int, height_px: int) -> list[str]:
    """One picture as PrusaSlicer's comment lines (``;``, begin, data, end, ``;``)."""
    text = base64.b64encode(png).decode("ascii")
    lines = [";", f"; thumbnail begin {width_px}x{height_px} {len(text)}"]
    lines.extend(f"; {text[i:i + BASE64_LINE_CHARS]}"
                 for i in range(0, len(text), BASE64_LINE_CHARS))
    lines.extend(["; thumbnail end", ";"])
    return lines


_BEGIN = re.compile(r";\s*thumbnail begin (\d+)x(\d+) (\d+)\s*$")
_END = re.compile(r";\s*thumbnail end\s*$")


class ThumbnailFormatError(ValueError):
    """A thumbnail block that does not follow the grammar (the message names the line)."""


def read_thumbnails(text: str, strict: bool = True) -> list[Thumbnail]:
    """The PNG pictures in a G-code text, in file order, as :class:`Thumbnail`.

    A block is ``; thumbnail begin WxH LEN``, lines ``; BASE64``, ``; thumbnail
    end``; LEN must equal the base64 text's length and the data must be a PNG
    whose header says W x H. ``strict`` raises :class:`ThumbnailFormatError`
    naming the (1-based) line of a block that breaks this; otherwise such a
    block is skipped, as Moonraker does. Other formats (``thumbnail_JPG``,
    ``thumbnail_QOI``) are not PNG blocks and are passed over.
    """
    found: list[Thumbnail] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        begin = _BEGIN.match(lines[i])
        i += 1
        if begin is None:
            continue
        start = i
        width, height, length = (int(g) for g in begin.groups())
        data: list[str] = []
        problem = None
        while i < len(lines) and not _END.match(lines[i]):
            line = lines[i]
            if not line.startswith(";") or _BEGIN.match(line):
                problem = f"line {i + 1}: {line[:40]!r} inside a thumbnail block"
                break
            data.append(line[1:].strip())
            i += 1
        else:
            if i >= len(lines):
                problem = f"line {start}: thumbnail block without '; thumbnail end'"
        if problem is None:
            i += 1                                   # past the end line
            joined = "".join(data)
            problem = _check_block(joined, width, height, length, start)
        if problem is not None:
            if strict:
                raise ThumbnailFormatError(problem)
            continue
        found.append(Thumbnail(width, height, base64.b64decode(joined)))
    return found


def _check_block(joined: str, width: int, height: int, length: int, line: int) -> str | None:
    if len(joined) != length:
        return f"line {line}: thumbnail says {length} base64 characters, holds {len(joined)}"
    try:
        png = base64.b64decode(joined, validate=True)
    except (binascii.Error, ValueError):
        return f"line {line}: thumbnail data is not base64"
    size = png_size(png)
    if size is None:
        return f"line {line}: thumbnail data is not a PNG"
    if size != (width, height):
        return (f"line {line}: thumbnail says {width}x{height}, its PNG is "
                f"{size[0]}x{size[1]}")
    return None


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk; None when ``data`` is not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
