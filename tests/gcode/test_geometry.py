"""gcode/geometry.py's shared helpers against what they stand for: the polygons of any
geometry, one MultiPolygon of an array of polygons, Douglas-Peucker only where it keeps
every polygon and hole."""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import GeometryCollection, LineString, MultiPolygon, Point, Polygon, box

from gcode.geometry import (EMPTY, multipolygon, polygon_array, polygon_parts, polygons_of,
                            simplify_valid)


def _wkb(geoms) -> list[bytes]:
    return [g.wkb for g in geoms]


def test_polygon_array_is_polygons_of_for_one_geometry_and_each_of_an_array():
    sliver = box(0, 0, 1e-9, 1e-9)
    nested = GeometryCollection([LineString([(0, 0), (1, 1)]),
                                 MultiPolygon([box(0, 0, 1, 1), box(2, 0, 3, 1)]),
                                 Point(5, 5), box(4, 0, 6, 2)])
    cases = [box(0, 0, 1, 1), Polygon(), MultiPolygon([box(0, 0, 1, 1), sliver]), nested,
             EMPTY, GeometryCollection()]
    for geom in cases:
        for min_area in (0.0, 0.5):
            assert _wkb(polygon_array(geom, min_area)) == _wkb(polygons_of(geom, min_area))
    assert len(polygon_array(None)) == 0
    # an array: each geometry's polygons in turn, in order (as concatenated one by one)
    one_by_one = [p for g in cases for p in polygons_of(g, 0.0)]
    assert _wkb(polygon_array(np.array(cases, dtype=object))) == _wkb(one_by_one)
    assert [p.area for p in polygon_array(nested)] == [1.0, 1.0, 4.0]


def test_multipolygon_of_an_array_is_the_multipolygon_of_its_list():
    polys = polygon_parts(MultiPolygon([box(0, 0, 1, 1), box(2, 0, 3, 1),
                                        Polygon(box(4, 0, 8, 4).exterior,
                                                [box(5, 1, 6, 2).exterior.coords[::-1]])]))
    assert multipolygon(polys).wkb == MultiPolygon(list(polys)).wkb
    assert multipolygon(polys[:0]).is_empty and multipolygon(polys[:0]).geom_type == \
        "MultiPolygon"


def test_simplify_valid_keeps_a_hole_douglas_peucker_would_drop():
    # a 0.02 mm hole in a square: Douglas-Peucker at 0.05 mm collapses the hole's ring,
    # so the topology-preserving simplifier is used, for a Polygon, a MultiPolygon and
    # each element of an array alike
    hole = [(5, 5), (5.02, 5), (5.02, 5.02), (5, 5.02)][::-1]
    holed = Polygon(box(0, 0, 10, 10).exterior, [hole])
    assert shapely.get_num_interior_rings(
        shapely.simplify(holed, 0.05, preserve_topology=False)) == 0
    for geom in (holed, MultiPolygon([holed, box(20, 0, 21, 1)])):
        out = simplify_valid(geom, 0.05)
        assert shapely.get_num_interior_rings(shapely.get_parts(out)).sum() == 1
    plain = box(0, 0, 3, 3)
    out = simplify_valid(np.array([plain, holed, MultiPolygon([holed])], dtype=object), 0.05)
    assert [int(shapely.get_num_interior_rings(shapely.get_parts(g)).sum()) for g in out] == \
        [0, 1, 1]
    assert out[0].equals(plain)
