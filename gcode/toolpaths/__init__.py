"""Toolpaths: layer regions in, ordered extrusion paths out.

For each :class:`gcode.types.SliceLayer` region (bed XY, mm) this stage makes

* walls: ``perimeters`` loops by inward offsets. With extrusion width ``w`` and
  layer height ``h`` a line's cross-section is a rectangle with semicircular
  ends, area ``h * (w - h * (1 - pi/4))``, so lines are spaced
  ``s = w - h * (1 - pi/4)`` apart and loop ``k`` runs at ``s/2 + k*s`` inside
  the boundary: each loop owns a strip of width ``s`` and ``length * s * h``
  is that strip's volume. Parts of the region narrower than one line get a
  single centre line (``thin_walls``) or are reported;
* top/bottom skins: the part of the inside of the walls that some layer of
  the window above/below lacks; the window is at least ``top_layers`` /
  ``bottom_layers`` layers and at least ``min_skin_thickness_mm`` thick, so
  thin (variable) layers still give a solid skin. Solid lines are spaced
  ``s`` and alternate +/- ``infill_angle_deg``;
* sparse infill: rectilinear (one direction per layer, alternating) or grid
  (both directions every layer) at ``infill_percent``, anchored to the bed so
  lines stack, neighbours joined by short extrusions inside the part
  (``connect_infill``); islands with less infill area than
  ``solid_infill_below_area_mm2`` are solid; 100 % makes every layer solid;
* skirt or brim on the first layer (``adhesion: auto``: a brim when the
  first-layer contact is small for the part's height, see :func:`choose_adhesion`);
* support (from the supports stage's :class:`gcode.types.SupportPlan`): the
  sparse body as a loop around each island with lines along X inside at the
  plan's spacing, anchored to the bed so they stack, the interface as denser
  lines along Y; bridges: the plan's
  bridge areas are cut out of the solid skin and printed as lines across
  their shortest span, with the bridge flow and speed;
* order and travel: islands nearest-first, walls (``wall_order``), then
  solid, then sparse infill; a loop starts at its seam (``seam_position``, :mod:`.seams`:
  aligned over the layers by default, or rear, random, or the vertex nearest the head);
  hatch lines run column by column (one per lobe of a concave shape) as
  zigzags whose connectors run in the lane half a spacing inside the area
  (:func:`zigzag`; never on a wall, volume-exact for solid lines), narrow
  solid bands and thin parts as lines along them (never narrower than half
  the nozzle), and each island's lines as a nearest-neighbour tour improved
  by 2-opt (:func:`order_polylines`); a travel retracts when it leaves the
  part or (without ``combing``) is longer than ``retract_min_travel_mm``.

Paths are simplified to ``resolution_mm`` (no segment shorter than it where a
vertex can go). Geometry is shapely (GEOS) plus numpy; this package knows
nothing about G-code.

One module per concern; :func:`generate_toolpaths` (here) runs them layer by layer:

* :mod:`.layer`: a layer's region and line width (:class:`_LayerGeometry`), the flow
  formulas, the stage's shared constants;
* :mod:`.walls`: wall loops and thin walls;
* :mod:`.skins`: the solid (skin) region of each layer, narrow strips, bridges;
* :mod:`.infill`: each island's skin, sparse infill and bridge lines (:class:`_Island`);
* :mod:`.hatching`: parallel lines clipped to a region, in zigzag order;
* :mod:`.joining`: zigzag connectors in the lanes, joins along a tour, merged stubs;
* :mod:`.ordering`: islands and lines in print order (nearest neighbour, 2-opt);
* :mod:`.seams`: where each wall loop starts;
* :mod:`.support_lines`: the support plan's areas as lines, in order;
* :mod:`.adhesion`: skirt or brim; :mod:`.travel`: retractions;
* :mod:`.repairs`: a GEOS failure costs a layer a repair, never the job;
* :mod:`.polylines`: numpy polylines (rings, short segments).

Geometry shared with the other stages (the polygons in a geometry, validity repair,
simplification) is :mod:`gcode.geometry`; the tolerances are :mod:`gcode.tolerances`.
Imports the earlier stages' records and settings (:mod:`gcode.types`,
:mod:`gcode.settings`), :mod:`gcode.geometry`, :mod:`gcode.parallel` and itself; never a
later stage (the writer, the pipeline) nor :mod:`daemon`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from shapely.geometry import MultiPolygon

from gcode.errors import InputError
from gcode.geometry import polygons_of, snapped
from gcode.settings import PrinterSettings, ToolpathSettings
from gcode.tolerances import BUILD_VOLUME_MM
from gcode.toolpaths.adhesion import _adhesion_around, choose_adhesion
from gcode.toolpaths.hatching import hatch, hatch_reference
from gcode.toolpaths.infill import _layer_islands
from gcode.toolpaths.joining import join_adjacent, join_ordered, lanes_of, merge_stubs, zigzag
from gcode.toolpaths.layer import (_floating, _LayerGeometry, _layer_geometry, flow_spacing_mm,
                                   flow_width_mm, line_area_mm2)
from gcode.toolpaths.ordering import _order_islands, order_polylines
from gcode.toolpaths.polylines import drop_short_segments
from gcode.toolpaths.repairs import _LayerRepairs, _repaired_alone, _union_repaired
from gcode.toolpaths.seams import SeamPlacer
from gcode.toolpaths.skins import _narrow_strips
from gcode.toolpaths.support_lines import _support_lines, _support_paths
from gcode.toolpaths.travel import _retract_flags
from gcode.toolpaths.walls import _centre_line, _walls_and_inside
from gcode.types import ExtrusionPath, LayerToolpaths, SlicedModel, SupportPlan, Toolpaths

# the stage's public names (``from gcode.toolpaths import ...``); the tests also import a few
# of its modules' own names from here, three of them (_centre_line, _floating,
# _narrow_strips) imported above for that alone
__all__ = ["choose_adhesion", "drop_short_segments", "flow_spacing_mm", "flow_width_mm",
           "generate_toolpaths", "hatch", "hatch_reference", "join_adjacent", "join_ordered",
           "lanes_of", "line_area_mm2", "merge_stubs", "order_polylines", "polygons_of",
           "snapped", "zigzag"]


def generate_toolpaths(sliced: SlicedModel, settings: ToolpathSettings,
                       printer: PrinterSettings, name: str | None = None,
                       supports: SupportPlan | None = None) -> Toolpaths:
    """All layers' ordered extrusion paths for a sliced model (and its supports, if planned).

    The work that needs no nozzle position runs on ``settings.workers`` processes
    (:func:`gcode.parallel.layer_map`, forked: they inherit the layers and the
    support plan), in three passes: each layer's walls and inside, each layer's
    skin region (an overlay with the layers of its skin window), then each layer's
    islands (skins, infill, bridges), the area its travels may cross and its support
    lines' geometry. What depends on where the nozzle is (adhesion, the support
    lines' order, the islands' order, retractions)
    is done here, layer by layer in print order, as the workers' results arrive.
    Results come back as the per-layer functions return them, and a repaired layer
    (:class:`_LayerRepairs`) with its note, so the G-code does not depend on the
    number of workers.
    """
    from gcode.parallel import layer_map, worker_count

    name = name or sliced.placed.mesh.name
    workers = worker_count(settings.workers)
    layers, warnings = _checked_layers(sliced, settings, printer, supports, name)
    adhesion, adhesion_reason, contact, adhesion_warnings = choose_adhesion(sliced, settings, name)
    warnings.extend(adhesion_warnings)
    min_width = printer.nozzle_diameter_mm / 2.0    # no line is narrower
    repairs = _LayerRepairs(settings.repair_grid_mm)

    def adopt(i: int, fixed, notes) -> None:
        if fixed is not None:
            layers[i] = fixed
        repairs.notes.extend(notes)

    outline, weights = _layer_costs(layers, supports)

    # pass 1: walls and inside of every layer
    inner = []
    for i, (walls, fixed, notes) in enumerate(layer_map(
            lambda i: _repaired_alone(layers, i, settings.repair_grid_mm,
                                      lambda g, grid: _walls_and_inside(g, settings, min_width)),
            len(layers), workers, outline)):
        adopt(i, fixed, notes)
        inner.append(walls)
    solid = repairs.solid_regions(layers, inner, settings, workers, outline)

    # pass 2: each layer's islands and support area on the workers, ordered here
    position = (printer.bed_x_mm / 2.0, printer.bed_y_mm / 2.0)
    seams = SeamPlacer(settings.seam_position, settings.resolution_mm)
    out: list[LayerToolpaths] = []
    thin_lost_mm2 = 0.0
    for i, (islands, lost, fixed, notes, support_area, within, support_lines) in enumerate(
            layer_map(lambda i: _layer_parts(i, layers, inner, solid, settings, supports,
                                             min_width), len(layers), workers, weights)):
        layer = layers[i]
        paths: list[ExtrusionPath] = []
        if i == 0 and adhesion != "none":
            paths.extend(_adhesion_around(layers, layer, support_area, adhesion, settings,
                                          printer, warnings))
            if paths:
                position = tuple(paths[-1].points[-1])
        if support_lines is not None:
            paths.extend(_support_paths(support_lines, position))
            if paths:
                position = tuple(paths[-1].points[-1])
        adopt(i, fixed, notes)
        layer = layers[i]
        thin_lost_mm2 += lost
        seams.next_layer(layer.index)
        paths.extend(_order_islands(islands, position, settings.wall_order, seams))
        if paths:
            position = tuple(paths[-1].points[-1])
        retract = _retract_flags(paths, within, settings, out[-1] if out else None)
        out.append(LayerToolpaths(index=layer.index, z_mm=layer.z_top_mm,
                                  height_mm=layer.z_top_mm - layer.z_bottom_mm,
                                  paths=tuple(paths), retract=tuple(retract),
                                  region_area_mm2=float(layer.region.area)))
    if thin_lost_mm2 > 0.5:
        warnings.append(f"{name}: {thin_lost_mm2:.1f} mm^2 of layer area (summed over layers) "
                        "is too thin for a wall and is not printed")
    warnings.extend(f"{name}: {note}" for note in repairs.notes)
    _check_bed(out, printer, name)
    return Toolpaths(layers=tuple(out), warnings=tuple(warnings), adhesion=adhesion,
                     adhesion_reason=adhesion_reason, contact_mm2=contact)


def _checked_layers(sliced: SlicedModel, settings: ToolpathSettings, printer: PrinterSettings,
                    supports: SupportPlan | None,
                    name: str) -> tuple[list[_LayerGeometry], list[str]]:
    """The layers as the stage sees them (:func:`_layer_geometry`), refused when there is
    nothing to print, and the warning for empty lowest layers."""
    layers = _layer_geometry(sliced.layers, settings, printer)
    if supports is not None and len(supports.layers) != len(layers):
        raise ValueError(f"support plan has {len(supports.layers)} layers, the model {len(layers)}")
    if not layers:
        raise InputError(f"{name}: nothing to print: the slicer produced no layers")
    warnings: list[str] = []
    empty = next((i for i, g in enumerate(layers) if not g.region.is_empty), len(layers))
    if empty == len(layers):
        raise InputError(f"{name}: nothing to print: every layer's region is empty")
    if empty > 0:
        warnings.append(f"{name}: the lowest {empty} layers are empty: the part starts "
                        f"{layers[empty].z_bottom_mm:.2f} mm above the bed, unsupported")
    return layers, warnings


def _layer_costs(layers: list[_LayerGeometry],
                 supports: SupportPlan | None) -> tuple[np.ndarray, np.ndarray]:
    """Each layer's cost, for chunks of about equal cost (:func:`gcode.parallel.layer_map`):
    its outline's vertices (pass 1), and those plus its support's (pass 2: islands of
    support are many and small; the bunny's lowest layers are the dearest for both)."""
    outline = shapely.get_num_coordinates(np.array([g.region for g in layers], dtype=object))
    weights = outline.astype(np.float64)
    if supports is not None:
        weights += shapely.get_num_coordinates(np.array(
            [x for sl in supports.layers for x in (sl.body, sl.interface)], dtype=object)
        ).reshape(-1, 2).sum(axis=1)
    return outline, weights


def _layer_parts(i: int, layers: list[_LayerGeometry], inner: list, solid: list,
                 settings: ToolpathSettings, supports: SupportPlan | None, min_width: float):
    """Layer i's work that needs no nozzle position (on a worker): (islands, area too thin
    for walls, the layer as repaired or None, the repairs' notes, its support area, the area
    its travels may cross, its support lines or None)."""
    support = supports.layers[i] if supports is not None else None
    bridges = support.bridges if support is not None else ()

    def islands_of(g: _LayerGeometry, grid: float | None):
        if grid is None:
            return _layer_islands(g, inner[i], solid[i], settings, bridges, supports,
                                  min_width)
        return _layer_islands(g, _walls_and_inside(g, settings, min_width),
                              snapped(solid[i], grid), settings, tuple(dataclasses.replace(
                                  b, region=snapped(b.region, grid)) for b in bridges),
                              supports, min_width)
    (islands, lost), fixed, notes = _repaired_alone(layers, i, settings.repair_grid_mm,
                                                    islands_of)
    layer = fixed if fixed is not None else layers[i]
    notes = list(notes)
    before = len(notes)
    support_area = (_union_repaired(support.body, support.interface, layer,
                                    "support body and interface", settings, notes)
                    if support is not None else MultiPolygon())
    # a union (or disjoint valid parts put together) is valid; the first part alone
    # after a failed repair may not be
    within = layer.region if support_area.is_empty else _union_repaired(
        layer.region, support_area, layer, "part and support (travel area)", settings, notes,
        b_valid=len(notes) == before)
    lines = (_support_lines(layers[i], support, supports, settings)
             if support is not None and not support_area.is_empty else None)
    return islands, lost, fixed, notes, support_area, within, lines


def _check_bed(layers: list[LayerToolpaths], printer: PrinterSettings, name: str) -> None:
    tol = BUILD_VOLUME_MM
    for layer in layers:
        if layer.z_mm > printer.max_z_mm + tol:
            raise InputError(f"{name}: layer {layer.index} at z = {layer.z_mm:.3f} mm is above "
                             f"the printer's {printer.max_z_mm:g} mm")
    pts = [p.points for layer in layers for p in layer.paths]
    if not pts:
        return
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    if lo[0] < -tol or lo[1] < -tol or hi[0] > printer.bed_x_mm + tol or hi[1] > printer.bed_y_mm + tol:
        raise InputError(f"{name}: paths span x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f} "
                         f"mm and leave the {printer.bed_x_mm:g} x {printer.bed_y_mm:g} mm bed")
