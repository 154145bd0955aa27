"""Seams (``toolpaths.seam_position``, issue 27), read back from the G-code or the toolpaths.

``aligned`` (the default) on the xyz-cube, fandisk and rocker-arm (the quality jobs of
tests/sliced_job.py, shared with the cooling test): wherever a layer's outer wall passes
within 1 mm of the seam of the layer below nearest its own seam (the geometry allows it),
the two seams are within 1 mm; read from the text alone (tests/gcode_analyser.py). ``rear``,
``random`` and ``nearest`` on closed-form shapes.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon, box

from gcode.settings import PrinterSettings, ToolpathSettings
from gcode.toolpaths import generate_toolpaths
from gcode_analyser import outer_walls_by_layer
from sliced_job import make_quality_job
from test_toolpaths import stack


def seam_steps(layers: list[list[np.ndarray]]) -> tuple[int, list[float]]:
    """(outer loops above another layer's seam, distances to the seam below where the
    loop passes within 1 mm of it)."""
    loops, steps = 0, []
    for below, here in zip(layers, layers[1:]):
        seams = np.array([path[0] for path in below])
        if not len(seams):
            continue
        for path in here:
            loops += 1
            d = np.hypot(*(seams - path[0]).T)
            j = int(np.argmin(d))
            if shapely.LineString(path).distance(shapely.Point(seams[j])) <= 1.0:
                steps.append(float(d[j]))
    return loops, steps


@pytest.mark.parametrize("model, allowed", [("xyz-cube", 0.95), ("fandisk", 0.7),
                                            ("rocker-arm", 0.85)])
def test_aligned_seams_stack_within_a_millimetre(tmp_path_factory, model, allowed):
    layers = outer_walls_by_layer(make_quality_job(tmp_path_factory, model).read_text())
    loops, steps = seam_steps(layers)
    assert len(steps) >= allowed * loops          # the geometry allows it on most layers
    assert max(steps) <= 1.0 + 1e-3, (model, max(steps))


def _walls(regions, **settings) -> list[list[np.ndarray]]:
    tp = generate_toolpaths(stack(regions), dataclasses.replace(
        ToolpathSettings(), infill_percent=0, adhesion="none", **settings), PrinterSettings())
    return [[p.points for p in layer.paths if p.kind == "wall-outer"] for layer in tp.layers]


def test_rear_seams_sit_at_the_back_and_nearest_ones_follow_the_nozzle():
    # a disc and a square: the seam of rear is the largest Y (the square: its back edge's
    # middle); nearest starts where the head is, wherever that is
    disc, square = Point(110, 110).buffer(10, quad_segs=32), box(130, 100, 140, 120)
    for layer in _walls([disc.union(square)] * 4, seam_position="rear"):
        for path in layer:
            assert path[0][1] == pytest.approx(path[:, 1].max(), abs=1e-9)
            if path[:, 0].min() > 125:
                assert path[0][0] == pytest.approx(135, abs=0.05)
    # aligned on a drifting disc: the seams follow it (within the drift, 0.3 mm a layer)
    drift = [Point(110 + 0.3 * k, 110).buffer(10, quad_segs=32) for k in range(8)]
    _, steps = seam_steps(_walls(drift))
    assert len(steps) == 7 and max(steps) <= 0.31
    # random: seams spread round the loop, the same on every run
    walls = _walls([disc] * 12, seam_position="random")
    again = _walls([disc] * 12, seam_position="random")
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(walls, again))
    _, steps = seam_steps(walls)
    assert len(steps) == 11 and np.median(steps) > 2.0
    starts = np.array([layer[0][0] for layer in walls])
    angles = np.arctan2(starts[:, 1] - 110, starts[:, 0] - 110)
    assert np.ptp(angles) > np.pi / 2


def test_an_aligned_seam_starts_in_a_concave_corner():
    # an L: its one concave corner (the offset rounds it into an arc) hides the seam
    ell = Polygon([(100, 100), (130, 100), (130, 110), (110, 110), (110, 130), (100, 130)])
    for layer in _walls([ell] * 3):
        (path,) = layer
        assert np.hypot(*(path[0] - (110, 110))) < 1.0


def test_nearest_seams_start_where_the_head_is():
    square = box(100, 100, 120, 120)
    tp = generate_toolpaths(stack([square] * 3), dataclasses.replace(
        ToolpathSettings(), infill_percent=0, adhesion="none", seam_position="nearest"),
        PrinterSettings())
    checked = 0
    for layer in tp.layers:
        for before, path in zip(layer.paths, layer.paths[1:]):
            if path.kind.startswith("wall"):
                body = path.points[:-1]
                nearest = body[np.argmin(np.hypot(*(body - before.points[-1]).T))]
                assert np.array_equal(path.points[0], nearest)
                checked += 1
    assert checked >= 3
