"""Walls: each island's loops by inward offsets, and thin walls (a line along a part narrower
than one line, its width carrying the part's area)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.ops
from shapely.errors import GEOSException
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from gcode.geometry import polygons_of, resolved
from gcode.settings import ToolpathSettings
from gcode.tolerances import DOT_LENGTH_MM
from gcode.toolpaths.layer import (_LANE_TOL_MM, _QUAD_SEGS, _floating, _grid_of, _LayerGeometry,
                                   _on_grid)
from gcode.toolpaths.polylines import _ring_paths, drop_short_segments

_STRIP_FILL = 0.6       # a thin piece filling less of its bounding rectangle is bent, not a strip


@dataclass
class _IslandWalls:
    island: Polygon
    loops: list[list[np.ndarray]]   # loops[k] = rings at depth k (0 = outer wall)
    thin: list[tuple[np.ndarray, float]]  # (points, width) single lines
    inside: BaseGeometry            # inside of the innermost wall (infill area)
    lost_mm2: float


def _walls_and_inside(layer: _LayerGeometry, settings: ToolpathSettings,
                      min_width: float = 0.0) -> list[_IslandWalls]:
    """Per island of the layer's region: wall loops, thin walls, the inside of the
    walls. In floating precision; on a GEOS failure again on the layer's grid."""
    try:
        return _walls_of(dataclasses.replace(layer, region=_floating(layer.region)), settings,
                         min_width)
    except GEOSException:
        grid = _grid_of(layer)
        if grid <= 0:
            raise
        return _walls_of(dataclasses.replace(layer, region=_on_grid(layer.region, grid)),
                         settings, min_width)


def _walls_of(layer: _LayerGeometry, settings: ToolpathSettings,
              min_width: float) -> list[_IslandWalls]:
    s = layer.spacing_mm
    h = layer.z_top_mm - layer.z_bottom_mm
    n = settings.perimeters
    res = settings.resolution_mm
    out = []
    for island in polygons_of(layer.region):
        loops: list[list[np.ndarray]] = []
        thin: list[tuple[np.ndarray, float]] = []
        lost = 0.0
        first_centre = None
        for k in range(n):
            # offsets come back with a vertex or more per arc of every corner (half of
            # a skin's segments were under 0.015 mm): simplified to the resolution like
            # the region, for the paths and for every overlay made on them
            centre = resolved(island.buffer(-(s / 2 + k * s), quad_segs=_QUAD_SEGS), res)
            if k == 0:
                first_centre = centre
            rings = [drop_short_segments(r, res, closed=True) for r in _ring_paths(centre)]
            if not rings:
                break
            loops.append(rings)
        inside = resolved(island.buffer(-n * s, quad_segs=_QUAD_SEGS), res) if n else island
        if n:
            # What the walls do not reach: thinner than a line at the surface, or
            # gaps between loops that vanished. Strips of the first loop's band
            # the loop never covers become thin walls.
            covered = first_centre.buffer(s / 2, quad_segs=_QUAD_SEGS)
            missing = island.area - covered.area
            gap = island.difference(covered) if missing > 0.25 * s * s else None
            for piece in polygons_of(gap):
                if piece.area < 0.25 * s * s:
                    continue
                line = _centre_line(piece, h, min_width, straight_only=True) \
                    if settings.thin_walls else None
                if line is None:
                    lost += piece.area
                else:
                    thin.append(line)
        out.append(_IslandWalls(island=island, loops=loops, thin=thin,
                                inside=inside, lost_mm2=lost))
    return out


def _centre_line(piece: Polygon, height_mm: float, min_width_mm: float = 0.0,
                 straight_only: bool = False) -> tuple[np.ndarray, float] | None:
    """A single line along a thin piece, with the width that carries its area.

    The line is the long axis of the piece's minimum rotated rectangle, or
    (``straight_only``) for a piece that fills less than :data:`_STRIP_FILL` of
    that rectangle, its mid-curve (:func:`_ribbon_centre`; None when the piece
    is no simple ribbon). The line's flow spacing is area / length (width =
    that + h (1 - pi/4)), so the extruded volume equals the piece's area times
    the layer height. A line that would be narrower than ``min_width_mm`` is
    shortened about its middle until it has that width (the same volume); None
    when even that leaves less than a dot as long as it is wide.
    """
    rect = piece.minimum_rotated_rectangle
    if rect.geom_type != "Polygon":
        return None
    if straight_only and piece.area < _STRIP_FILL * rect.area:
        line = _ribbon_centre(piece)
        if line is None:
            return None
    else:
        c = np.asarray(rect.exterior.coords)[:4, :2]
        e1, e2 = c[1] - c[0], c[2] - c[1]
        if np.hypot(*e1) >= np.hypot(*e2):
            line = np.array([(c[0] + c[3]) / 2, (c[1] + c[2]) / 2])
        else:
            line = np.array([(c[0] + c[1]) / 2, (c[3] + c[2]) / 2])
    length = float(np.hypot(*np.diff(line, axis=0).T).sum())
    if length <= DOT_LENGTH_MM:
        return None
    round_ends = height_mm * (1.0 - math.pi / 4.0)
    width = piece.area / length + round_ends
    if width < min_width_mm:
        short = piece.area / (min_width_mm - round_ends)
        if short < min_width_mm:
            return None
        middle = shapely.ops.substring(shapely.LineString(line), (length - short) / 2,
                                       (length + short) / 2)
        line = np.asarray(middle.coords)[:, :2]
        width = min_width_mm
    return line, width


def _ribbon_centre(piece: Polygon, step_mm: float = 0.5, lines: int = 1) -> np.ndarray | None:
    """Lines along a ribbon-like piece (a curved band without holes): its outline
    split at its two farthest-apart vertices into two sides, both sampled at the
    same fractions of their length; line k runs at ``(k + 1/2) / lines`` of the
    way from one side to the other, the lines joined end to end into one
    serpentine. None when the piece has holes or a line leaves the piece."""
    if len(piece.interiors):
        return None
    ring = np.asarray(piece.exterior.coords)[:-1, :2]
    if len(ring) < 4:
        return None
    i = int(np.argmax(((ring - ring[0]) ** 2).sum(axis=1)))
    j = int(np.argmax(((ring - ring[i]) ** 2).sum(axis=1)))
    i, j = min(i, j), max(i, j)
    if j - i < 2 or len(ring) - (j - i) < 2:
        return None
    one = ring[i:j + 1]
    two = np.concatenate([ring[j:], ring[:i + 1]])[::-1]       # also from ring[i] to ring[j]

    def along(side: np.ndarray, t: np.ndarray) -> np.ndarray:
        cum = np.r_[0.0, np.cumsum(np.hypot(*np.diff(side, axis=0).T))]
        d = t * cum[-1]
        return np.stack([np.interp(d, cum, side[:, 0]), np.interp(d, cum, side[:, 1])], axis=1)
    span = float(np.hypot(*(ring[j] - ring[i])))
    t = np.linspace(0.0, 1.0, max(3, int(math.ceil(span / step_mm)) + 1))
    a, b = along(one, t), along(two, t)
    curves = []
    for k in range(lines):
        f = (k + 0.5) / lines
        curve = a + f * (b - a)
        curves.append(curve if k % 2 == 0 else curve[::-1])
    out = np.concatenate(curves)
    if not piece.buffer(_LANE_TOL_MM).covers(shapely.LineString(out)):
        return None
    return out
