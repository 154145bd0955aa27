"""Seams: where each wall loop starts (``toolpaths.seam_position``), as PrusaSlicer means them.

* ``nearest``: every loop starts at its vertex nearest the nozzle (the shortest travel).
* ``aligned`` (the default): an outer-wall loop starts at its point nearest the previous
  layer's seam nearest it, when one lies within :data:`_REACH_MM` of the loop, so the
  seams of consecutive layers stack into one line (as close as the two layers' walls
  are); a loop with none that near starts fresh: at its most concave corner (hidden in
  the part), else its sharpest convex one, else its rear point.
* ``rear``: an outer-wall loop starts at its rear point: the one nearest a point far
  behind the loop's middle (largest Y; on a flat back, its middle).
* ``random``: an outer-wall loop starts at a point drawn uniformly along it, from a
  generator seeded by the layer and the loop's place in it (the same G-code every run).

With any but ``nearest``, an island's inner walls start at their point nearest its outer
seam, so their seams sit behind it and the travel to the outer wall is short. A seam
that is not a vertex becomes one, unless a vertex lies within ``resolution_mm`` of it.
"""

from __future__ import annotations

import math

import numpy as np

#: aligned: a seam of the previous layer this near a loop (mm) is followed.
_REACH_MM = 3.0
#: aligned, fresh seams: a corner is the turn of the loop within this arc length (mm) on
#: each side of a vertex (an offset rounds a concave corner into an arc) ...
_CORNER_ARC_MM = 0.8
#: ... and counts when it turns by more than this.
_CORNER_DEG = 30.0
_RANDOM_SEED = 27


def _nearest_on_ring(body: np.ndarray, target: np.ndarray) -> tuple[int, float, float]:
    """(segment index k, parameter t, distance) of the point of the closed ring ``body``
    ((n, 2), first vertex not repeated) nearest ``target``: body[k] + t (body[k+1] - body[k])."""
    a = body
    b = np.roll(body, -1, axis=0)
    ab = b - a
    len2 = (ab ** 2).sum(axis=1)
    t = np.clip(((target - a) * ab).sum(axis=1) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
    p = a + t[:, None] * ab
    d2 = ((p - target) ** 2).sum(axis=1)
    k = int(np.argmin(d2))
    return k, float(t[k]), math.sqrt(float(d2[k]))


def ring_distance_mm(ring: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` (k, 2) to the closed ring (n, 2) (last = first)."""
    a, b = ring[:-1], ring[1:]
    ab = b - a
    len2 = np.where((ab ** 2).sum(axis=1) > 0, (ab ** 2).sum(axis=1), 1.0)
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab[None]).sum(axis=2) / len2[None], 0.0, 1.0)
    d2 = ((ap - t[..., None] * ab[None]) ** 2).sum(axis=2)
    return np.sqrt(d2.min(axis=1))


def start_at(ring: np.ndarray, target, resolution_mm: float) -> np.ndarray:
    """The closed ring (n, 2) (last = first) rotated to start at its point nearest
    ``target``: that point made a vertex unless one lies within ``resolution_mm`` of it."""
    body = ring[:-1]
    k, t, _ = _nearest_on_ring(body, np.asarray(target, dtype=np.float64))
    a, b = body[k], body[(k + 1) % len(body)]
    seg = float(np.hypot(*(b - a)))
    if t * seg <= resolution_mm:
        start = k
    elif (1.0 - t) * seg <= resolution_mm:
        start = (k + 1) % len(body)
    else:
        point = a + t * (b - a)
        body = np.concatenate([body[:k + 1], point[None, :], body[k + 1:]])
        start = k + 1
    body = np.concatenate([body[start:], body[:start]])
    return np.concatenate([body, body[:1]])


def start_nearest_vertex(ring: np.ndarray, position: np.ndarray) -> np.ndarray:
    """The closed ring rotated to start at its vertex nearest ``position``."""
    body = ring[:-1]
    k = int(np.argmin(((body - position) ** 2).sum(axis=1)))
    if k == 0:
        return ring
    body = np.concatenate([body[k:], body[:k]])
    return np.concatenate([body, body[:1]])


def _rear_target(ring: np.ndarray) -> np.ndarray:
    lo, hi = ring.min(axis=0), ring.max(axis=0)
    return np.array([(lo[0] + hi[0]) / 2.0, hi[1] + 10.0 * (hi - lo).sum() + 1.0])


def _corner_turns(body: np.ndarray, material_left: bool) -> np.ndarray:
    """Each vertex's turn (radians) summed over the arc within :data:`_CORNER_ARC_MM` on
    either side: positive where the loop turns round the material (convex), negative
    where it turns into it (concave)."""
    e_in = body - np.roll(body, 1, axis=0)
    e_out = np.roll(body, -1, axis=0) - body
    turn = np.arctan2(e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0],
                      (e_in * e_out).sum(axis=1))
    if not material_left:
        turn = -turn
    n = len(body)
    seg = np.hypot(*e_out.T)
    s = np.concatenate([[0.0], np.cumsum(seg)])[:n]         # arc length at each vertex
    total = float(seg.sum())
    # three laps, so a window may run past either end
    s3 = np.concatenate([s - total, s, s + total])
    c3 = np.concatenate([[0.0], np.cumsum(np.tile(turn, 3))])
    lo = np.searchsorted(s3, s - _CORNER_ARC_MM, side="left")
    hi = np.searchsorted(s3, s + _CORNER_ARC_MM, side="right")
    return c3[hi] - c3[lo]


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))


class SeamPlacer:
    """Where loops start, layer by layer in print order (the toolpaths' ordering owns one).

    ``next_layer(index)`` before each layer; ``outer(rings, position)`` gives an island's
    outer-wall rings (depth 0) started at their seams, ``inner(ring, position)`` an inner
    wall's, near the island's outer seams.
    """

    def __init__(self, mode: str, resolution_mm: float):
        self.mode = mode
        self.resolution_mm = resolution_mm
        self._previous = np.zeros((0, 2))
        self._current: list[np.ndarray] = []
        self._island: list[np.ndarray] = []
        self._layer = 0
        self._loop = 0

    def next_layer(self, index: int) -> None:
        if self._current:
            self._previous = np.array(self._current)
        self._current = []
        self._layer, self._loop = index, 0

    def outer_seams(self, rings: list[np.ndarray]) -> list[np.ndarray]:
        """The seam of each of an island's outer-wall rings (not for ``nearest``)."""
        if not rings:
            self._island = []
            return []
        areas = [_signed_area(r) for r in rings]
        material_left = areas[int(np.argmax(np.abs(areas)))] > 0   # the island's shell
        seams = [self._seam(ring, material_left) for ring in rings]
        self._island = seams
        self._current.extend(seams)
        return seams

    def _seam(self, ring: np.ndarray, material_left: bool) -> np.ndarray:
        self._loop += 1
        if self.mode == "rear":
            return self._point_nearest(ring, _rear_target(ring))
        if self.mode == "random":
            rng = np.random.default_rng((_RANDOM_SEED, self._layer, self._loop))
            seg = np.hypot(*np.diff(ring, axis=0).T)
            s = np.concatenate([[0.0], np.cumsum(seg)])
            at = rng.uniform(0.0, s[-1])
            k = min(int(np.searchsorted(s, at, side="right")) - 1, len(seg) - 1)
            t = (at - s[k]) / seg[k] if seg[k] > 0 else 0.0
            return ring[k] + t * (ring[k + 1] - ring[k])
        # aligned
        if len(self._previous):
            d = ring_distance_mm(ring, self._previous)
            j = int(np.argmin(d))
            if d[j] <= _REACH_MM:
                return self._point_nearest(ring, self._previous[j])
        body = ring[:-1]
        turns = _corner_turns(body, material_left)
        limit = math.radians(_CORNER_DEG)
        if turns.min() < -limit:
            return body[int(np.argmin(turns))].copy()
        if turns.max() > limit:
            return body[int(np.argmax(turns))].copy()
        return self._point_nearest(ring, _rear_target(ring))

    def _point_nearest(self, ring: np.ndarray, target: np.ndarray) -> np.ndarray:
        body = ring[:-1]
        k, t, _ = _nearest_on_ring(body, target)
        return body[k] + t * (body[(k + 1) % len(body)] - body[k])

    def start(self, ring: np.ndarray, position: np.ndarray, seam=None) -> np.ndarray:
        """``ring`` started at ``seam`` (an outer ring's), or for an inner ring at its point
        nearest the island's outer seam nearest it; ``nearest``: at the vertex nearest
        ``position``."""
        if self.mode == "nearest":
            return start_nearest_vertex(ring, position)
        if seam is None:
            if not self._island:
                return start_nearest_vertex(ring, position)
            refs = np.array(self._island)
            seam = refs[int(np.argmin(ring_distance_mm(ring, refs)))]
        return start_at(ring, seam, self.resolution_mm)
