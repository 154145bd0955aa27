"""G-code read back by an independent parser: volume, bed, layer heights, start order.

The parser below knows Marlin's G0/G1/G28/G90/G91/G92/M82/M83/M104/M109/M140/M190
and the comments slicers write; it shares no code with ``gcode.writer``.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import trimesh

from daemon.config import ConfigError, load_config
from gcode.estimate import estimate_times, estimate_times_reference
from gcode.pipeline import run_pipeline
from gcode.settings import GcodeSettings, PrinterSettings
from gcode.types import MOVE_KINDS, MoveProgram

MODELS = Path(__file__).resolve().parents[1] / "models"
CLOSED_MODELS = ["xyz-cube", "bottle", "featuretype", "fandisk", "rocker-arm"]

_WORD = re.compile(r"([A-Z])\s*(-?\d*\.?\d+(?:[eE][-+]?\d+)?)")


@dataclass
class Parsed:
    segments: list = field(default_factory=list)   # (x0, y0, x1, y1, z, de, type)
    e_only: list = field(default_factory=list)     # de of moves that only feed E
    layer_z: list = field(default_factory=list)    # ;Z: values in order
    layer_height: list = field(default_factory=list)
    early_moves: list = field(default_factory=list)  # moves before homing and heating
    extrusion_before_heat: int = 0
    m73: list = field(default_factory=list)
    types: set = field(default_factory=set)
    header: list = field(default_factory=list)
    z_mismatch: list = field(default_factory=list)  # extrusions not at the last ;Z:
    fan_on_layer: int | None = None

    def volume_mm3(self, filament_d_mm: float, exclude=("SKIRT",)) -> float:
        fil = math.pi * filament_d_mm ** 2 / 4
        return fil * sum(s[5] for s in self.segments if s[6] not in exclude)


def parse_gcode(text: str) -> Parsed:
    out = Parsed()
    absolute_xyz, absolute_e = True, True
    x = y = z = e = 0.0
    homed = bed = nozzle = False
    kind = None
    for number, raw in enumerate(text.splitlines()):
        line, _, comment = raw.partition(";")
        comment = comment.strip()
        if not line.strip():
            if comment.startswith("TYPE:"):
                kind = comment[5:]
                out.types.add(kind)
            elif comment.startswith("Z:"):
                out.layer_z.append(float(comment[2:]))
            elif comment.startswith("HEIGHT:"):
                out.layer_height.append(float(comment[7:]))
            elif not out.layer_z and comment:
                out.header.append(comment)
            continue
        words = line.upper().split()
        cmd = words[0]
        if len(words) > 1 and all(len(w) > 1 and w[0].isalpha() for w in words[1:]):
            args = {w[0]: float(w[1:]) for w in words[1:]}
        else:  # words written without spaces, e.g. "G1X10Y5"
            args = {m.group(1): float(m.group(2)) for m in _WORD.finditer(" ".join(words[1:]))}
        if cmd in ("G0", "G1"):
            nx = (args["X"] if absolute_xyz else x + args["X"]) if "X" in args else x
            ny = (args["Y"] if absolute_xyz else y + args["Y"]) if "Y" in args else y
            nz = (args["Z"] if absolute_xyz else z + args["Z"]) if "Z" in args else z
            de = 0.0
            if "E" in args:
                de = args["E"] - e if absolute_e else args["E"]
                e = args["E"] if absolute_e else e + args["E"]
            moved = (nx, ny, nz) != (x, y, z)
            if moved and not (homed and bed and nozzle):
                out.early_moves.append(number)
            if de > 0 and not (bed and nozzle):
                out.extrusion_before_heat += 1
            if (nx, ny) != (x, y) and de > 0:
                out.segments.append((x, y, nx, ny, nz, de, kind))
                if not out.layer_z or abs(nz - out.layer_z[-1]) > 1e-6:
                    out.z_mismatch.append(number)
            elif not moved and de != 0:
                out.e_only.append(de)
            x, y, z = nx, ny, nz
        elif cmd == "G28":
            homed = True
            x = y = z = 0.0
        elif cmd == "G90":
            absolute_xyz = True
        elif cmd == "G91":
            absolute_xyz = False
        elif cmd == "M82":
            absolute_e = True
        elif cmd == "M83":
            absolute_e = False
        elif cmd == "G92":
            e = args.get("E", e)
        elif cmd == "M190":
            bed = args.get("S", 0) > 0 or bed
        elif cmd == "M109":
            nozzle = args.get("S", 0) > 0 or nozzle
        elif cmd == "M73":
            out.m73.append((args.get("P"), args.get("R")))
        elif cmd == "M106" and out.fan_on_layer is None and args.get("S", 0) > 0:
            out.fan_on_layer = len(out.layer_z) - 1
    return out


def check_print(parsed: Parsed, result, printer: PrinterSettings) -> None:
    """The issue's 'must show' list, for one parsed G-code file."""
    seg = np.array([s[:6] for s in parsed.segments])
    assert len(seg), "no extrusion"
    # every extrusion inside the bed
    assert seg[:, [0, 2]].min() >= 0 and seg[:, [0, 2]].max() <= printer.bed_x_mm
    assert seg[:, [1, 3]].min() >= 0 and seg[:, [1, 3]].max() <= printer.bed_y_mm
    # every layer's Z matches the plan, the first at the first-layer height
    assert not parsed.z_mismatch
    assert len(parsed.layer_z) == result.layers
    tops = np.cumsum(parsed.layer_height)
    assert np.allclose(parsed.layer_z, tops, atol=1e-3 * len(tops))
    assert parsed.layer_z[0] == pytest.approx(printer.first_layer_height_mm)
    assert set(np.round(seg[:, 4], 3)) <= set(np.round(parsed.layer_z, 3))
    # nothing moves before homing and heating
    assert parsed.early_moves == [] and parsed.extrusion_before_heat == 0
    # retractions cancel out, but for the last one: the print ends retracted
    assert parsed.e_only[-1] < 0
    assert abs(sum(parsed.e_only[:-1])) < 1e-4 * len(parsed.e_only)
    # progress goes from 0 to 100
    p = [v[0] for v in parsed.m73]
    assert p[0] == 0 and p[-1] == 100 and all(a <= b for a, b in zip(p, p[1:]))


def _box_stl(tmp_path: Path, extents=(20.0, 15.0, 6.0)) -> Path:
    tm = trimesh.creation.box(extents=extents)
    path = tmp_path / "box.stl"
    tm.export(path)
    return path


@pytest.mark.parametrize("relative_e", [False, True])
def test_box_print_reads_back(tmp_path, relative_e):
    stl = _box_stl(tmp_path)
    config = load_config(None, [f"gcode.relative_e={str(relative_e).lower()}",
                                "gcode.nozzle_temp_c=205", "gcode.bed_temp_c=55"])
    out = tmp_path / "box.gcode"
    result = run_pipeline(stl, config, out, optimize_direction=False, layer_height_mm=0.2,
                          infill_percent=100)
    text = out.read_text()
    parsed = parse_gcode(text)
    check_print(parsed, result, config.printer)
    volume = parsed.volume_mm3(config.printer.filament_diameter_mm)
    assert volume == pytest.approx(20 * 15 * 6, rel=0.01)
    assert result.extruded_model_volume_mm3 == pytest.approx(volume, rel=1e-4)
    assert {"WALL-OUTER", "WALL-INNER", "SKIN", "SKIRT"} <= parsed.types
    assert parsed.fan_on_layer == 1
    assert "M104 S205" in text and "M140 S55" in text      # other-layer temperatures
    assert ("M83" in text) == relative_e
    header = "\n".join(parsed.header)
    for needle in ("slicerd", "build direction", "theta1", "layer height: 0.200 mm",
                   "objective Y", "modelled", "measured", "estimated printing time",
                   "filament", " g "):
        assert needle in header, needle
    assert result.layers == 30 and text.count(";LAYER_CHANGE") == 30


def test_z_hop_and_brim(tmp_path):
    stl = _box_stl(tmp_path, (30, 8, 1.0))
    config = load_config(None, ["toolpaths.z_hop_mm=0.4", "toolpaths.adhesion=brim",
                                "toolpaths.combing=false",   # a box: every travel is inside
                                "toolpaths.infill_percent=15"])
    out = tmp_path / "hop.gcode"
    result = run_pipeline(stl, config, out, optimize_direction=False, layer_height_mm=0.2)
    text = out.read_text()
    parsed = parse_gcode(text)
    check_print(parsed, result, config.printer)       # extrusions all at their layer's Z
    zs = [float(m.group(1)) for m in re.finditer(r"^G1 Z([0-9.]+)", text, re.MULTILINE)]
    layer_z = set(np.round(parsed.layer_z, 3))
    hops = [z for z in zs if round(z - 0.4, 3) in layer_z and round(z, 3) not in layer_z]
    assert hops, "no z-hop on retracted travels"
    assert "SKIRT" in parsed.types          # the brim is written as Cura's SKIRT type


def test_start_template_without_heating_gets_it_in_front(tmp_path):
    stl = _box_stl(tmp_path, (10, 10, 1))
    config = load_config(None, ['gcode.start_gcode="G1 Z5 F600 ; only a lift"'])
    out = tmp_path / "b.gcode"
    result = run_pipeline(stl, config, out, optimize_direction=False, layer_height_mm=0.2)
    text = out.read_text()
    parsed = parse_gcode(text)
    check_print(parsed, result, config.printer)
    order = [text.index(c) for c in ("M190 S60", "M109 S215", "G28", "G1 Z5 F600")]
    assert order == sorted(order)


def test_template_variables_are_checked_at_load():
    with pytest.raises(ConfigError, match=r"unknown variable \{bed_temp\}"):
        load_config(None, ['gcode.start_gcode="M190 S{bed_temp}"'])
    config = load_config(None, ['gcode.end_gcode="M104 S0 ; {layer_count} layers of '
                                '{layer_height_mm} on {bed_x_mm}"'])
    assert "{layer_count}" in config.gcode.end_gcode


@pytest.mark.parametrize("name", CLOSED_MODELS)
def test_volumetric_fidelity_at_full_infill(tmp_path, name):
    """At 100 % infill the filament fed (model paths) is the mesh volume within 1 %."""
    config = load_config(None, [])
    out = tmp_path / f"{name}.gcode"
    result = run_pipeline(MODELS / f"{name}.stl", config, out, optimize_direction=False,
                          layer_height_mm=0.2, infill_percent=100, measure=False)
    assert result.closed
    parsed = parse_gcode(out.read_text())
    check_print(parsed, result, config.printer)
    volume = parsed.volume_mm3(config.printer.filament_diameter_mm,
                               exclude=("SKIRT", "SUPPORT", "SUPPORT-INTERFACE"))
    assert volume / result.mesh_volume_mm3 - 1 == pytest.approx(0.0, abs=0.01)


def _program(moves, start=(0.0, 0.0, 0.2)):
    """A MoveProgram from (x, y, z, e, feed, kind) rows."""
    a = np.array([m[:5] for m in moves], dtype=float)
    return MoveProgram(xyz=a[:, :3], e_mm=a[:, 3], feed_mm_s=a[:, 4],
                       kind=np.array([MOVE_KINDS.index(m[5]) for m in moves], dtype=np.int8),
                       layer=np.zeros(len(moves), dtype=np.int32), start_xyz=start,
                       layer_z_mm=(0.2,), layer_height_mm=(0.2,))


def test_estimate_closed_forms():
    limits = GcodeSettings(max_acceleration_mm_s2=1000, travel_acceleration_mm_s2=1000)
    # one long move from rest to rest: accelerate, cruise, decelerate
    t = estimate_times(_program([(100, 0, 0.2, 1.0, 50, "infill")]), limits).sum()
    assert t == pytest.approx(100 / 50 + 50 / 1000, rel=1e-12)
    # too short to reach the feed rate: a triangle, t = 2 sqrt(L / a)
    t = estimate_times(_program([(1, 0, 0.2, 0.01, 500, "infill")]), limits).sum()
    assert t == pytest.approx(2 * math.sqrt(1 / 1000), rel=1e-12)
    # two collinear moves: no slow-down at the junction, same as one move
    t = estimate_times(_program([(50, 0, 0.2, 0.5, 50, "infill"),
                                 (100, 0, 0.2, 0.5, 50, "infill")]), limits).sum()
    assert t == pytest.approx(100 / 50 + 50 / 1000, rel=1e-12)
    # a reversal is a full stop: two separate trapezoids
    t = estimate_times(_program([(50, 0, 0.2, 0.5, 50, "infill"),
                                 (0, 0, 0.2, 0.5, 50, "infill")]), limits).sum()
    assert t == pytest.approx(2 * (50 / 50 + 50 / 1000), rel=1e-12)
    # a retraction stops the head; it runs at the E feed limit at most
    a_r = limits.retract_acceleration_mm_s2
    t = estimate_times(_program([(0, 0, 0.2, -5.0, 35, "retract")]), limits).sum()
    assert t == pytest.approx(5.0 / 35 + 35 / a_r, rel=1e-12)
    t = estimate_times(_program([(0, 0, 0.2, -0.8, 35, "retract")]), limits).sum()
    assert t == pytest.approx(2 * math.sqrt(0.8 / a_r), rel=1e-12)   # never reaches 35 mm/s
    # the axis limit caps a fast Z move
    t = estimate_times(_program([(0, 0, 10.2, 0.0, 100, "z")]), limits).sum()
    assert t == pytest.approx(10 / 12 + 12 / 1000, rel=1e-12)
    # and it is not distance / feed rate
    assert t > 10 / 100


def test_estimate_vectorised_equals_step_by_step(tmp_path):
    rng = np.random.default_rng(7)
    moves, x, y = [], 100.0, 100.0
    for i in range(3000):
        kind = ["infill", "travel", "wall-outer", "retract", "unretract"][rng.integers(0, 5)]
        if kind in ("retract", "unretract"):
            moves.append((x, y, 0.2, -0.8 if kind == "retract" else 0.8, 35, kind))
            continue
        x += rng.normal(0, 3)
        y += rng.normal(0, 3)
        moves.append((x, y, 0.2, 0.05 if kind != "travel" else 0.0,
                      float(rng.choice([25, 60, 150])), kind))
    program = _program(moves)
    limits = GcodeSettings()
    fast = estimate_times(program, limits)
    slow = estimate_times_reference(program, limits)
    assert np.allclose(fast, slow, rtol=1e-9, atol=1e-12)
    assert (fast > 0).all()


def test_cli_slice_json_and_user_errors(tmp_path):
    stl = _box_stl(tmp_path, (12, 12, 2))
    out = tmp_path / "cli.gcode"
    run = subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(stl), "-o", str(out),
                          "--no-optimize", "--layer-height", "0.2", "--infill", "100", "--json"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    rec = json.loads(run.stdout)
    for stage in ("load", "optimize", "slice", "toolpaths", "write", "total"):
        assert rec["seconds"][stage] >= 0
    assert rec["layers"] == 10 and rec["filament_mm"] > 0 and rec["estimated_time_s"] > 0
    assert out.exists() and rec["gcode"]["lines"] == out.read_text().count("\n")
    bad = subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(stl), "-o",
                          str(out), "--infill", "150"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "--infill 150" in bad.stderr
    assert "Traceback" not in bad.stderr


def _sliced_layers(regions, x_max_mm: float, height_mm: float = 0.2):
    """A sliced model of the given layer regions (layers of ``height_mm`` from z 0) over a
    stand-in tetrahedron of the regions' height, from x 100 to ``x_max_mm``."""
    from gcode.types import LayerPlan, Mesh, PlacedMesh, SlicedModel, SliceLayer

    layers = tuple(SliceLayer(i, height_mm * i, height_mm * (i + 1), height_mm * (i + 0.5), r)
                   for i, r in enumerate(regions))
    v = np.array([[100, 100, 0], [x_max_mm, 100, 0], [100, 110, 0],
                  [100, 100, height_mm * len(regions)]])
    mesh = Mesh("m", v, np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
                np.zeros((4, 3)), np.ones(4), True, 1.0)
    return SlicedModel(PlacedMesh(mesh, v, np.eye(3), np.zeros(3)),
                       LayerPlan(tuple((l.z_bottom_mm, l.z_top_mm) for l in layers)), layers)


def test_empty_middle_layer_keeps_every_other_layer_at_its_z():
    from shapely.geometry import MultiPolygon, box

    from gcode.settings import ToolpathSettings
    from gcode.toolpaths import generate_toolpaths
    from gcode.writer import HeaderInfo, build_program, render_gcode

    regions = [MultiPolygon([box(100, 100, 110, 110)])] * 3 + [MultiPolygon()] + \
        [MultiPolygon([box(100, 100, 110, 110)])] * 2
    sliced = _sliced_layers(regions, x_max_mm=110)
    settings, printer, gsettings = ToolpathSettings(), PrinterSettings(), GcodeSettings()
    program = build_program(generate_toolpaths(sliced, settings, printer), settings, printer)
    header = HeaderInfo("m", 4, (0, 0, 1), 0, 0, 0.2, 0.2, 6, "uniform", 0, 0, None, 1.0, "fixed")
    text, _ = render_gcode(program, estimate_times(program, gsettings), header, printer,
                           gsettings, settings)
    parsed = parse_gcode(text)
    assert parsed.z_mismatch == []
    assert parsed.layer_z == pytest.approx([0.2, 0.4, 0.6, 1.0, 1.2])
    assert ";LAYER:4" in text and ";LAYER:3" not in text


@pytest.mark.parametrize("relative_e", [True, False])
def test_every_move_reads_back_as_the_program_has_it(relative_e):
    # the writer's block templates against the program's arrays, read by a plain
    # parser (the analyser's number pattern): every G1 in order, X Y Z to 0.0005 mm,
    # E to 0.000005 mm, and E never with a zero before its point
    import dataclasses

    from shapely.geometry import MultiPolygon, box

    from gcode.settings import ToolpathSettings
    from gcode.toolpaths import generate_toolpaths
    from gcode.writer import HeaderInfo, build_program, render_gcode

    regions = [MultiPolygon([box(100, 100, 110, 110), box(115, 100, 125, 104)])] * 4
    sliced = _sliced_layers(regions, x_max_mm=125)
    settings, printer = ToolpathSettings(), PrinterSettings()
    gsettings = dataclasses.replace(GcodeSettings(), relative_e=relative_e)
    program = build_program(generate_toolpaths(sliced, settings, printer), settings, printer)
    header = HeaderInfo("m", 4, (0, 0, 1), 0, 0, 0.2, 0.2, 4, "uniform", 0, 0, None, 1.0, "fixed")
    text, stats = render_gcode(program, estimate_times(program, gsettings), header, printer,
                               gsettings, settings)
    assert stats.lines == text.count("\n")
    assert not re.search(r" E-?0\.", text)
    number = re.compile(r"([XYZEF])(-?\d*\.?\d+)")
    body = text[text.index(";LAYER_CHANGE"):text.index(";TYPE:CUSTOM")]   # no templates
    moves = [dict((k, float(n)) for k, n in number.findall(line[3:]))
             for line in body.splitlines() if line.startswith("G1 ")]
    assert len(moves) == len(program)
    kinds = np.asarray(program.kind)
    xyz, e = np.asarray(program.xyz), np.asarray(program.e_mm)
    layer = np.asarray(program.layer)
    absolute_e = 0.0
    for i, move in enumerate(moves):
        if i and layer[i] != layer[i - 1]:
            absolute_e = 0.0                   # G92 E0 at each layer
        absolute_e += e[i]
        if "E" in move:
            assert move["E"] == pytest.approx(e[i] if relative_e else absolute_e, abs=6e-6)
        else:
            assert abs(e[i]) < 1e-12 or MOVE_KINDS[kinds[i]] in ("travel", "z")
        for axis, col in (("X", 0), ("Y", 1), ("Z", 2)):
            if axis in move:
                assert move[axis] == pytest.approx(xyz[i, col], abs=6e-4)
