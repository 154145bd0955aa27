"""Slicer stage: placement, layer plans, contours, measured volume error.

Data in: a :class:`gcode.types.Mesh` and a build direction (model coordinates).
Data out: :class:`PlacedMesh` (bed coordinates), :class:`LayerPlan` (layers as
``(z_bottom_mm, z_top_mm)``) and :class:`SlicedModel` (one shapely
``MultiPolygon`` per layer, cut at the layer's mid-height).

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
3. ``next[start_node] = end_node`` is a successor map; weakly connected
   components (scipy, C) separate loops and open chains, and one depth-first
   traversal from a virtual root attached to one head per component emits all
   loops in chain order.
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
from gcode.settings import PrinterSettings, SlicerSettings
from gcode.types import LayerPlan, Mesh, PlacedMesh, SliceLayer, SlicedModel, frozen_array

# Up / down crossing edge (local edge j = v_j -> v_{j+1}) for the "above"
# pattern a0 + 2 a1 + 4 a2 of a facet's three vertices. Up: below -> above.
_UP_EDGE = np.array([-1, 2, 0, 2, 1, 1, 0, -1], dtype=np.int64)
_DOWN_EDGE = np.array([-1, 0, 1, 1, 2, 0, 2, -1], dtype=np.int64)

_EMPTY = shapely.MultiPolygon()
_FIT_EPS_MM = 1e-6


# ---------------------------------------------------------------------------
# placement

def rotation_to_z(direction) -> np.ndarray:
    """The minimal rotation ``(3, 3)`` taking unit vector ``direction`` to +Z."""
    d = _unit(direction)
    z = np.array([0.0, 0.0, 1.0])
    c = float(d @ z)
    axis = np.cross(d, z)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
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
    if n < 1e-12:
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
    if ex[0] <= bed_x + _FIT_EPS_MM and ey[0] <= bed_y + _FIT_EPS_MM:
        return 0.0
    edges = np.diff(hull, axis=0)
    edge_angles = -np.arctan2(edges[:, 1], edges[:, 0])
    candidates = np.concatenate([edge_angles, edge_angles + np.pi / 2,
                                 np.deg2rad(np.arange(-90.0, 90.0, 0.5))])
    candidates = (candidates + np.pi / 2) % np.pi - np.pi / 2  # footprint has period pi
    ex, ey = extents(candidates)
    ok = (ex <= bed_x + _FIT_EPS_MM) & (ey <= bed_y + _FIT_EPS_MM)
    if not ok.any():
        return None
    fitting = candidates[ok]
    return float(fitting[np.argmin(np.abs(fitting))])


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
    if height > printer.max_z_mm + _FIT_EPS_MM:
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

def _snap(value: float, step: float) -> float:
    return round(value / step) * step if step > 0 else value


def uniform_plan(height_mm: float, layer_height_mm: float,
                 first_layer_height_mm: float) -> LayerPlan:
    """First layer ``[0, first_layer_height_mm]``, then layers of
    ``layer_height_mm`` while their top stays at or below ``height_mm``.

    The unprinted remainder at the top is thinner than one layer. A part
    thinner than the first layer gets one layer ``[0, height_mm]``.
    """
    for name, value in (("height_mm", height_mm), ("layer_height_mm", layer_height_mm),
                        ("first_layer_height_mm", first_layer_height_mm)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    tol = 1e-9 * max(1.0, height_mm)
    if first_layer_height_mm > height_mm + tol:
        return LayerPlan(layers=((0.0, float(height_mm)),), kind="uniform")
    count = int(math.floor((height_mm - first_layer_height_mm + tol) / layer_height_mm))
    tops = np.minimum(first_layer_height_mm + layer_height_mm * np.arange(count + 1), height_mm)
    bottoms = np.concatenate([[0.0], tops[:-1]])
    layers = tuple((float(b), float(t)) for b, t in zip(bottoms, tops))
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
    tol = 1e-9 * max(1.0, height)
    if first > height + tol:
        return LayerPlan(layers=((0.0, float(height)),), kind="adaptive")
    j_min = max(1, int(math.ceil(printer.min_layer_height_mm / step - 1e-9)))
    j_max = max(j_min, int(math.floor(printer.max_layer_height_mm / step + 1e-9)))
    n_grid = int(math.floor((height - first + tol) / step))
    if n_grid < j_min:
        return LayerPlan(layers=((0.0, float(first)),), kind="adaptive")
    # sections at every grid height, a hair inside the layer so that a flat
    # top or bottom facet on a boundary does not count as its own section
    grid = first + step * np.arange(n_grid + 1)
    delta = min(1e-3, step * 0.01)
    below = _sections(placed, np.clip(grid - delta, delta, None), slicer_settings).regions
    above = _sections(placed, np.minimum(grid + delta, height - delta), slicer_settings).regions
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
    return uniform_plan(placed.height_mm, layer_height_mm, printer.first_layer_height_mm)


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
    from scipy.sparse.csgraph import connected_components, depth_first_order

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

    # --- successor map; keep it injective on non-manifold / mis-wound input
    nxt = np.full(n_nodes, -1, dtype=np.int64)
    nxt[start] = end
    src = np.flatnonzero(nxt >= 0)
    indeg = np.bincount(nxt[src], minlength=n_nodes)
    if (indeg > 1).any():
        order = np.argsort(nxt[src], kind="stable")
        tgt = nxt[src][order]
        dup = np.r_[False, tgt[1:] == tgt[:-1]]
        nxt[src[order[dup]]] = -1
        src = np.flatnonzero(nxt >= 0)
        indeg = np.bincount(nxt[src], minlength=n_nodes)

    has_next = nxt >= 0
    indptr = np.zeros(n_nodes + 2, dtype=np.int64)
    np.cumsum(has_next, out=indptr[1:n_nodes + 1])
    graph = csr_matrix((np.ones(len(src), dtype=np.int8), nxt[src], indptr[:n_nodes + 1]),
                       shape=(n_nodes, n_nodes))
    n_comp, label = connected_components(graph, directed=True, connection="weak")
    # one head per component: the chain's first node for an open chain,
    # the lowest node id for a loop (labels are numbered in order of first node)
    head = np.full(n_comp, -1, dtype=np.int64)
    seen = np.r_[True, label[1:] > np.maximum.accumulate(label)[:-1]]
    firsts = np.flatnonzero(seen)
    if len(firsts) == n_comp and (label[firsts] == np.arange(n_comp)).all():
        head[label[firsts]] = firsts
    else:  # pragma: no cover - scipy numbering changed; fall back to a sort
        _, first_idx = np.unique(label, return_index=True)
        head[:] = first_idx
    path_heads = np.flatnonzero(indeg == 0)
    is_open = np.zeros(n_comp, dtype=bool)
    is_open[label[path_heads]] = True
    head[label[path_heads]] = path_heads

    # depth-first from a virtual root over the heads emits every component
    # whole and in chain order (each node has at most one successor)
    root = n_nodes
    indptr[n_nodes + 1] = indptr[n_nodes] + n_comp
    rooted = csr_matrix((np.ones(len(src) + n_comp, dtype=np.int8),
                         np.concatenate([nxt[src], head]), indptr),
                        shape=(n_nodes + 1, n_nodes + 1))
    order = depth_first_order(rooted, root, directed=True, return_predecessors=False)[1:]
    is_head = np.zeros(n_nodes, dtype=bool)
    is_head[head] = True
    starts = np.flatnonzero(is_head[order])
    offsets = np.append(starts, len(order)).astype(np.int64)
    first_nodes = order[starts]
    return _Loops(points=node_xy, idx=order.astype(np.int64), offsets=offsets,
                  plane=node_plane[first_nodes], closed=~is_open[label[first_nodes]], key=key)


def _close_open_chains(loops: _Loops, gap_mm: float, gap_ratio: float, n_planes: int
                       ) -> tuple[_Loops, np.ndarray, np.ndarray]:
    """Join open chains of a plane end to start (either way round) while the
    gap is at most ``max(gap_mm, gap_ratio * chain length)``, greedily by the
    nearest end; a chain is closed on itself under the same rule. Returns the
    loops with the closed chains appended and every open chain removed, and
    per-plane counts of chains closed and dropped."""
    closed_count = np.zeros(n_planes, dtype=np.int64)
    dropped_count = np.zeros(n_planes, dtype=np.int64)
    open_ids = np.flatnonzero(~loops.closed)
    if len(open_ids) == 0:
        return loops, closed_count, dropped_count
    pts = loops.points

    def length(chain: np.ndarray) -> float:
        return float(np.hypot(*np.diff(pts[chain], axis=0).T).sum()) if len(chain) > 1 else 0.0

    new_chains, new_plane = [], []
    by_plane: dict[int, list[np.ndarray]] = {}
    for i in open_ids:
        by_plane.setdefault(int(loops.plane[i]),
                            []).append(loops.idx[loops.offsets[i]:loops.offsets[i + 1]])
    for plane, chains in by_plane.items():
        pool = [(c, length(c)) for c in chains]
        while pool:
            cur, cur_len = pool.pop(0)
            pieces = 1
            while True:
                end = pts[cur[-1]]
                own_gap = float(np.hypot(*(pts[cur[0]] - end)))
                best, best_gap, best_rev = -1, own_gap, False
                for j, (other, _) in enumerate(pool):
                    for rev, point in ((False, other[0]), (True, other[-1])):
                        gap = float(np.hypot(*(pts[point] - end)))
                        if gap < best_gap:
                            best, best_gap, best_rev = j, gap, rev
                if best >= 0 and best_gap <= max(gap_mm, gap_ratio * (cur_len + pool[best][1])):
                    other, other_len = pool.pop(best)
                    cur = np.concatenate([cur, other[::-1] if best_rev else other])
                    cur_len += other_len + best_gap
                    pieces += 1
                    continue
                if own_gap <= max(gap_mm, gap_ratio * cur_len) and len(cur) >= 3:
                    new_chains.append(cur)
                    new_plane.append(plane)
                    closed_count[plane] += pieces
                else:
                    dropped_count[plane] += pieces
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
    return merged, closed_count, dropped_count


def _gather_ranges(values: np.ndarray, starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenate ``values[starts[i]:starts[i]+lens[i]]`` for all i."""
    total = int(lens.sum())
    if total == 0:
        return values[:0]
    base = np.repeat(starts - (np.cumsum(lens) - lens), lens)
    return values[base + np.arange(total)]


@dataclass(frozen=True)
class _Sections:
    regions: np.ndarray         # (n_planes,) object: shapely MultiPolygon
    closed_by_gap: np.ndarray   # (n_planes,) int: open chains closed
    dropped_open: np.ndarray    # (n_planes,) int: open chains dropped
    dropped_tiny: np.ndarray    # (n_planes,) int: loops below min_loop_area_mm2
    repaired: np.ndarray        # (n_planes,) int: polygons made valid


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
        return _Sections(np.empty(0, dtype=object), zeros, zeros, zeros, zeros)
    if not np.isfinite(heights).all():
        raise ValueError("heights_mm must be finite")
    sort = np.argsort(heights, kind="stable")
    planes = heights[sort]
    faces = placed.mesh.faces
    edges, face_edges = topology if topology is not None else mesh_edges(faces)
    loops = _chain(placed.vertices, faces, edges, face_edges, planes)
    loops, closed_gap, dropped_open = _close_open_chains(
        loops, settings.gap_close_mm, settings.gap_close_ratio, n)
    regions, dropped_tiny, repaired = _build_regions(loops, n, settings.min_loop_area_mm2)
    unsort = np.empty(n, dtype=np.int64)
    unsort[sort] = np.arange(n)
    return _Sections(regions[unsort], closed_gap[unsort], dropped_open[unsort],
                     dropped_tiny[unsort], repaired[unsort])


def _build_regions(loops: _Loops, n_planes: int, min_area_mm2: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed loops -> one MultiPolygon per plane (nesting by containment,
    shells CCW, holes CW). Returns (regions, tiny loops dropped, repaired)."""
    out = np.full(n_planes, _EMPTY, dtype=object)
    dropped_tiny = np.zeros(n_planes, dtype=np.int64)
    repaired = np.zeros(n_planes, dtype=np.int64)
    idx, offsets = loops.idx, loops.offsets
    if len(loops.plane) == 0:
        return out, dropped_tiny, repaired
    lens = np.diff(offsets)
    loop_of = np.repeat(np.arange(len(lens)), lens)
    if loops.key is not None:
        # a vertex on a cut plane gives zero-length segments: drop repeated
        # consecutive points (wrapping round each loop) by integer key
        k = loops.key[idx]
        prev = np.arange(len(idx)) - 1
        prev[offsets[:-1]] = offsets[1:] - 1
        keep = k != k[prev]
        keep[offsets[:-1][lens == 1]] = True
        if not keep.all():
            idx, loop_of = idx[keep], loop_of[keep]
            lens = np.bincount(loop_of, minlength=len(lens))
            offsets = np.zeros(len(lens) + 1, dtype=np.int64)
            np.cumsum(lens, out=offsets[1:])
    xy = loops.points[idx]
    nonempty = lens > 0
    first = offsets[:-1][nonempty]
    # signed area (shoelace about each loop's first point, for precision)
    rel = xy - np.repeat(xy[first], lens[nonempty], axis=0)
    nxt = np.arange(len(xy)) + 1
    nxt[offsets[1:][nonempty] - 1] = first
    cross = rel[:, 0] * rel[nxt, 1] - rel[nxt, 0] * rel[:, 1]
    area = np.bincount(loop_of, weights=cross, minlength=len(lens)) / 2.0
    good = (lens >= 3) & (np.abs(area) >= max(min_area_mm2, 1e-12))
    np.add.at(dropped_tiny, loops.plane[~good & (lens >= 3)], 1)
    ids = np.flatnonzero(good)
    if len(ids) == 0:
        return out, dropped_tiny, repaired
    ids = ids[np.argsort(loops.plane[ids], kind="stable")]
    plane = loops.plane[ids]
    lens_k, area_k, start_k = lens[ids], area[ids], offsets[:-1][ids]
    n_loops = len(ids)

    # --- nesting by containment, only between loops of the same plane
    depth = np.zeros(n_loops, dtype=np.int64)
    parent = np.full(n_loops, -1, dtype=np.int64)
    g_start = np.searchsorted(plane, plane, side="left")
    g_count = np.searchsorted(plane, plane, side="right") - g_start
    if (g_count > 1).any():
        multi = np.flatnonzero(g_count > 1)
        reps = g_count[multi]
        i = np.repeat(multi, reps)
        j = g_start[i] + (np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps))
        abs_area = np.abs(area_k)
        seg = np.flatnonzero(nonempty)
        mins = np.full((len(lens), 2), np.inf)
        maxs = np.full((len(lens), 2), -np.inf)
        mins[seg] = np.minimum.reduceat(xy, first, axis=0)
        maxs[seg] = np.maximum.reduceat(xy, first, axis=0)
        mins, maxs = mins[ids], maxs[ids]
        px, py = xy[start_k, 0], xy[start_k, 1]
        sel = (i != j) & (abs_area[j] > abs_area[i]) & \
              (px[i] > mins[j, 0]) & (px[i] < maxs[j, 0]) & \
              (py[i] > mins[j, 1]) & (py[i] < maxs[j, 1])
        i, j = i[sel], j[sel]
        if len(i):
            need, j_local = np.unique(j, return_inverse=True)
            simple = shapely.polygons(shapely.linearrings(
                _gather_ranges(xy, start_k[need], lens_k[need]),
                indices=np.repeat(np.arange(len(need)), lens_k[need])))
            inside = shapely.contains_xy(simple[j_local.ravel()], px[i], py[i])
            i, j = i[inside], j[inside]
            depth = np.bincount(i, minlength=n_loops)
            order = np.lexsort((abs_area[j], i))
            i, j = i[order], j[order]
            head = np.r_[True, i[1:] != i[:-1]]
            parent[i[head]] = j[head]
    is_hole = depth % 2 == 1
    # --- rings grouped by polygon (the shell, then its holes), orientation
    # fixed on the way: shells CCW (area > 0), holes CW
    shell_ids = np.flatnonzero(~is_hole)
    poly_of = np.full(n_loops, -1, dtype=np.int64)
    poly_of[shell_ids] = np.arange(len(shell_ids))
    poly_of[is_hole] = poly_of[parent[is_hole]]
    ring_order = np.lexsort((is_hole, poly_of))
    r_lens = lens_k[ring_order]
    r_start = start_k[ring_order]
    r_flip = ((area_k > 0) == is_hole)[ring_order]
    total = int(r_lens.sum())
    r_off = np.cumsum(r_lens) - r_lens
    pos = np.arange(total) - np.repeat(r_off, r_lens)           # position within the ring
    flip_e = np.repeat(r_flip, r_lens)
    pos[flip_e] = np.repeat(r_lens, r_lens)[flip_e] - 1 - pos[flip_e]
    coords = xy[np.repeat(r_start, r_lens) + pos]
    rings = shapely.linearrings(coords, indices=np.repeat(np.arange(n_loops), r_lens))
    polys = shapely.polygons(rings, indices=poly_of[ring_order])
    poly_plane = plane[shell_ids]
    valid = shapely.is_valid(polys)
    if not valid.all():
        bad = np.flatnonzero(~valid)
        np.add.at(repaired, poly_plane[bad], 1)
        fixed = shapely.make_valid(polys[bad])
        for b, geom in zip(bad, fixed):
            parts = [g for g in shapely.get_parts(geom) if g.geom_type == "Polygon"]
            polys[b] = shapely.union_all(parts) if parts else shapely.Polygon()
        # a repaired polygon may have become several: expand to parts
        parts, which = shapely.get_parts(polys, return_index=True)
        keep = (shapely.get_type_id(parts) == 3) & ~shapely.is_empty(parts)
        polys, poly_plane = parts[keep], poly_plane[which[keep]]
        polys = shapely.orient_polygons(polys) if hasattr(shapely, "orient_polygons") else polys
    shapely.multipolygons(polys, indices=poly_plane, out=out)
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
    if sec.dropped_open.any():
        warnings.append(
            f"{name}: {int(sec.dropped_open.sum())} open contour chains could not be closed "
            f"(gap above slicer.gap_close_mm = {settings.gap_close_mm:g} mm and "
            f"slicer.gap_close_ratio = {settings.gap_close_ratio:g} of their length) and were dropped "
            f"in {int((sec.dropped_open > 0).sum())} layers")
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
        warnings.append(f"{name}: {int(sec.repaired.sum())} self-intersecting polygons repaired")
    return SlicedModel(placed=placed, plan=plan, layers=layers, warnings=tuple(warnings))


# ---------------------------------------------------------------------------
# measured volume error

def measure_volume_error(placed: PlacedMesh, sliced: SlicedModel, samples: int = 4,
                         settings: SlicerSettings | None = None) -> float:
    """The volume (mm^3) between the printed stack of layer prisms and the mesh.

    Each layer's region is compared with the true cross-sections at
    ``samples`` heights inside the layer (midpoints of equal sub-intervals);
    the symmetric-difference areas are integrated over z (midpoint rule).
    The band between the top of the last layer and the top of the part,
    which is not printed, counts in full.
    """
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    settings = settings or SlicerSettings()
    frac = (np.arange(samples) + 0.5) / samples
    regions, heights, weights = [], [], []
    for layer in sliced.layers:
        h = layer.z_top_mm - layer.z_bottom_mm
        heights.append(layer.z_bottom_mm + frac * h)
        weights.append(np.full(samples, h / samples))
        regions.extend([layer.region] * samples)
    top = sliced.layers[-1].z_top_mm if sliced.layers else 0.0
    gap = placed.height_mm - top
    if gap > 1e-9:
        heights.append(top + frac * gap)
        weights.append(np.full(samples, gap / samples))
        regions.extend([_EMPTY] * samples)
    if not heights:
        return 0.0
    z = np.concatenate(heights)
    w = np.concatenate(weights)
    truth = _sections(placed, z, settings).regions
    diff = shapely.area(shapely.symmetric_difference(np.array(regions, dtype=object), truth))
    return float((diff * w).sum())
