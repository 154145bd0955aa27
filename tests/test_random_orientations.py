"""The shared models and the mis-wound, self-intersecting and open scan-like
meshes through slicing, supports and toolpaths in random build directions,
without an exception (issue 14). A few directions per model, scaled to 20 mm
and sliced at a coarse 0.4 mm here; ``benchmarks/random_orientations.py`` runs
200 per model at full size."""

from __future__ import annotations

import pytest

from conftest import SHARED_MODELS
from orientation_cases import cases, random_directions, run

DIRECTIONS_PER_MODEL = 2


@pytest.fixture(scope="module")
def small_models():
    if not SHARED_MODELS.is_dir():
        pytest.skip("../shared/models not present")
    return cases(SHARED_MODELS, size_mm=20.0)


@pytest.mark.parametrize("name", ["bottle.stl", "bunny.stl", "fandisk.stl", "featuretype.stl",
                                  "rocker-arm.stl", "teapot.stl", "tray-oversize.stl",
                                  "xyz-cube.stl", "mis-wound", "crossing", "holey-scan"])
def test_random_directions_slice_and_get_toolpaths(small_models, name):
    mesh = small_models[name]
    for i, direction in enumerate(random_directions(DIRECTIONS_PER_MODEL,
                                                    seed=sum(map(ord, name)))):
        result = run(mesh, direction, 0.4)
        assert result["layers"] >= 20 * abs(direction).min() / 0.4 and result["paths"] > 0
