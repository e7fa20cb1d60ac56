"""Slow zones: speed caps over runs of waypoints, in the shared speed model (planner.kinematics), in the
dispatcher's timing of routes (planner.traffic) and on the cart (cart_agent core, executor and simulated vehicle).

Speeds are checked from what the cart publishes (its poses), inside the zone's polygon itself: the caps cover the
waypoints within 3 m of it, so the cart is already down to the cap when it gets there.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import schemas
from cart_agent.core import CartCore
from cart_agent.orders import OrderExecutor, leg_caps
from cart_agent.vehicle import SimulatedVehicle
from planner import load_course, segmented_astar, shortcut, to_waypoints
from planner.kinematics import Limits, pass_times, speed_limits
from planner.smoothing import drop_jogs
from planner.traffic import ReservationTable, schedule_route, time_route
from planner.zones import covers, speed_caps
from schemas import Order, Pose, Stop

LIMITS = Limits()
CAP = 2.0
LINE = np.array([[float(x), 0.0] for x in range(0, 401, 2)])  # 201 waypoints every 2 m along y = 0
RUN = (40, 60, CAP)  # x 80..120 m


def extra_time(length_m, cap, vmax=LIMITS.max_speed_mps, accel=LIMITS.max_accel_mps2):
    """Seconds a straight stretch of ``length_m`` at ``cap`` costs over driving it at ``vmax``: the stretch itself,
    and braking down to it and speeding up again (equal rates both ways)."""
    return length_m * (1.0 / cap - 1.0 / vmax) + (vmax - cap) ** 2 / (accel * vmax)


# --- the speed model with per-point ceilings -----------------------------------------------------------------
def test_a_number_and_an_array_of_equal_ceilings_give_the_same_profile():
    corner = np.array([[0.0, 0.0], [20.0, 0.0], [22.0, 1.0], [23.0, 3.0], [23.0, 30.0]])
    for pts in (LINE, corner):
        n = len(pts)
        assert np.array_equal(speed_limits(pts, 5.5, LIMITS), speed_limits(pts, np.full(n, 5.5), LIMITS))
        assert np.array_equal(pass_times(pts, 5.5, LIMITS), pass_times(pts, np.full(n, 5.5), LIMITS))
    with pytest.raises(ValueError, match="ceilings for"):
        speed_limits(LINE, np.full(3, 5.5), LIMITS)


def test_the_cart_brakes_before_a_capped_run_and_keeps_under_the_cap_through_it():
    ceiling = np.full(len(LINE), 5.5)
    ceiling[40:61] = CAP
    lim = speed_limits(LINE, ceiling, LIMITS)
    assert np.all(lim[40:61] <= CAP)
    s_to_run = 80.0 - LINE[:40, 0]
    braking = np.sqrt(CAP**2 + 2.0 * LIMITS.max_decel_mps2 * s_to_run)
    assert np.allclose(lim[:40], np.minimum(5.5, braking)), "the approach must follow the braking curve"
    assert lim[39] == pytest.approx(math.sqrt(CAP**2 + 2 * 1.5 * 2.0))
    assert lim[20] == 5.5 and lim[61] == 5.5  # far before; and free again after the run
    t = pass_times(LINE, ceiling, LIMITS)
    assert np.allclose(np.diff(t[40:61]), 2.0 / CAP)  # 2 m at exactly the cap
    assert np.diff(t)[39] >= 2.0 / ((lim[39] + CAP) / 2) - 1e-9
    free = pass_times(LINE, 5.5, LIMITS)
    assert t[-1] - free[-1] == pytest.approx(extra_time(40.0, CAP), abs=0.3)


def test_a_cap_never_raises_a_corner_and_a_corner_never_raises_a_cap():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [22.0, 0.0], [22.0, 2.0], [22.0, 12.0], [22.0, 30.0]])
    corner = speed_limits(pts, 5.5, LIMITS)
    assert corner[3] < 2.0  # the right angle at (22, 0)
    loose = speed_limits(pts, np.r_[5.5, 5.5, 5.5, 3.0, 3.0, 5.5, 5.5], LIMITS)
    assert loose[3] == pytest.approx(corner[3]) and loose[4] <= 3.0
    tight = speed_limits(pts, np.r_[5.5, 0.5, 0.5, 0.5, 5.5, 5.5, 5.5], LIMITS)
    assert np.all(tight[1:4] <= 0.5)


# --- the dispatcher's timing ---------------------------------------------------------------------------------
def test_time_route_with_caps_takes_longer_by_the_capped_stretch():
    t_free, _ = time_route(LINE, 100.0, 5.5, LIMITS, {}, {})
    assert np.array_equal(t_free, time_route(LINE, 100.0, 5.5, LIMITS, {}, {}, ())[0])  # no caps: as before
    t_cap = time_route(LINE, 100.0, 5.5, LIMITS, {}, {}, (RUN,))[0]
    assert np.array_equal(t_cap[:30], t_free[:30])  # nothing changes well before the run
    assert t_cap[-1] - t_free[-1] == pytest.approx(extra_time(40.0, CAP), abs=0.3)  # 14.2 s
    two = time_route(LINE, 100.0, 5.5, LIMITS, {}, {}, ((40, 60, CAP), (120, 140, 3.0)))[0]
    assert two[-1] - t_free[-1] == pytest.approx(extra_time(40.0, CAP) + extra_time(40.0, 3.0), abs=0.5)
    # A stop inside the run: the cart pulls away from it under the cap.
    stop = time_route(LINE, 100.0, 5.5, LIMITS, {50: 10.0}, {}, (RUN,))
    assert stop[1][50] - stop[0][50] == pytest.approx(10.0)
    assert np.all(np.diff(stop[0][51:61]) >= 2.0 / CAP - 1e-9)


def test_schedule_route_times_the_route_with_its_caps():
    table = ReservationTable()
    free = schedule_route(table, "A", LINE, 0.0, {})
    capped = schedule_route(table, "A", LINE, 0.0, {}, caps=(RUN,))
    assert free.ok and capped.ok
    assert capped.t_in[-1] - free.t_in[-1] == pytest.approx(extra_time(40.0, CAP), abs=0.3)
    assert capped.nominal_end == pytest.approx(time_route(LINE, 0.0, 5.5, LIMITS, {}, {}, (RUN,))[0][-1])


# --- the cart --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def route():
    """A 600 m route of the default course (tee-3 to the halfway hut, corners and straights), waypoints every
    2 m, and a 40 m square slow zone over a stretch of it around 300 m along."""
    course = load_course("default")
    grid = course.planning_grid()
    path = segmented_astar(grid, "tee-3", "halfway-hut", segments=6, split="guided")
    line = to_waypoints(course, drop_jogs(grid, shortcut(grid, path)), spacing_m=2.0, corner_radius_m=3.0,
                        cost=grid)[:, :2]
    along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
    cx, cy = line[int(np.searchsorted(along, 300.0))]
    poly = np.array([[cx - 20, cy - 20], [cx + 20, cy - 20], [cx + 20, cy + 20], [cx - 20, cy + 20]])
    return line, poly


def heading_along(line):
    ahead = line[min(2, len(line) - 1)] - line[0]
    return math.atan2(ahead[1], ahead[0])


def drive_core(line, caps, schedule=True, speedup=1.0, tick_s=0.05, limit_s=400.0):
    """A cart core with a simulated vehicle on a fake clock, given one order through its encoded payload (with a
    schedule timed as the dispatcher does, when ``schedule``); returns its poses and states, decoded."""
    vehicle = SimulatedVehicle(line[0, 0], line[0, 1], heading_along(line))
    core = CartCore("cart-01", schemas.Keys("demo"), vehicle, speedup=speedup, mono=0.0)
    wall0 = 1.0e9
    last = len(line) - 1
    sched = {}
    if schedule:
        _t_in, t_out = time_route(line, 0.0, 5.5, LIMITS, {last: 0.0}, {}, caps)
        sched = dict(schedule_t0=wall0, schedule=tuple(float(v) for v in t_out))
    order = Order(order_id="o1", order_update_id=0, cart_id="cart-01", waypoints=tuple(map(tuple, line.tolist())),
                  stops=(Stop(index=last, action="dropoff"),), speed_caps=tuple(caps), **sched)
    assert core.on_order(schemas.encode(order), 0.0, wall0) == "new"
    poses, states = [], []
    mono = 0.0
    while mono < limit_s:
        mono += tick_s
        for out in core.tick(mono, wall0 + mono):
            msg = schemas.decode(out.payload)
            (poses if isinstance(msg, Pose) else states).append(msg)
        if states and states[-1].order_status == "completed":
            break
    return poses, states


def speeds_inside(poses, poly, speedup=1.0):
    """The cart's speed while inside ``poly``: each pose's reported speed, and the speed between consecutive poses
    both inside (distance over simulated time)."""
    xy = np.array([(p.x, p.y) for p in poses])
    ts = np.array([p.ts for p in poses])
    reported = np.array([p.speed for p in poses])
    inside = covers(xy, poly)
    step = np.hypot(*np.diff(xy, axis=0).T) / (np.diff(ts) * speedup)
    both = inside[1:] & inside[:-1]
    return inside, reported, step, both


def test_a_cart_never_exceeds_the_cap_inside_the_zone_and_goes_fast_outside(route):
    line, poly = route
    caps = speed_caps(line, [(poly, CAP)])
    assert caps, "the zone must lie on the route"
    poses, states = drive_core(line, caps)
    assert states[-1].order_status == "completed"
    inside, reported, step, both = speeds_inside(poses, poly)
    assert inside.sum() > 150  # 40 m at 2 m/s and 10 poses a second: a real stretch, not a corner clipped
    assert reported[inside].max() <= CAP, f"{reported[inside].max():.3f} m/s inside the zone"
    # (1e-5 m/s: the poses' unix timestamps near 1e9 s are doubles good to about 0.2 us, over 0.1 s apart)
    assert step[both].max() <= CAP + 1e-5, f"{step[both].max():.6f} m/s between poses inside the zone"
    assert reported[~inside].max() > 4.0  # free outside: the test can tell a cap from a slow cart
    assert abs(states[-1].late_s) <= 2.0  # the dispatcher's schedule with the caps: the cart is not late
    # The same order without its caps drives through the zone fast: the zone lies on a fast stretch.
    fast, _ = drive_core(line, ())
    inside, reported, _step, _both = speeds_inside(fast, poly)
    assert reported[inside].max() > 4.0


def test_the_dispatchers_timing_of_a_capped_route_equals_the_carts_driving(route):
    line, poly = route
    caps = speed_caps(line, [(poly, CAP)])
    vehicle = SimulatedVehicle(line[0, 0], line[0, 1], heading_along(line))
    ex = OrderExecutor("cart-01", vehicle)
    ex.receive(Order(order_id="o1", order_update_id=0, cart_id="cart-01", waypoints=tuple(map(tuple, line.tolist())),
                     speed_caps=caps), 0.0)
    passed = np.full(len(line), np.nan)  # when the cart reached each waypoint (simulated seconds)
    now, dt = 0.0, 0.05
    while ex.status == "active" and now < 600.0:
        vehicle.step(dt)
        now += dt
        ex.step(now)
        reached = min(ex.waypoint_index, len(line))
        passed[:reached][np.isnan(passed[:reached])] = now
    assert ex.status == "completed"
    predicted = time_route(line, 0.0, 5.5, LIMITS, {}, {}, caps)[0]
    uncapped = time_route(line, 0.0, 5.5, LIMITS, {}, {})[0]
    gap = np.abs(passed[1:] - predicted[1:])
    assert gap.max() <= 3.0, f"the cart passed waypoint {int(np.argmax(gap)) + 1} {gap.max():.1f} s off the prediction"
    assert passed[-1] - uncapped[-1] > 10.0  # without the caps the prediction would be far off


def test_an_update_joined_midway_caps_the_stretch_where_it_is_not_where_the_indices_were():
    v = SimulatedVehicle(0.0, 0.0, 0.0)
    ex = OrderExecutor("cart-01", v)
    wp = tuple(map(tuple, LINE.tolist()))
    ex.receive(Order(order_id="o1", order_update_id=0, cart_id="cart-01", waypoints=wp), 0.0)
    now, rows = 0.0, []
    while v.x < 60.0:  # at full speed by 60 m
        v.step(0.05)
        now += 0.05
        ex.step(now)
    assert v.speed > 5.0
    # The update caps x 150..200 (waypoints 75..100); the cart joins it at its nearest waypoint, 30 or so: if the
    # caps were not shifted with the leg, they would fall on x 210..260.
    assert ex.receive(Order(order_id="o1", order_update_id=1, cart_id="cart-01", waypoints=wp,
                            speed_caps=((75, 100, CAP),)), now) == "update"
    assert ex.legs[0].start > 25
    while ex.status == "active":
        v.step(0.05)
        now += 0.05
        ex.step(now)
        rows.append((v.x, v.speed))
    rows = np.array(rows)
    assert rows[(rows[:, 0] >= 150.0) & (rows[:, 0] <= 200.0), 1].max() <= CAP
    assert rows[(rows[:, 0] >= 215.0) & (rows[:, 0] <= 255.0), 1].min() > 4.0


def test_the_simulated_vehicle_reaches_a_runs_first_point_at_or_under_its_cap():
    v = SimulatedVehicle(0.0, 0.0, 0.0)
    v.follow(LINE, 5.5, caps=(RUN,))
    rows = []
    while not (v.arrived and v.x > 300.0):
        v.step(0.05)
        rows.append((v.x, v.speed))
    rows = np.array(rows)
    assert rows[rows[:, 0] < 70.0, 1].max() == pytest.approx(5.5)
    assert rows[(rows[:, 0] >= 80.0) & (rows[:, 0] <= 120.0), 1].max() <= CAP  # from the first point to the last
    assert rows[(rows[:, 0] >= 78.0) & (rows[:, 0] < 80.0), 1].min() > CAP  # braking late, not early
    assert rows[(rows[:, 0] > 140.0) & (rows[:, 0] < 300.0), 1].min() > 5.0  # free again after the run


def test_leg_caps_cut_and_shift_the_orders_caps_to_a_leg():
    caps = ((0, 4, 2.0), (10, 20, 3.0), (25, 30, 1.0))
    assert leg_caps(caps, 0, 40) == caps
    assert leg_caps(caps, 12, 26) == ((0, 8, 3.0), (13, 14, 1.0))
    assert leg_caps(caps, 5, 9) == ()
    assert leg_caps(caps, 4, 10) == ((0, 0, 2.0), (6, 6, 3.0))
