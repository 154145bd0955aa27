"""``slicerd profile list/import/flatten``: PrusaSlicer configs and vendor presets as slicerd
profiles (issue 28).

Inheritance is checked on a bundle written here (the order PrusaSlicer's
``flatten_configbundle_hierarchy`` applies: own keys, then the parents from the last to the
first) and on the installed vendor bundles (/usr/share/PrusaSlicer/profiles; CI installs
prusa-slicer), where the MK3S's resolved values are the ones its INI's chain gives. The one
end-to-end check against PrusaSlicer itself: ``flatten``'s INI is loaded by ``prusa-slicer
--load`` and slices; the comparisons of G-code live in benchmarks/bench_profiles.py.
"""

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from conftest import REPO
from daemon.cli import main
from daemon.config import load_config
from daemon.prusa_profiles import Bundle, ProfileError, parse_ini

BUNDLES = Path("/usr/share/PrusaSlicer/profiles")
MK3S = ["--bundle", "PrusaResearch", "--printer", "Original Prusa i3 MK3S & MK3S+",
        "--filament", "Prusament PLA", "--print", "0.20mm QUALITY @MK3"]

BUNDLE_TEXT = r"""
# a user's config bundle
[vendor]
name = Test

[printer:*common*]
bed_shape = 0x0,200x0,200x200,0x200
retract_length = 1
retract_speed = 30
start_gcode = G28\nM109 S[first_layer_temperature]

[printer:*fast*]
retract_speed = 60
max_print_height = 150

[printer:*slow*]
retract_speed = 20
retract_lift = 0.3

[printer:Box]
inherits = *common*; *fast*; *slow*
printer_model = BOX
nozzle_diameter = 0.4
max_print_height = 180

[printer:Box Fast Last]
inherits = *common*; *slow*; "*fast*"

[filament:PLA]
first_layer_temperature = 215
temperature = 210
compatible_printers_condition = nozzle_diameter[0]==0.4

[filament:Big PLA]
inherits = PLA
compatible_printers_condition = nozzle_diameter[0]==0.8

[print:0.2]
layer_height = 0.2
"""


def needs_bundles():
    if not BUNDLES.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"{BUNDLES} missing: CI installs prusa-slicer")
        pytest.skip("PrusaSlicer's vendor bundles are not installed")


def test_inheritance_is_prusaslicers_order():
    bundle = Bundle(parse_ini(BUNDLE_TEXT, "test.ini"), "test")
    box = bundle.resolved("printer", "Box")
    assert box["max_print_height"] == "180"          # its own key wins
    assert box["retract_speed"] == "20"              # the last parent wins over earlier ones
    assert box["retract_lift"] == "0.3" and box["retract_length"] == "1"
    assert "inherits" not in box
    assert bundle.resolved("printer", "Box Fast Last")["retract_speed"] == "60"
    assert bundle.resolved("filament", "Big PLA")["temperature"] == "210"
    assert bundle.names("printer") == ["Box", "Box Fast Last"]     # no *abstract* one
    assert bundle.compatible("filament", "PLA", "Box")
    assert not bundle.compatible("filament", "Big PLA", "Box")


def test_an_obsolete_key_sets_its_option():
    # PrusaSlicer's aliases: the first option by name that lists it (bottom before top)
    from daemon.prusa_profiles import typed_config
    config = typed_config({"external_fill_pattern": "rectilinear", "perimeter_feed_rate": "33"})
    assert config["bottom_fill_pattern"].value == "rectilinear"
    assert config["top_fill_pattern"].value == "monotonic"          # PrusaSlicer's default
    assert config["perimeter_speed"].value == 33.0


@pytest.mark.parametrize("text, said", [
    ("[printer:A]\ninherits = B\n", "inherits an unknown preset 'B'"),
    ("[printer:A]\ninherits = B\n[printer:B]\ninherits = A\n", "inherits itself"),
    ("[printer:A]\nx = 1\nx = 2\n", "key x given twice"),
    ("[printer:A]\n[printer:A]\n", "section [printer:A] given twice"),
    ("solid cube\nfacet normal 0 0 1\n", "is this a PrusaSlicer INI"),
])
def test_bad_bundles_are_one_line(text, said):
    with pytest.raises(ProfileError) as caught:
        Bundle(parse_ini(text, "bad.ini"), "bad").resolved("printer", "A")
    assert said in str(caught.value) and "\n" not in str(caught.value)


def test_vendor_chain_resolves_as_its_ini_says():
    needs_bundles()
    from daemon.prusa_profiles import load_bundle
    bundle = load_bundle(BUNDLES, "PrusaResearch")
    mk3s = bundle.resolved("printer", "Original Prusa i3 MK3S & MK3S+")
    # MK3S inherits *common*-based chains; its bed, model and notes come from them
    assert mk3s["bed_shape"] == "0x0,250x0,250x210,0x210"
    assert mk3s["printer_model"] == "MK3S"
    assert "PRINTER_MODEL_MK3" in mk3s["printer_notes"]
    pla = bundle.resolved("filament", "Prusament PLA")
    assert pla["filament_type"] == "PLA" and pla["first_layer_temperature"] == "215"
    # every choosable preset of every bundle resolves (no unknown parent, no cycle)
    from daemon.prusa_profiles import bundle_names
    total = 0
    for name in bundle_names(BUNDLES):
        b = load_bundle(BUNDLES, name)
        for group in ("printer", "filament", "print"):
            for preset in b.raw[group]:
                b.resolved(group, preset)
                total += 1
    assert total >= 505 + 715 + 549


def test_list_shows_printers_and_what_fits(capsys):
    needs_bundles()
    assert main(["profile", "list", "--bundle", "Creality"]) == 0
    printers = capsys.readouterr().out.splitlines()
    assert "Creality Ender-3 (0.4 mm nozzle)" in printers
    assert not any(p.startswith("*") for p in printers)
    assert main(["profile", "list", "--bundle", "PrusaResearch", "--printer",
                 "Original Prusa i3 MK3S & MK3S+"]) == 0
    out = capsys.readouterr().out
    assert "  0.20mm QUALITY @MK3" in out and "  Prusament PLA" in out
    assert "Prusa PETG @0.6 nozzle" not in out          # its condition wants a 0.6 nozzle
    assert "nozzle_diameter[0]==0.4" in out             # the condition is shown


def test_import_writes_a_profile_slicerd_loads(tmp_path, capsys):
    needs_bundles()
    out = tmp_path / "mk3s.yaml"
    assert main(["profile", "import", *MK3S, "-o", str(out)]) == 0
    text = out.read_text()
    config = load_config(str(out))
    assert (config.printer.bed_x_mm, config.printer.bed_y_mm, config.printer.max_z_mm) == (
        250, 210, 210)
    assert (config.gcode.first_layer_nozzle_temp_c, config.gcode.bed_temp_c) == (215, 60)
    assert config.printer.min_layer_height_mm == config.printer.max_layer_height_mm == 0.2
    assert (config.toolpaths.retract_length_mm, config.toolpaths.z_hop_mm) == (0.8, 0.4)
    assert config.toolpaths.outer_wall_speed_mm_s == 25 and config.toolpaths.infill_percent == 15
    assert config.gcode.template_language == "prusaslicer"
    assert "M862.3 P \"[printer_model]\"" in config.gcode.start_gcode
    assert "printer_model = MK3S" in config.gcode.template_values
    # every value names its INI key; the keys nothing takes are listed
    data = yaml.safe_load(text)
    for section, keys in data.items():
        for key in keys:
            line = next(l for l in text.splitlines() if l.startswith(f"  {key}:"))
            assert "   # " in line, line
    assert "  bed_x_mm: 250.0   # bed_shape = 0x0,250x0,250x210,0x210" in text
    assert "# PrusaSlicer keys not mapped (" in text and "#   wipe_tower_x = 170" in text
    assert "prusa dialect" in text                         # gcode_flavor, Prusa's firmware
    # issue 27's keys: cooling, seam, patterns
    assert config.toolpaths.infill_pattern == "gyroid"
    assert config.toolpaths.seam_position == "aligned"
    assert (config.gcode.min_layer_time_s, config.gcode.min_print_speed_mm_s) == (15, 15)
    assert (config.gcode.fan_below_layer_time_s, config.gcode.min_fan_percent) == (100, 100)
    # external_fill_pattern (obsolete) sets bottom_fill_pattern only, as in PrusaSlicer
    assert "bottom_fill_pattern differ" in capsys.readouterr().err       # a warning


def test_imported_templates_expand_in_the_gcode(tmp_path):
    needs_bundles()
    from gcode.pipeline import run_pipeline
    import trimesh
    profile = tmp_path / "mk3s.yaml"
    assert main(["profile", "import", *MK3S, "-o", str(profile)]) == 0
    stl = tmp_path / "box.stl"
    trimesh.creation.box(extents=(10.0, 10.0, 1.0)).export(stl)
    out = tmp_path / "box.gcode"
    run_pipeline(stl, load_config(str(profile)), out, optimize_direction=False,
                 layer_height_mm=0.2)
    text = out.read_text()
    assert 'M862.3 P "MK3S" ; printer model check' in text
    assert "M104 S215 ; set extruder temp" in text and "M221 S95" in text
    assert "M907 E430 ; set extruder motor current" in text        # the print's regex
    assert text.count(";BEFORE_LAYER_CHANGE") == 5 and ";1\n" in text   # [layer_z] per layer
    assert "G1 Z2 F720 ; Move print head up" in text               # max_layer_z + 1
    assert "[" not in "".join(l for l in text.splitlines() if not l.startswith(";"))


@pytest.mark.parametrize("args, said", [
    (["--printer", "Original Prusa i3 MK3Z"], "closest: 'Original Prusa i3 MK3'"),
    (["--printer", "Original Prusa i3 MK3S & MK3S+", "--filament", "Prusa PETG @0.6 nozzle"],
     "does not fit printer"),
    (["--printer", "Original Prusa i3 MK3S & MK3S+", "--print", "0.30mm QUALITY @0.6 nozzle MK3"],
     "the printer's nozzle is 0.4 mm"),
])
def test_unknown_or_unfitting_preset_is_one_line_exit_2(args, said, capsys):
    needs_bundles()
    assert main(["profile", "import", "--bundle", "PrusaResearch", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert said in err and err.startswith("slicerd: ") and "\n" not in err


def test_bad_files_are_one_line_exit_2(tmp_path, capsys):
    stl = REPO / "tests" / "models" / "xyz-cube.stl"
    assert main(["profile", "import", str(stl)]) == 2
    assert "not a PrusaSlicer INI" in capsys.readouterr().err
    assert main(["profile", "import", str(tmp_path / "missing.ini")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["profile", "list", "--bundles", str(tmp_path), "--bundle", "Nope"]) == 2
    assert "no bundle 'Nope'" in capsys.readouterr().err
    bad = tmp_path / "bad.ini"
    bad.write_text("start_gcode = M104 S{if 1}200{endif}\nbed_shape = 0x0,200x0,200x200,0x200\n"
                   "printer_settings_id = p\n")
    assert main(["profile", "import", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "gcode.start_gcode" in err and "not a boolean" in err and err.count("\n") == 1


def test_an_expanded_template_too_hot_is_refused(tmp_path):
    from daemon.config import ConfigError
    profile = tmp_path / "hot.yaml"
    profile.write_text('gcode:\n  template_language: prusaslicer\n'
                       '  start_gcode: "M104 S[temperature]"\n'
                       '  end_gcode: "M104 S0"\n  template_values: ["temperature = 300"]\n')
    with pytest.raises(ConfigError, match=r"gcode.start_gcode \(expanded\): line 1: .*300"):
        load_config(str(profile))


def test_an_exported_config_imports(tmp_path):
    ini = tmp_path / "config.ini"
    ini.write_text("# generated by PrusaSlicer 2.5.0\nbed_shape = 0x0,180x0,180x180,0x180\n"
                   "max_print_height = 180\nnozzle_diameter = 0.4\nlayer_height = 0.15\n"
                   "temperature = 205\nfirst_layer_temperature = 210\n"
                   "start_gcode = G28\\nM109 S[first_layer_temperature]\n"
                   "printer_settings_id = My printer\n")
    out = tmp_path / "mine.yaml"
    assert main(["profile", "import", str(ini), "-o", str(out)]) == 0
    config = load_config(str(out))
    assert (config.printer.name, config.printer.bed_x_mm) == ("My printer", 180)
    assert config.gcode.start_gcode == "G28\nM109 S[first_layer_temperature]"
    assert config.printer.max_layer_height_mm == 0.15


@pytest.mark.skipif(shutil.which("prusa-slicer") is None and not os.environ.get("CI"),
                    reason="prusa-slicer is not installed")
def test_flatten_is_an_ini_prusaslicer_slices(tmp_path):
    needs_bundles()
    flat = tmp_path / "flat.ini"
    assert main(["profile", "flatten", *MK3S, "-o", str(flat)]) == 0
    text = flat.read_text()
    assert "inherits" not in text and "compatible_printers_condition" not in text
    stl = tmp_path / "box.stl"
    import trimesh
    trimesh.creation.box(extents=(10.0, 10.0, 1.0)).apply_translation((0, 0, 0.5)).export(stl)
    gcode = tmp_path / "box.gcode"
    run = subprocess.run(["prusa-slicer", "--load", str(flat), "--export-gcode", str(stl),
                          "-o", str(gcode)], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "HOME": str(tmp_path)})
    assert run.returncode == 0, run.stderr[-2000:]
    out = gcode.read_text()
    assert 'M862.3 P "MK3S" ; printer model check' in out
    assert "; printer_settings_id = Original Prusa i3 MK3S & MK3S+" in out


def test_a_bed_off_the_origin_shifts_the_gcode(tmp_path):
    """An Ender-3's bed_shape 3x3,228x3,...: the part is centred on the printable area in
    machine coordinates (115.5, 115.5), where PrusaSlicer centres it."""
    import re
    import trimesh
    from gcode.pipeline import run_pipeline
    ini = tmp_path / "ender.ini"
    ini.write_text("bed_shape = 3x3,228x3,228x228,3x228\nmax_print_height = 250\n"
                   "layer_height = 0.2\nprinter_settings_id = Ender\n"
                   "start_gcode = G28\\nG1 X{print_bed_max[0] - 5} Y{first_layer_print_min[1]}\n")
    profile = tmp_path / "ender.yaml"
    assert main(["profile", "import", str(ini), "-o", str(profile)]) == 0
    config = load_config(str(profile))
    assert (config.printer.bed_origin_x_mm, config.printer.bed_x_mm) == (3.0, 225.0)
    stl = tmp_path / "box.stl"
    trimesh.creation.box(extents=(20.0, 10.0, 0.6)).export(stl)
    out = tmp_path / "box.gcode"
    run_pipeline(stl, config, out, optimize_direction=False, layer_height_mm=0.2)
    text = out.read_text()
    assert "G1 X223 Y" in text                        # print_bed_max in machine coordinates
    body = text.split(";LAYER:1", 1)[1]
    xs = [float(x) for x in re.findall(r"^G1 X([\d.]+) Y[\d.]+ E", body, re.M)]
    ys = [float(y) for y in re.findall(r"^G1 X[\d.]+ Y([\d.]+) E", body, re.M)]
    assert (min(xs) + max(xs)) / 2 == pytest.approx(115.5, abs=0.05)
    assert (min(ys) + max(ys)) / 2 == pytest.approx(115.5, abs=0.05)


def test_accelerations_fan_ramp_flow_and_solid_speed_map(tmp_path):
    """default/first_layer/perimeter/bridge/infill_acceleration, full_fan_speed_layer,
    extrusion_multiplier and solid_infill_speed set slicerd's keys; the M204 letter follows
    gcode_flavor (PrusaSlicer's GCodeWriter: P for marlin2, S for marlin); a start G-code
    without M190 gets PrusaSlicer's M190 alone."""
    import re
    import trimesh
    from gcode.pipeline import run_pipeline
    base = ("bed_shape = 0x0,200x0,200x200,0x200\nmax_print_height = 100\nnozzle_diameter = 0.4\n"
            "layer_height = 0.2\nprinter_settings_id = Mine\nstart_gcode = G28\n"
            "machine_max_acceleration_extruding = 1500\ndefault_acceleration = 3000\n"
            "first_layer_acceleration = 1000\nperimeter_acceleration = 800\n"
            "bridge_acceleration = 0\ninfill_acceleration = 4000\nfull_fan_speed_layer = 4\n"
            "extrusion_multiplier = 0.95\ninfill_speed = 80\nsolid_infill_speed = 50%\n"
            "first_layer_bed_temperature = 65\n")
    for flavor, word in (("marlin", "S"), ("marlin2", "P")):
        ini = tmp_path / f"{flavor}.ini"
        ini.write_text(base + f"gcode_flavor = {flavor}\n")
        out = tmp_path / f"{flavor}.yaml"
        assert main(["profile", "import", str(ini), "-o", str(out)]) == 0
        g = load_config(str(out)).gcode
        assert (g.default_acceleration_mm_s2, g.first_layer_acceleration_mm_s2,
                g.perimeter_acceleration_mm_s2, g.bridge_acceleration_mm_s2,
                g.infill_acceleration_mm_s2, g.max_acceleration_mm_s2) == (
            3000, 1000, 800, 0, 4000, 1500)
        assert g.acceleration_word == word and g.full_fan_layer == 4
        text = out.read_text()
        assert "perimeter_acceleration_mm_s2: 800.0   # perimeter_acceleration = 800" in text
        for key in ("perimeter_acceleration", "full_fan_speed_layer", "extrusion_multiplier",
                    "solid_infill_speed"):
            assert f"#   {key} =" not in text          # not in the unmapped list
    config = load_config(str(out))
    assert config.printer.extrusion_multiplier == 0.95
    assert config.toolpaths.skin_speed_mm_s == 40.0    # 50 % of infill_speed
    stl = tmp_path / "box.stl"
    trimesh.creation.box(extents=(10.0, 10.0, 1.0)).export(stl)
    gcode = tmp_path / "box.gcode"
    run_pipeline(stl, config, gcode, optimize_direction=False, layer_height_mm=0.2,
                 measure=False)
    text = gcode.read_text()
    head = text[:text.index("G28")]
    assert "M190 S65" in head and "M140" not in head
    body = text[text.index(";LAYER_CHANGE"):]
    # the first layer at 1000, walls at 800, infill and the default capped at the limit
    assert {"M204 P1000", "M204 P800", "M204 P1500"} == set(re.findall(r"M204 P\d+", body))
