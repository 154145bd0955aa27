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

import math
import time
from dataclasses import dataclass

import numpy as np

from gcode.errors import InputError
from gcode.objective import (ObjectiveModel, angles_from_directions, best_layer_height,
                             build_model, directions_from_angles)
from gcode.settings import ObjectiveSettings, OptimizerSettings, PrinterSettings
from gcode.types import Mesh, Orientation

DIMENSIONS = 3  # theta1, theta2, h
_SEED_NORMALS = 6        # at most this many members start on dominant facet normals
_FIT_ANGLES = 36         # footprint orientations tried when checking the bed fit
_BASINS = 8              # archived basins re-ranked on the exact objective
_SCREEN_DIRECTIONS = 2000  # coarse screen of the sphere that seeds the population
_FINALISTS = 5           # basins polished coarsely on the exact objective


@dataclass(frozen=True, eq=False)
class Problem:
    """One optimisation: the mesh's objective arrays and the bounds."""

    model: ObjectiveModel
    h_min: float
    h_max: float
    z_step: float
    fit: "FitCheck | None"

    @property
    def lower(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.h_min])

    @property
    def upper(self) -> np.ndarray:
        return np.array([math.pi, 2 * math.pi, self.h_max])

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

    def feasible(self, directions: np.ndarray, height: np.ndarray) -> np.ndarray:
        ok = height <= self.max_z + 1e-9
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
                   h_max=printer.max_layer_height_mm, z_step=printer.z_step_mm, fit=fit)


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


class Evaluator:
    """Counts evaluations and applies the feasibility rule."""

    def __init__(self, problem: Problem, exact: bool):
        self.problem = problem
        self.exact = exact
        self.count = 0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.count += len(x)
        model = self.problem.model
        sin, cos = np.sin(x[:, :2]), np.cos(x[:, :2])
        d = np.column_stack([sin[:, 0] * cos[:, 1], sin[:, 0] * sin[:, 1], cos[:, 0]])
        if self.exact:
            s, height = model.stepped_exact(d), model.height(d)
        else:
            s, height = model.stepped_fast(d), model.height_fast(d)
        _, _, y = model.combine(s, height, x[:, 2])
        if self.problem.fit is not None:
            y = np.where(self.problem.fit.feasible(d, height), y, np.inf)
        return y


def gso(problem: Problem, settings: OptimizerSettings, rng: np.random.Generator,
        evaluate: Evaluator, initial: np.ndarray | None = None
        ) -> tuple[np.ndarray, float, list[float]]:
    """Run GSO; returns (best X, best Y, best-so-far Y per iteration)."""
    n = settings.population
    lower, upper = problem.lower, problem.upper
    a = settings.head_constant_a or int(round(math.sqrt(DIMENSIONS + 1)))
    omega_max = math.pi / a ** 2          # maximum pursuit (search) angle
    gamma_max = math.pi / (2 * a ** 2)    # maximum turning angle
    d_max = float(np.linalg.norm(upper - lower))   # eq. 12

    x = lower + rng.random((n, DIMENSIONS)) * (upper - lower)
    if initial is not None and len(initial):
        m = min(len(initial), n)
        x[:m] = initial[:m]
    x = keep_inside(x, problem)
    heads = np.full((n, DIMENSIONS - 1), settings.initial_head_angle_rad)
    fitness = evaluate(x)

    best = int(np.argmin(fitness))
    best_x, best_y = x[best].copy(), float(fitness[best])
    history: list[float] = []
    archive = Archive()
    archive.add(x, fitness)
    failures = 0
    head_memory = [heads[best].copy()]
    n_scroungers = int(round(settings.scrounger_fraction * (n - 1)))

    others_buf = np.empty(n - 1, dtype=np.int64)
    for _ in range(settings.iterations):
        producer = int(np.argmin(fitness))
        xp = x[producer].copy()
        # producer: zero, right and left scans (eq. 13)
        r1 = rng.standard_normal()
        r2 = rng.random(DIMENSIONS - 1)
        phi = heads[producer]
        scan_angles = np.stack([phi, phi + r2 * omega_max / 2, phi - r2 * omega_max / 2])
        scans = xp + r1 * d_max * head_direction(scan_angles)

        others_buf[:producer] = np.arange(producer)
        others_buf[producer:] = np.arange(producer + 1, n)
        others = rng.permutation(others_buf)
        scroungers, rangers = others[:n_scroungers], others[n_scroungers:]
        # scroungers follow the producer's position of this iteration (eq. 16)
        r3 = rng.random((len(scroungers), DIMENSIONS))
        x[scroungers] = x[scroungers] + r3 * (xp - x[scroungers])
        # rangers turn and walk at random (eqs. 17-19)
        heads[rangers] += rng.random((len(rangers), DIMENSIONS - 1)) * gamma_max
        dist = a * rng.standard_normal(len(rangers)) * d_max
        x[rangers] = x[rangers] + dist[:, None] * head_direction(heads[rangers])

        # one batch: the three scans and every moved member
        batch = keep_inside(np.vstack([scans, x[others]]), problem)
        batch_y = evaluate(batch)
        scans, scan_y = batch[:3], batch_y[:3]
        x[others], fitness[others] = batch[3:], batch_y[3:]
        archive.add(batch, batch_y)

        k = int(np.argmin(scan_y))
        if scan_y[k] < fitness[producer]:
            x[producer] = scans[k]
            fitness[producer] = scan_y[k]
            heads[producer] = scan_angles[k]
            failures = 0
            head_memory = [heads[producer].copy()]
        else:
            heads[producer] = phi + rng.random(DIMENSIONS - 1) * gamma_max   # eq. 14
            failures += 1
            head_memory.append(heads[producer].copy())
            if failures >= a:                                                # eq. 15
                heads[producer] = head_memory[-1 - a]
                failures = 0
                head_memory = [heads[producer].copy()]

        k = int(np.argmin(fitness))
        if fitness[k] < best_y:
            best_y, best_x = float(fitness[k]), x[k].copy()
        history.append(best_y)
    return best_x, best_y, history, archive


class Archive:
    """The best points a search has evaluated, for a second look on the exact
    objective: the fast objective can misrank two basins whose Y differ by
    less than its error."""

    def __init__(self, size: int = 64):
        self.size = size
        self.x = np.empty((0, DIMENSIONS))
        self.y = np.empty(0)

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        xs = np.vstack([self.x, x])
        ys = np.concatenate([self.y, y])
        keep = np.argsort(ys)[: self.size]
        self.x, self.y = xs[keep], ys[keep]

    def basins(self, count: int, separation_rad: float) -> np.ndarray:
        """Up to ``count`` directions, best first, pairwise farther apart than
        ``separation_rad`` (P and -P count as one)."""
        finite = np.isfinite(self.y)
        d = directions_from_angles(self.x[finite, 0], self.x[finite, 1])
        chosen: list[np.ndarray] = []
        limit = math.cos(separation_rad)
        for row in d:
            if all(abs(float(row @ c)) < limit for c in chosen):
                chosen.append(row)
                if len(chosen) == count:
                    break
        return np.array(chosen).reshape(-1, 3)


def dominant_normals(mesh: Mesh, count: int) -> np.ndarray:
    """Directions of the largest flat faces (facets grouped by normal), up to ``count``.

    Returns (k, 3) unit vectors; P and -P are the same for the objective.
    """
    q = np.round(mesh.face_normals * 1e4).astype(np.int64) + 10001
    _, group = np.unique((q[:, 0] * 20003 + q[:, 1]) * 20003 + q[:, 2], return_inverse=True)
    group = group.ravel()
    area = np.bincount(group, weights=mesh.face_areas)
    order = np.argsort(area)[::-1][:count]
    order = order[area[order] > 0.01 * mesh.area_mm2]
    vec = np.stack([np.bincount(group, weights=mesh.face_areas * mesh.face_normals[:, i])
                    for i in range(3)], axis=1)[order]
    return vec / np.linalg.norm(vec, axis=1, keepdims=True)


class ExactDirectionObjective:
    """Y at its best h for directions on the exact facets (single precision),
    with the feasibility rule."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.count = 0

    def __call__(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = np.atleast_2d(directions)
        self.count += len(d)
        model = self.problem.model
        return self.problem.at_best_h(d, model.stepped_exact32(d), model.height(d))


def polish(objective: ExactDirectionObjective, direction: np.ndarray,
           start_step_rad: float = math.radians(1.0), end_step_rad: float = 1e-5
           ) -> tuple[np.ndarray, float, float]:
    """Pattern search on the sphere around ``direction`` with h = h*(P).

    Tries the 8 neighbours at the current step in one batch; moves to the best
    if it improves, else halves the step. Returns (direction, Y, h).
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    y, h = objective(d)
    y, h = float(y[0]), float(h[0])
    step = start_step_rad
    ring = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]],
                    dtype=np.float64)
    ring[4:] /= math.sqrt(2.0)
    while step > end_step_rad:
        u, v = _tangent_basis(d[None, :])
        cand = d + step * (ring[:, :1] * u + ring[:, 1:] * v)
        cand /= np.linalg.norm(cand, axis=1, keepdims=True)
        cy, ch = objective(cand)
        k = int(np.argmin(cy))
        if cy[k] < y:
            d, y, h = cand[k], float(cy[k]), float(ch[k])
            step *= 1.5
        else:
            step *= 0.5
    return d, y, h


def optimize(mesh: Mesh, objective: ObjectiveSettings, optimizer: OptimizerSettings,
             printer: PrinterSettings) -> Orientation:
    """Pick the build direction and layer height that minimise Y (eq. 1)."""
    start = time.perf_counter()
    problem = make_problem(mesh, objective, optimizer, printer)
    rng = np.random.default_rng(optimizer.seed)
    evaluate = Evaluator(problem, exact=optimizer.normal_bins == 0)
    exact = ExactDirectionObjective(problem)

    initial = None
    screened = np.empty((0, 3))
    normals = dominant_normals(mesh, _SEED_NORMALS)
    if optimizer.seed_facet_normals:
        # dominant flat faces, the axes, and the best basins of a coarse screen of
        # the fast objective over the sphere start the population
        screened = screen(problem, evaluate, _SCREEN_DIRECTIONS, _BASINS)
        seeds = np.vstack([normals, np.eye(3), screened])
        initial = _members_at(problem, seeds)[: max(1, optimizer.population // 2)]

    best_x, best_y, history, archive = gso(problem, optimizer, rng, evaluate, initial)
    direction = directions_from_angles(best_x[0], best_x[1])
    layer_height = float(best_x[2])
    if optimizer.polish or problem.z_step > 0 or not math.isfinite(best_y):
        if math.isfinite(best_y):
            # the best basins seen, ranked again on the exact objective: the fast
            # objective can misrank basins whose Y differ by less than its error
            candidates = np.vstack([archive.basins(_BASINS, math.radians(3.0)), screened])
        else:
            candidates = _fallback_directions(mesh)
        cy, ch = exact(candidates)
        order = np.argsort(cy)[:_FINALISTS]
        if not math.isfinite(cy[order[0]]):
            raise _does_not_fit(mesh, printer)
        direction, layer_height = candidates[order[0]], float(ch[order[0]])
        if optimizer.polish:
            finalists = [polish(exact, candidates[i], end_step_rad=1e-3) for i in order
                         if math.isfinite(cy[i])]
            winner = min(finalists, key=lambda r: r[1])[0]
            direction, _, layer_height = polish(exact, winner, start_step_rad=2e-3)

    direction = np.asarray(direction, dtype=np.float64)
    if optimizer.polish or problem.z_step > 0:
        # h* in double precision for the final direction; never worse than the
        # model as placed (+Z), which is always a candidate
        model = problem.model
        finals = [direction, np.array([0.0, 0.0, 1.0])]
        if len(normals):
            # a flat face within the polish's last steps lands exactly on the bed
            near = normals[np.argmax(np.abs(normals @ direction))]
            if abs(near @ direction) > math.cos(1e-3):
                finals.insert(1, near * np.sign(near @ direction))
        both = np.vstack(finals)
        y, h = problem.at_best_h(both, model.stepped_exact(both), model.height(both))
        pick = int(np.argmin(y))
        direction, layer_height = both[pick], float(h[pick])
    if problem.fit is not None:
        height = float(problem.model.height(direction)[0])
        if not problem.fit.feasible(np.atleast_2d(direction), np.array([height]))[0]:
            raise _does_not_fit(mesh, printer)
    direction = _bed_side_down(mesh, direction, objective)
    seconds = time.perf_counter() - start
    return _orientation(mesh, direction, layer_height, objective, printer,
                        evaluations=evaluate.count + exact.count, seconds=seconds,
                        history=tuple(history), method="gso")


def _members_at(problem: Problem, directions: np.ndarray) -> np.ndarray:
    """Population rows [theta1, theta2, h*] for directions."""
    t1, t2 = angles_from_directions(directions)
    model = problem.model
    h = best_layer_height(model.stepped_fast(directions), model.height_fast(directions),
                          model.k1, model.k2, problem.h_min, problem.h_max)
    return np.stack([t1, t2, h], axis=1)


def screen(problem: Problem, evaluate: "Evaluator", count: int, basins: int) -> np.ndarray:
    """The best ``basins`` distinct directions of a Fibonacci grid of ``count``
    on the fast objective (each at its best h)."""
    d = fibonacci_directions(count)
    model = problem.model
    y, h = problem.at_best_h(d, model.stepped_fast(d), model.height_fast(d), snap=False)
    evaluate.count += count
    archive = Archive(size=8 * basins)
    t1, t2 = angles_from_directions(d)
    archive.add(np.stack([t1, t2, h], axis=1), y)
    return archive.basins(basins, math.radians(6.0))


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


def _bed_side_down(mesh: Mesh, direction: np.ndarray, objective: ObjectiveSettings) -> np.ndarray:
    """Choose between P and -P (equal for the objective): the side with more
    flat area at the lowest level goes on the bed; on a tie, keep the sign
    closest to the model's own +Z."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    tol = math.cos(math.radians(max(objective.flat_tolerance_deg, 0.5)))
    height = mesh.vertices @ d
    lo, hi = height.min(), height.max()
    eps = 1e-3 * max(hi - lo, 1e-9)
    centre = mesh.vertices[mesh.faces].mean(axis=1) @ d
    cos = mesh.face_normals @ d
    down = float(mesh.face_areas[(cos < -tol) & (centre <= lo + eps)].sum())   # on the bed as is
    up = float(mesh.face_areas[(cos > tol) & (centre >= hi - eps)].sum())      # on the bed if flipped
    if up > down * 1.0001 or (abs(up - down) <= 1e-9 * mesh.area_mm2 and d[2] < 0):
        return -d
    return d


def _orientation(mesh: Mesh, direction: np.ndarray, layer_height_mm: float,
                 objective: ObjectiveSettings, printer: PrinterSettings, *, evaluations: int,
                 seconds: float, history: tuple[float, ...], method: str) -> Orientation:
    from gcode.objective import evaluate as exact_evaluate

    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    dv, t, y, height = exact_evaluate(mesh, d, layer_height_mm, objective)
    t1, t2 = angles_from_directions(d)
    return Orientation(direction=(float(d[0]), float(d[1]), float(d[2])),
                       theta1_rad=float(t1), theta2_rad=float(t2),
                       layer_height_mm=float(layer_height_mm), volume_error_mm3=dv, layers=t,
                       height_mm=height, objective=y,
                       objective_as_placed=objective_as_placed(mesh, objective, printer),
                       evaluations=int(evaluations), seconds=float(seconds), history=history,
                       method=method)


def objective_as_placed(mesh: Mesh, objective: ObjectiveSettings, printer: PrinterSettings) -> float:
    """Y for P = +Z (the model as placed) at its own best layer height."""
    return evaluate_direction(mesh, (0.0, 0.0, 1.0), objective, printer)[0]


def evaluate_direction(mesh: Mesh, direction, objective: ObjectiveSettings,
                       printer: PrinterSettings) -> tuple[float, float]:
    """(Y, h*) for one direction with h at its closed-form optimum (snapped to z_step)."""
    from gcode.objective import evaluate as exact_evaluate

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
