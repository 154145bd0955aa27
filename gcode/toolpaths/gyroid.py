"""Gyroid sparse infill: the layer's section of the surface
``sin X cos Y + sin Y cos Z + sin Z cos X = 0`` (X, Y, Z = x, y, z in mm / ``scale``),
anchored to the bed origin so the layers' curves make one surface.

At a height Z the section is two families of wavy curves, solved in closed form: where
``|cos Z| >= |sin Z|`` as ``Y(X) = phi(X) +- acos(-sin Z cos X / R(X))`` with
``R cos(Y - phi) = -sin Z cos X``, ``R = sqrt(sin^2 X + cos^2 Z)``, ``phi = atan2(cos Z,
sin X)`` (a solution exists for every X there), and elsewhere the same with the roles of X
and Y swapped; each repeats every ``2 pi`` across. The scale follows the density: the
curves' length per area times the line spacing is the density, with the length per area of
the unit gyroid averaged over Z (:data:`LENGTH_PER_AREA`, a period's curves measured once at
import).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from gcode.tolerances import ZERO_LENGTH_MM, ZERO_NORM

_SAMPLES_PER_PERIOD = 48     # points per 2 pi along a curve (a chord error under 0.2 % of it)


def _branches(t: np.ndarray, z: float, swapped: bool) -> tuple[np.ndarray, np.ndarray]:
    """The two curves' cross coordinate at the along coordinates ``t`` (unit gyroid)."""
    if not swapped:           # Y(X): sin X cos Y + cos Z sin Y = -sin Z cos X
        a, b, c = np.sin(t), math.cos(z), -math.sin(z) * np.cos(t)
    else:                     # X(Y): sin Z cos X + cos Y sin X = -sin Y cos Z
        a, b, c = math.sin(z), np.cos(t), -np.sin(t) * math.cos(z)
    r = np.hypot(a, b)
    phi = np.arctan2(b, a)
    half = np.arccos(np.clip(c / np.maximum(r, ZERO_NORM), -1.0, 1.0))
    return phi + half, phi - half


def unit_curves(z: float, lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    """The section at height ``z`` of the unit gyroid over the box ``lo``..``hi`` (unit
    coordinates) as (n, 2) polylines, a little beyond the box."""
    swapped = abs(math.sin(z)) > abs(math.cos(z))
    along, across = (1, 0) if swapped else (0, 1)
    step = 2.0 * math.pi / _SAMPLES_PER_PERIOD
    t = np.arange(math.floor(lo[along] / step) - 1, math.ceil(hi[along] / step) + 2) * step
    curves = []
    for branch in _branches(t, z, swapped):
        # the branch is continuous in t; its copies every 2 pi across cover the box
        m_lo = math.floor((lo[across] - branch.max()) / (2 * math.pi))
        m_hi = math.ceil((hi[across] - branch.min()) / (2 * math.pi))
        for m in range(m_lo, m_hi + 1):
            pts = np.empty((len(t), 2))
            pts[:, along] = t
            pts[:, across] = branch + 2 * math.pi * m
            curves.append(pts)
    return curves


@functools.cache
def length_per_area() -> float:
    """The unit gyroid's section length per unit area, averaged over a period of Z."""
    lo, hi = np.zeros(2), np.full(2, 2 * math.pi)
    box = shapely.box(0.0, 0.0, 2 * math.pi, 2 * math.pi)
    total = 0.0
    zs = (np.arange(32) + 0.5) * (2 * math.pi / 32)
    for z in zs:
        lines = shapely.multilinestrings([shapely.linestrings(c) for c in unit_curves(z, lo, hi)])
        total += shapely.intersection(lines, box).length
    return total / len(zs) / box.area


def gyroid_lines(region: BaseGeometry, spacing_mm: float, density: float, z_mm: float,
                 min_length_mm: float) -> list[np.ndarray]:
    """The gyroid's lines at height ``z_mm`` clipped to ``region`` (bed XY, mm): (n, 2)
    polylines whose length times ``spacing_mm`` is ``density`` of the area (on average
    over the layers), pieces shorter than ``min_length_mm`` left out."""
    if region is None or region.is_empty or density <= 0:
        return []
    scale = length_per_area() * spacing_mm / density      # mm per unit
    x0, y0, x1, y1 = region.bounds
    lo, hi = np.array([x0, y0]) / scale, np.array([x1, y1]) / scale
    curves = unit_curves(z_mm / scale, lo, hi)
    lines = shapely.linestrings(np.concatenate(curves) * scale,
                                indices=np.repeat(np.arange(len(curves)),
                                                  [len(c) for c in curves]))
    shapely.prepare(region)
    clipped = shapely.intersection(lines[shapely.intersects(region, lines)], region)
    out = []
    for geom in clipped:
        for part in shapely.get_parts(geom):
            if part.geom_type == "LineString" and part.length >= max(min_length_mm, ZERO_LENGTH_MM):
                out.append(_straight_ends(np.asarray(part.coords)[:, :2], spacing_mm))
    return out


def _straight_ends(line: np.ndarray, end_mm: float) -> np.ndarray:
    """``line`` without its inner vertices within ``end_mm`` (along it) of either end, so
    each end is one segment across the lane half a spacing inside the boundary (where the
    joins of :func:`gcode.toolpaths.joining.join_ordered` cut it)."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    keep = (arc >= end_mm) & (arc <= arc[-1] - end_mm)
    keep[0] = keep[-1] = True
    return line[keep]

