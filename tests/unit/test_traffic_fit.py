"""Fitting routes into the traffic (issue 11): a failed fit names its real cause and is retried only when that
cause changes; a cart that cannot make way is left alone for a while; a local repair goes round a standing cart."""

from __future__ import annotations

import numpy as np
import pytest

from dispatcher.errors import FitError
from planner.traffic import ReservationTable, Trajectory, schedule_route, stationary

from .fleet_sim import Fleet

pytestmark = pytest.mark.unit


def lane(x0, x1, y=0.0, step=2.0):
    xs = np.arange(x0, x1 + step / 2, step)
    return np.column_stack([xs, np.full(len(xs), y)])


def test_a_failed_fit_names_the_cart_really_in_the_way_and_when_the_place_clears():
    """The spurious blocker of issue 11: a cart crossing the start a moment from now (the route can wait for it)
    conflicts with the route's nominal timing first, but what makes the fit fail is a cart standing for good
    further on. The failure must name that one, for good; earlier it named the crossing cart."""
    table = ReservationTable(time_buffer_s=2.0)
    route = lane(0.0, 80.0)
    crossing = np.column_stack([np.full(21, 10.0), np.linspace(-20, 20, 21)])  # across the lane at x = 10
    table.put(Trajectory("crosser", crossing, np.linspace(1.0, 9.0, 21), np.linspace(1.0, 9.0, 21)))
    table.put(stationary("parked", 60.0, 0.5, 0.0))  # on the lane, for good
    sched = schedule_route(table, "me", route, 0.0, {len(route) - 1: 5.0})
    assert not sched.ok
    index, owner = sched.conflict
    assert owner == "parked" and abs(route[index, 0] - 60.0) < 8.0, sched.conflict
    assert sched.free_at == np.inf
    # Without the standing cart the same route fits, waiting for the crossing one.
    table.remove("parked")
    assert schedule_route(table, "me", route, 0.0, {len(route) - 1: 5.0}).ok


def test_a_failed_fit_is_retried_only_when_its_cause_changes():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "a"})
    f.step(0.5)
    calls = []
    real = f.core.traffic.fit

    def fit(*args, **kw):
        calls.append(f.t)
        return real(*args, **kw)

    f.core.traffic.fit = fit
    # cart-02 stands on the pickup and cannot move (it is faulted): every fit for "a" fails, for good.
    f.carts["cart-02"].vehicle._battery = 0.0
    f.step(1.0)
    ride = f.request("a", "d", "r1").ride_id
    assert f.ride(ride).state == "queued"
    tried = len(calls)
    assert tried >= 1
    f.step(20.0)  # 200 ticks: nothing about the blocker changed
    assert len(calls) == tried, "a fit whose cause did not change was tried again"
    # cart-02 is moved away (towed): its reservation changes, and the ride is tried again at once.
    v = f.carts["cart-02"].vehicle
    v.x, v.y = f.course.cell_to_xy(*f.core.grid.cell_of("b"))
    assert f.run_until(lambda: f.ride(ride).cart_id == "cart-01", max_s=5.0)
    assert len(calls) > tried


def test_a_cart_that_cannot_make_way_is_left_alone_for_a_while():
    f = Fleet({"cart-01": "clubhouse"})
    f.step(0.5)
    cart = f.core.carts["cart-01"]
    route = np.array([[cart.xy[0] - 20.0 + k, cart.xy[1]] for k in range(41)])
    asked = []
    real = f.core._send_order

    def send(c, kind, *a, **kw):
        asked.append(kind)
        raise FitError("boxed in")
    f.core._send_order = send
    assert not f.core.traffic.make_way(cart, route, f.t)
    n = len(asked)
    assert n >= 1 and not f.core.traffic.can_make_way("cart-01", f.t + 1.0)
    f.core._send_order = real
    assert f.core.traffic.can_make_way("cart-01", f.t + 6.0)
    assert f.core.counters.get("traffic_boxed_in") == 1


def test_a_local_repair_goes_round_a_cart_standing_on_the_path():
    f = Fleet({"cart-01": "c", "cart-02": (100.5, 100.0)})  # cart-02 stands on the north path, near its middle
    f.carts["cart-02"].vehicle._battery = 0.0  # and it cannot make way
    f.step(1.0)
    ride = f.request("c", "d", "r1").ride_id  # along the north path, past cart-02
    assert f.run_until(lambda: f.ride(ride).cart_id == "cart-01", max_s=5.0)
    assert f.core.counters.get("traffic_detours", 0) >= 1
    f.record = True
    assert f.run_until(lambda: f.done(ride), max_s=600)
    tracks = f.track_arrays()
    d = np.hypot(tracks["cart-01"][1][:, 0] - 100.5, tracks["cart-01"][1][:, 1] - 100.0)
    assert d.min() >= f.core.traffic.separation, d.min()


def test_two_carts_standing_too_close_can_pull_away_from_each_other_but_not_into_each_other():
    """The head-on run in real processes: a cart stopped short 3.6 m from an idle cart that could not make way,
    and neither could ever be planned again (every route from there conflicted at its first point)."""
    from dispatcher.traffic import TrafficManager

    m = TrafficManager(speedup=1.0, epoch_wall=0.0)
    m.stand("idle", (3.0, 0.0), 0.0)  # closer than the separation (3.68 m) to "me", standing at the origin
    away = lane(0.0, -60.0, step=-1.0)
    assert m.plan("me", away, [{"index": len(away) - 1, "action": "park", "dwell_s": 0.0}], 0.0).ok
    m.forget("me")
    through = lane(0.0, 60.0, step=1.0)  # drives into the idle cart
    assert not m.plan("me", through, [{"index": len(through) - 1, "action": "park", "dwell_s": 0.0}], 0.0).ok
    back = np.vstack([lane(0.0, -20.0, step=-1.0), lane(-20.0, 0.0, step=1.0)[1:], [[0.0, 8.0]]])
    # leads away, then comes back past the idle cart: kept clear of it as usual
    assert m.close_behind("me", back) == ()
    sideways = np.column_stack([np.zeros(40), np.linspace(0.0, 39.0, 40)])  # abreast of it, then away
    assert m.close_behind("me", sideways) == ("idle",)
    # turning round towards it on the way out is not leading away
    assert m.close_behind("me", sideways, {0: [((1.5, 0.0), 2.4)]}) == ()
