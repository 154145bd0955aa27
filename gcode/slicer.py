"""Slicer stage: placement, layer plans, contours, measured volume error.

Data in: a :class:`gcode.types.Mesh` and a build direction (model coordinates).
Data out: :class:`PlacedMesh` (bed coordinates), :class:`LayerPlan` (layers as
``(z_bottom_mm, z_top_mm)``) and :class:`SlicedModel` (one shapely
``MultiPolygon`` per layer, cut at the layer's mid-height).

Public API (other stages build on these names):

- ``place_mesh(mesh, direction, printer) -> PlacedMesh`` and ``placed_as_is(mesh)``
- ``uniform_plan(height_mm, layer_height_mm, first_layer_height_mm) -> LayerPlan``,
  ``adaptive_plan(placed, printer, slicer_settings) -> LayerPlan``, ``plan_for(...)``
- ``slice_mesh(placed, plan, settings) -> SlicedModel``,
  ``cross_sections(placed, heights_mm, settings) -> (n,) MultiPolygon array``
- ``measure_volume_error(placed, sliced, samples, settings) -> float`` (mm^3)
- ``mesh_edges(faces) -> (edges, face_edges)``, ``rotation_to_z(direction)``

How contours are found (all layers at once, no Python loop over segments):

1. Every undirected mesh edge gets an integer id. An edge ``(a, b)`` with
   ``z_a < z_b`` crosses the planes ``z_a < z <= z_b`` -- a vertex lying exactly
   on a plane counts as *above* it (a symbolic perturbation), so a triangle
   always has either 0 or 2 crossing edges and a facet lying in a plane has
   none: topology stays exact with vertices, edges and facets on cut heights.
   Each (edge, plane) crossing is a *node* whose id is computed arithmetically
   (``edge_start[e] + k - k_lo[e]``), never by matching floats.
2. Every (facet, plane) pair in the facet's z-range gives one directed segment,
   from the edge where the facet's winding goes from above to below the plane
   to the edge where it goes back up: with outward normals, solid is on the
   left, so outer loops run counter-clockwise seen from +Z.
3. ``next[start_node] = end_node`` is a successor map (segments of
   mis-wound or non-manifold facets are set aside for the gap closer); one
   depth-first traversal (scipy, C) over a spine of virtual nodes -- open
   chain heads first, then every other node -- emits every loop and chain
   whole and in chain order.
4. Loops become rings; nesting comes from containment (even depth = shell,
   odd = hole, parent = smallest container), orientation is fixed (shells
   CCW, holes CW), and shapely 2's vectorised constructors build the
   polygons and per-layer multipolygons.

Open chains (meshes with holes) are joined end to start when the gap is at
most ``SlicerSettings.gap_close_mm`` or ``gap_close_ratio`` times the chain's
length; what cannot be closed is dropped and counted in a warning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from gcode.errors import InputError
from gcode.geometry import EMPTY as _EMPTY, as_multipolygon, polygon_parts, snap_regions
from gcode.mesh import close_holes
from gcode.settings import PrinterSettings, SlicerSettings
from gcode.tolerances import (BUILD_VOLUME_MM, PLAN_HEIGHT_REL, SECTION_OFFSET_MM, Z_STEP_REL,
                               ZERO_AREA_MM2, ZERO_LENGTH_MM, ZERO_NORM)
from gcode.types import LayerPlan, Mesh, PlacedMesh, SliceLayer, SlicedModel, frozen_array

# Up / down crossing edge (local edge j = v_j -> v_{j+1}) for the "above"
# pattern a0 + 2 a1 + 4 a2 of a facet's three vertices. Up: below -> above.
_UP_EDGE = np.array([-1, 2, 0, 2, 1, 1, 0, -1], dtype=np.int64)
_DOWN_EDGE = np.array([-1, 0, 1, 1, 2, 0, 2, -1], dtype=np.int64)

_WINDING_NEIGHBOURS = 3     # connectors from each open chain end to its nearest other ends


# ---------------------------------------------------------------------------
# placement

def rotation_to_z(direction) -> np.ndarray:
    """The minimal rotation ``(3, 3)`` taking unit vector ``direction`` to +Z."""
    d = _unit(direction)
    z = np.array([0.0, 0.0, 1.0])
    c = float(d @ z)
    axis = np.cross(d, z)
    s = float(np.linalg.norm(axis))
    if s < ZERO_NORM:
        if c > 0:
            return np.eye(3)
        return np.diag([1.0, -1.0, -1.0])  # half turn about X
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def _unit(direction) -> np.ndarray:
    d = np.asarray(direction, dtype=np.float64)
    if d.shape != (3,) or not np.isfinite(d).all():
        raise ValueError(f"direction must be a finite (3,) vector, got {direction!r}")
    n = float(np.linalg.norm(d))
    if n < ZERO_NORM:
        raise ValueError("direction must not be the zero vector")
    return d / n


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _footprint_angle(xy: np.ndarray, bed_x: float, bed_y: float) -> float | None:
    """A rotation about Z (radians) that makes the XY footprint fit the bed:
    0 when it already fits, else the fitting angle closest to 0 among the
    hull-edge directions (where minimal rectangles lie) and a 0.5 degree sweep.
    ``None`` when no angle fits."""

    def extents(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
        x = c * hull[None, :, 0] - s * hull[None, :, 1]
        y = s * hull[None, :, 0] + c * hull[None, :, 1]
        return np.ptp(x, axis=1), np.ptp(y, axis=1)

    hull = np.asarray(shapely.convex_hull(shapely.multipoints(xy)).exterior.coords) \
        if len(xy) >= 3 else xy
    if hull.ndim != 2 or len(hull) < 2:
        return 0.0
    ex, ey = extents(np.array([0.0]))
    if ex[0] <= bed_x + BUILD_VOLUME_MM and ey[0] <= bed_y + BUILD_VOLUME_MM:
        return 0.0
    edges = np.diff(hull, axis=0)
    edge_angles = -np.arctan2(edges[:, 1], edges[:, 0])
    candidates = np.concatenate([edge_angles, edge_angles + np.pi / 2,
                                 np.deg2rad(np.arange(-90.0, 90.0, 0.5))])
    candidates = (candidates + np.pi / 2) % np.pi - np.pi / 2  # footprint has period pi
    ex, ey = extents(candidates)
    ok = (ex <= bed_x + BUILD_VOLUME_MM) & (ey <= bed_y + BUILD_VOLUME_MM)
    if not ok.any():
        return None
    fitting = candidates[ok]
    return float(fitting[np.argmin(np.abs(fitting))])


def solid_for_slicing(mesh: Mesh, settings: SlicerSettings) -> Mesh:
    """The mesh to slice: an open mesh with its holes capped
    (:func:`gcode.mesh.close_holes`) when ``settings.cap_holes``, else as it is.

    Without caps a contour that crosses a hole wider than the gap-closing
    tolerance is lost for the whole layer (57 layers of the bunny lying on its
    side); the objective is computed on the mesh as loaded either way.
    """
    return close_holes(mesh) if settings.cap_holes and not mesh.is_closed else mesh


def place_mesh(mesh: Mesh, direction, printer: PrinterSettings) -> PlacedMesh:
    """Rotate ``mesh`` so ``direction`` (unit vector, model coordinates) is +Z,
    lowest point on z = 0, XY bounding box centred on the bed.

    The rotation about Z is the minimal one when the footprint fits the bed,
    otherwise the fitting rotation closest to it. Raises :class:`InputError`
    naming the part's size and the build volume when it cannot fit.
    """
    d = _unit(direction)
    base = rotation_to_z(d)
    rotated = mesh.vertices @ base.T
    height = float(np.ptp(rotated[:, 2]))
    ext = np.ptp(rotated, axis=0)
    size = f"{ext[0]:.1f} x {ext[1]:.1f} x {height:.1f} mm"
    volume = f"{printer.bed_x_mm:g} x {printer.bed_y_mm:g} x {printer.max_z_mm:g} mm"
    dtext = f"({d[0]:.3f}, {d[1]:.3f}, {d[2]:.3f})"
    if height > printer.max_z_mm + BUILD_VOLUME_MM:
        raise InputError(f"{mesh.name}: does not fit: {size} along build direction {dtext} "
                         f"is {height:.1f} mm tall, build volume is {volume}")
    angle = _footprint_angle(rotated[:, :2], printer.bed_x_mm, printer.bed_y_mm)
    if angle is None:
        raise InputError(f"{mesh.name}: does not fit: footprint {ext[0]:.1f} x {ext[1]:.1f} mm "
                         f"(part {size} along build direction {dtext}) fits the "
                         f"{printer.bed_x_mm:g} x {printer.bed_y_mm:g} mm bed at no rotation; "
                         f"build volume is {volume}")
    rotation = _rot_z(angle) @ base
    rotated = mesh.vertices @ rotation.T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    translation = np.array([printer.bed_x_mm / 2 - (lo[0] + hi[0]) / 2,
                            printer.bed_y_mm / 2 - (lo[1] + hi[1]) / 2,
                            -lo[2]])
    placed = rotated + translation
    placed[:, 2] = np.maximum(placed[:, 2], 0.0)  # exact 0 at the bottom despite round-off
    return PlacedMesh(mesh=mesh, vertices=frozen_array(placed), rotation=frozen_array(rotation),
                      translation=frozen_array(translation))


def placed_as_is(mesh: Mesh) -> PlacedMesh:
    """The mesh in its own coordinates shifted to z >= 0 (no rotation, no
    centring): for slicing a model where it stands, e.g. in cross-checks."""
    translation = np.array([0.0, 0.0, -float(mesh.vertices[:, 2].min())])
    return PlacedMesh(mesh=mesh, vertices=frozen_array(mesh.vertices + translation),
                      rotation=frozen_array(np.eye(3)), translation=frozen_array(translation))


# ---------------------------------------------------------------------------
# layer plans

def uniform_plan(height_mm: float, layer_height_mm: float,
                 first_layer_height_mm: float, min_last_layer_mm: float | None = None,
                 max_layer_mm: float | None = None) -> LayerPlan:
    """First layer ``[0, first_layer_height_mm]``, then layers of
    ``layer_height_mm`` while their top stays at or below ``height_mm``.

    The remainder at the top is thinner than one layer. It is left unprinted,
    unless ``min_last_layer_mm`` is given and the remainder is at least that
    thick: then a thinner last layer ends exactly at the top (a 20 mm cube at
    0.32 mm stays 20 mm tall). A thinner remainder is added to the last layer
    when that keeps it within ``max_layer_mm``. A part thinner than the first
    layer gets one layer ``[0, height_mm]``.
    """
    for name, value in (("height_mm", height_mm), ("layer_height_mm", layer_height_mm),
                        ("first_layer_height_mm", first_layer_height_mm)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    tol = PLAN_HEIGHT_REL * max(1.0, height_mm)
    if first_layer_height_mm > height_mm + tol:
        return LayerPlan(layers=((0.0, float(height_mm)),), kind="uniform")
    count = int(math.floor((height_mm - first_layer_height_mm + tol) / layer_height_mm))
    tops = np.minimum(first_layer_height_mm + layer_height_mm * np.arange(count + 1), height_mm)
    bottoms = np.concatenate([[0.0], tops[:-1]])
    layers = tuple((float(b), float(t)) for b, t in zip(bottoms, tops))
    rest = height_mm - layers[-1][1]
    if min_last_layer_mm is not None and rest > tol and rest >= min_last_layer_mm - tol:
        layers = layers + ((layers[-1][1], float(height_mm)),)
    elif (max_layer_mm is not None and rest > tol and len(layers) > 1
          and height_mm - layers[-1][0] <= max_layer_mm + tol):
        layers = layers[:-1] + ((layers[-1][0], float(height_mm)),)
    return LayerPlan(layers=layers, kind="uniform")


def adaptive_plan(placed: PlacedMesh, printer: PrinterSettings,
                  slicer_settings: SlicerSettings = SlicerSettings()) -> LayerPlan:
    """The paper's AAD baseline: after the first layer, take from the bottom
    the thickest h in [min_layer_height_mm, max_layer_height_mm] (multiples of
    ``z_step_mm``, else of 0.01 mm) whose bottom and top cross-sections differ
    by at most ``adaptive_area_deviation`` (relative to the bottom area) or at
    most ``adaptive_area_threshold_mm2`` (absolute). The deviation is the area
    of the symmetric difference of the two sections, so a section that shifts
    sideways counts, not only one that grows. When no h passes, h_min is used.
    """
    height = placed.height_mm
    step = printer.z_step_mm if printer.z_step_mm > 0 else 0.01
    first = printer.first_layer_height_mm
    tol = PLAN_HEIGHT_REL * max(1.0, height)
    if first > height + tol:
        return LayerPlan(layers=((0.0, float(height)),), kind="adaptive")
    j_min = max(1, int(math.ceil(printer.min_layer_height_mm / step - Z_STEP_REL)))
    j_max = max(j_min, int(math.floor(printer.max_layer_height_mm / step + Z_STEP_REL)))
    n_grid = int(math.floor((height - first + tol) / step))
    if n_grid < j_min:
        return LayerPlan(layers=((0.0, float(first)),), kind="adaptive")
    # sections at every grid height, a hair inside the layer so that a flat
    # top or bottom facet on a boundary does not count as its own section
    grid = first + step * np.arange(n_grid + 1)
    delta = min(SECTION_OFFSET_MM, step * 0.01)
    topology = mesh_edges(placed.mesh.faces)
    below = _sections(placed, np.clip(grid - delta, delta, None), slicer_settings,
                      topology).regions
    above = _sections(placed, np.minimum(grid + delta, height - delta), slicer_settings,
                      topology).regions
    area_above = shapely.area(above)
    layers = [(0.0, float(first))]
    i = 0
    while i + j_min <= n_grid:
        js = np.arange(min(j_max, n_grid - i), j_min - 1, -1)
        dev = shapely.area(shapely.symmetric_difference(above[i], below[i + js]))
        ok = (dev <= slicer_settings.adaptive_area_deviation * area_above[i]) | \
             (dev <= slicer_settings.adaptive_area_threshold_mm2)
        j = int(js[np.argmax(ok)]) if ok.any() else j_min
        layers.append((float(grid[i]), float(grid[i + j])))
        i += j
    return LayerPlan(layers=tuple(layers), kind="adaptive")


def plan_for(placed: PlacedMesh, layer_height_mm: float, printer: PrinterSettings,
             slicer_settings: SlicerSettings) -> LayerPlan:
    """The plan the profile asks for: adaptive when ``slicer.adaptive``, else
    uniform at ``layer_height_mm``."""
    if slicer_settings.adaptive:
        return adaptive_plan(placed, printer, slicer_settings)
    return uniform_plan(placed.height_mm, layer_height_mm, printer.first_layer_height_mm,
                        min_last_layer_mm=printer.min_layer_height_mm,
                        max_layer_mm=printer.max_layer_height_mm)


# ---------------------------------------------------------------------------
# contours

def mesh_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of ``faces (s, 3) int``.

    Returns ``edges (E, 2) int64`` (vertex ids, low id first) and
    ``face_edges (s, 3) int64`` where column j is the edge ``v_j -> v_{j+1}``.
    """
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (s, 3), got {faces.shape}")
    a = faces.ravel()
    b = faces[:, [1, 2, 0]].ravel()
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = int(faces.max()) + 1 if len(faces) else 1
    codes, inverse = np.unique(lo * n + hi, return_inverse=True)
    edges = np.stack([codes // n, codes % n], axis=1)
    return edges, inverse.reshape(-1, 3).astype(np.int64)


@dataclass(frozen=True)
class _Loops:
    """Loops for many planes as indices into the crossing points:
    ``points[idx[offsets[i]:offsets[i+1]]]`` is loop i, cut by plane
    ``plane[i]``; ``closed[i]`` is False for an open chain. ``key`` gives
    points that are one mesh vertex the same key (None when no vertex lies
    on a plane), so repeated points are found by integer compare."""

    points: np.ndarray    # (N, 2) float64, bed XY of every crossing
    idx: np.ndarray       # (K,) int64 into points
    offsets: np.ndarray   # (L + 1,) int64
    plane: np.ndarray     # (L,) int64
    closed: np.ndarray    # (L,) bool
    key: np.ndarray | None = None   # (N,) int64


def _no_loops() -> _Loops:
    empty = np.zeros(0, dtype=np.int64)
    return _Loops(np.zeros((0, 2)), empty, np.zeros(1, dtype=np.int64), empty,
                  empty.astype(bool))


def _chain(vertices: np.ndarray, faces: np.ndarray, edges: np.ndarray,
           face_edges: np.ndarray, planes: np.ndarray) -> _Loops:
    """Cut the mesh by every plane in ``planes`` (sorted ascending) at once
    and chain the crossings into loops by the edges they lie on."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import depth_first_order

    z = vertices[:, 2]
    # vk[v] = number of planes at or below vertex v: v is above plane k
    # (z_v >= planes[k]) exactly when k < vk[v]. Everything below is
    # integer arithmetic on these indices.
    vk = np.searchsorted(planes, z, side="right")
    # --- nodes: (edge, plane) crossings, edge-major; node id of edge e at
    # plane k is node_base[e] + k
    ka, kb = vk[edges[:, 0]], vk[edges[:, 1]]
    k_lo = np.minimum(ka, kb)
    count = np.maximum(ka, kb) - k_lo
    edge_start = np.zeros(len(edges) + 1, dtype=np.int64)
    np.cumsum(count, out=edge_start[1:])
    n_nodes = int(edge_start[-1])
    if n_nodes == 0:
        return _no_loops()
    node_base = edge_start[:-1] - k_lo
    swap = ka > kb
    low_v = np.where(swap, edges[:, 1], edges[:, 0])
    high_v = np.where(swap, edges[:, 0], edges[:, 1])
    crossing = count > 0
    ends = np.concatenate([vertices[low_v[crossing]], vertices[high_v[crossing]],
                           node_base[crossing, None].astype(np.float64),
                           high_v[crossing, None].astype(np.float64)], axis=1)
    per_node = np.repeat(ends, count[crossing], axis=0)
    node_plane = np.arange(n_nodes) - per_node[:, 6].astype(np.int64)
    pz, qz = per_node[:, 2], per_node[:, 5]
    t = (planes[node_plane] - pz) / (qz - pz)
    node_xy = np.empty((n_nodes, 2))
    node_xy[:, 0] = per_node[:, 0] * (1.0 - t) + per_node[:, 3] * t   # t == 1 gives q exactly
    node_xy[:, 1] = per_node[:, 1] * (1.0 - t) + per_node[:, 4] * t
    on_vertex = t == 1.0
    key = None
    if on_vertex.any():  # crossing at a vertex: one key per (vertex, plane)
        key = np.arange(n_nodes, dtype=np.int64)
        vid = per_node[on_vertex, 7].astype(np.int64)
        key[on_vertex] = -1 - (vid * len(planes) + node_plane[on_vertex])
    del per_node, ends

    # --- segments: (facet, plane) pairs. Between the facet's lowest and
    # middle vertex index the above-pattern is constant (A), and between
    # middle and highest (B): two patterns per facet, no per-pair compare.
    fk = vk[faces]
    k_min = np.minimum(np.minimum(fk[:, 0], fk[:, 1]), fk[:, 2])
    k_max = np.maximum(np.maximum(fk[:, 0], fk[:, 1]), fk[:, 2])
    k_mid = fk[:, 0] + fk[:, 1] + fk[:, 2] - k_min - k_max
    weights = np.array([1, 2, 4], dtype=np.int64)
    pat_a = (fk >= k_mid[:, None]) @ weights
    pat_b = (fk == k_max[:, None]) @ weights
    rows = np.arange(len(faces))
    starts, stops = [], []
    for pattern, k0, k1 in ((pat_a, k_min, k_mid), (pat_b, k_mid, k_max)):
        n_pairs = k1 - k0
        use = n_pairs > 0
        e_from = face_edges[rows[use], _DOWN_EDGE[pattern[use]]]
        e_to = face_edges[rows[use], _UP_EDGE[pattern[use]]]
        reps = n_pairs[use]
        offs = np.cumsum(reps) - reps
        local = np.arange(int(reps.sum()))
        shift = np.repeat(np.stack([node_base[e_from] + k0[use] - offs,
                                    node_base[e_to] + k0[use] - offs], axis=1), reps, axis=0)
        starts.append(shift[:, 0] + local)
        stops.append(shift[:, 1] + local)
    start = np.concatenate(starts)
    end = np.concatenate(stops)

    # --- successor map. On a manifold, consistently wound mesh every node
    # starts one segment and ends one. Segments that share a start or an end
    # with another (mis-wound facets, non-manifold edges) are kept out of the
    # map and handed on as loose two-point chains, for the gap closer.
    starts_per_node = np.bincount(start, minlength=n_nodes)
    ends_per_node = np.bincount(end, minlength=n_nodes)
    clash = (starts_per_node[start] > 1) | (ends_per_node[end] > 1)
    loose = None
    if clash.any():
        loose = np.stack([start[clash], end[clash]], axis=1)
        start, end = start[~clash], end[~clash]
    nxt = np.full(n_nodes, -1, dtype=np.int64)
    nxt[start] = end
    src = np.flatnonzero(nxt >= 0)       # ascending: the rows of the CSR graph below

    has_next = nxt >= 0
    indeg = np.zeros(n_nodes, dtype=bool)
    indeg[nxt[src]] = True
    # Depth-first traversal (scipy, C) from a spine of virtual nodes: virtual
    # node i has two children, spine[i] and virtual node i+1, so every row is
    # short (scipy rescans a row each time it returns to it) and the spine
    # order is ours: open-chain heads (no predecessor) first, then every other
    # node. Each node has at most one successor, so each chain is emitted
    # whole, in order, from the first spine node that reaches it -- a loop
    # from any of its nodes, an open chain from its head.
    path_heads = np.flatnonzero(~indeg & has_next)  # (a node with neither is alone: skipped)
    spine = np.concatenate([path_heads, np.flatnonzero(indeg)])
    n_spine = len(spine)
    virtual = n_nodes + np.arange(n_spine)
    children = np.stack([spine, virtual + 1], axis=1).ravel()[:-1]
    indptr = np.zeros(n_nodes + n_spine + 1, dtype=np.int64)
    np.cumsum(has_next, out=indptr[1:n_nodes + 1])
    indptr[n_nodes + 1:] = indptr[n_nodes] + np.minimum(2 * np.arange(1, n_spine + 1),
                                                        2 * n_spine - 1)
    total = n_nodes + n_spine
    rooted = csr_matrix((np.ones(len(src) + len(children), dtype=np.int8),
                         np.concatenate([nxt[src], children]), indptr), shape=(total, total))
    visit = depth_first_order(rooted, n_nodes, directed=True,
                              return_predecessors=False).astype(np.int64)
    real = visit < n_nodes
    heads_at = np.flatnonzero(real[1:] & ~real[:-1]) + 1
    is_head = np.zeros(len(visit), dtype=bool)
    is_head[heads_at] = True
    order = visit[real]
    starts = np.flatnonzero(is_head[real])
    first_nodes = order[starts]
    offsets = np.append(starts, len(order))
    plane = node_plane[first_nodes]
    closed = indeg[first_nodes]
    if loose is not None:
        order = np.concatenate([order, loose.ravel()])
        offsets = np.concatenate([offsets, offsets[-1] + 2 * np.arange(1, len(loose) + 1)])
        plane = np.concatenate([plane, node_plane[loose[:, 0]]])
        closed = np.concatenate([closed, np.zeros(len(loose), dtype=bool)])
    return _Loops(points=node_xy, idx=order, offsets=offsets, plane=plane, closed=closed,
                  key=key)


def _close_open_chains(loops: _Loops, gap_mm: float, gap_ratio: float, n_planes: int
                       ) -> tuple[_Loops, np.ndarray, np.ndarray, dict[int, list[np.ndarray]]]:
    """Join open chains of a plane end to start (either way round) while the
    gap is at most ``max(gap_mm, gap_ratio * chain length)``, greedily by the
    nearest end; a chain is closed on itself under the same rule. Returns the
    loops with the closed chains appended and every open chain removed,
    per-plane counts of chains closed and dropped, and per plane the joined
    chains that stayed open (point indices, run the way most of their length's
    facets wind)."""
    closed_count = np.zeros(n_planes, dtype=np.int64)
    dropped_count = np.zeros(n_planes, dtype=np.int64)
    dropped: dict[int, list[np.ndarray]] = {}
    open_ids = np.flatnonzero(~loops.closed)
    if len(open_ids) == 0:
        return loops, closed_count, dropped_count, dropped
    pts = loops.points

    def length(chain: np.ndarray) -> float:
        return float(np.hypot(*np.diff(pts[chain], axis=0).T).sum()) if len(chain) > 1 else 0.0

    new_chains, new_plane = [], []
    by_plane: dict[int, list[np.ndarray]] = {}
    for i in open_ids:
        by_plane.setdefault(int(loops.plane[i]),
                            []).append(loops.idx[loops.offsets[i]:loops.offsets[i + 1]])
    for plane, chains in by_plane.items():
        n = len(chains)
        heads = pts[[c[0] for c in chains]]
        tails = pts[[c[-1] for c in chains]]
        lengths = np.array([length(c) for c in chains])
        alive = np.ones(n, dtype=bool)
        for i in range(n):
            if not alive[i]:
                continue
            alive[i] = False
            cur, cur_len, pieces = [chains[i]], lengths[i], 1
            agree = lengths[i]      # length run along the facets' winding, minus against
            first_point, end = heads[i], tails[i]
            while True:
                own_gap = float(np.hypot(*(first_point - end)))
                best, best_gap, best_rev = -1, own_gap, False
                if alive.any():
                    cand = np.flatnonzero(alive)
                    to_head = np.hypot(*(heads[cand] - end).T)
                    to_tail = np.hypot(*(tails[cand] - end).T)
                    j_h, j_t = int(np.argmin(to_head)), int(np.argmin(to_tail))
                    if to_head[j_h] <= to_tail[j_t]:
                        gap, j, rev = float(to_head[j_h]), int(cand[j_h]), False
                    else:
                        gap, j, rev = float(to_tail[j_t]), int(cand[j_t]), True
                    if gap < best_gap:
                        best, best_gap, best_rev = j, gap, rev
                if best >= 0 and best_gap <= max(gap_mm, gap_ratio * (cur_len + lengths[best])):
                    alive[best] = False
                    cur.append(chains[best][::-1] if best_rev else chains[best])
                    agree += -lengths[best] if best_rev else lengths[best]
                    end = heads[best] if best_rev else tails[best]
                    cur_len += lengths[best] + best_gap
                    pieces += 1
                    continue
                chain = np.concatenate(cur)
                # pieces that meet at a shared crossing repeat it: keep one
                chain = chain[np.r_[True, chain[1:] != chain[:-1]]]
                if len(chain) > 1 and chain[0] == chain[-1]:
                    chain = chain[:-1]
                if agree < 0:       # run it the way most of its length's facets wind
                    chain = chain[::-1]
                if own_gap <= max(gap_mm, gap_ratio * cur_len) and len(chain) >= 3:
                    new_chains.append(chain)
                    new_plane.append(plane)
                    closed_count[plane] += pieces
                else:
                    dropped_count[plane] += pieces
                    dropped.setdefault(plane, []).append(chain)
                break
    keep = np.flatnonzero(loops.closed)
    lens = np.diff(loops.offsets)[keep]
    parts = [_gather_ranges(loops.idx, loops.offsets[keep], lens)] + new_chains
    all_lens = np.concatenate([lens, np.array([len(c) for c in new_chains], dtype=np.int64)])
    offsets = np.zeros(len(all_lens) + 1, dtype=np.int64)
    np.cumsum(all_lens, out=offsets[1:])
    plane = np.concatenate([loops.plane[keep], np.array(new_plane, dtype=np.int64)])
    merged = _Loops(points=pts, idx=np.concatenate(parts).astype(np.int64), offsets=offsets,
                    plane=plane, closed=np.ones(len(plane), dtype=bool), key=loops.key)
    return merged, closed_count, dropped_count, dropped


def _gather_ranges(values: np.ndarray, starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenate ``values[starts[i]:starts[i]+lens[i]]`` for all i."""
    total = int(lens.sum())
    if total == 0:
        return values[:0]
    base = np.repeat(starts - (np.cumsum(lens) - lens), lens)
    return values[base + np.arange(total)]


def winding_number(segments: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number ``(q,)`` of directed segments ``(m, 2, 2)``
    about ``points (q, 2)``: the signed angle each segment subtends, summed, over
    2 pi. Inside a closed counter-clockwise loop it is 1, outside 0; a gap in
    the loop lowers it only by the angle the gap subtends, so it still tells
    inside from outside beside a hole."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(points))
    step = max(1, 2_000_000 // max(1, len(segments)))
    for lo in range(0, len(points), step):
        p = points[lo:lo + step, None, :]
        u = segments[None, :, 0, :] - p
        v = segments[None, :, 1, :] - p
        cross = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
        dot = (u * v).sum(axis=-1)
        out[lo:lo + step] = np.arctan2(cross, dot).sum(axis=1) / (2.0 * np.pi)
    return out


def winding_section(loops: list[np.ndarray], chains: list[np.ndarray], min_area_mm2: float,
                    grid_mm: float = SlicerSettings().precision_grid_mm) -> shapely.MultiPolygon:
    """The section bounded by closed ``loops`` and open ``chains`` (``(p, 2)``
    points each, run the way their facets wind: solid on the left): the cells
    of the arrangement of the loops, the chains, a connector from each chain
    end to its nearest other ends and their convex hull, kept where the
    winding number (:func:`winding_number`) of the loops and chains is above
    1/2.

    The connectors only cut the plane into cells (they close a chain across
    the hole it runs into, as a cap would); whether a cell is solid is the
    facets' own say, so a wrong connector costs nothing but an extra edge."""
    pieces = [np.stack([c, np.roll(c, -1, axis=0)], axis=1) for c in loops if len(c) > 2]
    pieces += [np.stack([c[:-1], c[1:]], axis=1) for c in chains if len(c) > 1]
    if not pieces:
        return _EMPTY
    segments = np.concatenate(pieces)
    lines = [segments]
    if chains:
        from scipy.spatial import cKDTree

        # each chain closed on itself, and every chain end joined to the nearest
        # few other ends: enough edges that every gap is bridged by some connector
        ends = np.array([p for c in chains for p in (c[0], c[-1])])
        lines.append(np.stack([ends[1::2], ends[0::2]], axis=1))
        k = min(_WINDING_NEIGHBOURS + 1, len(ends))
        if k > 1:
            _, near = cKDTree(ends).query(ends, k=k)
            near = near.reshape(len(ends), -1)[:, 1:]
            lines.append(np.stack([np.repeat(ends, near.shape[1], axis=0),
                                   ends[near.ravel()]], axis=1))
    every = np.concatenate(lines)
    keep = np.hypot(*(every[:, 1] - every[:, 0]).T) > 0
    strings = list(shapely.linestrings(every[keep]))
    hull = shapely.convex_hull(shapely.multipoints(every.reshape(-1, 2)))
    if hull.geom_type == "Polygon":
        strings.append(hull.exterior)
    try:
        noded = shapely.node(shapely.MultiLineString(strings))
    except shapely.errors.GEOSException:
        # near-coincident lines: noded on the precision grid (snap-rounding converges)
        noded = shapely.union_all(strings, grid_size=grid_mm)
    cells = shapely.get_parts(shapely.polygonize(shapely.get_parts(noded)))
    if len(cells) == 0:
        return _EMPTY
    cells = cells[shapely.area(cells) > 0]
    inside = winding_number(segments, shapely.get_coordinates(
        shapely.point_on_surface(cells))) > 0.5
    # the cells tile the plane: their union is a coverage union (no overlay)
    region = as_multipolygon(shapely.make_valid(shapely.coverage_union_all(cells[inside])), None) \
        if inside.any() else _EMPTY
    smallest = max(min_area_mm2, ZERO_AREA_MM2)
    parts = []
    for g in region.geoms:
        if g.area < smallest:
            continue
        # the cells' union can leave specks of holes (1e-28 mm^2) where cells meet
        holes = [r for r in g.interiors if shapely.Polygon(r).area >= smallest]
        parts.append(g if len(holes) == len(g.interiors) else shapely.Polygon(g.exterior, holes))
    return shapely.MultiPolygon(parts) if parts else _EMPTY


@dataclass(frozen=True)
class _Sections:
    regions: np.ndarray         # (n_planes,) object: shapely MultiPolygon
    closed_by_gap: np.ndarray   # (n_planes,) int: open chains closed
    dropped_open: np.ndarray    # (n_planes,) int: open chains dropped
    dropped_tiny: np.ndarray    # (n_planes,) int: loops below min_loop_area_mm2
    repaired: np.ndarray        # (n_planes,) int: 1 where the layer was made valid
    by_winding: np.ndarray      # (n_planes,) int: 1 where the winding number decided it


def cross_sections(placed: PlacedMesh, heights_mm, settings: SlicerSettings = SlicerSettings()
                   ) -> np.ndarray:
    """Cross-sections of the placed mesh at ``heights_mm (n,)`` as an
    ``(n,) object`` array of shapely MultiPolygons (bed XY, mm). A plane
    through a vertex takes the section just below it."""
    return _sections(placed, heights_mm, settings).regions


def _sections(placed: PlacedMesh, heights_mm, settings: SlicerSettings,
              topology: tuple[np.ndarray, np.ndarray] | None = None) -> _Sections:
    heights = np.asarray(heights_mm, dtype=np.float64).ravel()
    n = len(heights)
    zeros = np.zeros(n, dtype=np.int64)
    if n == 0:
        return _Sections(np.empty(0, dtype=object), zeros, zeros, zeros, zeros, zeros)
    if not np.isfinite(heights).all():
        raise ValueError("heights_mm must be finite")
    sort = np.argsort(heights, kind="stable")
    planes = heights[sort]
    faces = placed.mesh.faces
    edges, face_edges = topology if topology is not None else mesh_edges(faces)
    loops = _chain(placed.vertices, faces, edges, face_edges, planes)
    loops, closed_gap, dropped_open, dropped = _close_open_chains(
        loops, settings.gap_close_mm, settings.gap_close_ratio, n)
    regions, dropped_tiny, repaired = _build_regions(loops, n, settings.min_loop_area_mm2)
    by_winding = np.zeros(n, dtype=np.int64)
    for k, chains in dropped.items():
        # chains that cannot be closed (an open, non-manifold scan): the section is
        # decided by the winding number of the plane's loops and those chains
        ids = np.flatnonzero(loops.plane == k)
        closed = [loops.points[loops.idx[loops.offsets[i]:loops.offsets[i + 1]]] for i in ids]
        region = winding_section(closed, [loops.points[c] for c in chains],
                                 settings.min_loop_area_mm2, settings.precision_grid_mm)
        regions[k] = region
        by_winding[k] = 1
    regions = snap_regions(regions, settings.precision_grid_mm)
    unsort = np.empty(n, dtype=np.int64)
    unsort[sort] = np.arange(n)
    return _Sections(regions[unsort], closed_gap[unsort], dropped_open[unsort],
                     dropped_tiny[unsort], repaired[unsort], by_winding[unsort])


def _build_regions(loops: _Loops, n_planes: int, min_area_mm2: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed loops -> one MultiPolygon per plane (nesting by containment,
    shells CCW, holes CW). Returns (regions, tiny loops dropped, repaired).

    The coordinates are gathered once into one ring per loop; everything
    after works on the ring geometries (areas, orientation, bounds, reversal
    and regrouping are shapely array operations)."""
    out = np.full(n_planes, _EMPTY, dtype=object)
    dropped_tiny = np.zeros(n_planes, dtype=np.int64)
    repaired = np.zeros(n_planes, dtype=np.int64)
    idx, offsets, plane = loops.idx, loops.offsets, loops.plane
    if len(plane) == 0:
        return out, dropped_tiny, repaired
    lens = np.diff(offsets)
    if loops.key is not None:
        # a vertex on a cut plane gives zero-length segments: drop repeated
        # consecutive points (wrapping round each loop) by integer key
        k = loops.key[idx]
        prev = np.arange(len(idx)) - 1
        prev[offsets[:-1]] = offsets[1:] - 1
        keep = k != k[prev]
        keep[offsets[:-1][lens == 1]] = True
        if not keep.all():
            loop_of = np.repeat(np.arange(len(lens)), lens)
            idx, loop_of = idx[keep], loop_of[keep]
            lens = np.bincount(loop_of, minlength=len(lens))
            offsets = np.zeros(len(lens) + 1, dtype=np.int64)
            np.cumsum(lens, out=offsets[1:])
    if (lens < 3).any():           # a point or a doubled segment: no area
        ok = lens >= 3
        idx = _gather_ranges(idx, offsets[:-1][ok], lens[ok])
        lens, plane = lens[ok], plane[ok]
        offsets = np.zeros(len(lens) + 1, dtype=np.int64)
        np.cumsum(lens, out=offsets[1:])
    if len(lens) == 0:
        return out, dropped_tiny, repaired
    xy = loops.points[idx]
    rings = shapely.linearrings(xy, indices=np.repeat(np.arange(len(lens)), lens))
    simple = shapely.polygons(rings)
    area = shapely.area(simple)
    good = area >= max(min_area_mm2, ZERO_AREA_MM2)
    np.add.at(dropped_tiny, plane[~good], 1)
    ids = np.flatnonzero(good)
    if len(ids) == 0:
        return out, dropped_tiny, repaired
    ids = ids[np.argsort(plane[ids], kind="stable")]
    plane, rings, simple, area = plane[ids], rings[ids], simple[ids], area[ids]
    ccw = shapely.is_ccw(rings)
    first = xy[offsets[:-1][ids]]
    n_loops = len(ids)

    # --- nesting by containment, only between loops of the same plane
    depth = np.zeros(n_loops, dtype=np.int64)
    parent = np.full(n_loops, -1, dtype=np.int64)
    if n_loops > 1 and (plane[1:] == plane[:-1]).any():
        # candidates: loop j's bounding box holds loop i's first point, in
        # the same plane -- planes are kept apart by shifting them along x
        box = shapely.bounds(rings)
        px, py = first[:, 0], first[:, 1]
        width = float(box[:, 2].max() - box[:, 0].min()) + 1.0
        shift = (plane - plane[0]) * width
        tree = shapely.STRtree(shapely.box(box[:, 0] + shift, box[:, 1],
                                           box[:, 2] + shift, box[:, 3]))
        i, j = tree.query(shapely.points(px + shift, py), predicate="intersects")
        sel = (plane[i] == plane[j]) & (area[j] > area[i])
        i, j = i[sel], j[sel]
        if len(i):
            inside = shapely.contains_xy(simple[j], px[i], py[i])
            i, j = i[inside], j[inside]
        if len(i):
            depth = np.bincount(i, minlength=n_loops)
            order = np.lexsort((area[j], i))
            i, j = i[order], j[order]
            head = np.r_[True, i[1:] != i[:-1]]
            parent[i[head]] = j[head]
    is_hole = depth % 2 == 1
    # --- orientation fixed (shells CCW, holes CW); rings grouped by polygon,
    # the shell first, then its holes
    flip = np.flatnonzero(ccw == is_hole)
    if len(flip):
        rings[flip] = shapely.reverse(rings[flip])
    shell_ids = np.flatnonzero(~is_hole)
    poly_of = np.full(n_loops, -1, dtype=np.int64)
    poly_of[shell_ids] = np.arange(len(shell_ids))
    poly_of[is_hole] = poly_of[parent[is_hole]]
    ring_order = np.lexsort((is_hole, poly_of))
    polys = shapely.polygons(rings[ring_order], indices=poly_of[ring_order])
    poly_plane = plane[shell_ids]
    shapely.multipolygons(polys, indices=poly_plane, out=out)
    # self-intersecting meshes (a teapot's spout through its body) give
    # crossing loops or overlapping shells: such a layer becomes the union
    # of its valid parts
    bad = np.flatnonzero(~shapely.is_valid(out))
    for b in bad:
        out[b] = as_multipolygon(shapely.union_all(
            polygon_parts(shapely.make_valid(shapely.get_parts(out[b])))), None)
        repaired[b] = 1
    return out, dropped_tiny, repaired


def slice_mesh(placed: PlacedMesh, plan: LayerPlan,
               settings: SlicerSettings = SlicerSettings()) -> SlicedModel:
    """Cut every layer of ``plan`` at its mid-height: one shapely
    ``MultiPolygon`` per layer in bed XY (mm), shells CCW, holes CW."""
    if len(plan.layers) == 0:
        return SlicedModel(placed=placed, plan=plan, layers=(), warnings=())
    bounds = np.asarray(plan.layers, dtype=np.float64).reshape(-1, 2)
    cuts = (bounds[:, 0] + bounds[:, 1]) / 2.0
    sec = _sections(placed, cuts, settings)
    layers = tuple(
        SliceLayer(index=i, z_bottom_mm=float(bounds[i, 0]), z_top_mm=float(bounds[i, 1]),
                   z_cut_mm=float(cuts[i]), region=sec.regions[i],
                   open_chains_closed=int(sec.closed_by_gap[i]),
                   open_chains_dropped=int(sec.dropped_open[i]))
        for i in range(len(cuts)))
    warnings = []
    name = placed.mesh.name
    lost = sec.dropped_open * (1 - sec.by_winding)
    if sec.by_winding.any():
        warnings.append(
            f"{name}: {int((sec.dropped_open * sec.by_winding).sum())} open contour chains "
            f"could not be closed (gap above slicer.gap_close_mm = {settings.gap_close_mm:g} mm "
            f"and slicer.gap_close_ratio = {settings.gap_close_ratio:g} of their length) in "
            f"{int(sec.by_winding.sum())} layers (an open or non-manifold mesh); those layers' "
            f"sections were decided by the facets' winding number")
    if lost.any():
        warnings.append(
            f"{name}: {int(lost.sum())} open contour chains could not be closed "
            f"(gap above slicer.gap_close_mm = {settings.gap_close_mm:g} mm and "
            f"slicer.gap_close_ratio = {settings.gap_close_ratio:g} of their length) and were dropped "
            f"in {int((lost > 0).sum())} layers")
    if sec.closed_by_gap.any():
        warnings.append(
            f"{name}: {int(sec.closed_by_gap.sum())} open contour chains were closed across a "
            f"gap of at most slicer.gap_close_mm = {settings.gap_close_mm:g} mm or "
            f"slicer.gap_close_ratio = {settings.gap_close_ratio:g} of their length in "
            f"{int((sec.closed_by_gap > 0).sum())} layers")
    if sec.dropped_tiny.any():
        warnings.append(
            f"{name}: {int(sec.dropped_tiny.sum())} loops smaller than "
            f"slicer.min_loop_area_mm2 = {settings.min_loop_area_mm2:g} mm^2 dropped")
    if sec.repaired.any():
        warnings.append(f"{name}: {int(sec.repaired.sum())} layers had crossing or overlapping "
                        f"loops (self-intersecting mesh) and were replaced by their union")
    return SlicedModel(placed=placed, plan=plan, layers=layers, warnings=tuple(warnings))


# ---------------------------------------------------------------------------
# measured volume error

_MEASURE_CHUNK_PLANES = 256     # cross-sections made and compared at once


def measure_volume_error(placed: PlacedMesh, sliced: SlicedModel, samples: int = 2,
                         settings: SlicerSettings | None = None) -> float:
    """The volume (mm^3) between the printed stack of layer prisms and the mesh.

    Each layer's region is compared with the true cross-sections at
    ``samples`` heights inside the layer (rounded up to even: Gauss-Radau heights
    on either side of the cut, :func:`measure_samples`); the symmetric-difference
    areas are integrated over z with the rule's weights. The band between the top
    of the last layer and the top of the part, which is not printed, counts in
    full.

    The sections are made and compared a chunk of layers at a time (a bounded
    working set instead of every sample's crossings at once), and each
    symmetric difference is an overlay in floating precision on the same
    on-grid coordinates (GEOS's snap-rounding on the grid costs ~4x); where
    GEOS fails in floating precision, that pair is overlaid on the grid.
    """
    settings = settings or SlicerSettings()
    z, w, printed = measure_samples(placed, sliced, samples)
    if not len(z):
        return 0.0
    topology = mesh_edges(placed.mesh.faces)
    total = 0.0
    for lo in range(0, len(z), _MEASURE_CHUNK_PLANES):
        hi = min(lo + _MEASURE_CHUNK_PLANES, len(z))
        truth = _sections(placed, z[lo:hi], settings, topology).regions
        total += float((symmetric_difference_areas(printed[lo:hi], truth) * w[lo:hi]).sum())
    return total


def radau_rule(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Radau quadrature on [0, 1] with its fixed node at 0 and ``k`` free
    nodes: (nodes (k,), weights (k,)) of the free ones. With the fixed node's term
    left out it integrates exactly every polynomial of degree <= 2k that is 0 at 0.

    The free nodes are the roots of (P_k + P_{k+1}) / (1 + t) on [-1, 1] (Legendre
    P), weights (1 - t) / ((k + 1)^2 P_k(t)^2), mapped to [0, 1]."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    from numpy.polynomial import legendre

    series = np.zeros(k + 2)
    series[k] = series[k + 1] = 1.0
    quotient, _ = legendre.legdiv(series, legendre.poly2leg([1.0, 1.0]))
    t = np.sort(legendre.legroots(quotient).real)
    p_k = legendre.legval(t, np.eye(k + 1)[k])
    weights = (1.0 - t) / ((k + 1) ** 2 * p_k ** 2)
    return (t + 1.0) / 2.0, weights / 2.0


def measure_samples(placed: PlacedMesh, sliced: SlicedModel, samples: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where :func:`measure_volume_error` compares: the heights ``z (n,)`` mm, each
    one's weight ``w (n,)`` mm and the printed region there ``(n,) object``.

    A layer's symmetric difference with the true section is 0 at its cut height
    (its region is the section there) and grows on either side of it, smoothly
    but with a kink at the cut: each of the two half-layers gets ``ceil(samples /
    2)`` heights of the Gauss-Radau rule whose fixed node is the cut
    (:func:`radau_rule`; its term is 0), exact where the difference grows as a
    polynomial of degree up to 2 * ceil(samples / 2) from the cut. The unprinted
    band above the last layer (compared with nothing, no kink) gets as many
    midpoints of equal sub-intervals."""
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    per_half = -(-samples // 2)
    nodes, node_w = radau_rule(per_half)
    regions, heights, weights = [], [], []
    for layer in sliced.layers:
        below, above = layer.z_cut_mm - layer.z_bottom_mm, layer.z_top_mm - layer.z_cut_mm
        heights += [layer.z_cut_mm - nodes * below, layer.z_cut_mm + nodes * above]
        weights += [node_w * below, node_w * above]
        regions.extend([layer.region] * (2 * per_half))
    top = sliced.layers[-1].z_top_mm if sliced.layers else 0.0
    gap = placed.height_mm - top
    if gap > ZERO_LENGTH_MM:
        frac = (np.arange(2 * per_half) + 0.5) / (2 * per_half)
        heights.append(top + frac * gap)
        weights.append(np.full(2 * per_half, gap / (2 * per_half)))
        regions.extend([_EMPTY] * (2 * per_half))
    if not heights:
        return np.zeros(0), np.zeros(0), np.empty(0, dtype=object)
    return np.concatenate(heights), np.concatenate(weights), np.array(regions, dtype=object)


def symmetric_difference_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``area(a[i] symmetric-difference b[i])`` of valid (multi)polygons
    ``a, b (n,) object`` -> ``(n,) float`` (mm^2), the overlays in floating
    precision (each geometry's precision grid dropped, its coordinates kept);
    a pair GEOS cannot overlay so is done on the geometries' own grid."""
    a = np.asarray(a, dtype=object)
    b = np.asarray(b, dtype=object)
    fa = shapely.set_precision(a, 0.0, mode="pointwise")
    fb = shapely.set_precision(b, 0.0, mode="pointwise")
    try:
        return shapely.area(shapely.symmetric_difference(fa, fb))
    except shapely.errors.GEOSException:
        out = np.empty(len(a))
        for i in range(len(a)):
            try:
                out[i] = shapely.symmetric_difference(fa[i], fb[i]).area
            except shapely.errors.GEOSException:
                out[i] = shapely.symmetric_difference(a[i], b[i]).area
        return out
