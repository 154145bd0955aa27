"""Models in random build directions through slicing, supports and toolpaths
(issue 14): the cases ``tests/gcode/test_random_orientations.py`` runs a few of and
``benchmarks/random_orientations.py`` runs many of.

``cases(models_dir) -> {name: Mesh}``: the shared models, and the mis-wound,
self-intersecting and open scan-like meshes the slicer tests make, each
scaled (when ``size_mm`` is given) so its largest extent is ``size_mm``.
``run(mesh, direction, layer_height_mm) -> dict``: the stages as the pipeline
runs them, with the checks every direction must pass; any exception but the
checks' own is the failure being looked for.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely
import trimesh

from gcode.mesh import load_mesh, mesh_from_triangles
from gcode.settings import (GcodeSettings, PrinterSettings, SlicerSettings, SupportSettings,
                            ToolpathSettings)
from gcode.slicer import place_mesh, slice_mesh, solid_for_slicing, uniform_plan
from gcode.supports import plan_supports
from gcode.toolpaths import generate_toolpaths

PRINTER = PrinterSettings()
SLICER = SlicerSettings()
SHARED = ("bottle.stl", "bunny.stl", "fandisk.stl", "featuretype.stl", "rocker-arm.stl",
          "teapot.stl", "tray-oversize.stl", "xyz-cube.stl")


def _cylinder() -> np.ndarray:
    return np.array(trimesh.creation.cylinder(radius=10.0, height=10.0, sections=64).triangles)


def _torus() -> trimesh.Trimesh:
    return trimesh.creation.torus(major_radius=12.0, minor_radius=5.0, major_sections=48,
                                  minor_sections=24)


def _mis_wound() -> np.ndarray:
    """A cylinder with every 7th side facet wound the wrong way."""
    tm = trimesh.creation.cylinder(radius=10.0, height=10.0, sections=64)
    tris = np.array(tm.triangles)
    side = np.flatnonzero(np.abs(tm.face_normals[:, 2]) < 0.5)[::7]
    tris[side] = tris[side][:, ::-1]
    return tris


def _crossing() -> np.ndarray:
    """Two boxes through each other (a self-intersecting mesh)."""
    a = trimesh.creation.box((20.0, 10.0, 5.0))
    b = trimesh.creation.box((10.0, 20.0, 5.0))
    b.apply_transform(trimesh.transformations.rotation_matrix(0.3, (1.0, 0.2, 0.0)))
    return np.array(trimesh.util.concatenate([a, b]).triangles)


def _holey_scan(seed: int = 5) -> np.ndarray:
    """A torus with holes punched, facets round them mis-wound, and fins."""
    tm = _torus()
    rng = np.random.default_rng(seed)
    tris = np.array(tm.triangles)
    holes = rng.choice(len(tris), 10, replace=False)
    near = np.unique(tm.face_adjacency[np.isin(tm.face_adjacency, holes).any(axis=1)])
    near = np.setdiff1d(near, holes)
    flip = near[rng.random(len(near)) < 0.4]
    tris[flip] = tris[flip][:, ::-1]
    keep = np.setdiff1d(np.arange(len(tris)), holes)
    fin = tris[keep[:5]].copy()
    fin[:, 2] = fin[:, 2] * 0.5          # a third facet on five edges
    return np.concatenate([tris[keep], fin])


def scaled(name: str, triangles: np.ndarray, size_mm: float | None):
    tris = np.asarray(triangles, dtype=np.float64)
    if size_mm is not None:
        lo = tris.reshape(-1, 3).min(axis=0)
        tris = (tris - lo) * (size_mm / float(np.ptp(tris.reshape(-1, 3), axis=0).max()))
    return mesh_from_triangles(name, tris)


def cases(models_dir: Path, size_mm: float | None = None, shared=SHARED) -> dict:
    out = {}
    for name in shared:
        mesh = load_mesh(models_dir / name)
        out[name] = scaled(name, mesh.vertices[mesh.faces], size_mm)
    for name, tris in (("mis-wound", _mis_wound()), ("crossing", _crossing()),
                       ("holey-scan", _holey_scan())):
        out[name] = scaled(name, tris, size_mm)
    return out


def references(size_mm: float | None = None) -> dict:
    """For the cases made broken on purpose, the closed mesh they were made from
    (in the same model coordinates as :func:`cases`' mesh) and how far each layer's
    area may be from its section: ``{name: (Mesh, relative tolerance, mm^2)}``. The
    mis-wound cylinder has the cylinder's sections; the holey torus lost 10
    facets to holes (each layer keeps at least 85 % of the closed torus' section,
    docs/slicer.md, less the footprint of about one facet, ~2 mm^2 at full size,
    where a hole takes a large share of a tiny section: its bottom layer lies
    against a hole in one direction the long run tried) and gained fins (no area)."""
    out = {}
    for name, broken, whole, tol, mm2 in (
            ("mis-wound", _mis_wound(), _cylinder(), 0.01, 0.5),
            ("holey-scan", _holey_scan(), np.array(_torus().triangles), 0.15, 2.5)):
        tris = np.asarray(whole, dtype=np.float64)
        if size_mm is not None:
            b = np.asarray(broken, dtype=np.float64).reshape(-1, 3)
            tris = (tris - b.min(axis=0)) * (size_mm / float(np.ptp(b, axis=0).max()))
        out[name] = (mesh_from_triangles(name, tris), tol, mm2)
    return out


def random_directions(count: int, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def facet_segments(vertices: np.ndarray, faces: np.ndarray, z_mm: float) -> np.ndarray:
    """The segments ``(m, 2, 2)`` (bed XY) where the facets cross the plane at
    ``z_mm``, each run the way its facet winds (solid on its left, seen from
    above); a vertex on the plane counts as above it. From the facets alone: no
    edge table, no chaining."""
    tri = vertices[faces]
    z = tri[:, :, 2] - z_mm
    above = z >= 0.0
    n_above = above.sum(axis=1)
    cut = (n_above == 1) | (n_above == 2)
    tri, z, above = tri[cut], z[cut], above[cut]
    # the lone vertex (the one on its own side) and the two after it, in winding order
    lone = np.where(above.sum(axis=1) == 1, np.argmax(above, axis=1), np.argmin(above, axis=1))
    rows = np.arange(len(tri))
    a = tri[rows, lone]
    b = tri[rows, (lone + 1) % 3]
    c = tri[rows, (lone + 2) % 3]
    za, zb, zc = z[rows, lone], z[rows, (lone + 1) % 3], z[rows, (lone + 2) % 3]
    p_ab = a + (b - a) * (za / (za - zb))[:, None]
    p_ca = c + (a - c) * (zc / (zc - za))[:, None]
    # lone vertex above: the section runs from edge ab to edge ca; below: back
    up = above[rows, lone][:, None]
    start = np.where(up, p_ab, p_ca)
    end = np.where(up, p_ca, p_ab)
    return np.stack([start[:, :2], end[:, :2]], axis=1)


def facet_section_area(vertices: np.ndarray, faces: np.ndarray, z_mm: float) -> float:
    """The signed area of the mesh's section at ``z_mm`` from its facets alone:
    the shoelace terms of all :func:`facet_segments` summed. For a closed,
    consistently wound mesh that does not cross itself this is the section's
    area (Green's theorem over the section's boundary)."""
    s = facet_segments(vertices, faces, z_mm)
    return float(0.5 * np.sum(s[:, 0, 0] * s[:, 1, 1] - s[:, 1, 0] * s[:, 0, 1]))


# cases whose facets bound one solid without crossing: each layer's region must
# have the area of the facets' section there
CROSSES_ITSELF = {"crossing", "teapot.stl"}


def run(mesh, direction, layer_height_mm: float, check_gcode: bool = False,
        reference=None) -> dict:
    """Slice, supports, toolpaths (and, with ``check_gcode``, the G-code file) for
    one direction; checks what must hold:

    * every layer's region is valid;
    * on a closed mesh that does not cross itself, each layer's region area is the
      facets' section area at its cut height (:func:`facet_section_area`) within
      1 % + 0.5 mm^2 (loops under ``slicer.min_loop_area_mm2`` are dropped, the
      precision grid moves an area by perimeter x 1 nm);
    * with ``reference`` (``(closed Mesh, relative tolerance, mm^2)`` from
      :func:`references`), each layer's region area is the reference's facet
      section area within the tolerance;
    * on a mesh that crosses itself, no layer's region is larger than the facets'
      section area (the union counts twice-covered parts once);
    * every layer with a region of more than 1 mm^2 gets paths;
    * the G-code passes the daemon's file check and extrudes at the Z of every such
      layer, read from the G-code text alone (``tests/gcode_analyser.py``).
    """
    solid = solid_for_slicing(mesh, SLICER)
    placed = place_mesh(solid, direction, PRINTER)
    plan = uniform_plan(placed.height_mm, layer_height_mm, PRINTER.first_layer_height_mm)
    sliced = slice_mesh(placed, plan, SLICER)
    if reference is not None:
        whole, tolerance, slack_mm2 = reference
        truth_vertices = whole.vertices @ placed.rotation.T + placed.translation
        truth_faces = whole.faces
    elif solid.is_closed:
        truth_vertices, truth_faces = placed.vertices, placed.mesh.faces
        tolerance, slack_mm2 = 0.01, 0.5
    else:
        truth_faces = None
    worst = 0.0
    for layer in sliced.layers:
        assert shapely.is_valid(layer.region), (mesh.name, direction, layer.index)
        if truth_faces is None:
            continue
        truth = facet_section_area(truth_vertices, truth_faces, layer.z_cut_mm)
        where = (mesh.name, tuple(float(c) for c in direction), layer.index,
                 layer.region.area, truth)
        if mesh.name in CROSSES_ITSELF and reference is None:
            assert layer.region.area <= truth + 0.01 * truth + 0.5, where
            continue
        off = abs(layer.region.area - truth)
        worst = max(worst, off / max(truth, 1.0))
        assert off <= tolerance * truth + slack_mm2, where
    supports = plan_supports(sliced, SupportSettings(), name=mesh.name)
    toolpaths = generate_toolpaths(sliced, ToolpathSettings(), PRINTER, name=mesh.name,
                                   supports=supports)
    assert len(toolpaths.layers) == len(sliced.layers)
    for sl, tp in zip(sliced.layers, toolpaths.layers):
        if sl.region.area > 1.0:          # a layer with a region gets paths
            assert tp.paths, (mesh.name, direction, sl.index)
    if check_gcode:
        _check_gcode(toolpaths, sliced, mesh.name)
    repaired = [w for w in toolpaths.warnings if "geometry error" in w]
    return {"layers": len(sliced.layers), "repaired_layers": len(repaired),
            "paths": toolpaths.path_count, "area_off": worst}


def _check_gcode(toolpaths, sliced, name: str) -> None:
    import tempfile

    from daemon.worker import check_gcode
    from gcode.estimate import estimate_times
    from gcode.writer import HeaderInfo, build_program, render_gcode
    from gcode_analyser import read_extrusions

    settings = GcodeSettings(thumbnails=())
    program = build_program(toolpaths, ToolpathSettings(), PRINTER)
    times = estimate_times(program, settings)
    header = HeaderInfo(
        model_name=name, facets=int(len(sliced.placed.mesh.faces)), direction=(0.0, 0.0, 1.0),
        theta1_deg=0.0, theta2_deg=0.0, layer_height_mm=0.0, first_layer_height_mm=0.0,
        layer_count=len(sliced.layers), plan_kind=sliced.plan.kind, objective=0.0,
        volume_error_modelled_mm3=0.0, volume_error_measured_mm3=None, mesh_volume_mm3=0.0,
        method="fixed", orientation="", support="", bridges="", adhesion="", thumbnails=())
    text, _ = render_gcode(program, times, header, PRINTER, settings, ToolpathSettings())
    with tempfile.NamedTemporaryFile("w", suffix=".gcode") as fh:
        fh.write(text)
        fh.flush()
        counted = check_gcode(fh.name, name + ".gcode")
    assert counted, name
    printed_z = np.unique(np.round(read_extrusions(text).z_mm, 3))
    for layer in sliced.layers:
        if layer.region.area > 1.0:
            assert np.min(np.abs(printed_z - layer.z_top_mm)) < 2e-3, (name, layer.index)
