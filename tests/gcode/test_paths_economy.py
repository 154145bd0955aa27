"""Path economy: zigzag connectors off the walls, thin lines of real width, tours.

Closed-form shapes for the pieces (a solid zigzag extrudes what its lines did;
a thin line carries its piece's area and is never narrower than half the
nozzle; 2-opt never lengthens the nearest-neighbour tour), and one real model
(fandisk) for the properties the issue names: no infill or skin connector
within half a line width of a wall path, and no extrusion narrower than half
the nozzle in the G-code (read back by tests/gcode_analyser.py alone).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon, box

from gcode.settings import GcodeSettings, PrinterSettings, ToolpathSettings
from gcode.toolpaths import (_centre_line, _narrow_strips, flow_spacing_mm, generate_toolpaths,
                             hatch, join_adjacent, lanes_of, merge_stubs, order_polylines, zigzag)
from gcode_analyser import read_extrusions, travel_stats
from test_toolpaths import W, stack

PRINTER = PrinterSettings()
S = flow_spacing_mm(W, 0.2)
C = 0.2 * (1 - math.pi / 4)         # what the round ends add to a line's width at h = 0.2
MODELS = __import__("pathlib").Path(__file__).resolve().parents[1] / "models"


def _length(lines) -> float:
    return sum(float(np.hypot(*np.diff(np.asarray(l), axis=0).T).sum()) for l in lines)


@pytest.mark.parametrize("region, rel", [
    (box(90, 90, 130, 120), 1e-9),
    (Polygon([(80, 80), (140, 80), (140, 140), (120, 140), (120, 100), (80, 100)]), 1e-4),
    (Point(110, 110).buffer(15, quad_segs=32), 2e-3),
])
def test_solid_zigzag_extrudes_what_its_lines_did_with_connectors_in_the_lane(region, rel):
    lines = hatch(region, S, math.radians(45), S / 2, 0.0125)
    zz = zigzag(lines, region, S / 2, 0.0, 3 * S, 0.0125, route=True)
    assert len(zz) < len(lines) / 10
    # the cut-backs (2 tau) equal the connector on a straight boundary; round a curve or
    # a concave corner (routed along the lane) they are close
    assert _length(zz) == pytest.approx(_length(lines), rel=rel)
    inner = region.buffer(-(S / 2 - 0.011))
    for line in zz:                    # past its free ends, a zigzag runs in the lane
        if len(line) > 2:
            assert inner.covers(shapely.LineString(line[1:-1]))


def test_routed_connectors_follow_the_lane_of_a_ring():
    ring = Point(110, 110).buffer(40, quad_segs=32).difference(Point(110, 110).buffer(20,
                                                                                        quad_segs=32))
    spacing = 2 * S / 0.2
    lines = hatch(ring, spacing, math.radians(45), S / 2, 0.0125)
    plain = zigzag(lines, ring, S / 2, 0.1, 2 * spacing, 0.0125, route=False)
    routed = zigzag(lines, ring, S / 2, 0.1, 2 * spacing, 0.0125, route=True)
    assert len(routed) < len(plain)
    lane = ring.buffer(-(S / 2 - 0.02))
    for line in routed:                # past the free (overlapping) ends
        if len(line) > 3:
            assert lane.covers(shapely.LineString(line[1:-1]))


def test_thin_line_carries_its_area_and_is_never_narrower_than_half_the_nozzle():
    h = 0.2
    nozzle = PRINTER.nozzle_diameter_mm
    wide = box(100, 100, 100.3, 110)                 # 0.3 mm: width 0.3 + c
    line, width = _centre_line(wide, h, nozzle / 2, straight_only=True)
    assert width == pytest.approx(0.3 + C, rel=1e-9)
    thin = box(100, 100, 100.08, 110)                # 0.08 mm: a shorter line at nozzle / 2
    line, width = _centre_line(thin, h, nozzle / 2, straight_only=True)
    assert width == pytest.approx(nozzle / 2)
    length = float(np.hypot(*np.diff(line, axis=0).T).sum())
    assert length * (width - C) == pytest.approx(thin.area, rel=1e-9)    # the same volume
    assert length < 10 and thin.buffer(1e-9).covers(shapely.LineString(line))
    assert _centre_line(box(100, 100, 100.01, 100.5), h, nozzle / 2) is None   # a dot: dropped


def test_curved_narrow_band_becomes_one_line_along_it():
    band = Point(110, 110).buffer(20.6, quad_segs=64).difference(
        Point(110, 110).buffer(20.0, quad_segs=64)).intersection(box(110, 110, 140, 140))
    rest, strips = _narrow_strips(band, S, 0.2, PRINTER.nozzle_diameter_mm / 2)
    assert rest.area < 1e-6 and len(strips) == 1
    line, width = strips[0]
    length = float(np.hypot(*np.diff(line, axis=0).T).sum())
    assert length == pytest.approx(math.pi / 2 * 20.3, rel=0.01)          # a quarter circle
    assert length * (width - C) == pytest.approx(band.area, rel=1e-9)
    assert band.buffer(0.011).covers(shapely.LineString(line))


def test_zigzags_a_tour_puts_end_to_end_are_joined_volume_exactly_in_the_lane():
    region = box(90, 90, 130, 120)
    lines = hatch(region, S, math.radians(45), S / 2, 0.0125)
    k = len(lines) // 2                 # two zigzags that meet where the hatch was split
    halves = [zigzag(part, region, S / 2, 0.0, 3 * S, 0.0125, route=True)
              for part in (lines[:k], lines[k:])]
    pair = [halves[0][-1], halves[1][0]]          # the last zigzag of one, the first of the other
    lanes = lanes_of(region, S / 2)
    joined, widths = join_adjacent(pair, [W, W], W, lanes, S / 2, S, 0.0, 0.0125)
    assert len(joined) == 1 and widths == [W]
    assert _length(joined) == pytest.approx(_length(pair), rel=1e-9)      # cuts = connector
    assert region.buffer(-(S / 2 - 0.011)).covers(shapely.LineString(joined[0][1:-1]))
    # a strip of its own width, or a zigzag two lines over, is left alone
    apart = [halves[0][-1], zigzag(lines[k + 1:], region, S / 2, 0.0, 3 * S, 0.0125)[0]]
    assert len(join_adjacent(pair, [W, W + 0.1], W, lanes, S / 2, S, 0.0, 0.0125)[0]) == 2
    assert len(join_adjacent(apart, [W, W], W, lanes, S / 2, S, 0.0, 0.0125)[0]) == 2


def test_stubs_across_a_narrow_band_become_one_line_along_it_with_their_volume():
    nozzle = PRINTER.nozzle_diameter_mm
    band = box(100, 100, 100.3, 105)                    # lines across it are 0.3 mm stubs
    stubs = hatch(band, S, 0.0, S / 2, 0.0125)
    assert len(stubs) > 5 and all(len(l) == 2 for l in stubs)
    lines, widths = merge_stubs(list(stubs), [W] * len(stubs), W, S, 0.2, nozzle / 2)
    assert len(lines) == 1
    length = float(np.hypot(*np.diff(lines[0], axis=0).T).sum())
    assert length * (widths[0] - C) == pytest.approx(_length(stubs) * S, rel=1e-9)
    assert nozzle / 2 <= widths[0] <= 1.5 * S + C
    # inside the band across, and along it no farther than the stubs' own strips reach
    assert box(100, 100 - S / 2, 100.3, 105 + S / 2).covers(shapely.LineString(lines[0]))
    # stubs too short for a line of half the nozzle, or two spacings apart, stay as they are
    thin = hatch(box(100, 100, 100.1, 105), S, 0.0, S / 2, 0.0125)
    assert len(merge_stubs(list(thin), [W] * len(thin), W, S, 0.2, nozzle / 2)[0]) == len(thin)
    every_other = list(stubs[::2])
    assert len(merge_stubs(every_other, [W] * len(every_other), W, S, 0.2,
                           nozzle / 2)[0]) == len(every_other)


def _tour_mm(lines, start) -> float:
    pos, total = np.asarray(start, float), 0.0
    for line in lines:
        total += float(np.hypot(*(line[0] - pos)))
        pos = line[-1]
    return total


def test_two_opt_tour_is_no_longer_than_nearest_neighbour_and_finds_the_obvious_one():
    rng = np.random.default_rng(7)
    for _ in range(20):
        lines = [rng.uniform(0, 50, (2, 2)) for _ in range(12)]
        nn = order_polylines(lines, (0, 0), max_passes=0)
        opt = order_polylines(lines, (0, 0))
        assert _tour_mm(opt, (0, 0)) <= _tour_mm(nn, (0, 0)) + 1e-9
        assert sorted(map(tuple, np.concatenate(opt).round(9))) == \
            sorted(map(tuple, np.concatenate(lines).round(9)))
    # short dashes along a line, shuffled and some reversed: the tour runs them in order
    dashes = [np.array([[x, 0.0], [x + 1, 0.0]]) for x in range(0, 20, 2)]
    shuffled = [d[::-1] if k % 3 else d for k, d in enumerate(rng.permutation(dashes))]
    tour = order_polylines(shuffled, (-1, 0))
    assert _tour_mm(tour, (-1, 0)) == pytest.approx(1 + 9 * 1.0)
    # brute force on 5 lines: 2-opt within 25 % of the best
    lines = [rng.uniform(0, 30, (2, 2)) for _ in range(5)]
    best = min(_tour_mm([l[::-1] if f else l for l, f in zip(perm, flips)], (0, 0))
               for perm in itertools.permutations(lines)
               for flips in itertools.product((False, True), repeat=5))
    assert _tour_mm(order_polylines(lines, (0, 0)), (0, 0)) <= 1.25 * best + 1e-9


@pytest.fixture(scope="module")
def fandisk(tmp_path_factory):
    """fandisk upright at 0.2 mm: its toolpath records and its G-code."""
    from gcode.mesh import load_mesh
    from gcode.optimizer import evaluate_fixed
    from gcode.pipeline import write_gcode
    from gcode.settings import MeshSettings, ObjectiveSettings, SlicerSettings, SupportSettings
    from gcode.slicer import place_mesh, plan_for, slice_mesh, solid_for_slicing
    from gcode.supports import plan_supports
    mesh = load_mesh(MODELS / "fandisk.stl", MeshSettings())
    orientation = evaluate_fixed(mesh, (0.0, 0.0, 1.0), 0.2, ObjectiveSettings(), PRINTER)
    placed = place_mesh(solid_for_slicing(mesh, SlicerSettings()), orientation.direction, PRINTER)
    sliced = slice_mesh(placed, plan_for(placed, 0.2, PRINTER, SlicerSettings()), SlicerSettings())
    settings = ToolpathSettings(adhesion="skirt")
    no_support = SupportSettings(enabled="off")           # bridges stay
    toolpaths = generate_toolpaths(sliced, settings, PRINTER,
                                   supports=plan_supports(sliced, no_support))
    out = tmp_path_factory.mktemp("fandisk") / "fandisk.gcode"
    write_gcode(mesh, orientation, sliced, None, PRINTER, settings, GcodeSettings(), out,
                support_settings=no_support)
    return toolpaths, out.read_text()


def _off_hatch(points: np.ndarray) -> np.ndarray:
    """Per segment: not along +/-45 deg (a connector, not a line)."""
    d = np.diff(points, axis=0)
    a = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180.0
    return (np.abs(a - 45.0) > 1e-6) & (np.abs(a - 135.0) > 1e-6)


def test_no_connector_within_half_a_line_width_of_a_wall(fandisk):
    toolpaths, _ = fandisk
    checked = 0
    for layer in toolpaths.layers:
        walls = [p.points for p in layer.paths if p.kind.startswith("wall")]
        connectors = []
        for p in layer.paths:
            if p.kind in ("skin", "infill") and abs(p.width_mm - W) < 1e-9 and len(p.points) > 2:
                off = np.flatnonzero(_off_hatch(p.points))
                connectors.extend(p.points[[k, k + 1]] for k in off)
        if not walls or not connectors:
            continue
        d = shapely.distance(shapely.linestrings(np.array(connectors)),
                             shapely.MultiLineString(walls))
        assert d.min() >= W / 2, f"layer {layer.index}: a connector {d.min():.3f} mm from a wall"
        checked += len(connectors)
    assert checked > 1000


def test_no_extrusion_narrower_than_half_the_nozzle_and_travels_read_back(fandisk):
    toolpaths, text = fandisk
    assert min(p.width_mm for l in toolpaths.layers for p in l.paths) >= \
        PRINTER.nozzle_diameter_mm / 2 - 1e-9
    ex = read_extrusions(text, PRINTER.filament_diameter_mm)     # width from E, h and length
    long_enough = np.hypot(*(ex.end - ex.start).T) > 0.05     # E is rounded on tiny moves
    assert ex.width_mm[long_enough].min() >= PRINTER.nozzle_diameter_mm / 2 - 0.01
    # the analyser's travels and retractions are the records' own: a travel wherever a
    # path does not start where the last one ended, a retraction wherever it is flagged
    moves, flags = 0, 0
    end = None
    for layer in toolpaths.layers:
        for path, retract in zip(layer.paths, layer.retract):
            if end is not None and np.any(np.round(path.points[0], 3) != np.round(end, 3)):
                moves += 1
                flags += retract
            end = path.points[-1]
    t = travel_stats(text)
    assert (t.travels, t.retractions) == (moves, flags)
    assert t.retractions < t.travels / 2            # combing: most travels stay inside
