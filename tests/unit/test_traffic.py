"""Space-time planning: schedules that keep carts apart, and a fleet that never comes closer than the margin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import load_course
from planner.traffic import (
    CART_RADIUS_M,
    SAFETY_MARGIN_M,
    ReservationTable,
    Trajectory,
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
    tracks = fleet.track_arrays()
    limit = 2 * CART_RADIUS_M + SAFETY_MARGIN_M
    bad = violations(tracks, limit_m=limit, dt=0.1)
    closest = min(d for d, _ in min_separation(tracks).values())
    assert not bad, f"pairs closer than {limit:.2f} m: {bad}"
    assert closest >= limit
    assert fleet.core.counters.get("near_misses", 0) == 0
    # The head-on pairs really met: someone had to wait or detour.
    assert fleet.core.counters.get("traffic_holds", 0) + fleet.core.counters.get("traffic_detours", 0) >= 2


def lane_course():
    """A 200 m one-lane path between trees (no passing place, no way round), places along it."""
    from planner import Course, GeoReference, Place

    from .fleet_sim import TERRAINS

    g = np.full((40, 200), 3, dtype=np.uint8)  # trees
    g[18:21, 4:197] = 1  # the lane, 3 m wide
    places = {name: Place(name, (19, col), "tee") for name, col in
              (("west", 8), ("p", 20), ("q", 150), ("r", 170), ("east", 190))}
    return Course(name="lane", resolution_m=1.0, terrain=g, terrains=TERRAINS, georef=GeoReference(46.5, 6.6, 0.0),
                  places=places, source="tests:lane")


def test_a_cart_lost_on_a_one_lane_path_makes_the_one_behind_stop_short_and_drive_on_when_it_returns():
    from dispatcher.core import HOLD_S, Config

    course = lane_course()
    cfg = Config(site="test", speedup=5.0, settle_s=0.0, boarding_s=10.0, alighting_s=5.0, mass_loss_fraction=1.0)
    xy = {name: course.cell_to_xy(*course.places[name].cell) for name in ("west",)}
    ahead = course.cell_to_xy(19, 60)
    fleet = Fleet({"c01": xy["west"], "c02": ahead}, speedup=5.0, on_course=course, cfg=cfg)
    fleet.record = True
    first = fleet.request("r", "east", "lane-1").ride_id  # c02 is nearer: it drives east ahead of c01
    assert fleet.run_until(lambda: fleet.ride(first).cart_id == "c02", max_s=5)
    second = fleet.request("p", "q", "lane-2").ride_id  # c01 follows it along the lane
    assert fleet.run_until(lambda: fleet.ride(second).cart_id == "c01", max_s=5)
    # c01 has picked up and is on its way east; c02 is well ahead of it when it drops off the network.
    assert fleet.run_until(lambda: fleet.ride(second).state == "to_dropoff" and fleet.carts["c01"].vehicle.speed > 3,
                           max_s=120)
    lost_at = (fleet.carts["c02"].vehicle.x, fleet.carts["c02"].vehicle.y)
    fleet.take_offline("c02")
    assert fleet.run_until(lambda: fleet.core.counters.get("traffic_hold_short", 0) >= 1, max_s=5)
    hold = [o for cid, o in fleet.orders_sent if cid == "c01" and o.schedule and max(o.schedule) >= HOLD_S]
    assert hold, "c01 was not told to stop short"
    assert any(s.action == "wait" and hold[-1].schedule[s.index] >= HOLD_S for s in hold[-1].stops)
    # The wait is the first endless stop (a pickup or drop-off before it keeps its own length), never the last.
    (wait,) = [s for s in hold[-1].stops if s.action == "wait"]
    assert all(hold[-1].schedule[s.index] < HOLD_S for s in hold[-1].stops if s.index < wait.index)
    assert min(i for i, v in enumerate(hold[-1].schedule) if v >= HOLD_S) == wait.index
    assert wait.index < len(hold[-1].waypoints) - 1
    # Held: for a while it stays well clear of where the dispatcher last saw c02 (which cannot be planned around).
    told = lambda: any("waited stopped short" in text for _ts, _lvl, text in fleet.core.notices)  # noqa: E731
    fleet.run_until(lambda: False, max_s=10)
    assert not told()
    fleet.run_until(told, max_s=30)  # after 120 simulated seconds the operator is told the way is blocked
    assert told() and fleet.core.counters.get("traffic_stalls", 0) == 1
    c01 = fleet.carts["c01"].vehicle
    assert c01.speed < 0.05 and math.dist((c01.x, c01.y), lost_at) >= separation_m()
    assert fleet.ride(second).state == "to_dropoff"
    # c02 comes back (it went on to its pickup meanwhile): the retry replans c01, which completes its ride.
    fleet.bring_online("c02")
    assert fleet.run_until(lambda: fleet.done(first, second), max_s=300)
    assert fleet.states(second)[-1] == "completed"
    assert any("drives on" in text for _ts, _lvl, text in fleet.core.notices)
    tracks = fleet.track_arrays()
    assert not violations(tracks, limit_m=separation_m(), dt=0.1)


def test_turning_round_keeps_clear_on_the_side_it_turns_to_only():
    # A cart at the origin facing east turns round to drive west along y = 0; another stands 6 m to its north.
    table = ReservationTable()
    table.put(stationary("X", 0.0, 6.0, 0.0))
    west = lane(0, -60)
    dwell = {0: 10.0}
    left = schedule_route(table, "A", west, 0.0, dwell, sweeps={0: [((0.0, 2.4), 2.4)]}, park_s=0.0)
    right = schedule_route(table, "A", west, 0.0, dwell, sweeps={0: [((0.0, -2.4), 2.4)]}, park_s=0.0)
    plain = schedule_route(table, "A", west, 0.0, dwell, park_s=0.0)
    assert plain.ok and right.ok  # the route itself and a turn to the south keep clear of X
    assert not left.ok and left.conflict == (0, "X")  # turning north would sweep within the separation of it


def test_a_cart_making_way_prefers_a_spot_it_can_reach_without_turning_round():
    from dispatcher.traffic import make_way_spots

    from .fleet_sim import RoutePlanner

    planner = RoutePlanner(lane_course())
    here = planner.course.cell_to_xy(19, 100)
    far = np.array([[0.0, -500.0]])  # a route nowhere near
    east = make_way_spots(planner, here, far, [], 5.0, heading=0.0)
    west = make_way_spots(planner, here, far, [], 5.0, heading=np.pi)
    x_of = lambda cell: planner.course.cell_to_xy(*cell)[0]  # noqa: E731
    assert east and west
    assert x_of(east[0]) > here[0] and x_of(west[0]) < here[0]


@pytest.mark.parametrize("seed", range(40))
def test_compiled_safe_interval_pass_equals_the_plain_python_one(seed):
    from planner._kernels import safe_intervals_kernel, sipp_kernel

    from .planner_reference import sipp

    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 40))
    windows = []
    for _ in range(n):
        w = []
        for _ in range(int(rng.poisson(1.0))):
            a = float(rng.uniform(-20, 120))
            b = a + float(rng.exponential(15.0)) if rng.random() > 0.05 else np.inf
            w.append((a, b, "x"))
        windows.append(sorted(w))
    travel = rng.uniform(0.2, 3.0, n - 1)
    dwell = {int(i): float(rng.uniform(0, 10)) for i in rng.choice(n, 2, replace=False)}
    min_hold = int(rng.integers(0, 3))
    want, want_reach = sipp(windows, 0.0, travel, dwell, 3.0, 5.0, min_hold)
    point = np.array([i for i, w in enumerate(windows) for _ in w], dtype=np.int64)
    lo = np.array([a for w in windows for a, _b, _o in w])
    hi = np.array([b for w in windows for _a, b, _o in w])
    off = np.searchsorted(point, np.arange(n + 1))
    iv_off, iv_lo, iv_hi = safe_intervals_kernel(n, off, lo, hi, 0.0)
    dwell_arr = np.zeros(n)
    for i, v in dwell.items():
        dwell_arr[i] = v
    ok, leave, reach = sipp_kernel(iv_off, iv_lo, iv_hi, 0.0, travel, dwell_arr, 3.0, dwell_arr[-1] + 5.0,
                                   np.arange(n) >= min_hold)
    got = {int(i): float(leave[i]) for i in np.flatnonzero(~np.isnan(leave))} if ok else None
    assert got == want
    assert reach == want_reach



def test_a_cart_parked_beside_others_can_pull_out_but_not_drive_through_them():
    table = ReservationTable()
    for k, y in enumerate((-2.0, 2.0)):  # parked 2 m to each side of the start, for good
        table.put(stationary(f"P{k}", 0.0, y, 0.0))
    away = lane(0, 40)
    assert schedule_route(table, "A", away, 0.0, {}).ok  # it drives away from both
    table.put(stationary("Q", 20.0, 1.0, 0.0))  # one parked further along its way
    blocked = schedule_route(table, "A", away, 0.0, {})
    assert not blocked.ok and blocked.conflict[1] == "Q"
    back = np.vstack([lane(0, -10), lane(-10, 0)[1:]])  # out and back: it would come close to them again
    returning = schedule_route(table, "A", back, 0.0, {}, park_s=0.0)
    assert not returning.ok and returning.conflict[1] in ("P0", "P1") and returning.conflict[0] > 0


def test_pulling_out_may_not_creep_closer_to_a_parked_cart_a_little_at_a_time():
    table = ReservationTable()
    table.put(stationary("P", 0.0, 3.0, 0.0))
    k = np.arange(26)
    r, a = 3.0 - 0.04 * k, 0.3 * k  # round P, edging 4 cm closer at every waypoint (about 0.9 m apart)
    creep = np.column_stack([r * np.sin(a), 3.0 - r * np.cos(a)])
    s = schedule_route(table, "A", creep, 0.0, {}, park_s=0.0)
    assert not s.ok and s.conflict[1] == "P"


@pytest.mark.parametrize("seed", range(12))
def test_the_tables_unsafe_windows_equal_the_plain_per_trajectory_ones(seed):
    """The table finds nearby trajectories through its spatial index and queries them all at once: the same
    windows as looking at every trajectory, point by point."""
    from .planner_reference import window_arrays

    rng = np.random.default_rng(seed)
    table = ReservationTable(time_buffer_s=2.0)
    for k in range(int(rng.integers(1, 12))):
        if rng.random() < 0.3:
            x, y = rng.uniform(0, 200, 2)
            table.put(stationary(f"s{k}", float(x), float(y), float(rng.uniform(0, 50))))
            continue
        n = int(rng.integers(2, 40))
        xy = np.cumsum(rng.normal(0, 6, (n, 2)), axis=0) + rng.uniform(0, 200, 2)
        t = np.cumsum(rng.uniform(0.2, 3.0, n))
        t_out = t + np.where(rng.random(n) < 0.1, rng.uniform(0, 20, n), 0.0)
        table.put(Trajectory(f"m{k}", xy, t, t_out))
    route = np.cumsum(rng.normal(0, 5, (int(rng.integers(2, 60)), 2)), axis=0) + rng.uniform(0, 200, 2)
    t_from = float(rng.uniform(-10, 30))
    w = table.window_arrays(route, exclude="m0", t_from=t_from, still_slack=0.5)
    got = sorted((int(p), float(lo), float(hi), w.owners[int(o)]) for p, lo, hi, o in zip(w.point, w.lo, w.hi, w.owner,
                                                                                          strict=True))
    want = window_arrays(table, route, exclude="m0", t_from=t_from, still_slack=0.5)
    assert len(got) == len(want)
    for g, x in zip(got, want, strict=True):
        assert g[0] == x[0] and g[3] == x[3] and g[1:3] == pytest.approx(x[1:3]), (g, x)


def test_a_turn_back_between_stops_is_timed_and_kept_clear_on_both_sides():
    """A route that doubles back on itself between stops (a local repair backing out of a dead end): the cart
    comes round its tip at full lock without stopping, off its line (tests/unit/test_vehicle.py shows how far).
    The fit times the U-turn and keeps the circles it may sweep clear, on either side."""
    from dispatcher.traffic import TrafficManager

    fleet = Fleet({"c1": "clubhouse"})
    policy, cart = fleet.core.traffic, fleet.core.carts["c1"]
    out = lane(-20, 30)
    wp = np.vstack([out, out[::-1][1:-5]])  # out 50 m east and back 40 m along the same line
    stops = policy.with_turn(cart, wp, [])
    tips = [s for s in stops if s["action"] == "turn" and s["index"] > 0]
    assert len(tips) == 1 and abs(wp[tips[0]["index"], 0] - 30.0) <= 2.0 and tips[0]["dwell_s"] >= 10.0, tips
    assert {math.copysign(1, y) for _x, y in tips[0]["centres"]} == {1.0, -1.0}
    # A cart standing 6.5 m south of the tip: no waypoint comes within the separation (+1 m) of it, but the
    # simulated cart swings 4.8 m south coming round.
    manager = TrafficManager(1.0, 0.0)
    manager.table.put(stationary("X", 30.0, -6.5, 0.0))
    assert manager.plan("A", wp, [], 0.0).ok  # the waypoints alone miss it
    fitted = manager.plan("A", wp, stops, 0.0)
    assert not fitted.ok and fitted.blocker == "X"
    # Timed: the schedule allows for the U-turn at the tip (the cart then keeps to it, never early).
    manager.table.remove("X")
    plain, timed = manager.plan("A", wp, [], 0.0), manager.plan("A", wp, stops, 0.0)
    assert timed.schedule[-1] - plain.schedule[-1] >= 10.0


def test_a_held_cart_that_still_rolls_is_not_left_out_as_standing_close_behind():
    """Two carts standing closer than the separation may pull away from each other (neither is kept clear of
    the other at the start). A held cart still braking is not standing: a route starting beside it is kept
    clear of it (in a dense run, a cart pulled away beside one that then rolled 3 m on, to 2.9 m)."""
    from dispatcher.traffic import TrafficManager

    manager = TrafficManager(1.0, 0.0)
    manager.hold("H", lane(0, 8, y=4.0), 0.0)  # held: its way reserved for good, 4 m north of the route's start
    away = lane(0, -40)  # west, away from it
    assert manager.close_behind("A", away) == ("H",) and manager.plan("A", away, [], 0.0).ok
    manager.is_moving = lambda cart_id: cart_id == "H"
    assert manager.close_behind("A", away) == ()
    fitted = manager.plan("A", away, [], 0.0)
    assert not fitted.ok and fitted.blocker == "H"
