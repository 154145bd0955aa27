"""Group search optimization (paper section 3) over X = [theta1, theta2, h].

The population holds one producer (the best member), scroungers and rangers:

* producer (eqs. 11-15): scans three points at distance r1 * d_max along its
  head direction and at +-r2 * omega_max / 2 from it, moves to the best if it
  improves, otherwise turns its head by r2 * gamma_max; after ``a`` iterations
  without improvement it turns its head back to where it was ``a`` iterations
  earlier (eq. 15);
* scroungers (eq. 16): X_i += r3 * (X_p - X_i), r3 uniform in [0, 1]^3;
* rangers (eqs. 17-19): turn the head by r2 * gamma_max and walk
  a * r1 * d_max along it.

r1 is standard normal, r2 uniform in [0, 1)^2, d_max = ||U - L|| (eq. 12), the
head direction is the polar transform of eq. 11. Positions are kept inside the
bounds: theta2 wraps around 2 pi, theta1 reflects at the poles (keeping the
same direction), h is clipped.

Beyond the paper (each switchable in ``OptimizerSettings``): members start on
the dominant facet normals (``seed_facet_normals``), the best point is refined
on the exact objective (``polish``) with h at its closed-form optimum, and
directions whose part does not fit the build volume are infeasible
(``fit_build_volume``). Inside the loop the objective is evaluated on binned
facet normals (``normal_bins``, see :func:`gcode.objective.build_model`);
everything reported is evaluated exactly.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np

from gcode.errors import InputError
from gcode.objective import (ObjectiveModel, angles_from_directions, best_layer_height,
                             build_model, directions_from_angles, terms_layer_height,
                             terms_objective)
from gcode.settings import ObjectiveSettings, OptimizerSettings, PrinterSettings
from gcode.tolerances import (EQUAL_AREA_REL, FACE_ON_BED_MM, FACE_SNAP_RAD,
                              FINALIST_END_STEP_RAD, FLAT_FACE_DEG, MAX_Z_CANDIDATE_MM,
                              ON_BED_HEIGHT_REL, POLISH_END_STEP_RAD, ZERO_LENGTH_MM, ZERO_NORM)
from gcode.types import Mesh, Orientation

DIMENSIONS = 3  # theta1, theta2, h
_SEED_NORMALS = 6        # at most this many members start on dominant facet normals
_FIT_ANGLES = 36         # footprint orientations tried when checking the bed fit
_BASINS = 8              # archived basins re-ranked on the exact objective
_SCREEN_DIRECTIONS = 2000  # coarse screen of the sphere that seeds the population
_FINALISTS = 5           # basins polished coarsely on the exact objective
_NORMAL_BUCKETS = 1 << 16  # hash buckets of rounded normals (dominant_normals)
_POLISH_RADIUS = math.radians(4.0)   # how far the polish goes before re-splitting the facets
_WINNER_START_STEP_RAD = 0.002      # the winner's fine polish starts with this step


@dataclass(frozen=True, eq=False)
class Problem:
    """One optimisation: the mesh's objective arrays and the bounds."""

    model: ObjectiveModel
    h_min: float
    h_max: float
    z_step: float
    fit: "FitCheck | None"
    exact_loop: bool = False     # the search loop on the exact objective (normal_bins = 0)

    @property
    def lower(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.h_min])

    @property
    def upper(self) -> np.ndarray:
        return np.array([math.pi, 2 * math.pi, self.h_max])

    def terms_at_best_h(self, directions: np.ndarray, terms: np.ndarray, snap: bool = True
                        ) -> tuple[np.ndarray, np.ndarray]:
        """(Y, h*) for directions whose terms (4, k) (S, H, support, contact) are
        given, in the profile's form; directions that do not fit get Y = inf."""
        m = self.model
        if not m.printable:
            return self.at_best_h(directions, terms[0], terms[1], snap)
        h = terms_layer_height(terms, m.coef, self.h_min, self.h_max,
                               self.z_step if snap else 0.0)
        y = terms_objective(terms, h, m.coef)
        if self.fit is not None:
            y = np.where(self.fit.feasible(directions, terms[1]), y, np.inf)
        return y, h

    def at_best_h(self, directions: np.ndarray, stepped: np.ndarray, height: np.ndarray,
                  snap: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(Y, h*) for directions whose S and H are given, h* snapped to z_step
        when ``snap``; directions that do not fit get Y = inf."""
        m = self.model
        h = best_layer_height(stepped, height, m.k1, m.k2, self.h_min, self.h_max,
                              self.z_step if snap else 0.0)
        _, _, y = m.combine(stepped, height, h)
        if self.fit is not None:
            y = np.where(self.fit.feasible(directions, height), y, np.inf)
        return y, h

    def fit_arrays(self) -> tuple:
        """The build-volume rule as :mod:`gcode.kernels` takes it."""
        if self.fit is None:
            return _NO_FIT
        return self.fit.packed


_NO_FIT = (np.zeros(5), np.zeros((3, 0)), np.zeros(0), np.zeros(0))


class FitCheck:
    """Does the part, oriented so that P points up, fit the build volume?

    Height along P must not exceed ``max_z``; the footprint (the hull vertices
    projected on the plane normal to P) must fit the bed in some rotation about
    P. The footprint test is skipped when the part's diameter fits the bed's
    smaller side, because then every rotation fits.
    """

    def __init__(self, hull: np.ndarray, printer: PrinterSettings):
        self.hull = hull
        self.bed = (printer.bed_x_mm, printer.bed_y_mm)
        self.max_z = printer.max_z_mm
        centred = hull - hull.mean(axis=0)
        radius = float(np.linalg.norm(centred, axis=1).max())
        self.footprint_always_fits = 2.0 * radius <= min(self.bed)
        # every direction fits: the part's bounding sphere fits the build volume
        self.always_fits = self.footprint_always_fits and 2.0 * radius <= self.max_z
        ang = np.linspace(0.0, math.pi, _FIT_ANGLES, endpoint=False)
        self._cos, self._sin = np.cos(ang), np.sin(ang)

    @functools.cached_property
    def packed(self) -> tuple:
        """(flags and sizes, hull (3, m), cos, sin) as :mod:`gcode.kernels` takes them."""
        flags = np.array([1.0, 0.0 if self.footprint_always_fits else 1.0,
                          self.bed[0], self.bed[1], self.max_z])
        return flags, np.ascontiguousarray(self.hull.T), self._cos, self._sin

    def feasible(self, directions: np.ndarray, height: np.ndarray) -> np.ndarray:
        ok = height <= self.max_z + MAX_Z_CANDIDATE_MM
        if self.footprint_always_fits or not ok.any():
            return ok
        rows = np.flatnonzero(ok)
        ok[rows] = self.footprint_fits(directions[rows])
        return ok

    def footprint_fits(self, directions: np.ndarray) -> np.ndarray:
        d = np.atleast_2d(directions)
        u, v = _tangent_basis(d)
        pu = u @ self.hull.T                                    # (k, m)
        pv = v @ self.hull.T
        # widths along rotated axes: (k, angles)
        a = pu[:, None, :] * self._cos[None, :, None] + pv[:, None, :] * self._sin[None, :, None]
        b = -pu[:, None, :] * self._sin[None, :, None] + pv[:, None, :] * self._cos[None, :, None]
        wa = a.max(axis=2) - a.min(axis=2)
        wb = b.max(axis=2) - b.min(axis=2)
        bx, by = self.bed
        fits = ((wa <= bx) & (wb <= by)) | ((wa <= by) & (wb <= bx))
        return fits.any(axis=1)


def _tangent_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to each row of ``d``."""
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]),
                      np.array([[1.0, 0.0, 0.0]]))
    u = np.cross(d, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(d, u)


def make_problem(mesh: Mesh, objective: ObjectiveSettings, optimizer: OptimizerSettings,
                 printer: PrinterSettings) -> Problem:
    model = build_model(mesh, objective, optimizer.normal_bins)
    fit = FitCheck(model.hull, printer) if optimizer.fit_build_volume else None
    if fit is not None and fit.always_fits:
        fit = None
    return Problem(model=model, h_min=printer.min_layer_height_mm,
                   h_max=printer.max_layer_height_mm, z_step=printer.z_step_mm, fit=fit,
                   exact_loop=optimizer.normal_bins == 0)


def head_direction(angles: np.ndarray) -> np.ndarray:
    """Eq. 11, the polar-to-Cartesian transform: (k, n-1) angles -> (k, n) unit vectors.

    D_1 = prod_q cos(phi_q); D_j = sin(phi_{j-1}) prod_{q >= j} cos(phi_q); D_n = sin(phi_{n-1}).
    """
    angles = np.atleast_2d(angles)
    k, m = angles.shape
    cos = np.cos(angles)
    sin = np.sin(angles)
    if m == 2:                      # the case here, without the general loop
        return np.column_stack([cos[:, 0] * cos[:, 1], sin[:, 0] * cos[:, 1], sin[:, 1]])
    out = np.empty((k, m + 1))
    out[:, 0] = np.prod(cos, axis=1)
    for j in range(1, m):
        out[:, j] = sin[:, j - 1] * np.prod(cos[:, j:], axis=1)
    out[:, m] = sin[:, m - 1]
    return out


def keep_inside(x: np.ndarray, problem: Problem) -> np.ndarray:
    """Fold positions back into the bounds without changing the direction they mean."""
    x = np.array(x, dtype=np.float64, copy=True)
    t1 = np.mod(x[:, 0], 2 * math.pi)
    over = t1 > math.pi
    x[:, 0] = np.where(over, 2 * math.pi - t1, t1)
    x[:, 1] = np.mod(x[:, 1] + math.pi * over, 2 * math.pi)
    np.clip(x[:, 2], problem.h_min, problem.h_max, out=x[:, 2])
    return x


def gso(problem: Problem, settings: OptimizerSettings, rng: np.random.Generator,
        initial: np.ndarray | None = None) -> "SearchTrace":
    """Run GSO (the moves are in :func:`gcode.kernels.gso`).

    The random numbers every iteration draws are drawn here, from ``rng``, in
    one block; so a seed gives one result.
    """
    from gcode import kernels

    n = settings.population
    lower, upper = problem.lower, problem.upper
    a = int(settings.head_constant_a or round(math.sqrt(DIMENSIONS + 1)))
    omega_max = math.pi / a ** 2          # maximum pursuit (search) angle
    gamma_max = math.pi / (2 * a ** 2)    # maximum turning angle
    d_max = float(np.linalg.norm(upper - lower))   # eq. 12

    x = lower + rng.random((n, DIMENSIONS)) * (upper - lower)
    if initial is not None and len(initial):
        m = min(len(initial), n)
        x[:m] = initial[:m]
    heads = np.full((n, DIMENSIONS - 1), float(settings.initial_head_angle_rad))
    n_scroungers = int(round(settings.scrounger_fraction * (n - 1)))
    n_rangers = n - 1 - n_scroungers
    iterations = settings.iterations
    # per iteration: r2 (2), the order of the others (n - 1), r3 (3 per scrounger),
    # the rangers' turns (2 each), the producer's turn (2); r1 and the rangers' r1
    uniforms = rng.random((iterations, 2 + (n - 1) + 3 * n_scroungers + 2 * n_rangers + 2))
    normals = rng.standard_normal((iterations, 1 + n_rangers))
    model = problem.model
    best_x, best_y, history, seen_x, seen_y = kernels.gso(
        x, heads, uniforms, normals, n_scroungers, a, omega_max, gamma_max, d_max,
        problem.h_min, problem.h_max, model.coef, problem.exact_loop,
        model.facets_arrays, model.hull_arrays, problem.fit_arrays())
    return SearchTrace(best_x=best_x, best_y=float(best_y), history=tuple(history.tolist()),
                       seen_x=seen_x, seen_y=seen_y)


@dataclass(frozen=True, eq=False)
class SearchTrace:
    """What a GSO run found: its best point, the best-so-far Y per iteration,
    and every point it evaluated (for a second look on the exact objective)."""

    best_x: np.ndarray
    best_y: float
    history: tuple[float, ...]
    seen_x: np.ndarray
    seen_y: np.ndarray

    @property
    def evaluations(self) -> int:
        return len(self.seen_y)

    def basins(self, count: int, separation_rad: float, pool: int = 64,
               symmetric: bool = True) -> np.ndarray:
        return basins(self.seen_x, self.seen_y, count, separation_rad, pool, symmetric)


def basins(x: np.ndarray, y: np.ndarray, count: int, separation_rad: float, pool: int = 64,
           symmetric: bool = True) -> np.ndarray:
    """Up to ``count`` directions among the ``pool`` best points, best first,
    pairwise farther apart than ``separation_rad`` (P and -P count as one when
    ``symmetric``, as for the paper's objective).

    The fast objective can misrank two basins whose Y differ by less than its
    error; these are the ones to look at again on the exact objective."""
    finite = np.flatnonzero(np.isfinite(y))
    keep = finite[np.argsort(y[finite], kind="stable")[:pool]]
    d = directions_from_angles(x[keep, 0], x[keep, 1])
    chosen: list[np.ndarray] = []
    limit = math.cos(separation_rad)
    for row in d:
        if all((abs(float(row @ c)) if symmetric else float(row @ c)) < limit for c in chosen):
            chosen.append(row)
            if len(chosen) == count:
                break
    return np.array(chosen).reshape(-1, 3)


def dominant_normals(mesh: Mesh, count: int) -> np.ndarray:
    """Directions of the largest flat faces (facets grouped by normal), up to ``count``.

    Returns (k, 3) unit vectors; P and -P are the same for the objective. Only
    groups of at least 1 % of the surface count. Facets are first summed into
    hash buckets of their rounded normal (a bucket's area bounds that of every
    group in it), so only the facets of heavy buckets are grouped exactly.
    """
    q = np.round(mesh.face_normals * 1e4).astype(np.int64) + 10001
    keys = (q[:, 0] * 20003 + q[:, 1]) * 20003 + q[:, 2]
    least = 0.01 * mesh.area_mm2
    bucket = keys % _NORMAL_BUCKETS
    heavy = np.bincount(bucket, weights=mesh.face_areas, minlength=_NORMAL_BUCKETS) >= least
    rows = np.flatnonzero(heavy[bucket])
    if not len(rows):
        return np.empty((0, 3))
    _, group = np.unique(keys[rows], return_inverse=True)
    group = group.ravel()
    areas, normals = mesh.face_areas[rows], mesh.face_normals[rows]
    area = np.bincount(group, weights=areas)
    order = np.argsort(area)[::-1][:count]
    order = order[area[order] > least]
    vec = np.stack([np.bincount(group, weights=areas * normals[:, i])
                    for i in range(3)], axis=1)[order]
    return vec / np.linalg.norm(vec, axis=1, keepdims=True)


class ExactDirectionObjective:
    """Y at its best h for many directions on the exact facets (single
    precision, a matrix product), with the feasibility rule."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.count = 0

    def __call__(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.atleast_2d(directions)
        self.count += len(d)
        model = self.problem.model
        return self.problem.at_best_h(d, model.stepped_exact32(d), model.height(d))


def exact_at_best_h(problem: Problem, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Y, h*) in double precision for a few directions."""
    d = np.atleast_2d(np.asarray(directions, dtype=np.float64))
    if problem.model.printable:
        return problem.terms_at_best_h(d, problem.model.terms_exact(d))
    s, height = problem.model.exact_few(d)
    return problem.at_best_h(d, s, height)


def polish(problem: Problem, direction: np.ndarray, start_step_rad: float = math.radians(1.0),
           end_step_rad: float = POLISH_END_STEP_RAD) -> tuple[np.ndarray, float, float, int]:
    """Pattern search on the sphere around ``direction`` with h = h*(P), on the
    exact objective (see :func:`gcode.kernels.polish`).

    Returns (direction, Y, h, evaluations).
    """
    from gcode import kernels

    model = problem.model
    radius = max(_POLISH_RADIUS, 2.0 * start_step_rad)
    d, y, h, count = kernels.polish(
        np.asarray(direction, dtype=np.float64), float(start_step_rad), float(end_step_rad),
        radius, model.coef, problem.h_min, problem.h_max, problem.z_step,
        model.flat_tolerance_rad, model.facets_arrays, model.hull_arrays, problem.fit_arrays())
    return d, float(y), float(h), int(count)


def optimize(mesh: Mesh, objective: ObjectiveSettings, optimizer: OptimizerSettings,
             printer: PrinterSettings) -> Orientation:
    """Pick the build direction and layer height that minimise Y (eq. 1)."""
    start = time.perf_counter()
    problem = make_problem(mesh, objective, optimizer, printer)
    printable = problem.model.printable
    rng = np.random.default_rng(optimizer.seed)
    evaluations = 0

    initial = None
    screened = np.empty((0, 3))
    normals = dominant_normals(mesh, _SEED_NORMALS)
    if optimizer.seed_facet_normals:
        # dominant flat faces, the axes, and the best basins of a coarse screen of
        # the fast objective over the sphere start the population
        screened = screen(problem, _SCREEN_DIRECTIONS, _BASINS)
        evaluations += _SCREEN_DIRECTIONS
        seeds = np.vstack([normals, np.eye(3), screened])
        initial = _members_at(problem, seeds)[: max(1, optimizer.population // 2)]

    trace = gso(problem, optimizer, rng, initial)
    evaluations += trace.evaluations
    direction = directions_from_angles(trace.best_x[0], trace.best_x[1])
    layer_height = float(trace.best_x[2])
    if optimizer.polish or problem.z_step > 0 or not math.isfinite(trace.best_y):
        if math.isfinite(trace.best_y):
            # the best basins seen, ranked again on the exact objective: the fast
            # objective can misrank basins whose Y differ by less than its error
            candidates = np.vstack([trace.basins(_BASINS, math.radians(3.0),
                                                 symmetric=not printable), screened])
        else:
            candidates = _fallback_directions(mesh)
        cy, ch = exact_at_best_h(problem, candidates)
        evaluations += len(candidates)
        order = np.argsort(cy)[:_FINALISTS]
        if not math.isfinite(cy[order[0]]):
            raise _does_not_fit(mesh, printer)
        direction, layer_height = candidates[order[0]], float(ch[order[0]])
        if optimizer.polish:
            finalists = []
            for i in order:
                if math.isfinite(cy[i]):
                    finalists.append(polish(problem, candidates[i],
                                            end_step_rad=FINALIST_END_STEP_RAD))
                    evaluations += finalists[-1][3]
            winner = min(finalists, key=lambda r: r[1])[0]
            direction, _, layer_height, count = polish(problem, winner,
                                                       start_step_rad=_WINNER_START_STEP_RAD)
            evaluations += count

    direction = np.asarray(direction, dtype=np.float64)
    if optimizer.polish or problem.z_step > 0:
        # h* in double precision for the final direction; never worse than the
        # model as placed (+Z), which is always a candidate
        finals = [direction, np.array([0.0, 0.0, 1.0])]
        if printable:
            # P and -P differ (support, bed contact): both sides are candidates
            finals.append(-direction)
        if len(normals):
            # a flat face within the polish's last steps lands exactly on the bed
            near = normals[np.argmax(np.abs(normals @ direction))]
            if abs(near @ direction) > math.cos(FACE_SNAP_RAD):
                finals.insert(1, near * np.sign(near @ direction))
        both = np.vstack(finals)
        y, h = exact_at_best_h(problem, both)
        pick = int(np.argmin(y))
        direction, layer_height = both[pick], float(h[pick])
    if problem.fit is not None:
        height = float(problem.model.height(direction)[0])
        if not problem.fit.feasible(np.atleast_2d(direction), np.array([height]))[0]:
            raise _does_not_fit(mesh, printer)
    if not printable:
        direction = _bed_side_down(mesh, direction, objective)
    snapped = direction
    if optimizer.polish:
        # the paper's form: only a face that touches the bed (eq. 9 prefers the edge
        # of the tolerance of a face off the bed, and the comparison keeps eq. 9)
        snapped = snap_to_bed_face(mesh, direction, objective.flat_tolerance_deg,
                                   problem.model.hull, bed_only=not printable)
    if snapped is not direction:
        # eq. 9 calls the face flat anywhere within the tolerance; the bed needs
        # it exactly: the face's own normal, at its own best h
        _, h = exact_at_best_h(problem, snapped)
        fits = problem.fit is None or problem.fit.feasible(
            np.atleast_2d(snapped), problem.model.height(snapped))[0]
        if fits:
            direction, layer_height = snapped, float(h[0])
    if printable and objective.keep_as_given_s > 0:
        direction, layer_height = _kept_as_given(problem, direction, layer_height,
                                                 objective.keep_as_given_s)
    seconds = time.perf_counter() - start
    return _orientation(mesh, direction, layer_height, objective, printer,
                        evaluations=evaluations, seconds=seconds,
                        history=trace.history, method="gso")


def _members_at(problem: Problem, directions: np.ndarray) -> np.ndarray:
    """Population rows [theta1, theta2, h*] for directions."""
    t1, t2 = angles_from_directions(directions)
    model = problem.model
    if model.printable:
        h = terms_layer_height(model.terms_fast(directions), model.coef, problem.h_min,
                               problem.h_max)
    else:
        s, height = model.fast(directions)
        h = best_layer_height(s, height, model.k1, model.k2, problem.h_min, problem.h_max)
    return np.stack([t1, t2, h], axis=1)


def screen(problem: Problem, count: int, basins_wanted: int) -> np.ndarray:
    """The best ``basins_wanted`` distinct directions of a Fibonacci grid of
    ``count`` on the fast objective (each at its best h)."""
    model = problem.model
    # P and -P differ in the printable form: the whole sphere
    d = fibonacci_directions(count, hemisphere=not model.printable)
    if model.printable:
        y, h = problem.terms_at_best_h(d, model.terms_fast(d), snap=False)
    else:
        s, height = model.fast(d)
        y, h = problem.at_best_h(d, s, height, snap=False)
    t1, t2 = angles_from_directions(d)
    return basins(np.stack([t1, t2, h], axis=1), y, basins_wanted, math.radians(6.0),
                  pool=8 * basins_wanted, symmetric=not model.printable)


def _fallback_directions(mesh: Mesh) -> np.ndarray:
    """A dense, even set of directions (half sphere) plus the dominant normals."""
    return np.vstack([dominant_normals(mesh, _SEED_NORMALS), fibonacci_directions(4000)])


def fibonacci_directions(count: int, hemisphere: bool = True) -> np.ndarray:
    """``count`` nearly even unit vectors (upper half sphere when ``hemisphere``)."""
    i = np.arange(count) + 0.5
    z = 1.0 - i / count if hemisphere else 1.0 - 2.0 * i / count
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _does_not_fit(mesh: Mesh, printer: PrinterSettings) -> InputError:
    x, y, z = mesh.extents_mm
    return InputError(f"{mesh.name}: does not fit the build volume in any direction: model "
                      f"{x:.1f} x {y:.1f} x {z:.1f} mm, build volume {printer.bed_x_mm:g} x "
                      f"{printer.bed_y_mm:g} x {printer.max_z_mm:g} mm")


def _kept_as_given(problem: Problem, direction: np.ndarray, layer_height: float,
                   tolerance_s: float) -> tuple[np.ndarray, float]:
    """+Z (the model as given) at its own best h where its Y is within ``tolerance_s``
    of the chosen direction's (a tie: the part prints as drawn); else the choice."""
    up = np.array([0.0, 0.0, 1.0])
    if np.array_equal(direction, up):
        return direction, layer_height
    y, h = exact_at_best_h(problem, np.vstack([direction, up]))
    if math.isfinite(y[1]) and y[1] <= y[0] + tolerance_s:
        return up, float(h[1])
    return direction, layer_height


def _bed_side_down(mesh: Mesh, direction: np.ndarray, objective: ObjectiveSettings) -> np.ndarray:
    """Choose between P and -P (equal for the objective): the side with more
    flat area at the lowest level goes on the bed; on a tie, keep the sign
    closest to the model's own +Z."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    tol = math.cos(math.radians(max(objective.flat_tolerance_deg, 0.5)))
    height = mesh.vertices @ d
    lo, hi = height.min(), height.max()
    eps = ON_BED_HEIGHT_REL * max(hi - lo, ZERO_LENGTH_MM)
    cos = mesh.face_normals @ d
    down_rows, up_rows = np.flatnonzero(cos < -tol), np.flatnonzero(cos > tol)
    down_centre = height[mesh.faces[down_rows]].mean(axis=1)
    up_centre = height[mesh.faces[up_rows]].mean(axis=1)
    down = float(mesh.face_areas[down_rows][down_centre <= lo + eps].sum())   # on the bed as is
    up = float(mesh.face_areas[up_rows][up_centre >= hi - eps].sum())   # on the bed if flipped
    if up > down * 1.0001 or (abs(up - down) <= EQUAL_AREA_REL * mesh.area_mm2 and d[2] < 0):
        return -d
    return d


def snap_to_bed_face(mesh: Mesh, direction: np.ndarray, flat_tolerance_deg: float,
                     hull: np.ndarray, bed_only: bool = False) -> np.ndarray:
    """The build direction exactly opposite a flat face that lies within
    ``flat_tolerance_deg`` of facing straight down; ``direction`` itself (the
    same object) when none does.

    A facet lies on the bed when its plane is the part's extreme along its normal
    (within 1e-4 mm). Among the facets in the tolerance, grouped by normal (to 1e-6),
    the group with the most area on the bed wins, and with it every facet on the bed
    joined to it through shared vertices: one face of several normals, each within
    the tolerance (an open scan's bottom faceted as a shallow cone, 0.3 degree a
    facet). Its normal is the area-weighted mean of its facets'; the face is taken
    again about that normal until it keeps its facets (a facet of a cone first out of
    the tolerance comes in). When no facet touches the bed, the largest group (unless
    ``bed_only``). An axis-aligned face gives components exactly 0 and +-1
    (components below 1e-12, rounding noise of the normals, are 0). ``hull`` (m, 3)
    are the convex-hull vertices.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    tol = math.radians(max(flat_tolerance_deg, FLAT_FACE_DEG))
    axis, face, n = d, None, None
    for _ in range(_FACE_ROUNDS):
        rows = np.flatnonzero(mesh.face_normals @ axis < -math.cos(tol))
        if not len(rows):
            break
        normals, areas = mesh.face_normals[rows], mesh.face_areas[rows]
        offset = np.einsum("ij,ij->i", normals, mesh.vertices[mesh.faces[rows, 0]])
        on_bed = offset >= (normals @ hull.T).max(axis=1) - FACE_ON_BED_MM
        _, group = np.unique(np.round(normals * 1e6).astype(np.int64), axis=0,
                             return_inverse=True)
        group = group.ravel()
        bed_area = np.bincount(group, weights=areas * on_bed)
        if bed_area.max() <= 0:
            if face is None and not bed_only:
                best = int(np.argmax(np.bincount(group, weights=areas)))
                mine = group == best
                n = (normals[mine] * areas[mine, None]).sum(axis=0)
            break
        mine = _joined(mesh.faces[rows], group == int(np.argmax(bed_area)), on_bed)
        if face is not None and np.array_equal(rows[mine], face):
            break
        face = rows[mine]
        n = (normals[mine] * areas[mine, None]).sum(axis=0)
        axis = -n / np.linalg.norm(n)
    if n is None:
        return direction
    snapped = -n / np.linalg.norm(n)
    snapped[np.abs(snapped) < ZERO_NORM] = 0.0      # rounding noise of the facet normals
    snapped = snapped / np.linalg.norm(snapped) + 0.0     # + 0.0: no negative zeros
    if np.array_equal(snapped, d):
        return direction
    return snapped


_FACE_ROUNDS = 8         # the face on the bed is taken again about its own normal at most this often


def _joined(corners: np.ndarray, seed: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Which facets (rows of ``corners``, (k, 3) vertex indices) are ``seed`` or ``keep``
    facets joined to a seed facet through shared vertices over ``keep`` facets."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    inside = seed | keep
    k = len(corners)
    verts, local = np.unique(corners, return_inverse=True)
    local = local.reshape(-1, 3)
    rows = np.repeat(np.flatnonzero(inside), 3)
    cols = k + local[inside].ravel()
    # facets and vertices as one graph: a facet joins its three corners
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(k + len(verts),) * 2)
    _, label = connected_components(graph, directed=False)
    return inside & np.isin(label[:k], np.unique(label[:k][seed]))


# a support region larger than this share of the part's volume is warned about
SUPPORT_WARNING_SHARE = 0.2


def _orientation(mesh: Mesh, direction: np.ndarray, layer_height_mm: float,
                 objective: ObjectiveSettings, printer: PrinterSettings, *, evaluations: int,
                 seconds: float, history: tuple[float, ...], method: str) -> Orientation:
    from gcode.objective import evaluate_terms

    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d) + 0.0        # + 0.0: no negative zeros
    terms = evaluate_terms(mesh, d, layer_height_mm, objective)
    t1, t2 = angles_from_directions(d)
    return Orientation(direction=(float(d[0]), float(d[1]), float(d[2])),
                       theta1_rad=float(t1), theta2_rad=float(t2),
                       layer_height_mm=float(layer_height_mm),
                       volume_error_mm3=terms.volume_error_mm3, layers=terms.layers,
                       height_mm=terms.height_mm, objective=terms.objective,
                       objective_as_placed=objective_as_placed(mesh, objective, printer),
                       evaluations=int(evaluations), seconds=float(seconds), history=history,
                       method=method, objective_form=objective.form,
                       ridge_error_mm3=terms.ridge_error_mm3, time_s=terms.time_s,
                       support_mm3=terms.support_mm3, bed_contact_mm2=terms.bed_contact_mm2,
                       warnings=orientation_warnings(mesh, terms, objective))


def orientation_warnings(mesh: Mesh, terms, objective: ObjectiveSettings) -> tuple[str, ...]:
    """A part that still needs much support, or stands on little flat face."""
    out = []
    volume = abs(mesh.volume_mm3)
    if volume > 0 and terms.support_mm3 > SUPPORT_WARNING_SHARE * volume:
        out.append(f"needs much support: the region under its overhangs (beyond "
                   f"{objective.overhang_angle_deg:g} deg from vertical) is an estimated "
                   f"{terms.support_mm3:,.0f} mm^3, {terms.support_mm3 / volume:.0%} of the "
                   f"part's volume")
    if terms.bed_contact_mm2 < objective.bed_contact_target_mm2:
        out.append(f"stands on {terms.bed_contact_mm2:.0f} mm^2 of flat face (less than "
                   f"objective.bed_contact_target_mm2 = {objective.bed_contact_target_mm2:g}): "
                   f"a brim would hold it")
    return tuple(out)


def objective_as_placed(mesh: Mesh, objective: ObjectiveSettings, printer: PrinterSettings) -> float:
    """Y for P = +Z (the model as placed) at its own best layer height."""
    return evaluate_direction(mesh, (0.0, 0.0, 1.0), objective, printer)[0]


def evaluate_direction(mesh: Mesh, direction, objective: ObjectiveSettings,
                       printer: PrinterSettings) -> tuple[float, float]:
    """(Y, h*) for one direction with h at its closed-form optimum (snapped to z_step)."""
    from gcode.objective import coefficients, evaluate as exact_evaluate, evaluate_terms

    if objective.printable:
        t1 = evaluate_terms(mesh, direction, 1.0, objective)
        terms = np.array([[2.0 * t1.volume_error_mm3], [t1.height_mm], [t1.support_mm3],
                          [t1.bed_contact_mm2]])
        coef = coefficients(mesh, objective)
        h = terms_layer_height(terms, coef, printer.min_layer_height_mm,
                               printer.max_layer_height_mm, printer.z_step_mm)
        return float(terms_objective(terms, h, coef)[0]), float(h[0])
    _, _, _, height = exact_evaluate(mesh, direction, 1.0, objective)
    dv1, _, _, _ = exact_evaluate(mesh, direction, 2.0, objective)   # dV at h = 2 is S
    h = float(best_layer_height(np.array([dv1]), np.array([height]), objective.k1, objective.k2,
                                printer.min_layer_height_mm, printer.max_layer_height_mm,
                                printer.z_step_mm)[0])
    _, _, y, _ = exact_evaluate(mesh, direction, h, objective)
    return y, h


def evaluate_fixed(mesh: Mesh, direction, layer_height_mm: float | None,
                   objective: ObjectiveSettings, printer: PrinterSettings | None = None
                   ) -> Orientation:
    """An :class:`Orientation` for a given direction (``--no-optimize``) and
    layer height (None: the best h for that direction)."""
    printer = printer or PrinterSettings()
    start = time.perf_counter()
    if layer_height_mm is None:
        _, layer_height_mm = evaluate_direction(mesh, direction, objective, printer)
    return _orientation(mesh, np.asarray(direction, dtype=np.float64), float(layer_height_mm),
                        objective, printer, evaluations=1, seconds=time.perf_counter() - start,
                        history=(), method="fixed")
