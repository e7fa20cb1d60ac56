"""The operators' controls (issue 12), driven through the dispatcher core's api/ops/command handler with real cart
cores on a fake clock (tests/unit/fleet_sim.py): out of service, recall, pause, charge, cart-path-only, closed
areas, refusals, and their survival of a dispatcher restart on the journal.

The small course: a 3 m cart-path loop round a pond (north path y ~ 100 m, south path y ~ 20 m, west x ~ 11 m,
east x ~ 188 m), rough everywhere else; places a, b, clubhouse on the south path, c, d on the north path.
"""

from __future__ import annotations

import numpy as np
import pytest

import schemas
from dispatcher.journal import Journal
from planner.zones import covers

from .fleet_sim import Fleet, recovered_from

pytestmark = pytest.mark.unit

NORTH_MIDDLE = ((60.0, 90.0), (140.0, 90.0), (140.0, 112.0), (60.0, 112.0))  # the middle of the north path


def orders_of(f: Fleet, cart_id: str) -> list[schemas.Order]:
    return [o for c, o in f.orders_sent if c == cart_id and not o.cancel]


def terrain_names(f: Fleet, xy: np.ndarray) -> set[str]:
    rows, cols = f.course.xy_to_cell(xy[:, 0], xy[:, 1])
    names = {t.id: t.name for t in f.course.terrains}
    return {names[int(v)] for v in f.course.terrain[rows, cols]}


def test_a_cart_out_of_service_parks_takes_no_ride_and_comes_back():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    res = f.ops("out_of_service", cart_id="cart-01", reason="flat tyre")
    assert isinstance(res, schemas.OpsResult), res
    assert res.controls.out_of_service == ("cart-01",) and "parks" in res.text
    f.step(1.0)
    ride = f.request("clubhouse", "a", "r1").ride_id  # cart-01 stands at the clubhouse: nearest, but out
    assert f.run_until(lambda: f.done(ride), 900)
    assert f.ride(ride).state == "completed" and f.core.rides[ride].history
    assert not any(o.ride_id == ride for o in orders_of(f, "cart-01"))
    assert any(o.stops and o.stops[-1].action == "park" for o in orders_of(f, "cart-01")), "it was not parked"
    status = f.core.fleet_snapshot()
    assert [c.in_service for c in status.carts] == [False, True]
    assert isinstance(f.ops("in_service", cart_id="cart-01"), schemas.OpsResult)
    f.step(1.0)
    assert f.core._available(f.core.carts["cart-01"])


def test_a_cart_taken_out_before_the_pickup_hands_its_ride_to_another_cart_which_keeps_its_place():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "d"})
    ride = f.request("b", "c", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_pickup")
    first = f.ride(ride).cart_id
    res = f.ops("out_of_service", cart_id=first)
    assert "goes to another cart" in res.text, res.text
    assert f.run_until(lambda: f.done(ride), 900)
    assert f.ride(ride).state == "completed"
    assert first not in f.boarded.get(ride, set()), "the cart taken out still boarded the rider"
    assert f.boarded[ride], "nobody picked the rider up"


def test_a_cart_taken_out_with_the_rider_aboard_delivers_first_then_parks():
    f = Fleet({"cart-01": "clubhouse"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    res = f.ops("out_of_service", cart_id="cart-01", reason="end of shift")
    assert "delivers" in res.text
    assert f.run_until(lambda: f.done(ride), 900)
    assert f.ride(ride).state == "completed"
    assert f.run_until(lambda: f.core.carts["cart-01"].task is None and any(
        o.stops and o.stops[-1].action == "park" and o.ride_id is None for o in orders_of(f, "cart-01")), 300)
    nxt = f.request("d", "a", "r2").ride_id
    f.step(20.0)
    assert f.ride(nxt).state == "queued", "a cart out of service was given a ride"


def test_pause_refuses_new_rides_keeps_waiting_ones_and_resume_serves_them():
    f = Fleet({"cart-01": "clubhouse"})
    busy = f.request("clubhouse", "d", "r1").ride_id
    waiting = f.request("a", "b", "r2").ride_id  # queued behind busy: the only cart is taken
    assert f.ride(waiting).state == "queued"
    res = f.ops("pause", reason="lightning")
    assert isinstance(res, schemas.OpsResult) and res.controls.paused
    refused = f.request("c", "d", "r3")
    assert isinstance(refused, schemas.RideRejected) and refused.code == "unavailable"
    assert "lightning" in refused.message
    assert f.run_until(lambda: f.done(busy), 900), "a ride under way must go on while paused"
    f.step(30.0)
    assert f.ride(waiting).state == "queued", "a waiting ride was assigned while paused"
    summary = next(c.message for c in f.apply(f.core.fleet_summary(schemas.FleetSummaryQuery(), "t", f.t))
                   if getattr(c, "token", None) == "t")
    assert summary.paused and "lightning" in summary.notice
    f.ops("resume")
    assert f.run_until(lambda: f.done(waiting), 900)
    assert f.ride(waiting).state == "completed"


def test_recall_sends_the_fleet_to_the_barn_after_the_ride_under_way_and_resume_brings_it_back():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c", "cart-03": "d"})
    ride = f.request("clubhouse", "b", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    res = f.ops("recall", reason="end of day")
    assert res.controls.recalled and res.controls.paused and len(res.controls.out_of_service) == 3
    assert f.run_until(lambda: f.done(ride), 900) and f.ride(ride).state == "completed"
    barn = {"charger-1", "charger-2"}
    def at_barn() -> bool:
        return all(c.task in (None, "park") and c.state.mode in ("idle", "charging", "waiting")
                   and np.hypot(c.xy[0] - 100.5, c.xy[1] - 15.5) < 40.0 for c in f.core.carts.values())

    assert f.run_until(at_barn, 900), {c.cart_id: (c.task, c.xy) for c in f.core.carts.values()}
    charged = {o.cart_id for o in f.core.orders.values() if o.kind == "charge" and o.charger in barn}
    assert len(charged) == 2, f"two carts should have gone to the two chargers: {charged}"
    assert isinstance(f.request("a", "b", "r2"), schemas.RideRejected)
    res = f.ops("resume")
    assert not res.controls.out_of_service and not res.controls.paused
    ride2 = f.request("a", "b", "r3").ride_id
    assert f.run_until(lambda: f.done(ride2), 900)


def test_charge_sends_a_free_cart_to_a_charger_and_a_busy_one_after_its_ride():
    f = Fleet({"cart-01": "c", "cart-02": "d"})
    res = f.ops("charge", cart_id="cart-01")
    assert "charger" in res.text, res.text
    assert f.core.carts["cart-01"].task == "charge"
    ride = f.request("d", "a", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    res = f.ops("charge", cart_id="cart-02")
    assert "after" in res.text
    assert f.run_until(lambda: f.done(ride), 900)
    assert f.run_until(lambda: f.core.carts["cart-02"].task == "charge", 120)


def test_cart_path_only_leads_a_cart_off_the_rough_and_keeps_every_route_on_the_paths():
    f = Fleet({"cart-01": (30.0, 60.0), "cart-02": "d"})  # cart-01 stands on the rough west of the pond
    rough_route = f.request("c", "clubhouse", "r0").ride_id  # a straight line across the rough is cheaper...
    assert f.run_until(lambda: f.done(rough_route), 900)
    res = f.ops("cart_path_only", on=True, reason="wet course")
    assert res.controls.cart_path_only, res
    assert f.run_until(lambda: "rough" not in terrain_names(f, np.array([f.core.carts["cart-01"].xy])), 300), \
        "the cart on the rough was not led onto a path"
    ride = f.request("e", "b", "r1").ride_id
    assert f.run_until(lambda: f.done(ride), 900)
    order = next(o for o in orders_of(f, f.ride(ride).cart_id) if o.ride_id == ride)
    # the cart's centre keeps to paved cells over the whole route
    assert terrain_names(f, np.asarray(order.waypoints)) <= {"cart_path"}, terrain_names(f, np.asarray(order.waypoints))
    assert not f.ops("cart_path_only", on=False).controls.cart_path_only
    assert not f.planner.restricted


def test_a_closed_area_is_kept_out_of_every_route_and_a_cart_inside_is_led_out():
    f = Fleet({"cart-01": (100.0, 100.0), "cart-02": "a"})  # cart-01 stands in the middle of the north path
    res = f.ops("close_area", polygon=NORTH_MIDDLE, name="path repair", reason="resurfacing")
    assert isinstance(res, schemas.OpsResult) and res.area_id == "area-1", res
    assert res.controls.areas[0].kind == "closed"
    poly = np.array(NORTH_MIDDLE)
    assert f.run_until(lambda: not covers([f.core.carts["cart-01"].xy], poly, 1.0)[0], 300), "not led out"
    ride = f.request("c", "d", "r1").ride_id  # along the north path: now round the pond instead
    assert f.run_until(lambda: f.done(ride), 1200)
    order = next(o for o in f.orders_sent if o[1].ride_id == ride)[1]
    wp = np.asarray(order.waypoints)
    assert not covers(wp, poly, 0.6).any(), "a route entered the closed area"
    assert wp[:, 1].min() < 30.0, "the route should go round by the south path"
    near = f.request((100.0, 100.0), "a", "r2")  # inside, 11 m from open ground: served there, the rider told
    assert isinstance(near, schemas.RideAccepted) and not covers([near.pickup_xy], poly, 0.6)[0], near
    assert f.run_until(lambda: f.done(near.ride_id), 900)
    res = f.ops("lift_area", area_id="area-1")
    assert not res.controls.areas and not f.planner.restricted
    wide = ((60.0, 60.0), (140.0, 60.0), (140.0, 119.5), (60.0, 119.5))  # down to the pond: 40 m to open ground
    assert f.ops("close_area", polygon=wide, name="works").area_id == "area-2"
    inside = f.request((100.0, 100.0), "a", "r3")
    assert isinstance(inside, schemas.RideRejected) and inside.code == "unreachable", inside
    assert "area-2 (works) is closed" in inside.message


def test_a_closed_area_that_would_strand_a_rider_is_refused_and_nothing_changes():
    f = Fleet({"cart-01": "clubhouse"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    big = ((150.0, 60.0), (200.0, 60.0), (200.0, 119.5), (150.0, 119.5))  # d and the east path above y 60
    res = f.ops("close_area", polygon=big)
    assert isinstance(res, schemas.RideRejected) and res.code == "refused", res
    assert ride in res.message and "rider aboard" in res.message
    assert not f.planner.restricted and not f.core.controls.areas
    assert f.run_until(lambda: f.done(ride), 900) and f.ride(ride).state == "completed"


def test_bad_commands_are_refused_with_the_reason():
    f = Fleet({"cart-01": "clubhouse"})
    res = f.ops("out_of_service", cart_id="cart-99")
    assert isinstance(res, schemas.RideRejected) and res.code == "unknown_cart" and "cart-01" in res.message
    off = ((5000.0, 5000.0), (5010.0, 5000.0), (5010.0, 5010.0))
    res = f.ops("close_area", polygon=off)
    assert res.code == "bad_request" and "off course" in res.message
    flat = ((10.0, 10.0), (20.0, 20.0), (30.0, 30.0))
    assert "less than" in f.ops("slow_zone", polygon=flat, max_mps=2.0).message
    assert f.ops("lift_area", area_id="area-7").code == "refused"
    assert f.core.counters["ops_refused"] == 4


def test_controls_survive_a_dispatcher_restart(tmp_path):
    db = tmp_path / "rides.sqlite"
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, journal=Journal(db))
    f.ops("close_area", polygon=NORTH_MIDDLE, reason="repair")
    f.ops("out_of_service", cart_id="cart-02")
    f.ops("pause", reason="frost")
    f.journal.close()
    g = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, journal=Journal(db), recovered=recovered_from(Journal(db)))
    c = g.core.controls.message()
    assert c.paused and c.pause_reason == "frost" and c.out_of_service == ("cart-02",)
    assert [a.area_id for a in c.areas] == ["area-1"] and g.planner.restricted
    assert isinstance(g.request("a", "b", "r1"), schemas.RideRejected)
    g.ops("resume")
    ride = g.request("c", "d", "r2").ride_id
    assert g.run_until(lambda: g.done(ride), 1200)
    order = next(o for o in g.orders_sent if o[1].ride_id == ride)[1]
    assert not covers(np.asarray(order.waypoints), np.array(NORTH_MIDDLE), 0.6).any()
    assert g.ride(ride).cart_id is None or g.ride(ride).cart_id == "cart-01"
    # a new area after the restart does not reuse an id
    assert g.ops("close_area", polygon=((20.0, 15.0), (30.0, 15.0), (30.0, 25.0), (20.0, 25.0))).area_id == "area-2"


def test_a_slow_zone_caps_the_speed_inside_and_the_route_is_timed_with_it():
    f = Fleet({"cart-01": "a"})
    zone = ((60.0, 10.0), (140.0, 10.0), (140.0, 30.0), (60.0, 30.0))  # the south path's middle
    res = f.ops("slow_zone", polygon=zone, max_mps=2.0, name="clubhouse")
    assert isinstance(res, schemas.OpsResult) and res.area_id == "area-1", res
    ride = f.request("a", "b", "r1").ride_id  # 160 m along the south path, through the zone
    inside, outside, late = [], [], []
    poly = np.array(zone)
    while not f.done(ride) and f.t < 1.0e9 + 600:
        f.step(0.1)
        v = f.carts["cart-01"].vehicle
        (inside if covers([(v.x, v.y)], poly)[0] else outside).append(v.speed)
        late.append(f.carts["cart-01"].state_message(f.t).late_s)
    assert f.ride(ride).state == "completed"
    assert len(inside) >= 35 and max(inside) <= 2.0 + 1e-6, max(inside)  # 80 m at 2 m/s: 40 samples 1 s apart
    assert max(outside) > 4.0, "the cart never drove fast outside the zone: the test shows nothing"
    order = next(o for _c, o in f.orders_sent if o.ride_id == ride)
    assert order.speed_caps and all(cap == 2.0 for _a, _b, cap in order.speed_caps)
    assert max(late) < 2.0, f"the cart ran {max(late):.1f} s behind its schedule: it was timed without the zone"
    assert not f.ops("lift_area", area_id="area-1").controls.areas


def test_the_planners_tables_are_the_courses_own_when_a_restart_restores_restrictions():
    # A restarted dispatcher applies the journal's closed area before its planner's warm-up: the tables (landmarks)
    # must still be built on the course's own grid, and the restricted grid in force borrows them.
    from dispatcher.routes import RoutePlanner
    from planner.restrictions import restrictions

    from .fleet_sim import course

    rp = RoutePlanner(course(), method="exact")
    rp.use_grid(rp.restricted_grid(*restrictions(rp.course, False, (np.array(NORTH_MIDDLE),))))
    rp.prepare(landmarks=2, places=False, code=False)
    assert rp.base.grid.landmarks is not None, "the landmarks were built on the restricted grid"
    assert rp.grid.grid.landmarks is rp.base.grid.landmarks
    rp.use_grid(rp.base)  # lifted: the course's grid has its tables
    assert rp.grid.grid.landmarks is not None
