"""Geofence: point-in-polygon (convex and not), circles, exclusions, altitude, .plan sections."""

import numpy as np
import pytest

from flight.frames import GeodeticHome
from flight.geofence import Circle, Geofence, Polygon

HOME = GeodeticHome(47.397742, 8.545594, 488.0)
SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
# An L shape: the square minus its upper-right quadrant (non-convex).
ELL = np.array([[0, 0], [10, 0], [10, 5], [5, 5], [5, 10], [0, 10]], dtype=float)


def test_point_in_convex_polygon_and_boundary():
    poly = Polygon(SQUARE)
    pts = np.array([[5, 5], [-0.1, 5], [10.1, 5], [5, 10.0], [0, 0], [10, 10], [11, 11]])
    np.testing.assert_array_equal(poly.contains(pts), [1, 0, 0, 1, 1, 1, 0])


def test_point_in_non_convex_polygon_matches_area_fraction():
    # Monte Carlo: the L covers 3/4 of the square; the crossing test must agree.
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 10, size=(20000, 2))
    inside = Polygon(ELL).contains(pts)
    expected = ~((pts[:, 0] > 5) & (pts[:, 1] > 5))
    np.testing.assert_array_equal(inside, expected)


def test_orientation_and_closed_ring_do_not_matter():
    pts = np.random.default_rng(1).uniform(-2, 12, size=(500, 2))
    a = Polygon(ELL).contains(pts)
    b = Polygon(ELL[::-1]).contains(pts)
    c = Polygon(np.vstack([ELL, ELL[:1]])).contains(pts)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)


def test_inclusion_union_exclusion_and_altitude():
    fence = Geofence(polygons=(Polygon(SQUARE), Polygon(SQUARE + [20, 0]),
                               Polygon(SQUARE / 5 + [4, 4], inclusion=False)),
                     circles=(Circle(np.array([40.0, 5.0]), 3.0),), max_altitude_m=3.0)
    pts = np.array([[1, 1, 1], [25, 5, 1], [15, 5, 1], [5, 5, 1], [40, 7, 1], [1, 1, 3.5],
                    [1, 1, 3.0]])
    np.testing.assert_array_equal(fence.contains(pts), [1, 1, 0, 0, 1, 0, 1])
    assert "above the geofence maximum 3 m" in fence.violation([1, 1, 3.5])
    assert "outside every inclusion area" in fence.violation([15, 5, 1])
    assert "inside exclusion area 2" in fence.violation([5, 5, 1])
    assert fence.violation([1, 1, 1]) is None
    assert "not finite" in fence.violation([np.nan, 1, 1])


def test_no_inclusion_area_allows_everywhere_below_ceiling():
    fence = Geofence(max_altitude_m=2.0)
    assert fence.contains(np.array([1e4, -1e4, 1.9]))
    assert not fence.contains(np.array([0, 0, 2.1]))


def test_plan_section_round_trip_in_world_metres():
    fence = Geofence(polygons=(Polygon(ELL - 3),), circles=(Circle(np.array([1.0, 2.0]), 0.5,
                                                                    inclusion=False),),
                     max_altitude_m=3.2)
    section = fence.to_plan(HOME)
    assert section["version"] == 2 and section["polygons"][0]["inclusion"] is True
    back = Geofence.from_plan(section, HOME)
    np.testing.assert_allclose(back.polygons[0].vertices, ELL - 3, atol=1e-6)
    np.testing.assert_allclose(back.circles[0].center, [1.0, 2.0], atol=1e-6)
    assert back.circles[0].inclusion is False and back.max_altitude_m == 3.2


def test_rebased_fence_is_the_same_ground_area():
    other = GeodeticHome(*HOME.geodetic_from_world([3.0, -2.0, 0.0]))
    fence = Geofence(polygons=(Polygon(SQUARE),))
    moved = fence.rebased(HOME, other)
    # The projection is not exactly translation invariant: micrometres over metres.
    np.testing.assert_allclose(moved.polygons[0].vertices, SQUARE - [3.0, -2.0], atol=1e-4)


@pytest.mark.parametrize("section,needle", [
    ({"polygons": [{"inclusion": True}]}, "polygons[0].polygon: missing field"),
    ({"polygons": [{"polygon": [[47.39, 8.54], [47.391, 8.54]]}]}, "at least 3"),
    ({"polygons": [{"polygon": [[47.39, 8.54], [47.391, "x"], [47.39, 8.55]]}]},
     "polygons[0].polygon[1][1]: expected a number"),
    ({"circles": [{"circle": {"center": [47.39, 8.54]}}]}, "circles[0].circle.radius: missing"),
    ({"circles": [{"circle": {"center": [47.39, 8.54], "radius": -1}}]}, "positive radius"),
    ("none", "expected an object"),
    ({"polygons": {"a": 1}}, "polygons: expected a list"),
])
def test_plan_section_errors_name_the_entry(section, needle):
    with pytest.raises((KeyError, TypeError, ValueError)) as err:
        Geofence.from_plan(section, HOME)
    assert needle in str(err.value)
