"""Slicer against trimesh's own sectioning on every shared model, the SVG
export and the ``slicerd slice`` command."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely
import trimesh
from lxml import etree

from daemon.cli import main
from gcode.mesh import load_mesh, mesh_from_trimesh
from gcode.settings import PrinterSettings
from gcode.slicer import place_mesh, placed_as_is, slice_mesh, uniform_plan
from gcode.svg_export import svg_document

MODELS = Path(__file__).resolve().parents[1] / "models"
MODEL_FILES = sorted(MODELS.glob("*.stl"))
SAMPLE = Path(__file__).resolve().parents[2] / "gcode" / "samples" / "tilted-cube.stl"


@pytest.mark.parametrize("path", MODEL_FILES, ids=[p.name for p in MODEL_FILES])
def test_layer_areas_match_trimesh_sections(path):
    pytest.importorskip("rtree")   # trimesh's polygons_full needs it
    mesh = load_mesh(path)
    placed = placed_as_is(mesh)
    h = 0.5 if placed.height_mm < 100 else 1.0
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, h, h))
    cuts = np.array([layer.z_cut_mm for layer in sliced.layers])
    tm = trimesh.Trimesh(placed.vertices, mesh.faces, process=False)
    sections = tm.section_multiplane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], cuts)
    compared = 0
    for layer, section in zip(sliced.layers, sections):
        assert shapely.is_valid(layer.region)
        closed_here = layer.open_chains_closed == 0 and layer.open_chains_dropped == 0
        if section is None:
            if closed_here:
                assert layer.region.area == 0.0
            continue
        if not closed_here or len(section.dangling):
            continue
        theirs = sum(p.area for p in section.polygons_full)
        assert layer.region.area == pytest.approx(theirs, rel=1e-3, abs=1e-9), layer.z_cut_mm
        compared += 1
    # open meshes leave some layers out; closed ones are compared everywhere
    assert compared >= (len(cuts) if mesh.is_closed else len(cuts) // 2)


@pytest.mark.parametrize("name, direction", [("rocker-arm.stl", (0.62, -0.78, 0.13)),
                                             ("bunny.stl", (-0.25, -0.23, 0.94))])
def test_tilted_placement_matches_trimesh_sections(name, direction):
    pytest.importorskip("rtree")
    mesh = load_mesh(MODELS / name)
    placed = place_mesh(mesh, direction, PrinterSettings())
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 0.6, 0.6))
    tm = trimesh.Trimesh(placed.vertices, mesh.faces, process=False)
    sections = tm.section_multiplane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0],
                                     [layer.z_cut_mm for layer in sliced.layers])
    compared = 0
    for layer, section in zip(sliced.layers, sections):
        if section is None or len(section.dangling) or layer.open_chains_closed \
                or layer.open_chains_dropped:
            continue
        theirs = sum(p.area for p in section.polygons_full)
        assert layer.region.area == pytest.approx(theirs, rel=1e-3), layer.z_cut_mm
        compared += 1
    assert compared > len(sliced.layers) * 0.7


def test_bunny_slices_to_one_body_in_every_layer():
    mesh = load_mesh(MODELS / "bunny.stl")
    placed = place_mesh(mesh, (0.0, 0.0, 1.0), PrinterSettings())
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 0.2, 0.2))
    assert 460 <= len(sliced.layers) <= 465
    areas = np.array([layer.region.area for layer in sliced.layers])
    cuts = np.array([layer.z_cut_mm for layer in sliced.layers])
    # the holes in the scanned shell's side are bridged: above the open base
    # (its lowest millimetre) no layer loses the body, and the ears stay
    assert (areas[(cuts > 1.0) & (cuts < placed.height_mm - 1.0)] > 5.0).all()
    assert (areas[cuts < 30] > 1000.0).sum() > 140
    # the internal flaps of the scan are open chains that cannot close
    assert any("could not be closed" in w for w in sliced.warnings)
    assert all(shapely.is_valid(layer.region) for layer in sliced.layers)


def test_svg_has_one_group_per_layer_with_contours_and_holes():
    tm = trimesh.creation.torus(major_radius=20.0, minor_radius=5.0, major_sections=64,
                                minor_sections=32)
    mesh = mesh_from_trimesh("torus.stl", tm)
    placed = place_mesh(mesh, (0, 0, 1), PrinterSettings())
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 0.5, 0.3))
    root = etree.fromstring(svg_document(sliced, (220.0, 220.0)).encode())
    ns = {"s": "http://www.w3.org/2000/svg"}
    groups = root.findall(".//s:g[@class='layer']", ns)
    assert len(groups) == len(sliced.layers)
    for group, layer in zip(groups, sliced.layers):
        assert float(group.get("data-z")) == pytest.approx(layer.z_cut_mm, abs=1e-4)
        assert float(group.get("data-height")) == pytest.approx(layer.height_mm, abs=1e-4)
        area = 0.0
        for poly in group.findall("s:polygon", ns):
            xy = np.array([p.split(",") for p in poly.get("points").split()], dtype=float)
            signed = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
            assert (signed > 0) == (poly.get("data-type") == "contour")
            assert poly.get("data-type") in ("contour", "hole")
            area += signed
        assert area == pytest.approx(layer.region.area, rel=1e-4, abs=1e-3)
    middle = groups[len(groups) // 2]
    kinds = [p.get("data-type") for p in middle.findall("s:polygon", ns)]
    assert kinds == ["contour", "hole"]


def test_slice_command_writes_svg(tmp_path, capsys):
    out = tmp_path / "cube.svg"
    status = main(["slice", str(SAMPLE), "--direction", "0,0,1", "--layer-height", "0.2",
                   "--export-svg", str(out)])
    assert status == 0
    text = capsys.readouterr().out
    assert "volume error" in text and "measured" in text and "modelled" in text
    root = etree.parse(str(out)).getroot()
    assert int(root.get("data-layers")) == len(root.findall(".//{*}g[@class='layer']")) > 10


def test_slice_command_json_adaptive(tmp_path, capsys):
    import json

    status = main(["slice", str(SAMPLE), "--no-optimize", "--adaptive", "--json"])
    assert status == 0
    record = json.loads(capsys.readouterr().out)
    assert record["plan"] == "adaptive"
    assert record["volume_error_measured_mm3"] >= 0
    assert record["direction"] == [0.0, 0.0, 1.0]


@pytest.mark.parametrize("argv, message", [
    (["--direction", "1,x,0"], "--direction '1,x,0': expected three numbers"),
    (["--direction", "0,0,0"], "the zero vector"),
    (["--layer-height", "7"], "--layer-height 7: outside"),
])
def test_slice_command_bad_options_are_one_line(argv, message, capsys):
    assert main(["slice", str(SAMPLE), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("slicerd: ") and message in err and "\n" not in err


def test_slice_command_refuses_a_part_that_does_not_fit(capsys):
    assert main(["slice", str(MODELS / "tray-oversize.stl"), "--no-optimize"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("slicerd: tray-oversize.stl: does not fit") and "\n" not in err
    assert "355.6" in err and "220 x 220 x 250 mm" in err


def test_slice_command_unwritable_svg(tmp_path, capsys):
    bad = tmp_path / "missing-dir" / "out.svg"
    assert main(["slice", str(SAMPLE), "--no-optimize", "--export-svg", str(bad)]) == 2
    assert "cannot write SVG" in capsys.readouterr().err
