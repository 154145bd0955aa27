"""Ordering: islands nearest-first and, in each, walls (started at their seams,
:mod:`.seams`), thin walls, bridges, skin and sparse infill as nearest-neighbour tours
improved by 2-opt (the joins of :mod:`.joining` applied to the tour)."""

from __future__ import annotations

import math

import numpy as np

from gcode.tolerances import COLLINEAR_MM, TOUR_GAIN_MM
from gcode.toolpaths.infill import _Island
from gcode.toolpaths.joining import join_adjacent, join_ordered, merge_stubs
from gcode.toolpaths.seams import SeamPlacer
from gcode.types import ExtrusionPath

_MIN_LINE_MM = 0.2      # a joined sparse line keeps at least this much of itself


def order_polylines(lines: list[np.ndarray], position, max_passes: int = 8,
                    return_order: bool = False):
    """Print order and direction for open polylines ((n_i, 2) arrays), starting at ``position``.

    A nearest-neighbour tour (either end of any line next), improved by 2-opt:
    reversing a run of the tour (its order and every line's direction) where
    that shortens the two travels at its ends, until no reversal helps or
    ``max_passes`` passes are done. Returns the lines, some reversed (with
    ``return_order``: the order, and per place whether that line runs reversed).
    """
    n = len(lines)
    if n == 0:
        return ([], []) if return_order else []
    pos = np.asarray(position, dtype=np.float64)
    heads = np.array([line[0] for line in lines], dtype=np.float64)
    tails = np.array([line[-1] for line in lines], dtype=np.float64)
    # nearest neighbour
    left = np.ones(n, dtype=bool)
    order = np.empty(n, dtype=np.int64)
    flip = np.empty(n, dtype=bool)
    here = pos
    for k in range(n):
        dh = ((heads - here) ** 2).sum(axis=1)
        dt = ((tails - here) ** 2).sum(axis=1)
        d = np.minimum(dh, dt)
        d[~left] = np.inf
        j = int(np.argmin(d))
        left[j] = False
        order[k], flip[k] = j, dt[j] < dh[j]
        here = heads[j] if flip[k] else tails[j]
    if n > 2:
        order, flip = _two_opt(heads, tails, order, flip, pos, max_passes)
    if return_order:
        return order.tolist(), flip.tolist()
    return [lines[j][::-1] if f else lines[j] for j, f in zip(order.tolist(), flip.tolist())]


def monotonic_order(lines: list[np.ndarray], angle_rad: float, spacing_mm: float,
                    position) -> tuple[list[int], list[bool]]:
    """Print order and direction (as :func:`order_polylines` with ``return_order``) for solid
    lines hatched at ``angle_rad`` and ``spacing_mm`` (zigzags, strips) so that the fill is
    monotonic (PrusaSlicer's ``monotonic``): of two lines on neighbouring scanlines that
    overlap along them, the one lower across the lines is printed first, and every zigzag
    runs upwards. Among the pieces free to go next, the one starting nearest the nozzle goes;
    a cycle (a spiral) is broken at the lowest piece left."""
    n = len(lines)
    if n == 0:
        return [], []
    d = np.array([math.cos(angle_rad), math.sin(angle_rad)])
    normal = np.array([-d[1], d[0]])
    rows = []                            # (scanline, u from, u to, piece) of every hatch line
    lowest = np.empty(n)
    flip = np.zeros(n, dtype=bool)
    for i, line in enumerate(lines):
        v, u = line @ normal, line @ d
        flip[i] = v[-1] < v[0] - COLLINEAR_MM
        lowest[i] = v.min()
        along = np.flatnonzero((np.abs(np.diff(v)) <= COLLINEAR_MM) & (np.abs(np.diff(u)) > 0))
        for j in along.tolist():
            rows.append((int(round(v[j] / spacing_mm - 0.5)), min(u[j], u[j + 1]),
                         max(u[j], u[j + 1]), i))
    after: list[set] = [set() for _ in range(n)]
    indegree = np.zeros(n, dtype=np.int64)
    by_line: dict[int, list] = {}
    for row in rows:
        by_line.setdefault(row[0], []).append(row)
    for k, here in by_line.items():
        for _, a0, a1, i in here:
            for _, b0, b1, j in by_line.get(k + 1, ()):
                if i != j and min(a1, b1) - max(a0, b0) > COLLINEAR_MM and j not in after[i]:
                    after[i].add(j)
                    indegree[j] += 1
    starts = np.array([line[-1] if f else line[0] for line, f in zip(lines, flip)])
    ends = np.array([line[0] if f else line[-1] for line, f in zip(lines, flip)])
    left = np.ones(n, dtype=bool)
    here = np.asarray(position, dtype=np.float64)
    order: list[int] = []
    for _ in range(n):
        free = left & (indegree == 0)
        if free.any():
            cand = np.flatnonzero(free)
            i = int(cand[np.argmin(((starts[cand] - here) ** 2).sum(axis=1))])
        else:
            cand = np.flatnonzero(left)
            i = int(cand[np.argmin(lowest[cand])])
        left[i] = False
        order.append(i)
        for j in after[i]:
            indegree[j] -= 1
        here = ends[i]
    return order, [bool(flip[i]) for i in order]


def _two_opt(heads: np.ndarray, tails: np.ndarray, order: np.ndarray, flip: np.ndarray,
             pos: np.ndarray, max_passes: int) -> tuple[np.ndarray, np.ndarray]:
    """2-opt on an open tour of oriented lines that starts at ``pos`` (see order_polylines)."""
    n = len(order)

    def ends_of(order, flip):
        start = np.where(flip[:, None], tails[order], heads[order])   # where each line begins
        end = np.where(flip[:, None], heads[order], tails[order])     # ... and ends
        before = np.concatenate([pos[None, :], end[:-1]])             # where it is entered from
        return start, end, before

    start, end, before = ends_of(order, flip)
    for _ in range(max_passes):
        improved = False
        for i in range(n - 1):
            # reversing tour[i..j] turns the travels before[i] -> start[i] and
            # end[j] -> start[j+1] into before[i] -> end[j] and start[i] -> start[j+1]
            e = end[i + 1:]
            nxt = start[i + 2:]
            old = np.empty(n - i - 1)
            new = np.empty(n - i - 1)
            old[:-1] = np.hypot(nxt[:, 0] - e[:-1, 0], nxt[:, 1] - e[:-1, 1])
            new[:-1] = np.hypot(nxt[:, 0] - start[i, 0], nxt[:, 1] - start[i, 1])
            old[-1] = new[-1] = 0.0
            old += math.hypot(start[i, 0] - before[i, 0], start[i, 1] - before[i, 1])
            new += np.hypot(e[:, 0] - before[i, 0], e[:, 1] - before[i, 1])
            gain = old - new
            k = int(np.argmax(gain))
            if gain[k] > TOUR_GAIN_MM:
                j = i + 1 + k
                order[i:j + 1] = order[i:j + 1][::-1].copy()
                flip[i:j + 1] = ~flip[i:j + 1][::-1]
                start, end, before = ends_of(order, flip)
                improved = True
        if not improved:
            break
    return order, flip


def _order_islands(islands: list[_Island], position, wall_order: str,
                   seams: SeamPlacer) -> list[ExtrusionPath]:
    """Islands nearest-first; in each: walls (each loop started at its seam, ``seams``),
    thin walls, solid then sparse infill."""
    pos = np.asarray(position, dtype=np.float64)
    remaining = list(islands)
    paths: list[ExtrusionPath] = []
    while remaining:
        k = int(np.argmin([((isl.start_hint - pos) ** 2).sum() for isl in remaining]))
        isl = remaining.pop(k)
        depths = list(range(len(isl.walls)))
        order = reversed(depths) if wall_order == "inner_first" else depths
        outer = list(isl.walls[0]) if isl.walls and seams.mode != "nearest" else []
        outer_seams = seams.outer_seams(outer)
        for depth in order:
            rings = list(isl.walls[depth])
            kind = "wall-outer" if depth == 0 else "wall-inner"
            while rings:
                j = int(np.argmin([((r[:-1] - pos) ** 2).sum(axis=1).min() for r in rings]))
                ring = rings.pop(j)
                seam = None
                if depth == 0 and outer:
                    seam = outer_seams[next(n for n, r in enumerate(outer) if r is ring)]
                ring = seams.start(ring, pos, seam)
                paths.append(ExtrusionPath(kind, ring, isl.width_mm, isl.speeds[kind]))
                pos = ring[-1]
        order, flip = order_polylines([line for line, _ in isl.thin], pos, return_order=True)
        for j, f in zip(order, flip):
            line, width = isl.thin[j]
            line = line[::-1] if f else line
            paths.append(ExtrusionPath("thin-wall", line, width, isl.speeds["thin-wall"]))
            pos = line[-1]
        bridge = order_polylines(isl.bridge_lines, pos)
        bridge, bridge_widths = merge_stubs(bridge, [isl.bridge_width_mm] * len(bridge),
                                            isl.bridge_width_mm, isl.spacing_mm, isl.height_mm,
                                            isl.min_width_mm)
        for seg, width in zip(bridge, bridge_widths):
            paths.append(ExtrusionPath("bridge", seg, width, isl.speeds["bridge"]))
            pos = seg[-1]
        # skin: zigzags and narrow strips (each its own width) in one tour
        lines = isl.solid_lines + [line for line, _ in isl.solid_strips]
        widths = [isl.width_mm] * len(isl.solid_lines) + [w for _, w in isl.solid_strips]
        if isl.monotonic:
            order, flip = monotonic_order(lines, isl.solid_angle_rad, isl.spacing_mm, pos)
        else:
            order, flip = order_polylines(lines, pos, return_order=True)
        ordered = [lines[j][::-1] if f else lines[j] for j, f in zip(order, flip)]
        widths = [widths[j] for j in order]
        if isl.solid_lanes is not None:
            ordered, widths = join_adjacent(ordered, widths, isl.width_mm, isl.solid_lanes,
                                            isl.spacing_mm / 2, isl.spacing_mm,
                                            isl.solid_overlap_mm, isl.resolution_mm)
        ordered, widths = merge_stubs(ordered, widths, isl.width_mm, isl.spacing_mm,
                                      isl.height_mm, isl.min_width_mm)
        for seg, width in zip(ordered, widths):
            paths.append(ExtrusionPath("skin", seg, width, isl.speeds["skin"]))
            pos = seg[-1]
        lines = order_polylines(isl.sparse_lines, pos)
        if isl.sparse_lanes is not None:
            lines = join_ordered(lines, isl.sparse_lanes, isl.sparse_join_mm, _MIN_LINE_MM)
        for seg in lines:
            paths.append(ExtrusionPath("infill", seg, isl.width_mm, isl.speeds["infill"]))
            pos = seg[-1]
    return paths
