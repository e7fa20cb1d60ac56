"""Faults on top of faults (issue 17): each test reproduces one failure the chaos soak found, without a network.

The fleet simulation (``fleet_sim.Fleet``) runs real cart cores against the dispatcher core on a fake clock:
``take_offline`` is a network partition the cart notices (it suspends its order), ``freeze``/``thaw`` a SIGSTOP
of its agent, ``restart_agent`` a kill -9 and restart where the cart stands.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import schemas
from dispatcher.core import Config, PublishOrder
from dispatcher.journal import Journal
from dispatcher.model import lifecycle_errors

from .fleet_sim import Fleet

pytestmark = pytest.mark.unit


def cfg(**kw) -> Config:
    base = dict(site="test", speedup=10.0, settle_s=0.0, boarding_s=10.0, alighting_s=5.0, lost_skew_s=0.0)
    base.update(kw)
    return Config(**base)


def carts_serving(f: Fleet, ride_id: str) -> set[str]:
    """Every cart that was sent an order (not a cancel) for the ride."""
    return {c for c, o in f.orders_sent if o.ride_id == ride_id and not o.cancel}


def boarded_by(f: Fleet, ride_id: str) -> set[str]:
    """Carts that really stood at the ride's pickup for boarding (what the carts did, not what they reported)."""
    return f.boarded.get(ride_id, set())


def test_1_a_stranded_ride_is_still_the_same_ride_for_its_request_id():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(2.0)
    f.take_offline("cart-01")
    f.step(1.5)
    assert f.ride(ride).state == "stranded"
    again = f.request("clubhouse", "d", "r1")  # the rider's kiosk retries after a timeout
    assert isinstance(again, schemas.RideAccepted) and again.ride_id == ride, again


def test_2_a_cart_that_cannot_reach_a_charger_is_retried_with_back_off_and_queries_are_answered():
    # cart-02 is low and stands boxed in by cart-01, which sits in the way and cannot move (it is faulted).
    f = Fleet({"cart-01": "clubhouse", "cart-02": "clubhouse"}, battery={"cart-02": 0.1})
    f.carts["cart-01"].vehicle._battery = 0.0  # fault: it will not make way
    calls = {"n": 0}
    real = f.core._send_order

    def counting(*args, **kw):
        if args[1] == "charge":
            calls["n"] += 1
            raise f.core_route_error("blocked")
        return real(*args, **kw)

    from dispatcher.errors import RouteError

    f.core_route_error = RouteError
    f.core._send_order = counting
    f.step(60.0)  # one wall minute
    # Back-off 2, 4, 8, 16, 32 s (then 60): about six tries a minute, not one per tick (600).
    assert 3 <= calls["n"] <= 8, calls
    assert f.core.counters.get("charge_retries", 0) == calls["n"]
    status = f.core.fleet_snapshot()  # the dispatcher still answers
    assert {c.cart_id for c in status.carts} == {"cart-01", "cart-02"}


def test_3a_a_cart_frozen_while_boarding_keeps_its_ride_when_it_comes_back():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "boarding")
    f.freeze("cart-01")  # SIGSTOP while the rider gets in
    f.step(2.5)
    f.take_offline("cart-01", cut_off=False)  # its lease runs out
    f.step(8.0)  # 10 s in all: less than rescue_after_s
    assert f.ride(ride).state == "stranded" and f.ride(ride).cart_id is None
    assert not carts_serving(f, ride) - {"cart-01"}, "no rescue yet: the cart may come back with the rider"
    f.thaw("cart-01")  # SIGCONT: the agent suspends its order, reports, and the dispatcher confirms it
    assert f.run_until(lambda: f.done(ride), max_s=300)
    states = f.states(ride)
    assert states[-1] == "completed" and f.ride(ride).cart_id == "cart-01", states
    assert carts_serving(f, ride) == {"cart-01"}
    assert not lifecycle_errors(states), states
    assert all(i.resolved for i in f.core.incidents.values())
    assert f.core.counters.get("rides_reclaimed") == 1


def test_3b_12_a_cart_cut_off_before_the_pickup_boards_nobody_and_one_cart_serves_the_ride():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("d", "a", "r1").ride_id
    first = f.ride(ride).cart_id
    assert f.run_until(lambda: f.ride(ride).state == "to_pickup")
    f.step(1.0)
    f.take_offline(first)  # partitioned: it suspends its order
    f.step(1.5)
    assert f.ride(ride).state in ("queued", "assigned", "to_pickup") and f.ride(ride).cart_id != first
    f.step(30.0)
    assert first not in boarded_by(f, ride), "a cut-off cart must not board"
    assert f.carts[first].executor.suspended == "cut_off"
    f.bring_online(first)  # healed: its order is no longer its job and is cancelled
    assert f.run_until(lambda: f.done(ride), max_s=600)
    assert f.states(ride)[-1] == "completed"
    assert boarded_by(f, ride) == {f.ride(ride).cart_id} and first not in boarded_by(f, ride)
    assert f.carts[first].executor.status == "cancelled"
    assert not lifecycle_errors(f.states(ride))


def test_3d_the_rescue_waits_for_the_lost_cart_and_a_stranded_cart_takes_no_other_ride():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(1.0)
    f.take_offline("cart-01")
    f.step(2.0)
    f.bring_online("cart-01")  # back before rescue_after_s, with the rider aboard
    other = f.request("a", "b", "r2").ride_id
    f.step(0.5)
    assert f.ride(ride).cart_id == "cart-01" and f.ride(ride).state == "to_dropoff"
    assert f.ride(other).cart_id != "cart-01" or f.ride(ride).state != "stranded"
    assert f.run_until(lambda: f.done(ride, other), max_s=900)
    assert carts_serving(f, ride) == {"cart-01"}


def test_3e_a_restarted_agent_where_the_cart_was_lost_still_has_the_rider():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(1.0)
    f.take_offline("cart-01")
    f.step(3.0)
    f.restart_agent("cart-01")  # kill -9, restarted where it stands: no order, rider still aboard
    assert f.run_until(lambda: f.done(ride), max_s=600)
    assert f.states(ride)[-1] == "completed" and f.ride(ride).cart_id == "cart-01"
    assert carts_serving(f, ride) == {"cart-01"}


def test_4_a_report_during_the_settle_time_is_applied_even_if_the_cart_vanishes_before_it_ends(tmp_path):
    journal = Journal(tmp_path / "rides.sqlite")
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, journal=journal)
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    journal.db.close()
    journal2 = Journal(tmp_path / "rides.sqlite")
    g = Fleet({}, recovered=journal2.load(), journal=journal2, t0=f.t + 1.0, cfg=cfg(settle_s=30.0))
    g.carts = f.carts
    for core in g.carts.values():
        core._last_mono = g.t
    for cid in g.carts:
        g.bring_online(cid)
    assert g.run_until(lambda: g.carts["cart-01"].executor.stops_done >= 2, max_s=25)  # delivered while settling
    g.step(0.2)
    g.take_offline("cart-01")  # killed before the settle time is over
    g.step(35.0)
    assert g.ride(ride).state == "completed", g.states(ride)
    assert not any(o.ride_id == ride for _c, o in g.orders_sent), "the ride must not be served again"


def test_5_the_settle_end_catch_up_assigns_nothing_until_every_cart_is_replayed(tmp_path):
    journal = Journal(tmp_path / "rides.sqlite")
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, journal=journal)
    r1 = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(r1).state == "to_dropoff")
    journal.db.close()
    journal2 = Journal(tmp_path / "rides.sqlite")
    g = Fleet({}, recovered=journal2.load(), journal=journal2, t0=f.t + 1.0, cfg=cfg(settle_s=2.0))
    g.carts = f.carts
    for core in g.carts.values():
        core._last_mono = g.t
    for cid in g.carts:
        g.bring_online(cid)
    r2 = g.request("a", "b", "r2").ride_id  # queued while settling
    assert g.ride(r2).state == "queued"
    g.run_until(lambda: g.ride(r2).cart_id is not None, max_s=4.0)
    # The catch-up batch: every cart's report was acted on before the single matching round of that tick.
    batch = next(b for b in g.batches if any(isinstance(c, PublishOrder) and c.order.ride_id == r2 for c in b))
    orders = [c for c in batch if isinstance(c, PublishOrder) and c.order.ride_id == r2]
    assert len(orders) == 1
    assert len([o for _c, o in g.orders_sent if o.ride_id == r2 and not o.cancel]) == 1


def test_6_the_incident_is_resolved_when_boarding_and_to_dropoff_come_in_one_report():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(1.0)
    f.take_offline("cart-01")
    assert f.run_until(lambda: f.ride(ride).cart_id == "cart-02", max_s=40)
    rescue = f.core.orders[f.ride(ride).order_id]
    # One report from the rescue cart: the pickup stop already done (boarding is never seen on its own).
    st = f.carts["cart-02"].state_message(f.t)
    st = schemas.decode(schemas.encode(st))
    from dataclasses import replace

    jumped = replace(st, order_id=rescue.order_id, order_update_id=rescue.update_id, order_status="active",
                     mode="driving", stops_done=1, last_action="pickup")
    f.apply(f.core.cart_state(jumped, f.t))
    assert f.ride(ride).state == "to_dropoff"
    assert all(i.resolved for i in f.core.incidents.values()), f.core.incidents


def test_7_a_ride_stuck_before_its_pickup_goes_to_another_cart_and_the_operator_is_told():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, cfg=cfg(pickup_overdue_s=60.0))
    ride = f.request("d", "a", "r1").ride_id
    stuck = f.ride(ride).cart_id
    assert f.run_until(lambda: f.ride(ride).state == "to_pickup")
    f.carts[stuck].vehicle.step = lambda dt: None  # blocked (two carts in each other's way, say)
    assert f.run_until(lambda: f.ride(ride).cart_id not in (None, stuck), max_s=120)
    assert f.core.counters.get("rides_overdue", 0) >= 1
    assert any("late at the pickup" in text for _t, _l, text in f.core.notices)
    assert "queued" in f.states(ride)[3:]


def test_8_two_carts_finishing_at_one_drop_off_are_given_different_pull_off_spots():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    r1 = f.request("clubhouse", "d", "r1").ride_id
    r2 = f.request("c", "d", "r2").ride_id
    ends = []
    for r in (r1, r2):
        rec = f.core.orders[f.ride(r).order_id]
        assert rec.stops[-1]["action"] == "park", rec.stops
        ends.append(rec.waypoints[-1])
    assert math.dist(*ends) >= f.core.traffic.separation, ends


def test_9_a_restarted_dispatcher_restores_the_reservations_of_recovered_orders(tmp_path):
    journal = Journal(tmp_path / "rides.sqlite")
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, journal=journal)
    r1 = f.request("clubhouse", "d", "r1").ride_id
    r2 = f.request("c", "a", "r2").ride_id
    f.step(1.0)
    journal.db.close()
    g = Fleet({}, recovered=Journal(tmp_path / "rides.sqlite").load(), t0=f.t + 1.0, cfg=cfg(settle_s=3.0))
    table = g.core.traffic.table
    for r in (r1, r2):
        cart = f.ride(r).cart_id
        traj = table.get(cart)
        assert traj is not None and len(traj.xy) > 10, (r, cart)  # before any cart has reported


def test_10_a_rescue_stops_beside_the_stranded_cart_and_keeps_clear_of_it():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    f.record = True
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(2.0)
    f.take_offline("cart-01")
    assert f.run_until(lambda: f.ride(ride).cart_id == "cart-02", max_s=40)
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff", max_s=600)
    tracks = f.track_arrays()
    lost = np.array([f.carts["cart-01"].vehicle.x, f.carts["cart-01"].vehicle.y])
    d = np.hypot(tracks["cart-02"][1][:, 0] - lost[0], tracks["cart-02"][1][:, 1] - lost[1])
    assert d.min() >= f.core.traffic.separation, d.min()


def test_11_a_ride_given_back_to_the_queue_keeps_its_place():
    f = Fleet({"cart-01": "clubhouse"})
    old = f.request("d", "a", "r1").ride_id
    assert f.run_until(lambda: f.ride(old).state == "to_pickup")
    f.step(1.0)
    young = f.request("b", "c", "r2").ride_id  # queued: the only cart is busy
    f.step(1.0)
    f.take_offline("cart-01")
    f.step(2.0)
    assert f.ride(old).state == "queued" and f.ride(young).state == "queued"
    assert [r.ride_id for r in f.core._waiting(f.t)] == [old, young]


def test_13_a_frozen_dispatcher_re_learns_the_carts_instead_of_reassigning_their_rides():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, cfg=cfg(settle_s=1.0))
    f.step(1.5)
    ride = f.request("d", "a", "r1").ride_id
    cart = f.ride(ride).cart_id
    assert f.run_until(lambda: f.ride(ride).state == "to_pickup")
    f.apply(f.core.resumed(f.t, 6.0))  # the loop was frozen; the router dropped and re-delivered every token
    for cid in ("cart-01", "cart-02"):
        f.take_offline(cid, cut_off=False)
    for cid in ("cart-01", "cart-02"):
        f.bring_online(cid)
    f.step(5.0)
    assert f.ride(ride).cart_id == cart and "queued" not in f.states(ride)[2:]
    assert not f.core.counters.get("mass_losses")


def test_14_a_cart_stopped_short_that_drops_off_the_network_is_still_released_when_it_is_back():
    # The chaos soak: a cart with its rider aboard was stopped short (no clear route), the dispatcher lost sight of
    # it for a moment, and it was never retried again: it waited at its endless hold for good.
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(2.0)
    cart = f.core.carts[f.ride(ride).cart_id]
    rec = f.core.orders[cart.order_id]
    assert f.core.traffic.hold(cart, rec, f.t, "a test: no clear route")
    f.apply(f.core._take())
    assert rec.schedule[-1] >= 1e6  # an endless wait
    f.take_offline(cart.cart_id, cut_off=False)  # at once, only the dispatcher lost sight of it for a moment
    f.bring_online(cart.cart_id)
    assert f.run_until(lambda: f.done(ride), max_s=300), (f.states(ride), f.core.traffic.held)
    assert f.states(ride)[-1] == "completed"
    assert not lifecycle_errors(f.states(ride))


def test_15_a_stop_short_that_reaches_the_cart_late_is_reserved_where_the_cart_really_stops():
    # The head-on run in real processes on a loaded machine: the stop-short update reached a cart at full speed
    # 0.4 s after it was sent; the cart stopped beyond the reserved way, and another cart was planned through there.
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    cid = f.ride(ride).cart_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    assert f.run_until(lambda: f.carts[cid].vehicle.pose().speed > 4.5, max_s=60)
    late: list = []
    real_apply = f.apply

    def slow_network(commands):  # orders to the cart arrive 0.8 s late (8 simulated seconds: about 40 m)
        keep = [c for c in commands if isinstance(c, PublishOrder) and c.cart_id == cid]
        late.extend((f.t + 0.8, c) for c in keep)
        return real_apply([c for c in commands if c not in keep])

    f.apply = slow_network
    cart = f.core.carts[cid]
    assert f.core.traffic.hold(cart, f.core.orders[cart.order_id], f.t, "a test: no clear route")
    f.apply(f.core._take())
    while late:
        f.step(0.1)
        for due, c in [x for x in late if x[0] <= f.t]:
            late.remove((due, c))
            real_apply([c])
    f.apply = real_apply
    assert f.run_until(lambda: f.carts[cid].vehicle.pose().speed < 0.01, max_s=30)
    f.step(1.0)
    v = f.carts[cid].vehicle
    traj = f.core.traffic.table.get(cid)
    off = float(np.min(np.hypot(traj.xy[:, 0] - v.x, traj.xy[:, 1] - v.y)))
    assert off < 1.5, f"the cart stands {off:.1f} m from every point reserved for it"


def test_16_a_ride_given_away_by_a_cart_lost_on_the_path_goes_round_the_stretch_it_may_stand_on():
    # test_fleet's hung cart, on the default course at speed-up 20: the cart hung 2 s into a 900 m trip and was
    # noticed 2 s later, so the stretch where it may stand covers 220 m of the path out; the only free cart could
    # not be routed round it within a local repair's window, and the ride waited for good.
    from planner import load_course

    f = Fleet({"cart-01": "clubhouse", "cart-02": "parking"}, speedup=20.0, on_course=load_course("default"))
    ride = f.request("green-6", "tee-7", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_pickup")
    hung = f.ride(ride).cart_id
    f.step(2.0)
    f.freeze(hung)
    f.step(2.0)  # the lease runs out
    f.take_offline(hung, cut_off=False)
    stretch = f.core.traffic.table.get(hung)
    assert len(stretch.xy) > 100  # metres of path it may stand on
    assert f.run_until(lambda: f.ride(ride).cart_id not in (None, hung), max_s=10), f.states(ride)
    other = f.ride(ride).cart_id
    route = np.asarray(f.core.orders[f.core.carts[other].order_id].waypoints)
    gap = stretch.tree.query(route)[0].min()
    assert gap >= f.core.traffic.separation, f"the new route passes {gap:.1f} m from where {hung} may stand"
    assert f.run_until(lambda: f.done(ride), max_s=120)
    assert f.states(ride)[-1] == "completed" and boarded_by(f, ride) == {other}


def test_17_a_ride_whose_cart_is_stopped_short_before_the_pickup_still_has_a_deadline():
    # The head-on run in real processes: a cart on its way to a pickup was stopped short behind an idle cart that
    # could not make way, for good; the stop-short order carried no planned pickup time, so the ride's deadline
    # never came and the free cart standing at the pickup never got the ride.
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, cfg=cfg(pickup_overdue_s=60.0))
    ride = f.request("d", "a", "r1").ride_id
    stuck = f.ride(ride).cart_id
    assert f.run_until(lambda: f.ride(ride).state == "to_pickup")
    f.step(1.0)
    cart = f.core.carts[stuck]
    f.core._replan = lambda *args, **kw: False  # no clear route, ever
    assert f.core.traffic.hold(cart, f.core.orders[cart.order_id], f.t, "a test: no clear route")
    f.apply(f.core._take())
    assert f.run_until(lambda: f.ride(ride).cart_id not in (None, stuck), max_s=120), f.states(ride)
    assert f.core.counters.get("rides_overdue", 0) >= 1
    assert any("late at the pickup" in text for _t, _l, text in f.core.notices)


def test_18_a_cart_late_on_its_pull_off_is_planned_again_from_where_it_is():
    # Once the drop-off is done the ride is over and the cart is free, but it still drives that order's pull-off
    # on the schedule the others were planned around; late on it, it gets a park order fitted from where it is.
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    cid = f.ride(ride).cart_id
    assert f.run_until(lambda: f.done(ride), max_s=300)
    ex = f.carts[cid].executor
    assert ex.status == "active" and ex.order.order_id == f"{ride}.1"  # still pulling off
    vehicle = f.carts[cid].vehicle
    real_step = vehicle.step
    vehicle.step = lambda dt: None  # held up (a golfer crossing), it falls behind its schedule
    f.step(1.0)
    vehicle.step = real_step
    assert f.run_until(lambda: f.core.counters.get("late_pull_offs", 0) >= 1, max_s=10), f.carts[cid].state_message(f.t)
    park = [o for c, o in f.orders_sent if c == cid and o.order_id.startswith("park.")]
    assert park and park[-1].waypoints[-1] == pytest.approx(f.core.orders[f"{ride}.1"].waypoints[-1], abs=1.5)
    assert f.run_until(lambda: f.carts[cid].executor.status == "completed", max_s=60)


def test_19_a_cart_back_with_its_rider_is_still_on_the_ride_after_a_dispatcher_restart(tmp_path):
    # The chaos soak: a cart killed while boarding came back (restarted agent, rider aboard) and got a new order
    # for the ride; the dispatcher was killed 2 s later. The journal kept the ride on its old order's id, so the
    # restarted dispatcher took the cart for free, gave it other rides, and the rider's ride never ended.
    journal = Journal(tmp_path / "rides.sqlite")
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, journal=journal)
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(1.0)
    f.take_offline("cart-01")
    f.step(3.0)
    f.restart_agent("cart-01")  # kill -9, restarted where it stands: no order, rider still aboard
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff" and f.ride(ride).cart_id == "cart-01", max_s=30)
    order_id = f.core.carts["cart-01"].order_id
    assert order_id is not None and order_id != f"{ride}.1"
    journal.db.close()
    g = Fleet({}, recovered=Journal(tmp_path / "rides.sqlite").load(), t0=f.t + 1.0)
    assert g.core.carts["cart-01"].ride_id == ride and g.core.carts["cart-01"].order_id == order_id
    assert not g.core._available(g.core.carts["cart-01"], g.core._stranded_carts())
