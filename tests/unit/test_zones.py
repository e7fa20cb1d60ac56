"""Operator polygons (planner.zones): point in polygon, distance to edges, dilation, covered cells, checks; and
slow zones turned into speed-cap runs over a route's waypoints (speed_caps, cap_profile)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import schemas
from planner import Course, CourseError, GeoReference, PlannerError, Terrain
from planner.zones import (
    MAX_CAP_MPS,
    MAX_CAPS,
    MAX_CORNERS,
    MIN_CAP_MPS,
    _runs,
    cap_profile,
    check_polygon,
    covers,
    distance_to_edges,
    points_in_polygon,
    polygon_area,
    polygon_cells,
    speed_caps,
)

SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
# A U open to the north: the notch x 4..6, y 4..10 is outside.
U_SHAPE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [6.0, 10.0], [6.0, 4.0], [4.0, 4.0], [4.0, 10.0],
                    [0.0, 10.0]])


def small_course(rows=30, cols=50, res=2.0) -> Course:
    terrains = (Terrain(0, "rough", (100, 140, 40), 3.0), Terrain(1, "cart_path", (160, 160, 160), 1.0))
    g = np.zeros((rows, cols), dtype=np.uint8)
    g[rows // 2, :] = 1
    return Course(name="tiny", resolution_m=res, terrain=g, terrains=terrains, georef=GeoReference(46.5, 6.6, 0.0),
                  source="tests:tiny")


# --- primitives ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("poly", [SQUARE, SQUARE[::-1]], ids=["ccw", "cw"])
def test_a_square_has_its_area_and_its_inside_either_winding(poly):
    assert polygon_area(poly) == pytest.approx(100.0)
    pts = np.array([[5.0, 5.0], [0.5, 9.5], [-0.5, 5.0], [10.5, 5.0], [5.0, 11.0], [5.0, -0.1], [20.0, 20.0]])
    assert points_in_polygon(pts, poly).tolist() == [True, True, False, False, False, False, False]


def test_a_concave_polygon_leaves_its_notch_outside():
    assert polygon_area(U_SHAPE) == pytest.approx(100.0 - 2.0 * 6.0)
    pts = np.array([[5.0, 7.0], [5.0, 2.0], [2.0, 8.0], [8.0, 8.0], [5.0, 4.5], [5.0, 3.5]])
    assert points_in_polygon(pts, U_SHAPE).tolist() == [False, True, True, True, False, True]
    # The notch's centre is 1 m from its two walls: covered once dilated by 1 m, not by 0.9 m.
    assert not covers([[5.0, 7.0]], U_SHAPE, 0.9)[0]
    assert covers([[5.0, 7.0]], U_SHAPE, 1.0)[0]


def test_distance_to_edges_inside_outside_and_past_a_corner():
    pts = np.array([[5.0, 5.0], [15.0, 5.0], [13.0, 14.0], [10.0, 3.0], [-1.0, -1.0]])
    assert distance_to_edges(pts, SQUARE) == pytest.approx([5.0, 5.0, 5.0, 0.0, np.sqrt(2.0)])


def test_dilation_covers_points_near_the_edge_only():
    pts = np.array([[12.0, 5.0], [12.0, 12.0], [5.0, -2.9], [5.0, -3.1]])
    assert covers(pts, SQUARE).tolist() == [False, False, False, False]
    assert covers(pts, SQUARE, 3.0).tolist() == [True, True, True, False]  # (12, 12) is 2.83 m from the corner
    assert covers(pts, SQUARE, 2.5).tolist() == [True, False, False, False]


@pytest.mark.parametrize("res", [1.0, 2.0, 0.5])
@pytest.mark.parametrize(("poly", "dilate"), [
    (np.array([[11.0, 7.0], [63.0, 13.0], [40.0, 51.0]]), 0.0),  # a triangle inside
    (np.array([[11.0, 7.0], [63.0, 13.0], [40.0, 51.0]]), 3.5),
    (U_SHAPE * 4.0 + [20.0, 10.0], 1.5),  # a concave one
    (np.array([[-20.0, -20.0], [30.0, -15.0], [25.0, 25.0], [-15.0, 30.0]]), 2.0),  # over the south-west corner
    (np.array([[90.0, 50.0], [140.0, 50.0], [140.0, 90.0]]), 4.0),  # over the north-east corner
    (np.array([[500.0, 500.0], [600.0, 500.0], [600.0, 600.0]]), 0.0),  # off the course
])
def test_polygon_cells_equal_a_brute_force_scan_of_every_cell(poly, dilate, res):
    course = small_course(rows=int(60 / res), cols=int(100 / res), res=res)
    rr, cc = np.mgrid[0:course.rows, 0:course.cols]
    xs, ys = course.cell_to_xy(rr.ravel(), cc.ravel())
    brute = covers(np.column_stack([xs, ys]), poly, dilate).reshape(course.shape)
    got = polygon_cells(course, poly, dilate)
    assert got.shape == course.shape and got.dtype == bool
    assert np.array_equal(got, brute), f"{int((got != brute).sum())} cells differ"
    if poly[:, 0].min() < 200:
        assert got.any()


@pytest.mark.parametrize(("points", "message"), [
    ([[0, 0], [1, 1]], "at least 3 corners"),
    ([[float(i), float(i * i % 7)] for i in range(MAX_CORNERS + 1)], f"at most {MAX_CORNERS} corners"),
    ([[0, 0], [10, 0], [float("nan"), 10]], "finite"),
    ([[0, 0], [10, 0], [float("inf"), 10]], "finite"),
    ([[0, 0], [5, 5], [10, 10]], "less than 1 m²"),  # collinear: no area
    ([[0, 0], [0.5, 0], [0.5, 0.5]], "less than 1 m²"),
    ("abc", "list of \\[x, y\\] corners"),
    ([[0, 0], [10, 0], [10]], "list of \\[x, y\\] corners"),  # an odd number of values
])
def test_check_polygon_says_what_is_wrong(points, message):
    with pytest.raises(CourseError, match=message):
        check_polygon(points)


def test_check_polygon_with_a_course_refuses_a_polygon_off_it_and_returns_metres():
    course = small_course()
    with pytest.raises(CourseError, match=r"lies off course tiny.*x east, y north"):
        check_polygon([[-50, -50], [-10, -50], [-10, -10]], course)
    with pytest.raises(CourseError, match="off course"):
        check_polygon([[1000, 1000], [1100, 1000], [1100, 1100]], course)
    poly = check_polygon([[-5, -5], [10, 0], [0, 10]], course)  # one corner off, the rest on: fine
    assert poly.dtype == float and poly.shape == (3, 2)


# --- slow zones: speed_caps and cap_profile ---------------------------------------------------------------------
LINE = np.array([[float(x), 0.0] for x in range(0, 401, 2)])  # waypoints every 2 m along y = 0


def box(x0, x1, y0=-10.0, y1=10.0):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def index(x):
    return int(round(x / 2.0))


def test_a_zone_caps_the_waypoints_inside_it_and_within_the_margin():
    zone = [(box(79.0, 121.0), 2.0)]  # (edges between waypoints: a point on an edge may fall either way)
    assert speed_caps(LINE, zone) == ((index(76), index(124), 2.0),)  # 3 m margin: x 76..124
    assert speed_caps(LINE, zone, margin_m=0.0) == ((index(80), index(120), 2.0),)
    assert speed_caps(LINE, zone, margin_m=6.0) == ((index(74), index(126), 2.0),)
    # A zone beside the path (its edge 2.5 m off the line) caps it only with a margin of that much.
    beside = [(box(80.0, 120.0, 2.5, 20.0), 2.5)]
    assert speed_caps(LINE, beside, margin_m=2.0) == ()
    assert speed_caps(LINE, beside, margin_m=3.0) == ((index(80), index(120), 2.5),)  # x = 78: hypot(2, 2.5) > 3
    assert speed_caps(LINE, beside, margin_m=3.3) == ((index(78), index(122), 2.5),)
    assert speed_caps(LINE, []) == ()
    assert speed_caps(LINE, [(box(500.0, 600.0), 2.0)]) == ()


@pytest.mark.parametrize("reverse", [False, True])
def test_where_zones_overlap_the_lower_limit_wins(reverse):
    zones = [(box(60.0, 140.0), 3.0), (box(90.0, 110.0), 2.0)]
    caps = speed_caps(LINE, zones[::-1] if reverse else zones)
    assert caps == ((index(58), index(86), 3.0), (index(88), index(112), 2.0), (index(114), index(142), 3.0))
    # A higher limit inside a lower one changes nothing.
    assert speed_caps(LINE, [(box(60.0, 140.0), 2.0), (box(90.0, 110.0), 4.0)]) == ((index(58), index(142), 2.0),)


def test_neighbouring_zones_with_equal_limits_are_one_run_and_separate_ones_are_two():
    assert speed_caps(LINE, [(box(60.0, 100.0), 2.5), (box(100.0, 140.0), 2.5)]) == ((index(58), index(142), 2.5),)
    assert speed_caps(LINE, [(box(60.0, 100.0), 2.5), (box(100.0, 140.0), 3.5)]) == \
        ((index(58), index(102), 2.5), (index(104), index(142), 3.5))
    assert speed_caps(LINE, [(box(20.0, 40.0), 2.5), (box(200.0, 240.0), 2.5)]) == \
        ((index(18), index(42), 2.5), (index(198), index(242), 2.5))


def test_a_route_that_leaves_a_concave_zone_and_comes_back_has_two_runs():
    # A U over the line: its notch (x 40..60) is further than the margin from the walls only in its middle.
    u = U_SHAPE * 10.0 + [0.0, -5.0]  # walls x 0..40 and 60..100, notch x 40..60 above y = 35
    line = np.array([[float(x), 50.0] for x in range(0, 101, 2)])  # crosses the notch at y = 50
    assert speed_caps(line, [(u, 2.0)], margin_m=3.0) == ((0, index(42), 2.0), (index(58), 50, 2.0))


def zone_row(count, step=30.0, close=8):
    """``count`` zones 10 m long every ``step`` m along y = 0, alternately 3 and 2 m/s (odd ones 2); zone ``close``
    is moved 14 m back, to 6 m after the zone before it (so that, with the margin, their runs touch)."""
    zones = []
    for k in range(count):
        x0 = 10.0 + step * k - (14.0 if k == close else 0.0)
        zones.append((box(x0, x0 + 10.0), 2.0 if k % 2 else 3.0))
    return zones


LONG = np.array([[float(x), 0.0] for x in range(0, 4001, 2)])  # 2001 waypoints


def test_101_runs_merge_the_cheapest_pair_only():
    zones = zone_row(101)
    alone = _runs(cap_profile(len(LONG), _runs_without_limit(LONG, zones), np.inf))
    assert len(alone) == 101  # each zone a run of its own (7 and 8 touch, at different limits)
    # Slowing zone 8's 8 waypoints down to zone 7's 2 m/s is the cheapest merge: any other pair also costs the
    # 7 uncapped waypoints between them.
    assert alone[7][2] == 2.0 and alone[8][2] == 3.0 and alone[7][1] + 1 == alone[8][0]
    expected = (*alone[:7], (alone[7][0], alone[8][1], 2.0), *alone[9:])
    assert speed_caps(LONG, zones) == tuple(expected)


def test_more_than_100_runs_are_merged_to_100_never_raising_a_limit():
    zones = zone_row(130)
    unmerged = cap_profile(len(LONG), _runs_without_limit(LONG, zones), np.inf)
    assert len(_runs(unmerged)) == 130
    caps = speed_caps(LONG, zones)
    assert len(caps) == MAX_CAPS
    firsts = np.array([c[0] for c in caps])
    lasts = np.array([c[1] for c in caps])
    assert np.all(firsts <= lasts) and np.all(firsts[1:] > lasts[:-1])  # increasing, never overlapping
    merged = cap_profile(len(LONG), caps, np.inf)
    assert np.all(merged <= unmerged)  # never raised: every capped waypoint still capped, at most as fast
    assert all(v in (2.0, 3.0) for _a, _b, v in caps)
    touching = [(a, b) for (_a0, b, v0), (a, _b1, v1) in itertools.pairwise(caps) if a == b + 1 and v0 == v1]
    assert not touching  # runs that touch at equal limits would have been one


def _runs_without_limit(line, zones):
    """The runs speed_caps finds before merging (each zone on its own: the lowest per waypoint)."""
    ceiling = np.full(len(line), np.inf)
    for poly, mps in zones:
        hit = covers(line, poly, 3.0)
        ceiling[hit] = np.minimum(ceiling[hit], mps)
    return [(i, i, float(ceiling[i])) for i in np.flatnonzero(np.isfinite(ceiling))]


@pytest.mark.parametrize(("zones", "message"), [
    ([(box(80.0, 120.0), 0.0)], "outside 0.1..15.0"),
    ([(box(80.0, 120.0), 20.0)], "outside 0.1..15.0"),
    ([(box(80.0, 120.0), "fast")], "must be a number of m/s"),
    ([(box(80.0, 120.0), float("nan"))], "outside"),
    ([([[0, 0], [1, 1]], 2.0)], "at least 3 corners"),
    ([box(80.0, 120.0)], "must be \\(polygon, max_mps\\)"),
])
def test_speed_caps_refuses_a_bad_zone_clearly(zones, message):
    with pytest.raises(CourseError, match=message):
        speed_caps(LINE, zones)


def test_cap_profile_gives_each_waypoint_its_ceiling():
    prof = cap_profile(10, ((2, 4, 2.0), (6, 6, 1.0), (8, 9, 9.0)), 5.5)
    assert prof.tolist() == [5.5, 5.5, 2.0, 2.0, 2.0, 5.5, 1.0, 5.5, 5.5, 5.5]  # a cap above vmax is vmax
    assert cap_profile(4, (), 5.5).tolist() == [5.5] * 4
    with pytest.raises(PlannerError, match=r"waypoints 3\.\.4 does not fit a route of 4"):
        cap_profile(4, ((3, 4, 2.0),), 5.5)
    with pytest.raises(PlannerError):
        cap_profile(4, ((2, 1, 2.0),), 5.5)


def test_the_planners_limits_are_the_protocols():
    assert MAX_CAPS == schemas.MAX_SPEED_CAPS
    assert (MIN_CAP_MPS, MAX_CAP_MPS) == schemas.messages.CAP_MPS
