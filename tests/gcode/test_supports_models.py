"""Every shared model prints supported: the default pipeline's G-code, read back by the
independent analyser (tests/gcode_analyser.py), extrudes at most 0.2 % of its volume over
nothing, whatever the build direction (the optimizer's, and a few fixed ones)."""

from __future__ import annotations

import pytest

from conftest import model_path
from daemon.config import load_config
from gcode.pipeline import run_pipeline
from gcode_analyser import analyse

LIMIT_PERCENT = 0.2
# the heaviest first (they start before the rest of the suite: the long marker)
MODELS = ["bunny", "rocker-arm", "featuretype", "bottle", "fandisk", "teapot", "xyz-cube"]
# directions the optimizer does not choose: a cube on its corner, the teapot upside down
# (the fandisk and rocker arm the way Tweaker-3 stands them are in benchmarks/bench_supports.py:
# minutes each through the analyser)
FIXED = [("xyz-cube", (1.0, 1.0, 1.0)), ("teapot", (0.0, 0.0, -1.0))]

def _check(tmp_path, name, direction=None):
    config = load_config(None, [])
    out = tmp_path / f"{name}.gcode"
    result = run_pipeline(model_path(f"{name}.stl"), config, out, measure=False,
                          direction=direction)
    report = analyse(out.read_text())
    assert report.unsupported_percent <= LIMIT_PERCENT, (name, direction, report.worst)
    assert report.support_mm3 == pytest.approx(result.printability["support_volume_mm3"],
                                               rel=1e-3, abs=1e-3)
    return report, result


@pytest.mark.long(2)
@pytest.mark.timeout(900)           # the bunny: ~750 layers of 0.08 mm through the analyser
@pytest.mark.parametrize("name", MODELS)
def test_default_pipeline_prints_every_model_supported(tmp_path, name):
    _check(tmp_path, name)


@pytest.mark.parametrize("name, direction", FIXED)
def test_fixed_directions_print_supported(tmp_path, name, direction):
    _check(tmp_path, name, direction)
