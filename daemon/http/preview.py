"""A job's layer preview: its model sliced again at the direction and layer
height its G-code was made with, as :mod:`gcode.svg_export`'s SVG (one
``<g class="layer">`` per layer; the dashboard shows one at a time).

Slicing to contours is the pipeline's cheap part (no optimizer, toolpaths or
G-code); the SVG is made once per job, on first request, and kept in the
job's work folder.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import BinaryIO

from gcode.mesh import load_mesh
from gcode.slicer import place_mesh, plan_for, slice_mesh, solid_for_slicing
from gcode.svg_export import svg_document


def model_svg(model_path: str | os.PathLike, config, direction, layer_height_mm: float,
              model_file: BinaryIO | None = None) -> str:
    """The SVG of ``model_path`` placed with build direction ``direction``
    (model coordinates) and sliced at ``layer_height_mm`` with ``config``'s
    printer and slicer settings; :class:`gcode.errors.InputError` for a model
    that cannot be read. With ``model_file`` (the model, opened), the model
    is read from it and ``model_path`` only names it."""
    data = None
    if model_file is not None:
        data = model_file.read(int(config.mesh.max_file_size_mb * 1048576) + 1)
    mesh = load_mesh(model_path, config.mesh, data=data)
    solid = solid_for_slicing(mesh, config.slicer)
    placed = place_mesh(solid, tuple(float(v) for v in direction), config.printer)
    plan = plan_for(placed, float(layer_height_mm), config.printer, config.slicer)
    return svg_document(slice_mesh(placed, plan, config.slicer))


def cached_svg(cache: Path, model_path: str | os.PathLike, config, direction,
               layer_height_mm: float, model_file: BinaryIO | None = None) -> str:
    """:func:`model_svg`, kept in ``cache`` (written whole, then renamed)."""
    cache = Path(cache)
    if cache.is_file():
        return cache.read_text(encoding="utf-8")
    text = model_svg(model_path, config, direction, layer_height_mm, model_file)
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_name(cache.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, cache)
    return text
