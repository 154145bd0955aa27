"""Hatching: parallel lines clipped to a region (a numpy scanline fill), in zigzag order."""

from __future__ import annotations

import math

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry.base import BaseGeometry

from gcode.geometry import polygons_of
from gcode.tolerances import ZERO_LENGTH_MM


def _rotate(points: np.ndarray, angle_rad: float) -> np.ndarray:
    """(n, 2) points rotated counter-clockwise by ``angle_rad`` about the origin."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return points @ np.array([[c, s], [-s, c]])


def _polygon_edges(region: BaseGeometry) -> np.ndarray:
    """All ring edges of a (multi)polygon: (e, 4) float (x0, y0, x1, y1)."""
    rings = shapely.get_rings(np.array(polygons_of(region), dtype=object)) if region is not None \
        else np.empty(0, dtype=object)
    if len(rings) == 0:
        return np.zeros((0, 4))
    coords, ring_id = shapely.get_coordinates(rings, return_index=True)
    same = ring_id[1:] == ring_id[:-1]
    return np.hstack([coords[:-1][same], coords[1:][same]])


def hatch(region: BaseGeometry, spacing_mm: float, angle_rad: float,
          phase_mm: float = 0.0, min_length_mm: float = ZERO_LENGTH_MM) -> list[np.ndarray]:
    """Parallel lines at ``angle_rad`` clipped to ``region``, in zigzag order.

    Lines sit at ``phase_mm + k * spacing_mm`` across their direction,
    anchored to the bed origin so that the same lines recur on every layer.
    Scanline fill in numpy: every ring edge is crossed with the lines its
    y-range spans (half-open, so a vertex on a line counts once), crossings
    are sorted along each line and paired even-odd. Returns (2, 2) float
    arrays (start, end), in columns that zigzag (see :func:`_chain_order`);
    pieces shorter than ``min_length_mm`` are left out.
    """
    if region is None or region.is_empty or spacing_mm <= 0:
        return []
    edges = _polygon_edges(region)
    if len(edges) == 0:
        return []
    # rotate so that the lines are horizontal
    p0 = _rotate(edges[:, :2], -angle_rad)
    p1 = _rotate(edges[:, 2:], -angle_rad)
    y0, y1 = p0[:, 1], p1[:, 1]
    lo, hi = np.minimum(y0, y1), np.maximum(y0, y1)
    k_lo = np.ceil((lo - phase_mm) / spacing_mm).astype(np.int64)      # first line with y >= lo
    k_hi = np.ceil((hi - phase_mm) / spacing_mm).astype(np.int64)      # first line with y >= hi
    count = np.maximum(k_hi - k_lo, 0)                                 # lines with lo <= y < hi
    total = int(count.sum())
    if total == 0:
        return []
    edge = np.repeat(np.arange(len(edges)), count)
    first = np.repeat(np.cumsum(count) - count, count)
    k = k_lo[edge] + (np.arange(total) - first)
    y = phase_mm + spacing_mm * k
    t = (y - y0[edge]) / (y1[edge] - y0[edge])
    x = p0[edge, 0] + t * (p1[edge, 0] - p0[edge, 0])
    order = np.lexsort((x, k))
    k, x, y = k[order], x[order], y[order]
    # crossings pair up within each line (even-odd rule): (0,1), (2,3), ...
    start_of_line = np.r_[True, k[1:] != k[:-1]]
    line_pos = np.arange(total) - np.maximum.accumulate(np.where(start_of_line, np.arange(total), 0))
    a = np.flatnonzero(line_pos % 2 == 0)
    a = a[a + 1 < total]
    a = a[k[a + 1] == k[a]]
    xa, xb, yk, kk = x[a], x[a + 1], y[a], k[a]
    keep = xb - xa > max(min_length_mm, ZERO_LENGTH_MM)
    xa, xb, yk, kk = xa[keep], xb[keep], yk[keep], kk[keep]
    if len(xa) == 0:
        return []
    order, flip = _chain_order(kk, xa, xb, spacing_mm)
    xa, xb, yk, flip = xa[order], xb[order], yk[order], flip
    start = np.stack([np.where(flip, xb, xa), yk], axis=1)
    end = np.stack([np.where(flip, xa, xb), yk], axis=1)
    seg = np.stack([_rotate(start, angle_rad), _rotate(end, angle_rad)], axis=1)
    return list(seg)


def _chain_order(line: np.ndarray, xa: np.ndarray, xb: np.ndarray,
                 spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Print order for scanline segments (sorted by line, then x): chains, zigzagging.

    A chain is a run of segments on consecutive lines whose x-intervals
    overlap (one column of a concave shape), so within a chain each travel
    is a step to the next line. Chains follow each other nearest-end first.
    Returns the segment order and, per ordered segment, whether it runs
    right to left.
    """
    n = len(line)
    chain_of = np.empty(n, dtype=np.int64)
    chains: list[list[int]] = []
    prev: list[int] = []          # segments of the previous line (indices), by x
    i = 0
    line_list, xa_list, xb_list = line.tolist(), xa.tolist(), xb.tolist()
    while i < n:
        j = i
        while j < n and line_list[j] == line_list[i]:
            j += 1
        current = list(range(i, j))
        usable = prev if prev and line_list[prev[0]] == line_list[i] - 1 else []
        taken = set()
        p = 0
        for c in current:
            while p < len(usable) and xb_list[usable[p]] <= xa_list[c]:
                p += 1
            q = p
            chosen = None
            while q < len(usable) and xa_list[usable[q]] < xb_list[c]:
                if usable[q] not in taken:
                    chosen = usable[q]
                    break
                q += 1
            if chosen is None:
                chain_of[c] = len(chains)
                chains.append([c])
            else:
                taken.add(chosen)
                chain_of[c] = chain_of[chosen]
                chains[chain_of[c]].append(c)
        prev = current
        i = j
    # chains nearest-end first, each run from the end nearer the previous chain's last point
    order: list[int] = []
    flips: list[bool] = []
    remaining = set(range(len(chains)))
    pos = None
    while remaining:
        best, best_d, best_rev = None, None, False
        for c in remaining:
            segs = chains[c]
            if pos is None:
                best = c
                break
            a0 = (xa_list[segs[0]], line_list[segs[0]] * spacing_mm)
            a1 = (xa_list[segs[-1]], line_list[segs[-1]] * spacing_mm)
            for cand, rev in ((a0, False), (a1, True)):
                d = (cand[0] - pos[0]) ** 2 + (cand[1] - pos[1]) ** 2
                if best_d is None or d < best_d:
                    best, best_d, best_rev = c, d, rev
        remaining.discard(best)
        segs = chains[best][::-1] if best_rev else chains[best]
        for m, sidx in enumerate(segs):
            order.append(sidx)
            flips.append(m % 2 == 1)
        last = segs[-1]
        pos = (xb_list[last] if not flips[-1] else xa_list[last], line_list[last] * spacing_mm)
    return np.array(order, dtype=np.int64), np.array(flips, dtype=bool)


def hatch_reference(region: BaseGeometry, spacing_mm: float, angle_rad: float,
                    phase_mm: float = 0.0) -> list[np.ndarray]:
    """:func:`hatch` the slow obvious way (one shapely intersection per line; for tests)."""
    if region is None or region.is_empty:
        return []
    c, s = math.cos(-angle_rad), math.sin(-angle_rad)
    rot = shapely.affinity.affine_transform(region, (c, -s, s, c, 0.0, 0.0))
    minx, miny, maxx, maxy = rot.bounds
    out = []
    for k in range(math.ceil((miny - phase_mm) / spacing_mm),
                   math.floor((maxy - phase_mm) / spacing_mm) + 1):
        y = phase_mm + k * spacing_mm
        cut = rot.intersection(shapely.LineString([(minx - 1, y), (maxx + 1, y)]))
        for part in shapely.get_parts(cut):
            if part.geom_type == "LineString" and part.length > ZERO_LENGTH_MM:
                xy = np.asarray(part.coords)[:, :2]
                out.append(_rotate(np.array([xy[0], xy[-1]]), angle_rad))
    return out
