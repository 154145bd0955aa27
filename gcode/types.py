"""The small frozen records passed forward between stages.

mesh intake -> :class:`Mesh`
objective / optimizer -> :class:`Orientation`
slicer -> :class:`PlacedMesh`, :class:`LayerPlan`, :class:`SlicedModel`
toolpaths -> :class:`Toolpaths` (declared by the toolpaths stage below)

Arrays inside these records are read-only (``flags.writeable = False``) so a
later stage cannot change what an earlier one produced. Shapes are given in
the field comments, trimesh style: ``(n, 3) float64``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def frozen_array(values, dtype=None) -> np.ndarray:
    """A contiguous read-only copy of ``values``."""
    arr = np.array(values, dtype=dtype, copy=True, order="C")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Mesh:
    """A validated triangle mesh in millimetres, as loaded (model coordinates)."""

    name: str                  # file name, for messages
    vertices: np.ndarray       # (n, 3) float64, mm
    faces: np.ndarray          # (s, 3) int64 indices into vertices
    face_normals: np.ndarray   # (s, 3) float64, unit
    face_areas: np.ndarray     # (s,) float64, mm^2
    is_closed: bool            # watertight and consistently wound
    volume_mm3: float          # signed-volume sum (meaningful when closed)
    warnings: tuple[str, ...] = ()

    @property
    def facet_count(self) -> int:
        return int(len(self.faces))

    @property
    def area_mm2(self) -> float:
        return float(self.face_areas.sum())

    @property
    def extents_mm(self) -> tuple[float, float, float]:
        ext = self.vertices.max(axis=0) - self.vertices.min(axis=0)
        return (float(ext[0]), float(ext[1]), float(ext[2]))


@dataclass(frozen=True)
class Orientation:
    """The optimizer's answer: build direction P and layer thickness h.

    ``direction`` is a unit vector in the model's own coordinates;
    P = (sin t1 cos t2, sin t1 sin t2, cos t1). ``objective`` is
    Y = k1 * dV + k2 * T evaluated exactly at (direction, layer_height_mm).
    """

    direction: tuple[float, float, float]
    theta1_rad: float
    theta2_rad: float
    layer_height_mm: float
    volume_error_mm3: float      # eq. 8, modelled
    layers: float                # eq. 10, T = height / h (not rounded)
    height_mm: float             # extent of the part along the direction
    objective: float             # eq. 1
    objective_as_placed: float   # Y for P = +Z at its own best h
    evaluations: int
    seconds: float
    history: tuple[float, ...]   # best-so-far Y after each iteration
    method: str = "gso"


@dataclass(frozen=True, eq=False)
class PlacedMesh:
    """The mesh rotated so the build direction is +Z, lowest point on z = 0,
    centred on the bed. ``vertices`` are bed coordinates (mm)."""

    mesh: Mesh
    vertices: np.ndarray       # (n, 3) float64, bed coordinates
    rotation: np.ndarray       # (3, 3) float64, bed = rotation @ model + translation
    translation: np.ndarray    # (3,) float64

    @property
    def height_mm(self) -> float:
        return float(self.vertices[:, 2].max())


@dataclass(frozen=True)
class LayerPlan:
    """Layers as (z_bottom_mm, z_top_mm), bottom to top, contiguous from z = 0."""

    layers: tuple[tuple[float, float], ...]
    kind: str = "uniform"      # "uniform" or "adaptive"

    def __len__(self) -> int:
        return len(self.layers)


@dataclass(frozen=True)
class SliceLayer:
    """One layer's region: a shapely (Multi)Polygon in bed XY coordinates (mm)."""

    index: int
    z_bottom_mm: float
    z_top_mm: float
    z_cut_mm: float
    region: object             # shapely.geometry.MultiPolygon

    @property
    def height_mm(self) -> float:
        return self.z_top_mm - self.z_bottom_mm


@dataclass(frozen=True)
class SlicedModel:
    placed: PlacedMesh
    plan: LayerPlan
    layers: tuple[SliceLayer, ...]
    warnings: tuple[str, ...] = ()
