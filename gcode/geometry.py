"""Geometry the stages share: the polygons in any geometry, validity repair, simplification.

The slicer, the supports and the toolpaths work on shapely (GEOS) regions in bed XY (mm);
what each needs of such a region beyond shapely's own operations is written once here:

* **polygon extraction**: :func:`polygon_parts` (the non-empty polygons in any geometry or
  array of geometries, collections unpacked to any depth, in order), :func:`polygons_of`,
  :func:`as_multipolygon`, :func:`polygonal`;
* **validity repair**: :func:`snap_regions` (the slicer's regions on its precision grid,
  vectorised: rounding where that stays valid, else snap-rounding), :func:`snapped` (one
  geometry made valid and snap-rounded, for the retry after a GEOS failure) and
  :func:`geos_reason` (a GEOS error as a repair's note says it);
* **simplification**: :func:`simplify_valid` (Douglas-Peucker where it keeps the geometry
  valid, else the topology-preserving simplifier), :func:`simplified` (the same after
  dropping specks), :func:`resolved` (an offset to the toolpaths' resolution),
  :func:`without_specks`.

Imports only shapely, numpy and :mod:`gcode.tolerances`: no stage, so every stage may use it.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from gcode.tolerances import NOISE_AREA_MM2

EMPTY = MultiPolygon()

_POLYGON = 3                       # shapely type ids
_MULTIPOLYGON = 6
_COLLECTION = 7


# --- polygon extraction -------------------------------------------------------------------

def polygon_parts(geoms) -> np.ndarray:
    """The non-empty polygons in ``geoms`` (a geometry or an array of them), at any depth,
    in order (depth first: a collection's polygons where the collection stood), as an
    object array.

    ``make_valid`` of a polygon with crossing rings can give a GeometryCollection holding
    a MultiPolygon (and the lines it collapsed to), so one ``get_parts`` is not enough --
    taking only its direct Polygon members lost a low-resolution bunny's whole 3,050 mm^2
    section on one layer."""
    parts = shapely.get_parts(geoms)
    if isinstance(geoms, BaseGeometry) and geoms.geom_type in ("Polygon", "MultiPolygon"):
        return parts[~shapely.is_empty(parts)]          # nothing nested (the usual case)
    while True:
        kind = shapely.get_type_id(parts)
        nested = (kind == _MULTIPOLYGON) | (kind == _COLLECTION)
        if not nested.any():
            break
        children, owner = shapely.get_parts(parts[nested], return_index=True)
        # each collection replaced, where it stood, by its members (a stable sort by the
        # position of the part each came from)
        where = np.concatenate([np.flatnonzero(~nested), np.flatnonzero(nested)[owner]])
        parts = np.concatenate([parts[~nested], children])[np.argsort(where, kind="stable")]
    return parts[(shapely.get_type_id(parts) == _POLYGON) & ~shapely.is_empty(parts)]


def polygons_of(geom: BaseGeometry | None, min_area_mm2: float = NOISE_AREA_MM2) -> list[Polygon]:
    """The polygons inside any shapely geometry with more area than ``min_area_mm2``
    (at least 0; default :data:`gcode.tolerances.NOISE_AREA_MM2`: what is smaller is
    noise). Called for every island and overlay of every layer: a Polygon or a
    MultiPolygon (nothing nested) is taken apart without :func:`polygon_parts`."""
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom] if geom.area > min_area_mm2 else []
    return polygon_array(geom, min_area_mm2).tolist()


def polygon_array(geoms, min_area_mm2: float = 0.0) -> np.ndarray:
    """:func:`polygons_of` as an object array, of one geometry or of each of an array of
    them in turn (default: every polygon with any area), for the vectorised operations."""
    if geoms is None:
        return np.empty(0, dtype=object)
    if isinstance(geoms, BaseGeometry):
        if geoms.geom_type == "Polygon":
            out = np.empty(1, dtype=object)
            out[0] = geoms
            return out if geoms.area > min_area_mm2 else out[:0]
        parts = (shapely.get_parts(geoms) if geoms.geom_type == "MultiPolygon"
                 else polygon_parts(geoms))
    else:
        parts = polygon_parts(np.asarray(geoms, dtype=object))
    return parts[shapely.area(parts) > min_area_mm2]


def multipolygon(polygons: np.ndarray) -> MultiPolygon:
    """The non-empty ``polygons`` (an object array) as one MultiPolygon, as
    ``MultiPolygon(list(polygons))`` makes it, without its per-polygon checks."""
    return shapely.multipolygons(polygons) if len(polygons) else EMPTY


def as_multipolygon(geom: BaseGeometry | None, min_area_mm2: float | None = 0.0) -> MultiPolygon:
    """The polygons of any geometry with area above ``min_area_mm2`` (``None``: every
    non-empty one, whatever its area), as one MultiPolygon."""
    if geom is None or geom.is_empty:
        return EMPTY
    parts = (polygon_parts(geom).tolist() if min_area_mm2 is None
             else polygons_of(geom, max(min_area_mm2, 0.0)))
    return MultiPolygon(parts) if parts else EMPTY


def polygonal(geom: BaseGeometry) -> BaseGeometry:
    """The polygonal part of an overlay's result (a Polygon or MultiPolygon): the
    lines and points a difference can leave make every later overlay on it GEOS's
    slow mixed-collection case."""
    if geom.geom_type in ("Polygon", "MultiPolygon"):
        return geom
    return MultiPolygon(polygons_of(geom))


# --- validity repair ----------------------------------------------------------------------

def geos_reason(exc: Exception) -> str:
    """A GEOS error's message for a note: its kind, without the coordinates where it
    happened, at most 120 characters."""
    return str(exc).split(" between ")[0].split(" at ")[0][:120]


def snap_regions(regions: np.ndarray, grid_mm: float) -> np.ndarray:
    """Valid regions ``(n,) object`` (MultiPolygons) snapped to a ``grid_mm``
    precision grid: vertices rounded to the grid, edges noded on it (GEOS
    snap-rounding, so the result is valid in fixed precision), shells CCW,
    holes CW, each a MultiPolygon again (an empty one where a sliver collapsed).

    The grid stays attached to the geometries, so later operations on them
    (the walls' offsets, the infill's differences) run in the same fixed
    precision, where GEOS overlays cannot fail with a non-noded intersection.
    """
    regions = np.asarray(regions, dtype=object)
    if len(regions) == 0:
        return regions
    invalid = ~shapely.is_valid(regions)
    if invalid.any():       # set_precision needs valid input
        regions = regions.copy()
        regions[invalid] = shapely.make_valid(regions[invalid], method="structure")
    # rounding each vertex is enough where the rounded region is still valid (almost
    # every layer: 10x cheaper than a snap-rounding overlay); the rest are snap-rounded
    rounded = shapely.set_precision(regions, grid_mm, mode="pointwise")
    try:
        snapped = shapely.remove_repeated_points(rounded)
    except shapely.errors.GEOSException:
        # a sliver ring whose points round onto two grid points cannot lose its
        # repeats (a ring needs 3): such a region is snap-rounded below
        snapped = np.array([_repeats_removed_or_none(g) for g in rounded], dtype=object)
    broken = np.flatnonzero(shapely.is_missing(snapped) | ~shapely.is_valid(snapped))
    if len(broken):
        snapped[broken] = shapely.set_precision(regions[broken], grid_mm)
    snapped = shapely.orient_polygons(snapped)
    other = np.flatnonzero(shapely.get_type_id(snapped) != _MULTIPOLYGON)
    for i in other:
        snapped[i] = shapely.set_precision(as_multipolygon(snapped[i], None), grid_mm)
    return snapped


def _repeats_removed_or_none(geom):
    """``remove_repeated_points`` of one geometry, or None where a ring would be
    left with fewer than 3 points."""
    try:
        return shapely.remove_repeated_points(geom)
    except shapely.errors.GEOSException:
        return None


def snapped(geom: BaseGeometry | None, grid_mm: float) -> BaseGeometry | None:
    """``geom`` made valid and snapped to a ``grid_mm`` precision grid (polygonal
    parts only; ``None`` stays ``None``)."""
    if geom is None or geom.is_empty:
        return geom
    fixed = shapely.set_precision(shapely.make_valid(geom, method="structure"), grid_mm)
    return MultiPolygon(polygons_of(fixed)) if fixed.geom_type != "Polygon" else fixed


# --- simplification -----------------------------------------------------------------------

def simplify_valid(geoms, tolerance_mm: float):
    """Geometries (one, or an array of them) simplified to ``tolerance_mm``:
    Douglas-Peucker (several times faster than GEOS's topology-preserving
    simplifier) where its result is valid with as many polygons and holes, else
    the topology-preserving one, and where that is invalid too (a hole outside its
    shell) the geometry as it is."""
    arr = np.asarray(geoms, dtype=object)
    flat = arr.reshape(-1)
    quick = shapely.simplify(flat, tolerance_mm, preserve_topology=False)
    ok = shapely.is_valid(quick) & (shapely.get_num_geometries(quick)
                                    == shapely.get_num_geometries(flat))
    if ok.any():
        which = np.flatnonzero(ok)
        ok[which] = _holes(quick[which]) == _holes(flat[which])
    out = quick
    if not ok.all():
        slow = np.flatnonzero(~ok)
        kept = shapely.simplify(flat[slow], tolerance_mm, preserve_topology=True)
        out[slow] = np.where(shapely.is_valid(kept), kept, flat[slow])
    return out.reshape(arr.shape) if arr.ndim else out[0]


def _holes(geoms: np.ndarray) -> np.ndarray:
    """The interior rings of each geometry of ``geoms`` (those of its direct members for
    a collection); a Polygon's counted without taking it apart."""
    out = shapely.get_num_interior_rings(geoms)      # 0 where not a Polygon
    other = np.flatnonzero(shapely.get_type_id(geoms) != _POLYGON)
    if len(other):
        parts, index = shapely.get_parts(geoms[other], return_index=True)
        out[other] = np.bincount(index, shapely.get_num_interior_rings(parts),
                                 minlength=len(other))
    return out


def simplified(region: BaseGeometry, tolerance_mm: float,
               min_area_mm2: float = 0.0) -> BaseGeometry:
    """``region`` simplified to ``tolerance_mm`` (:func:`simplify_valid`). With
    ``min_area_mm2`` its polygons and holes smaller than that are dropped first
    (Douglas-Peucker collapses them, which sent nearly every support sheath to
    the topology-preserving simplifier, 8x slower)."""
    if min_area_mm2 > 0:
        region = without_specks(region, min_area_mm2)
    return simplify_valid(region, tolerance_mm)


def resolved(geom: BaseGeometry, resolution_mm: float) -> BaseGeometry:
    """An offset simplified to ``resolution_mm``: Douglas-Peucker where that is
    valid and moves no more area than ``resolution_mm`` times the outline's
    length (Douglas-Peucker moves no point farther, so what it dropped beyond that
    was a polygon or hole narrower than twice the resolution, which no line
    prints), else :func:`simplified` with specks under ``resolution_mm`` squared
    dropped; ``resolution_mm <= 0`` leaves it as it is."""
    if resolution_mm <= 0 or geom.is_empty:
        return geom
    quick = shapely.simplify(geom, resolution_mm, preserve_topology=False)
    if shapely.is_valid(quick) and (abs(shapely.area(quick) - shapely.area(geom)) <=
                                    resolution_mm * shapely.length(geom)):
        return quick
    return simplified(geom, resolution_mm, resolution_mm ** 2)


def without_specks(region: BaseGeometry, min_area_mm2: float) -> BaseGeometry:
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
