"""The small frozen records passed forward between stages.

mesh intake -> :class:`Mesh`
objective / optimizer -> :class:`Orientation`
slicer -> :class:`PlacedMesh`, :class:`LayerPlan`, :class:`SlicedModel`
supports -> :class:`SupportPlan` (support areas and bridges per layer)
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
    P = (sin t1 cos t2, sin t1 sin t2, cos t1). ``objective`` is Y of the
    profile's form evaluated exactly at (direction, layer_height_mm): the paper's
    k1 * dV + k2 * T, or the printable form in seconds (gcode.objective).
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
    objective_form: str = "paper"   # objective.form: "paper" (eq. 1) or "printable" (seconds)
    ridge_error_mm3: float = 0.0    # printable: the extrusions' rounded edges (h/2 RIDGE area)
    time_s: float = 0.0             # printable: estimated print time (part and support)
    support_mm3: float = 0.0        # estimated region under overhangs beyond the support angle
    bed_contact_mm2: float = 0.0    # flat face on the bed
    warnings: tuple[str, ...] = ()  # much support, little bed contact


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
    region: object             # shapely.geometry.MultiPolygon: shells CCW, holes CW
    open_chains_closed: int = 0    # open contour chains closed across a small gap
    open_chains_dropped: int = 0   # open contour chains that could not be closed

    @property
    def height_mm(self) -> float:
        return self.z_top_mm - self.z_bottom_mm


@dataclass(frozen=True)
class SlicedModel:
    placed: PlacedMesh
    plan: LayerPlan
    layers: tuple[SliceLayer, ...]
    warnings: tuple[str, ...] = ()


# --- supports and bridges (issue 12) -----------------------------------------------------

@dataclass(frozen=True)
class Bridge:
    """Skin over air anchored on both sides: printed as lines at ``angle_rad``
    (across the shortest span) inside ``region`` (bed XY, mm)."""

    region: object             # shapely (Multi)Polygon: the part of the layer over the gap
    angle_rad: float           # line direction, counter-clockwise from +X
    span_mm: float             # the gap's width across the lines


@dataclass(frozen=True)
class SupportLayer:
    """One layer's support areas (shapely MultiPolygons, bed XY) and bridges."""

    index: int                 # the slice layer's index
    body: object               # sparse support body
    interface: object          # dense interface (the top layers under the part)
    bridges: tuple[Bridge, ...] = ()
    lines: object = None       # where the body's lines go: the body less the gaps it was
                               # closed across (nothing above needs them); None: all of it


@dataclass(frozen=True)
class SupportPlan:
    """The supports stage's answer, one :class:`SupportLayer` per slice layer.

    ``unsupported_mm2`` is overhang area (summed over layers) that needs support
    and gets none (support off, buildplate_only, dropped islands).
    """

    layers: tuple[SupportLayer, ...]
    enabled: str               # support.enabled as applied
    body_spacing_mm: float
    interface_spacing_mm: float
    speed_mm_s: float
    interface_speed_mm_s: float
    flow: float                # support flow factor
    bridge_speed_mm_s: float
    bridge_flow: float
    overhang_mm2: float        # area needing support, summed over layers
    unsupported_mm2: float
    warnings: tuple[str, ...] = ()

    @property
    def support_layers(self) -> int:
        return sum(1 for layer in self.layers
                   if not (layer.body.is_empty and layer.interface.is_empty))

    @property
    def bridge_count(self) -> int:
        return sum(len(layer.bridges) for layer in self.layers)

    @property
    def bridge_area_mm2(self) -> float:
        return float(sum(b.region.area for layer in self.layers for b in layer.bridges))


# --- toolpaths and G-code (issue 4) -------------------------------------------------------

#: Extrusion kinds, in the order their codes are numbered in :class:`MoveProgram`.
PATH_KINDS = ("wall-outer", "wall-inner", "thin-wall", "skin", "infill", "skirt", "brim",
              "support", "support-interface", "bridge")
#: Kinds that are not the model (left out of the model's extruded volume).
NON_MODEL_KINDS = ("skirt", "brim", "support", "support-interface")


@dataclass(frozen=True, eq=False)
class ExtrusionPath:
    """One continuous extrusion: a polyline in bed XY at its layer's height.

    Closed loops repeat their first point at the end. The filament it needs is
    ``length * height * (width - height * (1 - pi/4)) / filament area``.
    """

    kind: str                  # one of PATH_KINDS
    points: np.ndarray         # (n, 2) float64, bed XY mm, n >= 2
    width_mm: float
    speed_mm_s: float

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclass(frozen=True)
class LayerToolpaths:
    """A layer's extrusions in print order; ``retract[i]`` says whether the
    travel to ``paths[i]`` retracts (long, or leaving the part)."""

    index: int
    z_mm: float                # nozzle height: the layer's top
    height_mm: float
    paths: tuple[ExtrusionPath, ...]
    retract: tuple[bool, ...]
    region_area_mm2: float     # area of the slice region the paths fill


@dataclass(frozen=True)
class Toolpaths:
    layers: tuple[LayerToolpaths, ...]
    warnings: tuple[str, ...] = ()
    adhesion: str = "none"             # what was printed: skirt, brim or none
    adhesion_reason: str = ""          # why (toolpaths.adhesion, or the auto rule's figures)
    contact_mm2: float = 0.0           # the part's first-layer contact with the bed

    @property
    def path_count(self) -> int:
        return sum(len(layer.paths) for layer in self.layers)


#: Move kinds of :class:`MoveProgram` beyond the extrusion kinds.
MOVE_KINDS = PATH_KINDS + ("travel", "retract", "unretract", "z")


@dataclass(frozen=True, eq=False)
class MoveProgram:
    """Every machine move in order, as arrays (the writer renders them as G1).

    ``kind`` indexes :data:`MOVE_KINDS`; ``e_mm`` is the filament fed by the
    move (negative for a retraction); ``layer`` is the layer index (-1 before
    the first layer).
    """

    xyz: np.ndarray            # (m, 3) float64, end point of each move, mm
    e_mm: np.ndarray           # (m,) float64, filament length fed, mm
    feed_mm_s: np.ndarray      # (m,) float64, commanded speed (of the XYZ path, or of E alone)
    kind: np.ndarray           # (m,) int8 index into MOVE_KINDS
    layer: np.ndarray          # (m,) int32
    start_xyz: tuple[float, float, float]   # where the head is before the first move
    layer_z_mm: tuple[float, ...]          # per layer of the toolpaths, in order
    layer_height_mm: tuple[float, ...]
    layer_index: tuple[int, ...] = ()      # the slice index of each of those layers

    def __len__(self) -> int:
        return int(len(self.e_mm))
