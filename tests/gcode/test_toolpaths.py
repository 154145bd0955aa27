"""Toolpaths against closed-form shapes: walls, skins, infill, adhesion, travel."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import MultiPolygon, Point, Polygon, box

from gcode.errors import InputError
from gcode.settings import PrinterSettings, ToolpathSettings
from gcode.toolpaths import (_retract_flags, drop_short_segments, flow_spacing_mm, generate_toolpaths, hatch,
                             hatch_reference, line_area_mm2)
from gcode.types import ExtrusionPath, LayerPlan, Mesh, PlacedMesh, SlicedModel, SliceLayer

PRINTER = PrinterSettings()
W = 1.125 * PRINTER.nozzle_diameter_mm      # default extrusion width


def stack(regions, heights=None, first=0.2):
    """A SlicedModel from shapely regions, bottom to top (first layer ``first`` mm)."""
    heights = heights or [first] + [0.2] * (len(regions) - 1)
    tops = np.cumsum(heights)
    bottoms = np.r_[0.0, tops[:-1]]
    layers = tuple(SliceLayer(i, float(b), float(t), float((b + t) / 2),
                              r if isinstance(r, MultiPolygon) else MultiPolygon([r]))
                   for i, (b, t, r) in enumerate(zip(bottoms, tops, regions)))
    v = np.array([[100, 100, 0], [120, 100, 0], [100, 120, 0], [100, 100, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    mesh = Mesh("test", v, f, np.zeros((4, 3)), np.ones(4), True, 1.0)
    placed = PlacedMesh(mesh, v, np.eye(3), np.zeros(3))
    return SlicedModel(placed, LayerPlan(tuple((l.z_bottom_mm, l.z_top_mm) for l in layers)),
                       layers)


def volume(layer) -> float:
    return sum(p.length_mm * line_area_mm2(p.width_mm, layer.height_mm) for p in layer.paths)


def kinds(layer) -> set[str]:
    return {p.kind for p in layer.paths}


def test_cross_section_is_rectangle_with_semicircular_ends():
    for w, h in ((0.45, 0.2), (0.45, 0.08), (0.8, 0.3)):
        rect_plus_discs = (w - h) * h + math.pi * (h / 2) ** 2
        assert line_area_mm2(w, h) == pytest.approx(rect_plus_discs, rel=1e-12)
        assert flow_spacing_mm(w, h) == pytest.approx(w - h * (1 - math.pi / 4), rel=1e-12)


@pytest.mark.parametrize("region", [
    box(90, 90, 130, 120),
    Point(110, 110).buffer(15, quad_segs=64),
    box(80, 80, 140, 140).difference(Point(110, 110).buffer(12, quad_segs=64)),
    Polygon([(80, 80), (140, 80), (140, 140), (120, 140), (120, 100), (80, 100)]),
])
def test_solid_layer_extrudes_exactly_its_area(region):
    settings = ToolpathSettings(infill_percent=100, adhesion="none")
    tp = generate_toolpaths(stack([region] * 3), settings, PRINTER)
    for layer in tp.layers:
        assert volume(layer) == pytest.approx(region.area * layer.height_mm, rel=2e-3)


def test_wall_loops_of_a_square_are_inset_squares():
    side = 30.0
    settings = ToolpathSettings(perimeters=3, infill_percent=0, adhesion="none",
                                top_layers=0, bottom_layers=0, min_skin_thickness_mm=0)
    tp = generate_toolpaths(stack([box(95, 95, 95 + side, 95 + side)] * 2), settings, PRINTER)
    layer = tp.layers[1]
    s = flow_spacing_mm(W, 0.2)
    walls = [p for p in layer.paths if p.kind.startswith("wall")]
    assert len(walls) == 3
    # inner_first: innermost loop first, the outer wall last
    assert [p.kind for p in walls] == ["wall-inner", "wall-inner", "wall-outer"]
    for k, path in enumerate(reversed(walls)):
        inset = s / 2 + k * s
        assert path.length_mm == pytest.approx(4 * (side - 2 * inset), rel=1e-9)
        assert np.allclose(path.points[0], path.points[-1])
        xy = path.points
        assert xy[:, 0].min() == pytest.approx(95 + inset) and xy[:, 1].max() == pytest.approx(
            95 + side - inset)
    outer_first = ToolpathSettings(perimeters=3, infill_percent=0, adhesion="none",
                                   wall_order="outer_first")
    tp2 = generate_toolpaths(stack([box(95, 95, 125, 125)] * 2), outer_first, PRINTER)
    assert tp2.layers[1].paths[0].kind == "wall-outer"


def test_thin_strip_gets_a_single_line_or_is_reported():
    strip = box(100, 100, 100.3, 110)     # 0.3 mm: narrower than one line
    tp = generate_toolpaths(stack([strip] * 2), ToolpathSettings(adhesion="none"), PRINTER)
    for layer in tp.layers:
        assert [p.kind for p in layer.paths] == ["thin-wall"]
        assert volume(layer) == pytest.approx(strip.area * layer.height_mm, rel=1e-6)
        line = layer.paths[0].points
        assert np.allclose(line[:, 0], 100.15)
    off = ToolpathSettings(adhesion="none", thin_walls=False)
    big = box(100, 100, 100.3, 150)
    tp = generate_toolpaths(stack([big] * 2), off, PRINTER)
    assert all(not layer.paths for layer in tp.layers)
    assert any("too thin for a wall" in w for w in tp.warnings)


def skin_layers(tp) -> list[int]:
    return [layer.index for layer in tp.layers if "skin" in kinds(layer)]


def test_skins_by_count_and_by_thickness():
    square = box(90, 90, 130, 130)
    settings = ToolpathSettings(top_layers=4, bottom_layers=3, min_skin_thickness_mm=0.0,
                                adhesion="none")
    tp = generate_toolpaths(stack([square] * 20), settings, PRINTER)
    assert skin_layers(tp) == [0, 1, 2, 16, 17, 18, 19]
    for i in (5, 10):
        assert kinds(tp.layers[i]) == {"wall-outer", "wall-inner", "infill"}
    # thin layers: 0.08 mm, 0.7 mm minimum -> 9 layers at each end (9 * 0.08 = 0.72)
    thick = ToolpathSettings(top_layers=4, bottom_layers=3, min_skin_thickness_mm=0.7,
                             adhesion="none")
    tp = generate_toolpaths(stack([square] * 40, heights=[0.2] + [0.08] * 39), thick, PRINTER)
    skins = skin_layers(tp)
    # layer 0 is 0.2 thick: bottom skin = layers whose stack below is < 0.7 mm thick
    z_bottom = [l.z_mm - l.height_mm for l in tp.layers]
    bottom = [i for i in skins if i < 20]
    assert bottom == [i for i in range(20) if z_bottom[i] < 0.7 - 1e-9]
    top_z = tp.layers[-1].z_mm
    top = [i for i in skins if i >= 20]
    assert top == [i for i in range(20, 40) if top_z - tp.layers[i].z_mm < 0.7 - 1e-9]
    assert len(top) == 9


def test_top_skin_over_a_step_and_solid_alternates_45():
    big, small = box(80, 80, 140, 140), box(100, 100, 120, 120)
    settings = ToolpathSettings(adhesion="none", top_layers=3, bottom_layers=2,
                                min_skin_thickness_mm=0)
    tp = generate_toolpaths(stack([big] * 10 + [small] * 10), settings, PRINTER)
    # layers 7..9 are below the step's exposed ring: skin there, not above the small block
    for i in (7, 8, 9):
        skin = [p for p in tp.layers[i].paths if p.kind == "skin"]
        assert skin
        pts = np.concatenate([p.points for p in skin])
        assert not np.any((pts[:, 0] > 101) & (pts[:, 0] < 119) &
                          (pts[:, 1] > 101) & (pts[:, 1] < 119))
    angles = []
    for i in (0, 1):
        seg = next(p for p in tp.layers[i].paths if p.kind == "skin").points
        d = seg[1] - seg[0]           # a zigzag's first stretch is a line
        angles.append(math.degrees(math.atan2(d[1], d[0])) % 180)
    assert sorted(round(a) for a in angles) == [45, 135]


@pytest.mark.parametrize("pattern", ["rectilinear", "grid"])
@pytest.mark.parametrize("percent", [10, 20, 40])
def test_sparse_infill_density(pattern, percent):
    square = box(60, 60, 160, 160)
    settings = ToolpathSettings(infill_percent=percent, infill_pattern=pattern,
                                infill_overlap_percent=0, adhesion="none", connect_infill=False)
    tp = generate_toolpaths(stack([square] * 20), settings, PRINTER)
    layer = tp.layers[6]
    s = flow_spacing_mm(W, 0.2)
    inside = square.buffer(-2 * s, join_style="mitre")
    infill = [p for p in layer.paths if p.kind == "infill"]
    covered = sum(p.length_mm for p in infill) * s
    assert covered == pytest.approx(percent / 100 * inside.area, rel=0.03)
    pts = np.concatenate([p.points for p in infill])
    assert shapely.contains_xy(inside.buffer(1e-6), pts[:, 0], pts[:, 1]).all()
    # lines are anchored to the bed: the same lines come back two layers later
    again = [p for p in tp.layers[8].paths if p.kind == "infill"]
    key = lambda p: tuple(np.round(np.sort(p.points, axis=0).ravel(), 6))   # either direction
    assert {key(p) for p in infill} == {key(p) for p in again}


def test_infill_overlap_reaches_into_walls():
    square = box(60, 60, 120, 120)
    s = flow_spacing_mm(W, 0.2)
    settings = ToolpathSettings(infill_percent=20, infill_overlap_percent=25, adhesion="none",
                                connect_infill=False)
    tp = generate_toolpaths(stack([square] * 12), settings, PRINTER)
    inside = square.buffer(-2 * s, join_style="mitre")
    infill = [p for p in tp.layers[6].paths if p.kind == "infill"]
    ends = np.concatenate([p.points for p in infill])
    d = shapely.distance(inside.exterior, shapely.points(ends))
    # lines run on 25 % of a width past the inside, along themselves (45 deg to the walls)
    assert np.allclose(d, 0.25 * W * math.sin(math.pi / 4), atol=1e-6)
    assert not shapely.contains_xy(inside, ends[:, 0], ends[:, 1]).any()


def test_full_density_is_solid_everywhere():
    square = box(90, 90, 130, 130)
    tp = generate_toolpaths(stack([square] * 12), ToolpathSettings(infill_percent=100,
                                                                   adhesion="none"), PRINTER)
    assert all("infill" not in kinds(l) and "skin" in kinds(l) for l in tp.layers)


def test_hatch_fast_matches_slow_reference():
    rng = np.random.default_rng(3)
    shapes = [Point(110, 110).buffer(20).difference(box(100, 100, 112, 125)),
              shapely.MultiPolygon([box(60, 60, 80, 70), Point(130, 130).buffer(8)])]
    for _ in range(3):
        pts = rng.uniform(80, 140, size=(12, 2))
        shapes.append(shapely.MultiPoint(pts).convex_hull.difference(Point(*pts[0]).buffer(3)))
    for shape in shapes:
        for angle in (0.0, math.pi / 4, -math.pi / 4, 0.37):
            fast = hatch(shape, 0.6, angle, 0.2137)
            slow = hatch_reference(shape, 0.6, angle, 0.2137)
            key = lambda seg: tuple(np.round(np.sort(seg, axis=0).ravel(), 6))
            assert sorted(map(key, fast)) == sorted(map(key, slow))


def test_drop_short_segments():
    t = np.linspace(0, 2 * math.pi, 2001)
    ring = np.stack([10 * np.cos(t), 10 * np.sin(t)], axis=1)
    ring[-1] = ring[0]
    out = drop_short_segments(ring, 0.1, closed=True)
    seg = np.hypot(*np.diff(out, axis=0).T)
    assert seg.min() >= 0.1 and np.allclose(out[0], out[-1])
    assert len(out) < len(ring)
    # every kept point is an original vertex; the ring moved by at most the sagitta
    r = np.hypot(out[:, 0], out[:, 1])
    assert np.allclose(r, 10.0)
    line = np.array([[0, 0], [0.001, 0], [1, 0], [1.002, 0], [2, 0]], dtype=float)
    out = drop_short_segments(line, 0.0125, closed=False)
    assert np.allclose(out[0], [0, 0]) and np.allclose(out[-1], [2, 0])
    assert np.hypot(*np.diff(out, axis=0).T).min() >= 0.0125


@pytest.mark.parametrize("combing", [False, True])
def test_retract_on_long_travel_and_when_leaving_the_part(combing):
    left, right = box(80, 100, 95, 115), box(125, 100, 140, 115)
    settings = ToolpathSettings(adhesion="none", infill_percent=100, retract_min_travel_mm=1.5,
                                combing=combing)
    tp = generate_toolpaths(stack([MultiPolygon([left, right])] * 2), settings, PRINTER)
    layer = tp.layers[1]
    ends = [p.points[-1] for p in layer.paths]
    long_inside = 0
    for n in range(1, len(layer.paths)):
        start = layer.paths[n].points[0]
        travel = shapely.LineString([ends[n - 1], start])
        long = travel.length > 1.5
        leaves = not MultiPolygon([left, right]).covers(travel)
        long_inside += long and not leaves
        # combing: a travel inside the part needs no retraction, however long
        assert layer.retract[n] == (leaves or (long and not combing))
    assert any(layer.retract) and not all(layer.retract)
    # a short hop across a gap narrower than the threshold still retracts: it leaves the part
    c_shape = box(90, 90, 130, 130).difference(box(109.5, 95, 110.5, 135))
    line = [ExtrusionPath("skin", np.array([[100.0, 120.0], [109.2, 120.0]]), W, 60.0),
            ExtrusionPath("skin", np.array([[110.8, 120.0], [120.0, 120.0]]), W, 60.0),
            ExtrusionPath("skin", np.array([[120.0, 100.0], [100.0, 100.0]]), W, 60.0)]
    assert _retract_flags(line, c_shape, settings, None) == [False, True, not combing]


def test_skirt_and_brim():
    square = box(100, 100, 120, 120)
    s = flow_spacing_mm(W, 0.2)
    tp = generate_toolpaths(stack([square] * 3), ToolpathSettings(adhesion="skirt", skirt_loops=2,
                                                                  skirt_distance_mm=5), PRINTER)
    first = tp.layers[0]
    skirts = [p for p in first.paths if p.kind == "skirt"]
    assert len(skirts) == 2 and first.paths[0].kind == "skirt"
    d = [shapely.distance(square, shapely.points(p.points)).min() for p in skirts]
    assert sorted(d) == pytest.approx([5 + s / 2, 5 + 1.5 * s], abs=1e-6)
    assert all("skirt" not in kinds(l) for l in tp.layers[1:])
    tp = generate_toolpaths(stack([square] * 3), ToolpathSettings(adhesion="brim",
                                                                  brim_width_mm=3), PRINTER)
    brim = [p for p in tp.layers[0].paths if p.kind == "brim"]
    assert len(brim) == math.ceil(3 / s)
    d = sorted(shapely.distance(square, shapely.points(p.points)).min() for p in brim)
    assert d[0] == pytest.approx(s / 2, abs=1e-6)
    # first layer: first-layer speed for everything
    assert {p.speed_mm_s for p in tp.layers[0].paths} == {25.0}


def test_paths_off_the_bed_are_refused():
    off = box(215, 100, 240, 120)
    with pytest.raises(InputError, match="bed"):
        generate_toolpaths(stack([off] * 2), ToolpathSettings(adhesion="none"), PRINTER)
    # a skirt that would leave the bed is dropped with a warning, not an error
    edge = box(1, 100, 20, 120)
    tp = generate_toolpaths(stack([edge] * 2), ToolpathSettings(adhesion="skirt"), PRINTER)
    assert "skirt" not in kinds(tp.layers[0])
    assert any("leave the bed" in w for w in tp.warnings)


def test_small_islands_are_filled_solid():
    small, big = box(60, 60, 68, 68), box(100, 100, 140, 140)      # insides ~52 and ~1530 mm^2
    settings = ToolpathSettings(adhesion="none", solid_infill_below_area_mm2=70)
    tp = generate_toolpaths(stack([MultiPolygon([small, big])] * 20), settings, PRINTER)
    middle = tp.layers[10]
    fill = {p.kind for p in middle.paths if p.points[:, 0].max() < 80}
    assert "skin" in fill and "infill" not in fill
    assert "infill" in {p.kind for p in middle.paths if p.points[:, 0].min() > 90}
    off = ToolpathSettings(adhesion="none", solid_infill_below_area_mm2=0)
    tp = generate_toolpaths(stack([small] * 20), off, PRINTER)
    assert "infill" in kinds(tp.layers[10])


def test_part_starting_above_the_bed_is_reported_and_skirted():
    square = box(100, 100, 120, 120)
    tp = generate_toolpaths(stack([MultiPolygon()] * 3 + [square] * 5),
                            ToolpathSettings(adhesion="skirt"), PRINTER)
    assert any("lowest 3 layers are empty" in w for w in tp.warnings)
    assert [p.kind for p in tp.layers[0].paths] == ["skirt"]
    with pytest.raises(InputError, match="nothing to print"):
        generate_toolpaths(stack([MultiPolygon()] * 3), ToolpathSettings(), PRINTER)


def test_hatch_runs_columns_of_a_concave_shape_one_after_the_other():
    u_shape = box(80, 80, 140, 140).difference(box(95, 95, 125, 145))
    spacing = 0.5
    segs = hatch(u_shape, spacing, 0.0, 0.25)
    travel = np.array([np.linalg.norm(b[0] - a[1]) for a, b in zip(segs, segs[1:])])
    # within a column each line starts where the previous one ended (one step up);
    # one long travel: bar + left arm, then the right arm (entered from its near end)
    assert int((travel > 2 * spacing).sum()) == 1
    assert np.allclose(np.sort(travel)[:-1], spacing)
    total = sum(np.linalg.norm(seg[1] - seg[0]) for seg in segs)
    assert total * spacing == pytest.approx(u_shape.area, rel=0.01)


@pytest.mark.parametrize("pattern", ["rectilinear", "grid"])
def test_connected_infill_stays_inside_and_saves_travels(pattern):
    ring = box(60, 60, 160, 160).difference(box(95, 95, 125, 125))
    plain = ToolpathSettings(infill_pattern=pattern, adhesion="none", connect_infill=False)
    joined = ToolpathSettings(infill_pattern=pattern, adhesion="none", connect_infill=True)
    a_layer = generate_toolpaths(stack([ring] * 20), plain, PRINTER).layers[10]
    a = [p for p in a_layer.paths if p.kind == "infill"]
    b_layer = generate_toolpaths(stack([ring] * 20), joined, PRINTER).layers[10]
    b = [p for p in b_layer.paths if p.kind == "infill"]
    assert len(b) < len(a) / 4
    spacing = (2 if pattern == "grid" else 1) * flow_spacing_mm(W, 0.2) / 0.2
    # the same lines are all there, plus connectors of at most two spacings, inside the part
    lines = sum(p.length_mm for p in a)
    extra = sum(p.length_mm for p in b) - lines
    assert 0 < extra < 0.5 * lines
    for path in b:
        seg = np.diff(path.points, axis=0)
        assert np.hypot(*seg.T).max() < 200
        assert ring.covers(shapely.LineString(path.points))
    # connectors (the stretches off the lines' directions) follow the inside of the walls
    # half a spacing into the infill area
    s = flow_spacing_mm(W, 0.2)
    walls = shapely.MultiLineString([p.points for p in b_layer.paths if p.kind.startswith("wall")])
    runs = []
    for path in b:
        on_line = _along_hatch(path.points)
        seg_len = np.hypot(*np.diff(path.points, axis=0).T)
        for k in np.flatnonzero(~on_line & np.r_[True, on_line[:-1]]):
            stop = k
            while stop < len(on_line) and not on_line[stop]:
                stop += 1
            runs.append(seg_len[k:stop].sum())
            piece = shapely.LineString(path.points[k:stop + 1])
            assert shapely.distance(piece, walls) >= s - 0.03    # lane s / 2 - 0.01, arcs as chords
    # zigzag connectors: at most 1.5 x two spacings; joins between ordered zigzags: twelve
    assert runs and np.median(runs) <= 1.5 * 2 * spacing + 1e-6
    assert max(runs) <= 12 * spacing + 1e-6
    assert sum(b_layer.retract) <= sum(a_layer.retract)


def _along_hatch(points: np.ndarray, angles_deg=(45.0, 135.0)) -> np.ndarray:
    """Per segment of a polyline: whether it runs along one of the hatch directions."""
    d = np.diff(points, axis=0)
    a = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180.0
    return np.any([np.abs(a - t) < 1e-6 for t in angles_deg], axis=0)


def test_a_geos_failure_in_floating_precision_is_done_again_on_the_slicers_grid(monkeypatch):
    # the per-layer work runs in floating precision on the slicer's on-grid coordinates;
    # where GEOS fails there, the step is done again with the geometry on the grid
    import gcode.toolpaths as tp
    import gcode.toolpaths.walls as walls
    from shapely.errors import GEOSException
    grid = 1e-6
    region = shapely.set_precision(MultiPolygon([box(90, 90, 130, 120)]), grid)
    stacked = stack([region] * 8)
    settings = ToolpathSettings()
    layers = tp._layer_geometry(stacked.layers, settings, PRINTER)
    assert layers[4].grid_mm == grid and shapely.get_precision(layers[4].region) == 0
    floating = tp._walls_and_inside(layers[4], settings)
    seen = []

    def fails_when_floating(real):
        def work(layer, *args):
            precision = float(shapely.get_precision(layer.region))
            seen.append(precision)
            if precision == 0:
                raise GEOSException("TopologyException: found non-noded intersection")
            return real(layer, *args)
        return work
    monkeypatch.setattr(walls, "_walls_of", fails_when_floating(walls._walls_of))
    again = tp._walls_and_inside(layers[4], settings)
    assert seen == [0.0, grid]
    assert shapely.get_precision(again[0].inside) == grid
    assert again[0].inside.area == pytest.approx(floating[0].inside.area, abs=1e-3)
    assert [len(r) for r in again[0].loops] == [len(r) for r in floating[0].loops]
    # a layer that came without a grid has nothing to fall back to: the failure goes on
    # to the per-layer repair (_LayerRepairs)
    bare = tp._LayerGeometry(**{**layers[4].__dict__, "grid_mm": 0.0})
    with pytest.raises(GEOSException):
        tp._walls_and_inside(bare, settings)
