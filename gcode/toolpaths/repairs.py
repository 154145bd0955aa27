"""Repairs: a GEOS failure in one layer's work costs that layer a repair (its region snapped
to the repair grid and the work done again), never the job; each repair is a note."""

from __future__ import annotations

import dataclasses

import shapely
from shapely.errors import GEOSException
from shapely.geometry import MultiPolygon
from shapely.geometry.base import BaseGeometry

from gcode.geometry import geos_reason, polygons_of, snapped
from gcode.settings import ToolpathSettings
from gcode.toolpaths.layer import _LayerGeometry
from gcode.toolpaths.skins import _solid_regions
from gcode.toolpaths.walls import _IslandWalls


def _union_repaired(a: BaseGeometry, b: BaseGeometry, layer: _LayerGeometry, what: str,
                    settings: ToolpathSettings, notes: list[str],
                    b_valid: bool = False) -> BaseGeometry:
    """``a`` ∪ ``b``; on a GEOS failure the union of both snapped to the repair
    grid (then 10x, 100x it), and failing that ``a`` alone, with a note each.
    Where the two are valid and do not meet (a part and its support, which keeps
    its distance from it; a body and an interface apart) their polygons are put
    together as they are: the same set, without an overlay (on the bunny 0.02 s of
    checks in place of 0.22 s of part-and-support unions; its body and interface
    meet on 188 of 397 layers); ``b_valid``: ``b`` is known to be valid."""
    try:
        if (a.is_empty or b.is_empty or not shapely.intersects(a, b)) and \
                shapely.is_valid(a) and (b_valid or shapely.is_valid(b)):
            return MultiPolygon(polygons_of(a) + polygons_of(b))
        return shapely.union(a, b)
    except GEOSException as exc:
        reason = geos_reason(exc)
    where = f"layer {layer.index} (z {layer.z_top_mm:.2f} mm): geometry error ({reason}) in " \
            f"the union of {what}"
    for grid in _LayerRepairs(settings.repair_grid_mm).grids_mm:
        try:
            out = shapely.union(snapped(a, grid), snapped(b, grid))
        except GEOSException:
            continue
        notes.append(f"{where}; both were snapped to a {grid:g} mm grid and joined again")
        return out
    notes.append(f"{where} that no repair grid fixes; the first is used alone")
    return a


class _LayerRepairs:
    """A GEOS failure in one layer's work (a ``TopologyException`` on a nearly
    degenerate region) costs that layer a repair, never the job: its region is
    made valid and snapped to ``grid_mm`` (then 10x, 100x that) and the work is
    done again on the repaired layer, which replaces it; what was done is one
    note per layer (the stage's warnings). A layer no grid repairs is left
    empty, with a note saying so."""

    def __init__(self, grid_mm: float):
        self.grids_mm = (grid_mm, 10.0 * grid_mm, 100.0 * grid_mm)
        self.notes: list[str] = []

    def run(self, layers: list[_LayerGeometry], i: int, work):
        """``work(layers[i], None)``; on a GEOS failure ``work(repaired, grid_mm)``."""
        try:
            return work(layers[i], None)
        except GEOSException as exc:
            reason = geos_reason(exc)
        layer = layers[i]
        for grid in self.grids_mm:
            try:
                fixed = dataclasses.replace(layer, region=snapped(layer.region, grid))
                result = work(fixed, grid)
            except GEOSException:
                continue
            layers[i] = fixed
            self.notes.append(f"layer {layer.index} (z {layer.z_top_mm:.2f} mm): geometry error "
                              f"({reason}); its region was snapped to a {grid:g} mm grid and "
                              f"done again (area {layer.region.area:.2f} -> "
                              f"{fixed.region.area:.2f} mm^2)")
            return result
        layers[i] = dataclasses.replace(layer, region=MultiPolygon())
        self.notes.append(f"layer {layer.index} (z {layer.z_top_mm:.2f} mm): geometry error "
                          f"({reason}) that no repair grid up to {self.grids_mm[-1]:g} mm "
                          f"fixes; the layer is left empty")
        return work(layers[i], self.grids_mm[-1])

    def solid_regions(self, layers: list[_LayerGeometry], inner: list[list[_IslandWalls]],
                      settings: ToolpathSettings, workers: int = 1,
                      weights=None) -> list[BaseGeometry | None]:
        """:func:`_solid_regions` (it overlays neighbouring layers; on ``workers``
        processes, ``weights`` as :func:`gcode.parallel.layer_map`'s); on a GEOS
        failure, again here with every region and inside snapped to the repair
        grid, and failing that every layer solid."""
        try:
            return _solid_regions(layers, inner, settings, workers, weights)
        except GEOSException as exc:
            reason = geos_reason(exc)
        grid = self.grids_mm[0]
        fixed = [dataclasses.replace(g, region=snapped(g.region, grid)) for g in layers]
        walls = [[dataclasses.replace(w, inside=snapped(w.inside, grid)) for w in ws]
                 for ws in inner]
        try:
            out = _solid_regions(fixed, walls, settings)
            self.notes.append(f"top/bottom skins: geometry error ({reason}); regions snapped to "
                              f"a {grid:g} mm grid and done again")
            return out
        except GEOSException:
            self.notes.append(f"top/bottom skins: geometry error ({reason}) that the repair "
                              f"grid does not fix; every layer's infill is solid")
            return [None] * len(layers)


def _repaired_alone(layers: list[_LayerGeometry], i: int, grid_mm: float, work):
    """:meth:`_LayerRepairs.run` on layer i alone, wherever it runs (a worker or this
    process): (result, the layer as repaired or None, the repair's notes), for the
    caller to adopt."""
    local = _LayerRepairs(grid_mm)
    one = [layers[i]]
    result = local.run(one, 0, work)
    return result, (one[0] if local.notes else None), local.notes
