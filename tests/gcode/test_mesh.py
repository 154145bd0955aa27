"""Mesh intake: every rejection names the file and the reason; warnings for what is kept."""

import struct
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from conftest import model_path
from gcode.errors import InputError
from gcode.mesh import load_mesh, mesh_from_triangles
from gcode.settings import MeshSettings


def binary_stl(triangles, count=None, header=b"slicerd test"):
    triangles = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    count = len(triangles) if count is None else count
    out = bytearray(header.ljust(80, b" ")[:80]) + struct.pack("<I", count)
    for tri in triangles:
        out += struct.pack("<3f", 0, 0, 0) + tri.tobytes() + b"\0\0"
    return bytes(out)


def cube_triangles(size=10.0):
    tm = trimesh.creation.box(extents=(size, size, size))
    return np.asarray(tm.vertices)[tm.faces]


def rejected(tmp_path, name, data, settings=MeshSettings()):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InputError) as err:
        load_mesh(path, settings)
    msg = str(err.value)
    assert msg.startswith(f"{name}: ") and "\n" not in msg
    return msg


def test_binary_and_ascii_stl_load_the_same_cube(tmp_path):
    tri = cube_triangles()
    (tmp_path / "b.stl").write_bytes(binary_stl(tri))
    tm = trimesh.Trimesh(*trimesh.triangles.to_kwargs(tri).values())
    (tmp_path / "a.stl").write_bytes(trimesh.exchange.stl.export_stl_ascii(tm).encode())
    b, a = load_mesh(tmp_path / "b.stl"), load_mesh(tmp_path / "a.stl")
    for m in (a, b):
        assert m.facet_count == 12 and len(m.vertices) == 8
        assert m.is_closed and m.volume_mm3 == pytest.approx(1000.0)
        assert m.area_mm2 == pytest.approx(600.0) and m.warnings == ()


@pytest.mark.parametrize("fmt", ["obj", "ply", "3mf"])
def test_other_formats_through_trimesh(tmp_path, fmt):
    tm = trimesh.creation.cylinder(radius=5, height=10, sections=48)
    path = tmp_path / f"cyl.{fmt}"
    tm.export(path)
    m = load_mesh(path)
    assert m.is_closed and m.volume_mm3 == pytest.approx(tm.volume, rel=1e-6)


def test_inside_out_mesh_is_flipped(tmp_path):
    tri = cube_triangles()[:, ::-1, :]
    (tmp_path / "inv.stl").write_bytes(binary_stl(tri))
    m = load_mesh(tmp_path / "inv.stl")
    assert m.volume_mm3 == pytest.approx(1000.0)
    assert any("inside-out" in w for w in m.warnings)
    assert (m.face_normals[:, 2].max()) == pytest.approx(1.0)


def test_rejections(tmp_path):
    tri = cube_triangles()
    good = binary_stl(tri)
    assert "empty file" in rejected(tmp_path, "empty.stl", b"")
    assert "not an STL file: text that is not ASCII STL" in rejected(tmp_path, "short.stl",
                                                                     b"hello")
    msg = rejected(tmp_path, "trunc.stl", good[:-70])
    assert "truncated binary STL" in msg and "12 facets" in msg
    msg = rejected(tmp_path, "count.stl", good + b"\0" * 50 * 3)
    assert "disagrees with the file size" in msg
    nan = tri.copy()
    nan[3, 1, 2] = np.nan
    assert "NaN or infinite" in rejected(tmp_path, "nan.stl", binary_stl(nan))
    flat = tri.copy()
    flat[..., 2] = 0.0
    assert "zero" in rejected(tmp_path, "flat.stl", binary_stl(flat))
    line = np.zeros((4, 3, 3))
    line[:, :, 0] = [[0, 1, 2]] * 4
    assert "zero surface area" in rejected(tmp_path, "line.stl", binary_stl(line))
    msg = rejected(tmp_path, "big.stl", good, MeshSettings(max_facets=10))
    assert "12 facets, above the cap of 10" in msg
    assert "not an OBJ file: binary data" in rejected(tmp_path, "junk.obj",
                                                      b"this is not an obj file\n\x00\x01")
    assert "unsupported file type" in rejected(tmp_path, "x.step", b"ISO-10303-21;")
    with pytest.raises(InputError, match="missing.stl: no such file"):
        load_mesh(tmp_path / "missing.stl")


def test_degenerate_and_duplicate_facets_are_dropped_with_a_warning():
    tri = cube_triangles()
    sliver = np.array([[[0, 0, 0], [1, 1, 1], [2, 2, 2]]], dtype=float)
    soup = np.concatenate([tri, tri[:2], sliver])
    m = mesh_from_triangles("dup.stl", soup)
    assert m.facet_count == 12 and m.is_closed
    assert "1 degenerate facets dropped" in m.warnings
    assert "2 duplicate facets dropped" in m.warnings


def test_bunny_is_open_with_five_holes():
    m = load_mesh(model_path("bunny.stl"))
    assert m.facet_count == 69451 and not m.is_closed
    assert any(w.startswith("open mesh: 5 holes") for w in m.warnings)


@pytest.mark.parametrize("name", ["bottle.stl", "featuretype.stl", "fandisk.stl",
                                  "rocker-arm.stl", "xyz-cube.stl", "tray-oversize.stl"])
def test_closed_models_are_closed_and_match_trimesh(name):
    path = model_path(name)
    m = load_mesh(path)
    tm = trimesh.load(path)
    assert m.is_closed and tm.is_watertight
    assert m.volume_mm3 == pytest.approx(tm.volume, rel=1e-6)
    assert m.area_mm2 == pytest.approx(tm.area, rel=1e-9)


def test_cli_rejection_is_one_line_exit_2(tmp_path):
    path = tmp_path / "trunc.stl"
    path.write_bytes(binary_stl(cube_triangles())[:-70])
    proc = subprocess.run([sys.executable, "-m", "daemon.cli", "optimize", str(path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("slicerd: trunc.stl: truncated binary STL")


def test_close_holes_caps_a_cylinder_back_to_its_volume():
    from gcode.mesh import close_holes, mesh_from_trimesh

    tm = trimesh.creation.cylinder(radius=10, height=20, sections=64)
    closed = mesh_from_trimesh("cyl.stl", tm)
    top = tm.triangles_center[:, 2] > 9.999          # drop the top cap's facets
    opened = mesh_from_triangles("cyl.stl", np.asarray(tm.triangles)[~top])
    assert not opened.is_closed and any(w.startswith("open mesh: 1 holes") for w in opened.warnings)
    capped = close_holes(opened)
    assert capped.is_closed
    assert capped.volume_mm3 == pytest.approx(closed.volume_mm3, rel=1e-12)
    assert capped.area_mm2 == pytest.approx(closed.area_mm2, rel=1e-12)
    assert "1 holes capped for slicing (64 facets added)" in capped.warnings
    assert close_holes(closed) is closed


def test_capped_bunny_slices_without_lost_contours():
    from gcode.mesh import close_holes
    from gcode.settings import PrinterSettings
    from gcode.slicer import place_mesh, slice_mesh, uniform_plan

    capped = close_holes(load_mesh(model_path("bunny.stl")))
    assert capped.is_closed and capped.facet_count == 69451 + 223
    # lying on its side (the paper profile's GSO direction) the base holes cut every
    # section through them; capped, no contour is dropped and the areas run smoothly
    placed = place_mesh(capped, (-0.0795, 0.9687, -0.2353), PrinterSettings())
    sliced = slice_mesh(placed, uniform_plan(placed.height_mm, 0.5, 0.5))
    assert not any("could not be closed" in w for w in sliced.warnings)
    area = np.array([layer.region.area for layer in sliced.layers])
    assert (area[1:-1] > 0).all()
    assert np.abs(np.diff(area)).max() < 0.2 * area.max()


def test_vertices_within_the_tolerance_are_merged_transitively():
    # a chain of points 0.6 tolerance apart: one vertex, though its ends are 1.2 apart
    from gcode.mesh import merge_vertices

    tol = 1e-3
    chain = np.array([[0.0, 0.0, 0.0], [0.6e-3, 0.0, 0.0], [1.2e-3, 0.0, 0.0], [5.0, 0.0, 0.0]])
    vertices, inverse = merge_vertices(chain, tol)
    assert len(vertices) == 2 and inverse.tolist() == [0, 0, 0, 1]
