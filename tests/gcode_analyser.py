"""What a G-code file prints, read from its text alone: an independent check of supports.

Reads slicerd's and PrusaSlicer's G-code (Marlin flavour) with no slicer code:
numpy and shapely only. A bead is an extrusion segment buffered by half its
width (``;WIDTH:`` where the file says it, PrusaSlicer; else the width whose
rectangle-with-round-ends cross-section carries the segment's filament,
``A = h * (w - h * (1 - pi/4))``). Per layer (extrusions at one Z; height
from ``;HEIGHT:``):

* the layer's printed area must lie within the printed area of the layer below
  (model or support; support up to 0.5 mm lower counts too), closed by
  ``bridge_mm / 2`` with mitred offsets (holes and gaps narrower than
  ``bridge_mm`` count as bridged, to a slot's open ends) and grown by ``max(w/2, h * tan 45deg)``;
* what lies outside, times the layer height, is unsupported extrusion.

Layers whose bottom is the bed are supported by it. Support volume is the
filament of ``;TYPE:SUPPORT*`` (slicerd, Cura) and ``;TYPE:Support material*``
(PrusaSlicer) paths times the filament's cross-section.

:func:`travel_stats` counts the moves between extrusions (travels, their XY
length, retractions) the same way for either slicer.

    python tests/gcode_analyser.py FILE.gcode [--filament-diameter 1.75]
"""

from __future__ import annotations

import argparse
import functools
import math
import re
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import MultiPolygon

SUPPORT_TYPES = ("SUPPORT", "SUPPORT-INTERFACE", "Support material", "Support material interface")
_QUAD = 2                     # arc segments per quarter circle of a bead's round end
_Z_EPS = 1e-3                 # mm: two extrusions at Z within this are one layer
_EMPTY = MultiPolygon()
_NOISE_MM2 = 1e-4             # pieces of a difference smaller than this are round-off
_SMALL_MM2 = 0.01             # smaller pieces count as unsupported without the bridge test
_NUMBER = re.compile(r"([XYZEF])(-?\d*\.?\d+)")
_MODES = {"G90": ("xyz", True), "G91": ("xyz", False), "M82": ("e", True), "M83": ("e", False)}


@dataclass(frozen=True)
class Extrusions:
    """Every extruding XY move of a file, as arrays (one row per segment)."""

    start: np.ndarray         # (m, 2) float, mm
    end: np.ndarray           # (m, 2) float, mm
    z_mm: np.ndarray          # (m,) float, nozzle height
    height_mm: np.ndarray     # (m,) float, layer height the file states
    filament_mm: np.ndarray   # (m,) float, filament fed
    width_mm: np.ndarray      # (m,) float, bead width
    support: np.ndarray       # (m,) bool, a support path
    types: tuple[str, ...]    # the ;TYPE: names seen


def moves(text: str, details: bool = False):
    """The file's moves as the printer would make them: for every G0/G1, ``("move",
    comment, (x, y, z), (nx, ny, nz), de)`` (absolute or relative XYZ by G90/G91, E by
    M82/M83 and G92 E, G28 home at 0); for any other command ``(CMD, comment)``; for a
    comment-only line ``("", comment)``. ``details``: each move also carries its feed rate
    in mm/s (F is modal), ``("move", ..., de, feed_mm_s)``, and each other command its
    numbers, ``(CMD, comment, {"S": 255.0, ...})``."""
    absolute = {"xyz": True, "e": True}
    x = y = z = e = feed = 0.0
    for raw in text.splitlines():
        code, _, comment = raw.partition(";")
        code = code.strip().upper()
        if not code:
            if comment:
                yield "", comment
            continue
        cmd = code.split(None, 1)[0]
        if cmd in ("G0", "G1"):
            args = {k: float(v) for k, v in _NUMBER.findall(code[len(cmd):])}
            base = (0.0, 0.0, 0.0) if absolute["xyz"] else (x, y, z)
            nx, ny, nz = (base[n] + args[a] if a in args else (x, y, z)[n]
                          for n, a in enumerate("XYZ"))
            ne = (args["E"] if absolute["e"] else e + args["E"]) if "E" in args else e
            de, e = ne - e, ne
            feed = args["F"] / 60.0 if "F" in args else feed
            if details:
                yield "move", comment, (x, y, z), (nx, ny, nz), de, feed
            else:
                yield "move", comment, (x, y, z), (nx, ny, nz), de
            x, y, z = nx, ny, nz
            continue
        if cmd in _MODES:
            axis, value = _MODES[cmd]
            absolute[axis] = value
        elif cmd == "G92":
            args = {k: float(v) for k, v in _NUMBER.findall(code[3:])}
            e = args.get("E", e)
        elif cmd == "G28":
            x = y = z = 0.0
        if details:
            yield cmd, comment, {k: float(v) for k, v in re.findall(r"([A-Z])(-?\d*\.?\d+)",
                                                                      code[len(cmd):])}
        else:
            yield cmd, comment


def read_extrusions(text: str, filament_diameter_mm: float = 1.75) -> Extrusions:
    """Parse G0/G1 with absolute or relative XYZ (G90/G91) and E (M82/M83, G92 E)."""
    kind, width, height = "", None, None
    rows: list[tuple] = []
    types: set[str] = set()
    for item in moves(text):
        comment = item[1]
        if comment:
            c = comment.strip()
            if c.startswith("TYPE:"):
                kind = c[5:].strip()
                types.add(kind)
            elif c.startswith("WIDTH:"):
                width = float(c[6:])
            elif c.startswith("HEIGHT:"):
                height = float(c[7:])
        if item[0] == "move":
            _, _, (x, y, _z), (nx, ny, nz), de = item
            if de > 0 and (nx != x or ny != y):
                rows.append((x, y, nx, ny, nz, height if height is not None else math.nan, de,
                             width if width is not None else math.nan, kind in SUPPORT_TYPES))
    a = np.array(rows, dtype=np.float64).reshape(-1, 9)
    length = np.hypot(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
    h = a[:, 5]
    fil = math.pi * filament_diameter_mm ** 2 / 4.0
    derived = a[:, 6] * fil / np.maximum(length, 1e-12) / np.maximum(h, 1e-6) \
        + h * (1.0 - math.pi / 4.0)
    width = np.where(np.isnan(a[:, 7]), derived, a[:, 7])
    return Extrusions(start=a[:, 0:2], end=a[:, 2:4], z_mm=a[:, 4], height_mm=h,
                      filament_mm=a[:, 6], width_mm=width, support=a[:, 8] > 0.5,
                      types=tuple(sorted(types)))


def bead_area(ex: Extrusions, index: np.ndarray):
    """Union of the beads of segments ``index`` (consecutive joined segments buffered as one line)."""
    if len(index) == 0:
        return _EMPTY
    index = np.sort(index)
    s, t, w = ex.start[index], ex.end[index], ex.width_mm[index]
    joined = np.r_[False, (index[1:] == index[:-1] + 1)
                   & (np.abs(s[1:] - t[:-1]).max(axis=1) < 1e-6)
                   & (np.abs(w[1:] - w[:-1]) < 0.01 * w[1:])]
    chain = np.cumsum(~joined) - 1
    first = np.flatnonzero(~joined)
    counts = np.diff(np.r_[first, len(index)])
    chains = np.arange(len(first))
    coords = np.empty((len(index) + len(first), 2))
    coords[np.arange(len(index)) + chain] = s          # each chain: its segments' starts,
    coords[first + counts + chains] = t[first + counts - 1]   # then its last segment's end
    lines = shapely.linestrings(coords, indices=np.repeat(chains, counts + 1))
    radius = np.add.reduceat(w, first) / counts / 2.0
    return shapely.union_all(shapely.buffer(lines, radius, quad_segs=_QUAD))


class Layer:
    """One Z's extrusions; printed areas are built when first asked for (one union of
    all beads serves most layers; model and support apart only where needed)."""

    def __init__(self, ex: Extrusions, index: np.ndarray):
        self._ex, self._index = ex, index
        self._support = index[ex.support[index]]
        self._model = index[~ex.support[index]]
        self.z_mm = float(np.median(ex.z_mm[index]))
        self.model_height_mm = _median_height(ex, self._model)   # the file's ;HEIGHT:, model
        self.support_height_mm = _median_height(ex, self._support)   # and support apart
        self.width_mm = float(np.median(ex.width_mm[index]))
        self.has_model, self.has_support = len(self._model) > 0, len(self._support) > 0

    @functools.cached_property
    def printed(self):
        """Printed area of every path at this Z."""
        return bead_area(self._ex, self._index)

    @functools.cached_property
    def model(self):
        return self.printed if not self.has_support else bead_area(self._ex, self._model)

    @functools.cached_property
    def support(self):
        return self.printed if not self.has_model else bead_area(self._ex, self._support)

    def grown_support(self, grow_mm: float):
        """The support's printed area grown by ``grow_mm`` (kept for the next layers)."""
        key = round(grow_mm, 6)
        if getattr(self, "_grown", (None,))[0] != key:
            self._grown = (key, self.support.buffer(grow_mm, quad_segs=_QUAD))
        return self._grown[1]


@dataclass(frozen=True)
class Report:
    printed_mm3: float
    support_mm3: float
    unsupported_mm3: float
    layers: int
    worst: tuple[tuple[float, float], ...]   # (z, unsupported mm^3) of the worst layers

    @property
    def unsupported_percent(self) -> float:
        return 100.0 * self.unsupported_mm3 / self.printed_mm3 if self.printed_mm3 > 0 else 0.0


def _polygons(geom) -> list:
    return [p for p in shapely.get_parts(geom) if p.geom_type == "Polygon"] if not geom.is_empty \
        else []


def _median_height(ex: Extrusions, index: np.ndarray) -> float:
    h = ex.height_mm[index]
    return float(np.median(h[np.isfinite(h)])) if np.isfinite(h).any() else math.nan


def layers_of(ex: Extrusions) -> list[Layer]:
    """Extrusions grouped by Z, bottom to top."""
    zr = np.round(ex.z_mm / _Z_EPS).astype(np.int64)
    out = []
    for key in np.unique(zr):
        idx = np.flatnonzero(zr == key)
        out.append(Layer(ex, idx))
    return out


def _closing(geom, radius_mm: float):
    """Holes and gaps narrower than 2 radius filled: mitred offsets out and back, so a
    slot is filled to its open ends (corners sharper than ~84 deg are bevelled)."""
    return geom.buffer(radius_mm, join_style="mitre", mitre_limit=1.5).buffer(
        -radius_mm, join_style="mitre", mitre_limit=1.5)


def _unsupported_mm2(area, bottom: float, h: float, width: float, layers: list[Layer],
                     z: np.ndarray, bridge_mm: float, support_reach_mm: float,
                     cache: dict) -> float:
    """The part of ``area`` (printed from ``bottom`` up) that nothing below holds
    (``cache`` keeps the grown layer below for the next part at the same bottom)."""
    if bottom <= _Z_EPS:
        return 0.0                                      # on the bed
    grow = max(width / 2.0, h * math.tan(math.radians(45.0)))
    below = np.flatnonzero(z <= bottom + _Z_EPS)
    if len(below) == 0:
        return float(area.area)
    top = below[-1]
    key = (int(top), round(grow, 6))
    if key not in cache:
        cache.clear()
        base = layers[top].printed
        cache[key] = (base, base.buffer(grow, quad_segs=_QUAD))
    base, grown = cache[key]
    excess = [p for p in _polygons(area.difference(grown)) if p.area >= _NOISE_MM2]
    if not excess:
        return 0.0
    m = bridge_mm + 2 * grow + 1.0
    lower = [layers[k] for k in below
             if z[k] >= bottom - support_reach_mm - _Z_EPS and k != top and layers[k].has_support]
    for layer in lower:      # support up to support_reach_mm lower holds it too
        held = layer.grown_support(grow)
        excess = [q for p in excess for q in _polygons(p.difference(held)) if q.area >= _NOISE_MM2]
        if not excess:
            return 0.0
    # pieces too small to be worth a closing count as unsupported as they are
    total = sum(p.area for p in excess if p.area < _SMALL_MM2)
    excess = [p for p in excess if p.area >= _SMALL_MM2]
    if not excess:
        return total
    # over a gap narrower than bridge_mm: bridged (a closing, in a window round each piece)
    x0, y0, x1, y1 = shapely.total_bounds(excess)
    around = shapely.clip_by_rect(shapely.union_all([base, *[l.support for l in lower]]),
                                  x0 - m, y0 - m, x1 + m, y1 + m)
    for piece in excess:
        x0, y0, x1, y1 = piece.bounds
        near = shapely.clip_by_rect(around, x0 - m, y0 - m, x1 + m, y1 + m)
        closed = _closing(near, bridge_mm / 2.0) if bridge_mm > 0 else near
        total += piece.difference(closed.buffer(grow, quad_segs=_QUAD)).area
    return total


def analyse(text: str, filament_diameter_mm: float = 1.75, bridge_mm: float = 8.0,
            support_reach_mm: float = 0.5) -> Report:
    """Unsupported and support volume of one G-code file (see the module docstring)."""
    ex = read_extrusions(text, filament_diameter_mm)
    fil = math.pi * filament_diameter_mm ** 2 / 4.0
    printed = float(ex.filament_mm.sum() * fil)
    support = float(ex.filament_mm[ex.support].sum() * fil)
    layers = layers_of(ex)
    z = np.array([layer.z_mm for layer in layers])
    unsupported = 0.0
    worst = []
    cache: dict = {}
    for n, layer in enumerate(layers):
        same = (layer.model_height_mm == layer.support_height_mm
                or not (layer.has_model and layer.has_support))
        if same:       # one part: everything at this Z was printed from one bottom
            h = layer.model_height_mm if layer.has_model else layer.support_height_mm
            parts = [(lambda layer=layer: layer.printed, h)]
        else:          # PrusaSlicer: model and support at one Z with heights of their own
            parts = [(lambda layer=layer: layer.model, layer.model_height_mm),
                     (lambda layer=layer: layer.support, layer.support_height_mm)]
        for get_part, h in parts:
            if not math.isfinite(h):
                h = layer.z_mm - (z[n - 1] if n else 0.0)
            if layer.z_mm - h <= _Z_EPS:
                continue                                 # on the bed
            v = _unsupported_mm2(get_part(), layer.z_mm - h, h, layer.width_mm, layers, z,
                                 bridge_mm, support_reach_mm, cache) * h
            if v > 0:
                unsupported += v
                worst.append((layer.z_mm, v))
    worst.sort(key=lambda zv: -zv[1])
    return Report(printed_mm3=printed, support_mm3=support, unsupported_mm3=unsupported,
                  layers=len(layers), worst=tuple(worst[:5]))


@dataclass(frozen=True)
class TravelStats:
    """The moves between the first and the last extrusion of a file."""

    travels: int              # runs of XY moves without extrusion between two extrusions
    travel_mm: float          # their XY length
    retractions: int          # moves that pull filament back (E decreases)
    extrusions: int           # extruding XY segments


def travel_stats(text: str) -> TravelStats:
    """Travels, travel length and retractions of a G-code file (G0/G1, G90/G91, M82/M83, G92,
    firmware retraction G10 counted as a retraction). Start and end templates are left out:
    only moves after the first extrusion and before the last one count."""
    travels = retractions = extrusions = 0
    travel_mm = 0.0
    run_mm, run_moved, run_retracts = 0.0, False, 0   # since the last extrusion
    started = False
    for item in moves(text):
        if item[0] == "move":
            _, _, (x, y, _z), (nx, ny, _nz), de = item
            moved = math.hypot(nx - x, ny - y)
            if de > 1e-9 and moved > 0:
                if started:
                    travels += run_moved
                    travel_mm += run_mm
                    retractions += run_retracts
                started = True
                extrusions += 1
                run_mm, run_moved, run_retracts = 0.0, False, 0
            else:
                run_mm += moved
                run_moved |= moved > 1e-9
                run_retracts += de < -1e-9
        elif item[0] == "G10":
            run_retracts += 1
    return TravelStats(travels=travels, travel_mm=travel_mm, retractions=retractions,
                       extrusions=extrusions)


@dataclass(frozen=True)
class LayerCooling:
    """One layer's time and fan as the file has them (from a ``;LAYER_CHANGE`` to its last
    extrusion)."""

    time_s: float               # every move at its commanded speed: XYZ length (or |E| alone) / F
    fastest_mm_s: float         # the fastest extrusion that is not a bridge (0: none)
    fans: frozenset             # fan PWM (0-255, M107 = 0) in effect during those extrusions
    bridge_fans: frozenset      # ... and during bridge extrusions
    extrusions: int


def cooling_by_layer(text: str) -> list[LayerCooling]:
    """Per layer: its time at the commanded speeds (acceleration left out: a lower bound of
    the printer's) and the fan in effect while it extrudes (M106 S, M107 off). F is modal,
    as the firmware keeps it."""
    layers: list[LayerCooling] = []
    fan = 0.0
    kind = ""
    run: dict | None = None

    def close(run):
        if run is not None:
            layers.append(LayerCooling(run["done_s"], run["fastest"], frozenset(run["fans"]),
                                       frozenset(run["bridge_fans"]), run["extrusions"]))

    for item in moves(text, details=True):
        cmd, comment = item[0], item[1].strip()
        if comment == "LAYER_CHANGE":
            close(run)
            run = {"t": 0.0, "done_s": 0.0, "fastest": 0.0, "fans": set(), "bridge_fans": set(),
                   "extrusions": 0}
        elif comment.startswith("TYPE:"):
            kind = comment[5:].strip()
        if cmd == "M106":
            fan = item[2].get("S", 255.0)
        elif cmd == "M107":
            fan = 0.0
        if cmd != "move":
            continue
        _, _, start, end, de, feed = item
        if run is None:
            continue
        length = math.dist(start, end)
        run["t"] += (length if length > 1e-9 else abs(de)) / feed if feed > 0 else math.inf
        if de > 1e-9 and length > 1e-9:
            bridge = kind.upper() in ("BRIDGE", "BRIDGE INFILL", "OVERHANG PERIMETER")
            run["bridge_fans" if bridge else "fans"].add(int(round(fan)))
            if not bridge:
                run["fastest"] = max(run["fastest"], feed)
            run["extrusions"] += 1
            run["done_s"] = run["t"]
    close(run)
    return layers


OUTER_WALL_TYPES = ("WALL-OUTER", "External perimeter")


def outer_walls_by_layer(text: str) -> list[list[np.ndarray]]:
    """Per layer (``;LAYER_CHANGE``), its outer-wall paths as (n, 2) polylines in print
    order: runs of extruding moves under ``;TYPE:WALL-OUTER`` (PrusaSlicer: ``External
    perimeter``) without a travel between them. A path's first point is its seam."""
    layers: list[list[np.ndarray]] = []
    kind = ""
    path: list | None = None

    def close():
        if path is not None and len(path) > 1 and layers:
            layers[-1].append(np.array(path))

    for item in moves(text):
        comment = item[1].strip()
        if comment == "LAYER_CHANGE":
            close()
            path = None
            layers.append([])
        elif comment.startswith("TYPE:"):
            kind = comment[5:].strip()
        if item[0] != "move":
            continue
        _, _, (x, y, _z), (nx, ny, _nz), de = item
        extruding = de > 1e-9 and (nx != x or ny != y)
        if extruding and kind in OUTER_WALL_TYPES:
            if path is None:
                path = [(x, y)]
            path.append((nx, ny))
        elif path is not None and (nx != x or ny != y or not extruding):
            close()
            path = None
    close()
    return layers


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("gcode")
    p.add_argument("--filament-diameter", type=float, default=1.75)
    args = p.parse_args(argv)
    with open(args.gcode, encoding="ascii", errors="replace") as f:
        text = f.read()
    r = analyse(text, args.filament_diameter)
    print(f"{args.gcode}: {r.layers} layers, printed {r.printed_mm3:.0f} mm^3, support "
          f"{r.support_mm3:.0f} mm^3, unsupported {r.unsupported_mm3:.1f} mm^3 "
          f"({r.unsupported_percent:.3f} %); worst layers (z, mm^3): "
          + ", ".join(f"({zz:.2f}, {v:.2f})" for zz, v in r.worst))
    t = travel_stats(text)
    print(f"{args.gcode}: {t.travels} travels, {t.travel_mm / 1000:.2f} m, "
          f"{t.retractions} retractions, {t.extrusions} extruding segments")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
