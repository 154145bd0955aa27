"""SVG of a :class:`gcode.types.SlicedModel`: every layer's contours.

A file format, kept apart from the geometry in :mod:`gcode.slicer`. One
``<g class="layer">`` per layer carries ``data-index``, ``data-z`` (cut height,
mm), ``data-height`` (layer thickness, mm), ``data-z-bottom`` and ``data-z-top``;
inside it, one ``<polygon>`` per ring with ``data-type="contour"`` (a shell,
counter-clockwise) or ``data-type="hole"`` (clockwise) and ``points`` in bed
coordinates (mm). The document's user unit is 1 mm; an outer group flips Y so
the picture shows the bed from above with Y up, while every number written in
``points`` stays a bed coordinate.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import shapely

from gcode.errors import InputError
from gcode.types import SlicedModel


def _points(coords: np.ndarray) -> str:
    """``(n, 2)`` ring coordinates (closing point dropped) as ``x,y x,y ...``."""
    xy = np.asarray(coords)[:-1, :2]
    flat = np.char.mod("%.4f", xy.ravel()).reshape(-1, 2)
    return " ".join(np.char.add(np.char.add(flat[:, 0], ","), flat[:, 1]))


def svg_document(sliced: SlicedModel, bed_mm: tuple[float, float] | None = None) -> str:
    """The SVG text. ``bed_mm`` = (x, y) sets the view to the whole bed;
    without it the view is the model's footprint plus a 2 mm margin."""
    if bed_mm is not None:
        x0, y0, x1, y1 = 0.0, 0.0, float(bed_mm[0]), float(bed_mm[1])
    else:
        bounds = np.array([layer.region.bounds for layer in sliced.layers
                           if not layer.region.is_empty]).reshape(-1, 4)
        if len(bounds):
            x0, y0 = bounds[:, :2].min(axis=0) - 2.0
            x1, y1 = bounds[:, 2:].max(axis=0) + 2.0
        else:
            x0, y0, x1, y1 = 0.0, 0.0, 1.0, 1.0
    width, height = x1 - x0, y1 - y0
    name = sliced.placed.mesh.name
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.3f}mm" height="{height:.3f}mm" '
        f'viewBox="{x0:.3f} {y0:.3f} {width:.3f} {height:.3f}" data-model={quoteattr(name)} '
        f'data-layers="{len(sliced.layers)}" data-plan={quoteattr(sliced.plan.kind)}>',
        f'<title>{_escape(name)}: {len(sliced.layers)} layers</title>',
        f'<g transform="matrix(1 0 0 -1 0 {y0 + y1:.3f})" fill="none" stroke-width="0.1">',
    ]
    for layer in sliced.layers:
        out.append(f'<g class="layer" id="layer-{layer.index}" data-index="{layer.index}" '
                   f'data-z="{layer.z_cut_mm:.4f}" data-height="{layer.height_mm:.4f}" '
                   f'data-z-bottom="{layer.z_bottom_mm:.4f}" data-z-top="{layer.z_top_mm:.4f}">')
        for polygon in shapely.get_parts(layer.region):
            out.append(f'<polygon data-type="contour" stroke="#1f77b4" '
                       f'points="{_points(polygon.exterior.coords)}"/>')
            for ring in polygon.interiors:
                out.append(f'<polygon data-type="hole" stroke="#d62728" '
                           f'points="{_points(ring.coords)}"/>')
        out.append("</g>")
    out.append("</g>")
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def write_svg(sliced: SlicedModel, path: str | os.PathLike,
              bed_mm: tuple[float, float] | None = None) -> Path:
    """Write :func:`svg_document` to ``path``; an unwritable path is an
    :class:`InputError` naming it."""
    path = Path(path)
    try:
        path.write_text(svg_document(sliced, bed_mm), encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot write SVG: {exc.strerror or exc}") from None
    return path
