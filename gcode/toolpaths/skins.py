"""Skins and bridges: the solid region of each layer (where its skin window lacks material),
narrow solid bands as lines along them, and the plan's bridges cut out of the skin and
printed across their span."""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.errors import GEOSException
from shapely.geometry import MultiPolygon
from shapely.geometry.base import BaseGeometry

from gcode.geometry import polygonal, polygons_of
from gcode.settings import ToolpathSettings
from gcode.tolerances import EQUAL_AREA_REL, NOISE_AREA_MM2, SKIN_THICKNESS_MM
from gcode.toolpaths.hatching import hatch
from gcode.toolpaths.joining import zigzag
from gcode.toolpaths.layer import (_QUAD_SEGS, _SOLID_MAX_GAP, _floating, _grid_of, _LayerGeometry,
                                   _on_grid)
from gcode.toolpaths.walls import _centre_line, _IslandWalls, _ribbon_centre
from gcode.types import Bridge


def _narrow_strips(solid: BaseGeometry, spacing_mm: float, height_mm: float,
                   min_width_mm: float) -> tuple[BaseGeometry, list[tuple[np.ndarray, float]]]:
    """Split a solid area into what is hatched and bands narrower than three line
    spacings (along a steep wall), each printed as one or two lines along
    itself (:func:`_centre_line`, :func:`_ribbon_centre`) whose width carries its
    area, instead of a row of stubs across it. Returns (the rest, [(line, width)])."""
    r = 1.5 * spacing_mm
    wide = solid.buffer(-r, join_style="mitre").buffer(r, join_style="mitre")
    if solid.area - wide.area < 0.5 * spacing_mm * spacing_mm:
        return solid, []               # nothing narrow enough to matter
    narrow = polygonal(solid.difference(wide))
    strips: list[tuple[np.ndarray, float]] = []
    taken = []
    round_ends = height_mm * (1.0 - math.pi / 4.0)
    max_width = 1.5 * spacing_mm + round_ends
    for piece in polygons_of(narrow):
        if piece.area < 0.5 * spacing_mm * spacing_mm:
            continue
        line = _centre_line(piece, height_mm, min_width_mm, straight_only=True)
        if line is not None and line[1] > max_width:
            curve = _ribbon_centre(piece, lines=2)
            line = None
            if curve is not None:
                width = piece.area / float(np.hypot(*np.diff(curve, axis=0).T).sum()) + round_ends
                if min_width_mm <= width <= max_width:
                    line = (curve, width)
        if line is not None:
            strips.append(line)
            taken.append(piece)
    if not taken:
        return solid, []
    return polygonal(solid.difference(shapely.union_all(taken))), strips


def _skin_window(layers: list[_LayerGeometry], i: int, settings: ToolpathSettings):
    """Indices of layers below and above whose absence makes layer i solid,
    and whether the window runs off the bottom or top of the part."""
    n = len(layers)
    t = settings.min_skin_thickness_mm
    below, off_bottom = [], False
    if settings.bottom_layers > 0 or t > 0:
        j = i - 1
        while True:
            gap = layers[i].z_bottom_mm - (layers[j].z_top_mm if j >= 0 else 0.0)
            if not (i - j <= settings.bottom_layers or gap < t - SKIN_THICKNESS_MM):
                break
            if j < 0:
                off_bottom = True
                break
            below.append(j)
            j -= 1
    above, off_top = [], False
    if settings.top_layers > 0 or t > 0:
        j = i + 1
        while True:
            gap = (layers[j].z_bottom_mm if j < n else layers[-1].z_top_mm) - layers[i].z_top_mm
            if not (j - i <= settings.top_layers or gap < t - SKIN_THICKNESS_MM):
                break
            if j >= n:
                off_top = True
                break
            above.append(j)
            j += 1
    return below, above, off_bottom or off_top


def _solid_regions(layers: list[_LayerGeometry], inner: list[list[_IslandWalls]],
                   settings: ToolpathSettings, workers: int = 1,
                   weights=None) -> list[BaseGeometry | None]:
    """Per layer, the part of the inside of the walls that must be solid
    (``None``: all of it): where some layer of the skin window has no material.

    The inside is cut down by each window layer's region in turn (it only
    shrinks, so the overlays stay small); what is left is sparse, the rest solid.
    Each layer's is a function of the layers alone, computed on ``workers``
    processes (:func:`gcode.parallel.layer_map`; a GEOS failure is raised here as
    it would be in one process: the first failing layer's).
    """
    from gcode.parallel import layer_map

    n = len(layers)
    if settings.infill_percent >= 100.0:
        return [None] * n
    for layer in layers:
        shapely.prepare(layer.region)   # containment tests below skip most overlays

    def solid_at(i: int) -> BaseGeometry | None:
        below, above, off = _skin_window(layers, i, settings)
        if off:
            return None
        parts = [w.inside for w in inner[i] if not w.inside.is_empty]
        if not parts:
            return MultiPolygon()
        window = [layers[j].region for j in below + above]
        try:
            return _solid_of(_floating(shapely.union_all(parts) if len(parts) > 1
                                       else parts[0]), window)
        except GEOSException:
            grid = _grid_of(layers[i])
            if grid <= 0:
                raise
            return _solid_of(_on_grid(shapely.union_all(parts), grid),
                             [_on_grid(r, grid) for r in window])

    return list(layer_map(solid_at, n, workers, weights))


def _solid_of(inside: BaseGeometry, window: list[BaseGeometry]) -> BaseGeometry:
    """The part of ``inside`` that some region of ``window`` lacks."""
    covered = inside
    for region in window:
        if shapely.contains(region, covered):
            continue
        covered = covered.intersection(region)
        if covered.is_empty:
            break
    if covered.is_empty:
        return inside
    if abs(covered.area - inside.area) < EQUAL_AREA_REL * max(1.0, inside.area):
        return MultiPolygon()
    return polygonal(inside.difference(covered))


def _bridge_lines(inside: BaseGeometry, solid: BaseGeometry, sparse: BaseGeometry | None,
                  bridges: tuple[Bridge, ...], spacing_mm: float, width_mm: float,
                  resolution_mm: float):
    """Cut each bridge the solid skin meets, grown by two line widths onto its anchors
    (within the island's ``inside``), out of the solid and the sparse areas; returns
    (solid or None, sparse, bridge lines across each bridge's span)."""
    lines: list[np.ndarray] = []
    for bridge in bridges:
        if not shapely.intersects(solid, bridge.region):
            continue
        piece = inside.intersection(bridge.region.buffer(2.0 * width_mm, quad_segs=_QUAD_SEGS))
        if piece.is_empty or piece.area < NOISE_AREA_MM2:
            continue
        lines.extend(zigzag(hatch(piece, spacing_mm, bridge.angle_rad, spacing_mm / 2,
                                  resolution_mm), piece, spacing_mm / 2, 0.0,
                            _SOLID_MAX_GAP * spacing_mm, resolution_mm, route=True))
        solid = polygonal(solid.difference(piece))
        if sparse is not None and not sparse.is_empty:
            sparse = polygonal(sparse.difference(piece))
    if solid.is_empty or solid.area < NOISE_AREA_MM2:
        solid = None
    return solid, sparse, lines
