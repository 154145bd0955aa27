"""Adhesion: the choice of skirt, brim or none (``adhesion: auto``), and the first layer's loops."""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import Polygon, box
from shapely.geometry.base import BaseGeometry

from gcode.geometry import polygons_of
from gcode.settings import PrinterSettings, ToolpathSettings
from gcode.toolpaths.layer import _QUAD_SEGS, _LayerGeometry
from gcode.toolpaths.polylines import drop_short_segments
from gcode.types import ExtrusionPath, SlicedModel


def choose_adhesion(sliced: SlicedModel, settings: ToolpathSettings,
                    name: str = "") -> tuple[str, str, float, list[str]]:
    """(skirt | brim | none, why, first-layer contact mm^2, warnings).

    ``adhesion: auto`` adds a brim when the part is taller than
    ``auto_brim_height_ratio`` times the diameter of a disc with the area of its
    first-layer contact (a part that stands on little for its height), else a
    skirt. A part that stands on little is reported either way.
    """
    layers = sliced.layers
    contact = float(layers[0].region.area) if layers and layers[0].region is not None else 0.0
    height = float(layers[-1].z_top_mm) if layers else 0.0
    diameter = 2.0 * math.sqrt(contact / math.pi)
    ratio = height / diameter if diameter > 0 else math.inf
    limit = settings.auto_brim_height_ratio
    figures = (f"first-layer contact {contact:.1f} mm^2 (a {diameter:.1f} mm disc) for "
               f"{height:.1f} mm of height: ratio {ratio:.2f}")
    if settings.adhesion == "auto":
        kind = "brim" if ratio > limit else "skirt"
        why = f"auto: {figures} {'>' if kind == 'brim' else '<='} {limit:g}"
    else:
        kind = settings.adhesion
        why = f"toolpaths.adhesion: {kind}"
    warnings = []
    if ratio > limit:
        warnings.append(f"{name}: stands on little: {figures} > {limit:g} "
                        f"(toolpaths.auto_brim_height_ratio); "
                        + ("a brim is added" if kind == "brim" else f"adhesion is {kind}"))
    return kind, why, contact, warnings


def _adhesion(layer: _LayerGeometry, region: BaseGeometry, kind: str, settings: ToolpathSettings,
              printer: PrinterSettings, warnings: list[str]) -> list[ExtrusionPath]:
    """Skirt or brim loops on the first layer around ``region`` (the first
    layer's, or the lowest non-empty one's when the first is empty)."""
    s, w = layer.spacing_mm, layer.width_mm
    speed = min(settings.first_layer_speed_mm_s, settings.print_speed_mm_s)
    if region.is_empty:
        return []
    bed = box(0.0, 0.0, printer.bed_x_mm, printer.bed_y_mm)
    rings: list[np.ndarray] = []
    if kind == "skirt":
        hull = region.convex_hull
        for k in reversed(range(settings.skirt_loops)):
            loop = hull.buffer(settings.skirt_distance_mm + s / 2 + k * s, quad_segs=_QUAD_SEGS)
            rings.append(np.asarray(loop.exterior.coords)[:, :2])
    else:
        outline = shapely.union_all([Polygon(p.exterior) for p in polygons_of(region)])
        if settings.resolution_mm > 0:     # loops simplified to the resolution anyway
            outline = shapely.simplify(outline, settings.resolution_mm, preserve_topology=True)
        count = max(1, int(math.ceil(settings.brim_width_mm / s)))
        for k in reversed(range(count)):
            loop = outline.buffer(s / 2 + k * s, quad_segs=_QUAD_SEGS)
            for poly in polygons_of(loop):
                rings.append(np.asarray(poly.exterior.coords)[:, :2])
    out = []
    dropped = 0
    for ring in rings:
        if not bed.covers(shapely.linestrings(ring)):
            dropped += 1
            continue
        ring = drop_short_segments(ring, settings.resolution_mm, closed=True)
        out.append(ExtrusionPath(kind, ring, w, speed))
    if dropped:
        warnings.append(f"{dropped} {kind} loop(s) would leave the bed and were left out")
    return out


def _adhesion_around(layers: list[_LayerGeometry], layer: _LayerGeometry,
                     support_area: BaseGeometry, kind: str, settings: ToolpathSettings,
                     printer: PrinterSettings, warnings: list[str]) -> list[ExtrusionPath]:
    """The first layer's skirt or brim (:func:`_adhesion`) around the lowest non-empty
    layer's region: a skirt goes round the support too; a brim holds the part itself."""
    base = next((g for g in layers if not g.region.is_empty), layer)
    outline = base.region if support_area.is_empty or kind == "brim" else \
        shapely.union(base.region, support_area.convex_hull)
    return _adhesion(layer, outline, kind, settings, printer, warnings)
