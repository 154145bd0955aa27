"""Toolpaths: layer regions in, ordered extrusion paths out.

For each :class:`gcode.types.SliceLayer` region (bed XY, mm) this stage makes

* walls: ``perimeters`` loops by inward offsets. With extrusion width ``w`` and
  layer height ``h`` a line's cross-section is a rectangle with semicircular
  ends, area ``h * (w - h * (1 - pi/4))``, so lines are spaced
  ``s = w - h * (1 - pi/4)`` apart and loop ``k`` runs at ``s/2 + k*s`` inside
  the boundary: each loop owns a strip of width ``s`` and ``length * s * h``
  is that strip's volume. Parts of the region narrower than one line get a
  single centre line (``thin_walls``) or are reported;
* top/bottom skins: the part of the inside of the walls that some layer of
  the window above/below lacks; the window is at least ``top_layers`` /
  ``bottom_layers`` layers and at least ``min_skin_thickness_mm`` thick, so
  thin (variable) layers still give a solid skin. Solid lines are spaced
  ``s`` and alternate +/- ``infill_angle_deg``;
* sparse infill: rectilinear (one direction per layer, alternating) or grid
  (both directions every layer) at ``infill_percent``, anchored to the bed so
  lines stack, neighbours joined by short extrusions inside the part
  (``connect_infill``); islands with less infill area than
  ``solid_infill_below_area_mm2`` are solid; 100 % makes every layer solid;
* skirt or brim on the first layer (``adhesion: auto``: a brim when the
  first-layer contact is small for the part's height, see :func:`choose_adhesion`);
* support (from the supports stage's :class:`gcode.types.SupportPlan`): the
  sparse body as a loop around each island with lines along X inside at the
  plan's spacing, anchored to the bed so they stack, the interface as denser
  lines along Y; bridges: the plan's
  bridge areas are cut out of the solid skin and printed as lines across
  their shortest span, with the bridge flow and speed;
* order and travel: islands nearest-first, walls (``wall_order``), then
  solid, then sparse infill; a loop starts at its vertex nearest the head;
  hatch lines run column by column (one per lobe of a concave shape) as
  zigzags whose connectors run in the lane half a spacing inside the area
  (:func:`zigzag`; never on a wall, volume-exact for solid lines), narrow
  solid bands and thin parts as lines along them (never narrower than half
  the nozzle), and each island's lines as a nearest-neighbour tour improved
  by 2-opt (:func:`order_polylines`); a travel retracts when it leaves the
  part or (without ``combing``) is longer than ``retract_min_travel_mm``.

Paths are simplified to ``resolution_mm`` (no segment shorter than it where a
vertex can go). Geometry is shapely (GEOS) plus numpy; this module knows
nothing about G-code.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.ops
from shapely.geometry import MultiPolygon, Polygon, box
from shapely.errors import GEOSException
from shapely.geometry.base import BaseGeometry

from gcode.errors import InputError
from gcode.settings import PrinterSettings, ToolpathSettings
from gcode.supports import simplify_valid
from gcode.types import (Bridge, ExtrusionPath, LayerToolpaths, SlicedModel, SupportLayer,
                         SupportPlan, Toolpaths)

_QUAD_SEGS = 4          # arc segments per quarter circle in offsets
_SUPPORT_TOL_MM = 0.05  # a support sheath is simplified to this (as the supports shape their
                        # outlines): it follows the part's curves at 0.25 mm a vertex otherwise,
                        # 60 % of the bunny's support moves; the sheath holds up nothing finer
_AREA_EPS_MM2 = 1e-6    # polygons smaller than this are noise
_LANE_TOL_MM = 0.01     # a zigzag connector may come this much nearer the boundary than its lane
                        # (a routed one 1.5 times this: see lanes_of)
_SOLID_MAX_GAP = 8.0    # solid lines are joined across at most this many line spacings
_MIN_LINE_MM = 0.2      # a joined sparse line keeps at least this much of itself
_STRIP_FILL = 0.6       # a thin piece filling less of its bounding rectangle is bent, not a strip


def flow_spacing_mm(width_mm: float, height_mm: float) -> float:
    """Centre-to-centre spacing of adjacent lines: ``w - h * (1 - pi/4)``."""
    return width_mm - height_mm * (1.0 - math.pi / 4.0)


def line_area_mm2(width_mm: float, height_mm: float) -> float:
    """Cross-section of one line: a ``(w - h) x h`` rectangle plus two half discs of diameter h."""
    return height_mm * flow_spacing_mm(width_mm, height_mm)


@dataclass(frozen=True)
class _LayerGeometry:
    index: int
    z_bottom_mm: float
    z_top_mm: float
    region: BaseGeometry
    width_mm: float
    spacing_mm: float
    grid_mm: float = 0.0        # the slicer's precision grid the region came on (0: none)


# --- small geometry helpers (numpy in, numpy out) -----------------------------------------

def _polygonal(geom: BaseGeometry) -> BaseGeometry:
    """The polygonal part of an overlay's result (a Polygon or MultiPolygon): the
    lines and points a difference can leave make every later overlay on it GEOS's
    slow mixed-collection case."""
    if geom.geom_type in ("Polygon", "MultiPolygon"):
        return geom
    return MultiPolygon(polygons_of(geom))


def polygons_of(geom: BaseGeometry | None) -> list[Polygon]:
    """The non-empty polygons inside any shapely geometry."""
    if geom is None or geom.is_empty:
        return []
    parts = shapely.get_parts(geom)
    out = []
    for part in parts:
        if isinstance(part, Polygon):
            if part.area > _AREA_EPS_MM2:
                out.append(part)
        elif hasattr(part, "geoms"):
            out.extend(polygons_of(part))
    return out


def _simplified(region: BaseGeometry, tolerance_mm: float,
                min_area_mm2: float = 0.0) -> BaseGeometry:
    """``region`` simplified to ``tolerance_mm`` (:func:`gcode.supports.simplify_valid`:
    Douglas-Peucker where that keeps it valid with all its polygons and holes, else
    GEOS's topology-preserving simplifier, else the region as it is). With
    ``min_area_mm2`` its polygons and holes smaller than that are dropped first
    (Douglas-Peucker collapses them, which sent nearly every support sheath to
    the topology-preserving simplifier, 8x slower)."""
    if min_area_mm2 > 0:
        region = _without_specks(region, min_area_mm2)
    return simplify_valid(region, tolerance_mm)


def _resolved(geom: BaseGeometry, resolution_mm: float) -> BaseGeometry:
    """An offset simplified to ``resolution_mm``: Douglas-Peucker where that is
    valid and moves no more area than ``resolution_mm`` times the outline's
    length (Douglas-Peucker moves no point farther, so what it dropped beyond that
    was a polygon or hole narrower than twice the resolution, which no line
    prints), else :func:`_simplified` with specks under ``resolution_mm`` squared
    dropped; ``resolution_mm <= 0`` leaves it as it is."""
    if resolution_mm <= 0 or geom.is_empty:
        return geom
    quick = shapely.simplify(geom, resolution_mm, preserve_topology=False)
    if shapely.is_valid(quick) and (abs(shapely.area(quick) - shapely.area(geom)) <=
                                    resolution_mm * shapely.length(geom)):
        return quick
    return _simplified(geom, resolution_mm, resolution_mm ** 2)


def _without_specks(region: BaseGeometry, min_area_mm2: float) -> BaseGeometry:
    """``region``'s polygons of at least ``min_area_mm2``, each without its holes
    smaller than that."""
    parts = shapely.get_parts(region)
    if len(parts) == 0:
        return region
    areas = shapely.area(parts)
    holes = shapely.get_num_interior_rings(parts)
    if (areas >= min_area_mm2).all() and not holes.any():
        return region
    kept = []
    for part, area, n in zip(parts.tolist(), areas.tolist(), holes.tolist()):
        if area < min_area_mm2 or part.geom_type != "Polygon":
            continue
        if n:
            inner = [r for r in part.interiors if Polygon(r).area >= min_area_mm2]
            if len(inner) < n:
                part = Polygon(part.exterior, inner)
        kept.append(part)
    return MultiPolygon(kept)


def _floating(geom: BaseGeometry | None) -> BaseGeometry | None:
    """``geom`` with the same coordinates in floating precision.

    The slicer hands regions over on its precision grid (GEOS then overlays them
    by snap-rounding, robust but 5-10x slower on a few thousand vertices). The
    per-layer work runs in floating precision on those on-grid coordinates, and
    only where GEOS fails there again on the grid (:func:`_on_grid`)."""
    if geom is None or shapely.get_precision(geom) == 0:
        return geom
    return shapely.set_precision(geom, 0.0, mode="pointwise")


def _on_grid(geom: BaseGeometry | None, grid_mm: float) -> BaseGeometry | None:
    """``geom`` on a ``grid_mm`` precision grid (valid there), for the retry after
    a GEOS failure in floating precision; ``grid_mm <= 0`` leaves it as it is."""
    if geom is None or grid_mm <= 0 or geom.is_empty or shapely.get_precision(geom) >= grid_mm:
        return geom
    return snapped(geom, grid_mm)


def drop_short_segments(points: np.ndarray, min_length_mm: float, closed: bool) -> np.ndarray:
    """Remove vertices until no segment is shorter than ``min_length_mm``.

    points : (n, 2) float. The first and last vertex stay (for a closed ring
    they are the same point). Each pass drops the far vertex of every short
    segment (the near one for the final segment), never two neighbours at
    once, so the path moves by less than a segment length. Rings that would
    fall below 3 distinct vertices are returned unchanged.
    """
    pts = np.asarray(points, dtype=np.float64)
    if min_length_mm <= 0:
        return pts
    while len(pts) > 2:
        seg = np.hypot(*np.diff(pts, axis=0).T)
        short = seg < min_length_mm
        if not short.any():
            break
        n = len(pts)
        drop = np.zeros(n, dtype=bool)
        idx = np.flatnonzero(short)
        far = idx + 1
        far = np.where(far == n - 1, idx, far)   # last segment: drop its start instead
        far = far[(far > 0) & (far < n - 1)]
        if len(far) == 0:
            break
        drop[far] = True
        drop[1:] &= ~drop[:-1]                   # never two neighbours in one pass
        if closed and n - int(drop.sum()) < 4:
            break
        pts = pts[~drop]
    return pts


def _ring_paths(geom: BaseGeometry) -> list[np.ndarray]:
    """Exterior and interior rings of every polygon, as closed (n, 2) arrays."""
    polys = polygons_of(geom)
    if not polys:
        return []
    rings = shapely.get_rings(np.array(polys, dtype=object))
    xy, ring_id = shapely.get_coordinates(rings, return_index=True)
    return np.split(xy, np.flatnonzero(ring_id[1:] != ring_id[:-1]) + 1)


def _rotate(points: np.ndarray, angle_rad: float) -> np.ndarray:
    """(n, 2) points rotated counter-clockwise by ``angle_rad`` about the origin."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return points @ np.array([[c, s], [-s, c]])


def _polygon_edges(region: BaseGeometry) -> np.ndarray:
    """All ring edges of a (multi)polygon: (e, 4) float (x0, y0, x1, y1)."""
    rings = shapely.get_rings(np.array(polygons_of(region), dtype=object)) if region is not None \
        else np.empty(0, dtype=object)
    if len(rings) == 0:
        return np.zeros((0, 4))
    coords, ring_id = shapely.get_coordinates(rings, return_index=True)
    same = ring_id[1:] == ring_id[:-1]
    return np.hstack([coords[:-1][same], coords[1:][same]])


def hatch(region: BaseGeometry, spacing_mm: float, angle_rad: float,
          phase_mm: float = 0.0, min_length_mm: float = 1e-9) -> list[np.ndarray]:
    """Parallel lines at ``angle_rad`` clipped to ``region``, in zigzag order.

    Lines sit at ``phase_mm + k * spacing_mm`` across their direction,
    anchored to the bed origin so that the same lines recur on every layer.
    Scanline fill in numpy: every ring edge is crossed with the lines its
    y-range spans (half-open, so a vertex on a line counts once), crossings
    are sorted along each line and paired even-odd. Returns (2, 2) float
    arrays (start, end), in columns that zigzag (see :func:`_chain_order`);
    pieces shorter than ``min_length_mm`` are left out.
    """
    if region is None or region.is_empty or spacing_mm <= 0:
        return []
    edges = _polygon_edges(region)
    if len(edges) == 0:
        return []
    # rotate so that the lines are horizontal
    p0 = _rotate(edges[:, :2], -angle_rad)
    p1 = _rotate(edges[:, 2:], -angle_rad)
    y0, y1 = p0[:, 1], p1[:, 1]
    lo, hi = np.minimum(y0, y1), np.maximum(y0, y1)
    k_lo = np.ceil((lo - phase_mm) / spacing_mm).astype(np.int64)      # first line with y >= lo
    k_hi = np.ceil((hi - phase_mm) / spacing_mm).astype(np.int64)      # first line with y >= hi
    count = np.maximum(k_hi - k_lo, 0)                                 # lines with lo <= y < hi
    total = int(count.sum())
    if total == 0:
        return []
    edge = np.repeat(np.arange(len(edges)), count)
    first = np.repeat(np.cumsum(count) - count, count)
    k = k_lo[edge] + (np.arange(total) - first)
    y = phase_mm + spacing_mm * k
    t = (y - y0[edge]) / (y1[edge] - y0[edge])
    x = p0[edge, 0] + t * (p1[edge, 0] - p0[edge, 0])
    order = np.lexsort((x, k))
    k, x, y = k[order], x[order], y[order]
    # crossings pair up within each line (even-odd rule): (0,1), (2,3), ...
    start_of_line = np.r_[True, k[1:] != k[:-1]]
    line_pos = np.arange(total) - np.maximum.accumulate(np.where(start_of_line, np.arange(total), 0))
    a = np.flatnonzero(line_pos % 2 == 0)
    a = a[a + 1 < total]
    a = a[k[a + 1] == k[a]]
    xa, xb, yk, kk = x[a], x[a + 1], y[a], k[a]
    keep = xb - xa > max(min_length_mm, 1e-9)
    xa, xb, yk, kk = xa[keep], xb[keep], yk[keep], kk[keep]
    if len(xa) == 0:
        return []
    order, flip = _chain_order(kk, xa, xb, spacing_mm)
    xa, xb, yk, flip = xa[order], xb[order], yk[order], flip
    start = np.stack([np.where(flip, xb, xa), yk], axis=1)
    end = np.stack([np.where(flip, xa, xb), yk], axis=1)
    seg = np.stack([_rotate(start, angle_rad), _rotate(end, angle_rad)], axis=1)
    return list(seg)


def _chain_order(line: np.ndarray, xa: np.ndarray, xb: np.ndarray,
                 spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Print order for scanline segments (sorted by line, then x): chains, zigzagging.

    A chain is a run of segments on consecutive lines whose x-intervals
    overlap (one column of a concave shape), so within a chain each travel
    is a step to the next line. Chains follow each other nearest-end first.
    Returns the segment order and, per ordered segment, whether it runs
    right to left.
    """
    n = len(line)
    chain_of = np.empty(n, dtype=np.int64)
    chains: list[list[int]] = []
    prev: list[int] = []          # segments of the previous line (indices), by x
    i = 0
    line_list, xa_list, xb_list = line.tolist(), xa.tolist(), xb.tolist()
    while i < n:
        j = i
        while j < n and line_list[j] == line_list[i]:
            j += 1
        current = list(range(i, j))
        usable = prev if prev and line_list[prev[0]] == line_list[i] - 1 else []
        taken = set()
        p = 0
        for c in current:
            while p < len(usable) and xb_list[usable[p]] <= xa_list[c]:
                p += 1
            q = p
            chosen = None
            while q < len(usable) and xa_list[usable[q]] < xb_list[c]:
                if usable[q] not in taken:
                    chosen = usable[q]
                    break
                q += 1
            if chosen is None:
                chain_of[c] = len(chains)
                chains.append([c])
            else:
                taken.add(chosen)
                chain_of[c] = chain_of[chosen]
                chains[chain_of[c]].append(c)
        prev = current
        i = j
    # chains nearest-end first, each run from the end nearer the previous chain's last point
    order: list[int] = []
    flips: list[bool] = []
    remaining = set(range(len(chains)))
    pos = None
    while remaining:
        best, best_d, best_rev = None, None, False
        for c in remaining:
            segs = chains[c]
            if pos is None:
                best = c
                break
            a0 = (xa_list[segs[0]], line_list[segs[0]] * spacing_mm)
            a1 = (xa_list[segs[-1]], line_list[segs[-1]] * spacing_mm)
            for cand, rev in ((a0, False), (a1, True)):
                d = (cand[0] - pos[0]) ** 2 + (cand[1] - pos[1]) ** 2
                if best_d is None or d < best_d:
                    best, best_d, best_rev = c, d, rev
        remaining.discard(best)
        segs = chains[best][::-1] if best_rev else chains[best]
        for m, sidx in enumerate(segs):
            order.append(sidx)
            flips.append(m % 2 == 1)
        last = segs[-1]
        pos = (xb_list[last] if not flips[-1] else xa_list[last], line_list[last] * spacing_mm)
    return np.array(order, dtype=np.int64), np.array(flips, dtype=bool)


def hatch_reference(region: BaseGeometry, spacing_mm: float, angle_rad: float,
                    phase_mm: float = 0.0) -> list[np.ndarray]:
    """:func:`hatch` the slow obvious way (one shapely intersection per line; for tests)."""
    if region is None or region.is_empty:
        return []
    c, s = math.cos(-angle_rad), math.sin(-angle_rad)
    rot = shapely.affinity.affine_transform(region, (c, -s, s, c, 0.0, 0.0))
    minx, miny, maxx, maxy = rot.bounds
    out = []
    for k in range(math.ceil((miny - phase_mm) / spacing_mm),
                   math.floor((maxy - phase_mm) / spacing_mm) + 1):
        y = phase_mm + k * spacing_mm
        cut = rot.intersection(shapely.LineString([(minx - 1, y), (maxx + 1, y)]))
        for part in shapely.get_parts(cut):
            if part.geom_type == "LineString" and part.length > 1e-9:
                xy = np.asarray(part.coords)[:, :2]
                out.append(_rotate(np.array([xy[0], xy[-1]]), angle_rad))
    return out


# --- the stage ---------------------------------------------------------------------------

def flow_width_mm(width_mm: float, height_mm: float, flow: float) -> float:
    """The width whose line carries ``flow`` times the flow of a ``width_mm`` line."""
    c = height_mm * (1.0 - math.pi / 4.0)
    return flow * (width_mm - c) + c


def choose_adhesion(sliced: SlicedModel, settings: ToolpathSettings,
                    name: str = "") -> tuple[str, str, float, list[str]]:
    """(skirt | brim | none, why, first-layer contact mm^2, warnings).

    ``adhesion: auto`` adds a brim when the part is taller than
    ``auto_brim_height_ratio`` times the diameter of a disc with the area of its
    first-layer contact (a part that stands on little for its height), else a
    skirt. A part that stands on little is reported either way.
    """
    layers = sliced.layers
    contact = float(layers[0].region.area) if layers and layers[0].region is not None else 0.0
    height = float(layers[-1].z_top_mm) if layers else 0.0
    diameter = 2.0 * math.sqrt(contact / math.pi)
    ratio = height / diameter if diameter > 0 else math.inf
    limit = settings.auto_brim_height_ratio
    figures = (f"first-layer contact {contact:.1f} mm^2 (a {diameter:.1f} mm disc) for "
               f"{height:.1f} mm of height: ratio {ratio:.2f}")
    if settings.adhesion == "auto":
        kind = "brim" if ratio > limit else "skirt"
        why = f"auto: {figures} {'>' if kind == 'brim' else '<='} {limit:g}"
    else:
        kind = settings.adhesion
        why = f"toolpaths.adhesion: {kind}"
    warnings = []
    if ratio > limit:
        warnings.append(f"{name}: stands on little: {figures} > {limit:g} "
                        f"(toolpaths.auto_brim_height_ratio); "
                        + ("a brim is added" if kind == "brim" else f"adhesion is {kind}"))
    return kind, why, contact, warnings


def generate_toolpaths(sliced: SlicedModel, settings: ToolpathSettings,
                       printer: PrinterSettings, name: str | None = None,
                       supports: SupportPlan | None = None) -> Toolpaths:
    """All layers' ordered extrusion paths for a sliced model (and its supports, if planned).

    The work that needs no nozzle position runs on ``settings.workers`` processes
    (:func:`gcode.parallel.layer_map`, forked: they inherit the layers and the
    support plan), in three passes: each layer's walls and inside, each layer's
    skin region (an overlay with the layers of its skin window), then each layer's
    islands (skins, infill, bridges), the area its travels may cross and its support
    lines' geometry. What depends on where the nozzle is (adhesion, the support
    lines' order, the islands' order, retractions)
    is done here, layer by layer in print order, as the workers' results arrive.
    Results come back as the per-layer functions return them, and a repaired layer
    (:class:`_LayerRepairs`) with its note, so the G-code does not depend on the
    number of workers.
    """
    from gcode.parallel import layer_map, worker_count

    name = name or sliced.placed.mesh.name
    workers = worker_count(settings.workers)
    layers = _layer_geometry(sliced.layers, settings, printer)
    if supports is not None and len(supports.layers) != len(layers):
        raise ValueError(f"support plan has {len(supports.layers)} layers, the model {len(layers)}")
    if not layers:
        raise InputError(f"{name}: nothing to print: the slicer produced no layers")
    warnings: list[str] = []
    empty = next((i for i, g in enumerate(layers) if not g.region.is_empty), len(layers))
    if empty == len(layers):
        raise InputError(f"{name}: nothing to print: every layer's region is empty")
    if empty > 0:
        warnings.append(f"{name}: the lowest {empty} layers are empty: the part starts "
                        f"{layers[empty].z_bottom_mm:.2f} mm above the bed, unsupported")
    adhesion, adhesion_reason, contact, adhesion_warnings = choose_adhesion(sliced, settings, name)
    warnings.extend(adhesion_warnings)
    min_width = printer.nozzle_diameter_mm / 2.0    # no line is narrower
    repairs = _LayerRepairs(settings.repair_grid_mm)

    def repaired(i: int, work):
        """``repairs.run`` on layer i alone, wherever it runs: (result, the layer as
        repaired or None, the repair's notes), for this process to adopt."""
        local = _LayerRepairs(settings.repair_grid_mm)
        one = [layers[i]]
        result = local.run(one, 0, work)
        return result, (one[0] if local.notes else None), local.notes

    def adopt(i: int, fixed, notes) -> None:
        if fixed is not None:
            layers[i] = fixed
        repairs.notes.extend(notes)

    # each layer's cost, for chunks of about equal cost: its outline's vertices, and
    # its support's (islands of support are many and small; the bunny's lowest layers
    # are the dearest for both)
    outline = shapely.get_num_coordinates(np.array([g.region for g in layers], dtype=object))
    weights = outline.astype(np.float64)
    if supports is not None:
        weights += shapely.get_num_coordinates(np.array(
            [x for sl in supports.layers for x in (sl.body, sl.interface)], dtype=object)
        ).reshape(-1, 2).sum(axis=1)

    # pass 1: walls and inside of every layer
    inner = []
    for i, (walls, fixed, notes) in enumerate(layer_map(
            lambda i: repaired(i, lambda g, grid: _walls_and_inside(g, settings, min_width)),
            len(layers), workers, outline)):
        adopt(i, fixed, notes)
        inner.append(walls)
    solid = repairs.solid_regions(layers, inner, settings, workers, outline)

    # pass 2: each layer's islands and support area on the workers, ordered here
    def layer_parts(i: int):
        support = supports.layers[i] if supports is not None else None
        bridges = support.bridges if support is not None else ()

        def islands_of(g: _LayerGeometry, grid: float | None):
            if grid is None:
                return _layer_islands(g, inner[i], solid[i], settings, bridges, supports,
                                      min_width)
            return _layer_islands(g, _walls_and_inside(g, settings, min_width),
                                  snapped(solid[i], grid), settings, tuple(dataclasses.replace(
                                      b, region=snapped(b.region, grid)) for b in bridges),
                                  supports, min_width)
        (islands, lost), fixed, notes = repaired(i, islands_of)
        layer = fixed if fixed is not None else layers[i]
        notes = list(notes)
        before = len(notes)
        support_area = (_union_repaired(support.body, support.interface, layer,
                                        "support body and interface", settings, notes)
                        if support is not None else MultiPolygon())
        # a union (or disjoint valid parts put together) is valid; the first part alone
        # after a failed repair may not be
        within = layer.region if support_area.is_empty else _union_repaired(
            layer.region, support_area, layer, "part and support (travel area)", settings, notes,
            b_valid=len(notes) == before)
        lines = (_support_lines(layers[i], support, supports, settings)
                 if support is not None and not support_area.is_empty else None)
        return islands, lost, fixed, notes, support_area, within, lines

    position = (printer.bed_x_mm / 2.0, printer.bed_y_mm / 2.0)
    out: list[LayerToolpaths] = []
    thin_lost_mm2 = 0.0
    for i, (islands, lost, fixed, notes, support_area, within, support_lines) in enumerate(
            layer_map(layer_parts, len(layers), workers, weights)):
        layer = layers[i]
        paths: list[ExtrusionPath] = []
        if i == 0 and adhesion != "none":
            base = next((g for g in layers if not g.region.is_empty), layer)
            # a skirt goes round the support too; a brim holds the part itself
            outline = base.region if support_area.is_empty or adhesion == "brim" else \
                shapely.union(base.region, support_area.convex_hull)
            paths.extend(_adhesion(layer, outline, adhesion, settings, printer, warnings))
            if paths:
                position = tuple(paths[-1].points[-1])
        if support_lines is not None:
            paths.extend(_support_paths(support_lines, position))
            if paths:
                position = tuple(paths[-1].points[-1])
        adopt(i, fixed, notes)
        layer = layers[i]
        thin_lost_mm2 += lost
        paths.extend(_order_islands(islands, position, settings.wall_order))
        if paths:
            position = tuple(paths[-1].points[-1])
        retract = _retract_flags(paths, within, settings, out[-1] if out else None)
        out.append(LayerToolpaths(index=layer.index, z_mm=layer.z_top_mm,
                                  height_mm=layer.z_top_mm - layer.z_bottom_mm,
                                  paths=tuple(paths), retract=tuple(retract),
                                  region_area_mm2=float(layer.region.area)))
    if thin_lost_mm2 > 0.5:
        warnings.append(f"{name}: {thin_lost_mm2:.1f} mm^2 of layer area (summed over layers) "
                        "is too thin for a wall and is not printed")
    warnings.extend(f"{name}: {note}" for note in repairs.notes)
    _check_bed(out, printer, name)
    return Toolpaths(layers=tuple(out), warnings=tuple(warnings), adhesion=adhesion,
                     adhesion_reason=adhesion_reason, contact_mm2=contact)


def snapped(geom: BaseGeometry | None, grid_mm: float) -> BaseGeometry | None:
    """``geom`` made valid and snapped to a ``grid_mm`` precision grid (polygonal
    parts only; ``None`` stays ``None``)."""
    if geom is None or geom.is_empty:
        return geom
    fixed = shapely.set_precision(shapely.make_valid(geom, method="structure"), grid_mm)
    return MultiPolygon(polygons_of(fixed)) if fixed.geom_type != "Polygon" else fixed


def _union_repaired(a: BaseGeometry, b: BaseGeometry, layer: _LayerGeometry, what: str,
                    settings: ToolpathSettings, notes: list[str],
                    b_valid: bool = False) -> BaseGeometry:
    """``a`` ∪ ``b``; on a GEOS failure the union of both snapped to the repair
    grid (then 10x, 100x it), and failing that ``a`` alone, with a note each.
    Where the two are valid and do not meet (a part and its support, which keeps
    its distance from it; a body and an interface apart) their polygons are put
    together as they are: the same set, without an overlay (on the bunny 0.02 s of
    checks in place of 0.22 s of part-and-support unions; its body and interface
    meet on 188 of 397 layers); ``b_valid``: ``b`` is known to be valid."""
    try:
        if (a.is_empty or b.is_empty or not shapely.intersects(a, b)) and \
                shapely.is_valid(a) and (b_valid or shapely.is_valid(b)):
            return MultiPolygon(polygons_of(a) + polygons_of(b))
        return shapely.union(a, b)
    except GEOSException as exc:
        reason = str(exc).split(" between ")[0].split(" at ")[0][:120]
    where = f"layer {layer.index} (z {layer.z_top_mm:.2f} mm): geometry error ({reason}) in " \
            f"the union of {what}"
    for grid in _LayerRepairs(settings.repair_grid_mm).grids_mm:
        try:
            out = shapely.union(snapped(a, grid), snapped(b, grid))
        except GEOSException:
            continue
        notes.append(f"{where}; both were snapped to a {grid:g} mm grid and joined again")
        return out
    notes.append(f"{where} that no repair grid fixes; the first is used alone")
    return a


class _LayerRepairs:
    """A GEOS failure in one layer's work (a ``TopologyException`` on a nearly
    degenerate region) costs that layer a repair, never the job: its region is
    made valid and snapped to ``grid_mm`` (then 10x, 100x that) and the work is
    done again on the repaired layer, which replaces it; what was done is one
    note per layer (the stage's warnings). A layer no grid repairs is left
    empty, with a note saying so."""

    def __init__(self, grid_mm: float):
        self.grids_mm = (grid_mm, 10.0 * grid_mm, 100.0 * grid_mm)
        self.notes: list[str] = []

    def run(self, layers: list[_LayerGeometry], i: int, work):
        """``work(layers[i], None)``; on a GEOS failure ``work(repaired, grid_mm)``."""
        try:
            return work(layers[i], None)
        except GEOSException as exc:
            reason = str(exc).split(" between ")[0].split(" at ")[0][:120]
        layer = layers[i]
        for grid in self.grids_mm:
            try:
                fixed = dataclasses.replace(layer, region=snapped(layer.region, grid))
                result = work(fixed, grid)
            except GEOSException:
                continue
            layers[i] = fixed
            self.notes.append(f"layer {layer.index} (z {layer.z_top_mm:.2f} mm): geometry error "
                              f"({reason}); its region was snapped to a {grid:g} mm grid and "
                              f"done again (area {layer.region.area:.2f} -> "
                              f"{fixed.region.area:.2f} mm^2)")
            return result
        layers[i] = dataclasses.replace(layer, region=MultiPolygon())
        self.notes.append(f"layer {layer.index} (z {layer.z_top_mm:.2f} mm): geometry error "
                          f"({reason}) that no repair grid up to {self.grids_mm[-1]:g} mm "
                          f"fixes; the layer is left empty")
        return work(layers[i], self.grids_mm[-1])

    def solid_regions(self, layers: list[_LayerGeometry], inner: list[list[_IslandWalls]],
                      settings: ToolpathSettings, workers: int = 1,
                      weights=None) -> list[BaseGeometry | None]:
        """:func:`_solid_regions` (it overlays neighbouring layers; on ``workers``
        processes, ``weights`` as :func:`gcode.parallel.layer_map`'s); on a GEOS
        failure, again here with every region and inside snapped to the repair
        grid, and failing that every layer solid."""
        try:
            return _solid_regions(layers, inner, settings, workers, weights)
        except GEOSException as exc:
            reason = str(exc).split(" between ")[0].split(" at ")[0][:120]
        grid = self.grids_mm[0]
        fixed = [dataclasses.replace(g, region=snapped(g.region, grid)) for g in layers]
        walls = [[dataclasses.replace(w, inside=snapped(w.inside, grid)) for w in ws]
                 for ws in inner]
        try:
            out = _solid_regions(fixed, walls, settings)
            self.notes.append(f"top/bottom skins: geometry error ({reason}); regions snapped to "
                              f"a {grid:g} mm grid and done again")
            return out
        except GEOSException:
            self.notes.append(f"top/bottom skins: geometry error ({reason}) that the repair "
                              f"grid does not fix; every layer's infill is solid")
            return [None] * len(layers)


@dataclass(frozen=True)
class _SupportLines:
    """A layer's support lines before their order (no nozzle position needed: made
    on the workers): the stubs of islands too narrow for a loop, the body's loops
    (sheath) and X lines, the interface's Y lines, each in hatch order."""

    width_mm: float
    body_speed_mm_s: float
    interface_speed_mm_s: float
    stubs: list            # (n, 2) lines, in the body's polygon order
    rings: list            # closed (n, 2) loops around the body's islands
    body: list             # hatch lines inside the loops
    interface: list        # hatch lines of the interface


def _support_lines(layer: _LayerGeometry, support: SupportLayer, plan: SupportPlan,
                   settings: ToolpathSettings) -> _SupportLines:
    """The geometry of :func:`_support_paths` (everything but the order)."""
    h = layer.z_top_mm - layer.z_bottom_mm
    w = flow_width_mm(layer.width_mm, h, plan.flow)
    s = flow_spacing_mm(w, h)
    first = layer.index == 0 or layer.z_bottom_mm <= 1e-9
    cap = settings.first_layer_speed_mm_s if first else math.inf
    res = settings.resolution_mm
    stubs, rings, body, interface = [], [], [], []
    if not support.body.is_empty:
        centre = support.body.buffer(-s / 2, quad_segs=_QUAD_SEGS)
        if not centre.is_empty:
            centre = _simplified(centre, _SUPPORT_TOL_MM, _SUPPORT_TOL_MM ** 2)
        rings = [drop_short_segments(r, res, closed=True) for r in _ring_paths(centre)]
        parts = np.array(polygons_of(support.body), dtype=object)
        shapely.prepare(centre)
        for part in parts[~shapely.intersects(centre, parts)] if len(parts) else ():
            line = _centre_line(part, h)
            if line is not None:
                stubs.append(line[0])
        body = hatch(centre, plan.body_spacing_mm, 0.0, 0.0, res)
    if not support.interface.is_empty:
        interface = hatch(support.interface, plan.interface_spacing_mm, math.pi / 2, 0.0, res)
    return _SupportLines(width_mm=w, body_speed_mm_s=min(plan.speed_mm_s, cap),
                         interface_speed_mm_s=min(plan.interface_speed_mm_s, cap),
                         stubs=stubs, rings=rings, body=body, interface=interface)


def _support_paths(lines: _SupportLines, position) -> list[ExtrusionPath]:
    """The layer's support (:func:`_support_lines`) in print order from ``position``:
    the body as one loop around each island (a sheath, as PrusaSlicer's, so its
    edges hold what lies above) with lines along X inside, the interface as lines
    along Y; nearest end first. An island too narrow for a loop gets one line
    along its long axis.
    """
    w = lines.width_mm
    pos = np.asarray(position, dtype=np.float64)
    out: list[ExtrusionPath] = []
    speed = lines.body_speed_mm_s
    for line in lines.stubs:
        out.append(ExtrusionPath("support", line, w, speed))
    # rings nearest-first by their bounding-box centres (many small islands: one
    # distance per ring, not per vertex), each started at its vertex nearest the head
    rings = lines.rings
    centres = np.array([(r.min(axis=0) + r.max(axis=0)) / 2 for r in rings]).reshape(-1, 2)
    left = np.ones(len(rings), dtype=bool)
    for _ in range(len(rings)):
        d = ((centres - pos) ** 2).sum(axis=1)
        d[~left] = np.inf
        j = int(np.argmin(d))
        left[j] = False
        ring = _start_nearest(rings[j], pos)
        out.append(ExtrusionPath("support", ring, w, speed))
        pos = ring[-1]
    for seg in _order_lines(lines.body, pos):
        out.append(ExtrusionPath("support", seg, w, speed))
        pos = seg[-1]
    for seg in _order_lines(lines.interface, pos):
        out.append(ExtrusionPath("support-interface", seg, w, lines.interface_speed_mm_s))
        pos = seg[-1]
    return out


def _layer_geometry(slice_layers, settings: ToolpathSettings,
                    printer: PrinterSettings) -> list[_LayerGeometry]:
    out = []
    for n, sl in enumerate(slice_layers):
        h = float(sl.z_top_mm - sl.z_bottom_mm)
        factor = settings.first_layer_width_factor if n == 0 else settings.extrusion_width_factor
        w = factor * printer.nozzle_diameter_mm
        if h <= 0:
            raise InputError(f"layer {sl.index}: height {h:g} mm is not positive")
        if w <= h * (1 - math.pi / 4) or w < h:
            raise InputError(f"toolpaths: extrusion width {w:.3f} mm is narrower than the layer "
                             f"height {h:.3f} mm (toolpaths.extrusion_width_factor)")
        region = sl.region if sl.region is not None else MultiPolygon()
        if not region.is_empty and not region.is_valid:
            region = shapely.make_valid(region)
        grid = float(shapely.get_precision(region))
        if settings.resolution_mm > 0 and not region.is_empty:
            region = _simplified(_floating(region), settings.resolution_mm)
        out.append(_LayerGeometry(index=sl.index, z_bottom_mm=float(sl.z_bottom_mm),
                                  z_top_mm=float(sl.z_top_mm), region=_floating(region),
                                  width_mm=w, spacing_mm=flow_spacing_mm(w, h), grid_mm=grid))
    return out


@dataclass
class _IslandWalls:
    island: Polygon
    loops: list[list[np.ndarray]]   # loops[k] = rings at depth k (0 = outer wall)
    thin: list[tuple[np.ndarray, float]]  # (points, width) single lines
    inside: BaseGeometry            # inside of the innermost wall (infill area)
    lost_mm2: float


def _grid_of(layer: _LayerGeometry) -> float:
    """The grid a layer's work falls back to: its region's own (a repaired layer's)
    or the slicer's."""
    return max(float(shapely.get_precision(layer.region)), layer.grid_mm)


def _walls_and_inside(layer: _LayerGeometry, settings: ToolpathSettings,
                      min_width: float = 0.0) -> list[_IslandWalls]:
    """Per island of the layer's region: wall loops, thin walls, the inside of the
    walls. In floating precision; on a GEOS failure again on the layer's grid."""
    try:
        return _walls_of(dataclasses.replace(layer, region=_floating(layer.region)), settings,
                         min_width)
    except GEOSException:
        grid = _grid_of(layer)
        if grid <= 0:
            raise
        return _walls_of(dataclasses.replace(layer, region=_on_grid(layer.region, grid)),
                         settings, min_width)


def _walls_of(layer: _LayerGeometry, settings: ToolpathSettings,
              min_width: float) -> list[_IslandWalls]:
    s = layer.spacing_mm
    h = layer.z_top_mm - layer.z_bottom_mm
    n = settings.perimeters
    res = settings.resolution_mm
    out = []
    for island in polygons_of(layer.region):
        loops: list[list[np.ndarray]] = []
        thin: list[tuple[np.ndarray, float]] = []
        lost = 0.0
        first_centre = None
        for k in range(n):
            # offsets come back with a vertex or more per arc of every corner (half of
            # a skin's segments were under 0.015 mm): simplified to the resolution like
            # the region, for the paths and for every overlay made on them
            centre = _resolved(island.buffer(-(s / 2 + k * s), quad_segs=_QUAD_SEGS), res)
            if k == 0:
                first_centre = centre
            rings = [drop_short_segments(r, res, closed=True) for r in _ring_paths(centre)]
            if not rings:
                break
            loops.append(rings)
        inside = _resolved(island.buffer(-n * s, quad_segs=_QUAD_SEGS), res) if n else island
        if n:
            # What the walls do not reach: thinner than a line at the surface, or
            # gaps between loops that vanished. Strips of the first loop's band
            # the loop never covers become thin walls.
            covered = first_centre.buffer(s / 2, quad_segs=_QUAD_SEGS)
            missing = island.area - covered.area
            gap = island.difference(covered) if missing > 0.25 * s * s else None
            for piece in polygons_of(gap):
                if piece.area < 0.25 * s * s:
                    continue
                line = _centre_line(piece, h, min_width, straight_only=True) \
                    if settings.thin_walls else None
                if line is None:
                    lost += piece.area
                else:
                    thin.append(line)
        out.append(_IslandWalls(island=island, loops=loops, thin=thin,
                                inside=inside, lost_mm2=lost))
    return out


def _centre_line(piece: Polygon, height_mm: float, min_width_mm: float = 0.0,
                 straight_only: bool = False) -> tuple[np.ndarray, float] | None:
    """A single line along a thin piece, with the width that carries its area.

    The line is the long axis of the piece's minimum rotated rectangle, or
    (``straight_only``) for a piece that fills less than :data:`_STRIP_FILL` of
    that rectangle, its mid-curve (:func:`_ribbon_centre`; None when the piece
    is no simple ribbon). The line's flow spacing is area / length (width =
    that + h (1 - pi/4)), so the extruded volume equals the piece's area times
    the layer height. A line that would be narrower than ``min_width_mm`` is
    shortened about its middle until it has that width (the same volume); None
    when even that leaves less than a dot as long as it is wide.
    """
    rect = piece.minimum_rotated_rectangle
    if rect.geom_type != "Polygon":
        return None
    if straight_only and piece.area < _STRIP_FILL * rect.area:
        line = _ribbon_centre(piece)
        if line is None:
            return None
    else:
        c = np.asarray(rect.exterior.coords)[:4, :2]
        e1, e2 = c[1] - c[0], c[2] - c[1]
        if np.hypot(*e1) >= np.hypot(*e2):
            line = np.array([(c[0] + c[3]) / 2, (c[1] + c[2]) / 2])
        else:
            line = np.array([(c[0] + c[1]) / 2, (c[3] + c[2]) / 2])
    length = float(np.hypot(*np.diff(line, axis=0).T).sum())
    if length <= 1e-6:
        return None
    round_ends = height_mm * (1.0 - math.pi / 4.0)
    width = piece.area / length + round_ends
    if width < min_width_mm:
        short = piece.area / (min_width_mm - round_ends)
        if short < min_width_mm:
            return None
        middle = shapely.ops.substring(shapely.LineString(line), (length - short) / 2,
                                       (length + short) / 2)
        line = np.asarray(middle.coords)[:, :2]
        width = min_width_mm
    return line, width


def _ribbon_centre(piece: Polygon, step_mm: float = 0.5, lines: int = 1) -> np.ndarray | None:
    """Lines along a ribbon-like piece (a curved band without holes): its outline
    split at its two farthest-apart vertices into two sides, both sampled at the
    same fractions of their length; line k runs at ``(k + 1/2) / lines`` of the
    way from one side to the other, the lines joined end to end into one
    serpentine. None when the piece has holes or a line leaves the piece."""
    if len(piece.interiors):
        return None
    ring = np.asarray(piece.exterior.coords)[:-1, :2]
    if len(ring) < 4:
        return None
    i = int(np.argmax(((ring - ring[0]) ** 2).sum(axis=1)))
    j = int(np.argmax(((ring - ring[i]) ** 2).sum(axis=1)))
    i, j = min(i, j), max(i, j)
    if j - i < 2 or len(ring) - (j - i) < 2:
        return None
    one = ring[i:j + 1]
    two = np.concatenate([ring[j:], ring[:i + 1]])[::-1]       # also from ring[i] to ring[j]

    def along(side: np.ndarray, t: np.ndarray) -> np.ndarray:
        cum = np.r_[0.0, np.cumsum(np.hypot(*np.diff(side, axis=0).T))]
        d = t * cum[-1]
        return np.stack([np.interp(d, cum, side[:, 0]), np.interp(d, cum, side[:, 1])], axis=1)
    span = float(np.hypot(*(ring[j] - ring[i])))
    t = np.linspace(0.0, 1.0, max(3, int(math.ceil(span / step_mm)) + 1))
    a, b = along(one, t), along(two, t)
    curves = []
    for k in range(lines):
        f = (k + 0.5) / lines
        curve = a + f * (b - a)
        curves.append(curve if k % 2 == 0 else curve[::-1])
    out = np.concatenate(curves)
    if not piece.buffer(_LANE_TOL_MM).covers(shapely.LineString(out)):
        return None
    return out


def _narrow_strips(solid: BaseGeometry, spacing_mm: float, height_mm: float,
                   min_width_mm: float) -> tuple[BaseGeometry, list[tuple[np.ndarray, float]]]:
    """Split a solid area into what is hatched and bands narrower than three line
    spacings (along a steep wall), each printed as one or two lines along
    itself (:func:`_centre_line`, :func:`_ribbon_centre`) whose width carries its
    area, instead of a row of stubs across it. Returns (the rest, [(line, width)])."""
    r = 1.5 * spacing_mm
    wide = solid.buffer(-r, join_style="mitre").buffer(r, join_style="mitre")
    if solid.area - wide.area < 0.5 * spacing_mm * spacing_mm:
        return solid, []               # nothing narrow enough to matter
    narrow = _polygonal(solid.difference(wide))
    strips: list[tuple[np.ndarray, float]] = []
    taken = []
    round_ends = height_mm * (1.0 - math.pi / 4.0)
    max_width = 1.5 * spacing_mm + round_ends
    for piece in polygons_of(narrow):
        if piece.area < 0.5 * spacing_mm * spacing_mm:
            continue
        line = _centre_line(piece, height_mm, min_width_mm, straight_only=True)
        if line is not None and line[1] > max_width:
            curve = _ribbon_centre(piece, lines=2)
            line = None
            if curve is not None:
                width = piece.area / float(np.hypot(*np.diff(curve, axis=0).T).sum()) + round_ends
                if min_width_mm <= width <= max_width:
                    line = (curve, width)
        if line is not None:
            strips.append(line)
            taken.append(piece)
    if not taken:
        return solid, []
    return _polygonal(solid.difference(shapely.union_all(taken))), strips


def _skin_window(layers: list[_LayerGeometry], i: int, settings: ToolpathSettings):
    """Indices of layers below and above whose absence makes layer i solid,
    and whether the window runs off the bottom or top of the part."""
    n = len(layers)
    t = settings.min_skin_thickness_mm
    below, off_bottom = [], False
    if settings.bottom_layers > 0 or t > 0:
        j = i - 1
        while True:
            gap = layers[i].z_bottom_mm - (layers[j].z_top_mm if j >= 0 else 0.0)
            if not (i - j <= settings.bottom_layers or gap < t - 1e-9):
                break
            if j < 0:
                off_bottom = True
                break
            below.append(j)
            j -= 1
    above, off_top = [], False
    if settings.top_layers > 0 or t > 0:
        j = i + 1
        while True:
            gap = (layers[j].z_bottom_mm if j < n else layers[-1].z_top_mm) - layers[i].z_top_mm
            if not (j - i <= settings.top_layers or gap < t - 1e-9):
                break
            if j >= n:
                off_top = True
                break
            above.append(j)
            j += 1
    return below, above, off_bottom or off_top


def _solid_regions(layers: list[_LayerGeometry], inner: list[list[_IslandWalls]],
                   settings: ToolpathSettings, workers: int = 1,
                   weights=None) -> list[BaseGeometry | None]:
    """Per layer, the part of the inside of the walls that must be solid
    (``None``: all of it): where some layer of the skin window has no material.

    The inside is cut down by each window layer's region in turn (it only
    shrinks, so the overlays stay small); what is left is sparse, the rest solid.
    Each layer's is a function of the layers alone, computed on ``workers``
    processes (:func:`gcode.parallel.layer_map`; a GEOS failure is raised here as
    it would be in one process: the first failing layer's).
    """
    from gcode.parallel import layer_map

    n = len(layers)
    if settings.infill_percent >= 100.0:
        return [None] * n
    for layer in layers:
        shapely.prepare(layer.region)   # containment tests below skip most overlays

    def solid_at(i: int) -> BaseGeometry | None:
        below, above, off = _skin_window(layers, i, settings)
        if off:
            return None
        parts = [w.inside for w in inner[i] if not w.inside.is_empty]
        if not parts:
            return MultiPolygon()
        window = [layers[j].region for j in below + above]
        try:
            return _solid_of(_floating(shapely.union_all(parts) if len(parts) > 1
                                       else parts[0]), window)
        except GEOSException:
            grid = _grid_of(layers[i])
            if grid <= 0:
                raise
            return _solid_of(_on_grid(shapely.union_all(parts), grid),
                             [_on_grid(r, grid) for r in window])

    return list(layer_map(solid_at, n, workers, weights))


def _solid_of(inside: BaseGeometry, window: list[BaseGeometry]) -> BaseGeometry:
    """The part of ``inside`` that some region of ``window`` lacks."""
    covered = inside
    for region in window:
        if shapely.contains(region, covered):
            continue
        covered = covered.intersection(region)
        if covered.is_empty:
            break
    if covered.is_empty:
        return inside
    if abs(covered.area - inside.area) < 1e-9 * max(1.0, inside.area):
        return MultiPolygon()
    return _polygonal(inside.difference(covered))


@dataclass
class _Island:
    start_hint: np.ndarray
    walls: list[list[np.ndarray]]
    thin: list[tuple[np.ndarray, float]]
    solid_lines: list[np.ndarray]
    sparse_lines: list[np.ndarray]
    sparse_lanes: tuple | None          # lanes_of(sparse area): where joins between lines run
    sparse_join_mm: float               # longest join between two ordered sparse lines
    solid_strips: list[tuple[np.ndarray, float]]   # narrow solid bands: (line, width)
    width_mm: float
    speeds: dict
    bridge_lines: list[np.ndarray]
    bridge_width_mm: float
    solid_lanes: tuple | None = None    # lanes_of(hatched solid area, s/2)
    spacing_mm: float = 0.0
    solid_overlap_mm: float = 0.0
    resolution_mm: float = 0.0
    height_mm: float = 0.0
    min_width_mm: float = 0.0


def _speeds(layer: _LayerGeometry, settings: ToolpathSettings) -> dict:
    if layer.index == 0 or layer.z_bottom_mm <= 1e-9:
        v = settings.first_layer_speed_mm_s
        return {k: min(v, getattr(settings, a)) for k, a in (
            ("wall-outer", "outer_wall_speed_mm_s"), ("wall-inner", "wall_speed_mm_s"),
            ("thin-wall", "wall_speed_mm_s"), ("skin", "print_speed_mm_s"),
            ("infill", "print_speed_mm_s"), ("skirt", "print_speed_mm_s"),
            ("brim", "print_speed_mm_s"))}
    return {"wall-outer": settings.outer_wall_speed_mm_s, "wall-inner": settings.wall_speed_mm_s,
            "thin-wall": settings.wall_speed_mm_s, "skin": settings.print_speed_mm_s,
            "infill": settings.print_speed_mm_s, "skirt": settings.first_layer_speed_mm_s,
            "brim": settings.first_layer_speed_mm_s}


def _layer_islands(layer: _LayerGeometry, walls: list[_IslandWalls], solid_region: BaseGeometry | None,
                   settings: ToolpathSettings, bridges: tuple[Bridge, ...] = (),
                   plan: SupportPlan | None = None,
                   min_width_mm: float = 0.0) -> tuple[list[_Island], float]:
    """Each island's lines (skin, sparse infill, bridges, narrow strips) and the
    area too thin for walls. In floating precision; on a GEOS failure again with
    the insides and solid region on the layer's grid."""
    try:
        return _islands_of(layer, [dataclasses.replace(iw, inside=_floating(iw.inside))
                                   for iw in walls], _floating(solid_region), settings,
                           tuple(dataclasses.replace(b, region=_floating(b.region))
                                 for b in bridges), plan, min_width_mm)
    except GEOSException:
        grid = _grid_of(layer)
        if grid <= 0:
            raise
        return _islands_of(layer, [dataclasses.replace(iw, inside=_on_grid(iw.inside, grid))
                                   for iw in walls], _on_grid(solid_region, grid), settings,
                           tuple(dataclasses.replace(b, region=_on_grid(b.region, grid))
                                 for b in bridges), plan, min_width_mm)


def _islands_of(layer: _LayerGeometry, walls: list[_IslandWalls],
                solid_region: BaseGeometry | None, settings: ToolpathSettings,
                bridges: tuple[Bridge, ...], plan: SupportPlan | None,
                min_width_mm: float) -> tuple[list[_Island], float]:
    s, w = layer.spacing_mm, layer.width_mm
    angle = math.radians(settings.infill_angle_deg)
    solid_angle = angle if layer.index % 2 == 0 else -angle
    density = settings.infill_percent / 100.0
    solid_overlap = settings.skin_overlap_percent / 100.0 * w
    sparse_overlap = settings.infill_overlap_percent / 100.0 * w
    res = settings.resolution_mm
    islands, lost = [], 0.0
    speeds = _speeds(layer, settings)
    bridge_width = w if plan is None else flow_width_mm(w, layer.z_top_mm - layer.z_bottom_mm,
                                                        plan.bridge_flow)
    if plan is not None:
        speeds = dict(speeds, bridge=plan.bridge_speed_mm_s)
    for iw in walls:
        lost += iw.lost_mm2
        inside = iw.inside
        solid_lines: list[np.ndarray] = []
        sparse_lines: list[np.ndarray] = []
        bridge_lines: list[np.ndarray] = []
        lanes, join_mm, solid_lanes = None, 0.0, None
        strips: list[tuple[np.ndarray, float]] = []
        if inside is not None and not inside.is_empty:
            if solid_region is None or inside.area < settings.solid_infill_below_area_mm2:
                solid, sparse = inside, None
            else:
                solid = None
                if not solid_region.is_empty and shapely.intersects(solid_region, inside):
                    # the layer's solid region lies inside its islands' insides already
                    solid = solid_region if len(walls) == 1 else _polygonal(
                        inside.intersection(solid_region))
                    # slivers narrower than half a line go to the sparse side (an opening
                    # only shrinks, so the result stays inside, but for the simplification
                    # of its arcs to the resolution)
                    solid = _resolved(solid.buffer(-s / 4, quad_segs=_QUAD_SEGS).buffer(
                        s / 4, quad_segs=_QUAD_SEGS), res)
                    if solid.is_empty:
                        solid = None
                sparse = inside if solid is None else _polygonal(inside.difference(solid))
            if solid is not None and bridges:
                solid, sparse, bridge_lines = _bridge_lines(inside, solid, sparse, bridges, s, w,
                                                            res)
            if solid is not None:
                solid, strips = _narrow_strips(solid, s, layer.z_top_mm - layer.z_bottom_mm,
                                               min_width_mm)
            if solid is not None and not solid.is_empty:
                solid_lanes = lanes_of(solid, s / 2)
                solid_lines = zigzag(hatch(solid, s, solid_angle, s / 2, res), solid, s / 2,
                                     solid_overlap, _SOLID_MAX_GAP * s, res, route=True,
                                     lanes=solid_lanes)
            if sparse is not None and not sparse.is_empty and density > 0:
                if settings.infill_pattern == "grid":
                    spacing = 2 * s / density
                    directions = (angle, -angle)
                else:
                    spacing = s / density
                    directions = (angle if layer.index % 2 == 0 else -angle,)
                # each direction's lines among themselves
                max_gap = 2.0 * spacing if settings.connect_infill else 0.0
                lanes = lanes_of(sparse, s / 2) if max_gap > 0 else None
                join_mm = 6.0 * max_gap
                for direction in directions:
                    sparse_lines += zigzag(hatch(sparse, spacing, direction, s / 2, res), sparse,
                                           s / 2, sparse_overlap, max_gap, res, route=True,
                                           lanes=lanes)
        hint = np.asarray(iw.island.exterior.coords[0])[:2]
        islands.append(_Island(start_hint=hint, walls=iw.loops, thin=iw.thin,
                               solid_lines=solid_lines, sparse_lines=sparse_lines,
                               sparse_lanes=lanes, sparse_join_mm=join_mm,
                               solid_strips=strips,
                               width_mm=w, speeds=speeds, bridge_lines=bridge_lines,
                               bridge_width_mm=bridge_width, solid_lanes=solid_lanes,
                               spacing_mm=s, solid_overlap_mm=solid_overlap,
                               resolution_mm=res, height_mm=layer.z_top_mm - layer.z_bottom_mm,
                               min_width_mm=min_width_mm))
    return islands, lost


def _bridge_lines(inside: BaseGeometry, solid: BaseGeometry, sparse: BaseGeometry | None,
                  bridges: tuple[Bridge, ...], spacing_mm: float, width_mm: float,
                  resolution_mm: float):
    """Cut each bridge the solid skin meets, grown by two line widths onto its anchors
    (within the island's ``inside``), out of the solid and the sparse areas; returns
    (solid or None, sparse, bridge lines across each bridge's span)."""
    lines: list[np.ndarray] = []
    for bridge in bridges:
        if not shapely.intersects(solid, bridge.region):
            continue
        piece = inside.intersection(bridge.region.buffer(2.0 * width_mm, quad_segs=_QUAD_SEGS))
        if piece.is_empty or piece.area < _AREA_EPS_MM2:
            continue
        lines.extend(zigzag(hatch(piece, spacing_mm, bridge.angle_rad, spacing_mm / 2,
                                  resolution_mm), piece, spacing_mm / 2, 0.0,
                            _SOLID_MAX_GAP * spacing_mm, resolution_mm, route=True))
        solid = _polygonal(solid.difference(piece))
        if sparse is not None and not sparse.is_empty:
            sparse = _polygonal(sparse.difference(piece))
    if solid.is_empty or solid.area < _AREA_EPS_MM2:
        solid = None
    return solid, sparse, lines


def zigzag(segments: list[np.ndarray], region: BaseGeometry, lane_mm: float,
           overlap_mm: float, max_gap_mm: float, min_length_mm: float,
           route: bool = False, lanes: tuple | None = None) -> list[np.ndarray]:
    """Hatch segments joined into zigzag polylines whose connectors run inside ``region``.

    segments : (2, 2) float arrays in print order (as :func:`hatch` gives them),
    ending on ``region``'s boundary. Where the end P of one line and the start Q
    of the next are at most ``max_gap_mm`` apart, both lines are cut back along
    themselves to the lane ``lane_mm`` inside the boundary (by
    ``tau = lane * |PQ| / spacing`` for a straight boundary, ``spacing`` being
    the lines' distance) and joined by the connector P'Q', kept only where it
    lies in the lane (``region`` shrunk by ``lane_mm``, so never on a wall) and
    both lines keep ``min_length_mm``. With ``lane_mm = spacing / 2`` the cuts
    (2 tau) equal the connector's length: a solid zigzag extrudes exactly the
    area the lines did. With ``route``, where the chord leaves the lane (a
    concave stretch) the lines are cut where they cross the lane's ring and the
    connector follows the ring (at most 1.5 ``max_gap_mm``). Ends left free are
    lengthened by ``overlap_mm``. ``lanes``: :func:`lanes_of` ``(region, lane_mm)``
    when the caller has it. Returns (n_i, 2) polylines in print order.
    """
    if not segments:
        return []
    seg = np.array(segments, dtype=np.float64)
    n = len(seg)
    vec = seg[:, 1] - seg[:, 0]
    length = np.hypot(vec[:, 0], vec[:, 1])
    u = vec / np.maximum(length, 1e-12)[:, None]
    joins = max(n - 1, 0)
    join = np.zeros(joins, dtype=bool)
    cut_end = np.zeros(joins)          # join j: seg j's end is cut back by this
    cut_next = np.zeros(joins)         # ... and seg j+1's start by this
    via: dict[int, np.ndarray] = {}    # join j: connector points between the cuts
    if n > 1 and max_gap_mm > 0:
        p, q = seg[:-1, 1], seg[1:, 0]
        pq = q - p
        gap = np.hypot(pq[:, 0], pq[:, 1])
        perp = np.abs(u[:-1, 0] * pq[:, 1] - u[:-1, 1] * pq[:, 0])
        antiparallel = (u[:-1] * u[1:]).sum(axis=1) < -0.999
        cand = antiparallel & (gap <= max_gap_mm) & (perp > 1e-6)
        tau = np.where(cand, lane_mm * gap / np.maximum(perp, 1e-12), 0.0)
        cut_end[:], cut_next[:] = tau, tau
        idx = np.flatnonzero(cand)
        if len(idx):
            lane, rings = lanes if lanes is not None else lanes_of(region, lane_mm)
            a = p[idx] - u[idx] * tau[idx, None]
            b = q[idx] + u[idx + 1] * tau[idx, None]
            ok = shapely.covers(lane, shapely.linestrings(np.stack([a, b], axis=1)))
            if route and not ok.all():
                bad = idx[~ok]
                found = _lane_arcs(rings, seg[bad], seg[bad + 1], 1.5 * max_gap_mm)
                for j, hit in zip(bad.tolist(), found):
                    if hit is not None:
                        cut_end[j], cut_next[j], via[j] = hit
                ok[~ok] = [hit is not None for hit in found]
            cand[idx[~ok]] = False
        # every line keeps min_length_mm between its cuts
        for j in np.flatnonzero(cand).tolist():
            before = cut_next[j - 1] if j > 0 and join[j - 1] else 0.0
            if length[j] - before - cut_end[j] >= min_length_mm and \
                    length[j + 1] - cut_next[j] >= min_length_mm:
                join[j] = True
    out: list[np.ndarray] = []
    run: list[np.ndarray] = []
    for j in range(n):
        if j > 0 and join[j - 1]:
            start = seg[j, 0] + u[j] * cut_next[j - 1]
        else:
            start = seg[j, 0] - u[j] * overlap_mm
        if j < n - 1 and join[j]:
            run.extend([start, seg[j, 1] - u[j] * cut_end[j]])
            if j in via:
                run.extend(via[j])
        else:
            run.extend([start, seg[j, 1] + u[j] * overlap_mm])
            out.append(_without_repeats(np.array(run)))
            run = []
    return out


def _without_repeats(points: np.ndarray, eps_mm: float = 1e-3) -> np.ndarray:
    """A polyline (n, 2) without vertices closer than ``eps_mm`` to the one before
    (their filament would round to nothing in the G-code); the last point stays."""
    if len(points) < 3:
        return points
    step = np.hypot(*np.diff(points, axis=0).T)
    keep = np.r_[True, step > eps_mm]
    if not keep[-1]:               # the end stays; the kept vertex just before it goes
        before = int(np.flatnonzero(keep)[-1])
        keep[-1] = True
        if before > 0:
            keep[before] = False
    return points[keep]


class _Rings(list):
    """A lane's rings (see :func:`lanes_of`) and a tree of them, made when first needed."""
    tree = None


def lanes_of(region: BaseGeometry, lane_mm: float) -> tuple[BaseGeometry, list]:
    """``region`` shrunk by ``lane_mm`` less a small tolerance (prepared: where a
    connector may run) and its rings, simplified to half that tolerance, as [xy
    (n, 2), running length (n,), edge boxes (made when first needed), running
    length as a list] (the ways a routed connector follows)."""
    lane = region.buffer(-(lane_mm - _LANE_TOL_MM), quad_segs=_QUAD_SEGS)
    shapely.prepare(lane)
    rings = _Rings()
    # the ways are simplified to half the tolerance (an offset has a vertex or more
    # per arc: they were 40 % of the bunny's infill vertices), so a routed connector
    # may come 1.5 tolerances nearer the boundary than its lane
    for xy in _ring_paths(shapely.simplify(lane, _LANE_TOL_MM / 2, preserve_topology=False)):
        cum = np.r_[0.0, np.cumsum(np.hypot(*np.diff(xy, axis=0).T))]
        rings.append([xy, cum, None, cum.tolist()])
    return lane, rings


def _lane_arcs(rings: list, first: np.ndarray, second: np.ndarray,
               max_length_mm: float) -> list:
    """For each pair of hatch lines (first[i] ends where second[i] starts, both
    (m, 2, 2)): where each crosses the lane ring nearest that end (``rings`` from
    :func:`lanes_of`), and the way between the two crossings along that ring (the
    shorter way round; on the lane's own boundary, so inside it). Returns per
    pair (cut of the first line's end, cut of the second's start, the ring's
    points between) or None when the two are not on one ring or the way is
    longer than ``max_length_mm``."""
    out: list = [None] * len(first)
    if not rings or len(first) == 0:
        return out
    p, q = first[:, 1], second[:, 0]
    if len(rings) == 1:
        ip = iq = np.zeros(len(first), dtype=np.int64)
    else:
        tree = getattr(rings, "tree", None)
        if tree is None:
            tree = shapely.STRtree([shapely.LinearRing(ring[0]) for ring in rings])
            if isinstance(rings, _Rings):
                rings.tree = tree
        ip = tree.query_nearest(shapely.points(p), return_distance=False, all_matches=False)[1]
        iq = tree.query_nearest(shapely.points(q), return_distance=False, all_matches=False)[1]
    for r in np.unique(ip).tolist():
        group = np.flatnonzero((ip == r) & (iq == r))
        if len(group) == 0:
            continue
        xy, cum = rings[r][0], rings[r][1]
        total = float(cum[-1])
        a, s0, ok_a = _ring_crossings(rings[r], first[group], last=True)
        b, s1, ok_b = _ring_crossings(rings[r], second[group], last=False)
        forward = np.mod(s1 - s0, total)
        back = total - forward
        good = ok_a & ok_b & (np.minimum(forward, back) <= max_length_mm)
        cl = rings[r][3] if len(rings[r]) > 3 else cum.tolist()
        for k in np.flatnonzero(good).tolist():
            if forward[k] <= back[k]:
                way = _ring_walk(xy, cum, float(s0[k]), float(forward[k]), cl)
            else:
                way = _ring_walk(xy, cum, float(s1[k]), float(back[k]), cl)[::-1]
            i = int(group[k])
            out[i] = (float(np.hypot(*(p[i] - a[k]))), float(np.hypot(*(q[i] - b[k]))),
                      way[1:-1])
    return out


def _ring_crossings(ring: list, segments: np.ndarray,
                    last: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each (2, 2) segment crosses the ring ``[xy (n, 2), running length (n,),
    edge boxes or None]`` (the boxes are made here once): the crossing nearest the
    segment's end (``last``) or its start, its distance along the ring, and
    whether there is one."""
    xy, cum = ring[0], ring[1]
    k = len(segments)
    point = np.zeros((k, 2))
    along = np.zeros(k)
    found = np.zeros(k, dtype=bool)
    # candidate (segment, edge) pairs: those whose bounding boxes meet (the edges' boxes
    # made once per ring)
    if ring[2] is None:
        ring[2] = ((np.minimum(xy[:-1, 0], xy[1:, 0]), np.maximum(xy[:-1, 0], xy[1:, 0]),
                     np.minimum(xy[:-1, 1], xy[1:, 1]), np.maximum(xy[:-1, 1], xy[1:, 1])))
    x0, x1, y0, y1 = ring[2]
    lo, hi = segments.min(axis=1), segments.max(axis=1)
    si, ei = np.nonzero((x0 <= hi[:, :1]) & (x1 >= lo[:, :1]) & (y0 <= hi[:, 1:]) &
                        (y1 >= lo[:, 1:]))
    p0, d = segments[si, 0], segments[si, 1] - segments[si, 0]
    e0, f = xy[ei], xy[ei + 1] - xy[ei]
    w = e0 - p0
    den = d[:, 0] * f[:, 1] - d[:, 1] * f[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[:, 0] * f[:, 1] - w[:, 1] * f[:, 0]) / den
        u = (w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    si, ei, t, u = si[hit], ei[hit], t[hit], u[hit]
    if len(si) == 0:
        return point, along, found
    best = np.lexsort((-t if last else t, si))                        # per segment, best first
    first = best[np.r_[True, si[best][1:] != si[best][:-1]]]
    rows = si[first]
    found[rows] = True
    point[rows] = segments[rows, 0] + t[first, None] * (segments[rows, 1] - segments[rows, 0])
    along[rows] = cum[ei[first]] + u[first] * (cum[ei[first] + 1] - cum[ei[first]])
    return point, along, found


def _ring_walk(xy: np.ndarray, cum: np.ndarray, start_mm: float, length_mm: float,
               cum_list: list | None = None) -> np.ndarray:
    """Points along a closed ring (xy (n, 2), cum its running length, also as a
    list ``cum_list`` when the caller has it) from ``start_mm`` on for
    ``length_mm``: the two end points and every vertex between (but those within
    1 um of an end point)."""
    cl = cum_list if cum_list is not None else cum.tolist()
    total = cl[-1]
    end = start_mm + length_mm
    m = len(xy) - 1
    eps = 1e-3                     # vertices this near an end point are left out
    k0 = bisect.bisect_right(cl, start_mm + eps)
    if end <= total:
        mid = xy[k0:max(k0, bisect.bisect_left(cl, end - eps))]
    else:
        mid = np.concatenate([xy[k0:m], xy[:max(0, bisect.bisect_left(cl, end - total - eps))]])
    e = end - total if end > total else end

    def at(d: float) -> np.ndarray:
        i = min(max(bisect.bisect_right(cl, d) - 1, 0), m - 1)
        span = cl[i + 1] - cl[i]
        t = min(max((d - cl[i]) / span, 0.0), 1.0) if span > 0 else 1.0
        return xy[i] + t * (xy[i + 1] - xy[i])
    return np.concatenate([at(start_mm)[None], mid, at(e)[None]])


def join_ordered(lines: list[np.ndarray], lanes: tuple, max_mm: float,
                 min_length_mm: float) -> list[np.ndarray]:
    """Consecutive polylines (in print order, each ending with a hatch line
    across the lane's boundary) joined where the travel between them is at most
    ``max_mm``: both are cut where they cross the lane (``lanes`` from
    :func:`lanes_of`) and the connector follows its ring (at most ``max_mm``)."""
    if len(lines) < 2:
        return lines
    ends = np.array([line[-1] for line in lines[:-1]])
    starts = np.array([line[0] for line in lines[1:]])
    idx = np.flatnonzero(np.hypot(*(starts - ends).T) <= max_mm)
    if len(idx) == 0:
        return lines
    first = np.array([lines[i][-2:] for i in idx])
    second = np.array([lines[i + 1][:2] for i in idx])
    found = dict(zip(idx.tolist(), _lane_arcs(lanes[1], first, second, max_mm)))
    out: list[np.ndarray] = []
    run = [lines[0].copy()]
    for i in range(len(lines) - 1):
        nxt = lines[i + 1].copy()
        hit = found.get(i)
        if hit is not None:
            cut_a, cut_b, via = hit
            a = run[-1]
            la = float(np.hypot(*(a[-1] - a[-2])))
            lb = float(np.hypot(*(nxt[1] - nxt[0])))
            # the last line keeps min_length_mm (its start may have been cut already)
            if la - cut_a >= min_length_mm and lb - cut_b >= min_length_mm:
                a[-1] = a[-1] + (a[-2] - a[-1]) * (cut_a / la)
                nxt[0] = nxt[0] + (nxt[1] - nxt[0]) * (cut_b / lb)
                run.append(via.reshape(-1, 2))
                run.append(nxt)
                continue
        out.append(_without_repeats(np.concatenate(run)) if len(run) > 1 else run[0])
        run = [nxt]
    out.append(_without_repeats(np.concatenate(run)) if len(run) > 1 else run[0])
    return out


def join_adjacent(lines: list[np.ndarray], widths: list[float], width_mm: float, lanes: tuple,
                  lane_mm: float, spacing_mm: float, overlap_mm: float,
                  min_length_mm: float) -> tuple[list[np.ndarray], list[float]]:
    """Consecutive zigzags of a tour (in print order, each starting and ending with
    a hatch line that ends on the area's boundary, lengthened by ``overlap_mm``)
    joined where the tour put two neighbouring lines end to end: the last line of
    one and the first of the next run antiparallel one ``spacing_mm`` apart. The
    join is :func:`zigzag`'s: both are cut back by ``tau = lane |PQ| / spacing``
    from their boundary ends P and Q, and P'Q' joins them where it lies in the
    lane (``lanes`` from :func:`lanes_of`) and both keep ``min_length_mm``; so
    the cuts (2 tau) equal the connector and the volume stays what it was.
    Only lines of ``width_mm`` are joined (narrow strips keep their own width).
    Returns (lines, widths)."""
    n = len(lines)
    if n < 2:
        return lines, widths
    a0 = np.array([line[-2] for line in lines[:-1]])
    a1 = np.array([line[-1] for line in lines[:-1]])
    b0 = np.array([line[0] for line in lines[1:]])
    b1 = np.array([line[1] for line in lines[1:]])
    la = np.hypot(*(a1 - a0).T)
    lb = np.hypot(*(b1 - b0).T)
    u = (a1 - a0) / np.maximum(la, 1e-12)[:, None]
    v = (b1 - b0) / np.maximum(lb, 1e-12)[:, None]
    p = a1 - u * overlap_mm                  # the boundary ends
    q = b0 + v * overlap_mm
    pq = q - p
    gap = np.hypot(*pq.T)
    perp = np.abs(u[:, 0] * pq[:, 1] - u[:, 1] * pq[:, 0])
    same = np.array([abs(w - width_mm) < 1e-9 for w in widths])
    cand = (same[:-1] & same[1:] & ((u * v).sum(axis=1) < -0.999)
            & (np.abs(perp - spacing_mm) <= 0.02 * spacing_mm) & (gap <= _SOLID_MAX_GAP * spacing_mm))
    idx = np.flatnonzero(cand)
    if len(idx) == 0:
        return lines, widths
    tau = lane_mm * gap[idx] / np.maximum(perp[idx], 1e-12)
    pa = p[idx] - u[idx] * tau[:, None]
    qb = q[idx] + v[idx] * tau[:, None]
    ok = shapely.covers(lanes[0], shapely.linestrings(np.stack([pa, qb], axis=1)))
    joins = {int(i): (pa[k], qb[k], float(tau[k])) for k, i in enumerate(idx) if ok[k]}
    if not joins:
        return lines, widths
    out, out_w = [], []
    run = lines[0]
    for i in range(n - 1):
        nxt = lines[i + 1]
        hit = joins.get(i)
        if hit is not None:
            pa_i, qb_i, tau_i = hit
            # the run's last line may have lost its start to a join already
            last = float(np.hypot(*(run[-1] - run[-2])))
            if last - overlap_mm - tau_i >= min_length_mm and \
                    lb[i] - overlap_mm - tau_i >= min_length_mm:
                run = np.concatenate([run[:-1], pa_i[None], qb_i[None], nxt[1:]])
                continue
        out.append(run)
        out_w.append(widths[i])
        run = nxt
    out.append(run)
    out_w.append(widths[-1])
    return out, out_w


def merge_stubs(lines: list[np.ndarray], widths: list[float], width_mm: float,
                spacing_mm: float, height_mm: float,
                min_width_mm: float) -> tuple[list[np.ndarray], list[float]]:
    """Runs of stubs (single hatch lines of ``width_mm`` at most 1.5 spacings long)
    that a tour prints one after the other, each the next line over (parallel, one
    ``spacing_mm`` apart, midpoints at most 1.5 spacings apart: the lines across a
    narrow band, too short for zigzag connectors), printed as one line along the
    band instead: through their midpoints, half a spacing past the first and last,
    with the width that carries their volume (``sum(l_i) (w_s - c) = L (w - c)``,
    ``w_s`` the stubs' width, ``c = h (1 - pi/4)``),
    if that is at least ``min_width_mm`` and at most 1.5 spacings (+ the round ends).
    One path where there were k, the same volume. Returns (lines, widths)."""
    n = len(lines)
    if n < 2:
        return lines, widths
    round_ends = height_mm * (1.0 - math.pi / 4.0)
    stub = np.zeros(n, dtype=bool)
    a = np.zeros((n, 2))
    b = np.zeros((n, 2))
    for k, (line, w) in enumerate(zip(lines, widths)):
        if len(line) == 2 and abs(w - width_mm) < 1e-9:
            a[k], b[k] = line[0], line[1]
            stub[k] = True
    length = np.hypot(*(b - a).T)
    stub &= (length <= 1.5 * spacing_mm) & (length > 1e-9)
    if stub.sum() < 2:
        return lines, widths
    mid = (a + b) / 2
    u = (b - a) / np.maximum(length, 1e-12)[:, None]
    step = mid[1:] - mid[:-1]
    perp = np.abs(u[:-1, 0] * step[:, 1] - u[:-1, 1] * step[:, 0])
    nxt = (stub[:-1] & stub[1:] & (np.abs((u[:-1] * u[1:]).sum(axis=1)) > 0.999)
           & (np.abs(perp - spacing_mm) <= 0.02 * spacing_mm)
           & (np.hypot(*step.T) <= 1.5 * spacing_mm))
    if not nxt.any():
        return lines, widths
    out, out_w = [], []
    i = 0
    while i < n:
        j = i
        while j < n - 1 and nxt[j]:
            j += 1
        if j > i:
            pts = mid[i:j + 1]
            d0 = (pts[0] - pts[1]) / np.hypot(*(pts[0] - pts[1]))
            d1 = (pts[-1] - pts[-2]) / np.hypot(*(pts[-1] - pts[-2]))
            line = np.concatenate([[pts[0] + d0 * spacing_mm / 2], pts,
                                   [pts[-1] + d1 * spacing_mm / 2]])
            along = float(np.hypot(*np.diff(line, axis=0).T).sum())
            width = float(length[i:j + 1].sum()) * (width_mm - round_ends) / along + round_ends
            if min_width_mm <= width <= 1.5 * spacing_mm + round_ends:
                out.append(line)
                out_w.append(width)
                i = j + 1
                continue
        out.extend(lines[i:j + 1])
        out_w.extend(widths[i:j + 1])
        i = j + 1
    return out, out_w


def _start_nearest(ring: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Rotate a closed ring so that it starts at the vertex nearest ``position``."""
    body = ring[:-1]
    k = int(np.argmin(((body - position) ** 2).sum(axis=1)))
    if k == 0:
        return ring
    body = np.concatenate([body[k:], body[:k]])
    return np.concatenate([body, body[:1]])


def _order_lines(lines: list[np.ndarray], position: np.ndarray) -> list[np.ndarray]:
    """Hatch order kept (already zigzag); run it forwards or backwards, whichever starts nearer."""
    if len(lines) < 2:
        return lines
    d_first = ((lines[0][0] - position) ** 2).sum()
    d_last = ((lines[-1][-1] - position) ** 2).sum()
    if d_last < d_first:
        return [seg[::-1] for seg in reversed(lines)]
    return lines


def order_polylines(lines: list[np.ndarray], position, max_passes: int = 8,
                    return_order: bool = False):
    """Print order and direction for open polylines ((n_i, 2) arrays), starting at ``position``.

    A nearest-neighbour tour (either end of any line next), improved by 2-opt:
    reversing a run of the tour (its order and every line's direction) where
    that shortens the two travels at its ends, until no reversal helps or
    ``max_passes`` passes are done. Returns the lines, some reversed (with
    ``return_order``: the order, and per place whether that line runs reversed).
    """
    n = len(lines)
    if n == 0:
        return ([], []) if return_order else []
    pos = np.asarray(position, dtype=np.float64)
    heads = np.array([line[0] for line in lines], dtype=np.float64)
    tails = np.array([line[-1] for line in lines], dtype=np.float64)
    # nearest neighbour
    left = np.ones(n, dtype=bool)
    order = np.empty(n, dtype=np.int64)
    flip = np.empty(n, dtype=bool)
    here = pos
    for k in range(n):
        dh = ((heads - here) ** 2).sum(axis=1)
        dt = ((tails - here) ** 2).sum(axis=1)
        d = np.minimum(dh, dt)
        d[~left] = np.inf
        j = int(np.argmin(d))
        left[j] = False
        order[k], flip[k] = j, dt[j] < dh[j]
        here = heads[j] if flip[k] else tails[j]
    if n > 2:
        order, flip = _two_opt(heads, tails, order, flip, pos, max_passes)
    if return_order:
        return order.tolist(), flip.tolist()
    return [lines[j][::-1] if f else lines[j] for j, f in zip(order.tolist(), flip.tolist())]


def _two_opt(heads: np.ndarray, tails: np.ndarray, order: np.ndarray, flip: np.ndarray,
             pos: np.ndarray, max_passes: int) -> tuple[np.ndarray, np.ndarray]:
    """2-opt on an open tour of oriented lines that starts at ``pos`` (see order_polylines)."""
    n = len(order)

    def ends_of(order, flip):
        start = np.where(flip[:, None], tails[order], heads[order])   # where each line begins
        end = np.where(flip[:, None], heads[order], tails[order])     # ... and ends
        before = np.concatenate([pos[None, :], end[:-1]])             # where it is entered from
        return start, end, before

    start, end, before = ends_of(order, flip)
    for _ in range(max_passes):
        improved = False
        for i in range(n - 1):
            # reversing tour[i..j] turns the travels before[i] -> start[i] and
            # end[j] -> start[j+1] into before[i] -> end[j] and start[i] -> start[j+1]
            e = end[i + 1:]
            nxt = start[i + 2:]
            old = np.empty(n - i - 1)
            new = np.empty(n - i - 1)
            old[:-1] = np.hypot(nxt[:, 0] - e[:-1, 0], nxt[:, 1] - e[:-1, 1])
            new[:-1] = np.hypot(nxt[:, 0] - start[i, 0], nxt[:, 1] - start[i, 1])
            old[-1] = new[-1] = 0.0
            old += math.hypot(start[i, 0] - before[i, 0], start[i, 1] - before[i, 1])
            new += np.hypot(e[:, 0] - before[i, 0], e[:, 1] - before[i, 1])
            gain = old - new
            k = int(np.argmax(gain))
            if gain[k] > 1e-9:
                j = i + 1 + k
                order[i:j + 1] = order[i:j + 1][::-1].copy()
                flip[i:j + 1] = ~flip[i:j + 1][::-1]
                start, end, before = ends_of(order, flip)
                improved = True
        if not improved:
            break
    return order, flip


def _order_islands(islands: list[_Island], position, wall_order: str) -> list[ExtrusionPath]:
    """Islands nearest-first; in each: walls, thin walls, solid then sparse infill."""
    pos = np.asarray(position, dtype=np.float64)
    remaining = list(islands)
    paths: list[ExtrusionPath] = []
    while remaining:
        k = int(np.argmin([((isl.start_hint - pos) ** 2).sum() for isl in remaining]))
        isl = remaining.pop(k)
        depths = list(range(len(isl.walls)))
        order = reversed(depths) if wall_order == "inner_first" else depths
        for depth in order:
            rings = list(isl.walls[depth])
            kind = "wall-outer" if depth == 0 else "wall-inner"
            while rings:
                j = int(np.argmin([((r[:-1] - pos) ** 2).sum(axis=1).min() for r in rings]))
                ring = _start_nearest(rings.pop(j), pos)
                paths.append(ExtrusionPath(kind, ring, isl.width_mm, isl.speeds[kind]))
                pos = ring[-1]
        order, flip = order_polylines([line for line, _ in isl.thin], pos, return_order=True)
        for j, f in zip(order, flip):
            line, width = isl.thin[j]
            line = line[::-1] if f else line
            paths.append(ExtrusionPath("thin-wall", line, width, isl.speeds["thin-wall"]))
            pos = line[-1]
        bridge = order_polylines(isl.bridge_lines, pos)
        bridge, bridge_widths = merge_stubs(bridge, [isl.bridge_width_mm] * len(bridge),
                                            isl.bridge_width_mm, isl.spacing_mm, isl.height_mm,
                                            isl.min_width_mm)
        for seg, width in zip(bridge, bridge_widths):
            paths.append(ExtrusionPath("bridge", seg, width, isl.speeds["bridge"]))
            pos = seg[-1]
        # skin: zigzags and narrow strips (each its own width) in one tour
        lines = isl.solid_lines + [line for line, _ in isl.solid_strips]
        widths = [isl.width_mm] * len(isl.solid_lines) + [w for _, w in isl.solid_strips]
        order, flip = order_polylines(lines, pos, return_order=True)
        ordered = [lines[j][::-1] if f else lines[j] for j, f in zip(order, flip)]
        widths = [widths[j] for j in order]
        if isl.solid_lanes is not None:
            ordered, widths = join_adjacent(ordered, widths, isl.width_mm, isl.solid_lanes,
                                            isl.spacing_mm / 2, isl.spacing_mm,
                                            isl.solid_overlap_mm, isl.resolution_mm)
        ordered, widths = merge_stubs(ordered, widths, isl.width_mm, isl.spacing_mm,
                                      isl.height_mm, isl.min_width_mm)
        for seg, width in zip(ordered, widths):
            paths.append(ExtrusionPath("skin", seg, width, isl.speeds["skin"]))
            pos = seg[-1]
        lines = order_polylines(isl.sparse_lines, pos)
        if isl.sparse_lanes is not None:
            lines = join_ordered(lines, isl.sparse_lanes, isl.sparse_join_mm, _MIN_LINE_MM)
        for seg in lines:
            paths.append(ExtrusionPath("infill", seg, isl.width_mm, isl.speeds["infill"]))
            pos = seg[-1]
    return paths


def _adhesion(layer: _LayerGeometry, region: BaseGeometry, kind: str, settings: ToolpathSettings,
              printer: PrinterSettings, warnings: list[str]) -> list[ExtrusionPath]:
    """Skirt or brim loops on the first layer around ``region`` (the first
    layer's, or the lowest non-empty one's when the first is empty)."""
    s, w = layer.spacing_mm, layer.width_mm
    speed = min(settings.first_layer_speed_mm_s, settings.print_speed_mm_s)
    if region.is_empty:
        return []
    bed = box(0.0, 0.0, printer.bed_x_mm, printer.bed_y_mm)
    rings: list[np.ndarray] = []
    if kind == "skirt":
        hull = region.convex_hull
        for k in reversed(range(settings.skirt_loops)):
            loop = hull.buffer(settings.skirt_distance_mm + s / 2 + k * s, quad_segs=_QUAD_SEGS)
            rings.append(np.asarray(loop.exterior.coords)[:, :2])
    else:
        outline = shapely.union_all([Polygon(p.exterior) for p in polygons_of(region)])
        if settings.resolution_mm > 0:     # loops simplified to the resolution anyway
            outline = shapely.simplify(outline, settings.resolution_mm, preserve_topology=True)
        count = max(1, int(math.ceil(settings.brim_width_mm / s)))
        for k in reversed(range(count)):
            loop = outline.buffer(s / 2 + k * s, quad_segs=_QUAD_SEGS)
            for poly in polygons_of(loop):
                rings.append(np.asarray(poly.exterior.coords)[:, :2])
    out = []
    dropped = 0
    for ring in rings:
        if not bed.covers(shapely.linestrings(ring)):
            dropped += 1
            continue
        ring = drop_short_segments(ring, settings.resolution_mm, closed=True)
        out.append(ExtrusionPath(kind, ring, w, speed))
    if dropped:
        warnings.append(f"{dropped} {kind} loop(s) would leave the bed and were left out")
    return out


def _retract_flags(paths: list[ExtrusionPath], region: BaseGeometry, settings: ToolpathSettings,
                   previous: LayerToolpaths | None) -> list[bool]:
    """Retract before the travel to each path when it leaves the part (``region``) or, without
    ``combing``, when it is longer than ``retract_min_travel_mm``."""
    if not paths:
        return []
    starts = np.array([p.points[0] for p in paths])
    ends = np.empty_like(starts)
    if len(paths) > 1:
        ends[1:] = [p.points[-1] for p in paths[:-1]]
    if previous is not None and previous.paths:
        ends[0] = previous.paths[-1].points[-1]
    else:
        ends[0] = starts[0]  # the first travel of the print: nothing to retract yet
    length = np.hypot(*(starts - ends).T)
    flags = (length > settings.retract_min_travel_mm) & (not settings.combing)
    short = np.flatnonzero(~flags & (length > 1e-9))
    if len(short) and not region.is_empty:
        shapely.prepare(region)
        travel = shapely.linestrings(np.stack([ends[short], starts[short]], axis=1))
        leaves = ~shapely.covers(region, travel)
        flags[short[leaves]] = True
    return [bool(f) for f in flags]


def _check_bed(layers: list[LayerToolpaths], printer: PrinterSettings, name: str) -> None:
    tol = 1e-6
    for layer in layers:
        if layer.z_mm > printer.max_z_mm + tol:
            raise InputError(f"{name}: layer {layer.index} at z = {layer.z_mm:.3f} mm is above "
                             f"the printer's {printer.max_z_mm:g} mm")
    pts = [p.points for layer in layers for p in layer.paths]
    if not pts:
        return
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    if lo[0] < -tol or lo[1] < -tol or hi[0] > printer.bed_x_mm + tol or hi[1] > printer.bed_y_mm + tol:
        raise InputError(f"{name}: paths span x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f} "
                         f"mm and leave the {printer.bed_x_mm:g} x {printer.bed_y_mm:g} mm bed")
