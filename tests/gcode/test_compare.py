"""``slicerd compare`` on two small models: files, the numbers' consistency, orderings."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from conftest import REPO, model_path
from daemon.config import load_config
from gcode.baselines import crowding_distance, fast_non_dominated_sort, plan_volume_error
from gcode.mesh import load_mesh
from gcode.objective import evaluate
from gcode.slicer import place_mesh, uniform_plan


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    torus = out / "torus.stl"
    tm = trimesh.creation.torus(major_radius=15, minor_radius=5, major_sections=48,
                                minor_sections=24)
    tm.export(torus)
    cube = model_path("xyz-cube.stl")
    proc = subprocess.run([sys.executable, "-m", "daemon.cli", "compare", str(cube), str(torus),
                           "--out", str(out), "--grid", "3000"],
                          capture_output=True, text=True, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr
    # not a terminal: one line per model and stage, in order, before the table (issue 32)
    from daemon.cli.compare import COMPARE_STAGES
    stages = [line for line in proc.stdout.splitlines() if line.startswith("stage: ")]
    assert stages == [f"stage: {model}: {stage}" for model in ("xyz-cube.stl", "torus.stl")
                      for stage in COMPARE_STAGES]
    return out, json.loads((out / "results.json").read_text())


def test_files_are_written(compared):
    out, results = compared
    assert [r["name"] for r in results["results"]] == ["xyz-cube", "torus"]
    for name in ("table1.csv", "table2.csv", "report.md"):
        assert (out / name).stat().st_size > 0
    with open(out / "table2.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["model", "DS", "AAD", "NSGA", "GSO"] and len(rows) == 3
    for r in results["results"]:
        for plot in (f"{r['name']}-convergence.png", f"{r['name']}-objective-map.png"):
            assert (out / plot).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "## Table 1" in report and "## Table 2" in report and "published" in report


def test_numbers_hold_together(compared):
    _, results = compared
    cfg = load_config("paper")
    h_min = cfg.printer.min_layer_height_mm
    for r in results["results"]:
        m = r["methods"]
        # GSO is within 0.1 % of the reference optimum and minimises Y among the
        # uniform-plan methods
        assert m["GSO"]["distance_to_reference"] <= 1e-3
        for other in ("DS", "NSGA", "GSO-paper"):
            assert m["GSO"]["objective"] <= m[other]["objective"] * (1 + 1e-9)
        # NSGA minimises dV alone, which drives h to its lower bound
        assert m["NSGA"]["layer_height_mm"] <= h_min * 1.05
        # AAD never slices thinner than DS (same direction, layers >= h_min)
        assert m["AAD"]["slices"] <= m["DS"]["slices"]
        assert m["DS"]["layer_height_mm"] == h_min
        for row in m.values():
            assert row["volume_error_measured_mm3"] >= 0 and row["slices"] >= 1
        assert r["methods"]["NSGA"]["evaluations"] > 0


def test_aad_steps_at_least_as_much_as_ds(compared):
    # same direction (+Z); every AAD layer is at least h_min thick, and eq. 8 grows with h
    _, results = compared
    for r in results["results"]:
        m = r["methods"]
        assert m["AAD"]["direction"] == m["DS"]["direction"] == [0.0, 0.0, 1.0]
        assert m["AAD"]["volume_error_modelled_mm3"] >= m["DS"]["volume_error_modelled_mm3"] - 1e-9


def test_plan_volume_error_is_eq_8_for_a_uniform_plan():
    cfg = load_config("paper")
    mesh = load_mesh(model_path("teapot.stl"))
    d = np.array([0.3, -0.2, 0.93])
    d /= np.linalg.norm(d)
    placed = place_mesh(mesh, d, cfg.printer)
    plan = uniform_plan(placed.height_mm, 0.25, 0.25)
    assert plan_volume_error(placed, plan, cfg.objective) == pytest.approx(
        evaluate(mesh, d, 0.25, cfg.objective)[0], rel=1e-9)


def test_non_dominated_sort_and_crowding():
    f = np.array([[1, 5], [2, 2], [5, 1], [3, 3], [4, 4], [6, 6]], dtype=float)
    rank = fast_non_dominated_sort(f)
    assert rank.tolist() == [0, 0, 0, 1, 2, 3]
    crowd = crowding_distance(f, rank)
    assert np.isinf(crowd[[0, 2]]).all() and crowd[1] == pytest.approx(2.0)
    single = fast_non_dominated_sort(np.array([[3.0], [1.0], [2.0], [1.0]]))
    assert single.tolist() == [2, 0, 1, 0]
