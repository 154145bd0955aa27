"""The part fan's ramp over the first layers (gcode.full_fan_layer, PrusaSlicer's
full_fan_speed_layer), read from the G-code alone.

The truth is PrusaSlicer's CoolingBuffer rule written out here: on layer ``n`` with
``disable <= n`` and ``n + 1 < full``, the layer's fan (and the bridges') is its fan times
``(n + 1 - disable) / (full - disable)``, rounded half up; below ``disable`` it is off; from
``full - 1`` on it is the fan itself. The reader below knows only M106/M107, ``;LAYER_CHANGE``
and extrusions; it shares no code with gcode.cooling or gcode.writer.
"""

from __future__ import annotations

import math

import pytest
import trimesh

from daemon.config import load_config
from gcode.cooling import bridge_fan_percent, fan_percent_for
from gcode.pipeline import run_pipeline
from gcode.settings import GcodeSettings


def ramp_truth(percent: float, layer: int, disable: int, full: int) -> int:
    if layer < disable:
        return 0
    if layer + 1 < full:
        return int(math.floor(percent * (layer + 1 - disable) / (full - disable) + 0.5))
    return int(percent)


def fan_at_each_layer(text: str) -> list[int]:
    """The M106 value (0..255) in force at each layer's first extrusion."""
    fan, layers, seen = 0, [], True
    for raw in text.splitlines():
        code = raw.split(";", 1)[0].split()
        if raw.startswith(";LAYER_CHANGE"):
            seen = False
            continue
        if not code:
            continue
        if code[0] == "M106":
            fan = int(float(next((w[1:] for w in code[1:] if w[0] == "S"), "255")))
        elif code[0] == "M107":
            fan = 0
        elif code[0] in ("G0", "G1") and not seen and any(
                w[0] == "E" and float(w[1:]) > 0 for w in code[1:]) and any(
                w[0] in "XY" for w in code[1:]):
            layers.append(fan)
            seen = True
    return layers


def _slice(tmp_path, *sets: str) -> str:
    stl = tmp_path / "box.stl"
    trimesh.creation.box(extents=(20.0, 20.0, 3.0)).export(stl)
    config = load_config(None, ["gcode.fan_always_on=true", "gcode.min_fan_percent=90",
                                "gcode.max_fan_percent=90", "gcode.min_layer_time_s=0",
                                "gcode.fan_below_layer_time_s=0", "toolpaths.adhesion=none",
                                *sets])
    out = tmp_path / "box.gcode"
    run_pipeline(stl, config, out, optimize_direction=False, layer_height_mm=0.2,
                 infill_percent=20, measure=False)
    return out.read_text()


@pytest.mark.parametrize("disable, full", [(1, 5), (0, 4), (2, 3)])
def test_fan_ramps_up_over_the_first_layers(tmp_path, disable, full):
    text = _slice(tmp_path, f"gcode.fan_start_layer={disable}", f"gcode.full_fan_layer={full}")
    fans = fan_at_each_layer(text)
    assert len(fans) == 15
    want = [int(round(ramp_truth(90, n, disable, full) * 2.55)) for n in range(len(fans))]
    assert fans == want
    if full - disable > 1:
        assert 0 < fans[disable] < fans[-1]       # a real ramp, not a step


def test_no_ramp_by_default(tmp_path):
    fans = fan_at_each_layer(_slice(tmp_path, "gcode.fan_start_layer=1"))
    assert fans == [0] + [int(round(90 * 2.55))] * (len(fans) - 1)


def test_bridges_ramp_with_the_layer():
    gcode = GcodeSettings(fan_start_layer=1, full_fan_layer=5, bridge_fan_percent=100,
                          fan_always_on=True, min_fan_percent=40, max_fan_percent=40,
                          min_layer_time_s=0, fan_below_layer_time_s=0)
    for n in range(8):
        layer = fan_percent_for(100.0, n, gcode)
        assert layer == ramp_truth(40, n, 1, 5)
        want = layer if n < 1 else max(layer, ramp_truth(100, n, 1, 5))
        assert bridge_fan_percent(layer, n, gcode) == want


def test_exact_pwm_writes_prusaslicers_numbers(tmp_path):
    text = _slice(tmp_path, "gcode.fan_start_layer=1", "gcode.full_fan_layer=4",
                  "gcode.max_fan_percent=100", "gcode.min_fan_percent=100",
                  "gcode.fan_pwm_exact=true")
    speeds = [line.split()[1] for line in text.splitlines() if line.startswith("M106")]
    assert speeds == ["S84.15", "S170.85", "S255"]        # 33 %, 67 %, 100 % times 2.55
