"""Fuzzing (issue 14): the model readers (binary and ASCII STL, OBJ, PLY, 3MF)
and the G-code file check get arbitrary and mutated inputs; the only exception
allowed out is the one-line input error naming the file, within a bounded time
(hypothesis' deadline) and bounded memory (the address space may grow by at most
MEMORY_BUDGET_BYTES during a call: beyond it an allocation fails, and a
MemoryError is not an input error).

A few hundred examples per target here (the ``ci`` profile, derandomized so a
run is reproducible); ``python benchmarks/fuzz_long.py`` runs the same targets
for long (the ``long`` profile, random).
"""

from __future__ import annotations

import os
import resource
import tempfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.worker import check_gcode
from gcode.errors import InputError
from gcode.mesh import load_mesh
from gcode.settings import MeshSettings

settings.register_profile(
    "ci", max_examples=int(os.environ.get("SLICERD_FUZZ_EXAMPLES", "200")), deadline=3000,
    derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile(
    "long", max_examples=int(os.environ.get("SLICERD_FUZZ_EXAMPLES", "20000")), deadline=10000,
    suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("SLICERD_FUZZ_PROFILE", "ci"))

WORK = Path(tempfile.mkdtemp(prefix="slicerd-fuzz-"))
# a small mesh cap, so that a lying count is refused rather than allocated for
MESH = MeshSettings(max_facets=20_000, max_file_size_mb=4.0)
MEMORY_BUDGET_BYTES = 256 * 1024 * 1024


def _address_space_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[0]) * resource.getpagesize()


def only_input_errors(function, path: Path):
    """``function(path)``: returns, or raises the one-line InputError naming the
    file, allocating at most MEMORY_BUDGET_BYTES more address space."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = _address_space_bytes() + MEMORY_BUDGET_BYTES
    resource.setrlimit(resource.RLIMIT_AS, (limit if hard == resource.RLIM_INFINITY
                                            else min(limit, hard), hard))
    try:
        function(path)
    except InputError as exc:
        message = str(exc)
        assert "\n" not in message and message.startswith(path.name), message
        assert len(message) < 400, message
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def write(name: str, data: bytes) -> Path:
    path = WORK / name
    path.write_bytes(data)
    return path


def load(path: Path):
    return load_mesh(path, MESH)


def check(path: Path):
    return check_gcode(str(path), path.name)


# ------------------------------------------------------------ seed inputs

_BOX = trimesh.creation.box((10.0, 20.0, 5.0))
_BOX.apply_translation((3.0, -2.0, 7.5))
SEEDS = {
    "stl": _BOX.export(file_type="stl"),
    "stl_ascii": _BOX.export(file_type="stl_ascii").encode(),
    "obj": _BOX.export(file_type="obj").encode(),
    "ply": _BOX.export(file_type="ply"),                       # binary PLY
    "ply_ascii": _BOX.export(file_type="ply", encoding="ascii"),
    "3mf": _BOX.export(file_type="3mf"),
    "gcode": (b"; slicerd fuzz seed\nG28\nM104 S200\nG90\nG1 Z0.2 F3000\n"
              b"G1 X10 Y10 E0.5 F1200 ; a move\nN12 G1 X20\nM107\nT0\nG4 P100\nM84\n"),
}
SUFFIX = {"stl": ".stl", "stl_ascii": ".stl", "obj": ".obj", "ply": ".ply",
          "ply_ascii": ".ply", "3mf": ".3mf", "gcode": ".gcode"}


@st.composite
def mutated(draw, seed: bytes):
    """``seed`` with a few random edits: bytes overwritten, inserted or deleted,
    a slice duplicated, the tail cut, a number replaced by a huge or odd one."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "repeat", "truncate", "number"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[at:at + draw(st.integers(1, 64))]
        elif op == "repeat":
            piece = data[at:at + draw(st.integers(1, 200))]
            data[at:at] = piece * draw(st.integers(1, 5))
        elif op == "truncate":
            del data[at:]
        elif op == "number":
            text = draw(st.sampled_from([b"4294967295", b"-1", b"1e308", b"nan", b"inf",
                                         b"99999999999999999999", b"0", b"-0", b"1e-320"]))
            data[at:at] = text
    return bytes(data)


def text_lines(words):
    return st.lists(st.lists(words, max_size=6).map(" ".join), max_size=40).map(
        lambda lines: ("\n".join(lines) + "\n").encode())


_STL_WORDS = st.sampled_from(["solid", "facet", "normal", "outer", "loop", "vertex",
                              "endloop", "endfacet", "endsolid", "0", "1", "-1.5", "1e9",
                              "nan", "x"])
_OBJ_WORDS = st.sampled_from(["v", "vt", "vn", "f", "o", "g", "usemtl", "mtllib", "1", "2",
                              "3", "-1", "1/1/1", "2//2", "0", "1e40", "nan", "#"])
_GCODE_WORDS = st.sampled_from(["G1", "G0", "M104", "M109", "G28", "T0", "N5", "X10", "Y-3",
                                "E0.4", "F1200", "S200", "*17", ";", "(x)", "Q", "g1", "m"])


# ------------------------------------------------------------ the targets

@given(st.binary(max_size=3000))
def test_stl_arbitrary_bytes(data):
    only_input_errors(load, write("a.stl", data))


@given(st.integers(0, 60).flatmap(lambda n: st.tuples(
    st.just(n), st.binary(min_size=50 * n, max_size=50 * n))))
def test_binary_stl_consistent_size_arbitrary_records(n_and_records):
    # a header whose count matches the size, then any 50-byte records (NaNs, zeros...)
    n, records = n_and_records
    only_input_errors(load, write("b.stl", b"\0" * 80 + np.uint32(n).tobytes() + records))


@given(mutated(SEEDS["stl"]))
def test_binary_stl_mutated(data):
    only_input_errors(load, write("m.stl", data))


@given(st.one_of(mutated(SEEDS["stl_ascii"]),
                 text_lines(_STL_WORDS).map(lambda body: b"solid x\n" + body)))
def test_ascii_stl_mutated_and_generated(data):
    only_input_errors(load, write("t.stl", data))


@given(st.one_of(mutated(SEEDS["obj"]), text_lines(_OBJ_WORDS), st.binary(max_size=2000)))
def test_obj(data):
    only_input_errors(load, write("o.obj", data))


@given(st.one_of(mutated(SEEDS["ply"]), mutated(SEEDS["ply_ascii"]),
                 st.binary(max_size=2000).map(lambda b: b"ply\n" + b)))
def test_ply(data):
    only_input_errors(load, write("p.ply", data))


@given(st.one_of(mutated(SEEDS["3mf"]), st.binary(max_size=2000)))
def test_3mf(data):
    only_input_errors(load, write("z.3mf", data))


@given(st.one_of(mutated(SEEDS["gcode"]), text_lines(_GCODE_WORDS),
                 st.binary(max_size=2000)))
def test_gcode_file_check(data):
    only_input_errors(check, write("g.gcode", data))


@pytest.mark.parametrize("kind", sorted(SEEDS))
def test_seeds_are_accepted(kind):
    # the mutations start from inputs the readers take
    path = write(f"seed{SUFFIX[kind]}", SEEDS[kind])
    if kind == "gcode":
        assert check(path)["commands"] == 10
    else:
        assert load(path).volume_mm3 == pytest.approx(1000.0)


def test_inputs_the_fuzzer_found():
    # a PLY face naming a vertex the file does not have (IndexError before), an OBJ
    # with a 2-D vertex (ValueError before): one line each
    ply = bytearray(SEEDS["ply"])
    at = ply.index(b"end_header\n") + len(b"end_header\n") + 8 * 12 + 1   # first face, 1st index
    ply[at:at + 4] = np.uint32(259).tobytes()
    with pytest.raises(InputError, match=r"^p\.ply: not a mesh: facet 0 refers to vertex 259 "
                                         r"of 8$"):
        load(write("p.ply", bytes(ply)))
    obj = SEEDS["obj"].replace(b"v ", b"v 1 2\nv ", 1)
    with pytest.raises(InputError, match=r"^o\.obj: not a mesh: "):
        load(write("o.obj", obj))
