"""Profiles load once into typed objects; every error is one line naming key, value, range."""

import json
import math
import subprocess
import sys

import pytest
import yaml

from conftest import REPO
from daemon.config import Config, ConfigError, build_config, load_config, render_profile


def error(data=None, overrides=()):
    with pytest.raises(ConfigError) as err:
        build_config(data or {}, overrides)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_default_yaml_equals_the_built_in_default_and_lists_every_key():
    path = REPO / "config" / "default.yaml"
    loaded = load_config(path)
    builtin = Config()
    for name in vars(builtin):
        assert getattr(loaded, name) == getattr(builtin, name) or name == "source", name
    data = yaml.safe_load(path.read_text())
    for name in data:
        section = getattr(builtin, name)
        assert set(data[name]) == set(vars(section)), f"config/default.yaml [{name}] is stale"


def test_default_profile_is_the_generic_printer():
    p = Config().printer
    assert (p.bed_x_mm, p.bed_y_mm, p.max_z_mm) == (220, 220, 250)
    assert p.nozzle_diameter_mm == 0.4 and p.filament_diameter_mm == 1.75
    assert (p.min_layer_height_mm, p.max_layer_height_mm) == (0.08, 0.32)


def test_paper_profile_is_the_papers_settings():
    c = load_config(REPO / "config" / "paper.yaml")
    assert (c.objective.k1, c.objective.k2) == (0.6, 0.4)
    assert (c.printer.min_layer_height_mm, c.printer.max_layer_height_mm) == (0.07, 1.9)
    assert (c.optimizer.iterations, c.optimizer.population) == (200, 20)
    assert c.optimizer.initial_head_angle_rad == pytest.approx(math.pi / 4)
    assert c.optimizer.head_constant_a == 0          # round(sqrt(3 + 1)) = 2
    assert c.printer.z_step_mm == 0 and c.optimizer.fit_build_volume is False


def test_errors_name_key_value_and_range():
    assert error({"optimizer": {"iterations": 0}}) == (
        "config: optimizer.iterations = 0: expected an integer >= 1 <= 100000")
    assert "config: objective.k1 = 'abc': expected a number" in error({"objective": {"k1": "abc"}})
    msg = error({"printer": {"nozzle_size": 0.4}})
    assert "unknown key printer.nozzle_size" in msg and "nozzle_diameter_mm" in msg
    assert "unknown section 'printerz'" in error({"printerz": {}})
    assert "optimizer.polish = 'yes': expected true or false" in error({"optimizer": {"polish": "yes"}})
    assert "one of 'rectilinear', 'grid', 'gyroid'" in error(
        {"toolpaths": {"infill_pattern": "honeycomb"}})
    msg = error({"printer": {"min_layer_height_mm": 0.3, "max_layer_height_mm": 0.2}})
    assert "printer.min_layer_height_mm = 0.3 is above printer.max_layer_height_mm = 0.2" in msg
    assert "expected a number" in error({"printer": {"bed_x_mm": float("nan")}})
    assert "expected section.key=value" in error(overrides=["optimizer.seed"])


def test_overrides_are_typed_and_win():
    c = build_config({"optimizer": {"seed": 3}}, ["optimizer.seed=7", "printer.bed_x_mm=300",
                                                   "optimizer.polish=false"])
    assert c.optimizer.seed == 7 and c.printer.bed_x_mm == 300.0
    assert isinstance(c.printer.bed_x_mm, float) and c.optimizer.polish is False
    assert "config: printer.bed_x_mm = -1: expected a number > 0 <= 2000" in error(
        overrides=["printer.bed_x_mm=-1"])


def test_render_profile_round_trips(tmp_path):
    c = build_config({}, ["gcode.nozzle_temp_c=205", "mesh.merge_tolerance_mm=1e-05"])
    path = tmp_path / "p.yaml"
    path.write_text(render_profile(c))
    again = load_config(path)
    for name in ("printer", "mesh", "gcode", "serial", "optimizer"):
        assert getattr(again, name) == getattr(c, name)


def test_bad_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("printer: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: line \d+"):
        load_config(bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.yaml")


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "daemon.cli", *args], capture_output=True,
                          text=True, cwd=REPO)


def test_cli_version_help_and_config_errors():
    out = run_cli("--version")
    assert out.returncode == 0 and out.stdout.startswith("slicerd ")
    out = run_cli("--help")
    assert out.returncode == 0 and "optimize" in out.stdout
    out = run_cli("optimize", "--set", "optimizer.population=1")
    assert out.returncode == 2
    assert out.stderr == ("slicerd: config: optimizer.population = 1: expected an integer "
                          ">= 3 <= 10000\n")


def test_cli_optimize_json_on_the_bundled_sample():
    out = run_cli("optimize", "--json")
    assert out.returncode == 0, out.stderr
    record = json.loads(out.stdout)
    for key in ("model", "facets", "direction", "theta1_deg", "theta2_deg", "layer_height_mm",
                "volume_error_mm3", "layers", "objective", "evaluations", "seconds",
                "objective_as_placed"):
        assert key in record
    assert record["facets"] == 12
    assert sum(x * x for x in record["direction"]) == pytest.approx(1.0)
    # a face lands on the bed (to the float32 precision of the STL vertices)
    assert record["volume_error_mm3"] == pytest.approx(0.0, abs=1e-5)
    assert record["height_mm"] == pytest.approx(20.0)
    assert record["objective"] < record["objective_as_placed"]


def test_the_support_angle_is_one_angle_for_the_supports_and_the_optimizer(tmp_path):
    # either key gives both; a --set wins over the file; both different at one level is refused
    for overrides, expected in ((["support.angle_deg=60"], 60.0),
                                (["objective.overhang_angle_deg=40"], 40.0)):
        for profile in (None, "default"):
            cfg = load_config(profile, overrides)
            assert cfg.support.angle_deg == cfg.objective.overhang_angle_deg == expected
    profile = tmp_path / "p.yaml"
    profile.write_text("support:\n  angle_deg: 45\n")
    cfg = load_config(profile)
    assert cfg.objective.overhang_angle_deg == 45.0
    assert load_config(profile, ["objective.overhang_angle_deg=55"]).support.angle_deg == 55.0
    with pytest.raises(ConfigError, match="support.angle_deg = 60 and objective.overhang_angle_deg = 40"):
        load_config(None, ["support.angle_deg=60", "objective.overhang_angle_deg=40"])
    profile.write_text("support:\n  angle_deg: 45\nobjective:\n  overhang_angle_deg: 50\n")
    with pytest.raises(ConfigError, match="one angle"):
        load_config(profile)
