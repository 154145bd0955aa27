"""Cooling: the minimum layer time and the part fan, as PrusaSlicer's CoolingBuffer has them.

A layer's time here is the time of its moves at their commanded speeds,
``sum(length / feed)`` (XYZ length; ``|E|`` for a retraction), without
acceleration: what PrusaSlicer's cooling counts, and a lower bound of what the
planner takes (:mod:`gcode.estimate`, which runs on the slowed program). The
moves of a layer are those from its first travel to its last extrusion.

:func:`slow_down`: a layer shorter than ``gcode.min_layer_time_s`` has its
extrusions slowed down, the fastest first (PrusaSlicer's default,
non-proportional logic): every extrusion faster than a cap ``F`` runs at ``F``,
with ``F`` chosen so the layer lasts ``min_layer_time_s``, but never below
``gcode.min_print_speed_mm_s`` (a layer that cannot reach the time then runs
every such extrusion at that speed). Travels, retractions, bridges (their speed
makes the bridge) and extrusions already at or below the minimum speed keep
their speed.

:func:`layer_fan_percents`: the fan of each layer, from its (slowed) time ``t``
(PrusaSlicer's rule): off below ``gcode.fan_start_layer``; ``max_fan_percent``
when ``t < min_layer_time_s``; between ``fan_below_layer_time_s`` and
``min_layer_time_s`` from ``min_fan_percent`` (at the former) linearly up to
``max_fan_percent`` (at the latter); above, ``min_fan_percent`` (0 unless
``fan_always_on``); over the first layers up to ``gcode.full_fan_layer`` that fan (and the
bridges') ramps up linearly from ``fan_start_layer`` (:func:`ramped_fan_percent`). Bridges run at ``bridge_fan_percent`` where that is more
than the layer's fan. Percentages are whole numbers, rounded half up.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gcode.settings import GcodeSettings
from gcode.tolerances import LAYER_TIME_MARGIN_REL, ROUND_DOWN_STEPS, ZERO_LENGTH_MM
from gcode.types import MOVE_KINDS, PATH_KINDS, MoveProgram, frozen_array

_BRIDGE = MOVE_KINDS.index("bridge")
#: Slowed speeds are rounded down to what the G-code writes (F in 0.1 mm/min), so the
#: layer time read back from the text is not below the one computed here.
_F_STEPS_PER_MM_S = 600.0


def _layer_positions(program: MoveProgram) -> np.ndarray:
    """Each move's layer as a position in ``program.layer_index`` (the toolpaths' order)."""
    layer = np.asarray(program.layer, dtype=np.int64)
    order = np.asarray(program.layer_index or sorted(set(layer.tolist())), dtype=np.int64)
    sorter = np.argsort(order)
    return sorter[np.searchsorted(order, layer, sorter=sorter)]


def move_times_s(program: MoveProgram) -> np.ndarray:
    """Each move's time at its commanded speed, as its layer counts it: (m,) float64
    seconds, 0 for a move after the last extrusion of its layer (the final retraction)."""
    xyz = np.asarray(program.xyz, dtype=np.float64)
    if len(xyz) == 0:
        return np.zeros(0)
    delta = np.diff(np.vstack([np.asarray(program.start_xyz, dtype=np.float64), xyz]), axis=0)
    length = np.linalg.norm(delta, axis=1)
    length = np.where(length < ZERO_LENGTH_MM, np.abs(np.asarray(program.e_mm)), length)
    times = length / np.asarray(program.feed_mm_s, dtype=np.float64)
    pos = _layer_positions(program)
    extruding = np.asarray(program.kind) < len(PATH_KINDS)
    last = np.full(int(pos.max()) + 1, -1)
    np.maximum.at(last, pos[extruding], np.flatnonzero(extruding))
    return np.where(np.arange(len(times)) <= last[pos], times, 0.0)


def layer_times_s(program: MoveProgram) -> np.ndarray:
    """Each layer's time at the commanded speeds, in ``program.layer_index`` order."""
    n = len(program.layer_index or set(np.asarray(program.layer).tolist()))
    if len(program) == 0:
        return np.zeros(n)
    return np.bincount(_layer_positions(program), weights=move_times_s(program), minlength=n)


def _cap_speed(lengths: np.ndarray, feeds: np.ndarray, budget_s: float, floor: float) -> float:
    """The speed cap ``F >= floor`` at which extrusions of ``lengths`` at ``feeds`` (all above
    ``floor``) take ``budget_s`` seconds: ``sum(L / min(f, F)) = budget_s``; ``floor`` when even
    that is not enough."""
    order = np.argsort(-feeds)
    f, length = feeds[order], lengths[order]
    if budget_s <= float(np.sum(length / f)):
        return math.inf                              # long enough as it is
    if budget_s >= float(np.sum(length)) / floor:
        return floor
    fast_len = np.cumsum(length)                     # run at F: the j+1 fastest
    slow_t = np.r_[np.cumsum((length / f)[::-1])[::-1][1:], 0.0]   # the rest at their own
    with np.errstate(divide="ignore"):
        cap = fast_len / np.maximum(budget_s - slow_t, 0.0)
    lower = np.r_[f[1:], floor]
    ok = (cap <= f) & (cap >= lower)
    return float(cap[np.flatnonzero(ok)[0]]) if ok.any() else floor


def slow_down(program: MoveProgram, gcode: GcodeSettings) -> MoveProgram:
    """``program`` with the extrusions of every layer shorter than ``gcode.min_layer_time_s``
    slowed down (see the module docstring); the same object when none is."""
    target = gcode.min_layer_time_s
    if target <= 0 or len(program) == 0:
        return program
    times = move_times_s(program)
    pos = _layer_positions(program)
    n_layers = int(pos.max()) + 1
    totals = np.bincount(pos, weights=times, minlength=n_layers)
    feed = np.asarray(program.feed_mm_s, dtype=np.float64)
    kind = np.asarray(program.kind)
    floor = gcode.min_print_speed_mm_s
    adjustable = (kind < len(PATH_KINDS)) & (kind != _BRIDGE) & (feed > floor)
    short = np.flatnonzero(totals < target)
    if len(short) == 0:
        return program
    new_feed = feed.copy()
    lengths = times * feed
    order = np.argsort(pos, kind="stable")
    bounds = np.searchsorted(pos[order], np.arange(n_layers + 1))
    goal = target * (1.0 + LAYER_TIME_MARGIN_REL)
    for n in short.tolist():
        idx = order[bounds[n]:bounds[n + 1]]
        adj = idx[adjustable[idx]]
        if len(adj) == 0:
            continue
        fixed = float(totals[n] - times[adj].sum())
        cap = _cap_speed(lengths[adj], feed[adj], goal - fixed, floor)
        # rounded down to what the G-code writes, but not below the floor
        if math.isinf(cap):
            continue
        cap = max(math.floor(cap * _F_STEPS_PER_MM_S + ROUND_DOWN_STEPS) / _F_STEPS_PER_MM_S, floor)
        new_feed[adj] = np.minimum(feed[adj], cap)
    return dataclasses.replace(program, feed_mm_s=frozen_array(new_feed))


def fan_percent_for(layer_time_s: float, position: int, gcode: GcodeSettings) -> int:
    """The fan of the layer at ``position`` (0 = first) lasting ``layer_time_s``, in whole %."""
    if position < gcode.fan_start_layer:
        return 0
    low, high = gcode.min_fan_percent, gcode.max_fan_percent
    slow, fan_below = gcode.min_layer_time_s, gcode.fan_below_layer_time_s
    percent = low if gcode.fan_always_on else 0.0
    if layer_time_s < slow:
        percent = high
    elif layer_time_s < fan_below:
        t = (layer_time_s - slow) / (fan_below - slow)
        percent = t * low + (1.0 - t) * high
    return ramped_fan_percent(int(math.floor(percent + 0.5)), position, gcode)


def ramped_fan_percent(percent: int, position: int, gcode: GcodeSettings) -> int:
    """``percent`` on the layer at ``position`` scaled by the ramp up to ``gcode.full_fan_layer``
    (PrusaSlicer's CoolingBuffer: from ``fan_start_layer`` on, while ``position + 1 <
    full_fan_layer``, by ``(position + 1 - fan_start_layer) / (full_fan_layer -
    fan_start_layer)``, rounded half up); unchanged elsewhere."""
    start, full = gcode.fan_start_layer, gcode.full_fan_layer
    if start <= position and position + 1 < full:
        factor = (position + 1 - start) / (full - start)
        return min(max(int(math.floor(percent * factor + 0.5)), 0), 100)
    return percent


def layer_fan_percents(program: MoveProgram, gcode: GcodeSettings) -> list[int]:
    """Each layer's fan (whole %), in ``program.layer_index`` order."""
    return [fan_percent_for(float(t), n, gcode)
            for n, t in enumerate(layer_times_s(program).tolist())]


def bridge_fan_percent(layer_fan: int, position: int, gcode: GcodeSettings) -> int:
    """The fan while bridging on a layer whose fan is ``layer_fan``: the bridge fan where it
    is more (and the fan is on at that layer), else the layer's."""
    if position < gcode.fan_start_layer:
        return layer_fan
    bridge = ramped_fan_percent(int(math.floor(gcode.bridge_fan_percent + 0.5)), position, gcode)
    return max(layer_fan, bridge)


def fan_command(percent: int, exact: bool = False) -> str:
    """M106 at ``percent`` (of 255: rounded to a whole number, or with ``exact`` the product
    ``percent * 2.55`` as PrusaSlicer's GCodeWriter writes it, 6 digits), or M107 for off."""
    if percent <= 0:
        return "M107"
    return f"M106 S{percent * 2.55:.6g}" if exact else f"M106 S{int(round(percent * 2.55))}"
