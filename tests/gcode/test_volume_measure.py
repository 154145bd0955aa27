"""The measured volume error's fast path (chunks of sections, floating-precision
overlays) against the slow obvious one: every sample's section at once and each
symmetric difference on the precision grid (the function as it was)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import trimesh

import gcode.slicer as slicer
from conftest import model_path
from gcode.mesh import load_mesh, mesh_from_trimesh
from gcode.settings import PrinterSettings, SlicerSettings
from gcode.slicer import (measure_volume_error, place_mesh, plan_for, slice_mesh,
                          solid_for_slicing, symmetric_difference_areas, uniform_plan)

PRINTER = PrinterSettings()


def slow_volume_error(placed, sliced, samples, settings=SlicerSettings()):
    """The obvious measurement at the same samples: all sections at once, overlays
    on the grid."""
    z, w, regions = slicer.measure_samples(placed, sliced, samples)
    truth = slicer._sections(placed, z, settings).regions
    diff = shapely.area(shapely.symmetric_difference(regions, truth))
    return float((diff * w).sum())


def sliced(tm, direction=(0.0, 0.0, 1.0), h=0.2):
    placed = place_mesh(mesh_from_trimesh("shape", tm), direction, PRINTER)
    return placed, slice_mesh(placed, uniform_plan(placed.height_mm, h, h))


@pytest.mark.parametrize("shape, direction", [
    (trimesh.creation.icosphere(4, radius=12.0), (0.0, 0.0, 1.0)),
    (trimesh.creation.cone(radius=10.0, height=15.0, sections=256), (0.0, 0.0, 1.0)),
    (trimesh.creation.torus(15.0, 4.0), (0.3, -0.5, 0.8)),       # tilted: holes, saddles
    (trimesh.creation.box((10.0, 20.0, 10.1)), (0.0, 0.0, 1.0)),  # unprinted top band
])
def test_fast_measure_matches_the_slow_one_on_closed_form_shapes(shape, direction, monkeypatch):
    placed, model = sliced(shape, direction)
    slow = slow_volume_error(placed, model, 4)
    assert measure_volume_error(placed, model, 4) == pytest.approx(slow, rel=1e-6, abs=1e-6)
    # chunk boundaries anywhere (a prime chunk size) give the same figure
    monkeypatch.setattr(slicer, "_MEASURE_CHUNK_PLANES", 7)
    assert measure_volume_error(placed, model, 4) == pytest.approx(slow, rel=1e-6, abs=1e-6)


def test_fast_measure_of_a_sphere_is_near_the_integral():
    # the stack of cylinders cut at mid-layer vs the sphere: |pi (r_c^2 - r(z)^2)|
    # integrated per layer, r(z)^2 = R^2 - (z - R)^2 (the icosphere is within 0.2 %)
    radius, h = 12.0, 0.5
    placed, model = sliced(trimesh.creation.icosphere(5, radius=radius), h=h)
    expected = 0.0
    for layer in model.layers:
        zc = layer.z_cut_mm - placed.height_mm / 2
        z = np.linspace(layer.z_bottom_mm, layer.z_top_mm, 4001) - placed.height_mm / 2
        diff = np.abs(math.pi * ((radius ** 2 - zc ** 2) - (radius ** 2 - z ** 2)))
        expected += float(((diff[1:] + diff[:-1]) / 2).sum() * (z[1] - z[0]))
    assert measure_volume_error(placed, model, 16) == pytest.approx(expected, rel=0.03)


@pytest.mark.parametrize("name", ["fandisk.stl", "teapot.stl"])
def test_fast_measure_matches_the_slow_one_on_a_real_model(name):
    settings = SlicerSettings()
    mesh = load_mesh(model_path(name))
    placed = place_mesh(solid_for_slicing(mesh, settings), (0.2, 0.1, 1.0), PRINTER)
    model = slice_mesh(placed, plan_for(placed, 0.2, PRINTER, settings), settings)
    slow = slow_volume_error(placed, model, 4, settings)
    assert slow > 0
    assert measure_volume_error(placed, model, 4, settings) == pytest.approx(slow, rel=1e-6)


def test_symmetric_difference_areas_in_closed_form():
    grid = 1e-3
    a = shapely.set_precision(shapely.box(0, 0, 10, 10), grid)
    b = shapely.set_precision(shapely.box(5, 5, 15, 15), grid)
    ring = shapely.set_precision(shapely.Point(0, 0).buffer(5.0).difference(
        shapely.Point(0, 0).buffer(2.0)), grid)
    disc = shapely.set_precision(shapely.Point(0, 0).buffer(5.0), grid)
    out = symmetric_difference_areas(np.array([a, ring, a, shapely.MultiPolygon()], object),
                                     np.array([b, disc, a, b], object))
    assert out == pytest.approx([150.0, disc.area - ring.area, 0.0, 100.0], abs=1e-9)


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_radau_rule_integrates_polynomials_that_vanish_at_the_cut(k):
    nodes, weights = slicer.radau_rule(k)
    assert len(nodes) == k and ((nodes > 0) & (nodes <= 1)).all()
    for degree in range(1, 2 * k + 1):        # x^d, d >= 1: zero at the fixed node 0
        assert float((weights * nodes ** degree).sum()) == pytest.approx(1 / (degree + 1),
                                                                         rel=1e-12)
    # one degree more is not exact: the rule is no better than it says
    assert abs(float((weights * nodes ** (2 * k + 1)).sum()) - 1 / (2 * k + 2)) > 1e-9


def test_two_sections_a_layer_are_exact_on_a_cone():
    # the cone's section area is quadratic in z, so the symmetric difference with the
    # layer's cut, |A(z_cut) - A(z)|, is a quadratic that is 0 at the cut on either side:
    # one Radau height per half-layer integrates it exactly (the old midpoints did not)
    r, height, h = 10.0, 10.0, 0.5
    n = 512
    placed, model = sliced(trimesh.creation.cone(radius=r, height=height, sections=n), h=h)
    k = n / 2 * math.sin(2 * math.pi / n)           # polygon area = k * radius^2

    def area(z):
        return k * (r * (1 - z / height)) ** 2

    expected = 0.0
    for layer in model.layers:
        for lo, hi in ((layer.z_bottom_mm, layer.z_cut_mm), (layer.z_cut_mm, layer.z_top_mm)):
            z = np.linspace(lo, hi, 20001)
            diff = np.abs(area(layer.z_cut_mm) - area(z))
            expected += float(((diff[1:] + diff[:-1]) / 2).sum() * (z[1] - z[0]))
    assert measure_volume_error(placed, model, 2) == pytest.approx(expected, rel=1e-5)
    z, w, _ = slicer.measure_samples(placed, model, 2)
    # two heights a layer; the weights leave out the cut's own (1/4 of the layer at k = 1),
    # where the difference is 0
    assert len(z) == 2 * len(model.layers)
    assert w.sum() == pytest.approx(0.75 * placed.height_mm)
