"""Robust geometry (issue 14, items 1 and 10): regions valid and on the slicer's
precision grid; a GEOS failure in one layer is repaired and reported, never a
failed job; open and non-manifold meshes keep every layer's area."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh

from conftest import model_path
from gcode.mesh import load_mesh, mesh_from_triangles, mesh_from_trimesh
from gcode.settings import PrinterSettings, SlicerSettings, SupportSettings, ToolpathSettings
from gcode.slicer import (place_mesh, placed_as_is, slice_mesh, snap_regions, solid_for_slicing,
                          uniform_plan)
from gcode.supports import plan_supports
from gcode.toolpaths import generate_toolpaths, line_area_mm2
from gcode.types import NON_MODEL_KINDS
from test_toolpaths import stack

PRINTER = PrinterSettings()
SLICER = SlicerSettings()
DATA = Path(__file__).parents[1] / "data"


def on_grid(region, grid_mm) -> bool:
    xy = shapely.get_coordinates(region)
    return bool(np.abs(xy / grid_mm - np.round(xy / grid_mm)).max() < 1e-6)


def ring_checks(region):
    assert shapely.is_valid(region)
    for poly in region.geoms:
        assert poly.exterior.is_ccw
        assert all(not ring.is_ccw for ring in poly.interiors)


def through_toolpaths(mesh, direction, layer_height_mm):
    """Slice, supports and toolpaths as the pipeline runs them."""
    solid = solid_for_slicing(mesh, SLICER)
    placed = place_mesh(solid, direction, PRINTER)
    plan = uniform_plan(placed.height_mm, layer_height_mm, PRINTER.first_layer_height_mm)
    sliced = slice_mesh(placed, plan, SLICER)
    supports = plan_supports(sliced, SupportSettings(), name=mesh.name)
    return sliced, generate_toolpaths(sliced, ToolpathSettings(), PRINTER, name=mesh.name,
                                      supports=supports)


# ---------------------------------------------------------------- item 1

@pytest.mark.parametrize("direction", [
    # (before: TopologyException: found non-noded intersection at island.difference(covered)
    # in toolpaths._walls_and_inside)
    (-0.8967022761251738, -0.4416644114201207, 0.029284393059288184),
    # (before: IllegalArgumentException: Invalid number of points in LinearRing, in the
    # supports' clip_by_rect)
    (0.16021416297716448, -0.818128926665578, 0.5522648652001644),
])
def test_self_intersecting_open_teapot_gets_toolpaths(direction):
    mesh = load_mesh(model_path("teapot.stl"))
    assert not mesh.is_closed
    sliced, toolpaths = through_toolpaths(mesh, direction, 0.3)
    grid = SLICER.precision_grid_mm
    assert any("replaced by their union" in w for w in sliced.warnings)  # self-intersecting
    for layer in sliced.layers:
        ring_checks(layer.region)
        assert on_grid(layer.region, grid)
        assert shapely.get_precision(layer.region) == grid
    assert len(toolpaths.layers) == len(sliced.layers)
    printed = [layer for layer in toolpaths.layers if layer.paths]
    assert len(printed) >= len(sliced.layers) - 1


def test_overlapping_support_pieces_are_made_valid():
    # on the grid, this direction at 0.12 mm still failed in the supports (before:
    # "TopologyException: side location conflict": the simplified column pieces
    # overlapped, an invalid MultiPolygon met the interface's intersection)
    mesh = load_mesh(model_path("teapot.stl"))
    direction = (-0.48084066086736654, -0.28671759289545506, -0.8286044175484887)
    placed = place_mesh(solid_for_slicing(mesh, SLICER), direction, PRINTER)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 0.12,
                                             PRINTER.first_layer_height_mm), SLICER)
    plan = plan_supports(sliced, SupportSettings(), name=mesh.name)
    for layer in plan.layers:
        assert shapely.is_valid(layer.body) and shapely.is_valid(layer.interface)
    assert plan.support_layers > 0


def test_snapping_moves_an_area_by_at_most_perimeter_times_grid():
    tm = trimesh.creation.cylinder(radius=7.3, height=3.0, sections=97)
    mesh = mesh_from_trimesh("cyl", tm)
    placed = place_mesh(mesh, (0.3, 0.1, 0.95), PRINTER)
    coarse = SlicerSettings(precision_grid_mm=1e-3)
    plan = uniform_plan(placed.height_mm, 0.5, 0.5)
    fine = slice_mesh(placed, plan, SlicerSettings(precision_grid_mm=1e-9))
    snapped = slice_mesh(placed, plan, coarse)
    for a, b in zip(fine.layers, snapped.layers):
        assert on_grid(b.region, 1e-3) and not on_grid(a.region, 1e-3)
        ring_checks(b.region)
        bound = a.region.length * 1e-3
        assert abs(a.region.area - b.region.area) <= bound
        assert a.region.symmetric_difference(b.region).area <= bound


def test_a_speck_that_rounds_to_one_grid_point_is_snapped_away():
    # before: IllegalArgumentException: Invalid number of points in LinearRing found 2 in
    # snap_regions' remove_repeated_points (the holey torus at full size in direction
    # (0.5718879113983445, -0.7598891615414897, -0.309051256215229), found by the long run)
    grid = SLICER.precision_grid_mm
    # the piece that layer held: three points within 1e-13 mm (area 6e-28 mm^2), valid
    speck = shapely.Polygon([(118.35100172646167, 121.99710591306305),
                             (118.35100172646176, 121.99710591306301),
                             (118.35100172646167, 121.99710591306307)])
    square = shapely.MultiPolygon([shapely.box(100, 100, 110, 110), speck])
    plain = shapely.MultiPolygon([shapely.box(30, 0, 35, 5)])
    assert square.is_valid
    out = snap_regions(np.array([square, plain], dtype=object), grid)
    for region in out:
        assert region.geom_type == "MultiPolygon" and on_grid(region, grid)
        ring_checks(region)
    assert out[0].area == pytest.approx(100.0) and out[1].area == 25.0


def test_a_layer_geos_fails_on_is_repaired_and_reported():
    # a real teapot layer (the slicer's region before it snapped to its grid) on which
    # GEOS raises "found non-noded intersection" in the walls' difference
    region = shapely.from_wkb((DATA / "teapot-layer-geos-failure.wkb.hex").read_text().strip())
    assert region.is_valid
    # GEOS fails on this region as simplified to 0.0125 mm (the resolution it was found
    # at; the default is coarser now, and the region simplified to it passes)
    settings = ToolpathSettings(resolution_mm=0.0125)
    toolpaths = generate_toolpaths(stack([region] * 3, heights=[0.12] * 3, first=0.12),
                                   settings, PRINTER)
    notes = [w for w in toolpaths.warnings if "geometry error" in w]
    assert len(notes) == 3
    for i, note in enumerate(notes):
        assert note.startswith(f"test: layer {i} (z {0.12 * (i + 1):.2f} mm): geometry error "
                               "(TopologyException")
        assert f"snapped to a {settings.repair_grid_mm:g} mm grid" in note
    for layer in toolpaths.layers:
        # three layers: all skin, so the extruded volume is the region's (within the
        # walls' rounding at the corners)
        volume = sum(p.length_mm * line_area_mm2(p.width_mm, layer.height_mm)
                     for p in layer.paths if p.kind not in NON_MODEL_KINDS)
        assert volume == pytest.approx(region.area * layer.height_mm, rel=0.03)
        assert abs(layer.region_area_mm2 - region.area) <= region.length * settings.repair_grid_mm


# ---------------------------------------------------------------- item 10

def face_rings(tm, seeds, rings):
    """Facets within ``rings`` steps (across edges) of the ``seeds`` facets."""
    neighbours = [[] for _ in range(len(tm.faces))]
    for a, b in tm.face_adjacency:
        neighbours[a].append(b)
        neighbours[b].append(a)
    out = set()
    for seed in seeds:
        grown = {int(seed)}
        for _ in range(rings):
            grown |= {n for f in grown for n in neighbours[f]}
        out |= grown
    return np.array(sorted(out), dtype=np.int64)


def scan_damage(tm, holes, rings, seed, flip_fraction=0.3, fins=20):
    """``tm``'s triangles made into a bad scan on purpose: ``holes`` holes of
    ``rings`` facet rings punched, ``flip_fraction`` of the facets around them
    wound the wrong way, ``fins`` non-manifold fins (a third facet on an edge,
    into the part), and some facets twice."""
    rng = np.random.default_rng(seed)
    tris = np.array(tm.triangles)
    removed = face_rings(tm, rng.choice(len(tm.faces), holes, replace=False), rings)
    kept = np.setdiff1d(np.arange(len(tris)), removed)
    near = np.setdiff1d(face_rings(tm, removed, 2), removed)
    flip = near[rng.random(len(near)) < flip_fraction]
    tris[flip] = tris[flip][:, ::-1]
    out = [tris[kept], tris[rng.choice(kept, 10, replace=False)]]
    centre = np.asarray(tm.vertices).mean(axis=0)
    for f in rng.choice(kept, fins, replace=False):
        a, b, _ = tris[f]
        out.append(np.array([[a, b, 0.7 * (a + b) / 2 + 0.3 * centre]]))
    return np.concatenate(out)


def layer_ratios(reference_mesh, mesh, direction, layer_height_mm):
    """Per layer, the section area of ``mesh`` over the closed reference's at the
    same heights (layers where the reference has at least 5 % of its largest)."""
    ref = place_mesh(reference_mesh, direction, PRINTER)
    placed = place_mesh(solid_for_slicing(mesh, SLICER), direction, PRINTER)
    plan = uniform_plan(min(ref.height_mm, placed.height_mm), layer_height_mm,
                        layer_height_mm)
    sliced = slice_mesh(placed, plan, SLICER)
    truth = slice_mesh(ref, plan, SLICER)
    a = np.array([layer.region.area for layer in sliced.layers])
    r = np.array([layer.region.area for layer in truth.layers])
    for layer in sliced.layers:
        ring_checks(layer.region)
    big = r >= 0.05 * r.max()
    return a[big] / r[big], sliced


@pytest.mark.parametrize("shape, direction, holes, rings", [
    ("sphere", (0.0, 0.0, 1.0), 10, 3),
    ("torus", (0.0, 0.0, 1.0), 12, 2),
    ("torus", (0.0, 1.0, 0.0), 12, 3),
])
def test_open_non_manifold_shapes_keep_every_layer(shape, direction, holes, rings):
    # before: whole layers empty (the open chains round the holes could not be
    # closed and were dropped; the mis-wound facets keep the holes from being capped)
    tm = (trimesh.creation.icosphere(subdivisions=4, radius=20.0) if shape == "sphere" else
          trimesh.creation.torus(major_radius=20.0, minor_radius=8.0, major_sections=96,
                                 minor_sections=32))
    closed = mesh_from_trimesh(shape, tm)
    assert closed.is_closed
    scan = mesh_from_triangles(f"{shape}-scan", scan_damage(tm, holes, rings, seed=2))
    assert not scan.is_closed and any("non-manifold" in w for w in scan.warnings)
    ratios, sliced = layer_ratios(closed, scan, direction, 0.5)
    # the holes are closed straight across, so a layer may lose the sliver a
    # chord cuts off; no layer loses more, none gains (the torus keeps its hole)
    assert ratios.min() >= 0.85 and ratios.max() <= 1.01
    assert np.median(ratios) >= 0.995
    assert any("decided by the facets' winding number" in w for w in sliced.warnings)
    assert not any("were dropped" in w for w in sliced.warnings)


def test_low_resolution_bunny_with_holes_keeps_every_layer():
    # the model: a low-resolution scan (the bunny's vertices clustered on a
    # 2 mm grid: ~70 holes, non-manifold edges) with more holes punched, mis-wound
    # facets and fins. Before, 6 layers fell from ~4,400 to ~100 mm^2.
    bunny = solid_for_slicing(load_mesh(model_path("bunny.stl")), SLICER)
    low = mesh_from_triangles("low-bunny", np.round(bunny.vertices[bunny.faces] / 2.0) * 2.0)
    holes = [int(m.group(1)) for w in low.warnings if (m := re.match(r"open mesh: (\d+) holes", w))]
    assert not low.is_closed and 50 <= holes[0] <= 90
    assert any("non-manifold" in w for w in low.warnings)
    # the low-resolution bunny follows the full one (the clustering moves the surface
    # by at most sqrt(3) mm: thin ears and the base differ, no layer is lost)
    ratios, _ = layer_ratios(bunny, low, (0.0, 1.0, 0.0), 1.0)
    assert ratios.min() >= 0.7 and ratios.max() <= 1.3
    tm = trimesh.Trimesh(low.vertices, low.faces, process=False)
    scan = mesh_from_triangles("bunny-scan", scan_damage(tm, 70, 1, seed=3, fins=10))
    ratios, sliced = layer_ratios(low, scan, (0.0, 1.0, 0.0), 1.0)
    assert ratios.min() >= 0.95 and ratios.max() <= 1.05
    assert not any("were dropped" in w for w in sliced.warnings)


def planar_winding_area(segments: np.ndarray, box, grid_mm: float) -> float:
    """The area where the winding number of the directed ``segments`` (the signed
    angle each subtends about a point, over 2 pi) is above 1/2, counted on a
    ``grid_mm`` grid of cell centres over ``box`` (x0, y0, x1, y1). A slow, obvious
    path, written apart from the slicer's: every grid point against every segment."""
    x0, y0, x1, y1 = box
    gx, gy = np.meshgrid(np.arange(x0, x1, grid_mm) + grid_mm / 2,
                         np.arange(y0, y1, grid_mm) + grid_mm / 2)
    px, py = gx.ravel()[:, None], gy.ravel()[:, None]
    ux, uy = segments[None, :, 0, 0] - px, segments[None, :, 0, 1] - py
    vx, vy = segments[None, :, 1, 0] - px, segments[None, :, 1, 1] - py
    turn = np.arctan2(ux * vy - uy * vx, ux * vx + uy * vy).sum(axis=1) / (2 * math.pi)
    return float((turn > 0.5).sum()) * grid_mm * grid_mm


@pytest.fixture(scope="module")
def low_bunny():
    bunny = solid_for_slicing(load_mesh(model_path("bunny.stl")), SLICER)
    return mesh_from_triangles("low-bunny", np.round(bunny.vertices[bunny.faces] / 2.0) * 2.0)


@pytest.mark.parametrize("direction", [
    # before: layer 59 (z 59.5 mm) came out 32 mm^2 of 3,092: the gap closer's
    # loops touched themselves at non-manifold vertices, make_valid gave a
    # GeometryCollection holding a MultiPolygon, and only its direct Polygon
    # members were kept
    (0.3, -0.5, 0.8),
    (0.7415052042025201, 0.5385471155343273, -0.4001712589507583),   # (before: layer 65 empty)
])
def test_low_resolution_bunny_layers_keep_the_facets_winding_area(low_bunny, direction):
    from orientation_cases import facet_segments

    placed = place_mesh(solid_for_slicing(low_bunny, SLICER), direction, PRINTER)
    plan = uniform_plan(placed.height_mm, 1.0, 1.0)
    sliced = slice_mesh(placed, plan, SLICER)
    assert any(layer.open_chains_closed for layer in sliced.layers)
    grid = 1.5
    for layer in sliced.layers:
        segments = facet_segments(placed.vertices, placed.mesh.faces, layer.z_cut_mm)
        box = (*segments.reshape(-1, 2).min(axis=0), *segments.reshape(-1, 2).max(axis=0))
        truth = planar_winding_area(segments, box, grid)
        # a grid count misjudges at most the cells the boundary runs through
        bound = 0.05 * truth + grid * layer.region.length / 2 + 5.0
        assert abs(layer.region.area - truth) <= bound, (layer.index, layer.region.area, truth)


# ---------------------------------------------------------------- found by the long run

def test_simplifying_a_layer_never_leaves_it_invalid():
    # the bunny's layer 50 in direction (0.605277, -0.401906, 0.687104) at 0.4 mm: GEOS's
    # topology-preserving simplifier leaves one of its holes outside its shell; before,
    # that invalid region went on to the toolpaths and failed the travel area's union
    from gcode.geometry import simplified
    from gcode.toolpaths import _floating

    region = _floating(shapely.from_wkb((DATA / "bunny-layer50-region.wkb.hex").read_text()))
    assert region.is_valid
    tolerance_mm = ToolpathSettings().resolution_mm
    out = simplified(region, tolerance_mm)
    assert out.is_valid
    assert abs(out.area - region.area) <= region.length * tolerance_mm
    assert shapely.get_num_interior_rings(shapely.get_parts(out)).sum() == \
        shapely.get_num_interior_rings(shapely.get_parts(region)).sum()


def test_a_union_geos_fails_on_is_repaired_and_reported():
    # the invalid region above, simplified as before, and that layer's support area: the
    # travel area's union of the two raised "unable to assign free hole to a shell" on a
    # worker, outside the per-layer repair, and failed the job
    from gcode.toolpaths import _LayerGeometry, _union_repaired

    part = shapely.from_wkb((DATA / "bunny-layer50-part.wkb.hex").read_text())
    support = shapely.from_wkb((DATA / "bunny-layer50-support.wkb.hex").read_text())
    with pytest.raises(shapely.errors.GEOSException):
        shapely.union(part, support)
    layer = _LayerGeometry(index=50, z_bottom_mm=20.0, z_top_mm=20.2, region=part,
                           width_mm=0.45, spacing_mm=0.4, grid_mm=1e-6)
    notes: list[str] = []
    out = _union_repaired(part, support, layer, "part and support", ToolpathSettings(), notes)
    assert out.is_valid and len(notes) == 1
    assert notes[0].startswith("layer 50 (z 20.20 mm): geometry error (TopologyException")
    fixed = shapely.make_valid(part)
    assert out.area == pytest.approx(shapely.union(fixed, support).area, rel=1e-3)


def test_a_support_plan_geos_fails_on_is_made_again_on_the_grid(monkeypatch):
    # a GEOS failure anywhere in the support planning: planned again on the repair grid
    # with a warning; where no grid helps, no support and a warning, never a failed job
    import gcode.supports as supports

    mesh = load_mesh(model_path("teapot.stl"))
    placed = place_mesh(solid_for_slicing(mesh, SLICER), (0.0, 0.0, 1.0), PRINTER)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 0.32,
                                             PRINTER.first_layer_height_mm), SLICER)
    plain = plan_supports(sliced, SupportSettings(), name="teapot.stl")
    assert plain.support_layers > 0 and not any("geometry error" in w for w in plain.warnings)
    real = supports.layer_overhang
    failing = {"grids": ()}

    def overhang(region, below, *args):
        if shapely.get_precision(region) not in failing["grids"]:
            raise shapely.errors.GEOSException("TopologyException: side location conflict at 1 2")
        return real(region, below, *args)

    monkeypatch.setattr(supports, "layer_overhang", overhang)
    failing["grids"] = (0.001,)
    again = plan_supports(sliced, SupportSettings(), name="teapot.stl")
    assert again.warnings[0] == ("teapot.stl: support planning: geometry error (TopologyException:"
                                 " side location conflict); the layers were snapped to a 0.001 "
                                 "mm grid and planned again")
    area = sum(layer.body.area + layer.interface.area for layer in plain.layers)
    assert sum(layer.body.area + layer.interface.area for layer in again.layers) == \
        pytest.approx(area, rel=0.02)
    failing["grids"] = ()
    none = plan_supports(sliced, SupportSettings(), name="teapot.stl")
    assert none.support_layers == 0 and "gets no support and no bridges" in none.warnings[0]
