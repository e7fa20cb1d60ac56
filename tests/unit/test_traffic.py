"""Space-time planning: schedules that keep carts apart, and a fleet that never comes closer than the margin."""

from __future__ import annotations

import numpy as np
import pytest

from planner import load_course
from planner.traffic import (
    CART_RADIUS_M,
    SAFETY_MARGIN_M,
    ReservationTable,
    min_separation,
    schedule_route,
    separation_m,
    stationary,
    violations,
)

from .fleet_sim import Fleet


def positions(traj, times):
    return np.array([traj.position(t) for t in times])


def lane(x0, x1, y=0.0, step=2.0):
    xs = np.arange(x0, x1 + (step if x1 >= x0 else -step) / 2, step if x1 >= x0 else -step)
    return np.column_stack([xs, np.full(len(xs), y)])


def test_separation_keeps_bodies_a_margin_apart():
    assert separation_m() == pytest.approx(2 * CART_RADIUS_M + SAFETY_MARGIN_M)


def test_head_on_on_one_lane_waits_in_the_passing_place():
    table = ReservationTable()
    a = np.vstack([lane(0, 180), [[180.0, y] for y in np.arange(2, 31, 2.0)]])  # A leaves the lane at x=180
    b = lane(200, 0)  # B comes the other way along the whole lane
    sa = schedule_route(table, "A", a, 0.0, {})
    table.put(sa.trajectory("A", a))
    sb = schedule_route(table, "B", b, 0.0, {})
    assert sb.ok and len(sb.holds) == 1
    (hold,) = sb.holds
    assert b[hold, 0] > 180.0 + separation_m()  # it waits off A's route: in the passing place
    t = np.arange(0.0, 200.0, 0.1)
    dist = np.hypot(*(positions(sa.trajectory("A", a), t) - positions(sb.trajectory("B", b), t)).T)
    assert dist.min() >= separation_m()
    assert sb.delay_s > 0


def test_crossing_paths_are_timed_apart():
    table = ReservationTable()
    a = lane(0, 200)
    sa = schedule_route(table, "A", a, 0.0, {})
    table.put(sa.trajectory("A", a))
    # B crosses A's lane at x=100 just when A would be there.
    b = np.column_stack([np.full(51, 100.0), np.arange(-55.0, 46.0, 2.0)])
    sb = schedule_route(table, "B", b, 0.0, {})
    assert sb.ok
    t = np.arange(0.0, 150.0, 0.1)
    dist = np.hypot(*(positions(sa.trajectory("A", a), t) - positions(sb.trajectory("B", b), t)).T)
    assert dist.min() >= separation_m()


def test_a_cart_standing_for_good_on_the_only_lane_cannot_be_scheduled_through():
    table = ReservationTable()
    table.put(stationary("X", 100.0, 0.0, 0.0))
    s = schedule_route(table, "B", lane(0, 200), 0.0, {})
    assert not s.ok and s.conflict[1] == "X"


def test_checker_reports_the_closest_approach():
    t = np.arange(0.0, 10.0, 0.5)
    a = np.column_stack([t, np.zeros_like(t)])
    b = np.column_stack([10.0 - t, np.full_like(t, 1.0)])
    (pair, (d, when)), = min_separation({"a": (t, a), "b": (t, b)}).items()
    assert pair == ("a", "b") and d == pytest.approx(1.0, abs=0.05) and when == pytest.approx(5.0, abs=0.1)
    assert violations({"a": (t, a), "b": (t, b)}, limit_m=2.0)
    assert not violations({"a": (t, a), "b": (t, b + 5.0)}, limit_m=2.0)


CROSSING = [  # (cart, start, pickup, dropoff)
    ("c01", "green-2", "green-2", "tee-3"),  # one-lane woods corridor, north-east bound...
    ("c02", "tee-3", "tee-3", "green-2"),  # ...and south-west bound at the same time: head-on
    ("c03", "green-6", "green-6", "tee-7"),  # the other woods corridor, both ways
    ("c04", "tee-7", "tee-7", "green-6"),
    ("c05", "clubhouse", "clubhouse", "halfway-hut"),  # the service road, both ways
    ("c06", "halfway-hut", "halfway-hut", "clubhouse"),
    ("c07", "green-4", "green-4", "tee-5"),
    ("c08", "tee-5", "tee-5", "green-4"),
    ("c09", "parking", "parking", "tee-1"),
    ("c10", "tee-1", "tee-1", "parking"),
]


@pytest.fixture(scope="module")
def crossing_run():
    course = load_course("default")
    grid = course.planning_grid()
    fleet = Fleet({cid: start for cid, start, _, _ in CROSSING}, speedup=2.0, on_course=course)
    fleet.record = True
    rides = [fleet.request(p, d, f"x-{cid}").ride_id for cid, _, p, d in CROSSING]
    assert fleet.run_until(lambda: fleet.done(*rides), max_s=600, dt=0.05)
    del grid
    return fleet, rides


def test_ten_carts_crossing_on_the_course_never_come_too_close(crossing_run):
    fleet, rides = crossing_run
    assert all(fleet.states(r)[-1] == "completed" for r in rides)
    tracks = {cid: (np.array([p[0] for p in pts]), np.array([(p[1], p[2]) for p in pts]))
              for cid, pts in fleet.tracks.items()}
    limit = 2 * CART_RADIUS_M + SAFETY_MARGIN_M
    bad = violations(tracks, limit_m=limit, dt=0.1)
    closest = min(d for d, _ in min_separation(tracks).values())
    assert not bad, f"pairs closer than {limit:.2f} m: {bad}"
    assert closest >= limit
    assert fleet.core.counters.get("near_misses", 0) == 0
    # The head-on pairs really met: someone had to wait or detour.
    assert fleet.core.counters.get("traffic_holds", 0) + fleet.core.counters.get("traffic_detours", 0) >= 2
