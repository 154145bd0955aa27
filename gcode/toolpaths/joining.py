"""Joining: hatch lines into zigzags whose connectors run in the lane half a spacing inside
the area (routed along the lane's ring where the chord leaves it), the zigzags of a tour
joined end to end, and runs of stubs merged into one line along their band."""

from __future__ import annotations

import bisect
import math

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from gcode.tolerances import (COLLINEAR_MM, DIVISOR_FLOOR_MM, PARALLEL_CROSS_MM2, SAME_POINT_MM,
                              SAME_WIDTH_MM, ZERO_LENGTH_MM)
from gcode.toolpaths.layer import _LANE_TOL_MM, _QUAD_SEGS, _SOLID_MAX_GAP
from gcode.toolpaths.polylines import _ring_paths, _without_close_vertices


def zigzag(segments: list[np.ndarray], region: BaseGeometry, lane_mm: float,
           overlap_mm: float, max_gap_mm: float, min_length_mm: float,
           route: bool = False, lanes: tuple | None = None) -> list[np.ndarray]:
    """Hatch segments joined into zigzag polylines whose connectors run inside ``region``.

    segments : (2, 2) float arrays in print order (as :func:`hatch` gives them),
    ending on ``region``'s boundary. Where the end P of one line and the start Q
    of the next are at most ``max_gap_mm`` apart, both lines are cut back along
    themselves to the lane ``lane_mm`` inside the boundary (by
    ``tau = lane * |PQ| / spacing`` for a straight boundary, ``spacing`` being
    the lines' distance) and joined by the connector P'Q', kept only where it
    lies in the lane (``region`` shrunk by ``lane_mm``, so never on a wall) and
    both lines keep ``min_length_mm``. With ``lane_mm = spacing / 2`` the cuts
    (2 tau) equal the connector's length: a solid zigzag extrudes exactly the
    area the lines did. With ``route``, where the chord leaves the lane (a
    concave stretch) the lines are cut where they cross the lane's ring and the
    connector follows the ring (at most 1.5 ``max_gap_mm``). Ends left free are
    lengthened by ``overlap_mm``. ``lanes``: :func:`lanes_of` ``(region, lane_mm)``
    when the caller has it. Returns (n_i, 2) polylines in print order.
    """
    if not segments:
        return []
    seg = np.array(segments, dtype=np.float64)
    n = len(seg)
    vec = seg[:, 1] - seg[:, 0]
    length = np.hypot(vec[:, 0], vec[:, 1])
    u = vec / np.maximum(length, DIVISOR_FLOOR_MM)[:, None]
    joins = max(n - 1, 0)
    join = np.zeros(joins, dtype=bool)
    cut_end = np.zeros(joins)          # join j: seg j's end is cut back by this
    cut_next = np.zeros(joins)         # ... and seg j+1's start by this
    via: dict[int, np.ndarray] = {}    # join j: connector points between the cuts
    if n > 1 and max_gap_mm > 0:
        p, q = seg[:-1, 1], seg[1:, 0]
        pq = q - p
        gap = np.hypot(pq[:, 0], pq[:, 1])
        perp = np.abs(u[:-1, 0] * pq[:, 1] - u[:-1, 1] * pq[:, 0])
        antiparallel = (u[:-1] * u[1:]).sum(axis=1) < -0.999
        cand = antiparallel & (gap <= max_gap_mm) & (perp > COLLINEAR_MM)
        tau = np.where(cand, lane_mm * gap / np.maximum(perp, DIVISOR_FLOOR_MM), 0.0)
        cut_end[:], cut_next[:] = tau, tau
        idx = np.flatnonzero(cand)
        if len(idx):
            lane, rings = lanes if lanes is not None else lanes_of(region, lane_mm)
            a = p[idx] - u[idx] * tau[idx, None]
            b = q[idx] + u[idx + 1] * tau[idx, None]
            ok = shapely.covers(lane, shapely.linestrings(np.stack([a, b], axis=1)))
            if route and not ok.all():
                bad = idx[~ok]
                found = _lane_arcs(rings, seg[bad], seg[bad + 1], 1.5 * max_gap_mm)
                for j, hit in zip(bad.tolist(), found):
                    if hit is not None:
                        cut_end[j], cut_next[j], via[j] = hit
                ok[~ok] = [hit is not None for hit in found]
            cand[idx[~ok]] = False
        # every line keeps min_length_mm between its cuts
        for j in np.flatnonzero(cand).tolist():
            before = cut_next[j - 1] if j > 0 and join[j - 1] else 0.0
            if length[j] - before - cut_end[j] >= min_length_mm and \
                    length[j + 1] - cut_next[j] >= min_length_mm:
                join[j] = True
    out: list[np.ndarray] = []
    run: list[np.ndarray] = []
    for j in range(n):
        if j > 0 and join[j - 1]:
            start = seg[j, 0] + u[j] * cut_next[j - 1]
        else:
            start = seg[j, 0] - u[j] * overlap_mm
        if j < n - 1 and join[j]:
            run.extend([start, seg[j, 1] - u[j] * cut_end[j]])
            if j in via:
                run.extend(via[j])
        else:
            run.extend([start, seg[j, 1] + u[j] * overlap_mm])
            out.append(_without_close_vertices(np.array(run)))
            run = []
    return out


class _Rings(list):
    """A lane's rings (see :func:`lanes_of`) and a tree of them, made when first needed."""
    tree = None


def lanes_of(region: BaseGeometry, lane_mm: float) -> tuple[BaseGeometry, list]:
    """``region`` shrunk by ``lane_mm`` less a small tolerance (prepared: where a
    connector may run) and its rings, simplified to half that tolerance, as [xy
    (n, 2), running length (n,), edge boxes (made when first needed), running
    length as a list] (the ways a routed connector follows)."""
    lane = region.buffer(-(lane_mm - _LANE_TOL_MM), quad_segs=_QUAD_SEGS)
    shapely.prepare(lane)
    rings = _Rings()
    # the ways are simplified to half the tolerance (an offset has a vertex or more
    # per arc: they were 40 % of the bunny's infill vertices), so a routed connector
    # may come 1.5 tolerances nearer the boundary than its lane
    for xy in _ring_paths(shapely.simplify(lane, _LANE_TOL_MM / 2, preserve_topology=False)):
        cum = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
        rings.append([xy, cum, None, cum.tolist()])
    return lane, rings


def _lane_arcs(rings: list, first: np.ndarray, second: np.ndarray,
               max_length_mm: float) -> list:
    """For each pair of hatch lines (first[i] ends where second[i] starts, both
    (m, 2, 2)): where each crosses the lane ring nearest that end (``rings`` from
    :func:`lanes_of`), and the way between the two crossings along that ring (the
    shorter way round; on the lane's own boundary, so inside it). Returns per
    pair (cut of the first line's end, cut of the second's start, the ring's
    points between) or None when the two are not on one ring or the way is
    longer than ``max_length_mm``."""
    out: list = [None] * len(first)
    if not rings or len(first) == 0:
        return out
    p, q = first[:, 1], second[:, 0]
    if len(rings) == 1:
        ip = iq = np.zeros(len(first), dtype=np.int64)
    else:
        tree = getattr(rings, "tree", None)
        if tree is None:
            tree = shapely.STRtree([shapely.LinearRing(ring[0]) for ring in rings])
            if isinstance(rings, _Rings):
                rings.tree = tree
        ip = tree.query_nearest(shapely.points(p), return_distance=False, all_matches=False)[1]
        iq = tree.query_nearest(shapely.points(q), return_distance=False, all_matches=False)[1]
    for r in np.unique(ip).tolist():
        group = np.flatnonzero((ip == r) & (iq == r))
        if len(group) == 0:
            continue
        xy, cum = rings[r][0], rings[r][1]
        total = float(cum[-1])
        a, s0, ok_a = _ring_crossings(rings[r], first[group], last=True)
        b, s1, ok_b = _ring_crossings(rings[r], second[group], last=False)
        forward = np.mod(s1 - s0, total)
        back = total - forward
        good = ok_a & ok_b & (np.minimum(forward, back) <= max_length_mm)
        cl = rings[r][3] if len(rings[r]) > 3 else cum.tolist()
        for k in np.flatnonzero(good).tolist():
            if forward[k] <= back[k]:
                way = _ring_walk(xy, cum, float(s0[k]), float(forward[k]), cl)
            else:
                way = _ring_walk(xy, cum, float(s1[k]), float(back[k]), cl)[::-1]
            i = int(group[k])
            out[i] = (float(np.hypot(*(p[i] - a[k]))), float(np.hypot(*(q[i] - b[k]))),
                      way[1:-1])
    return out


def _ring_crossings(ring: list, segments: np.ndarray,
                    last: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each (2, 2) segment crosses the ring ``[xy (n, 2), running length (n,),
    edge boxes or None]`` (the boxes are made here once): the crossing nearest the
    segment's end (``last``) or its start, its distance along the ring, and
    whether there is one."""
    xy, cum = ring[0], ring[1]
    k = len(segments)
    point = np.zeros((k, 2))
    along = np.zeros(k)
    found = np.zeros(k, dtype=bool)
    # candidate (segment, edge) pairs: those whose bounding boxes meet (the edges' boxes
    # made once per ring)
    if ring[2] is None:
        ring[2] = ((np.minimum(xy[:-1, 0], xy[1:, 0]), np.maximum(xy[:-1, 0], xy[1:, 0]),
                     np.minimum(xy[:-1, 1], xy[1:, 1]), np.maximum(xy[:-1, 1], xy[1:, 1])))
    x0, x1, y0, y1 = ring[2]
    lo, hi = segments.min(axis=1), segments.max(axis=1)
    si, ei = np.nonzero((x0 <= hi[:, :1]) & (x1 >= lo[:, :1]) & (y0 <= hi[:, 1:]) &
                        (y1 >= lo[:, 1:]))
    p0, d = segments[si, 0], segments[si, 1] - segments[si, 0]
    e0, f = xy[ei], xy[ei + 1] - xy[ei]
    w = e0 - p0
    den = d[:, 0] * f[:, 1] - d[:, 1] * f[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * f[:, 1] - w[:, 1] * f[:, 0]) / den
        u = (w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]) / den
    hit = (np.abs(den) > PARALLEL_CROSS_MM2) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    si, ei, t, u = si[hit], ei[hit], t[hit], u[hit]
    if len(si) == 0:
        return point, along, found
    best = np.lexsort((-t if last else t, si))                        # per segment, best first
    first = best[np.r_[True, si[best][1:] != si[best][:-1]]]
    rows = si[first]
    found[rows] = True
    point[rows] = segments[rows, 0] + t[first, None] * (segments[rows, 1] - segments[rows, 0])
    along[rows] = cum[ei[first]] + u[first] * (cum[ei[first] + 1] - cum[ei[first]])
    return point, along, found


def _ring_walk(xy: np.ndarray, cum: np.ndarray, start_mm: float, length_mm: float,
               cum_list: list | None = None) -> np.ndarray:
    """Points along a closed ring (xy (n, 2), cum its running length, also as a
    list ``cum_list`` when the caller has it) from ``start_mm`` on for
    ``length_mm``: the two end points and every vertex between (but those within
    1 um of an end point)."""
    cl = cum_list if cum_list is not None else cum.tolist()
    total = cl[-1]
    end = start_mm + length_mm
    m = len(xy) - 1
    eps = SAME_POINT_MM                   # vertices this near an end point are left out
    k0 = bisect.bisect_right(cl, start_mm + eps)
    if end <= total:
        mid = xy[k0:max(k0, bisect.bisect_left(cl, end - eps))]
    else:
        mid = np.concatenate([xy[k0:m], xy[:max(0, bisect.bisect_left(cl, end - total - eps))]])
    e = end - total if end > total else end

    def at(d: float) -> np.ndarray:
        i = min(max(bisect.bisect_right(cl, d) - 1, 0), m - 1)
        span = cl[i + 1] - cl[i]
        t = min(max((d - cl[i]) / span, 0.0), 1.0) if span > 0 else 1.0
        return xy[i] + t * (xy[i + 1] - xy[i])
    return np.concatenate([at(start_mm)[None], mid, at(e)[None]])


def join_ordered(lines: list[np.ndarray], lanes: tuple, max_mm: float,
                 min_length_mm: float) -> list[np.ndarray]:
    """Consecutive polylines (in print order, each ending with a hatch line
    across the lane's boundary) joined where the travel between them is at most
    ``max_mm``: both are cut where they cross the lane (``lanes`` from
    :func:`lanes_of`) and the connector follows its ring (at most ``max_mm``)."""
    if len(lines) < 2:
        return lines
    ends = np.array([line[-1] for line in lines[:-1]])
    starts = np.array([line[0] for line in lines[1:]])
    idx = np.flatnonzero(np.hypot(*(starts - ends).T) <= max_mm)
    if len(idx) == 0:
        return lines
    first = np.array([lines[i][-2:] for i in idx])
    second = np.array([lines[i + 1][:2] for i in idx])
    found = dict(zip(idx.tolist(), _lane_arcs(lanes[1], first, second, max_mm)))
    out: list[np.ndarray] = []
    run = [lines[0].copy()]
    for i in range(len(lines) - 1):
        nxt = lines[i + 1].copy()
        hit = found.get(i)
        if hit is not None:
            cut_a, cut_b, via = hit
            a = run[-1]
            la = float(np.hypot(*(a[-1] - a[-2])))
            lb = float(np.hypot(*(nxt[1] - nxt[0])))
            # the last line keeps min_length_mm (its start may have been cut already)
            if la - cut_a >= min_length_mm and lb - cut_b >= min_length_mm:
                a[-1] = a[-1] + (a[-2] - a[-1]) * (cut_a / la)
                nxt[0] = nxt[0] + (nxt[1] - nxt[0]) * (cut_b / lb)
                run.append(via.reshape(-1, 2))
                run.append(nxt)
                continue
        out.append(_without_close_vertices(np.concatenate(run)) if len(run) > 1 else run[0])
        run = [nxt]
    out.append(_without_close_vertices(np.concatenate(run)) if len(run) > 1 else run[0])
    return out


def join_adjacent(lines: list[np.ndarray], widths: list[float], width_mm: float, lanes: tuple,
                  lane_mm: float, spacing_mm: float, overlap_mm: float,
                  min_length_mm: float) -> tuple[list[np.ndarray], list[float]]:
    """Consecutive zigzags of a tour (in print order, each starting and ending with
    a hatch line that ends on the area's boundary, lengthened by ``overlap_mm``)
    joined where the tour put two neighbouring lines end to end: the last line of
    one and the first of the next run antiparallel one ``spacing_mm`` apart. The
    join is :func:`zigzag`'s: both are cut back by ``tau = lane |PQ| / spacing``
    from their boundary ends P and Q, and P'Q' joins them where it lies in the
    lane (``lanes`` from :func:`lanes_of`) and both keep ``min_length_mm``; so
    the cuts (2 tau) equal the connector and the volume stays what it was.
    Only lines of ``width_mm`` are joined (narrow strips keep their own width).
    Returns (lines, widths)."""
    n = len(lines)
    if n < 2:
        return lines, widths
    a0 = np.array([line[-2] for line in lines[:-1]])
    a1 = np.array([line[-1] for line in lines[:-1]])
    b0 = np.array([line[0] for line in lines[1:]])
    b1 = np.array([line[1] for line in lines[1:]])
    la = np.hypot(*(a1 - a0).T)
    lb = np.hypot(*(b1 - b0).T)
    u = (a1 - a0) / np.maximum(la, DIVISOR_FLOOR_MM)[:, None]
    v = (b1 - b0) / np.maximum(lb, DIVISOR_FLOOR_MM)[:, None]
    p = a1 - u * overlap_mm                  # the boundary ends
    q = b0 + v * overlap_mm
    pq = q - p
    gap = np.hypot(*pq.T)
    perp = np.abs(u[:, 0] * pq[:, 1] - u[:, 1] * pq[:, 0])
    same = np.array([abs(w - width_mm) < SAME_WIDTH_MM for w in widths])
    cand = (same[:-1] & same[1:] & ((u * v).sum(axis=1) < -0.999)
            & (np.abs(perp - spacing_mm) <= 0.02 * spacing_mm) & (gap <= _SOLID_MAX_GAP * spacing_mm))
    idx = np.flatnonzero(cand)
    if len(idx) == 0:
        return lines, widths
    tau = lane_mm * gap[idx] / np.maximum(perp[idx], DIVISOR_FLOOR_MM)
    pa = p[idx] - u[idx] * tau[:, None]
    qb = q[idx] + v[idx] * tau[:, None]
    ok = shapely.covers(lanes[0], shapely.linestrings(np.stack([pa, qb], axis=1)))
    joins = {int(i): (pa[k], qb[k], float(tau[k])) for k, i in enumerate(idx) if ok[k]}
    if not joins:
        return lines, widths
    out, out_w = [], []
    run = lines[0]
    for i in range(n - 1):
        nxt = lines[i + 1]
        hit = joins.get(i)
        if hit is not None:
            pa_i, qb_i, tau_i = hit
            # the run's last line may have lost its start to a join already
            last = float(np.hypot(*(run[-1] - run[-2])))
            if last - overlap_mm - tau_i >= min_length_mm and \
                    lb[i] - overlap_mm - tau_i >= min_length_mm:
                run = np.concatenate([run[:-1], pa_i[None], qb_i[None], nxt[1:]])
                continue
        out.append(run)
        out_w.append(widths[i])
        run = nxt
    out.append(run)
    out_w.append(widths[-1])
    return out, out_w


def merge_stubs(lines: list[np.ndarray], widths: list[float], width_mm: float,
                spacing_mm: float, height_mm: float,
                min_width_mm: float) -> tuple[list[np.ndarray], list[float]]:
    """Runs of stubs (single hatch lines of ``width_mm`` at most 1.5 spacings long)
    that a tour prints one after the other, each the next line over (parallel, one
    ``spacing_mm`` apart, midpoints at most 1.5 spacings apart: the lines across a
    narrow band, too short for zigzag connectors), printed as one line along the
    band instead: through their midpoints, half a spacing past the first and last,
    with the width that carries their volume (``sum(l_i) (w_s - c) = L (w - c)``,
    ``w_s`` the stubs' width, ``c = h (1 - pi/4)``),
    if that is at least ``min_width_mm`` and at most 1.5 spacings (+ the round ends).
    One path where there were k, the same volume. Returns (lines, widths)."""
    n = len(lines)
    if n < 2:
        return lines, widths
    round_ends = height_mm * (1.0 - math.pi / 4.0)
    stub = np.zeros(n, dtype=bool)
    a = np.zeros((n, 2))
    b = np.zeros((n, 2))
    for k, (line, w) in enumerate(zip(lines, widths)):
        if len(line) == 2 and abs(w - width_mm) < SAME_WIDTH_MM:
            a[k], b[k] = line[0], line[1]
            stub[k] = True
    length = np.hypot(*(b - a).T)
    stub &= (length <= 1.5 * spacing_mm) & (length > ZERO_LENGTH_MM)
    if stub.sum() < 2:
        return lines, widths
    mid = (a + b) / 2
    u = (b - a) / np.maximum(length, DIVISOR_FLOOR_MM)[:, None]
    step = mid[1:] - mid[:-1]
    perp = np.abs(u[:-1, 0] * step[:, 1] - u[:-1, 1] * step[:, 0])
    nxt = (stub[:-1] & stub[1:] & (np.abs((u[:-1] * u[1:]).sum(axis=1)) > 0.999)
           & (np.abs(perp - spacing_mm) <= 0.02 * spacing_mm)
           & (np.hypot(*step.T) <= 1.5 * spacing_mm))
    if not nxt.any():
        return lines, widths
    out, out_w = [], []
    i = 0
    while i < n:
        j = i
        while j < n - 1 and nxt[j]:
            j += 1
        if j > i:
            pts = mid[i:j + 1]
            d0 = (pts[0] - pts[1]) / np.hypot(*(pts[0] - pts[1]))
            d1 = (pts[-1] - pts[-2]) / np.hypot(*(pts[-1] - pts[-2]))
            line = np.concatenate([[pts[0] + d0 * spacing_mm / 2], pts,
                                   [pts[-1] + d1 * spacing_mm / 2]])
            along = float(np.hypot(*np.diff(line, axis=0).T).sum())
            width = float(length[i:j + 1].sum()) * (width_mm - round_ends) / along + round_ends
            if min_width_mm <= width <= 1.5 * spacing_mm + round_ends:
                out.append(line)
                out_w.append(width)
                i = j + 1
                continue
        out.extend(lines[i:j + 1])
        out_w.extend(widths[i:j + 1])
        i = j + 1
    return out, out_w
