"""Per-feature accelerations (PrusaSlicer's default/first_layer/perimeter/bridge/infill
_acceleration): the M204 the G-code holds at every extrusion, read from the G-code alone, and
the estimate that uses them.

The truth is PrusaSlicer 2.5's GCode.cpp rule written out here: the first layer's value on the
first layer, else the feature's (walls; bridges; infill and skin), else the default; every
move between paths at the default; each capped at the machine's printing limit (as
PrusaSlicer's estimate caps M204).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from daemon.config import load_config
from gcode.estimate import estimate_times, estimate_times_reference
from gcode.pipeline import run_pipeline
from gcode.settings import GcodeSettings
from gcode.types import MOVE_KINDS, MoveProgram

LIMIT = 1200.0
ACCEL = {"default": 1500.0, "first_layer": 600.0, "perimeter": 900.0, "infill": 1300.0,
         "bridge": 700.0}
FEATURE = {"WALL-OUTER": "perimeter", "WALL-INNER": "perimeter", "FILL": "infill",
           "SKIN": "infill", "BRIDGE": "bridge"}


def truth(type_name: str | None, layer: int) -> float:
    if type_name is None:                       # between paths
        value = ACCEL["default"]
    elif layer == 0:
        value = ACCEL["first_layer"]
    else:
        value = ACCEL[FEATURE.get(type_name, "default")]
    return min(value, LIMIT)


def m204_at_moves(text: str, word: str):
    """(M204 value in force, ;TYPE: or None for a move without extrusion, layer) per move
    after the first layer change."""
    accel, kind, layer, out = None, None, -1, []
    for raw in text.splitlines():
        if raw.startswith(";LAYER_CHANGE"):
            layer += 1
            continue
        if raw.startswith(";TYPE:"):
            kind = raw[6:]
            continue
        code = raw.split(";", 1)[0].split()
        if not code or layer < 0:
            continue
        if code[0] == "M204":
            words = {w[0]: float(w[1:]) for w in code[1:]}
            assert set(words) == {word}, raw
            accel = words[word]
        elif code[0] == "G1":
            words = {w[0]: float(w[1:]) for w in code[1:] if w[0] in "XYZE"}
            extruding = words.get("E", 0) > 0 and ("X" in words or "Y" in words)
            out.append((accel, kind if extruding else None, layer))
    return out


def _config(word: str = "S", **extra):
    sets = [f"gcode.{k}_acceleration_mm_s2={v:g}" for k, v in ACCEL.items()]
    sets += [f"gcode.max_acceleration_mm_s2={LIMIT:g}", f"gcode.acceleration_word={word}",
             "gcode.travel_acceleration_mm_s2=2000"]
    sets += [f"{k}={v}" for k, v in extra.items()]
    return load_config(None, sets)


@pytest.mark.parametrize("word", ["S", "P"])
def test_every_extrusion_runs_at_its_features_m204(tmp_path, word):
    stl = tmp_path / "box.stl"
    trimesh.creation.box(extents=(20.0, 20.0, 2.0)).export(stl)
    out = tmp_path / "box.gcode"
    run_pipeline(stl, _config(word), out, optimize_direction=False,
                          layer_height_mm=0.2, infill_percent=20, measure=False)
    moves = m204_at_moves(out.read_text(), word)
    kinds = {k for _, k, _ in moves}
    assert {"WALL-OUTER", "FILL", "SKIN", None} <= kinds
    wrong = [(a, k, n) for a, k, n in moves if k is not None and a != truth(k, n)]
    assert not wrong, wrong[:5]
    # the moves between paths (travel, lift, retraction) run at the default
    between = [a for a, k, n in moves if k is None]
    assert set(between) <= {truth(None, 0), None}


def test_off_by_default_no_m204_among_the_moves(tmp_path):
    stl = tmp_path / "box.stl"
    trimesh.creation.box(extents=(10.0, 10.0, 1.0)).export(stl)
    out = tmp_path / "box.gcode"
    run_pipeline(stl, load_config(None, []), out, optimize_direction=False,
                 layer_height_mm=0.2, measure=False)
    text = out.read_text()
    assert "M204" not in text[text.index(";LAYER_CHANGE"):]


def _program(moves, layer=0):
    start = (0.0, 0.0, 0.2)
    return MoveProgram(xyz=np.array([m[:3] for m in moves], dtype=float),
                       e_mm=np.array([m[3] for m in moves], dtype=float),
                       feed_mm_s=np.array([m[4] for m in moves], dtype=float),
                       kind=np.array([MOVE_KINDS.index(m[5]) for m in moves], dtype=np.int8),
                       layer=np.full(len(moves), layer, dtype=np.int32), start_xyz=start,
                       layer_z_mm=(0.2, 0.4), layer_height_mm=(0.2, 0.2), layer_index=(0, 1))


def _limits(word="S"):
    return GcodeSettings(**{f"{k}_acceleration_mm_s2": v for k, v in ACCEL.items()},
                         max_acceleration_mm_s2=LIMIT, acceleration_word=word,
                         travel_acceleration_mm_s2=2000.0)


@pytest.mark.parametrize("kind, layer", [("infill", 1), ("wall-outer", 1), ("bridge", 1),
                                         ("support", 1), ("infill", 0)])
def test_estimate_accelerates_at_the_features_value(kind, layer):
    # one long move from rest to rest: L / v + v / a
    t = estimate_times(_program([(100, 0, 0.2, 1.0, 50, kind)], layer), _limits()).sum()
    a = truth({"infill": "FILL", "wall-outer": "WALL-OUTER", "bridge": "BRIDGE",
               "support": "SUPPORT"}[kind], layer)
    assert t == pytest.approx(100 / 50 + 50 / a, rel=1e-12)


@pytest.mark.parametrize("word, a", [("S", min(ACCEL["default"], LIMIT)), ("P", 2000.0)])
def test_travel_runs_at_the_default_with_s_and_at_the_travel_limit_with_p(word, a):
    t = estimate_times(_program([(100, 0, 0.2, 0.0, 50, "travel")], 1), _limits(word)).sum()
    assert t == pytest.approx(100 / 50 + 50 / a, rel=1e-12)


def test_vectorised_equals_step_by_step_with_features():
    rng = np.random.default_rng(3)
    moves, x, y = [], 100.0, 100.0
    for _ in range(2000):
        kind = ["infill", "travel", "wall-outer", "bridge", "retract", "skin"][rng.integers(0, 6)]
        if kind == "retract":
            moves.append((x, y, 0.2, -0.8, 35, kind))
            continue
        x += rng.normal(0, 3)
        y += rng.normal(0, 3)
        moves.append((x, y, 0.2, 0.0 if kind == "travel" else 0.05,
                      float(rng.choice([25, 60, 150])), kind))
    program = _program(moves, 1)
    fast = estimate_times(program, _limits())
    assert np.allclose(fast, estimate_times_reference(program, _limits()), rtol=1e-9)
    # slower than the same program at the machine limit everywhere (the walls and bridges
    # run below it)
    assert fast.sum() > estimate_times(program, GcodeSettings(
        max_acceleration_mm_s2=LIMIT, travel_acceleration_mm_s2=LIMIT)).sum() * (1 + 1e-6)
    assert math.isfinite(fast.sum())
