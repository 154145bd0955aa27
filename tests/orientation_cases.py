"""Models in random build directions through slicing, supports and toolpaths
(issue 14): the cases ``tests/test_random_orientations.py`` runs a few of and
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
from gcode.settings import PrinterSettings, SlicerSettings, SupportSettings, ToolpathSettings
from gcode.slicer import place_mesh, slice_mesh, solid_for_slicing, uniform_plan
from gcode.supports import plan_supports
from gcode.toolpaths import generate_toolpaths

PRINTER = PrinterSettings()
SLICER = SlicerSettings()
SHARED = ("bottle.stl", "bunny.stl", "fandisk.stl", "featuretype.stl", "rocker-arm.stl",
          "teapot.stl", "tray-oversize.stl", "xyz-cube.stl")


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
    tm = trimesh.creation.torus(major_radius=12.0, minor_radius=5.0, major_sections=48,
                                minor_sections=24)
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


def random_directions(count: int, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def run(mesh, direction, layer_height_mm: float) -> dict:
    """Slice, supports, toolpaths for one direction; checks what must hold."""
    placed = place_mesh(solid_for_slicing(mesh, SLICER), direction, PRINTER)
    plan = uniform_plan(placed.height_mm, layer_height_mm, PRINTER.first_layer_height_mm)
    sliced = slice_mesh(placed, plan, SLICER)
    for layer in sliced.layers:
        assert shapely.is_valid(layer.region), (mesh.name, direction, layer.index)
    supports = plan_supports(sliced, SupportSettings(), name=mesh.name)
    toolpaths = generate_toolpaths(sliced, ToolpathSettings(), PRINTER, name=mesh.name,
                                   supports=supports)
    assert len(toolpaths.layers) == len(sliced.layers)
    for sl, tp in zip(sliced.layers, toolpaths.layers):
        if sl.region.area > 1.0:          # a layer with a region gets paths
            assert tp.paths, (mesh.name, direction, sl.index)
    repaired = [w for w in toolpaths.warnings if "geometry error" in w]
    return {"layers": len(sliced.layers), "repaired_layers": len(repaired),
            "paths": toolpaths.path_count}
