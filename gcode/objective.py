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
mesh: the exact facet arrays, the convex hull (the height only depends on its
vertices), and a *binned* copy of the facets for the search loop (see
:func:`build_model`). The search may use the binned copy; everything reported
is evaluated on the exact arrays. The loops over few directions are compiled
(:mod:`gcode.kernels`); the matrix products over many stay in numpy.
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass

import numpy as np

from gcode.settings import ObjectiveSettings
from gcode.tolerances import MESH_SIZE_REL, Z_STEP_REL
from gcode.types import Mesh


# cube-map cells per face axis whose centre's farthest hull vertex starts the
# climb to the farthest vertex along P (gcode.kernels._height)
_CLIMB_CELLS = 8
# cube-map cells per face axis hashing normals for the flat tolerance (~1 degree;
# a cap of the tolerance must fit in a cell's 3 x 3 neighbourhood)
_FLAT_CELLS = 90
_FACE_REACH = math.tan(math.radians(45.0 - 2.0))   # faces within ~2 degrees of P's cap
# directions whose extremes bound the inner polytope of the hull prefilter
_HULL_PREFILTER = 24
# a flat facet whose centroid is this close to the part's lowest point lies on the bed
BED_CONTACT_MM = 0.05
# surface error of the extrusions' rounded edges per mm^2 of surface, per mm of layer
# height: a line of height h has semicircular sides, leaving h^2 (4 - pi) / 8 of
# cross-section per layer against a flat wall, (4 - pi) / 8 * h per mm^2; written as
# (h / 2) * RIDGE * area to sit beside eq. 8's (h / 2) * S
RIDGE = (4.0 - math.pi) / 4.0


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
        lo_mult = math.ceil(h_min / z_step - Z_STEP_REL)
        hi_mult = math.floor(h_max / z_step + Z_STEP_REL)
        lo = np.clip(np.floor(h / z_step + Z_STEP_REL), lo_mult, hi_mult) * z_step
        hi = np.clip(np.ceil(h / z_step - Z_STEP_REL), lo_mult, hi_mult) * z_step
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
    facets_arrays: tuple       # the facet arrays as gcode.kernels takes them: normals,
                               # normals (3, s), areas, flat_cos, the flat hash (CSR offsets
                               # per ~1 degree normal cell, facet indices, cell edges),
                               # and the binned sums of A_j N_j (3, b)
    hull_arrays: tuple         # the hull as gcode.kernels takes it: vertices (3, m),
                               # edges (CSR), climb start per direction cell, cell edges
    k1: float
    k2: float
    flat_cos: float
    flat_tolerance_rad: float
    coef: tuple                # the objective's coefficients (:func:`coefficients`)

    @property
    def printable(self) -> bool:
        return self.coef[10] > 0

    def terms_exact(self, directions: np.ndarray) -> np.ndarray:
        """(S, H, support, contact) on every facet, compiled: (4, k)."""
        from gcode import kernels

        return kernels.terms(_rows(directions), True, self.facets_arrays, self.hull_arrays,
                             self.coef)

    def terms_fast(self, directions: np.ndarray) -> np.ndarray:
        """(S, H, support, contact) of the search loop (binned S and support): (4, k)."""
        from gcode import kernels

        return kernels.terms(_rows(directions), False, self.facets_arrays, self.hull_arrays,
                             self.coef)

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
        ranking many candidates (a matrix product); reported values use the
        double-precision path."""
        d = np.atleast_2d(directions).astype(np.float32)
        normals32, areas32 = self._single
        return stepped_area(normals32, areas32, d, np.float32(self.flat_cos)).astype(np.float64)

    @functools.cached_property
    def _single(self) -> tuple[np.ndarray, np.ndarray]:
        return self.normals.astype(np.float32), self.areas.astype(np.float32)

    def exact_few(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S, H) in double precision, compiled: for a few directions at a time."""
        from gcode import kernels

        return kernels.stepped_height(_rows(directions), True, self.facets_arrays,
                                      self.hull_arrays)

    def fast(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S, H) of the search loop: :meth:`stepped_fast` and the exact height."""
        from gcode import kernels

        return kernels.stepped_height(_rows(directions), False, self.facets_arrays,
                                      self.hull_arrays)

    def stepped_fast(self, directions: np.ndarray) -> np.ndarray:
        """S(P) for the search loop: sum over bins of |sum A N . P|, less the
        flat-tolerance cut of eq. 9.

        The cut is exact except within ~1 degree of a cube-map face edge, and
        the bins differ from the exact S only where P's equator crosses them.
        """
        return self.fast(directions)[0]

    def flat_cut(self, directions: np.ndarray) -> np.ndarray:
        """sum A_j |N_j . P| over the facets within the flat tolerance of +-P.

        Facets are hashed by normal into ~1 degree cube-map cells; a facet near
        an edge of its cube face is hashed on the neighbouring face(s) too, so
        the tolerance cap (<= 0.5 degree by default) around P lies in P's cell
        and its eight neighbours on P's own cube face.
        """
        from gcode import kernels

        return kernels.flat_cut(_rows(directions), self.facets_arrays)

    def height_fast(self, directions: np.ndarray) -> np.ndarray:
        """The height, compiled: climbing the hull's edges to the extreme vertices."""
        return self.fast(directions)[1]

    def height(self, directions: np.ndarray) -> np.ndarray:
        return heights(self.hull, np.atleast_2d(directions))

    def combine(self, stepped: np.ndarray, height: np.ndarray, layer_height_mm: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dv = 0.5 * layer_height_mm * stepped
        t = height / layer_height_mm
        return dv, t, self.k1 * dv + self.k2 * t


def _rows(directions: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.atleast_2d(directions), dtype=np.float64)


def build_model(mesh: Mesh, settings: ObjectiveSettings, normal_bins: int = 24) -> ObjectiveModel:
    """Precompute the arrays of :class:`ObjectiveModel` for one mesh.

    Exact path: every facet; the height over the convex-hull vertices.

    Search-loop path: facets are summed per cell of a cube-map grid of
    ``normal_bins`` x ``normal_bins`` cells per cube face; |sum A N . P| equals
    sum A |N . P| for every cell whose normals all lie on one side of P's
    equator, so the binned S differs from the exact one only through the cells
    that P's equator crosses. The flat tolerance of eq. 9 is applied facet by
    facet through a hash of the normals on ~1 degree cells
    (:meth:`ObjectiveModel.flat_cut`). ``normal_bins = 0`` keeps one bin per
    facet. The height is exact on both paths.
    """
    from gcode import kernels

    normals = np.ascontiguousarray(mesh.face_normals, dtype=np.float64)
    areas = np.ascontiguousarray(mesh.face_areas, dtype=np.float64)
    tol = math.radians(settings.flat_tolerance_deg)
    flat_cos = math.cos(tol)
    if normal_bins > 0:
        vectors = kernels.bin_vectors(normals, areas, kernels.cell_bounds(normal_bins))
    else:
        vectors = np.ascontiguousarray((normals * areas[:, None]).T)
    if settings.printable:
        centres = centroids(mesh)
        # the support estimate is smooth in P: coarser bins than S's serve the search
        moments = kernels.bin_moments(normals, areas, centres,
                                      kernels.cell_bounds(max(normal_bins // 2, 1))
                                      if normal_bins > 0 else np.zeros(0))
    else:                          # the paper's eq. 1 needs neither
        centres, moments = np.zeros((0, 3)), np.zeros((13, 0))
    flat_bounds = kernels.cell_bounds(_FLAT_CELLS)
    flat_start, flat_facets = kernels.flat_hash(normals, flat_bounds, _FACE_REACH)
    hull, simplices = convex_hull(mesh.vertices)
    adj_start, adj = kernels.hull_edges(simplices.astype(np.int64), len(hull))
    climb_bounds = kernels.cell_bounds(_CLIMB_CELLS)
    climb_start = (_cell_centres(_CLIMB_CELLS) @ hull.T).argmax(axis=1).astype(np.int64)
    return ObjectiveModel(
        normals=normals, areas=areas, hull=hull,
        facets_arrays=(normals, np.ascontiguousarray(normals.T), areas, flat_cos, flat_start,
                       flat_facets, flat_bounds, vectors, np.ascontiguousarray(centres.T),
                       moments),
        hull_arrays=(np.ascontiguousarray(hull.T), adj_start, adj, climb_start, climb_bounds),
        k1=settings.k1, k2=settings.k2, flat_cos=flat_cos, flat_tolerance_rad=tol,
        coef=coefficients(mesh, settings))


def convex_hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The convex hull of ``points (n, 3)``: its vertices (m, 3) and triangles
    (t, 3) indexing them.

    Points strictly inside the hull of the extremes along 24 even directions
    cannot be hull vertices and are dropped before qhull runs.
    """
    from scipy.spatial import ConvexHull, QhullError

    from gcode import kernels

    points = np.ascontiguousarray(points, dtype=np.float64)
    if len(points) > 2000:
        extremes = points[extreme_points(points, _fibonacci_sphere(_HULL_PREFILTER))]
        try:
            inner = ConvexHull(extremes)
        except QhullError:            # flat extremes: nothing to drop safely
            inner = None
        if inner is not None:
            scale = float(np.abs(points).max()) or 1.0
            points = points[kernels.outside_points(np.ascontiguousarray(points.T),
                                                   inner.equations, MESH_SIZE_REL * scale)]
    hull = ConvexHull(points)
    index = np.full(len(points), -1, dtype=np.int64)
    index[hull.vertices] = np.arange(len(hull.vertices))
    return np.ascontiguousarray(points[hull.vertices]), index[hull.simplices]


def _cell_centres(bins: int) -> np.ndarray:
    """Unit directions at the centres of a cube map's cells, in the cell order of
    :func:`gcode.kernels.cube_cell`: (6 bins^2, 3)."""
    t = np.tan(((np.arange(bins) + 0.5) / bins - 0.5) * (math.pi / 2))
    u, v = np.meshgrid(t, t, indexing="ij")
    u, v, one = u.ravel(), v.ravel(), np.ones(bins * bins)
    out = []
    for face in range(6):
        axis, sign = divmod(face, 2)
        major = one if sign else -one
        d = np.empty((bins * bins, 3))
        d[:, axis], d[:, (axis + 1) % 3], d[:, (axis + 2) % 3] = major, u, v
        out.append(d)
    d = np.vstack(out)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def extreme_points(points: np.ndarray, probes: np.ndarray) -> np.ndarray:
    """Indices of the points (n, 3) farthest along +- some probe direction (k, 3)."""
    chunk = max(1, 4_000_000 // max(len(points), 1))
    points_t = points.T.astype(np.float32)
    found = []
    for i in range(0, len(probes), chunk):
        proj = probes[i:i + chunk].astype(np.float32) @ points_t
        found += [proj.argmax(axis=1), proj.argmin(axis=1)]
    return np.unique(np.concatenate(found))


def _fibonacci_sphere(count: int) -> np.ndarray:
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def bed_contact_mm2(mesh: Mesh, direction, flat_tolerance_deg: float,
                    within_mm: float = BED_CONTACT_MM, centres: np.ndarray | None = None
                    ) -> float:
    """Area of the flat face on the bed when ``direction`` points up: the facets
    facing down within ``flat_tolerance_deg`` whose centroid lies within
    ``within_mm`` of the part's lowest point. The slow obvious path."""
    p = _unit(direction)
    lowest = float((mesh.vertices @ p).min())
    down = np.flatnonzero(mesh.face_normals @ p < -math.cos(math.radians(flat_tolerance_deg)))
    centres = centroids(mesh) if centres is None else centres
    low = centres[down] @ p - lowest <= within_mm
    return float(mesh.face_areas[down[low]].sum())


def support_estimate_mm3(mesh: Mesh, direction, overhang_angle_deg: float,
                         centres: np.ndarray | None = None) -> float:
    """The volume between the bed and the facets that overhang more than
    ``overhang_angle_deg`` from vertical when ``direction`` points up:
    sum A_j |P . N_j| (height of the centroid above the lowest point) over the
    facets with P . N_j < -sin(angle). The slow obvious path."""
    p = _unit(direction)
    lowest = float((mesh.vertices @ p).min())
    c = mesh.face_normals @ p
    down = np.flatnonzero(c < -math.sin(math.radians(overhang_angle_deg)))
    centres = centroids(mesh) if centres is None else centres
    return float(np.sum(mesh.face_areas[down] * -c[down] * (centres[down] @ p - lowest)))


def _unit(direction) -> np.ndarray:
    p = np.asarray(direction, dtype=np.float64)
    return p / np.linalg.norm(p)


_CENTROIDS: "weakref.WeakKeyDictionary[Mesh, np.ndarray]" = weakref.WeakKeyDictionary()


def centroids(mesh: Mesh) -> np.ndarray:
    """Facet centroids (s, 3), read-only, computed once per mesh (a mesh is frozen)."""
    found = _CENTROIDS.get(mesh)
    if found is None:
        v, f = mesh.vertices, mesh.faces
        found = np.ascontiguousarray((v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]) / 3.0)
        found.flags.writeable = False
        _CENTROIDS[mesh] = found
    return found


def coefficients(mesh: Mesh, settings: ObjectiveSettings) -> tuple:
    """The objective's coefficients as :mod:`gcode.kernels` takes them (``coef``):
    Y = k1 h (S + s_add) / 2 + (a_height H + c_0 + a_support U) / h + s_support U
    - b_contact min(C, target)."""
    if not settings.printable:
        return (float(settings.k1), float(settings.k2), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                BED_CONTACT_MM, 0.0)
    area, volume = mesh.area_mm2, abs(mesh.volume_mm3)
    return (float(settings.quality_s_mm3), float(settings.layer_time_s),
            settings.surface_time_s_mm * area + settings.volume_time_s_mm2 * volume,
            float(settings.support_time_s_mm2), float(settings.support_s_mm3),
            float(settings.bed_contact_s_mm2), float(settings.bed_contact_target_mm2),
            RIDGE * area, math.sin(math.radians(settings.overhang_angle_deg)), BED_CONTACT_MM,
            1.0)


def terms_layer_height(terms: np.ndarray, coef: tuple, h_min: float, h_max: float,
                       z_step: float = 0.0) -> np.ndarray:
    """The best h for terms (4, k) = (S, H, U, C) (:func:`best_layer_height` on
    the printable form's S + s_add and time numerator)."""
    return best_layer_height(terms[0] + coef[7], coef[1] * terms[1] + coef[2] + coef[3] * terms[2],
                             coef[0], 1.0, h_min, h_max, z_step)


def terms_objective(terms: np.ndarray, layer_height_mm, coef: tuple) -> np.ndarray:
    """Y from terms (4, k) at h (as :func:`gcode.kernels.terms_y`)."""
    s, height, support, contact = terms
    h = layer_height_mm
    return (coef[0] * 0.5 * h * (s + coef[7]) + (coef[1] * height + coef[2] + coef[3] * support) / h
            + coef[4] * support - coef[5] * np.minimum(contact, coef[6]))


@dataclass(frozen=True)
class Terms:
    """Every term of the objective at one direction and layer height, from the
    slow obvious path (:func:`evaluate_terms`)."""

    volume_error_mm3: float     # eq. 8
    ridge_error_mm3: float      # the rounded edges (printable form; 0 in the paper's)
    layers: float               # eq. 10
    height_mm: float
    time_s: float               # printable form's time estimate (0 in the paper's)
    support_mm3: float          # support region estimate
    bed_contact_mm2: float      # flat face on the bed
    objective: float            # Y of the profile's form


def evaluate_terms(mesh: Mesh, direction, layer_height_mm: float, settings: ObjectiveSettings
                   ) -> Terms:
    """All terms and Y straight from the formulas (any form)."""
    dv, t, y, height = evaluate(mesh, direction, layer_height_mm, settings)
    centres = centroids(mesh)
    support = support_estimate_mm3(mesh, direction, settings.overhang_angle_deg, centres=centres)
    contact = bed_contact_mm2(mesh, direction, settings.flat_tolerance_deg, centres=centres)
    if not settings.printable:
        return Terms(dv, 0.0, t, height, 0.0, support, contact, y)
    h = layer_height_mm
    coef = coefficients(mesh, settings)
    ridge = 0.5 * h * coef[7]
    time_s = (coef[1] * height + coef[2] + coef[3] * support) / h
    y = (coef[0] * (dv + ridge) + time_s + coef[4] * support
         - coef[5] * min(contact, coef[6]))
    return Terms(dv, ridge, t, height, time_s, support, contact, y)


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
