"""The paper's comparison methods (section 4.3) and a dense-grid reference.

* DS: direct slicing, the model as placed (+Z), uniform h = h_min;
* AAD: adaptive slicing as placed (the slicer's :func:`gcode.slicer.adaptive_plan`);
* NSGA: NSGA-II (Deb et al. 2002) over X = [theta1, theta2, h]; with the paper's
  reference [10] it minimises the volume error alone, which makes it a
  single-objective run of the same algorithm (non-dominated rank = order);
* the reference optimum of Y: a dense direction grid evaluated exactly, each
  direction at its closed-form h*, refined by the optimizer's exact polish.

These are analysis tools, not pipeline stages: ``slicerd compare`` uses them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from gcode.objective import directions_from_angles
from gcode.optimizer import (DIMENSIONS, ExactDirectionObjective, Problem, dominant_normals,
                             fibonacci_directions, keep_inside, polish)
from gcode.settings import ObjectiveSettings
from gcode.types import LayerPlan, Mesh, PlacedMesh


@dataclass(frozen=True)
class SearchResult:
    """A search's answer before it is evaluated exactly."""

    direction: tuple[float, float, float]
    layer_height_mm: float
    evaluations: int
    seconds: float
    history_objective: tuple[float, ...]   # best-so-far Y per generation/iteration
    history_target: tuple[float, ...]      # best-so-far of what the method minimises


# ---------------------------------------------------------------------------
# NSGA-II

def fast_non_dominated_sort(f: np.ndarray) -> np.ndarray:
    """Front index (0 = non-dominated) of each row of ``f (n, m)``, minimising."""
    n = len(f)
    if f.shape[1] == 1:
        # one objective: fronts are the distinct values in order
        _, rank = np.unique(f[:, 0], return_inverse=True)
        return rank.ravel()
    le = (f[:, None, :] <= f[None, :, :]).all(axis=2)
    lt = (f[:, None, :] < f[None, :, :]).any(axis=2)
    dominates = le & lt                                   # [i, j]: i dominates j
    count = dominates.sum(axis=0)                         # how many dominate j
    rank = np.full(n, -1)
    front = np.flatnonzero(count == 0)
    level = 0
    while len(front):
        rank[front] = level
        count = count - dominates[front].sum(axis=0)
        count[rank >= 0] = -1
        front = np.flatnonzero(count == 0)
        level += 1
    return rank


def crowding_distance(f: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """Crowding distance of each row within its front (boundary rows: inf)."""
    dist = np.zeros(len(f))
    for r in np.unique(rank):
        idx = np.flatnonzero(rank == r)
        if len(idx) <= 2:
            dist[idx] = np.inf
            continue
        for m in range(f.shape[1]):
            order = idx[np.argsort(f[idx, m], kind="stable")]
            span = f[order[-1], m] - f[order[0], m]
            dist[order[0]] = dist[order[-1]] = np.inf
            if span > 0:
                dist[order[1:-1]] += (f[order[2:], m] - f[order[:-2], m]) / span
    return dist


def _tournament(rng, rank, crowd, count):
    a = rng.integers(0, len(rank), count)
    b = rng.integers(0, len(rank), count)
    better_a = (rank[a] < rank[b]) | ((rank[a] == rank[b]) & (crowd[a] >= crowd[b]))
    return np.where(better_a, a, b)


def _sbx(rng, p1, p2, lower, upper, eta, prob):
    """Simulated binary crossover (bounded), per variable with probability 0.5."""
    n, d = p1.shape
    u = rng.random((n, d))
    beta = np.where(u <= 0.5, (2 * u) ** (1 / (eta + 1)), (1 / (2 * (1 - u))) ** (1 / (eta + 1)))
    swap = (rng.random((n, 1)) < prob) & (rng.random((n, d)) < 0.5)
    c1 = np.where(swap, 0.5 * ((1 + beta) * p1 + (1 - beta) * p2), p1)
    c2 = np.where(swap, 0.5 * ((1 - beta) * p1 + (1 + beta) * p2), p2)
    return np.clip(c1, lower, upper), np.clip(c2, lower, upper)


def _polynomial_mutation(rng, x, lower, upper, eta, prob):
    n, d = x.shape
    span = upper - lower
    u = rng.random((n, d))
    delta = np.where(u < 0.5, (2 * u) ** (1 / (eta + 1)) - 1, 1 - (2 * (1 - u)) ** (1 / (eta + 1)))
    mutate = rng.random((n, d)) < prob
    return np.clip(x + np.where(mutate, delta * span, 0.0), lower, upper)


def nsga2(problem: Problem, objectives: tuple[str, ...], population: int, generations: int,
          seed: int, crossover_eta: float = 15.0, mutation_eta: float = 20.0,
          crossover_prob: float = 0.9) -> SearchResult:
    """NSGA-II over [theta1, theta2, h] minimising ``objectives`` (names from
    ``volume_error``, ``layers``, ``objective``) on the optimizer's fast path.

    Returns the member best in the first objective of the final population.
    """
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    lower, upper = problem.lower, problem.upper
    model = problem.model
    evaluations = 0

    def evaluate(x):
        nonlocal evaluations
        evaluations += len(x)
        d = directions_from_angles(x[:, 0], x[:, 1])
        dv, t, y = model.combine(*model.fast(d), x[:, 2])
        named = {"volume_error": dv, "layers": t, "objective": y}
        return np.stack([named[o] for o in objectives], axis=1), y

    x = lower + rng.random((population, DIMENSIONS)) * (upper - lower)
    f, y = evaluate(x)
    best_y, best_target = float(y.min()), float(f[:, 0].min())
    hist_y, hist_t = [], []
    for _ in range(generations):
        rank = fast_non_dominated_sort(f)
        crowd = crowding_distance(f, rank)
        parents = _tournament(rng, rank, crowd, population)
        p1, p2 = x[parents[0::2]], x[parents[1::2]]
        c1, c2 = _sbx(rng, p1, p2, lower, upper, crossover_eta, crossover_prob)
        children = _polynomial_mutation(rng, np.vstack([c1, c2])[:population], lower, upper,
                                        mutation_eta, 1.0 / DIMENSIONS)
        children = keep_inside(children, problem)
        cf, cy = evaluate(children)
        # elitist survival: best fronts of parents + children, crowding to break ties
        x_all, f_all = np.vstack([x, children]), np.vstack([f, cf])
        y_all = np.concatenate([y, cy])
        r_all = fast_non_dominated_sort(f_all)
        c_all = crowding_distance(f_all, r_all)
        order = np.lexsort((-c_all, r_all))[:population]
        x, f, y = x_all[order], f_all[order], y_all[order]
        best_y = min(best_y, float(cy.min()))
        best_target = min(best_target, float(cf[:, 0].min()))
        hist_y.append(best_y)
        hist_t.append(best_target)
    k = int(np.argmin(f[:, 0]))
    d = directions_from_angles(x[k, 0], x[k, 1])
    return SearchResult(direction=tuple(float(v) for v in d), layer_height_mm=float(x[k, 2]),
                        evaluations=evaluations, seconds=time.perf_counter() - start,
                        history_objective=tuple(hist_y), history_target=tuple(hist_t))


# ---------------------------------------------------------------------------
# reference optimum and Y over the sphere

def objective_map(problem: Problem, theta1: np.ndarray, theta2: np.ndarray) -> np.ndarray:
    """Exact Y at h*(P) on a (len(theta1), len(theta2)) grid of angles."""
    t1, t2 = np.meshgrid(theta1, theta2, indexing="ij")
    d = directions_from_angles(t1.ravel(), t2.ravel())
    exact = ExactDirectionObjective(problem)
    y = np.concatenate([exact(d[i:i + 2000])[0] for i in range(0, len(d), 2000)])
    return y.reshape(t1.shape)


def reference_optimum(problem: Problem, mesh: Mesh, grid: int = 20000, refine: int = 8
                      ) -> tuple[np.ndarray, float, float, int]:
    """(direction, h, Y, evaluations): the best of a dense Fibonacci grid of
    directions on the exact objective, the ``refine`` best polished.

    The grid also holds the axes and the normals of the 20 largest flat faces:
    eq. 9 makes Y drop exactly on a flat face's normal, a set no grid samples.
    """
    exact = ExactDirectionObjective(problem)
    d = np.vstack([fibonacci_directions(grid), np.eye(3), dominant_normals(mesh, 20)])
    y = np.concatenate([exact(d[i:i + 2000])[0] for i in range(0, len(d), 2000)])
    best, evaluations = None, exact.count
    for i in np.argsort(y)[:refine]:
        cand = polish(problem, d[i])
        evaluations += cand[3]
        if best is None or cand[1] < best[1]:
            best = cand
    direction, y_best, h, _ = best
    return direction, h, y_best, evaluations


# ---------------------------------------------------------------------------
# the paper's volume error for a layer plan

def plan_volume_error(placed: PlacedMesh, plan: LayerPlan, settings: ObjectiveSettings) -> float:
    """Eq. 8 generalised to layers of different heights: each facet steps with
    the height of the layer holding its centroid, dV = sum_j (h_j / 2) c_j A_j,
    with c_j = |P . N_j| for P = +Z of the placed mesh (0 inside the flat
    tolerance, eq. 9). Equal to eq. 8 for a uniform plan."""
    mesh = placed.mesh
    normals = mesh.face_normals @ np.asarray(placed.rotation).T
    c = np.abs(normals[:, 2])
    c[c > math.cos(math.radians(settings.flat_tolerance_deg))] = 0.0
    centroid_z = placed.vertices[mesh.faces][:, :, 2].mean(axis=1)
    tops = np.array([t for _, t in plan.layers])
    heights = np.array([t - b for b, t in plan.layers])
    layer = np.clip(np.searchsorted(tops, centroid_z), 0, len(tops) - 1)
    return float(np.sum(heights[layer] / 2 * c * mesh.face_areas))
