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

    python tests/gcode_analyser.py FILE.gcode [--filament-diameter 1.75]
"""

from __future__ import annotations

import argparse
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


def read_extrusions(text: str, filament_diameter_mm: float = 1.75) -> Extrusions:
    """Parse G0/G1 with absolute or relative XYZ (G90/G91) and E (M82/M83, G92 E)."""
    absolute = {"xyz": True, "e": True}
    x = y = z = e = 0.0
    kind, width, height = "", None, None
    rows: list[tuple] = []
    types: set[str] = set()
    for raw in text.splitlines():
        code, _, comment = raw.partition(";")
        if comment:
            c = comment.strip()
            if c.startswith("TYPE:"):
                kind = c[5:].strip()
                types.add(kind)
            elif c.startswith("WIDTH:"):
                width = float(c[6:])
            elif c.startswith("HEIGHT:"):
                height = float(c[7:])
        code = code.strip().upper()
        if not code:
            continue
        cmd = code.split(None, 1)[0]
        if cmd in ("G0", "G1"):
            args = {k: float(v) for k, v in _NUMBER.findall(code[len(cmd):])}
            base = (0.0, 0.0, 0.0) if absolute["xyz"] else (x, y, z)
            nx, ny, nz = (base[n] + args[a] if a in args else (x, y, z)[n]
                          for n, a in enumerate("XYZ"))
            ne = (args["E"] if absolute["e"] else e + args["E"]) if "E" in args else e
            de, e = ne - e, ne
            if de > 0 and (nx != x or ny != y):
                rows.append((x, y, nx, ny, nz, height if height is not None else math.nan, de,
                             width if width is not None else math.nan, kind in SUPPORT_TYPES))
            x, y, z = nx, ny, nz
        elif cmd in _MODES:
            axis, value = _MODES[cmd]
            absolute[axis] = value
        elif cmd == "G92":
            args = {k: float(v) for k, v in _NUMBER.findall(code[3:])}
            e = args.get("E", e)
        elif cmd == "G28":
            x = y = z = 0.0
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


@dataclass(frozen=True)
class Layer:
    z_mm: float
    model_height_mm: float    # the file's ;HEIGHT: (median), model and support apart:
    support_height_mm: float  # PrusaSlicer prints both at one Z with different heights
    width_mm: float
    model: object             # shapely geometry: printed area of model paths
    support: object           # printed area of support paths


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


def _median_height(ex: Extrusions, index: np.ndarray) -> float:
    h = ex.height_mm[index]
    return float(np.median(h[np.isfinite(h)])) if np.isfinite(h).any() else math.nan


def layers_of(ex: Extrusions) -> list[Layer]:
    """Extrusions grouped by Z, bottom to top, with their printed areas."""
    zr = np.round(ex.z_mm / _Z_EPS).astype(np.int64)
    out = []
    for key in np.unique(zr):
        idx = np.flatnonzero(zr == key)
        sup = idx[ex.support[idx]]
        mod = idx[~ex.support[idx]]
        out.append(Layer(z_mm=float(np.median(ex.z_mm[idx])),
                         model_height_mm=_median_height(ex, mod),
                         support_height_mm=_median_height(ex, sup),
                         width_mm=float(np.median(ex.width_mm[idx])),
                         model=bead_area(ex, mod), support=bead_area(ex, sup)))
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
        base = shapely.union(layers[top].model, layers[top].support)
        cache[key] = (base, base.buffer(grow, quad_segs=_QUAD))
    base, grown = cache[key]
    excess = area.difference(grown)
    if excess.area > 1e-6:
        x0, y0, x1, y1 = excess.bounds
        m = bridge_mm + 2 * grow + 1.0
        lower = [layers[k].support for k in below
                 if z[k] >= bottom - support_reach_mm - _Z_EPS and k != top]
        near = shapely.clip_by_rect(shapely.union_all([base, *lower]),
                                    x0 - m, y0 - m, x1 + m, y1 + m)
        closed = _closing(near, bridge_mm / 2.0) if bridge_mm > 0 else near
        excess = excess.difference(closed.buffer(grow, quad_segs=_QUAD))
    return float(excess.area)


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
        for part, h in ((layer.model, layer.model_height_mm),
                        (layer.support, layer.support_height_mm)):
            if part.is_empty:
                continue
            if not math.isfinite(h):
                h = layer.z_mm - (z[n - 1] if n else 0.0)
            v = _unsupported_mm2(part, layer.z_mm - h, h, layer.width_mm, layers, z,
                                 bridge_mm, support_reach_mm, cache) * h
            if v > 0:
                unsupported += v
                worst.append((layer.z_mm, v))
    worst.sort(key=lambda zv: -zv[1])
    return Report(printed_mm3=printed, support_mm3=support, unsupported_mm3=unsupported,
                  layers=len(layers), worst=tuple(worst[:5]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("gcode")
    p.add_argument("--filament-diameter", type=float, default=1.75)
    args = p.parse_args(argv)
    with open(args.gcode, encoding="ascii", errors="replace") as f:
        r = analyse(f.read(), args.filament_diameter)
    print(f"{args.gcode}: {r.layers} layers, printed {r.printed_mm3:.0f} mm^3, support "
          f"{r.support_mm3:.0f} mm^3, unsupported {r.unsupported_mm3:.1f} mm^3 "
          f"({r.unsupported_percent:.3f} %); worst layers (z, mm^3): "
          + ", ".join(f"({zz:.2f}, {v:.2f})" for zz, v in r.worst))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
