"""The cart's order state machine: replace, update, stale and repeated updates, cancel, stops and dwell."""

from __future__ import annotations

import numpy as np
import pytest

import schemas
from cart_agent.core import CartCore
from cart_agent.orders import OrderExecutor
from cart_agent.vehicle import SimulatedVehicle
from schemas import CartState, Order, Pose, Stop

LINE = tuple((float(x), 0.0) for x in range(0, 101, 5))


def order(oid="o1", uid=0, waypoints=LINE, stops=(), cancel=False, cart="cart-01", **kw):
    return Order(order_id=oid, order_update_id=uid, cart_id=cart, waypoints=waypoints if not cancel else (),
                 stops=stops, cancel=cancel, **kw)


class Sim:
    """An executor with its vehicle and a simulated clock."""

    def __init__(self, x=0.0, y=0.0):
        self.vehicle = SimulatedVehicle(x, y, 0.0)
        self.ex = OrderExecutor("cart-01", self.vehicle)
        self.now = 0.0

    def run(self, seconds, dt=0.1, until=None):
        end = self.now + seconds
        while self.now < end:
            self.vehicle.step(dt)
            self.now += dt
            self.ex.step(self.now)
            if until is not None and until(self):
                return True
        return False


def test_never_drives_without_an_order():
    s = Sim()
    s.run(30)
    assert s.vehicle.odometer_m == 0.0 and s.ex.mode == "idle" and s.ex.status == "none"


def test_drives_stops_dwells_and_completes():
    s = Sim()
    assert s.ex.receive(order(stops=(Stop(index=10, action="pickup", dwell_s=30.0),
                                     Stop(index=20, action="dropoff", dwell_s=20.0))), s.now) == "new"
    assert s.ex.mode == "driving"
    assert s.run(200, until=lambda s: s.ex.mode == "dwelling")
    assert s.ex.last_action == "pickup" and s.ex.stops_done == 0
    assert abs(s.vehicle.x - 50.0) < 0.5
    t0 = s.now
    assert s.run(200, until=lambda s: s.ex.mode == "driving")
    assert s.now - t0 == pytest.approx(30.0, abs=0.25)  # the boarding dwell is kept
    assert s.ex.stops_done == 1
    assert s.run(200, until=lambda s: s.ex.last_action == "dropoff")
    t1 = s.now
    assert s.run(200, until=lambda s: s.ex.status == "completed")
    assert s.now - t1 == pytest.approx(20.0, abs=0.25)
    assert s.ex.stops_done == 2 and s.ex.mode == "idle" and s.ex.waypoint_index == len(LINE)


def test_new_order_id_replaces_the_current_order():
    s = Sim()
    s.ex.receive(order("o1"), s.now)
    s.run(5)
    back = tuple((float(x), 0.0) for x in (s.vehicle.x, 0.0))
    assert s.ex.receive(order("o2", 0, waypoints=back), s.now) == "new"
    assert s.ex.order.order_id == "o2"
    assert s.run(100, until=lambda s: s.ex.status == "completed")
    assert abs(s.vehicle.x) < 0.6


def test_higher_update_replaces_the_rest_of_the_route():
    s = Sim()
    s.ex.receive(order("o1", 0, stops=(Stop(index=20, action="dropoff", dwell_s=1.0),)), s.now)
    s.run(6)
    x = s.vehicle.x
    detour = tuple([(x + 5.0, 0.0), (x + 5.0, 20.0), (x + 5.0, 40.0)])
    assert s.ex.receive(order("o1", 1, waypoints=detour, stops=(Stop(index=2, action="dropoff", dwell_s=1.0),)),
                        s.now) == "update"
    assert s.ex.update_id == 1
    assert s.run(200, until=lambda s: s.ex.status == "completed")
    assert s.vehicle.y == pytest.approx(40.0, abs=0.6) and s.vehicle.x == pytest.approx(x + 5.0, abs=0.8)
    assert s.ex.stops_done == 1 and s.ex.last_action == "dropoff"


def test_update_during_a_stop_takes_effect_when_the_stop_ends():
    s = Sim()
    s.ex.receive(order("o1", 0, stops=(Stop(index=4, action="pickup", dwell_s=20.0),
                                       Stop(index=20, action="dropoff", dwell_s=1.0))), s.now)
    assert s.run(100, until=lambda s: s.ex.mode == "dwelling")
    t0 = s.now
    rest = ((20.0, 0.0), (20.0, 30.0))
    assert s.ex.receive(order("o1", 1, waypoints=rest, stops=(Stop(index=1, action="dropoff", dwell_s=1.0),)),
                        s.now) == "update"
    # Until the stop ends the cart reports the update it executes (and that update's stops_done).
    assert s.ex.mode == "dwelling" and s.ex.update_id == 0 and s.ex.stops_done == 0
    assert s.ex.receive(order("o1", 1, waypoints=rest), s.now) == "repeat"  # the pending update counts
    assert s.run(100, until=lambda s: s.ex.mode == "driving")
    assert s.ex.update_id == 1
    assert s.now - t0 == pytest.approx(20.0, abs=0.25)  # the boarding was not cut short
    assert s.ex.stops_done == 0 and s.ex.order.order_update_id == 1  # counting restarts with the update
    assert s.run(200, until=lambda s: s.ex.status == "completed")
    assert s.ex.stops_done == 1 and s.vehicle.y == pytest.approx(30.0, abs=0.6)


def test_cancel_after_completion_changes_nothing():
    s = Sim()
    s.ex.receive(order("o1", waypoints=((0.0, 0.0), (10.0, 0.0))), s.now)
    assert s.run(60, until=lambda s: s.ex.status == "completed")
    assert s.ex.receive(order("o1", 1, cancel=True), s.now) == "cancelled"
    assert s.ex.status == "completed"


def test_stale_and_repeated_updates_are_ignored_and_reported():
    s = Sim()
    s.ex.receive(order("o1", 3), s.now)
    route = s.ex.legs
    assert s.ex.receive(order("o1", 2, waypoints=((1.0, 1.0),)), s.now) == "stale"
    assert s.ex.receive(order("o1", 3, waypoints=((1.0, 1.0),)), s.now) == "repeat"
    assert s.ex.legs is route and s.ex.update_id == 3
    codes = {e.code for e in s.ex.errors}
    assert {"stale_order_update", "repeated_order_update"} <= codes
    assert all(e.level == "warning" for e in s.ex.errors)
    s.run(61)
    assert not s.ex.errors  # reports expire


def test_cancel_stops_the_cart_and_ends_the_order():
    s = Sim()
    s.ex.receive(order("o1"), s.now)
    s.run(8)
    assert s.vehicle.speed > 3.0
    assert s.ex.receive(order("o1", 1, cancel=True), s.now) == "cancelled"
    assert s.ex.status == "cancelled"
    assert s.run(10, until=lambda s: s.vehicle.speed == 0.0)
    x = s.vehicle.x
    s.run(20)
    assert s.vehicle.x == x and s.ex.mode == "idle"
    # The ended order does not come back when its old update is replayed.
    assert s.ex.receive(order("o1", 0), s.now) == "stale"
    assert s.ex.receive(order("o1", 1), s.now) == "repeat"


def test_cancel_of_an_order_not_running_is_reported():
    s = Sim()
    assert s.ex.receive(order("zz", 5, cancel=True), s.now) == "unknown_cancel"
    assert "unknown_order_cancel" in {e.code for e in s.ex.errors}


def test_order_for_another_cart_is_rejected():
    s = Sim()
    assert s.ex.receive(order(cart="cart-02"), s.now) == "wrong_cart"
    assert s.ex.status == "none"


def test_charge_stop_waits_for_a_full_battery():
    s = Sim()
    s.vehicle._battery = 0.5
    s.ex.receive(order(waypoints=((0.0, 0.0), (10.0, 0.0)), stops=(Stop(index=1, action="charge", dwell_s=5.0),)),
                 s.now)
    assert s.run(60, until=lambda s: s.ex.mode == "charging")
    assert not s.run(600, until=lambda s: s.ex.status == "completed")
    assert s.run(3600, until=lambda s: s.ex.status == "completed")
    assert s.vehicle.battery >= 0.95 and not s.vehicle.charging


def test_core_reports_malformed_payloads_and_publishes_at_its_rates():
    keys = schemas.Keys("demo")
    core = CartCore("cart-01", keys, SimulatedVehicle(0.0, 0.0), speedup=10.0, mono=0.0)
    assert core.on_order(b"\x93\x01\x02", 0.0) == "malformed"
    assert core.on_order(schemas.encode(Pose(cart_id="x", x=0.0, y=0.0, heading=0.0)), 0.0) == "malformed"
    core.on_oversized(2_000_000, 0.0)
    poses, states = [], []
    mono = 0.0
    for _ in range(100):  # one wall second at 10x = 10 simulated seconds
        mono += 0.01
        for out in core.tick(mono, 1.0e9 + mono):
            (states if out.reliable else poses).append(schemas.decode(out.payload))
    assert all(isinstance(p, Pose) for p in poses) and all(isinstance(s, CartState) for s in states)
    assert 45 <= len(poses) <= 51  # 10 Hz of simulated time would be 100 per wall second: capped at 50
    assert 9 <= len(states) <= 12  # at least once per simulated second
    assert states[-1].rejected_messages == 3
    assert "malformed_order" in {e.code for e in states[-1].errors}
    assert states[-1].boot_id == core.boot_id and states[-1].mode == "idle"
    assert [p.seq for p in poses] == sorted(p.seq for p in poses)
    assert np.isclose(poses[-1].ts, 1.0e9 + mono)


def test_an_update_during_a_wait_stop_releases_the_cart_at_once():
    s = Sim()
    hold = [0.0] * 4 + [1.0e6] * (len(LINE) - 4)  # a wait at waypoint 4 (20 m) that would last ~11 days
    s.ex.receive(order("o1", 0, stops=(Stop(index=4, action="wait"),), schedule=tuple(hold)), s.now, sched_origin=0.0)
    assert s.run(100, until=lambda s: s.ex.mode == "waiting")
    assert abs(s.vehicle.x - 20.0) < 0.6
    assert not s.run(20, until=lambda s: s.ex.mode != "waiting")  # it really waits
    assert s.ex.receive(order("o1", 1), s.now) == "update"  # the release: the same route, no wait
    assert s.ex.update_id == 1 and s.ex.mode == "driving"
    assert s.run(200, until=lambda s: s.ex.status == "completed")


def test_a_waypoint_due_in_hours_stops_the_cart_where_it_is():
    # The wait of a stop short was already behind the cart when the update came: it must stop, not creep on.
    s = Sim()
    s.ex.receive(order("o1", 0, schedule=tuple([0.0] * 3 + [1.0e6] * (len(LINE) - 3))), s.now, sched_origin=0.0)
    s.run(60)
    assert s.vehicle.speed == pytest.approx(0.0, abs=1e-6)
    assert 10.0 <= s.vehicle.x < 15.0  # past waypoint 2, short of waypoint 3
    x = s.vehicle.x
    s.run(60)
    assert s.vehicle.x == pytest.approx(x, abs=1e-6) and s.ex.status == "active"


def test_an_update_on_a_route_that_doubles_back_keeps_the_pickup():
    """A route to a pickup and back along the same path passes the cart twice; an update joins it on the way to
    the pickup, not on the way back (which skipped the pickup: the rider was never collected)."""
    out = tuple((0.0, float(y)) for y in range(0, 42, 2))  # north to the pickup at (0, 40)
    back = tuple((0.2, float(y)) for y in range(39, -22, -2))  # south again beside it, points between
    route = out + back
    stops = (Stop(index=len(out) - 1, action="pickup", dwell_s=2.0), Stop(index=len(route) - 1, action="dropoff"))
    s = Sim(0.0, 0.0)
    s.vehicle.heading = np.pi / 2
    s.ex.receive(order("o1", 0, waypoints=route, stops=stops), s.now)
    assert s.run(60, until=lambda s: s.vehicle.y >= 11.0)
    assert min(np.hypot(x - s.vehicle.x, y - s.vehicle.y) for x, y in back) < \
        min(np.hypot(x - s.vehicle.x, y - s.vehicle.y) for x, y in out)  # the way back is nearer here
    s.ex.receive(order("o1", 1, waypoints=route, stops=stops), s.now)  # e.g. a late replan, same route
    assert s.run(200, until=lambda s: s.ex.mode == "dwelling")
    assert s.ex.last_action == "pickup" and s.vehicle.y == pytest.approx(40.0, abs=1.0)
    assert s.run(200, until=lambda s: s.ex.status == "completed")
    assert s.ex.stops_done == 2
