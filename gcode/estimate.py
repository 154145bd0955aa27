"""Print-time estimate: trapezoidal velocity profiles, as a Marlin planner runs them.

Each move accelerates from its entry speed to its (limited) nominal speed,
cruises, and decelerates to its exit speed, at the profile's acceleration for
its kind (printing, travel, E-only), or per feature where the profile sets
per-feature accelerations (:func:`commanded_accelerations`, the M204 the writer
emits). Nominal speeds are capped by the per-axis
feed limits (M203). The speed at a junction is capped by Marlin's junction
deviation rule (M205 J)::

    cos_theta = -u_prev . u_next
    sin_half  = sqrt((1 - cos_theta) / 2)
    v_j^2     = a * J * sin_half / (1 - sin_half)

and by both moves' nominal speeds; a junction next to an E-only move (a
retraction) is a stop. Speeds at junctions then follow the usual two passes
(backward: each move must be able to decelerate to the next entry; forward:
each move can only reach what it accelerates to), which in v^2 are min-plus
recurrences solved here in closed form with cumulative minima, so the whole
estimate is a handful of array operations. The look-ahead is the whole
program (Marlin looks 16 moves ahead; on short-segment curves it can be a
little slower than this estimate).

:func:`estimate_times_reference` is the plain per-move loop that the tests
hold the vectorised version to.
"""

from __future__ import annotations

import math

import numpy as np

from gcode.settings import GcodeSettings
from gcode.tolerances import STRAIGHT_ON, ZERO_LENGTH_MM, ZERO_NORM, ZERO_RATIO
from gcode.types import MOVE_KINDS, PATH_KINDS, MoveProgram

_TRAVEL = MOVE_KINDS.index("travel")
_Z = MOVE_KINDS.index("z")
#: the features of PrusaSlicer's per-feature accelerations (GCode.cpp's is_perimeter,
#: is_bridge, is_infill), by slicerd's path kinds; the rest run at the default
_FEATURE_KINDS = (("perimeter_acceleration_mm_s2", ("wall-outer", "wall-inner", "thin-wall")),
                  ("bridge_acceleration_mm_s2", ("bridge",)),
                  ("infill_acceleration_mm_s2", ("skin", "infill")))


def commanded_accelerations(program: MoveProgram, gcode: GcodeSettings) -> np.ndarray | None:
    """The M204 value in force at each move, as PrusaSlicer 2.5's GCode.cpp sets it, or
    None when ``gcode.default_acceleration_mm_s2`` is 0 (no per-feature M204).

    Each extrusion path runs at the first that is set (non-zero) of: the first layer's
    acceleration (on the first layer), its feature's (walls, bridges, infill and skin), the
    default; every other move (travel, lift, retraction) at the default, as PrusaSlicer
    resets it after each path. Each value is capped at ``gcode.max_acceleration_mm_s2``
    (the machine's printing limit; PrusaSlicer's estimate caps M204 the same way), so the
    printer runs what the estimate assumes. The writer emits an M204 where this changes;
    the estimate reads the same array (:func:`_move_parameters`)."""
    default = gcode.default_acceleration_mm_s2
    if default <= 0 or len(program) == 0:
        return None
    kind = np.asarray(program.kind)
    layer = np.asarray(program.layer)
    value = np.full(len(kind), float(default))
    extruding = kind < len(PATH_KINDS)
    for key, kinds in _FEATURE_KINDS:
        a = getattr(gcode, key)
        if a > 0:
            value[extruding & np.isin(kind, [MOVE_KINDS.index(k) for k in kinds])] = a
    if gcode.first_layer_acceleration_mm_s2 > 0:
        first = program.layer_index[0] if program.layer_index else int(layer.min())
        value[extruding & (layer == first)] = gcode.first_layer_acceleration_mm_s2
    return np.minimum(value, gcode.max_acceleration_mm_s2)


def _move_parameters(program: MoveProgram, limits: GcodeSettings):
    """Per move: length (XYZ, or |E| for E-only moves), nominal speed, acceleration,
    unit direction (zero for E-only) and whether it is E-only."""
    start = np.asarray(program.start_xyz, dtype=np.float64)
    xyz = np.asarray(program.xyz, dtype=np.float64)
    delta = np.diff(np.vstack([start, xyz]), axis=0)
    length_xyz = np.linalg.norm(delta, axis=1)
    e = np.asarray(program.e_mm, dtype=np.float64)
    e_only = length_xyz < ZERO_LENGTH_MM
    length = np.where(e_only, np.abs(e), length_xyz)
    with np.errstate(divide="ignore", invalid="ignore"):
        unit = np.where(e_only[:, None], 0.0, delta / np.where(e_only, 1.0, length_xyz)[:, None])
    feed = np.asarray(program.feed_mm_s, dtype=np.float64).copy()
    # per-axis caps: speed * |component| <= axis limit
    caps = [(np.abs(unit[:, 0]), limits.max_feedrate_xy_mm_s),
            (np.abs(unit[:, 1]), limits.max_feedrate_xy_mm_s),
            (np.abs(unit[:, 2]), limits.max_feedrate_z_mm_s)]
    for comp, vmax in caps:
        with np.errstate(divide="ignore"):
            feed = np.minimum(feed, np.where(comp > ZERO_NORM, vmax / np.maximum(comp, ZERO_NORM),
                                             np.inf))
    with np.errstate(divide="ignore", invalid="ignore"):
        e_ratio = np.where(e_only, 1.0, np.abs(e) / np.where(e_only, 1.0, length_xyz))
        feed = np.minimum(feed, np.where(e_ratio > ZERO_RATIO,
                                         limits.max_feedrate_e_mm_s
                                         / np.maximum(e_ratio, ZERO_RATIO),
                                         np.inf))
    kind = np.asarray(program.kind)
    printing = commanded_accelerations(program, limits)
    travel: float | np.ndarray = limits.travel_acceleration_mm_s2
    if printing is None:
        printing = limits.max_acceleration_mm_s2
    elif limits.acceleration_word == "S":      # M204 S sets the travel acceleration too
        travel = np.minimum(printing, limits.travel_acceleration_mm_s2)
    accel = np.where(e_only, limits.retract_acceleration_mm_s2,
                     np.where((kind == _TRAVEL) | (kind == _Z) | (e <= 0), travel, printing))
    return length, feed, accel.astype(np.float64), unit, e_only


def _junction_caps_sq(unit: np.ndarray, feed: np.ndarray, accel: np.ndarray,
                      e_only: np.ndarray, length: np.ndarray, deviation_mm: float) -> np.ndarray:
    """v^2 cap at the end of each move (junction with the next; 0 after the last)."""
    m = len(feed)
    caps = np.zeros(m)
    if m < 2:
        return caps
    u0, u1 = unit[:-1], unit[1:]
    cos_theta = -(u0 * u1).sum(axis=1)
    cos_theta = np.clip(cos_theta, -1.0, 1.0)
    sin_half = np.sqrt(np.maximum(0.0, 0.5 * (1.0 - cos_theta)))
    a = np.minimum(accel[:-1], accel[1:])
    with np.errstate(divide="ignore", invalid="ignore"):
        vj2 = np.where(sin_half < 1.0 - STRAIGHT_ON,
                       a * deviation_mm * sin_half / (1.0 - sin_half), np.inf)
    vj2 = np.minimum(vj2, np.minimum(feed[:-1], feed[1:]) ** 2)
    stop = e_only[:-1] | e_only[1:] | (length[:-1] <= 0) | (length[1:] <= 0)
    caps[:-1] = np.where(stop, 0.0, vj2)
    return caps


def _trapezoid_times(length, feed, accel, v_in, v_out):
    peak = np.sqrt(np.maximum(0.0, (2.0 * accel * length + v_in ** 2 + v_out ** 2) / 2.0))
    peak = np.minimum(np.minimum(feed, peak), np.inf)
    peak = np.maximum(peak, np.maximum(v_in, v_out))
    d_acc = (peak ** 2 - v_in ** 2) / (2.0 * accel)
    d_dec = (peak ** 2 - v_out ** 2) / (2.0 * accel)
    cruise = np.maximum(0.0, length - d_acc - d_dec)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (peak - v_in) / accel + (peak - v_out) / accel + np.where(peak > 0, cruise / peak, 0.0)
    return np.where(length > 0, t, 0.0)


def estimate_times(program: MoveProgram, limits: GcodeSettings) -> np.ndarray:
    """Seconds for each move of ``program``: (m,) float64."""
    m = len(program)
    if m == 0:
        return np.zeros(0)
    length, feed, accel, unit, e_only = _move_parameters(program, limits)
    caps = _junction_caps_sq(unit, feed, accel, e_only, length, limits.junction_deviation_mm)
    # backward: q_i = min(c_i, q_{i+1} + 2 a_{i+1} L_{i+1}), q_{m-1} = c_{m-1} = 0
    d = np.zeros(m)
    d[:-1] = 2.0 * accel[1:] * length[1:]
    s = np.concatenate([[0.0], np.cumsum(d)[:-1]])          # S_i = sum_{k<i} d_k
    q = np.minimum.accumulate((caps + s)[::-1])[::-1] - s
    # forward: p_i = min(q_i, p_{i-1} + 2 a_i L_i), p_{-1} = 0
    e = 2.0 * accel * length
    t_cum = np.cumsum(e)
    p = t_cum + np.minimum(np.minimum.accumulate(q - t_cum), 0.0)
    v_out = np.sqrt(np.maximum(p, 0.0))
    v_in = np.concatenate([[0.0], v_out[:-1]])
    return _trapezoid_times(length, feed, accel, v_in, v_out)


def estimate_times_reference(program: MoveProgram, limits: GcodeSettings) -> np.ndarray:
    """The same estimate, one move at a time (slow; for tests)."""
    m = len(program)
    if m == 0:
        return np.zeros(0)
    length, feed, accel, unit, e_only = _move_parameters(program, limits)
    caps = _junction_caps_sq(unit, feed, accel, e_only, length, limits.junction_deviation_mm)
    v2 = [0.0] * m                      # v^2 at the end of each move
    nxt = 0.0
    for i in range(m - 1, -1, -1):      # backward pass
        v2[i] = min(caps[i], nxt)
        nxt = v2[i] + 2.0 * accel[i] * length[i]
    prev = 0.0
    times = np.zeros(m)
    for i in range(m):                  # forward pass, then the trapezoid of move i
        v2[i] = min(v2[i], prev + 2.0 * accel[i] * length[i])
        u, w, a, v, dist = math.sqrt(prev), math.sqrt(max(v2[i], 0.0)), accel[i], feed[i], length[i]
        if dist > 0:
            peak = min(v, math.sqrt((2 * a * dist + u * u + w * w) / 2))
            peak = max(peak, u, w)
            d1 = (peak * peak - u * u) / (2 * a)
            d3 = (peak * peak - w * w) / (2 * a)
            times[i] = (peak - u) / a + (peak - w) / a + max(0.0, dist - d1 - d3) / peak
        prev = v2[i]
    return times
