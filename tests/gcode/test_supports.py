"""Supports, bridges and automatic brim against shapes whose answer is known in closed form.

Layer stacks are built from shapely regions directly (no mesh), so each
overhang, gap and clearance is exact; the G-code side is checked end to end
with the independent analyser (tests/gcode_analyser.py).
"""

from __future__ import annotations

import math
import shutil
import subprocess

import numpy as np
import pytest
import shapely
import trimesh
from shapely.geometry import MultiPolygon, box

from daemon.config import ConfigError, load_config
from gcode.pipeline import run_pipeline
from gcode.settings import PrinterSettings, SupportSettings, ToolpathSettings
from gcode.supports import bridge_direction, closing, plan_supports, support_top_layers
from gcode.toolpaths import generate_toolpaths
from gcode_analyser import analyse, read_extrusions
from test_toolpaths import stack

PRINTER = PrinterSettings()
H = 0.2
W = 1.125 * PRINTER.nozzle_diameter_mm


def support_area(plan, i):
    layer = plan.layers[i]
    return shapely.union(layer.body, layer.interface)


def t_shape(stem_layers=50, slab_layers=10):
    """A 10 x 10 stem, 10 mm tall, under a 30 x 10 slab reaching 10 mm beyond it each side."""
    stem = box(100, 100, 110, 110)
    slab = box(90, 100, 120, 110)
    return stem, slab, stack([stem] * stem_layers + [slab] * slab_layers)


def test_t_shape_is_supported_exactly_under_the_overhang_with_its_clearances():
    stem, slab, sliced = t_shape()
    settings = SupportSettings()
    plan = plan_supports(sliced, settings)
    expected = slab.difference(stem.buffer(settings.xy_distance_mm, quad_segs=16))
    # the slab starts at layer 50 (z = 10.0); the 0.2 mm gap is layer 49; support is 0..48
    assert [i for i in range(60) if not support_area(plan, i).is_empty] == list(range(49))
    for i in range(49):
        area = support_area(plan, i)
        assert area.area == pytest.approx(expected.area, rel=0.01)
        assert area.difference(slab).area < 1e-6                    # under the slab only
        assert area.distance(stem) >= settings.xy_distance_mm - 1e-3     # xy distance kept
    # dense interface on the top interface_layers, a sparse body below
    top = [i for i in range(49) if not plan.layers[i].interface.is_empty]
    assert top == [46, 47, 48]
    assert all(plan.layers[i].body.is_empty for i in top)
    assert all(plan.layers[i].interface.is_empty for i in range(46))
    assert plan.overhang_mm2 == pytest.approx(
        slab.difference(stem.buffer(H * math.tan(math.radians(50)))).area, rel=0.01)
    assert plan.unsupported_mm2 == 0


def _runs(paths, axis):
    """The segments of zigzag paths that run along ``axis`` (0: X, 1: Y), longer than 1 mm."""
    out = []
    for p in paths:
        for a, b in zip(p.points[:-1], p.points[1:]):
            if abs(b[axis] - a[axis]) > 1.0:
                assert abs(b[1 - axis] - a[1 - axis]) < 1e-9
                out.append(a)
    return out


class _Part:
    def __init__(self, points):
        self.points = points


def _sheath_and_lines(path):
    """(the closed loop a support path starts with or None, the rest from its end on)."""
    pts = path.points
    again = np.flatnonzero((pts[1:] == pts[0]).all(axis=1))
    if not len(again):
        return None, path
    k = int(again[0]) + 1
    return _Part(pts[:k + 1]), _Part(pts[k:])


def test_support_paths_are_lines_typed_support_and_interface():
    _, slab, sliced = t_shape(stem_layers=20, slab_layers=5)
    plan = plan_supports(sliced, SupportSettings())
    tp = generate_toolpaths(sliced, ToolpathSettings(adhesion="none"), PRINTER, supports=plan)
    support = [p for p in tp.layers[5].paths if p.kind == "support"]
    split = [_sheath_and_lines(p) for p in support]
    sheath = [ring for ring, _ in split if ring is not None]
    body = [rest for _, rest in split if len(rest.points) > 1]
    face = [p for p in tp.layers[18].paths if p.kind == "support-interface"]
    assert len(sheath) == 2 and body and face
    # body lines along X, 2.5 mm apart (zigzags: joined at their ends inside the support);
    # interface lines along Y, 0.7 mm apart
    ys = np.unique(np.round([a[1] for a in _runs(body, 0)], 6))
    assert np.allclose(np.diff(ys), 2.5)
    xs = np.unique(np.round([a[0] for a in _runs(face, 1)], 6))
    d = np.diff(xs)                  # both sides of the stem: one grid of lines 0.7 apart
    assert d.min() == pytest.approx(0.7) and np.allclose(d / 0.7, np.round(d / 0.7))
    # the same body lines on every layer: they stack
    above = [_sheath_and_lines(p)[1] for p in tp.layers[6].paths if p.kind == "support"]
    assert ys.tolist() == np.unique(np.round([a[1] for a in _runs(above, 0)], 6)).tolist()
    # every support path lies within the support area
    area = support_area(plan, 5).buffer(1e-6)
    assert all(area.covers(shapely.LineString(p.points)) for p in support)


def test_off_and_buildplate_only():
    stem, slab, sliced = t_shape(stem_layers=20, slab_layers=5)
    off = plan_supports(sliced, SupportSettings(enabled="off"))
    assert off.support_layers == 0 and off.unsupported_mm2 == pytest.approx(off.overhang_mm2)
    assert any("gets none" in w for w in off.warnings)
    # a slab over a wider base: on the base's top by default, nothing there with
    # buildplate_only; over the bed (left) supported either way
    base = box(100, 100, 118, 110)
    sliced = stack([base] * 10 + [stem] * 20 + [slab] * 5)
    on_base = box(111, 100, 117, 110)
    left = box(90, 100, 99.3, 110)
    on_part = plan_supports(sliced, SupportSettings())
    assert support_area(on_part, 15).intersection(on_base).area > 0.99 * on_base.area
    assert support_area(on_part, 5).intersection(on_base).area == 0      # inside the base
    assert support_area(on_part, 5).intersection(left).area > 0.99 * left.area
    plate = plan_supports(sliced, SupportSettings(buildplate_only=True))
    assert support_area(plate, 15).intersection(on_base).area == 0
    assert support_area(plate, 15).intersection(left).area > 0.99 * left.area
    assert plate.unsupported_mm2 > 0 and on_part.unsupported_mm2 == 0


@pytest.mark.parametrize("angle_deg, supported", [(45.0, False), (60.0, True)])
def test_a_chamfer_at_45_degrees_needs_none_and_60_degrees_does(angle_deg, supported):
    step = H * math.tan(math.radians(angle_deg))
    regions = [box(100 - k * step, 100, 110, 110) for k in range(40)]
    plan = plan_supports(stack(regions), SupportSettings())
    assert (plan.support_layers > 0) == supported
    if not supported:
        assert plan.overhang_mm2 == 0


def test_support_top_layer_keeps_the_z_distance():
    bottoms = np.arange(10) * 0.2
    tops = bottoms + 0.2
    assert support_top_layers(bottoms, tops, 0.2).tolist() == [-1, 0, 0, 1, 2, 3, 4, 5, 6, 7]
    assert support_top_layers(bottoms, tops, 0.0).tolist() == [-1, 0, 1, 2, 3, 4, 5, 6, 7, 8]
    assert support_top_layers(bottoms, tops, 0.5).tolist() == [-1, 0, 0, 0, 0, 1, 2, 3, 4, 5]


def two_pillars(gap_mm, pillar_layers=30, slab_layers=5):
    left = box(100, 100, 110, 120)
    right = box(110 + gap_mm, 100, 120 + gap_mm, 120)
    slab = box(100, 100, 120 + gap_mm, 120)
    return slab, stack([MultiPolygon([left, right])] * pillar_layers + [slab] * slab_layers)


def test_short_bridge_gets_no_support_and_prints_across_the_short_span():
    slab, sliced = two_pillars(5.0)
    plan = plan_supports(sliced, SupportSettings())
    assert plan.support_layers == 0
    assert plan.bridge_count == 1
    bridge = plan.layers[30].bridges[0]
    span = 5.0 - 2 * H * math.tan(math.radians(50))     # the edges print as a normal overhang
    assert bridge.span_mm == pytest.approx(span, abs=1e-6)
    assert bridge.region.area == pytest.approx(span * 20.0, rel=1e-6)
    tp = generate_toolpaths(sliced, ToolpathSettings(adhesion="none"), PRINTER, supports=plan)
    lines = [p for p in tp.layers[30].paths if p.kind == "bridge"]
    assert lines
    for p in lines:                    # zigzags: lines along X across the 5 mm gap, joined
        d = np.diff(p.points, axis=0)    # on the pillars by short connectors
        across = np.abs(d[:, 1]) < 1e-9
        assert across[0] and across[-1]
        assert np.all(np.abs(d[across, 0]) > 5.0 + W)          # anchored on both pillars
        assert p.speed_mm_s == SupportSettings().bridge_speed_mm_s
    covered = sum(np.abs(np.diff(p.points, axis=0)[:, 0]).sum() for p in lines)
    assert covered * (tp.layers[30].paths[0].width_mm - H * (1 - math.pi / 4)) \
        > 0.95 * bridge.region.area
    assert not [p for l in tp.layers[31:] for p in l.paths if p.kind == "bridge"]
    # "on" supports the bridge too; without bridges the slab is plain skin
    assert plan_supports(sliced, SupportSettings(enabled="on")).support_layers > 0
    assert plan_supports(sliced, SupportSettings(bridges=False)).bridge_count == 0


def test_long_gap_is_supported():
    _, sliced = two_pillars(12.0)
    plan = plan_supports(sliced, SupportSettings())
    assert plan.support_layers > 0 and plan.bridge_count == 0
    gap = box(110.7, 100, 121.3, 120)
    assert support_area(plan, 10).intersection(gap).area > 0.95 * gap.area


def test_bridge_direction_and_closing_closed_forms():
    angle, span = bridge_direction(shapely.affinity.rotate(box(0, 0, 3, 20), 30, origin=(0, 0)))
    assert span == pytest.approx(3.0) and math.degrees(angle) % 180 == pytest.approx(30.0)
    ring = box(0, 0, 20, 20).difference(box(8, 8, 12, 12))
    assert closing(ring, 2.5).area == pytest.approx(400.0, rel=1e-3)   # a 4 mm hole closes
    assert closing(ring, 1.5).area == pytest.approx(ring.area, rel=1e-9)     # a 4 mm one not
    slot = box(0, 0, 10, 20).union(box(15, 0, 25, 20))                      # 5 mm apart
    assert closing(slot, 4.0).area == pytest.approx(25 * 20, rel=1e-9)      # to its open ends


def test_auto_adhesion_cube_gets_a_skirt_and_a_pin_a_brim():
    cube = generate_toolpaths(stack([box(100, 100, 120, 120)] * 100), ToolpathSettings(), PRINTER)
    assert cube.adhesion == "skirt" and "auto" in cube.adhesion_reason
    assert "skirt" in {p.kind for p in cube.layers[0].paths}
    pin = generate_toolpaths(stack([shapely.Point(110, 110).buffer(2.0)] * 150),
                             ToolpathSettings(), PRINTER)
    assert pin.adhesion == "brim" and "> 2.5" in pin.adhesion_reason
    assert pin.contact_mm2 == pytest.approx(math.pi * 4, rel=0.01)
    assert "brim" in {p.kind for p in pin.layers[0].paths}
    assert any("stands on little" in w for w in pin.warnings)
    fixed = generate_toolpaths(stack([shapely.Point(110, 110).buffer(2.0)] * 150),
                               ToolpathSettings(adhesion="skirt"), PRINTER)
    assert fixed.adhesion == "skirt" and "toolpaths.adhesion" in fixed.adhesion_reason


def test_support_settings_load_and_refuse():
    assert load_config(None, ["support.enabled=off"]).support.enabled == "off"
    assert load_config(None, ["support.enabled=on"]).support.enabled == "on"
    with pytest.raises(ConfigError, match="support.angle_deg = 95"):
        load_config(None, ["support.angle_deg=95"])
    with pytest.raises(ConfigError, match="unknown key support.density"):
        load_config(None, ["support.density=3"])
    paper = load_config("paper")
    assert paper.support.enabled == "off" and not paper.support.bridges
    assert paper.toolpaths.adhesion == "skirt"


def _mesh_stl(tmp_path, boxes, name):
    parts = [trimesh.creation.box(extents=e, transform=trimesh.transformations.translation_matrix(c))
             for e, c in boxes]
    mesh = trimesh.boolean.union(parts) if len(parts) > 1 and trimesh.boolean.engines_available \
        else trimesh.util.concatenate(parts)
    path = tmp_path / f"{name}.stl"
    mesh.export(path)
    return path


def test_table_through_the_pipeline_reads_back_supported(tmp_path):
    """A slab on four legs: the G-code's support makes it printable, the analyser says so;
    without support the analyser finds the slab's overhang unsupported."""
    legs = [((3, 3, 12), (x, y, 6)) for x in (-10, 10) for y in (-6, 6)]
    slab = [((36, 24, 2), (0, 0, 13))]
    stl = _mesh_stl(tmp_path, legs + slab, "table")
    reports = {}
    for enabled in ("auto", "off"):
        out = tmp_path / f"table-{enabled}.gcode"
        config = load_config(None, [f"support.enabled={enabled}"])
        result = run_pipeline(stl, config, out, optimize_direction=False, layer_height_mm=0.2,
                              measure=False)
        text = out.read_text()
        reports[enabled] = (analyse(text), result, text)
    rep, result, text = reports["auto"]
    assert ";TYPE:SUPPORT\n" in text and ";TYPE:SUPPORT-INTERFACE" in text
    assert rep.unsupported_percent <= 0.2
    assert rep.support_mm3 == pytest.approx(result.printability["support_volume_mm3"], rel=1e-3)
    assert result.printability["support_layers"] > 0
    assert "; support: " in text
    off, result_off, text_off = reports["off"]
    assert ";TYPE:SUPPORT" not in text_off and off.support_mm3 == 0
    assert off.unsupported_percent > 5 * max(rep.unsupported_percent, 0.1)
    assert any("gets none" in w for w in result_off.warnings)


def test_cube_gets_no_support_and_no_brim(tmp_path):
    stl = _mesh_stl(tmp_path, [((20, 20, 20), (0, 0, 10))], "cube")
    out = tmp_path / "cube.gcode"
    result = run_pipeline(stl, load_config(None, []), out, optimize_direction=False,
                          layer_height_mm=0.2, measure=False)
    p = result.printability
    assert p["support_volume_mm3"] == 0 and p["support_layers"] == 0 and p["bridges"] == 0
    assert p["adhesion"] == "skirt" and not p["brim"]
    assert p["first_layer_contact_mm2"] == pytest.approx(400, rel=1e-3)
    text = out.read_text()
    assert ";TYPE:SUPPORT" not in text and ";TYPE:BRIDGE" not in text
    assert analyse(text).unsupported_mm3 == 0


@pytest.mark.skipif(shutil.which("prusa-slicer") is None, reason="prusa-slicer not installed")
def test_analyser_reads_prusaslicer_support(tmp_path):
    # a T: PrusaSlicer supports a cantilever in full (a span between legs it would bridge)
    stl = _mesh_stl(tmp_path, [((6, 6, 12), (0, 0, 6)), ((30, 20, 2), (0, 0, 13))], "tee")
    out = tmp_path / "prusa.gcode"
    run = subprocess.run(["prusa-slicer", "--export-gcode", "--support-material",
                          "--layer-height", "0.2", "--center", "110,110", "-o", str(out),
                          str(stl)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    text = out.read_text()
    ex = read_extrusions(text)
    assert "Support material" in ex.types and np.isfinite(ex.width_mm).all()
    rep = analyse(text)
    assert rep.support_mm3 > 100 and 0 <= rep.unsupported_percent < 100
    # PrusaSlicer writes the model's first layer over support 0.4 mm thick (bridge flow)
    # and support layers at heights of their own; each part is checked at its own height
    assert rep.layers > 12 / 0.2


def test_paper_profile_prints_without_supports_bridges_or_brim(tmp_path):
    legs = [((3, 3, 12), (x, y, 6)) for x in (-10, 10) for y in (-6, 6)]
    stl = _mesh_stl(tmp_path, legs + [((36, 24, 2), (0, 0, 13))], "table")
    out = tmp_path / "paper.gcode"
    result = run_pipeline(stl, load_config("paper"), out, optimize_direction=False,
                          layer_height_mm=0.2, measure=False)
    text = out.read_text()
    for kind in (";TYPE:SUPPORT", ";TYPE:BRIDGE"):
        assert kind not in text
    assert ";TYPE:SKIRT" in text and result.printability["adhesion"] == "skirt"
    assert "; support:" not in text and "; bridges:" not in text and "; first-layer" not in text
    assert result.printability["unsupported_overhang_mm2"] > 0


def test_support_lines_are_zigzags_printed_island_by_island():
    # issue 27: each body island's lines are joined into zigzags inside its sheath and
    # printed on from it as one path (not every line a path, all sheaths before all
    # lines, a travel from a sheath to its lines), and the interface's too: few paths,
    # and a travel between islands only
    _, slab, sliced = t_shape(stem_layers=20, slab_layers=5)
    plan = plan_supports(sliced, SupportSettings())
    tp = generate_toolpaths(sliced, ToolpathSettings(adhesion="none"), PRINTER, supports=plan)
    support = [p for p in tp.layers[5].paths if p.kind == "support"]
    assert len(support) == 2                             # one path an island
    for path in support:
        ring, body = _sheath_and_lines(path)
        assert ring is not None and len(_runs([body], 0)) >= 3     # its sheath, then lines
        step = np.hypot(*(body.points[1] - body.points[0]))        # the join: extruded,
        assert step <= 1.5 * path.width_mm                         # within a line or so
        assert shapely.Polygon(ring.points).buffer(1e-6).covers(shapely.LineString(body.points))
    face = [p for p in tp.layers[18].paths if p.kind == "support-interface"]
    assert len(_runs(face, 1)) >= 10 * len(face)


def test_close_support_areas_merge_into_one_island():
    # issue 27: a 5 x 5 grid of 2 mm tabs 1.5 mm apart beside a stem needs 25 columns of
    # support; closed by closing_radius_mm (PrusaSlicer's 2 mm) they are one island a
    # layer: one sheath round them all, its lines only under the tabs (nothing above the
    # gaps needs them), joined across the gaps or reached by travels that stay inside the
    # island (no retraction)
    from gcode.geometry import as_multipolygon

    stem = box(100, 100, 110, 110)
    tabs = shapely.union_all([box(x, y, x + 2, y + 2) for x in np.arange(115, 132, 3.5)
                              for y in np.arange(100, 117, 3.5)])
    sliced = stack([stem] * 20 + [shapely.union(stem, tabs)] * 5)
    apart = plan_supports(sliced, SupportSettings(closing_radius_mm=0.0))
    plan = plan_supports(sliced, SupportSettings())
    assert len(as_multipolygon(support_area(apart, 5)).geoms) == 25
    for i in range(19):
        area = support_area(plan, i)
        assert len(as_multipolygon(area).geoms) == 1
        assert area.covers(support_area(apart, i))           # under every tab still
        assert area.distance(stem) >= SupportSettings().xy_distance_mm - 1e-3
    tp = generate_toolpaths(sliced, ToolpathSettings(adhesion="none"), PRINTER, supports=plan)
    layer = tp.layers[5]
    support = [k for k, p in enumerate(layer.paths) if p.kind == "support"]
    split = [_sheath_and_lines(layer.paths[k]) for k in support]
    assert sum(ring is not None for ring, _ in split) == 1          # one sheath
    assert _sheath_and_lines(layer.paths[support[0]])[0] is not None
    runs = [(a, b) for p in (rest for _, rest in split)
            for a, b in zip(p.points[:-1], p.points[1:]) if abs(b[0] - a[0]) > 1.0]
    under = tabs.buffer(1e-6)
    assert all(under.covers(shapely.LineString([a, b])) for a, b in runs)   # only there
    assert len(runs) >= 15                                      # in every tab's row
    assert not any(layer.retract[k] for k in support[1:])       # inside the island
    several = generate_toolpaths(sliced, ToolpathSettings(adhesion="none"), PRINTER,
                                 supports=apart).layers[5]
    assert sum(p.kind == "support" for p in several.paths) >= 25


def test_merged_support_stays_within_the_hull_of_what_needs_it():
    # issue 27: the closing that merges nearby support areas is carried down the column to
    # the bed, so whatever it adds is printed on every layer below. A comb of 1 mm teeth,
    # 2 mm apart, reaching 4 mm beyond a stem needs a column under each tooth; merged into
    # one island, the support fills between the teeth and no further: not beyond their tips
    # (a closing by a disc stays within the convex hull of what it closes; the mitred one
    # bevelled the comb off 1 mm beyond them, down to the bed), nor into the open ends of
    # the gaps between them.
    from gcode.geometry import as_multipolygon

    stem = box(100, 100, 110, 110)
    teeth = shapely.union_all([shapely.Polygon([(110, y), (114, y + 0.5), (110, y + 1)])
                               for y in np.arange(100.5, 109, 2.0)])
    sliced = stack([stem] * 20 + [shapely.union(stem, teeth)] * 5)
    settings = SupportSettings()
    apart = plan_supports(sliced, SupportSettings(closing_radius_mm=0.0))
    plan = plan_supports(sliced, settings)
    assert len(as_multipolygon(support_area(apart, 5)).geoms) == 5
    hull = teeth.convex_hull.buffer(1e-6)
    for i in range(19):
        area = support_area(plan, i)
        assert len(as_multipolygon(area).geoms) == 1                 # merged
        assert area.buffer(1e-6).covers(support_area(apart, i))      # under every tooth
        assert area.distance(stem) >= settings.xy_distance_mm - 1e-3
        assert hull.covers(area)                                     # and no further
        # a disc of 2 mm resting on two tips 2 mm apart reaches 2 - sqrt(4 - 1) = 0.27 mm
        # between them: the bays are filled from deeper than that, open above it
        across = [shapely.LineString([(x, 101.0), (x, 108.0)]).difference(teeth.buffer(0.05))
                  for x in (113.5, 113.9)]
        assert area.buffer(1e-6).covers(across[0])
        assert not area.intersects(across[1])
