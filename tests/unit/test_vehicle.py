"""The simulated cart: kinematic limits, reaching the goal, staying on the planned line and on drivable ground."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cart_agent.errors import VehicleError
from cart_agent.vehicle import SimulatedVehicle, VehicleConfig
from planner import load_course, segmented_astar, shortcut, to_waypoints
from planner.smoothing import drop_jogs


def drive(vehicle, dt=0.05, limit_s=2000.0):
    """Step until arrived; return per-step (t, x, y, heading, speed, steer)."""
    rows, t = [], 0.0
    while t < limit_s:
        vehicle.step(dt)
        t += dt
        rows.append((t, vehicle.x, vehicle.y, vehicle.heading, vehicle.speed, vehicle.steer))
        if vehicle.arrived and t > 1.0:
            break
    return np.array(rows)


def distance_to_polyline(points, line):
    a, b = line[:-1], line[1:]
    ab = b - a
    den = np.maximum((ab * ab).sum(axis=1), 1e-12)
    out = []
    for p in points:
        t = np.clip(((p - a) * ab).sum(axis=1) / den, 0.0, 1.0)
        out.append(np.min(np.hypot(*(a + t[:, None] * ab - p).T)))
    return np.array(out)


def test_kinematic_limits_are_respected():
    cfg = VehicleConfig()
    v = SimulatedVehicle(0.0, 0.0, 0.0, config=cfg)
    v.follow(np.array([[0.0, 0.0], [60.0, 0.0], [60.0, 40.0], [0.0, 40.0]]), max_speed_mps=9.0)
    log = drive(v)
    dt = np.diff(log[:, 0])
    accel = np.diff(log[:, 4]) / dt
    assert log[:, 4].max() <= cfg.max_speed_mps + 1e-9  # 5.5 m/s even though the order allows 9
    assert accel.max() <= cfg.max_accel_mps2 + 1e-6
    assert accel.min() >= -cfg.max_decel_mps2 - 1e-6
    assert np.abs(log[:, 5]).max() <= cfg.max_steer_rad + 1e-9
    assert log[:, 4].min() >= 0.0


def test_goal_reached_within_tolerance_and_stopped():
    v = SimulatedVehicle(0.0, 0.0, 0.0)
    v.follow(np.array([[0.0, 0.0], [30.0, 10.0]]), 5.5)
    drive(v)
    assert v.arrived and v.speed == 0.0
    assert math.hypot(v.x - 30.0, v.y - 10.0) <= v.cfg.arrive_tolerance_m + 0.05
    assert v.progress == 2


def test_slows_for_tight_curves():
    v = SimulatedVehicle(0.0, 0.0, 0.0)
    v.follow(np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]]), 5.5)
    log = drive(v)
    closest = int(np.argmin(np.hypot(log[:, 1] - 50.0, log[:, 2])))
    assert log[:closest, 4].max() > 5.0  # full speed on the straight...
    assert log[closest, 4] < 2.0  # ...but a 90 degree corner is not taken at 5.5 m/s


def test_hold_brakes_to_a_stop_within_the_limit():
    v = SimulatedVehicle(0.0, 0.0, 0.0)
    v.follow(np.array([[0.0, 0.0], [500.0, 0.0]]), 5.5)
    for _ in range(200):
        v.step(0.05)
    assert v.speed == pytest.approx(5.5)
    x0 = v.x
    v.hold()
    log = drive(v)
    assert v.speed == 0.0 and v.arrived
    assert v.x - x0 == pytest.approx(5.5**2 / (2 * 1.5), rel=0.05)  # braking distance v^2 / 2a
    assert log[-1, 4] == 0.0


def test_battery_drains_with_distance_and_charges():
    v = SimulatedVehicle(0.0, 0.0, 0.0, battery=0.5)
    v.follow(np.array([[0.0, 0.0], [400.0, 0.0]]), 5.5)
    drive(v)
    assert v.battery < 0.5 - 400 * v.cfg.drain_per_m * 0.99
    before = v.battery
    v.set_charging(True)
    v.step(600.0)
    assert v.charging and v.battery == pytest.approx(before + 600 * v.cfg.charge_per_s, rel=1e-3)


def test_bad_inputs():
    v = SimulatedVehicle(0.0, 0.0)
    with pytest.raises(VehicleError):
        v.follow(np.array([[np.nan, 0.0]]), 5.0)
    with pytest.raises(VehicleError):
        v.step(-1.0)
    with pytest.raises(VehicleError):
        SimulatedVehicle(float("inf"), 0.0)


@pytest.mark.parametrize(("a", "b"), [("clubhouse", "green-6"), ("tee-3", "halfway-hut"), ("green-2", "tee-3"),
                                      ("charger-1", "tee-7"), ("tee-5", "green-8")])
def test_long_order_stays_on_drivable_ground_and_on_the_planned_line(a, b):
    course = load_course("default")
    grid = course.planning_grid()
    path = segmented_astar(grid, a, b, segments=6, split="guided")
    wp = to_waypoints(course, drop_jogs(grid, shortcut(grid, path)), spacing_m=2.0, corner_radius_m=3.0, cost=grid)
    line = wp[:, :2]
    ahead = line[min(2, len(line) - 1)] - line[0]
    v = SimulatedVehicle(line[0, 0], line[0, 1], math.atan2(ahead[1], ahead[0]))  # parked facing along its path
    v.follow(line, 5.5)
    log = drive(v, dt=0.1)
    assert v.arrived
    pts = log[:, 1:3]
    rows, cols = course.xy_to_cell(pts[:, 0], pts[:, 1])
    assert np.all(np.isfinite(course.cost[rows, cols])), "the cart left drivable ground"
    dev = distance_to_polyline(pts, line)
    assert dev.max() <= v.cfg.half_width_m, f"cart strayed {dev.max():.2f} m from the planned line"


def test_a_route_that_doubles_back_on_itself_is_followed_round_its_tip_not_circled():
    # Out 50 m east and back 40 m west along the very same line (a local repair backing out of a dead end):
    # the cart must come round the tip once and drive back, not find itself again on the way out and circle.
    out = np.column_stack([np.arange(-20.0, 31.0, 2.0), np.zeros(26)])
    wp = np.vstack([out, out[::-1][1:-5]])
    v = SimulatedVehicle(-20.0, 0.0, 0.0)
    v.follow(wp, 5.5)
    log = drive(v, limit_s=120.0)
    assert v.arrived and math.hypot(v.x + 10.0, v.y) <= v.cfg.arrive_tolerance_m + 0.05, (v.x, v.y, log[-1, 0])
    near_tip = np.hypot(log[:, 1] - 30.0, log[:, 2]) < 6.0
    assert near_tip.sum() * 0.05 < 20.0  # seconds near the tip: one U-turn at full lock
    # Every point of the turn is kept clear for it by the dispatcher: within 1 m (what the table adds to the
    # separation for the spacing of points) of the circles it reserves round a turn-back, or of its line.
    from dispatcher.traffic import SWEEP_RADIUS_M, turn_back_centres

    centres = np.array(turn_back_centres(0.0, (30.0, 0.0)))
    turning = log[near_tip][:, 1:3]
    from_centre = np.min(np.hypot(turning[:, None, 0] - centres[None, :, 0],
                                  turning[:, None, 1] - centres[None, :, 1]), axis=1)
    assert np.all((from_centre <= SWEEP_RADIUS_M + 0.9) | (np.abs(turning[:, 1]) <= 0.9)), turning[
        (from_centre > SWEEP_RADIUS_M + 0.9) & (np.abs(turning[:, 1]) > 0.9)]
