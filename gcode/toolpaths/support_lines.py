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
from gcode.tolerances import ON_BED_Z_MM
from gcode.toolpaths.hatching import hatch
from gcode.toolpaths.layer import _QUAD_SEGS, _LayerGeometry, flow_spacing_mm, flow_width_mm
from gcode.toolpaths.ordering import _order_lines
from gcode.toolpaths.polylines import _ring_paths, drop_short_segments
from gcode.toolpaths.seams import start_nearest_vertex
from gcode.toolpaths.walls import _centre_line
from gcode.types import ExtrusionPath, SupportLayer, SupportPlan

_SUPPORT_TOL_MM = 0.05  # a support sheath is simplified to this (as the supports shape their
                        # outlines): it follows the part's curves at 0.25 mm a vertex otherwise,
                        # 60 % of the bunny's support moves; the sheath holds up nothing finer


@dataclass(frozen=True)
class _SupportLines:
    """A layer's support lines before their order (no nozzle position needed: made
    on the workers): the stubs of islands too narrow for a loop, the body's loops
    (sheath) and X lines, the interface's Y lines, each in hatch order."""

    width_mm: float
    body_speed_mm_s: float
    interface_speed_mm_s: float
    stubs: list            # (n, 2) lines, in the body's polygon order
    rings: list            # closed (n, 2) loops around the body's islands
    body: list             # hatch lines inside the loops
    interface: list        # hatch lines of the interface


def _support_lines(layer: _LayerGeometry, support: SupportLayer, plan: SupportPlan,
                   settings: ToolpathSettings) -> _SupportLines:
    """The geometry of :func:`_support_paths` (everything but the order)."""
    h = layer.z_top_mm - layer.z_bottom_mm
    w = flow_width_mm(layer.width_mm, h, plan.flow)
    s = flow_spacing_mm(w, h)
    first = layer.index == 0 or layer.z_bottom_mm <= ON_BED_Z_MM
    cap = settings.first_layer_speed_mm_s if first else math.inf
    res = settings.resolution_mm
    stubs, rings, body, interface = [], [], [], []
    if not support.body.is_empty:
        centre = support.body.buffer(-s / 2, quad_segs=_QUAD_SEGS)
        if not centre.is_empty:
            centre = simplified(centre, _SUPPORT_TOL_MM, _SUPPORT_TOL_MM ** 2)
        rings = [drop_short_segments(r, res, closed=True) for r in _ring_paths(centre)]
        parts = np.array(polygons_of(support.body), dtype=object)
        shapely.prepare(centre)
        for part in parts[~shapely.intersects(centre, parts)] if len(parts) else ():
            line = _centre_line(part, h)
            if line is not None:
                stubs.append(line[0])
        body = hatch(centre, plan.body_spacing_mm, 0.0, 0.0, res)
    if not support.interface.is_empty:
        interface = hatch(support.interface, plan.interface_spacing_mm, math.pi / 2, 0.0, res)
    return _SupportLines(width_mm=w, body_speed_mm_s=min(plan.speed_mm_s, cap),
                         interface_speed_mm_s=min(plan.interface_speed_mm_s, cap),
                         stubs=stubs, rings=rings, body=body, interface=interface)


def _support_paths(lines: _SupportLines, position) -> list[ExtrusionPath]:
    """The layer's support (:func:`_support_lines`) in print order from ``position``:
    the body as one loop around each island (a sheath, as PrusaSlicer's, so its
    edges hold what lies above) with lines along X inside, the interface as lines
    along Y; nearest end first. An island too narrow for a loop gets one line
    along its long axis.
    """
    w = lines.width_mm
    pos = np.asarray(position, dtype=np.float64)
    out: list[ExtrusionPath] = []
    speed = lines.body_speed_mm_s
    for line in lines.stubs:
        out.append(ExtrusionPath("support", line, w, speed))
    # rings nearest-first by their bounding-box centres (many small islands: one
    # distance per ring, not per vertex), each started at its vertex nearest the head
    rings = lines.rings
    centres = np.array([(r.min(axis=0) + r.max(axis=0)) / 2 for r in rings]).reshape(-1, 2)
    left = np.ones(len(rings), dtype=bool)
    for _ in range(len(rings)):
        d = ((centres - pos) ** 2).sum(axis=1)
        d[~left] = np.inf
        j = int(np.argmin(d))
        left[j] = False
        ring = start_nearest_vertex(rings[j], pos)
        out.append(ExtrusionPath("support", ring, w, speed))
        pos = ring[-1]
    for seg in _order_lines(lines.body, pos):
        out.append(ExtrusionPath("support", seg, w, speed))
        pos = seg[-1]
    for seg in _order_lines(lines.interface, pos):
        out.append(ExtrusionPath("support-interface", seg, w, lines.interface_speed_mm_s))
        pos = seg[-1]
    return out
