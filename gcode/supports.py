"""Supports: layer regions in, support areas and bridges out.

The stage between the slicer and the toolpaths. From the layers of a
:class:`gcode.types.SlicedModel` (bed XY regions, mm) it makes a
:class:`gcode.types.SupportPlan`:

* **overhang** of layer i: what it has beyond the layer below grown by
  ``h_i * tan(angle_deg)`` (``support.angle_deg`` from vertical; a wall at that
  angle or steeper prints on its own);
* **bridges**: the overhang inside the layer below's morphological closing by
  ``max_bridge_mm / 2`` (mitred offsets: a hole or a gap narrower than
  ``max_bridge_mm``, anchored on both sides, filled to its open ends) is skin over air; it is printed as straight lines
  across the shortest span (the short side of its minimum rotated rectangle)
  and, with ``enabled: auto``, needs no support;
* **support**: the rest of the overhang, grown by ``expand_mm`` (the thin
  crescents of a gentle slope merge into one area), is projected down from the
  layer ``z_distance_mm`` below the part (rounded up to whole layers) to the
  bed; it stops on the part (or, ``buildplate_only``, is left out wherever the
  part lies below it) and keeps ``xy_distance_mm`` from the part on every
  layer. Areas within ``2 * closing_radius_mm`` of each other are merged by a
  round closing as the column is carried down (one island, one sheath); the
  body's lines go only over the column without that closing (``lines``: what
  needs them), and an island of nothing but closing is not printed. Islands
  smaller than ``min_area_mm2`` are dropped;
* **interface**: the support within ``interface_layers`` layers under the part
  is dense (``interface_spacing_mm``), the rest a sparse body of lines
  (``spacing_mm``) that the toolpaths stage lays out.

Geometry is shapely (GEOS) on whole layers; no G-code here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.errors import GEOSException
from shapely.geometry.base import BaseGeometry

from gcode.geometry import (EMPTY as _EMPTY, as_multipolygon, geos_reason, multipolygon,
                            polygon_array, simplified, simplify_valid, snap_regions)
from gcode.settings import SupportSettings
from gcode.tolerances import ON_BED_Z_MM, SLIVER_AREA_MM2, SUPPORT_GAP_MM
from gcode.types import Bridge, SlicedModel, SupportLayer, SupportPlan

_QUAD_SEGS = 2           # arc segments per quarter circle: support outlines need no finer
_SIMPLIFY_MM = 0.02      # layer regions are simplified to this for the overhangs
_HOLE_MM2 = 4.0          # holes smaller than this in a support column are filled: pockets
                         # between a gentle slope's crescents, not worth a sheath loop
_COARSE_MM = 0.05        # and to this where they only shape the support (its outline,
                         # its clearance): lines 2.5 mm apart need no finer
_MITRE_LIMIT = 1.5       # closings keep square corners (a slot's open end stays straight);
                         # sharper corners are bevelled, so no spike reaches out
_MIN_BRIDGE_MM2 = 0.5    # bridge pieces smaller than this print as ordinary skin


def _offset(region: BaseGeometry, distance_mm: float) -> BaseGeometry:
    return region.buffer(distance_mm, join_style="mitre", mitre_limit=_MITRE_LIMIT)


def closing(region: BaseGeometry, radius_mm: float, join: str = "mitre") -> BaseGeometry:
    """Morphological closing: ``region`` with its holes and gaps narrower than
    ``2 * radius_mm`` filled (grow, then shrink by the same offset).

    ``join="mitre"`` (the bridges'): a gap between two parallel walls is filled right to
    its open ends (a round closing would leave a bite there), and a square corner stays
    square. ``join="round"`` (the supports' merge): a closing by a disc, which fills only
    what a disc of ``radius_mm`` cannot reach from outside, never beyond the region's
    convex hull: the open end of a gap keeps its bite, a comb of spikes is filled only
    between them (a mitred closing straightens it out to a bevel beyond their tips), and
    the outline it leaves is smooth. The region is kept whole (the buffers' polygonal
    discs would round a spike's tip off)."""
    if radius_mm <= 0 or region.is_empty:
        return region
    if join == "round":
        grown = region.buffer(radius_mm, quad_segs=_QUAD_SEGS)
        return shapely.union(grown.buffer(-radius_mm, quad_segs=_QUAD_SEGS), region)
    return _offset(_offset(region, radius_mm), -radius_mm)


def bridge_direction(region: BaseGeometry) -> tuple[float, float]:
    """Line angle (radians from +X) across the shortest span of ``region``, and that span (mm).

    The span is the short side of the minimum rotated rectangle; bridge lines
    run parallel to it, from one anchor to the other.
    """
    rect = shapely.minimum_rotated_rectangle(region)
    xy = np.asarray(rect.exterior.coords)[:4] if isinstance(rect, Polygon) else None
    if xy is None or len(xy) < 4:
        return 0.0, 0.0
    a, b = xy[1] - xy[0], xy[2] - xy[1]
    la, lb = float(np.hypot(*a)), float(np.hypot(*b))
    short = a if la <= lb else b
    return math.atan2(short[1], short[0]) % math.pi, min(la, lb)


def layer_overhang(region: BaseGeometry, below: BaseGeometry, height_mm: float,
                   settings: SupportSettings) -> tuple[BaseGeometry, tuple[Bridge, ...]]:
    """What layer ``region`` needs supported above ``below``, and its bridges.

    Returns (area needing support, bridges). With ``enabled: on`` the bridges'
    area needs support too; with ``bridges: false`` no bridges are returned.
    """
    if region.is_empty:
        return _EMPTY, ()
    reach = height_mm * math.tan(math.radians(settings.angle_deg))
    if below.is_empty:
        return region, ()
    grown = below.buffer(reach, quad_segs=_QUAD_SEGS)
    shapely.prepare(grown)
    if shapely.contains(grown, region):
        return _EMPTY, ()
    over = as_multipolygon(region.difference(grown), SLIVER_AREA_MM2)
    if over.is_empty:
        return _EMPTY, ()
    r = settings.max_bridge_mm / 2.0
    if r <= 0:
        return over, ()
    dilated = _offset(below, r)
    closed = _offset(dilated, -r)
    bridges: tuple[Bridge, ...] = ()
    if settings.bridges:
        zone = as_multipolygon(over.intersection(closed), _MIN_BRIDGE_MM2)
        found = []
        for piece in zone.geoms:
            angle, span = bridge_direction(piece)
            found.append(Bridge(region=piece, angle_rad=angle, span_mm=span))
        bridges = tuple(found)
    if settings.enabled != "auto":
        return over, bridges
    closed_grown = _offset(dilated, -(r - reach)) if r > reach else _offset(closed, reach)
    return as_multipolygon(over.difference(closed_grown), SLIVER_AREA_MM2), bridges


def support_top_layers(z_bottom_mm: np.ndarray, z_top_mm: np.ndarray,
                       z_distance_mm: float) -> np.ndarray:
    """For each layer k, the highest layer j whose top is at least ``z_distance_mm``
    below layer k's bottom, i.e. the top of the support under k; 0 (the first
    layer) when the gap does not fit above the bed, -1 for layers on the bed.

    z_bottom_mm, z_top_mm : (n,) float, contiguous layers.
    """
    z_bottom = np.asarray(z_bottom_mm, dtype=np.float64)
    limit = z_bottom - z_distance_mm + SUPPORT_GAP_MM
    top = np.searchsorted(np.asarray(z_top_mm, dtype=np.float64), limit, side="right") - 1
    # no room for the gap above the bed: the support is the first layer, right under it
    return np.where((top < 0) & (z_bottom > ON_BED_Z_MM), 0, top)


def _clip_near(region: BaseGeometry, around, margin_mm: float) -> BaseGeometry:
    """``region`` cut to the bounding box of ``around`` (a geometry or an array of them)
    grown by ``margin_mm`` (cheap offsets)."""
    x0, y0, x1, y1 = shapely.total_bounds(around)
    return shapely.clip_by_rect(region, x0 - margin_mm, y0 - margin_mm, x1 + margin_mm,
                                y1 + margin_mm)


# grids (mm) the layers are snapped to when GEOS fails on the support planning
_REPAIR_GRIDS_MM = (0.001, 0.01, 0.1)


def plan_supports(sliced: SlicedModel, settings: SupportSettings,
                  name: str | None = None, workers: int = 1) -> SupportPlan:
    """Support areas and bridges for every layer of ``sliced`` (see the module docstring).

    The per-layer part (each layer's overhang, bridges and grown need) runs on
    ``workers`` processes (:func:`gcode.parallel.layer_map`), the projection down
    the column in this one; the plan does not depend on the number of workers.

    A GEOS failure (a ``TopologyException`` on nearly degenerate regions) never
    fails the job: the plan is made again with every layer made valid and snapped
    to a 0.001 mm grid (then 0.01, 0.1 mm), with a warning; if no grid helps, the
    model gets neither support nor bridges, and a warning says so.
    """
    name = name or sliced.placed.mesh.name
    try:
        return _plan_supports(sliced, settings, name, workers, None)
    except GEOSException as exc:
        reason = geos_reason(exc)
    for grid_mm in _REPAIR_GRIDS_MM:
        try:
            plan = _plan_supports(sliced, settings, name, workers, grid_mm)
        except GEOSException:
            continue
        return dataclasses.replace(plan, warnings=(
            f"{name}: support planning: geometry error ({reason}); the layers were snapped "
            f"to a {grid_mm:g} mm grid and planned again", *plan.warnings))
    empty = tuple(SupportLayer(index=layer.index, body=_EMPTY, interface=_EMPTY, bridges=())
                  for layer in sliced.layers)
    return SupportPlan(
        layers=empty, enabled=settings.enabled, body_spacing_mm=settings.spacing_mm,
        interface_spacing_mm=settings.interface_spacing_mm, speed_mm_s=settings.speed_mm_s,
        interface_speed_mm_s=settings.interface_speed_mm_s, flow=settings.flow_percent / 100.0,
        bridge_speed_mm_s=settings.bridge_speed_mm_s,
        bridge_flow=settings.bridge_flow_percent / 100.0, overhang_mm2=0.0, unsupported_mm2=0.0,
        warnings=(f"{name}: support planning: geometry error ({reason}) that no repair grid up "
                  f"to {_REPAIR_GRIDS_MM[-1]:g} mm fixes; the part gets no support and no "
                  "bridges",))


def _plan_supports(sliced: SlicedModel, settings: SupportSettings, name: str, workers: int,
                   grid_mm: float | None) -> SupportPlan:
    """:func:`plan_supports` on the layers as sliced (``grid_mm`` None) or snapped."""
    from gcode.parallel import layer_map, thread_map

    layers = sliced.layers
    n = len(layers)
    regions = [layer.region for layer in layers]
    if grid_mm is not None:
        regions = list(snap_regions(np.array(regions, dtype=object), grid_mm))
    regions = thread_map(lambda region: (simplified(region, _SIMPLIFY_MM) if not region.is_empty
                                         else _EMPTY), regions, workers)
    z_bottom = np.array([layer.z_bottom_mm for layer in layers], dtype=np.float64)
    z_top = np.array([layer.z_top_mm for layer in layers], dtype=np.float64)
    top = support_top_layers(z_bottom, z_top, settings.z_distance_mm)

    def one_layer(i: int):
        """(need, bridges, grown need or None) of layer i."""
        if i == 0 or z_bottom[i] <= ON_BED_Z_MM:
            return _EMPTY, (), None
        need, found = layer_overhang(regions[i], regions[i - 1], z_top[i] - z_bottom[i],
                                     settings)
        grown = (_grow_need(need, regions[i], z_top[i] - z_bottom[i], settings)
                 if settings.enabled != "off" and not need.is_empty and top[i] >= 0 else None)
        return need, found, grown

    per_layer = list(layer_map(one_layer, n, workers))
    need = [r[0] for r in per_layer]
    bridges = [r[1] for r in per_layer]
    grown = {i: r[2] for i, r in enumerate(per_layer) if r[2] is not None}
    need_area = [float(g.area) for g in need]
    overhang_mm2 = float(sum(need_area))
    warnings: list[str] = []
    unsupported_mm2 = 0.0
    body = [_EMPTY] * n
    interface = [_EMPTY] * n
    lines = [None] * n
    if settings.enabled == "off":
        unsupported_mm2 = overhang_mm2
        if overhang_mm2 > 1.0:
            warnings.append(f"{name}: {overhang_mm2:.0f} mm^2 of overhang (summed over layers) "
                            "needs support and gets none (support.enabled: off)")
    else:
        body, interface, lines, unsupported_mm2 = _project(regions, need, z_bottom, z_top,
                                                           settings, grown, workers)
        if unsupported_mm2 > 1.0:
            why = "support.buildplate_only" if settings.buildplate_only else "support.min_area_mm2"
            warnings.append(f"{name}: {unsupported_mm2:.0f} mm^2 of overhang (summed over layers) "
                            f"is left unsupported ({why})")
    out = tuple(SupportLayer(index=layer.index, body=body[i], interface=interface[i],
                             bridges=bridges[i], lines=lines[i]) for i, layer in enumerate(layers))
    return SupportPlan(
        layers=out, enabled=settings.enabled, body_spacing_mm=settings.spacing_mm,
        interface_spacing_mm=settings.interface_spacing_mm, speed_mm_s=settings.speed_mm_s,
        interface_speed_mm_s=settings.interface_speed_mm_s, flow=settings.flow_percent / 100.0,
        bridge_speed_mm_s=settings.bridge_speed_mm_s,
        bridge_flow=settings.bridge_flow_percent / 100.0, overhang_mm2=overhang_mm2,
        unsupported_mm2=unsupported_mm2, warnings=tuple(warnings))


def _shadows(regions: list[BaseGeometry]) -> list[BaseGeometry]:
    """Per layer, the union of the part's regions at and below it (bottom-up)."""
    out, acc = [], _EMPTY
    for region in regions:
        if not region.is_empty:
            acc = region if acc.is_empty else shapely.union(acc, region)
        out.append(acc)
    return out


def fill_holes(geom: BaseGeometry, max_area_mm2: float) -> MultiPolygon:
    """``geom``'s polygons with their holes smaller than ``max_area_mm2`` filled."""
    polys = polygon_array(geom)
    for i in np.flatnonzero(shapely.get_num_interior_rings(polys)):
        poly = polys[i]
        keep = [ring for ring in poly.interiors if Polygon(ring).area >= max_area_mm2]
        if len(keep) < len(poly.interiors):
            polys[i] = Polygon(poly.exterior, keep)
    return multipolygon(polys)


def _merge(pieces: np.ndarray, new: BaseGeometry, radius_mm: float = 0.0) -> np.ndarray:
    """Disjoint polygons ``pieces`` united with ``new`` (its small holes filled, by
    :func:`fill_holes`): only the pieces it touches, or comes within ``2 * radius_mm``
    of, are merged, closed by ``radius_mm`` (a round :func:`closing`: the gaps between
    them filled, so they print as one island, and no more: what it fills is carried down
    the column to the bed) and their small holes filled."""
    if len(pieces) == 0:
        if radius_mm <= 0:
            return polygon_array(new)
        return polygon_array(simplify_valid(fill_holes(closing(new, radius_mm, "round"),
                                                   _HOLE_MM2), _COARSE_MM))
    shapely.prepare(new)
    hit = (shapely.dwithin(new, pieces, 2.0 * radius_mm) if radius_mm > 0
           else shapely.intersects(new, pieces))
    if not hit.any() and radius_mm <= 0:
        return np.concatenate([pieces, polygon_array(new)])
    merged = simplify_valid(fill_holes(closing(shapely.union_all([new, *pieces[hit]]),
                                               radius_mm, "round"), _HOLE_MM2), _COARSE_MM)
    return np.concatenate([pieces[~hit], polygon_array(merged)])


def _disjoint(pieces: np.ndarray) -> MultiPolygon:
    """The column's pieces as one MultiPolygon (no union: they are disjoint, but where
    simplified pieces overlap, on self-intersecting meshes, made valid)."""
    area = multipolygon(pieces)
    if not area.is_valid:
        area = as_multipolygon(shapely.make_valid(area, method="structure"))
    return area


def _subtract(pieces: np.ndarray, cut: BaseGeometry) -> np.ndarray:
    """Disjoint polygons ``pieces`` minus ``cut``: only the pieces it touches are cut."""
    if len(pieces) == 0 or cut.is_empty:
        return pieces
    shapely.prepare(cut)
    hit = shapely.intersects(cut, pieces)
    if not hit.any():
        return pieces
    rest = simplify_valid(shapely.difference(pieces[hit], cut), _COARSE_MM)
    return np.concatenate([pieces[~hit], polygon_array(rest)])


def _absorb(into: MultiPolygon, rest: MultiPolygon, small_mm2: float,
            narrow_mm: float = 0.0) -> tuple[MultiPolygon, MultiPolygon]:
    """(``into`` with the pieces of ``rest`` that touch it and are smaller than
    ``small_mm2`` or narrower than ``narrow_mm`` on average (twice the area over the
    perimeter), ``rest`` without them); the two are disjoint and stay so."""
    parts = polygon_array(rest)
    if len(parts) == 0 or into.is_empty:
        return into, rest
    shapely.prepare(into)
    area = shapely.area(parts)
    thin = 2.0 * area < narrow_mm * shapely.length(parts)
    moved = ((area < small_mm2) | thin) & shapely.intersects(into, parts)
    if not moved.any():
        return into, rest
    joined = as_multipolygon(shapely.union_all([into, *parts[moved]]), SLIVER_AREA_MM2)
    return joined, multipolygon(parts[~moved])


def _grow_need(need: BaseGeometry, region: BaseGeometry, height_mm: float,
               settings: SupportSettings) -> BaseGeometry:
    """A layer's need grown inwards only (within its own layer ``region``): the
    crescents of a gentle slope, h * tan(angle) apart, merge; the support never
    reaches beyond the part's outline."""
    reach = height_mm * math.tan(math.radians(settings.angle_deg))
    grow = max(settings.expand_mm, reach + 0.05) if settings.expand_mm > 0 else 0.0
    inward = need.buffer(grow, quad_segs=_QUAD_SEGS) if grow > 0 else need
    return simplify_valid(inward.intersection(_clip_near(region, need, grow + 0.1)),
                          _COARSE_MM)


def _project(regions: list[BaseGeometry], need: list[BaseGeometry], z_bottom: np.ndarray,
             z_top: np.ndarray, settings: SupportSettings,
             grown: dict[int, BaseGeometry] | None = None, workers: int = 1):
    """Columns under each layer's need, top-down; returns (body, interface, lines,
    unsupported mm^2), ``lines`` per layer as :attr:`gcode.types.SupportLayer.lines`.

    ``grown`` (layer -> :func:`_grow_need`, for every layer with a need and room for
    a support under it) when already computed; the per-layer part runs on ``workers``
    processes."""
    n = len(regions)
    top = support_top_layers(z_bottom, z_top, settings.z_distance_mm)
    unsupported = 0.0
    made = grown is None
    grown = {} if grown is None else grown
    for k in range(n):
        if need[k].is_empty:
            continue
        if top[k] < 0:
            unsupported += need[k].area
            continue
        if made:
            grown[k] = _grow_need(need[k], regions[k], z_top[k] - z_bottom[k], settings)
    starts: dict[int, list[int]] = {}
    for k in grown:
        starts.setdefault(int(top[k]), []).append(k)
    shadows = _shadows(regions) if settings.buildplate_only else None
    # the column is kept as an array of disjoint polygons, so each step touches only
    # the pieces it concerns (a new overhang, the part's neighbourhood). This pass, top
    # down, only carries the column; what each layer prints of it is made after, per layer
    column = np.empty(0, dtype=object)
    raw = np.empty(0, dtype=object)           # the same without the closing: what needs it
    closes = settings.closing_radius_mm > 0
    xy = settings.xy_distance_mm
    # j -> (column, near, the column without the closing or None when nothing is closed)
    at_layer: dict[int, tuple[np.ndarray, BaseGeometry | None, np.ndarray | None]] = {}
    for j in range(n - 1, -1, -1):
        added = [grown[k] for k in starts.get(j, ())]
        if added:
            new = fill_holes(shapely.union_all(added), _HOLE_MM2)
            column = _merge(column, new, settings.closing_radius_mm)
            if closes:
                raw = _merge(raw, new)
            if shadows is not None:
                unsupported += sum(need[k].intersection(shadows[j]).area for k in starts[j])
        if len(column) == 0:
            continue
        # buildplate_only: the part anywhere at or below this layer blocks the column
        blocker = shadows[j] if shadows is not None else regions[j]
        near = None
        if not blocker.is_empty:
            near = simplify_valid(_clip_near(blocker, column, xy + 1.0), _COARSE_MM)
        at_layer[j] = (column, near, raw if closes else None)
        if near is not None:
            column = _subtract(column, near)          # the column stops on the part
            if closes:
                raw = _subtract(raw, near)

    small_mm2 = max(settings.min_area_mm2, SLIVER_AREA_MM2)

    def printed(j: int) -> tuple[BaseGeometry, BaseGeometry, BaseGeometry | None]:
        """(body, interface, lines) of layer j: its column clear of the part by
        xy_distance_mm, dense within interface_layers under a need; where the closing
        merged islands, the body's lines only over what needs it (the column without the
        closing), and an island of nothing but closing (what it held is stopped on the
        part above) not printed."""
        if j not in at_layer:
            return _EMPTY, _EMPTY, None
        pieces, near, need_pieces = at_layer[j]
        if near is not None:
            keep_out = simplify_valid(near.buffer(xy, quad_segs=_QUAD_SEGS), _COARSE_MM) \
                if xy > 0 else near
            pieces = _subtract(pieces, keep_out)
        lines = None
        if need_pieces is not None:
            lines = _disjoint(need_pieces)
            shapely.prepare(lines)
            pieces = pieces[shapely.intersects(lines, pieces)]
        pieces = pieces[shapely.area(pieces) >= small_mm2]
        if len(pieces) == 0:
            return _EMPTY, _EMPTY, None
        area = _disjoint(pieces)
        # the needs whose support top is at most interface_layers - 1 above, the
        # highest first
        recent = [grown[k] for t in range(min(n - 1, j + settings.interface_layers - 1), j - 1, -1)
                  for k in starts.get(t, ())]
        if not recent:
            return area, _EMPTY, lines
        under = shapely.union_all(recent)
        face = as_multipolygon(area.intersection(under), SLIVER_AREA_MM2)
        if face.is_empty:
            return area, _EMPTY, lines
        body = as_multipolygon(area.difference(face), SLIVER_AREA_MM2)
        # the split leaves slivers along the needs' edges: a body piece smaller than
        # min_area_mm2 prints with the interface it borders, then an interface piece that
        # small, or narrower on average than one interface pitch, with the body (each
        # piece its own island: a travel, often a retraction; a sliver's interface lines
        # are stubs across it, each one more)
        face, body = _absorb(face, body, small_mm2)
        body, face = _absorb(body, face, small_mm2, settings.interface_spacing_mm)
        return body, face, lines

    from gcode.parallel import layer_map

    both = list(layer_map(printed, n, workers))
    body = [b for b, _, _ in both]
    interface = [f for _, f, _ in both]
    lines = [g for _, _, g in both]
    return body, interface, lines, unsupported
