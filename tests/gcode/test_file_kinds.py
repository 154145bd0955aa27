"""A model file that is not what its suffix says is named for what it is
(issue 14, item 3): one line naming the file, no parse of a lying header."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import trimesh

from gcode.errors import InputError
from gcode import mesh as mesh_module
from gcode.mesh import load_mesh
from gcode.settings import MeshSettings


def zip_bytes(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return buf.getvalue()


PNG = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)) * 3
PDF = b"%PDF-1.7\n%\xe2\xe3\xcf\xd3\n1 0 obj\n<< /Type /Catalog >>\nendobj\n" * 20
TEXT = b"Dear printer,\nplease print the attached part.\n" * 40
HTML = b"<!DOCTYPE html>\n<html><head><title>404</title></head></html>\n"
ZIP = zip_bytes({"readme.txt": b"not a model", "part.step": b"ISO-10303-21;"})
JPEG = b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"\x11" * 500
GZIP = b"\x1f\x8b\x08\x00" + b"\x22" * 300

CASES = [
    # (file name, bytes, the one line it must be)
    ("notes.stl", TEXT, "notes.stl: not an STL file: text that is not ASCII STL "
                        "(starts 'Dear printer,'; ASCII STL starts 'solid' and holds facets)"),
    ("photo.stl", PNG, "photo.stl: not an STL file: a PNG image"),
    ("photo.stl", JPEG, "photo.stl: not an STL file: a JPEG image"),
    ("manual.stl", PDF, "manual.stl: not an STL file: a PDF document"),
    ("bundle.stl", ZIP, "bundle.stl: not an STL file: a ZIP archive"),
    ("part.stl", GZIP, "part.stl: not an STL file: a gzip archive"),
    ("page.stl", HTML, "page.stl: not an STL file: an HTML page"),
    ("bundle.3mf", ZIP, "bundle.3mf: not a 3MF file: a ZIP archive without a 3D model part "
                        "(3D/3dmodel.model); it holds readme.txt, part.step"),
    ("photo.3mf", PNG, "photo.3mf: not a 3MF file: a PNG image (a 3MF file is a ZIP archive)"),
    ("notes.3mf", TEXT, "notes.3mf: not a 3MF file: text (a 3MF file is a ZIP archive)"),
    ("photo.obj", PNG, "photo.obj: not an OBJ file: a PNG image"),
    ("blob.obj", bytes(range(256)) * 4, "blob.obj: not an OBJ file: binary data (OBJ is a text "
                                        "format)"),
    ("page.obj", HTML, "page.obj: not an OBJ file: an HTML page"),
    ("manual.ply", PDF, "manual.ply: not a PLY file: a PDF document"),
    ("notes.ply", TEXT, "notes.ply: not a PLY file: text without the 'ply' header line "
                        "(starts 'Dear printer,')"),
    ("empty.stl", b"", "empty.stl: empty file (0 bytes)"),
    ("empty.3mf", b"", "empty.3mf: empty file (0 bytes)"),
]


@pytest.mark.parametrize("name, data, message", CASES, ids=[f"{c[0]}-{i}"
                                                            for i, c in enumerate(CASES)])
def test_wrong_kind_of_file_is_named(tmp_path, name, data, message):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        load_mesh(path)
    assert str(info.value) == message


def test_lying_ply_header_is_refused_before_parsing(tmp_path):
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 400000000\n"
              b"property float x\nproperty float y\nproperty float z\nelement face 1\n"
              b"property list uchar int vertex_indices\nend_header\n")
    (tmp_path / "lie.ply").write_bytes(header + b"\0" * 64)
    with pytest.raises(InputError, match=r"^lie.ply: truncated PLY: header says 400000000 "
                                         r"vertex elements \(at least 4800000000 bytes\) but "
                                         r"\d+ bytes follow it$"):
        load_mesh(tmp_path / "lie.ply")
    faces = header.replace(b"element face 1", b"element face 99")
    (tmp_path / "cap.ply").write_bytes(faces.replace(b"vertex 400000000", b"vertex 3")
                                       + b"\0" * 4000)
    with pytest.raises(InputError, match="99 facets, above the cap of 10"):
        load_mesh(tmp_path / "cap.ply", MeshSettings(max_facets=10))


def test_3mf_that_unpacks_above_the_cap_is_refused(tmp_path):
    box = trimesh.creation.box((10.0, 10.0, 10.0))
    data = box.export(file_type="3mf")
    big = zip_bytes({**{n: zipfile.ZipFile(io.BytesIO(data)).read(n)
                        for n in zipfile.ZipFile(io.BytesIO(data)).namelist()},
                     "Metadata/padding.bin": b"\0" * (3 * 1024 * 1024)})
    (tmp_path / "bomb.3mf").write_bytes(big)
    assert (tmp_path / "bomb.3mf").stat().st_size < 1024 * 1024
    with pytest.raises(InputError, match=r"^bomb.3mf: 3MF unpacks to 3\.\d MB, above the 2 MB "
                                         r"cap \(mesh.max_file_size_mb\)$"):
        load_mesh(tmp_path / "bomb.3mf", MeshSettings(max_file_size_mb=2))
    assert load_mesh(tmp_path / "bomb.3mf").facet_count == 12


@pytest.mark.parametrize("fmt", ["stl", "stl_ascii", "obj", "ply", "3mf"])
def test_real_models_still_load(tmp_path, fmt):
    box = trimesh.creation.box((10.0, 20.0, 30.0))
    suffix = "stl" if fmt == "stl_ascii" else fmt
    data = box.export(file_type=fmt)
    path = tmp_path / f"box.{suffix}"
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    mesh = load_mesh(path)
    assert mesh.is_closed and mesh.volume_mm3 == pytest.approx(6000.0)
    assert mesh_module.sniff(path.read_bytes()) in (None, "a ZIP archive")


def test_binary_stl_with_any_header_is_still_a_binary_stl(tmp_path):
    # the 80-byte header of a binary STL is free text (or bytes): the sniffing must not
    # refuse a consistent binary STL whose header happens to look like something else
    tri = np.array(trimesh.creation.box((10.0, 10.0, 10.0)).triangles, dtype="<f4")
    record = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    record["v"] = tri
    for header in (PNG[:80], b"PK\x03\x04".ljust(80, b"\0"), b"%PDF-".ljust(80, b" ")):
        path = tmp_path / "cube.stl"
        path.write_bytes(header + np.uint32(len(tri)).tobytes() + record.tobytes())
        assert load_mesh(path).volume_mm3 == pytest.approx(1000.0)
