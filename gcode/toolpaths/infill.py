"""Infill: each island's lines inside its walls -- solid skin, sparse infill in its pattern
(rectilinear, grid or gyroid, :mod:`.gyroid`), bridges and narrow strips -- as an :class:`_Island` for the ordering."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.errors import GEOSException
from shapely.geometry.base import BaseGeometry

from gcode.geometry import polygonal, resolved
from gcode.settings import ToolpathSettings
from gcode.tolerances import ON_BED_Z_MM
from gcode.toolpaths.hatching import hatch
from gcode.toolpaths.joining import lanes_of, zigzag
from gcode.toolpaths.gyroid import gyroid_lines
from gcode.toolpaths.layer import (_QUAD_SEGS, _SOLID_MAX_GAP, _floating, _grid_of, _LayerGeometry,
                                   _on_grid, flow_width_mm)
from gcode.toolpaths.skins import _bridge_lines, _narrow_strips
from gcode.toolpaths.walls import _IslandWalls
from gcode.types import Bridge, SupportPlan


@dataclass
class _Island:
    start_hint: np.ndarray
    walls: list[list[np.ndarray]]
    thin: list[tuple[np.ndarray, float]]
    solid_lines: list[np.ndarray]
    sparse_lines: list[np.ndarray]
    sparse_lanes: tuple | None          # lanes_of(sparse area): where joins between lines run
    sparse_join_mm: float               # longest join between two ordered sparse lines
    solid_strips: list[tuple[np.ndarray, float]]   # narrow solid bands: (line, width)
    width_mm: float
    speeds: dict
    bridge_lines: list[np.ndarray]
    bridge_width_mm: float
    solid_lanes: tuple | None = None    # lanes_of(hatched solid area, s/2)
    spacing_mm: float = 0.0
    solid_overlap_mm: float = 0.0
    resolution_mm: float = 0.0
    height_mm: float = 0.0
    min_width_mm: float = 0.0
    solid_angle_rad: float = 0.0        # the solid lines' direction
    monotonic: bool = False             # toolpaths.skin_pattern: monotonic


def _speeds(layer: _LayerGeometry, settings: ToolpathSettings) -> dict:
    skin = settings.skin_speed_mm_s or settings.print_speed_mm_s
    if layer.index == 0 or layer.z_bottom_mm <= ON_BED_Z_MM:
        v = settings.first_layer_speed_mm_s
        return {k: min(v, getattr(settings, a) if a else skin) for k, a in (
            ("wall-outer", "outer_wall_speed_mm_s"), ("wall-inner", "wall_speed_mm_s"),
            ("thin-wall", "wall_speed_mm_s"), ("skin", ""),
            ("infill", "print_speed_mm_s"), ("skirt", "print_speed_mm_s"),
            ("brim", "print_speed_mm_s"))}
    return {"wall-outer": settings.outer_wall_speed_mm_s, "wall-inner": settings.wall_speed_mm_s,
            "thin-wall": settings.wall_speed_mm_s, "skin": skin,
            "infill": settings.print_speed_mm_s, "skirt": settings.first_layer_speed_mm_s,
            "brim": settings.first_layer_speed_mm_s}


def _layer_islands(layer: _LayerGeometry, walls: list[_IslandWalls], solid_region: BaseGeometry | None,
                   settings: ToolpathSettings, bridges: tuple[Bridge, ...] = (),
                   plan: SupportPlan | None = None,
                   min_width_mm: float = 0.0) -> tuple[list[_Island], float]:
    """Each island's lines (skin, sparse infill, bridges, narrow strips) and the
    area too thin for walls. In floating precision; on a GEOS failure again with
    the insides and solid region on the layer's grid."""
    try:
        return _islands_of(layer, [dataclasses.replace(iw, inside=_floating(iw.inside))
                                   for iw in walls], _floating(solid_region), settings,
                           tuple(dataclasses.replace(b, region=_floating(b.region))
                                 for b in bridges), plan, min_width_mm)
    except GEOSException:
        grid = _grid_of(layer)
        if grid <= 0:
            raise
        return _islands_of(layer, [dataclasses.replace(iw, inside=_on_grid(iw.inside, grid))
                                   for iw in walls], _on_grid(solid_region, grid), settings,
                           tuple(dataclasses.replace(b, region=_on_grid(b.region, grid))
                                 for b in bridges), plan, min_width_mm)


def _islands_of(layer: _LayerGeometry, walls: list[_IslandWalls],
                solid_region: BaseGeometry | None, settings: ToolpathSettings,
                bridges: tuple[Bridge, ...], plan: SupportPlan | None,
                min_width_mm: float) -> tuple[list[_Island], float]:
    s, w = layer.spacing_mm, layer.width_mm
    angle = math.radians(settings.infill_angle_deg)
    solid_angle = angle if layer.index % 2 == 0 else -angle
    density = settings.infill_percent / 100.0
    solid_overlap = settings.skin_overlap_percent / 100.0 * w
    sparse_overlap = settings.infill_overlap_percent / 100.0 * w
    res = settings.resolution_mm
    islands, lost = [], 0.0
    speeds = _speeds(layer, settings)
    bridge_width = w if plan is None else flow_width_mm(w, layer.z_top_mm - layer.z_bottom_mm,
                                                        plan.bridge_flow)
    if plan is not None:
        speeds = dict(speeds, bridge=plan.bridge_speed_mm_s)
    for iw in walls:
        lost += iw.lost_mm2
        inside = iw.inside
        solid_lines: list[np.ndarray] = []
        sparse_lines: list[np.ndarray] = []
        bridge_lines: list[np.ndarray] = []
        lanes, join_mm, solid_lanes = None, 0.0, None
        strips: list[tuple[np.ndarray, float]] = []
        if inside is not None and not inside.is_empty:
            if solid_region is None or inside.area < settings.solid_infill_below_area_mm2:
                solid, sparse = inside, None
            else:
                solid = None
                if not solid_region.is_empty and shapely.intersects(solid_region, inside):
                    # the layer's solid region lies inside its islands' insides already
                    solid = solid_region if len(walls) == 1 else polygonal(
                        inside.intersection(solid_region))
                    # slivers narrower than half a line go to the sparse side (an opening
                    # only shrinks, so the result stays inside, but for the simplification
                    # of its arcs to the resolution)
                    solid = resolved(solid.buffer(-s / 4, quad_segs=_QUAD_SEGS).buffer(
                        s / 4, quad_segs=_QUAD_SEGS), res)
                    if solid.is_empty:
                        solid = None
                sparse = inside if solid is None else polygonal(inside.difference(solid))
            if solid is not None and bridges:
                solid, sparse, bridge_lines = _bridge_lines(inside, solid, sparse, bridges, s, w,
                                                            res)
            if solid is not None:
                solid, strips = _narrow_strips(solid, s, layer.z_top_mm - layer.z_bottom_mm,
                                               min_width_mm)
            if solid is not None and not solid.is_empty:
                solid_lanes = lanes_of(solid, s / 2)
                solid_lines = zigzag(hatch(solid, s, solid_angle, s / 2, res), solid, s / 2,
                                     solid_overlap, _SOLID_MAX_GAP * s, res, route=True,
                                     lanes=solid_lanes)
            if (sparse is not None and not sparse.is_empty and density > 0
                    and settings.infill_pattern == "gyroid"):
                sparse_lines = gyroid_lines(sparse, s, density, layer.z_top_mm, res)
                if settings.connect_infill:     # neighbours joined along the lane
                    lanes, join_mm = lanes_of(sparse, s / 2), 4.0 * s / density
            elif sparse is not None and not sparse.is_empty and density > 0:
                if settings.infill_pattern == "grid":
                    spacing = 2 * s / density
                    directions = (angle, -angle)
                else:
                    spacing = s / density
                    directions = (angle if layer.index % 2 == 0 else -angle,)
                # each direction's lines among themselves
                max_gap = 2.0 * spacing if settings.connect_infill else 0.0
                lanes = lanes_of(sparse, s / 2) if max_gap > 0 else None
                join_mm = 6.0 * max_gap
                for direction in directions:
                    sparse_lines += zigzag(hatch(sparse, spacing, direction, s / 2, res), sparse,
                                           s / 2, sparse_overlap, max_gap, res, route=True,
                                           lanes=lanes)
        hint = np.asarray(iw.island.exterior.coords[0])[:2]
        islands.append(_Island(start_hint=hint, walls=iw.loops, thin=iw.thin,
                               solid_lines=solid_lines, sparse_lines=sparse_lines,
                               sparse_lanes=lanes, sparse_join_mm=join_mm,
                               solid_strips=strips,
                               width_mm=w, speeds=speeds, bridge_lines=bridge_lines,
                               bridge_width_mm=bridge_width, solid_lanes=solid_lanes,
                               spacing_mm=s, solid_overlap_mm=solid_overlap,
                               resolution_mm=res, height_mm=layer.z_top_mm - layer.z_bottom_mm,
                               min_width_mm=min_width_mm, solid_angle_rad=solid_angle,
                               monotonic=settings.skin_pattern == "monotonic"))
    return islands, lost
