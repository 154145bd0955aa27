"""Gyroid sparse infill and monotonic solid fill (issue 27), on closed-form shapes.

* gyroid: its lines at 20 % carry 20 % of the sparse area over a whole period of layers,
  and each layer's lines lie on the one surface (near the layer below's);
* monotonic: of two solid lines on neighbouring scanlines that overlap, the lower is
  printed first (rectilinear's shortest tour breaks that on a U);
* both at 100 %: every layer extrudes its area within 0.1 %.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, box

from gcode.settings import PrinterSettings, ToolpathSettings
from gcode.toolpaths import flow_spacing_mm, generate_toolpaths
from gcode.toolpaths.gyroid import gyroid_lines, length_per_area
from test_toolpaths import stack, volume

PRINTER = PrinterSettings()
W = 1.125 * PRINTER.nozzle_diameter_mm
U = box(100, 100, 140, 140).difference(box(110, 115, 130, 141))   # a U, open at the top


def _length(lines) -> float:
    return sum(float(np.hypot(*np.diff(line, axis=0).T).sum()) for line in lines)


def test_gyroid_carries_the_density_over_a_period_and_stacks():
    s = flow_spacing_mm(W, 0.2)
    region = box(80, 80, 140, 140).difference(Point(110, 110).buffer(10))
    period = 2 * math.pi * length_per_area() * s / 0.2
    zs = np.arange(0.1, period, 0.2)
    layers = [gyroid_lines(region, s, 0.2, float(z), 0.02) for z in zs]
    fractions = [_length(lines) * s / region.area for lines in layers]
    assert np.mean(fractions) == pytest.approx(0.2, rel=0.03)     # 31 layers of a period
    assert 0.12 < min(fractions) and max(fractions) < 0.4     # the surface's own variation
    for lines in layers:
        # (the straightened ends may cut a curve by its sagitta, under the resolution)
        assert all(region.buffer(0.02).covers(shapely.LineString(line)) for line in lines)
    # one surface: each layer's lines near the layer below's (the surface's slope allows
    # more where it is nearly flat; most of a layer lies within a line width)
    for below, here in zip(layers, layers[1:]):
        ref = shapely.MultiLineString(below)
        pts = shapely.points(np.concatenate(here)[::5])
        assert np.median(shapely.distance(pts, ref)) < W / 2


def _solid_segments(layer, angle_rad):
    """(print rank, scanline, u from, u to) of each skin line along the hatch direction."""
    d = np.array([math.cos(angle_rad), math.sin(angle_rad)])
    normal = np.array([-d[1], d[0]])
    s = flow_spacing_mm(W, layer.height_mm)
    rows, rank = [], 0
    for path in layer.paths:
        if path.kind != "skin":
            continue
        v, u = path.points @ normal, path.points @ d
        for j in range(len(v) - 1):
            rank += 1
            if abs(v[j + 1] - v[j]) < 1e-6 and u[j + 1] != u[j]:
                rows.append((rank, round(v[j] / s - 0.5), min(u[j], u[j + 1]),
                             max(u[j], u[j + 1])))
    return rows


def _out_of_order(tp) -> int:
    """Pairs of overlapping neighbouring solid lines where the upper one went first."""
    bad = 0
    for layer in tp.layers:
        rows = _solid_segments(layer, 0.0)
        for r1, k1, a0, a1 in rows:
            for r2, k2, b0, b1 in rows:
                if k2 == k1 + 1 and min(a1, b1) - max(a0, b0) > 1e-6 and r2 < r1:
                    bad += 1
    return bad


def test_monotonic_fill_lays_every_line_beside_the_one_below():
    settings = dataclasses.replace(ToolpathSettings(), infill_percent=100, adhesion="none",
                                   infill_angle_deg=0.0, perimeters=1)
    mono = generate_toolpaths(stack([U] * 4), dataclasses.replace(
        settings, skin_pattern="monotonic"), PRINTER)
    assert sum(len(_solid_segments(layer, 0.0)) for layer in mono.layers) > 200
    assert _out_of_order(mono) == 0
    plain = generate_toolpaths(stack([U] * 4), settings, PRINTER)
    assert _out_of_order(plain) > 0


@pytest.mark.parametrize("pattern", [{"infill_pattern": "gyroid"},
                                     {"skin_pattern": "monotonic"}])
@pytest.mark.parametrize("region", [U, Point(110, 110).buffer(15, quad_segs=64)])
def test_full_infill_extrudes_the_area_within_a_thousandth(pattern, region):
    settings = dataclasses.replace(ToolpathSettings(), infill_percent=100, adhesion="none",
                                   **pattern)
    tp = generate_toolpaths(stack([region] * 3), settings, PRINTER)
    for layer in tp.layers:
        assert volume(layer) == pytest.approx(region.area * layer.height_mm, rel=1e-3)
