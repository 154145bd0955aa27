"""Numpy polylines: the rings of a region, and vertices dropped where segments are too short."""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from gcode.geometry import polygons_of
from gcode.tolerances import SAME_POINT_MM


def drop_short_segments(points: np.ndarray, min_length_mm: float, closed: bool) -> np.ndarray:
    """Remove vertices until no segment is shorter than ``min_length_mm``.

    points : (n, 2) float. The first and last vertex stay (for a closed ring
    they are the same point). Each pass drops the far vertex of every short
    segment (the near one for the final segment), never two neighbours at
    once, so the path moves by less than a segment length. Rings that would
    fall below 3 distinct vertices are returned unchanged.
    """
    pts = np.asarray(points, dtype=np.float64)
    if min_length_mm <= 0:
        return pts
    while len(pts) > 2:
        seg = np.hypot(*np.diff(pts, axis=0).T)
        short = seg < min_length_mm
        if not short.any():
            break
        n = len(pts)
        drop = np.zeros(n, dtype=bool)
        idx = np.flatnonzero(short)
        far = idx + 1
        far = np.where(far == n - 1, idx, far)   # last segment: drop its start instead
        far = far[(far > 0) & (far < n - 1)]
        if len(far) == 0:
            break
        drop[far] = True
        drop[1:] &= ~drop[:-1]                   # never two neighbours in one pass
        if closed and n - int(drop.sum()) < 4:
            break
        pts = pts[~drop]
    return pts


def _ring_paths(geom: BaseGeometry) -> list[np.ndarray]:
    """Exterior and interior rings of every polygon, as closed (n, 2) arrays."""
    polys = polygons_of(geom)
    if not polys:
        return []
    rings = shapely.get_rings(np.array(polys, dtype=object))
    xy, ring_id = shapely.get_coordinates(rings, return_index=True)
    return np.split(xy, np.flatnonzero(ring_id[1:] != ring_id[:-1]) + 1)


def _without_close_vertices(points: np.ndarray, eps_mm: float = SAME_POINT_MM) -> np.ndarray:
    """A polyline (n, 2) without vertices closer than ``eps_mm`` to the one before
    (their filament would round to nothing in the G-code); the last point stays."""
    if len(points) < 3:
        return points
    step = np.hypot(*np.diff(points, axis=0).T)
    keep = np.r_[True, step > eps_mm]
    if not keep[-1]:               # the end stays; the kept vertex just before it goes
        before = int(np.flatnonzero(keep)[-1])
        keep[-1] = True
        if before > 0:
            keep[before] = False
    return points[keep]
