"""Slicer: closed forms (cube, cylinder, sphere, torus), exact cuts through
vertices and facets, layer plans, placement, gap closing, measured volume
error. Cross-checks against trimesh live in test_slicer_models.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import trimesh

from gcode.errors import InputError
from gcode.mesh import mesh_from_trimesh, mesh_from_triangles
from gcode.settings import PrinterSettings, SlicerSettings
from gcode.slicer import (adaptive_plan, cross_sections, measure_volume_error, mesh_edges,
                          place_mesh, placed_as_is, rotation_to_z, slice_mesh, uniform_plan)
from gcode.types import LayerPlan

PRINTER = PrinterSettings()
CENTRE = np.array([PRINTER.bed_x_mm / 2, PRINTER.bed_y_mm / 2])
GRID_MM = SlicerSettings().precision_grid_mm


def on_grid(area_mm2, perimeter_mm):
    """``area_mm2`` up to the slicer's snapping to its precision grid: a vertex
    moves at most grid / sqrt(2), so an area by at most perimeter x grid."""
    return pytest.approx(area_mm2, rel=0, abs=perimeter_mm * GRID_MM)


def ngon_perimeter(n, r):
    return 2 * n * r * math.sin(math.pi / n)


def sliced_upright(tm, h=0.5, first=None, settings=SlicerSettings()):
    mesh = mesh_from_trimesh("shape", tm)
    placed = place_mesh(mesh, (0.0, 0.0, 1.0), PRINTER)
    plan = uniform_plan(placed.height_mm, h, first or h)
    return placed, slice_mesh(placed, plan, settings)


def ring_checks(region):
    """Every region is valid, shells CCW, holes CW."""
    assert shapely.is_valid(region)
    for poly in region.geoms:
        assert poly.exterior.is_ccw
        for ring in poly.interiors:
            assert not ring.is_ccw


# ---------------------------------------------------------------- closed forms

def test_cube_gives_the_same_square_at_every_layer():
    placed, sliced = sliced_upright(trimesh.creation.box((10.0, 20.0, 30.0)), h=0.3, first=0.3)
    assert len(sliced.layers) == 100
    square = shapely.box(CENTRE[0] - 5, CENTRE[1] - 10, CENTRE[0] + 5, CENTRE[1] + 10)
    for layer in sliced.layers:
        assert len(layer.region.geoms) == 1
        assert layer.region.area == pytest.approx(200.0, rel=1e-12)
        assert layer.region.symmetric_difference(square).area < 1e-9
        ring_checks(layer.region)
    assert sliced.warnings == ()


def test_cylinder_area_is_pi_r_squared():
    r = 10.0
    _, sliced = sliced_upright(trimesh.creation.cylinder(radius=r, height=25.0, sections=256))
    areas = np.array([layer.region.area for layer in sliced.layers])
    assert len(areas) == 50
    assert np.abs(areas / (math.pi * r * r) - 1).max() < 0.005
    # and the exact value for the inscribed 256-gon
    assert areas == on_grid(128 * r * r * math.sin(2 * math.pi / 256), ngon_perimeter(256, r))


def test_sphere_area_follows_pi_r2_minus_z2():
    r = 20.0
    _, sliced = sliced_upright(trimesh.creation.icosphere(subdivisions=5, radius=r))
    z = np.array([layer.z_cut_mm for layer in sliced.layers]) - r
    areas = np.array([layer.region.area for layer in sliced.layers])
    exact = math.pi * (r * r - z * z)
    # away from the poles, where the 20,480 facets follow the sphere closely
    inner = np.abs(z) < 0.9 * r
    assert inner.sum() > 60
    assert np.abs(areas[inner] / exact[inner] - 1).max() < 0.005
    assert (areas <= exact + 1e-9).all()     # the facets lie inside the sphere
    assert all(len(layer.region.geoms) == 1 for layer in sliced.layers)


def test_torus_gives_a_ring_with_a_hole_through_its_middle_layers():
    big, small = 20.0, 5.0
    tm = trimesh.creation.torus(major_radius=big, minor_radius=small,
                                major_sections=256, minor_sections=128)
    _, sliced = sliced_upright(tm, h=0.5)
    middle = [layer for layer in sliced.layers if abs(layer.z_cut_mm - small) < 0.8 * small]
    assert len(middle) >= 14
    for layer in middle:
        (poly,) = layer.region.geoms
        assert len(poly.interiors) == 1
        ring_checks(layer.region)
        w = math.sqrt(small ** 2 - (layer.z_cut_mm - small) ** 2)
        exact = math.pi * ((big + w) ** 2 - (big - w) ** 2)
        assert poly.area == pytest.approx(exact, rel=0.005)
        # the hole is the middle of the ring
        hole = shapely.Polygon(poly.interiors[0])
        assert hole.contains(shapely.Point(*CENTRE))
        assert not poly.contains(shapely.Point(*CENTRE))


def _stepped(step_z=10.0):
    """A solid of revolution: radius 10 up to z=step_z, radius 5 above, so a
    horizontal annulus of facets lies at z = step_z."""
    profile = [[0, 0], [10, 0], [10, step_z], [5, step_z], [5, 2 * step_z], [0, 2 * step_z]]
    return trimesh.creation.revolve(profile, sections=64)


def test_facet_plane_exactly_at_a_cut_height_does_not_break_the_loop():
    mesh = mesh_from_trimesh("stepped", _stepped())
    placed = placed_as_is(mesh)
    assert placed.vertices[:, 2].min() == 0.0
    # cut heights exactly on the bottom face, the step facets and the top face
    plan = LayerPlan(layers=((0.0, 0.0), (9.5, 10.5), (19.5, 20.5), (4.5, 5.5), (14.5, 15.5)))
    sliced = slice_mesh(placed, plan)
    assert [layer.z_cut_mm for layer in sliced.layers] == [0.0, 10.0, 20.0, 5.0, 15.0]
    big = 32 * 100 * math.sin(2 * math.pi / 64)      # inscribed 64-gon, r = 10
    small = 32 * 25 * math.sin(2 * math.pi / 64)     # r = 5
    areas = [layer.region.area for layer in sliced.layers]
    # a plane through vertices takes the section just below them
    assert areas[0] == 0.0
    assert areas[1] == on_grid(big, ngon_perimeter(64, 10))
    assert areas[2] == on_grid(small, ngon_perimeter(64, 5))
    assert areas[3] == on_grid(big, ngon_perimeter(64, 10))
    assert areas[4] == on_grid(small, ngon_perimeter(64, 5))
    for layer in sliced.layers[1:]:
        assert len(layer.region.geoms) == 1
        assert layer.open_chains_closed == layer.open_chains_dropped == 0
        # through the vertices: one point per vertex, none repeated; between
        # them the wall's diagonals add one point per quad
        coords = np.asarray(layer.region.geoms[0].exterior.coords)[:-1]
        assert len(coords) == (64 if layer.z_cut_mm in (10.0, 20.0) else 128)
        assert (np.abs(np.diff(coords, axis=0)).sum(axis=1) > 0).all()
    assert sliced.warnings == ()


def test_cut_through_vertices_of_an_octahedron():
    corners = np.array([[10, 0, 0], [0, 10, 0], [-10, 0, 0], [0, -10, 0]], dtype=float)
    top, bottom = np.array([0, 0, 10.0]), np.array([0, 0, -10.0])
    tris = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        tris.append([a, b, top])
        tris.append([b, a, bottom])
    mesh = mesh_from_triangles("octahedron", np.array(tris))
    assert mesh.is_closed
    placed = placed_as_is(mesh)
    regions = cross_sections(placed, [10.0, 5.0, 20.0])
    assert regions[0].area == pytest.approx(200.0, rel=1e-12)   # the equator square, exactly
    assert regions[1].area == pytest.approx(50.0, rel=1e-12)
    assert regions[2].is_empty                                  # the apex: a point, no area
    assert len(np.asarray(regions[0].geoms[0].exterior.coords)) == 5


# ---------------------------------------------------------------- plans

def test_uniform_plan_starts_with_the_first_layer_and_stays_under_the_top():
    plan = uniform_plan(10.05, 0.3, 0.2)
    layers = np.array(plan.layers)
    assert layers[0].tolist() == [0.0, 0.2]
    assert np.allclose(np.diff(layers[1:], axis=1), 0.3)
    assert (layers[1:, 0] == layers[:-1, 1]).all()           # contiguous
    assert layers[-1, 1] <= 10.05
    assert layers[-1, 1] > 10.05 - 0.3
    assert len(plan) == 1 + 32
    exact = uniform_plan(20.0, 0.2, 0.2)
    assert len(exact) == 100 and exact.layers[-1][1] == 20.0
    assert uniform_plan(0.1, 0.2, 0.3).layers == ((0.0, 0.1),)
    with pytest.raises(ValueError):
        uniform_plan(10.0, 0.0, 0.2)
    # a remainder of at least the printer's thinnest layer is printed as a thinner last layer
    topped = uniform_plan(20.0, 0.32, 0.2, min_last_layer_mm=0.08)
    assert len(topped) == 63 and topped.layers[-1] == pytest.approx((19.72, 20.0))
    assert uniform_plan(10.05, 0.3, 0.2, min_last_layer_mm=0.08).layers[-1] == pytest.approx(
        (9.8, 10.05))
    assert len(uniform_plan(9.85, 0.3, 0.2, min_last_layer_mm=0.08)) == 1 + 32   # 0.05 left
    # ... unless the last layer may take it: then it ends at the top, 0.35 mm thick
    merged = uniform_plan(9.85, 0.3, 0.2, min_last_layer_mm=0.08, max_layer_mm=0.4)
    assert len(merged) == 1 + 32 and merged.layers[-1] == pytest.approx((9.5, 9.85))


def test_adaptive_plan_is_thick_on_walls_and_thin_near_the_poles():
    printer = PrinterSettings()
    cube = place_mesh(mesh_from_trimesh("cube", trimesh.creation.box((20.0, 20.0, 20.0))),
                      (0, 0, 1), printer)
    plan = adaptive_plan(cube, printer, SlicerSettings())
    heights = np.diff(np.array(plan.layers), axis=1).ravel()
    assert plan.kind == "adaptive"
    assert heights[0] == pytest.approx(printer.first_layer_height_mm)
    assert np.allclose(heights[1:-1], printer.max_layer_height_mm)
    assert plan.layers[-1][1] == pytest.approx(20.0)          # the last one ends at the top

    sphere = place_mesh(mesh_from_trimesh("sphere", trimesh.creation.icosphere(4, 15.0)),
                        (0, 0, 1), printer)
    plan = adaptive_plan(sphere, printer, SlicerSettings())
    layers = np.array(plan.layers)
    heights = np.diff(layers, axis=1).ravel()
    assert (layers[1:, 0] == layers[:-1, 1]).all() and layers[0, 0] == 0.0
    assert layers[-1, 1] <= sphere.height_mm + 1e-9
    assert heights[1:].min() >= printer.min_layer_height_mm - 1e-9
    assert heights.max() <= printer.max_layer_height_mm + 1e-9
    steps = heights[1:] / printer.z_step_mm
    assert np.allclose(steps, np.round(steps))
    mid = np.abs((layers[:, 0] + layers[:, 1]) / 2 - 15.0)
    assert heights[mid < 3].mean() > 2 * heights[(mid > 13) & (mid < 14.5)].mean()
    # each accepted layer keeps its two sections within the threshold
    settings = SlicerSettings()
    lo = cross_sections(sphere, layers[1:-1, 0] + 1e-3, settings)
    hi = cross_sections(sphere, layers[1:-1, 1] - 1e-3, settings)
    dev = shapely.area(shapely.symmetric_difference(lo, hi))
    thick = heights[1:-1] > printer.min_layer_height_mm + 1e-9
    limit = np.maximum(settings.adaptive_area_deviation * shapely.area(lo),
                       settings.adaptive_area_threshold_mm2)
    assert (dev[thick] <= limit[thick] * 1.05).all()


# ---------------------------------------------------------------- placement

@pytest.mark.parametrize("direction", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0.3, -0.5, 0.8),
                                       (-1e-9, 1e-9, -1)])
def test_place_mesh_turns_the_direction_to_plus_z(direction):
    mesh = mesh_from_trimesh("box", trimesh.creation.box((30.0, 20.0, 10.0)))
    placed = place_mesh(mesh, direction, PRINTER)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    assert placed.rotation @ d == pytest.approx([0, 0, 1], abs=1e-9)
    assert np.allclose(placed.rotation @ placed.rotation.T, np.eye(3))
    assert np.linalg.det(placed.rotation) == pytest.approx(1.0)
    v = placed.vertices
    assert v[:, 2].min() == 0.0
    lo, hi = v.min(axis=0), v.max(axis=0)
    assert (lo[:2] + hi[:2]) / 2 == pytest.approx(CENTRE)
    assert np.allclose(v, mesh.vertices @ placed.rotation.T + placed.translation)
    height = float(np.ptp(mesh.vertices @ d))
    assert placed.height_mm == pytest.approx(height)


def test_long_part_is_turned_about_z_to_fit_the_bed():
    mesh = mesh_from_trimesh("bar", trimesh.creation.box((300.0, 10.0, 10.0)))
    placed = place_mesh(mesh, (0, 0, 1), PRINTER)
    ext = np.ptp(placed.vertices, axis=0)
    assert ext[0] <= PRINTER.bed_x_mm + 1e-6 and ext[1] <= PRINTER.bed_y_mm + 1e-6
    assert placed.rotation @ np.array([0, 0, 1.0]) == pytest.approx([0, 0, 1])


def test_part_that_does_not_fit_names_both_sizes():
    mesh = mesh_from_trimesh("huge.stl", trimesh.creation.box((400.0, 300.0, 10.0)))
    with pytest.raises(InputError) as info:
        place_mesh(mesh, (0, 0, 1), PRINTER)
    message = str(info.value)
    assert "\n" not in message and message.startswith("huge.stl: does not fit")
    assert "400.0 x 300.0" in message and "220 x 220 x 250 mm" in message
    tall = mesh_from_trimesh("tall.stl", trimesh.creation.box((10.0, 10.0, 260.0)))
    with pytest.raises(InputError, match=r"tall.stl: .*260.0 mm tall.*220 x 220 x 250 mm"):
        place_mesh(tall, (0, 0, 1), PRINTER)
    placed = place_mesh(tall, (1, 0, 0), PRINTER)     # lying down it fits
    assert placed.height_mm == pytest.approx(10.0)


def test_rotation_to_z_rejects_bad_directions():
    with pytest.raises(ValueError):
        rotation_to_z((0, 0, 0))
    with pytest.raises(ValueError):
        rotation_to_z((1, 2))


# ---------------------------------------------------------------- open meshes

def _cylinder_with_hole(sections, remove):
    tm = trimesh.creation.cylinder(radius=10.0, height=10.0, sections=sections)
    centres = tm.triangles_center
    side = np.abs(tm.face_normals[:, 2]) < 0.5
    angle = np.arctan2(centres[:, 1], centres[:, 0])
    hole = side & (np.abs(angle) < remove)
    return mesh_from_triangles("holey", tm.triangles[~hole])


def test_small_hole_is_closed_and_counted():
    mesh = _cylinder_with_hole(128, 0.03)              # one facet column: 0.5 mm gap
    assert not mesh.is_closed
    placed = placed_as_is(mesh)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0),
                        SlicerSettings(gap_close_mm=0.6, gap_close_ratio=0.0))
    assert all(layer.open_chains_closed == 1 for layer in sliced.layers)
    areas = np.array([layer.region.area for layer in sliced.layers])
    # the straight closing chord cuts one vertex off the 128-gon
    full = 64 * 100 * math.sin(2 * math.pi / 128)
    assert (areas < full).all() and (areas > full * (1 - 1e-5)).all()
    assert any("10 open contour chains were closed" in w for w in sliced.warnings)


def test_large_hole_is_closed_by_winding_number_with_a_counting_warning():
    mesh = _cylinder_with_hole(64, 0.6)                # ~12 mm gap
    placed = placed_as_is(mesh)
    strict = SlicerSettings(gap_close_mm=0.5, gap_close_ratio=0.0)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0), strict)
    # the chain is too open to close by the gap rule (issue 14 item 10: it was dropped,
    # every layer empty); the facets' winding number decides the section instead: the
    # 64-gon's vertices that the facets keep, closed by the chord across the hole
    side = np.abs(mesh.face_normals[:, 2]) < 0.5
    ids = np.unique(mesh.faces[side])
    xy = placed.vertices[ids[placed.vertices[ids, 2] < 1e-9], :2]
    kept = xy[np.argsort(np.arctan2(xy[:, 1], xy[:, 0]))]
    expected = shapely.Polygon(kept).area
    assert expected < 64 / 2 * 100 * math.sin(2 * math.pi / 64) - 10
    for layer in sliced.layers:
        assert layer.open_chains_dropped == 1
        assert layer.region.area == on_grid(expected, shapely.Polygon(kept).length)
        ring_checks(layer.region)
    assert any(w.startswith("holey: 10 open contour chains could not be closed")
               and "in 10 layers" in w and "decided by the facets' winding number" in w
               for w in sliced.warnings)
    # relative to the chain's length (~50 mm) a 12 mm gap closes at 25 %
    loose = SlicerSettings(gap_close_mm=0.5, gap_close_ratio=0.25)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0), loose)
    assert all(layer.region.area == on_grid(expected, 70.0) for layer in sliced.layers)


def test_tiny_loops_are_dropped_and_counted():
    small = trimesh.creation.box((0.05, 0.05, 5.0))
    small.apply_translation((30.0, 0, 0))
    big = trimesh.creation.box((10.0, 10.0, 5.0))
    mesh = mesh_from_trimesh("two", trimesh.util.concatenate([big, small]))
    placed = placed_as_is(mesh)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0))
    assert all(len(layer.region.geoms) == 1 for layer in sliced.layers)
    assert any("5 loops smaller than slicer.min_loop_area_mm2" in w for w in sliced.warnings)
    kept = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0),
                      SlicerSettings(min_loop_area_mm2=0.0))
    assert all(len(layer.region.geoms) == 2 for layer in kept.layers)


def test_nested_islands_alternate_shell_hole_shell():
    outer = trimesh.creation.annulus(r_min=15.0, r_max=20.0, height=4.0, sections=64)
    inner = trimesh.creation.annulus(r_min=5.0, r_max=10.0, height=4.0, sections=64)
    core = trimesh.creation.cylinder(radius=2.0, height=4.0, sections=32)
    mesh = mesh_from_trimesh("nest", trimesh.util.concatenate([outer, inner, core]))
    placed = placed_as_is(mesh)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0))
    for layer in sliced.layers:
        ring_checks(layer.region)
        polys = sorted(layer.region.geoms, key=lambda p: -p.area)
        assert [len(p.interiors) for p in polys] == [1, 1, 0]
        hole_free = sum(p.area for p in polys)
        s = lambda n, r: n / 2 * r * r * math.sin(2 * math.pi / n)
        perimeter = sum(ngon_perimeter(64, r) for r in (20, 15, 10, 5)) + ngon_perimeter(32, 2)
        assert hole_free == on_grid(s(64, 20) - s(64, 15) + s(64, 10) - s(64, 5) + s(32, 2),
                                    perimeter)


# ---------------------------------------------------------------- volume error

def test_vertical_walls_have_no_measured_volume_error():
    placed, sliced = sliced_upright(trimesh.creation.box((10.0, 20.0, 20.0)), h=0.2, first=0.2)
    assert sliced.layers[-1].z_top_mm == placed.height_mm
    assert measure_volume_error(placed, sliced, 4) == pytest.approx(0.0, abs=1e-6)


def test_unprinted_top_band_counts_in_full():
    placed, sliced = sliced_upright(trimesh.creation.box((10.0, 20.0, 10.1)), h=0.2, first=0.2)
    assert sliced.layers[-1].z_top_mm == pytest.approx(10.0)
    assert measure_volume_error(placed, sliced, 3) == pytest.approx(0.1 * 200.0, rel=1e-6)


def test_measured_volume_error_of_a_cone_matches_the_integral():
    r, height, h = 10.0, 10.0, 0.5
    tm = trimesh.creation.cone(radius=r, height=height, sections=512)
    placed, sliced = sliced_upright(tm, h=h, first=h)
    n = 512
    k = n / 2 * math.sin(2 * math.pi / n)           # polygon area = k * radius^2

    def area(z):
        return k * (r * (1 - z / height)) ** 2

    expected = 0.0
    for layer in sliced.layers:
        z = np.linspace(layer.z_bottom_mm, layer.z_top_mm, 20001)
        diff = np.abs(area(layer.z_cut_mm) - area(z))
        expected += float(((diff[1:] + diff[:-1]) / 2).sum() * (z[1] - z[0]))
    measured = measure_volume_error(placed, sliced, 16)
    assert measured == pytest.approx(expected, rel=0.01)
    # fewer samples converge to the same value
    assert measure_volume_error(placed, sliced, 4) == pytest.approx(expected, rel=0.05)


def test_mesh_edges_ids_are_shared_by_neighbouring_facets():
    tm = trimesh.creation.icosphere(2)
    edges, face_edges = mesh_edges(tm.faces)
    assert len(edges) == 3 * len(tm.faces) // 2
    assert np.bincount(face_edges.ravel()).tolist() == [2] * len(edges)
    for j in range(3):
        a, b = tm.faces[:, j], tm.faces[:, (j + 1) % 3]
        assert (np.sort(edges[face_edges[:, j]], axis=1)
                == np.sort(np.stack([a, b], axis=1), axis=1)).all()


def test_mis_wound_facets_still_give_the_full_section():
    tm = trimesh.creation.cylinder(radius=10.0, height=10.0, sections=64)
    tris = tm.triangles.copy()
    side = np.flatnonzero(np.abs(tm.face_normals[:, 2]) < 0.5)
    flipped = side[::7]
    tris[flipped] = tris[flipped][:, ::-1]
    mesh = mesh_from_triangles("miswound", tris)
    assert not mesh.is_closed            # inconsistent winding
    placed = placed_as_is(mesh)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0))
    expected = 32 * 100 * math.sin(2 * math.pi / 64)
    for layer in sliced.layers:
        assert layer.open_chains_dropped == 0 and layer.open_chains_closed > 0
        assert layer.region.area == on_grid(expected, ngon_perimeter(64, 10))
        ring_checks(layer.region)


def test_crossing_shells_become_their_union():
    a = trimesh.creation.box((20.0, 10.0, 5.0))
    b = trimesh.creation.box((10.0, 20.0, 5.0))
    mesh = mesh_from_trimesh("cross", trimesh.util.concatenate([a, b]))
    placed = placed_as_is(mesh)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0))
    for layer in sliced.layers:
        assert shapely.is_valid(layer.region)
        assert layer.region.area == pytest.approx(200 + 200 - 100)
    assert any("replaced by their union" in w for w in sliced.warnings)


def test_many_loops_per_layer_each_with_its_own_hole():
    pins = []
    for i in range(10):
        for j in range(10):
            tube = trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=4.0, sections=16)
            tube.apply_translation((i * 3.0, j * 3.0, 0.0))
            pins.append(tube)
    mesh = mesh_from_trimesh("pins", trimesh.util.concatenate(pins))
    placed = placed_as_is(mesh)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 0.5, 0.5))
    ring_area = 8 * (1.0 - 0.25) * math.sin(2 * math.pi / 16)
    for layer in sliced.layers:
        assert len(layer.region.geoms) == 100
        assert all(len(p.interiors) == 1 for p in layer.region.geoms)
        assert layer.region.area == on_grid(100 * ring_area,
                                            100 * (ngon_perimeter(16, 1.0) + ngon_perimeter(16, 0.5)))
        ring_checks(layer.region)


def test_loop_inside_anothers_box_but_outside_it_stays_a_shell():
    # an L-shaped prism and a small block in its notch: the block's point is
    # inside the L's bounding box, not inside the L
    outline = np.array([(0, 0), (20, 0), (20, 5), (5, 5), (5, 20), (0, 20)], dtype=float)
    low = np.c_[outline, np.zeros(6)]
    high = np.c_[outline, np.full(6, 3.0)]
    tris = []
    for k in range(1, 5):                       # the L is star-shaped from (0, 0): a fan
        tris.append([low[0], low[k + 1], low[k]])
        tris.append([high[0], high[k], high[k + 1]])
    for k in range(6):
        n = (k + 1) % 6
        tris.append([low[k], low[n], high[n]])
        tris.append([low[k], high[n], high[k]])
    block = trimesh.creation.box((4.0, 4.0, 3.0))
    block.apply_translation((12.0, 12.0, 1.5))
    mesh = mesh_from_triangles("notch", np.concatenate([np.array(tris), block.triangles]))
    assert mesh.is_closed
    placed = placed_as_is(mesh)
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 1.0, 1.0))
    for layer in sliced.layers:
        assert sorted(p.area for p in layer.region.geoms) == pytest.approx([16.0, 175.0])
        assert all(len(p.interiors) == 0 for p in layer.region.geoms)
