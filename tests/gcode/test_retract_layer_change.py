"""toolpaths.retract_layer_change (PrusaSlicer's retract_layer_change): the travel to every
layer's first path retracts, read from the G-code alone (a retraction, E < 0, between each
``;LAYER_CHANGE`` and that layer's first extrusion)."""

from __future__ import annotations

import trimesh

from daemon.config import load_config
from gcode.pipeline import run_pipeline


def retracted_layer_changes(text: str) -> list[bool]:
    """Per layer after the first: whether a retraction comes before its first extrusion."""
    out, waiting, pulled = [], False, False
    for raw in text.splitlines():
        if raw.startswith(";LAYER_CHANGE"):
            if waiting:                 # a layer without an extrusion
                out.append(pulled)
            waiting, pulled = True, False
            continue
        words = raw.split(";", 1)[0].split()
        if not words or words[0] != "G1" or not waiting:
            continue
        e = next((float(w[1:]) for w in words[1:] if w[0] == "E"), None)
        xy = any(w[0] in "XY" for w in words[1:])
        if e is not None and e < 0 and not xy:
            pulled = True
        elif e is not None and e > 0 and xy:
            out.append(pulled)
            waiting = False
    return out[1:]                      # the first layer comes from the start G-code


def _slice(tmp_path, flag: str) -> str:
    stl = tmp_path / "box.stl"
    trimesh.creation.box(extents=(12.0, 12.0, 2.0)).export(stl)
    config = load_config(None, [f"toolpaths.retract_layer_change={flag}",
                                "toolpaths.combing=true", "toolpaths.retract_length_mm=0.8",
                                "toolpaths.adhesion=none", "gcode.relative_e=true"])
    out = tmp_path / "box.gcode"
    run_pipeline(stl, config, out, optimize_direction=False, layer_height_mm=0.2,
                 infill_percent=100, measure=False)
    return out.read_text()


def test_every_layer_change_retracts(tmp_path):
    changes = retracted_layer_changes(_slice(tmp_path, "true"))
    assert len(changes) == 9 and all(changes)


def test_off_a_combed_layer_change_inside_the_part_does_not(tmp_path):
    changes = retracted_layer_changes(_slice(tmp_path, "false"))
    assert len(changes) == 9 and not all(changes)
