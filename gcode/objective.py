"""The paper's objective (section 2), as functions over arrays.

For a unit build direction P and a layer thickness h:

* volume error (eq. 8/9): dV = sum_j (h / 2) * c_j * A_j with c_j = |P . N_j|,
  except c_j = 0 for a facet whose normal lies within ``flat_tolerance_deg`` of
  +-P (a face lying in a layer plane makes no step);
* layer count (eq. 10): T = (max_i P . m_i - min_i P . m_i) / h;
* Y = k1 * dV + k2 * T (eq. 1).

With S(P) = sum_j c_j A_j and H(P) the height along P, Y = k1 S h / 2 + k2 H / h,
whose minimum over h is at h* = sqrt(2 k2 H / (k1 S)), clipped to the bounds.

``ObjectiveModel`` holds the arrays the optimizer needs, precomputed once per
mesh: the exact facet arrays, the convex-hull vertices (the height only depends
on them), and a *binned* copy of the facets for the search loop (see
:func:`build_model`). The search may use the binned copy; everything reported
is evaluated on the exact arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcode.settings import ObjectiveSettings
from gcode.types import Mesh


# directions probed to pick the hull vertices the search loop measures heights on
_SUPPORT_DIRECTIONS = 2000
# cube-map cells per face axis hashing normals for the flat tolerance (~1 degree;
# a cap of the tolerance must fit in a cell's 3 x 3 neighbourhood)
_FLAT_CELLS = 90
_FACE_REACH = math.tan(math.radians(45.0 - 2.0))   # faces within ~2 degrees of P's cap
_NEIGHBOUR_DI = np.array([[-1, -1, -1, 0, 0, 0, 1, 1, 1]])
_NEIGHBOUR_DJ = np.array([[-1, 0, 1, -1, 0, 1, -1, 0, 1]])


def directions_from_angles(theta1: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """P = (sin t1 cos t2, sin t1 sin t2, cos t1); ``(k,), (k,) -> (k, 3)``."""
    theta1 = np.asarray(theta1, dtype=np.float64)
    theta2 = np.asarray(theta2, dtype=np.float64)
    s1 = np.sin(theta1)
    return np.stack([s1 * np.cos(theta2), s1 * np.sin(theta2), np.cos(theta1)], axis=-1)


def angles_from_directions(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`directions_from_angles`: t1 in [0, pi], t2 in [0, 2 pi)."""
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    theta1 = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
    theta2 = np.mod(np.arctan2(d[..., 1], d[..., 0]), 2 * math.pi)
    return theta1, theta2


def stepped_area(normals: np.ndarray, areas: np.ndarray, directions: np.ndarray,
                 flat_cos: float) -> np.ndarray:
    """S(P) = sum_j c_j A_j for each direction (eq. 9 for c_j).

    normals (s, 3), areas (s,), directions (k, 3) -> (k,). ``flat_cos`` is
    cos(flat tolerance): facets with |P . N| above it count 0.
    """
    c = directions @ normals.T                      # (k, s)
    np.abs(c, out=c)
    c[c > flat_cos] = 0.0
    return c @ areas


def heights(points: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Extent of ``points (n, 3)`` along each direction ``(k, 3)`` -> (k,)."""
    proj = directions @ points.T
    return proj.max(axis=1) - proj.min(axis=1)


def best_layer_height(stepped: np.ndarray, height: np.ndarray, k1: float, k2: float,
                      h_min: float, h_max: float, z_step: float = 0.0) -> np.ndarray:
    """The h minimising k1 S h / 2 + k2 H / h inside [h_min, h_max].

    With ``z_step`` > 0 only multiples of it inside the bounds are allowed: the
    objective is convex in h, so the best multiple is one of the two around the
    continuous optimum.
    """
    stepped = np.asarray(stepped, dtype=np.float64)
    height = np.asarray(height, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        if k1 == 0:
            h = np.full(stepped.shape, h_max)
        else:
            h = np.sqrt(2.0 * k2 * height / (k1 * stepped))
    h = np.where(np.isfinite(h), h, h_max)
    h = np.clip(h, h_min, h_max)
    if z_step > 0:
        lo_mult = math.ceil(h_min / z_step - 1e-9)
        hi_mult = math.floor(h_max / z_step + 1e-9)
        lo = np.clip(np.floor(h / z_step + 1e-9), lo_mult, hi_mult) * z_step
        hi = np.clip(np.ceil(h / z_step - 1e-9), lo_mult, hi_mult) * z_step
        y_lo = k1 * stepped * lo / 2 + k2 * height / lo
        y_hi = k1 * stepped * hi / 2 + k2 * height / hi
        h = np.where(y_hi < y_lo, hi, lo)
    return h


@dataclass(frozen=True, eq=False)
class ObjectiveModel:
    """Per-mesh arrays for evaluating the objective fast."""

    normals: np.ndarray        # (s, 3) exact facet normals
    areas: np.ndarray          # (s,) exact facet areas
    hull: np.ndarray           # (m, 3) convex-hull vertices (height is exact on them)
    normals32: np.ndarray      # float32 copies of normals and areas
    areas32: np.ndarray
    bin_vectors32: np.ndarray  # (3, b) float32, sum of A_j N_j per normal bin, transposed
    flat_start: np.ndarray     # (6 * c * c + 1,) CSR offsets of flat_facets per ~1 degree cell
    flat_facets: np.ndarray    # facet indices sorted by normal cell (some on two or three faces)
    support32: np.ndarray      # (3, q) float32 hull vertices extreme in a dense set of
                               #      directions: the search loop's height
    k1: float
    k2: float
    flat_cos: float

    def exact(self, directions: np.ndarray, layer_height_mm: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dV, T, Y) on the exact facet arrays; directions (k, 3), h (k,)."""
        d = np.atleast_2d(directions)
        h = np.broadcast_to(np.asarray(layer_height_mm, dtype=np.float64), (len(d),))
        return self.combine(self.stepped_exact(d), self.height(d), h)

    def stepped_exact(self, directions: np.ndarray) -> np.ndarray:
        return stepped_area(self.normals, self.areas, np.atleast_2d(directions), self.flat_cos)

    def stepped_exact32(self, directions: np.ndarray) -> np.ndarray:
        """:meth:`stepped_exact` in single precision (relative error ~1e-6), for
        ranking many candidates; reported values use the double-precision path."""
        d = np.atleast_2d(directions).astype(np.float32)
        return stepped_area(self.normals32, self.areas32, d, np.float32(self.flat_cos)
                            ).astype(np.float64)

    def stepped_fast(self, directions: np.ndarray) -> np.ndarray:
        """S(P) for the search loop: sum over bins of |sum A N . P|, less the
        flat-tolerance cut of eq. 9.

        The cut is exact except within ~1 degree of a cube-map face edge, and
        the bins differ from the exact S only where P's equator crosses them.
        """
        d = np.atleast_2d(directions)
        s = np.abs(d.astype(np.float32) @ self.bin_vectors32).sum(axis=1).astype(np.float64)
        return s - self.flat_cut(d)

    def flat_cut(self, d: np.ndarray) -> np.ndarray:
        """sum A_j |N_j . P| over the facets within the flat tolerance of +-P.

        Facets are hashed by normal into ~1 degree cube-map cells; a facet near
        an edge of its cube face is hashed on the neighbouring face(s) too, so
        the tolerance cap (<= 0.5 degree by default) around P lies in P's cell
        and its eight neighbours on P's own cube face.
        """
        k = len(d)
        both = np.concatenate([d, -d])                            # (2k, 3)
        fij = _cube_map_ijk(both, _FLAT_CELLS)
        i = fij[:, 1:2] + _NEIGHBOUR_DI                           # (2k, 9)
        j = fij[:, 2:3] + _NEIGHBOUR_DJ
        ok = (i >= 0) & (i < _FLAT_CELLS) & (j >= 0) & (j < _FLAT_CELLS)
        ids = ((fij[:, :1] * _FLAT_CELLS + i) * _FLAT_CELLS + j)[ok]
        row = np.broadcast_to(np.arange(2 * k)[:, None] % k, ok.shape)[ok]
        start = self.flat_start[ids]
        counts = self.flat_start[ids + 1] - start
        total = int(counts.sum())
        if total == 0:
            return np.zeros(k)
        owner = np.repeat(row, counts)
        offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        facets = self.flat_facets[np.repeat(start, counts) + offset]
        c = np.abs(np.einsum("ij,ij->i", self.normals[facets], d[owner]))
        return np.bincount(owner, weights=np.where(c > self.flat_cos, c * self.areas[facets], 0.0),
                           minlength=k)

    def height_fast(self, directions: np.ndarray) -> np.ndarray:
        """Height on the support subset of the hull (a close lower bound)."""
        proj = np.atleast_2d(directions).astype(np.float32) @ self.support32
        return (proj.max(axis=1) - proj.min(axis=1)).astype(np.float64)

    def height(self, directions: np.ndarray) -> np.ndarray:
        return heights(self.hull, np.atleast_2d(directions))

    def combine(self, stepped: np.ndarray, height: np.ndarray, layer_height_mm: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dv = 0.5 * layer_height_mm * stepped
        t = height / layer_height_mm
        return dv, t, self.k1 * dv + self.k2 * t


def build_model(mesh: Mesh, settings: ObjectiveSettings, normal_bins: int = 24) -> ObjectiveModel:
    """Precompute the arrays of :class:`ObjectiveModel` for one mesh.

    Exact path: facets with one normal are merged (:func:`merge_coplanar`); the
    height is taken over the convex-hull vertices.

    Search-loop path: facets are summed per cell of a cube-map grid of
    ``normal_bins`` x ``normal_bins`` cells per cube face; |sum A N . P| equals
    sum A |N . P| for every cell whose normals all lie on one side of P's
    equator, so the binned S differs from the exact one only through the cells
    that P's equator crosses. The flat tolerance of eq. 9 is applied facet by
    facet through a hash of the normals on ~1 degree cells
    (:meth:`ObjectiveModel.flat_cut`).
    ``normal_bins = 0`` keeps one bin per facet.
    """
    from scipy.spatial import ConvexHull

    normals, areas = merge_coplanar(mesh.face_normals, mesh.face_areas)
    hull = mesh.vertices[ConvexHull(mesh.vertices).vertices]
    tol = math.radians(settings.flat_tolerance_deg)
    if normal_bins > 0:
        _, cell = np.unique(_cube_map_cell(normals, normal_bins), return_inverse=True)
        cell = cell.ravel()
        nbins = int(cell.max()) + 1
        vectors = np.stack([np.bincount(cell, weights=areas * normals[:, i], minlength=nbins)
                            for i in range(3)], axis=1)
    else:
        vectors = normals * areas[:, None]
    fine, fine_facet = _flat_hash(normals)
    flat_start = np.concatenate([[0], np.cumsum(np.bincount(fine, minlength=6 * _FLAT_CELLS ** 2))])
    probe = _fibonacci_sphere(_SUPPORT_DIRECTIONS)
    proj = probe @ hull.T
    support = hull[np.unique(np.concatenate([proj.argmax(axis=1), proj.argmin(axis=1)]))]
    return ObjectiveModel(normals=normals, areas=areas, hull=np.ascontiguousarray(hull),
                          normals32=normals.astype(np.float32), areas32=areas.astype(np.float32),
                          bin_vectors32=np.ascontiguousarray(vectors.T, dtype=np.float32),
                          flat_start=flat_start,
                          flat_facets=fine_facet[np.argsort(fine, kind="stable")],
                          support32=np.ascontiguousarray(support.T, dtype=np.float32),
                          k1=settings.k1, k2=settings.k2, flat_cos=math.cos(tol))


def _fibonacci_sphere(count: int) -> np.ndarray:
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def merge_coplanar(normals: np.ndarray, areas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum facets with the same normal (to ~1e-6) into one: (g, 3), (g,).

    Both terms of S only depend on a facet's normal and area, so CAD models,
    whose flat faces are many facets with one normal, shrink a lot; a scanned
    mesh hardly changes.
    """
    normals = np.asarray(normals, dtype=np.float64)
    areas = np.asarray(areas, dtype=np.float64)
    q = np.round(normals * 1e6).astype(np.int64) + 1_000_000      # 0 .. 2e6, 21 bits each
    span = 2_000_001
    keys = (q[:, 0] * span + q[:, 1]) * span + q[:, 2]             # < 2^63
    _, first, group = np.unique(keys, return_index=True, return_inverse=True)
    if len(first) == len(normals):
        return normals, areas
    group = group.ravel()
    return normals[first], np.bincount(group, weights=areas)


def _cube_map_ijk(normals: np.ndarray, bins: int) -> np.ndarray:
    """(face, i, j) of each unit vector on a cube map with ``bins`` x ``bins``
    equal-angle cells a face; ``(k, 3) -> (k, 3) int64``."""
    axis = np.argmax(np.abs(normals), axis=1)
    rows = np.arange(len(normals))
    major = normals[rows, axis]
    other = np.stack([normals[rows, (axis + 1) % 3], normals[rows, (axis + 2) % 3]], axis=1)
    uv = other / np.abs(major)[:, None]                 # in [-1, 1]
    # equal-angle cells: tan^-1 spacing keeps cells of similar angular size
    ij = np.floor((np.arctan(uv) / (math.pi / 2) + 0.5) * bins).astype(np.int64)
    np.clip(ij, 0, bins - 1, out=ij)
    return np.column_stack([axis * 2 + (major > 0), ij])


def _flat_hash(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cell id, facet index) entries: each facet on its own cube face and on
    every other face whose axis component is within ~2 degrees of its largest."""
    mag = np.abs(normals)
    top = mag.max(axis=1)
    cells, owners = [], []
    bins = _FLAT_CELLS
    for axis in range(3):
        take = np.flatnonzero(mag[:, axis] >= _FACE_REACH * top)
        n = normals[take]
        other = n[:, [(axis + 1) % 3, (axis + 2) % 3]] / mag[take, axis:axis + 1]
        ij = np.floor((np.arctan(other) / (math.pi / 2) + 0.5) * bins).astype(np.int64)
        np.clip(ij, 0, bins - 1, out=ij)
        face = axis * 2 + (n[:, axis] > 0)
        cells.append((face * bins + ij[:, 0]) * bins + ij[:, 1])
        owners.append(take)
    return np.concatenate(cells), np.concatenate(owners)


def _cube_map_cell(normals: np.ndarray, bins: int) -> np.ndarray:
    """Cell id of each unit vector on a cube map with ``bins`` x ``bins`` cells a face."""
    fij = _cube_map_ijk(normals, bins)
    return (fij[:, 0] * bins + fij[:, 1]) * bins + fij[:, 2]


def evaluate(mesh: Mesh, direction, layer_height_mm: float, settings: ObjectiveSettings
             ) -> tuple[float, float, float, float]:
    """The slow obvious path: (dV, T, Y, height) straight from the formulas.

    Used to check the fast paths and to report values; direction need not be
    normalised.
    """
    p = np.asarray(direction, dtype=np.float64)
    p = p / np.linalg.norm(p)
    c = np.abs(mesh.face_normals @ p)
    c[c > math.cos(math.radians(settings.flat_tolerance_deg))] = 0.0
    dv = float(np.sum(layer_height_mm / 2.0 * c * mesh.face_areas))
    proj = mesh.vertices @ p
    height = float(proj.max() - proj.min())
    t = height / layer_height_mm
    return dv, t, settings.k1 * dv + settings.k2 * t, height
