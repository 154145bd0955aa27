"""The shared models and the mis-wound, self-intersecting and open scan-like
meshes through slicing, supports, toolpaths and G-code in random build
directions, without an exception and with the checks of
``orientation_cases.run`` (each layer's area against the facets' section, paths
on every layer, the G-code file check) (issue 14). A few directions per model,
scaled to 20 mm and sliced at a coarse 0.4 mm here;
``benchmarks/random_orientations.py`` runs 200 per model at full size."""

from __future__ import annotations

import pytest

from conftest import MODELS
from orientation_cases import cases, random_directions, references, run

DIRECTIONS_PER_MODEL = 2


@pytest.fixture(scope="module")
def small_models():
    return cases(MODELS, size_mm=20.0)


@pytest.mark.parametrize("name", ["bottle.stl", "bunny.stl", "fandisk.stl", "featuretype.stl",
                                  "rocker-arm.stl", "teapot.stl", "tray-oversize.stl",
                                  "xyz-cube.stl", "mis-wound", "crossing", "holey-scan"])
def test_random_directions_slice_and_get_toolpaths(small_models, name):
    mesh = small_models[name]
    reference = references(20.0).get(name)
    for i, direction in enumerate(random_directions(DIRECTIONS_PER_MODEL,
                                                    seed=sum(map(ord, name)))):
        result = run(mesh, direction, 0.4, check_gcode=i == 0, reference=reference)
        assert result["layers"] >= 20 * abs(direction).min() / 0.4 and result["paths"] > 0


@pytest.mark.parametrize("direction", [
    # found by the long run (benchmarks/random_orientations.py): before, GEOSException
    # "Invalid number of points in LinearRing found 2" in the slicer's snap_regions
    (0.5718879113983445, -0.7598891615414897, -0.309051256215229),
    # before, layer 12 came out empty (0 of 202 mm^2): the union of crossing loops kept only
    # the direct Polygon members of what make_valid returned (the low-resolution bunny's fault)
    (-0.670394345314389, -0.723622890199949, 0.16413815689584244),
    # its bottom layer lies against a hole: ~55 % of the closed torus' 4.6 mm^2
    (-0.98632690117391, -0.024237261804305982, -0.16300858615699254),
])
def test_holey_scan_at_full_size_in_directions_the_long_run_found(direction):
    import numpy as np

    mesh = cases(MODELS, None, shared=())["holey-scan"]
    run(mesh, np.array(direction), 0.4, check_gcode=True,
        reference=references(None)["holey-scan"])


@pytest.mark.long
def test_bunny_at_full_size_where_the_travel_area_union_failed():
    """Found by the long run: layer 50's part ∪ support (the travel area), computed on
    the workers outside the per-layer repair, raised GEOS's "unable to assign free
    hole to a shell" and failed the job; now that union is repaired like a layer."""
    import numpy as np

    from gcode.mesh import load_mesh

    mesh = load_mesh(MODELS / "bunny.stl")
    result = run(mesh, np.array((0.605277, -0.401906, 0.687104)), 0.4, check_gcode=True)
    assert result["layers"] > 150 and result["paths"] > 0
