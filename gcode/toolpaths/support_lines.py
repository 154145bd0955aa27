"""Support lines: the supports stage's body and interface areas of a layer as lines (a
sheath loop around each island with lines along X inside, the interface along Y) and
their print order."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from gcode.geometry import polygons_of, simplified
from gcode.settings import ToolpathSettings
from gcode.tolerances import ON_BED_Z_MM, ZERO_AREA_MM2
from gcode.toolpaths.hatching import hatch
from gcode.toolpaths.layer import _QUAD_SEGS, _SOLID_MAX_GAP, _LayerGeometry, flow_spacing_mm, flow_width_mm
from gcode.toolpaths.joining import zigzag
from gcode.toolpaths.ordering import order_polylines
from gcode.toolpaths.polylines import _ring_paths, drop_short_segments
from gcode.toolpaths.seams import start_nearest_vertex
from gcode.toolpaths.walls import _centre_line
from gcode.types import ExtrusionPath, SupportLayer, SupportPlan

_SUPPORT_TOL_MM = 0.05  # a support sheath is simplified to this (as the supports shape their
                        # outlines): it follows the part's curves at 0.25 mm a vertex otherwise,
                        # 60 % of the bunny's support moves; the sheath holds up nothing finer

_MIN_BODY_LINE_WIDTHS = 2.0   # body lines inside a loop shorter than this many widths are left out


@dataclass(frozen=True)
class _SupportLines:
    """A layer's support lines before their order (no nozzle position needed: made
    on the workers): the stubs of islands too narrow for a loop, and per island of the
    body its loops (sheath) and zigzags along X inside them, per island of the interface
    its zigzags along Y, each in hatch order."""

    width_mm: float
    body_speed_mm_s: float
    interface_speed_mm_s: float
    stubs: list            # (n, 2) lines, in the body's polygon order
    body: list             # per island: (closed (n, 2) loops, zigzags inside them)
    interface: list        # per island: zigzags of the interface


def _support_lines(layer: _LayerGeometry, support: SupportLayer, plan: SupportPlan,
                   settings: ToolpathSettings) -> _SupportLines:
    """The geometry of :func:`_support_paths` (everything but the order)."""
    h = layer.z_top_mm - layer.z_bottom_mm
    w = flow_width_mm(layer.width_mm, h, plan.flow)
    s = flow_spacing_mm(w, h)
    first = layer.index == 0 or layer.z_bottom_mm <= ON_BED_Z_MM
    cap = settings.first_layer_speed_mm_s if first else math.inf
    res = settings.resolution_mm
    stubs, body, interface = [], [], []
    if not support.body.is_empty:
        centre = support.body.buffer(-s / 2, quad_segs=_QUAD_SEGS)
        if not centre.is_empty:
            centre = simplified(centre, _SUPPORT_TOL_MM, _SUPPORT_TOL_MM ** 2)
        parts = np.array(polygons_of(support.body), dtype=object)
        shapely.prepare(centre)
        for part in parts[~shapely.intersects(centre, parts)] if len(parts) else ():
            line = _centre_line(part, h)
            if line is not None:
                stubs.append(line[0])
        # neighbouring lines joined into zigzags inside the loop (at most two spacings
        # apart), as the part's infill is, instead of a travel between every two
        islands = polygons_of(centre)
        # the lines only where the body is needed: not across the gaps its islands were
        # closed over (the loop round the island holds it together)
        where = centre if support.lines is None else centre.intersection(support.lines)
        lines = _by_island(_joined(hatch(where, plan.body_spacing_mm, 0.0, 0.0, res), centre,
                                   s, plan.body_spacing_mm, res), islands)
        # a line shorter than two widths inside a loop holds up nothing the loop does not
        # (a small island's one stub across it: a travel and often a retraction each)
        body = [([drop_short_segments(r, res, closed=True) for r in _ring_paths(island)],
                 [line for line in inside if len(line) > 2
                  or float(np.hypot(*(line[-1] - line[0]))) >= _MIN_BODY_LINE_WIDTHS * w])
                for island, inside in zip(islands, lines)]
    if not support.interface.is_empty:
        interface = _by_island(_joined(hatch(support.interface, plan.interface_spacing_mm,
                                             math.pi / 2, 0.0, res), support.interface, s,
                                       plan.interface_spacing_mm, res, _SOLID_MAX_GAP),
                               polygons_of(support.interface))
    return _SupportLines(width_mm=w, body_speed_mm_s=min(plan.speed_mm_s, cap),
                         interface_speed_mm_s=min(plan.interface_speed_mm_s, cap),
                         stubs=stubs, body=body, interface=[g for g in interface if g])


def _joined(lines: list, region, spacing_mm: float, pitch_mm: float, res: float,
            max_gap_pitches: float = 4.0) -> list:
    """Hatch ``lines`` (in hatch order) of ``region`` joined into zigzags whose connectors
    run in the lane half a line inside it (:func:`zigzag`), where two neighbours' ends are at
    most ``max_gap_pitches`` pitches apart."""
    if len(lines) < 2 or region.is_empty:
        return lines
    return zigzag(lines, region, spacing_mm / 2, 0.0,
                  max_gap_pitches * pitch_mm, res, route=True)



def _by_island(lines: list, islands: list) -> list[list]:
    """``lines`` grouped by the island (of ``islands``) each starts in (the nearest)."""
    groups: list[list] = [[] for _ in islands]
    if not lines or not islands:
        return groups
    if len(islands) == 1:
        return [list(lines)]
    tree = shapely.STRtree(islands)
    nearest = tree.query_nearest(shapely.points(np.array([line[0] for line in lines])),
                                 return_distance=False, all_matches=False)[1]
    for line, k in zip(lines, nearest.tolist()):
        groups[k].append(line)
    return groups


def _support_paths(lines: _SupportLines, position) -> list[ExtrusionPath]:
    """The layer's support (:func:`_support_lines`) in print order from ``position``:
    island by island, nearest first (by their bounding boxes' centres), the body as one
    loop around each island (a sheath, as PrusaSlicer's, so its edges hold what lies
    above) then its zigzags along X inside, the interface as zigzags along Y; each loop
    started at its vertex nearest the head, the zigzags as a shortest tour
    (:func:`order_polylines`). An island too narrow for a loop gets one line along its
    long axis.
    """
    w = lines.width_mm
    pos = np.asarray(position, dtype=np.float64)
    out: list[ExtrusionPath] = []
    speed = lines.body_speed_mm_s
    for line in lines.stubs:
        out.append(ExtrusionPath("support", line, w, speed))
    groups = [("support", rings, inside) for rings, inside in lines.body] + \
        [("support-interface", [], inside) for inside in lines.interface]
    boxes = [np.concatenate(rings or inside) for _, rings, inside in groups]
    centres = np.array([(b.min(axis=0) + b.max(axis=0)) / 2 for b in boxes]).reshape(-1, 2)
    left = np.ones(len(groups), dtype=bool)
    for _ in range(len(groups)):
        d = ((centres - pos) ** 2).sum(axis=1)
        d[~left] = np.inf
        j = int(np.argmin(d))
        left[j] = False
        kind, rings, inside = groups[j]
        group_speed = speed if kind == "support" else lines.interface_speed_mm_s
        rings = list(rings)
        tour = order_polylines(inside, pos)
        # the loop nearest the zigzags' start goes last, started where the first zigzag
        # starts: the two print as one path (the zigzag's end lies on the loop, or half a
        # line inside it), no travel between a sheath and its lines
        last = None
        if rings and tour:
            last = rings.pop(int(np.argmin([_ring_distance(r, tour[0][0]) for r in rings])))
        while rings:
            k = int(np.argmin([((r[:-1] - pos) ** 2).sum(axis=1).min() for r in rings]))
            ring = start_nearest_vertex(rings.pop(k), pos)
            out.append(ExtrusionPath(kind, ring, w, group_speed))
            pos = ring[-1]
        if last is not None:
            ring = _ring_from(last, tour[0][0])
            if float(np.hypot(*(ring[-1] - tour[0][0]))) <= _SHEATH_JOIN_WIDTHS * w:
                tour[0] = np.concatenate([ring, tour[0]])
            else:
                out.append(ExtrusionPath(kind, ring, w, group_speed))
        for seg in tour:
            out.append(ExtrusionPath(kind, seg, w, group_speed))
            pos = seg[-1]
    return out


_SHEATH_JOIN_WIDTHS = 1.5   # a zigzag starting at most this many widths from its sheath prints
                            # on from it, the step between them extruded


def _ring_distance(ring: np.ndarray, point: np.ndarray) -> float:
    return float(shapely.distance(shapely.LineString(ring), shapely.Point(point)))


def _ring_from(ring: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The closed ring started (and ended) at its point nearest ``point``: on a vertex
    when that is one, else at a new vertex on the nearest segment."""
    a, b = ring[:-1], ring[1:]
    ab = b - a
    t = np.clip(((point - a) * ab).sum(axis=1) / np.maximum((ab ** 2).sum(axis=1), ZERO_AREA_MM2),
                0.0, 1.0)
    foot = a + ab * t[:, None]
    k = int(np.argmin(((foot - point) ** 2).sum(axis=1)))
    body = ring[:-1]
    if t[k] <= 0.0 or t[k] >= 1.0:
        return start_nearest_vertex(ring, foot[k])
    body = np.concatenate([foot[k:k + 1], body[k + 1:], body[:k + 1]])
    return np.concatenate([body, body[:1]])
