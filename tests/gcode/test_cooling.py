"""Cooling (issue 27), checked from the G-code alone (tests/gcode_analyser.py).

Every shared model (the oversize tray is refused) is sliced once as given at the
quality profile (tests/sliced_job.py: 0.6 mm layers, min layer time 10 s, fan 35 to
100 % between 60 s and 10 s). From the text only:

* every layer lasts at least ``min_layer_time_s`` at its commanded speeds (acceleration
  left out, so the printer takes longer still), unless every extrusion of it that is not
  a bridge runs at ``min_print_speed_mm_s`` or slower;
* the fan during each layer's extrusions is PrusaSlicer's rule for that layer's time
  (written out here again, apart from ``gcode.cooling``): off below ``fan_start_layer``,
  bridges at the bridge fan.
"""

from __future__ import annotations

import math
import re

import pytest

from gcode_analyser import cooling_by_layer
from sliced_job import make_quality_job, quality_config

MODELS = ("xyz-cube", "fandisk", "rocker-arm", "teapot", "bottle", "featuretype", "bunny")
F_STEP_MM_S = 0.1 / 60          # the G-code's F is in 0.1 mm/min


def expected_fan_pwm(time_s: float, position: int, g) -> int:
    """PrusaSlicer's fan rule (CoolingBuffer::apply_layer_cooldown) as PWM 0-255."""
    if position < g.fan_start_layer:
        return 0
    if time_s < g.min_layer_time_s:
        percent = g.max_fan_percent
    elif time_s < g.fan_below_layer_time_s:
        t = (time_s - g.min_layer_time_s) / (g.fan_below_layer_time_s - g.min_layer_time_s)
        percent = t * g.min_fan_percent + (1 - t) * g.max_fan_percent
    else:
        percent = g.min_fan_percent if g.fan_always_on else 0.0
    return round(math.floor(percent + 0.5) * 2.55)


@pytest.mark.parametrize("model", MODELS)
def test_every_layer_lasts_the_minimum_time_and_the_fan_follows_the_rule(tmp_path_factory,
                                                                          model):
    g = quality_config().gcode
    layers = cooling_by_layer(make_quality_job(tmp_path_factory, model).read_text())
    assert len(layers) > 10
    slowed = 0
    for n, layer in enumerate(layers):
        at_floor = layer.fastest_mm_s <= g.min_print_speed_mm_s + F_STEP_MM_S
        assert layer.time_s >= g.min_layer_time_s or at_floor, \
            f"{model} layer {n}: {layer.time_s:.2f} s with extrusions at {layer.fastest_mm_s:.1f} mm/s"
        slowed += layer.time_s < 1.05 * g.min_layer_time_s and not at_floor
        expected = expected_fan_pwm(layer.time_s, n, g)
        assert all(abs(pwm - expected) <= 3 for pwm in layer.fans), (model, n, layer)
        bridge = expected if n < g.fan_start_layer else max(
            expected, round(g.bridge_fan_percent * 2.55))
        assert all(abs(pwm - bridge) <= 3 for pwm in layer.bridge_fans), (model, n, layer)
    # the rule's middle range is seen: some layer's fan between min and max
    if model == "bunny":
        assert slowed > 0
        fans = set().union(*(layer.fans for layer in layers))
        assert any(round(35 * 2.55) + 3 < pwm < 255 - 3 for pwm in fans), fans


def test_the_estimate_sees_the_slowed_speeds(tmp_path):
    """A layer time of 60 s on the 20 mm cube: the estimate (the header and the result) is at
    least 60 s a layer, and each layer's extrusions no faster than they need."""
    from daemon.config import load_config
    from gcode.pipeline import run_pipeline
    from sliced_job import QUALITY_OVERRIDES, REPO

    config = load_config(None, QUALITY_OVERRIDES + ("gcode.min_layer_time_s=60",
                                                    "gcode.min_print_speed_mm_s=1"))
    out = tmp_path / "cube.gcode"
    result = run_pipeline(REPO / "tests" / "models" / "xyz-cube.stl", config, out,
                          optimize_direction=False, layer_height_mm=0.6, measure=False)
    text = out.read_text()
    layers = cooling_by_layer(text)
    assert all(60 <= layer.time_s < 60 * 1.01 for layer in layers)
    header_s = float(re.search(r"; estimated printing time: .* \((\d+) s\)", text).group(1))
    assert result.estimated_time_s >= 60 * len(layers)
    assert header_s == pytest.approx(result.estimated_time_s, abs=1)


def test_slow_down_caps_the_fastest_first_and_not_below_the_floor():
    """One layer of 100 mm at 60 mm/s and 100 mm at 20 mm/s (6.7 s) with an 8 s minimum:
    the 60 mm/s move is capped at F with 100/F + 5 = 8 (F = 33.3; 8.008 aimed at), the
    other keeps its 20; at a 30 s minimum both run at the 15 mm/s floor (13.3 s)."""
    import dataclasses

    import numpy as np

    from gcode.cooling import layer_times_s, slow_down
    from gcode.settings import GcodeSettings
    from gcode.types import MOVE_KINDS, MoveProgram

    kind = np.array([MOVE_KINDS.index("infill")] * 2, dtype=np.int8)
    program = MoveProgram(xyz=np.array([[100.0, 0, 0.2], [100.0, 100, 0.2]]),
                          e_mm=np.array([1.0, 1.0]), feed_mm_s=np.array([60.0, 20.0]),
                          kind=kind, layer=np.zeros(2, np.int32), start_xyz=(0.0, 0.0, 0.2),
                          layer_z_mm=(0.2,), layer_height_mm=(0.2,), layer_index=(0,))
    g = dataclasses.replace(GcodeSettings(), min_layer_time_s=8.0, min_print_speed_mm_s=15.0)
    slowed = slow_down(program, g)
    assert np.asarray(slowed.feed_mm_s)[0] == pytest.approx(100 / 3.008, abs=F_STEP_MM_S)
    assert np.asarray(slowed.feed_mm_s)[1] == 20.0
    assert layer_times_s(slowed)[0] >= 8.0
    floor = slow_down(program, dataclasses.replace(g, min_layer_time_s=30.0))
    assert np.asarray(floor.feed_mm_s).tolist() == [15.0, 15.0]
    assert slow_down(program, dataclasses.replace(g, min_layer_time_s=0.0)) is program
