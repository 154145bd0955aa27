"""A layer as the toolpaths see it, its lines' width and spacing, and the stage's shared constants.

:class:`_LayerGeometry` is one layer's region (simplified to ``resolution_mm``, in floating
precision on the slicer's grid coordinates: :func:`_floating`) with its line width and
spacing; :func:`_on_grid` and :func:`_grid_of` are the retry on the grid after a GEOS
failure. The flow formulas (:func:`flow_spacing_mm`, :func:`line_area_mm2`,
:func:`flow_width_mm`) are the package docstring's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import shapely
from shapely.geometry import MultiPolygon
from shapely.geometry.base import BaseGeometry

from gcode.errors import InputError
from gcode.geometry import simplified, snapped
from gcode.settings import PrinterSettings, ToolpathSettings

_QUAD_SEGS = 4          # arc segments per quarter circle in offsets
_LANE_TOL_MM = 0.01     # a zigzag connector may come this much nearer the boundary than its lane
                        # (a routed one 1.5 times this: see joining.lanes_of)
_SOLID_MAX_GAP = 8.0    # solid lines are joined across at most this many line spacings


def flow_spacing_mm(width_mm: float, height_mm: float) -> float:
    """Centre-to-centre spacing of adjacent lines: ``w - h * (1 - pi/4)``."""
    return width_mm - height_mm * (1.0 - math.pi / 4.0)


def line_area_mm2(width_mm: float, height_mm: float) -> float:
    """Cross-section of one line: a ``(w - h) x h`` rectangle plus two half discs of diameter h."""
    return height_mm * flow_spacing_mm(width_mm, height_mm)


def flow_width_mm(width_mm: float, height_mm: float, flow: float) -> float:
    """The width whose line carries ``flow`` times the flow of a ``width_mm`` line."""
    c = height_mm * (1.0 - math.pi / 4.0)
    return flow * (width_mm - c) + c


@dataclass(frozen=True)
class _LayerGeometry:
    index: int
    z_bottom_mm: float
    z_top_mm: float
    region: BaseGeometry
    width_mm: float
    spacing_mm: float
    grid_mm: float = 0.0        # the slicer's precision grid the region came on (0: none)


def _layer_geometry(slice_layers, settings: ToolpathSettings,
                    printer: PrinterSettings) -> list[_LayerGeometry]:
    out = []
    for n, sl in enumerate(slice_layers):
        h = float(sl.z_top_mm - sl.z_bottom_mm)
        factor = settings.first_layer_width_factor if n == 0 else settings.extrusion_width_factor
        w = factor * printer.nozzle_diameter_mm
        if h <= 0:
            raise InputError(f"layer {sl.index}: height {h:g} mm is not positive")
        if w <= h * (1 - math.pi / 4) or w < h:
            raise InputError(f"toolpaths: extrusion width {w:.3f} mm is narrower than the layer "
                             f"height {h:.3f} mm (toolpaths.extrusion_width_factor)")
        region = sl.region if sl.region is not None else MultiPolygon()
        if not region.is_empty and not region.is_valid:
            region = shapely.make_valid(region)
        grid = float(shapely.get_precision(region))
        if settings.resolution_mm > 0 and not region.is_empty:
            region = simplified(_floating(region), settings.resolution_mm)
        out.append(_LayerGeometry(index=sl.index, z_bottom_mm=float(sl.z_bottom_mm),
                                  z_top_mm=float(sl.z_top_mm), region=_floating(region),
                                  width_mm=w, spacing_mm=flow_spacing_mm(w, h), grid_mm=grid))
    return out


def _floating(geom: BaseGeometry | None) -> BaseGeometry | None:
    """``geom`` with the same coordinates in floating precision.

    The slicer hands regions over on its precision grid (GEOS then overlays them
    by snap-rounding, robust but 5-10x slower on a few thousand vertices). The
    per-layer work runs in floating precision on those on-grid coordinates, and
    only where GEOS fails there again on the grid (:func:`_on_grid`)."""
    if geom is None or shapely.get_precision(geom) == 0:
        return geom
    return shapely.set_precision(geom, 0.0, mode="pointwise")


def _on_grid(geom: BaseGeometry | None, grid_mm: float) -> BaseGeometry | None:
    """``geom`` on a ``grid_mm`` precision grid (valid there), for the retry after
    a GEOS failure in floating precision; ``grid_mm <= 0`` leaves it as it is."""
    if geom is None or grid_mm <= 0 or geom.is_empty or shapely.get_precision(geom) >= grid_mm:
        return geom
    return snapped(geom, grid_mm)


def _grid_of(layer: _LayerGeometry) -> float:
    """The grid a layer's work falls back to: its region's own (a repaired layer's)
    or the slicer's."""
    return max(float(shapely.get_precision(layer.region)), layer.grid_mm)
