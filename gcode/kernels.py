"""Compiled inner loops of the objective (eqs. 8-10) and of GSO (eqs. 11-19).

GSO is sequential: each iteration evaluates ~20 points and decides the next
move from them, so with numpy the time goes to per-call overhead, not to
arithmetic. These loops are compiled with numba (``cache=True``: once per
install, in ``__pycache__``). Everything here is a free function over arrays;
:mod:`gcode.objective` and :mod:`gcode.optimizer` own the meaning and are the
only callers.

Arrays travel in three tuples (numba types them like structs):

* ``facets`` = (normals (s, 3), normals_t (3, s), areas (s,), flat_cos,
  flat_start (6 c c + 1,), flat_facets, flat_bounds (c + 1,), vectors (3, b),
  centres_t (3, s), moments (13, b)): the facets (transposed too, for the
  loops that run over all of them), the CSR hash of the facets by normal cell
  for the flat tolerance of eq. 9, the sum of A_j N_j per normal bin for the
  search loop's S, the facets' centroids, and per (coarser) bin sum
  A_j N_j g_j^T (row-major, 9), sum A_j N_j (3) and its length for the search
  loop's support estimate;
* ``coef`` = (k1, a_height, c_0, a_support, s_support, b_contact,
  contact_target, s_add, sin_overhang, contact_within_mm, printable): the
  objective Y = k1 h (S + s_add) / 2 + (a_height H + c_0 + a_support U) / h
  + s_support U - b_contact min(C, contact_target), U the support estimate and
  C the bed contact (both computed only when ``printable``; the paper's eq. 1
  is (k1, k2, 0, ...));
* ``hull`` = (points_t (3, m), adj_start (m + 1,), adj, start_vertex, bounds):
  the convex-hull vertices, their edges (CSR), and per cell of a coarse cube
  map of directions the vertex farthest along the cell's centre. The height
  along P is found by climbing the hull's edges from there: a vertex with no
  neighbour farther along P is the farthest vertex of a convex polytope;
* ``fit`` = (flags [active, check_footprint, bed_x_mm, bed_y_mm, max_z_mm],
  points_t (3, m), cos, sin): the build-volume rule.

Loops over long arrays use ``fastmath`` (reassociated sums, so SIMD): their
results differ from numpy's in the last bits only.
"""

from __future__ import annotations

import math

from gcode.compiled import ensure_cache_dir
from gcode.tolerances import MAX_Z_CANDIDATE_MM, Z_STEP_REL

ensure_cache_dir(__file__)

import numpy as np                 # noqa: E402
from numba import njit             # noqa: E402

def cell_bounds(bins: int) -> np.ndarray:
    """tan of the edges of ``bins`` equal-angle cells over a cube face's
    [-45, 45] degrees: (bins + 1,), the ``bounds`` the cube-map functions take."""
    return np.tan((np.arange(bins + 1) / bins - 0.5) * (math.pi / 2))


@njit(cache=True)
def _cell_index(u, bounds):
    """i with bounds[i] <= u < bounds[i + 1], clipped to the face: a quick
    arctangent guess, corrected against the exact edges."""
    bins = len(bounds) - 1
    a = abs(u)
    angle = 0.7853981633974483 * u - u * (a - 1.0) * (0.2447 + 0.0663 * a)   # ~atan(u)
    i = min(max(int((angle / (0.5 * math.pi) + 0.5) * bins), 0), bins - 1)
    while i > 0 and u < bounds[i]:
        i -= 1
    while i < bins - 1 and u >= bounds[i + 1]:
        i += 1
    return i


@njit(cache=True)
def cube_cell(x, y, z, bounds):
    """(face, i, j) of a unit vector on a cube map of equal-angle cells
    (``bounds`` from :func:`cell_bounds`); face = 2 * axis + (component > 0)."""
    ax, ay, az = abs(x), abs(y), abs(z)
    if ax >= ay and ax >= az:
        axis, major, u, v = 0, x, y, z
    elif ay >= az:
        axis, major, u, v = 1, y, z, x
    else:
        axis, major, u, v = 2, z, x, y
    m = abs(major)
    return (2 * axis + (1 if major > 0 else 0), _cell_index(u / m, bounds),
            _cell_index(v / m, bounds))


@njit(cache=True)
def _facet_cells(normals, bounds):
    """Cube-map cell of each facet's normal, and which of the 6 c c cells are used."""
    bins = len(bounds) - 1
    cells = np.empty(len(normals), dtype=np.int64)
    used = np.zeros(6 * bins * bins, dtype=np.bool_)
    for f in range(len(normals)):
        face, i, j = cube_cell(normals[f, 0], normals[f, 1], normals[f, 2], bounds)
        cells[f] = (face * bins + i) * bins + j
        used[cells[f]] = True
    return cells, used


@njit(cache=True)
def bin_vectors(normals, areas, bounds):
    """Sum of A_j N_j per non-empty cube-map cell: (s, 3), (s,) -> (3, b)."""
    cells, used = _facet_cells(normals, bounds)
    acc = np.zeros((len(used), 3))
    for f in range(len(areas)):
        for k in range(3):
            acc[cells[f], k] += areas[f] * normals[f, k]
    return np.ascontiguousarray(acc[used].T)


@njit(cache=True)
def bin_moments(normals, areas, centres, bounds):
    """Per non-empty cube-map cell: sum A_j N_j g_j^T (row-major, rows 0-8), sum
    A_j N_j (rows 9-11) and its length (row 12): (s, 3), (s,), (s, 3) -> (13, b).
    ``bounds`` empty (length < 2): one bin per facet."""
    if len(bounds) < 2:
        out = np.empty((13, len(areas)))
        for f in range(len(areas)):
            for i in range(3):
                for j in range(3):
                    out[3 * i + j, f] = areas[f] * normals[f, i] * centres[f, j]
                out[9 + i, f] = areas[f] * normals[f, i]
            out[12, f] = math.sqrt(out[9, f] ** 2 + out[10, f] ** 2 + out[11, f] ** 2)
        return out
    cells, used = _facet_cells(normals, bounds)
    acc = np.zeros((len(used), 12))
    for f in range(len(areas)):
        cell = cells[f]
        for a in range(3):
            for b in range(3):
                acc[cell, 3 * a + b] += areas[f] * normals[f, a] * centres[f, b]
            acc[cell, 9 + a] += areas[f] * normals[f, a]
    rows = acc[used]
    out = np.empty((13, len(rows)))
    for r in range(len(rows)):
        for k in range(12):
            out[k, r] = rows[r, k]
        out[12, r] = math.sqrt(rows[r, 9] ** 2 + rows[r, 10] ** 2 + rows[r, 11] ** 2)
    return out


@njit(cache=True)
def flat_hash(normals, bounds, reach):
    """CSR of facets by normal cell: each facet on its own cube face and on every
    other face whose axis component is at least ``reach`` times its largest.
    Returns (start (6 c c + 1,), facets)."""
    n = len(normals)
    cells = len(bounds) - 1
    cell_of = np.full((n, 3), -1, dtype=np.int64)
    counts = np.zeros(6 * cells * cells + 1, dtype=np.int64)
    for f in range(n):
        top = max(abs(normals[f, 0]), abs(normals[f, 1]), abs(normals[f, 2]))
        for axis in range(3):
            mag = abs(normals[f, axis])
            if mag < reach * top:
                continue
            i = _cell_index(normals[f, (axis + 1) % 3] / mag, bounds)
            j = _cell_index(normals[f, (axis + 2) % 3] / mag, bounds)
            face = 2 * axis + (1 if normals[f, axis] > 0 else 0)
            c = (face * cells + i) * cells + j
            cell_of[f, axis] = c
            counts[c + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    facets = np.empty(start[-1], dtype=np.int64)
    for f in range(n):
        for axis in range(3):
            c = cell_of[f, axis]
            if c >= 0:
                facets[fill[c]] = f
                fill[c] += 1
    return start, facets


@njit(cache=True)
def outside_points(points, planes, eps):
    """Mask of the points (3, q) not strictly inside every plane
    (n . x + d <= -eps): the candidates for the convex hull's vertices."""
    out = np.zeros(points.shape[1], dtype=np.bool_)
    for q in range(points.shape[1]):
        x, y, z = points[0, q], points[1, q], points[2, q]
        for f in range(len(planes)):
            if planes[f, 0] * x + planes[f, 1] * y + planes[f, 2] * z + planes[f, 3] > -eps:
                out[q] = True
                break
    return out


# ---------------------------------------------------------------------------
# one direction

@njit(cache=True)
def _climb(px, py, pz, v, xs, ys, zs, adj_start, adj):
    """max over the hull of P . x, climbing from vertex v."""
    best = px * xs[v] + py * ys[v] + pz * zs[v]
    while True:
        nxt = v
        for e in range(adj_start[v], adj_start[v + 1]):
            w = adj[e]
            t = px * xs[w] + py * ys[w] + pz * zs[w]
            if t > best:
                best, nxt = t, w
        if nxt == v:
            return best
        v = nxt


@njit(cache=True)
def _extent(px, py, pz, hull):
    """(min, max) of P . x over the hull's vertices."""
    points_t, adj_start, adj, start_vertex, bounds = hull
    xs, ys, zs = points_t[0], points_t[1], points_t[2]
    g = len(bounds) - 1
    face, i, j = cube_cell(px, py, pz, bounds)
    hi = _climb(px, py, pz, start_vertex[(face * g + i) * g + j], xs, ys, zs, adj_start, adj)
    face, i, j = cube_cell(-px, -py, -pz, bounds)
    lo = -_climb(-px, -py, -pz, start_vertex[(face * g + i) * g + j], xs, ys, zs, adj_start, adj)
    return lo, hi


@njit(cache=True)
def _height(px, py, pz, hull):
    """Extent of the hull along P (max - min of P . x over its vertices)."""
    lo, hi = _extent(px, py, pz, hull)
    return hi - lo


@njit(cache=True)
def _flat_cut(px, py, pz, facets):
    """sum A_j |N_j . P| over the facets within the flat tolerance of +-P, looked
    up in P's cell and its eight neighbours on P's cube face (and so for -P)."""
    normals, _, areas, flat_cos, flat_start, flat_facets, bounds, _, _, _ = facets
    cells = len(bounds) - 1
    cut = 0.0
    for sign in (1.0, -1.0):
        face, i, j = cube_cell(sign * px, sign * py, sign * pz, bounds)
        for ii in range(max(i - 1, 0), min(i + 2, cells)):
            for jj in range(max(j - 1, 0), min(j + 2, cells)):
                cell = (face * cells + ii) * cells + jj
                for e in range(flat_start[cell], flat_start[cell + 1]):
                    f = flat_facets[e]
                    c = abs(normals[f, 0] * px + normals[f, 1] * py + normals[f, 2] * pz)
                    if c > flat_cos:
                        cut += c * areas[f]
    return cut


@njit(cache=True, fastmath=True)
def _binned_stepped(px, py, pz, vectors):
    """sum_b |V_b . P| over ``vectors (3, b)``."""
    xs, ys, zs = vectors[0], vectors[1], vectors[2]
    s = 0.0
    for b in range(len(xs)):
        s += abs(xs[b] * px + ys[b] * py + zs[b] * pz)
    return s


@njit(cache=True, fastmath=True)
def _exact_stepped(px, py, pz, normals_t, areas, flat_cos):
    """sum A_j |N_j . P| over the facets outside the flat tolerance; normals (3, s)."""
    xs, ys, zs = normals_t[0], normals_t[1], normals_t[2]
    s = 0.0
    for f in range(len(areas)):
        c = abs(xs[f] * px + ys[f] * py + zs[f] * pz)
        s += c * areas[f] if c <= flat_cos else 0.0
    return s


@njit(cache=True)
def _stepped(px, py, pz, exact, facets):
    if exact:
        return _exact_stepped(px, py, pz, facets[1], facets[2], facets[3])
    return _binned_stepped(px, py, pz, facets[7]) - _flat_cut(px, py, pz, facets)


@njit(cache=True, fastmath=True)
def _binned_support(px, py, pz, lo, moments, sin_a):
    """The support estimate over normal bins (:func:`bin_moments`): a bin whose
    summed normal V_b faces down beyond the overhang angle counts
    lo V_b . P - P^T M_b P, M_b = sum A_j N_j g_j^T (exact for a bin whose
    facets all face down beyond it)."""
    u = 0.0
    for b in range(moments.shape[1]):
        vp = moments[9, b] * px + moments[10, b] * py + moments[11, b] * pz
        if vp < -sin_a * moments[12, b]:
            ptmp = (px * (moments[0, b] * px + moments[1, b] * py + moments[2, b] * pz)
                    + py * (moments[3, b] * px + moments[4, b] * py + moments[5, b] * pz)
                    + pz * (moments[6, b] * px + moments[7, b] * py + moments[8, b] * pz))
            u += lo * vp - ptmp
    return u


@njit(cache=True)
def _hashed_contact(px, py, pz, lo, facets, within):
    """The bed contact of :func:`_exact_all` through the flat hash (the cells around -P)."""
    normals, _, areas, flat_cos, flat_start, flat_facets, bounds, _, centres_t, _ = facets
    cells = len(bounds) - 1
    contact = 0.0
    face, i, j = cube_cell(-px, -py, -pz, bounds)
    for ii in range(max(i - 1, 0), min(i + 2, cells)):
        for jj in range(max(j - 1, 0), min(j + 2, cells)):
            cell = (face * cells + ii) * cells + jj
            for e in range(flat_start[cell], flat_start[cell + 1]):
                f = flat_facets[e]
                if normals[f, 0] * px + normals[f, 1] * py + normals[f, 2] * pz < -flat_cos:
                    if (centres_t[0, f] * px + centres_t[1, f] * py + centres_t[2, f] * pz
                            - lo <= within):
                        contact += areas[f]
    return contact


@njit(cache=True, fastmath=True)
def _exact_all(px, py, pz, lo, normals_t, areas, centres_t, flat_cos, sin_a, within):
    """S (as :func:`_exact_stepped`), the support estimate (sum A_j |N_j . P|
    (P . g_j - lo) over the facets with N_j . P < -sin_a, g_j the centroid) and
    the bed contact (the area of the facets within the flat tolerance of facing
    down whose centroid lies within ``within`` mm of the bed), in one pass."""
    xs, ys, zs = normals_t[0], normals_t[1], normals_t[2]
    gx, gy, gz = centres_t[0], centres_t[1], centres_t[2]
    s = 0.0
    u = 0.0
    contact = 0.0
    for f in range(len(areas)):
        c = xs[f] * px + ys[f] * py + zs[f] * pz
        a = abs(c)
        s += a * areas[f] if a <= flat_cos else 0.0
        if c < -sin_a or c < -flat_cos:
            height = gx[f] * px + gy[f] * py + gz[f] * pz - lo
            if c < -sin_a:
                u -= areas[f] * c * height
            if c < -flat_cos and height <= within:
                contact += areas[f]
    return s, u, contact


@njit(cache=True)
def _terms(px, py, pz, exact, facets, hull, coef):
    """(S, H, support estimate, bed contact) at P; the last two are 0 unless
    ``coef`` is the printable form."""
    lo, hi = _extent(px, py, pz, hull)
    if coef[10] > 0.0 and exact:
        s, support, contact = _exact_all(px, py, pz, lo, facets[1], facets[2], facets[8],
                                         facets[3], coef[8], coef[9])
        return s, hi - lo, support, contact
    s = _stepped(px, py, pz, exact, facets)
    support = 0.0
    contact = 0.0
    if coef[10] > 0.0:
        support = _binned_support(px, py, pz, lo, facets[9], coef[8])
        contact = _hashed_contact(px, py, pz, lo, facets, coef[9])
    return s, hi - lo, support, contact


@njit(cache=True)
def terms_y(s, height, support, contact, h, coef):
    """Y at layer height h from the terms (see ``coef`` in the module docstring);
    for the paper's coefficients exactly k1 * 0.5 * h * S + k2 * H / h."""
    return (coef[0] * 0.5 * h * (s + coef[7])
            + (coef[1] * height + coef[2] + coef[3] * support) / h
            + coef[4] * support - coef[5] * min(contact, coef[6]))


@njit(cache=True)
def terms_best_h(s, height, support, coef, h_min, h_max, z_step):
    """The h minimising :func:`terms_y` (as :func:`best_h`)."""
    return best_h(s + coef[7], coef[1] * height + coef[2] + coef[3] * support, coef[0], 1.0,
                  h_min, h_max, z_step)


@njit(cache=True)
def _tangent(px, py, pz):
    """Two unit vectors spanning the plane normal to P (as
    gcode.optimizer._tangent_basis)."""
    if abs(pz) < 0.9:
        hx, hy, hz = 0.0, 0.0, 1.0
    else:
        hx, hy, hz = 1.0, 0.0, 0.0
    ux, uy, uz = py * hz - pz * hy, pz * hx - px * hz, px * hy - py * hx
    norm = math.sqrt(ux * ux + uy * uy + uz * uz)
    ux, uy, uz = ux / norm, uy / norm, uz / norm
    return ux, uy, uz, py * uz - pz * uy, pz * ux - px * uz, px * uy - py * ux


@njit(cache=True)
def _fits(px, py, pz, height, fit):
    """The build-volume rule: height <= max z, and the footprint fits the bed in
    one of the rotations (skipped when every rotation fits)."""
    flags, points_t, fit_cos, fit_sin = fit
    if flags[0] == 0.0:
        return True
    if height > flags[4] + MAX_Z_CANDIDATE_MM:
        return False
    if flags[1] == 0.0:
        return True
    ux, uy, uz, vx, vy, vz = _tangent(px, py, pz)
    m = points_t.shape[1]
    pu = np.empty(m)
    pv = np.empty(m)
    for q in range(m):
        x, y, z = points_t[0, q], points_t[1, q], points_t[2, q]
        pu[q] = ux * x + uy * y + uz * z
        pv[q] = vx * x + vy * y + vz * z
    bx, by = flags[2], flags[3]
    for k in range(len(fit_cos)):
        c, s = fit_cos[k], fit_sin[k]
        alo, ahi, blo, bhi = np.inf, -np.inf, np.inf, -np.inf
        for q in range(m):
            a = pu[q] * c + pv[q] * s
            b = -pu[q] * s + pv[q] * c
            alo, ahi = min(alo, a), max(ahi, a)
            blo, bhi = min(blo, b), max(bhi, b)
        wa, wb = ahi - alo, bhi - blo
        if (wa <= bx and wb <= by) or (wa <= by and wb <= bx):
            return True
    return False


@njit(cache=True)
def best_h(s, height, k1, k2, h_min, h_max, z_step):
    """As :func:`gcode.objective.best_layer_height` for one direction."""
    if k1 == 0.0 or s <= 0.0:
        h = h_max
    else:
        h = math.sqrt(2.0 * k2 * height / (k1 * s))
        if not math.isfinite(h):
            h = h_max
    h = min(max(h, h_min), h_max)
    if z_step > 0.0:
        lo_mult = math.ceil(h_min / z_step - Z_STEP_REL)
        hi_mult = math.floor(h_max / z_step + Z_STEP_REL)
        lo = min(max(math.floor(h / z_step + Z_STEP_REL), lo_mult), hi_mult) * z_step
        hi = min(max(math.ceil(h / z_step - Z_STEP_REL), lo_mult), hi_mult) * z_step
        y_lo = k1 * s * lo / 2 + k2 * height / lo
        y_hi = k1 * s * hi / 2 + k2 * height / hi
        h = hi if y_hi < y_lo else lo
    return h


# ---------------------------------------------------------------------------
# batches of directions (k, 3)

@njit(cache=True)
def terms(directions, exact, facets, hull, coef):
    """(S, H, support estimate, bed contact) for each direction (k, 3)."""
    k = len(directions)
    out = np.empty((4, k))
    for r in range(k):
        s, height, support, contact = _terms(directions[r, 0], directions[r, 1],
                                             directions[r, 2], exact, facets, hull, coef)
        out[0, r], out[1, r], out[2, r], out[3, r] = s, height, support, contact
    return out


@njit(cache=True)
def stepped_height(directions, exact, facets, hull):
    """(S, H): S on every facet (``exact``) or the search loop's binned S less
    the flat cut; H the hull's height."""
    k = len(directions)
    s = np.empty(k)
    height = np.empty(k)
    for r in range(k):
        px, py, pz = directions[r, 0], directions[r, 1], directions[r, 2]
        s[r] = _stepped(px, py, pz, exact, facets)
        height[r] = _height(px, py, pz, hull)
    return s, height


@njit(cache=True)
def flat_cut(directions, facets):
    out = np.empty(len(directions))
    for r in range(len(directions)):
        out[r] = _flat_cut(directions[r, 0], directions[r, 1], directions[r, 2], facets)
    return out


@njit(cache=True)
def hull_edges(simplices, count):
    """CSR vertex adjacency (start (count + 1,), neighbours) of triangles (t, 3)."""
    deg = np.zeros(count + 1, dtype=np.int64)
    for t in range(len(simplices)):
        for k in range(3):
            deg[simplices[t, k] + 1] += 2
    start = np.cumsum(deg)
    fill = start[:-1].copy()
    raw = np.empty(start[-1], dtype=np.int64)
    for t in range(len(simplices)):
        for k in range(3):
            a, b = simplices[t, k], simplices[t, (k + 1) % 3]
            raw[fill[a]] = b
            fill[a] += 1
            raw[fill[b]] = a
            fill[b] += 1
    # each edge is seen from both its triangles: keep one copy
    out_start = np.zeros(count + 1, dtype=np.int64)
    out = np.empty(start[-1], dtype=np.int64)
    n = 0
    for v in range(count):
        seg = np.sort(raw[start[v]:start[v + 1]])
        for e in range(len(seg)):
            if e == 0 or seg[e] != seg[e - 1]:
                out[n] = seg[e]
                n += 1
        out_start[v + 1] = n
    return out_start, out[:n].copy()


# ---------------------------------------------------------------------------
# GSO (paper section 3); gcode.optimizer.gso documents the moves

@njit(cache=True)
def _keep_inside(x, h_min, h_max):
    t1 = x[0] % (2 * math.pi)
    t2 = x[1]
    if t1 > math.pi:
        t1 = 2 * math.pi - t1
        t2 = t2 + math.pi
    x[0] = t1
    x[1] = t2 % (2 * math.pi)
    x[2] = min(max(x[2], h_min), h_max)


@njit(cache=True)
def _gso_y(x, coef, exact, facets, hull, fit):
    st1 = math.sin(x[0])
    px, py, pz = st1 * math.cos(x[1]), st1 * math.sin(x[1]), math.cos(x[0])
    s, height, support, contact = _terms(px, py, pz, exact, facets, hull, coef)
    if not _fits(px, py, pz, height, fit):
        return np.inf
    return terms_y(s, height, support, contact, x[2], coef)


@njit(cache=True)
def _evaluate(batch, out, coef, h_min, h_max, exact, facets, hull, fit):
    """Fold each row of ``batch`` into the bounds and evaluate it into ``out``."""
    for r in range(len(batch)):
        _keep_inside(batch[r], h_min, h_max)
        out[r] = _gso_y(batch[r], coef, exact, facets, hull, fit)


@njit(cache=True)
def gso(x, heads, uniforms, normals_rand, n_scroungers, a, omega_max, gamma_max, d_max,
        h_min, h_max, coef, exact, facets, hull, fit):
    """GSO on the search-loop objective (``exact``: on every facet).

    ``x (n, 3)`` the start positions, ``heads (n, 2)``;
    ``uniforms (iterations, 2 + (n - 1) + 3 n_s + 2 n_r + 2)`` and
    ``normals_rand (iterations, 1 + n_r)`` the random numbers each iteration
    draws. Returns (best x, best Y, history, every evaluated x, their Y).
    """
    n = len(x)
    iterations = len(uniforms)
    n_rangers = n - 1 - n_scroungers
    seen_x = np.empty((n + iterations * (n + 2), 3))
    seen_y = np.empty(n + iterations * (n + 2))
    fitness = np.empty(n)
    _evaluate(x, fitness, coef, h_min, h_max, exact, facets, hull, fit)
    seen_x[:n] = x
    seen_y[:n] = fitness
    seen = n
    best = int(np.argmin(fitness))
    best_x, best_y = x[best].copy(), fitness[best]
    history = np.empty(iterations)
    failures = 0
    reset_head = heads[best].copy()
    batch = np.empty((n + 2, 3))          # the three scans, then the others
    batch_y = np.empty(n + 2)
    scan_heads = np.empty((3, 2))
    others = np.empty(n - 1, dtype=np.int64)
    for it in range(iterations):
        u = uniforms[it]
        g = normals_rand[it]
        producer = int(np.argmin(fitness))
        xp = x[producer].copy()
        # producer: zero, right and left scans (eq. 13) along the head (eq. 11)
        r1 = g[0]
        phi0, phi1 = heads[producer, 0], heads[producer, 1]
        for k in range(3):
            sign = (0.0, 1.0, -1.0)[k]
            a0 = phi0 + sign * u[0] * omega_max / 2
            a1 = phi1 + sign * u[1] * omega_max / 2
            scan_heads[k, 0], scan_heads[k, 1] = a0, a1
            batch[k, 0] = xp[0] + r1 * d_max * math.cos(a0) * math.cos(a1)
            batch[k, 1] = xp[1] + r1 * d_max * math.sin(a0) * math.cos(a1)
            batch[k, 2] = xp[2] + r1 * d_max * math.sin(a1)
        # the others in a random order: scroungers first, then rangers
        order = np.argsort(u[2:2 + n - 1])
        for k in range(n - 1):
            m = order[k]
            others[k] = m if m < producer else m + 1
        base = 2 + n - 1
        for k in range(n_scroungers):                        # eq. 16
            i = others[k]
            for dim in range(3):
                batch[3 + k, dim] = x[i, dim] + u[base + 3 * k + dim] * (xp[dim] - x[i, dim])
        base += 3 * n_scroungers
        for k in range(n_rangers):                           # eqs. 17-19
            i = others[n_scroungers + k]
            heads[i, 0] += u[base + 2 * k] * gamma_max
            heads[i, 1] += u[base + 2 * k + 1] * gamma_max
            dist = a * g[1 + k] * d_max
            h0, h1 = heads[i, 0], heads[i, 1]
            row = 3 + n_scroungers + k
            batch[row, 0] = x[i, 0] + dist * math.cos(h0) * math.cos(h1)
            batch[row, 1] = x[i, 1] + dist * math.sin(h0) * math.cos(h1)
            batch[row, 2] = x[i, 2] + dist * math.sin(h1)
        base += 2 * n_rangers
        _evaluate(batch, batch_y, coef, h_min, h_max, exact, facets, hull, fit)
        seen_x[seen:seen + n + 2] = batch
        seen_y[seen:seen + n + 2] = batch_y
        seen += n + 2
        for k in range(n - 1):
            x[others[k]] = batch[3 + k]
            fitness[others[k]] = batch_y[3 + k]
        k = int(np.argmin(batch_y[:3]))
        if batch_y[k] < fitness[producer]:
            x[producer] = batch[k]
            fitness[producer] = batch_y[k]
            heads[producer] = scan_heads[k]
            failures = 0
            reset_head = heads[producer].copy()
        else:
            heads[producer, 0] = phi0 + u[base] * gamma_max                  # eq. 14
            heads[producer, 1] = phi1 + u[base + 1] * gamma_max
            failures += 1
            if failures >= a:                                                 # eq. 15
                heads[producer] = reset_head
                failures = 0
        k = int(np.argmin(fitness))
        if fitness[k] < best_y:
            best_y = fitness[k]
            best_x = x[k].copy()
        history[it] = best_y
    return best_x, best_y, history, seen_x, seen_y


# ---------------------------------------------------------------------------
# polish: pattern search on the exact objective with h = h*(P)

@njit(cache=True)
def _local_split(cx, cy, cz, radius, cap_cos, facets, band, cap, coef, support_band, moment):
    """For directions within ``radius`` of C: the facets far from C's equator keep
    their sign, so their sum A |N . P| is V . P. Returns (V, band count, cap
    count, support band count) and fills ``band`` (4, s) with the normals and
    areas of the facets near the equator (summed one by one) and ``cap`` (7, s)
    with those the flat tolerance may cut (taken off one by one; with their
    centroids, for the bed contact).

    Printable form: the facets that face down beyond the overhang angle at every
    such P sum to ``moment`` (M = sum A N g^T, 9, then sum A N, 3; the support is
    lo V . P - P^T M P), those near the angle go to ``support_band`` (7, s)."""
    normals, _, areas, _, _, _, _, _, centres_t, _ = facets
    edge = math.sin(radius)
    vx = vy = vz = 0.0
    nb = nc = ns = 0
    sin_a = coef[8]
    printable = coef[10] > 0.0
    for k in range(12):
        moment[k] = 0.0
    for f in range(len(areas)):
        x, y, z, area = normals[f, 0], normals[f, 1], normals[f, 2], areas[f]
        t = x * cx + y * cy + z * cz
        if printable:
            if abs(t + sin_a) <= edge:
                support_band[0, ns], support_band[1, ns], support_band[2, ns] = x, y, z
                support_band[3, ns] = area
                support_band[4, ns] = centres_t[0, f]
                support_band[5, ns] = centres_t[1, f]
                support_band[6, ns] = centres_t[2, f]
                ns += 1
            elif t < -sin_a:
                g0, g1, g2 = centres_t[0, f], centres_t[1, f], centres_t[2, f]
                moment[0] += area * x * g0
                moment[1] += area * x * g1
                moment[2] += area * x * g2
                moment[3] += area * y * g0
                moment[4] += area * y * g1
                moment[5] += area * y * g2
                moment[6] += area * z * g0
                moment[7] += area * z * g1
                moment[8] += area * z * g2
                moment[9] += area * x
                moment[10] += area * y
                moment[11] += area * z
        if abs(t) <= edge:
            band[0, nb], band[1, nb], band[2, nb], band[3, nb] = x, y, z, area
            nb += 1
            continue
        w = area if t > 0 else -area
        vx += w * x
        vy += w * y
        vz += w * z
        if abs(t) > cap_cos:
            cap[0, nc], cap[1, nc], cap[2, nc], cap[3, nc] = x, y, z, area
            if printable:
                cap[4, nc], cap[5, nc] = centres_t[0, f], centres_t[1, f]
                cap[6, nc] = centres_t[2, f]
            nc += 1
    return vx, vy, vz, nb, nc, ns


@njit(cache=True, fastmath=True)
def _band_sum(px, py, pz, band, count):
    xs, ys, zs, ar = band[0], band[1], band[2], band[3]
    s = 0.0
    for e in range(count):
        s += ar[e] * abs(xs[e] * px + ys[e] * py + zs[e] * pz)
    return s


@njit(cache=True, fastmath=True)
def _cap_sum(px, py, pz, cap, count, flat_cos):
    xs, ys, zs, ar = cap[0], cap[1], cap[2], cap[3]
    s = 0.0
    for e in range(count):
        t = abs(xs[e] * px + ys[e] * py + zs[e] * pz)
        s += ar[e] * t if t > flat_cos else 0.0
    return s


@njit(cache=True)
def _local_support_contact(px, py, pz, lo, split, flat_cos, coef):
    """The support estimate and the bed contact at P from a :func:`_local_split`."""
    _, _, _, _, _, cap, nc, support_band, ns, m = split
    sin_a = coef[8]
    u = (lo * (m[9] * px + m[10] * py + m[11] * pz)
         - (px * (m[0] * px + m[1] * py + m[2] * pz) + py * (m[3] * px + m[4] * py + m[5] * pz)
            + pz * (m[6] * px + m[7] * py + m[8] * pz)))
    for e in range(ns):
        c = support_band[0, e] * px + support_band[1, e] * py + support_band[2, e] * pz
        if c < -sin_a:
            u -= support_band[3, e] * c * (support_band[4, e] * px + support_band[5, e] * py
                                           + support_band[6, e] * pz - lo)
    contact = 0.0
    for e in range(nc):
        if cap[0, e] * px + cap[1, e] * py + cap[2, e] * pz < -flat_cos:
            if cap[4, e] * px + cap[5, e] * py + cap[6, e] * pz - lo <= coef[9]:
                contact += cap[3, e]
    return max(u, 0.0), contact


@njit(cache=True)
def _local_y(px, py, pz, split, cap_cos, flat_cos, hull, fit, coef, h_min, h_max, z_step):
    """(Y, h*) at P from a :func:`_local_split` around a centre within its radius."""
    vx, vy, vz, band, nb, cap, nc, _, _, _ = split
    s = (vx * px + vy * py + vz * pz + _band_sum(px, py, pz, band, nb)
         - _cap_sum(px, py, pz, cap, nc, flat_cos))
    s = max(s, 0.0)
    lo, hi = _extent(px, py, pz, hull)
    height = hi - lo
    support = contact = 0.0
    if coef[10] > 0.0:
        support, contact = _local_support_contact(px, py, pz, lo, split, flat_cos, coef)
    h = terms_best_h(s, height, support, coef, h_min, h_max, z_step)
    if not _fits(px, py, pz, height, fit):
        return np.inf, h
    return terms_y(s, height, support, contact, h, coef), h


@njit(cache=True)
def polish(direction, start_step, end_step, radius, coef, h_min, h_max, z_step,
           flat_tol_rad, facets, hull, fit):
    """Pattern search on the sphere: the 8 neighbours at the current step; move to
    the best if it improves (step x 1.5, at most radius / 2), else halve the
    step, until it is below ``end_step``. The objective is exact: S through
    :func:`_local_split` around a centre re-chosen whenever the point strays
    more than radius / 2 from it. Returns (direction, Y, h, evaluations)."""
    n = len(facets[2])
    flat_cos = facets[3]
    band = np.empty((4, n))
    cap = np.empty((7, n))
    support_band = np.empty((7, n if coef[10] > 0.0 else 0))
    moment = np.zeros(12)
    cap_cos = math.cos(min(flat_tol_rad + radius, 0.5 * math.pi))
    d = direction / math.sqrt(direction[0] ** 2 + direction[1] ** 2 + direction[2] ** 2)
    c = d.copy()
    vx, vy, vz, nb, nc, ns = _local_split(c[0], c[1], c[2], radius, cap_cos, facets, band, cap,
                                          coef, support_band, moment)
    split = (vx, vy, vz, band, nb, cap, nc, support_band, ns, moment)
    ring = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0],
                     [0.7071067811865476, 0.7071067811865476],
                     [0.7071067811865476, -0.7071067811865476],
                     [-0.7071067811865476, 0.7071067811865476],
                     [-0.7071067811865476, -0.7071067811865476]])
    y_best, h_best = _local_y(d[0], d[1], d[2], split, cap_cos, flat_cos, hull, fit,
                              coef, h_min, h_max, z_step)
    evaluations = 1
    step = start_step
    cand = np.empty(3)
    while step > end_step:
        if d[0] * c[0] + d[1] * c[1] + d[2] * c[2] < math.cos(radius / 2):
            c = d.copy()
            vx, vy, vz, nb, nc, ns = _local_split(c[0], c[1], c[2], radius, cap_cos, facets,
                                                  band, cap, coef, support_band, moment)
            split = (vx, vy, vz, band, nb, cap, nc, support_band, ns, moment)
        px, py, pz = d[0], d[1], d[2]
        ux, uy, uz, wx, wy, wz = _tangent(px, py, pz)
        moved = False
        for k in range(8):
            ex = px + step * (ring[k, 0] * ux + ring[k, 1] * wx)
            ey = py + step * (ring[k, 0] * uy + ring[k, 1] * wy)
            ez = pz + step * (ring[k, 0] * uz + ring[k, 1] * wz)
            norm = math.sqrt(ex * ex + ey * ey + ez * ez)
            y, h = _local_y(ex / norm, ey / norm, ez / norm, split, cap_cos, flat_cos, hull, fit,
                            coef, h_min, h_max, z_step)
            evaluations += 1
            if y < y_best:
                cand[0], cand[1], cand[2] = ex / norm, ey / norm, ez / norm
                y_best, h_best, moved = y, h, True
        if moved:
            d = cand.copy()
            step = min(step * 1.5, radius / 2)
        else:
            step *= 0.5
    return d, y_best, h_best, evaluations
