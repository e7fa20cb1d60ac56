"""The dispatcher's state machine, driven without a network: lifecycle, assignment, queueing, cancels, losses,
rescue, battery, idempotency and recovery from a journal written by a process that was killed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import schemas
from dispatcher.assignment import match
from dispatcher.core import Config, Persist, PublishEvent, PublishOrder, Reply
from dispatcher.journal import Journal
from dispatcher.model import lifecycle_errors

from .fleet_sim import Fleet

FULL = ["requested", "queued", "assigned", "to_pickup", "boarding", "to_dropoff", "completed"]


def assert_lifecycle(states):
    assert not lifecycle_errors(states), (lifecycle_errors(states), states)


def test_lifecycle_checker_catches_illegal_sequences():
    assert lifecycle_errors(FULL) == []
    assert lifecycle_errors(["requested", "queued", "completed"]) == ["illegal transition queued -> completed"]
    assert lifecycle_errors(["queued"])


def test_a_ride_goes_through_its_whole_lifecycle():
    f = Fleet({"cart-01": "clubhouse"})
    acc = f.request("a", "d", "r1")
    assert isinstance(acc, schemas.RideAccepted) and acc.state == "assigned" and acc.cart_id == "cart-01"
    assert acc.eta_s is not None and acc.eta_s > 0
    assert f.run_until(lambda: f.done(acc.ride_id))
    assert f.states(acc.ride_id) == FULL
    assert [e.event_index for e in f.events[acc.ride_id]] == list(range(len(FULL)))
    ride = f.ride(acc.ride_id)
    assert ride.cart_id == "cart-01"
    assert f.core.carts["cart-01"].task is None  # free again
    cart = f.carts["cart-01"].vehicle
    assert np.hypot(cart.x - ride.dropoff_xy[0], cart.y - ride.dropoff_xy[1]) < 1.0


def test_every_published_event_and_reply_is_journaled_in_the_same_batch():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    r1 = f.request("a", "d", "r1").ride_id
    r2 = f.request("b", "c", "r2").ride_id
    f.run_until(lambda: f.done(r1, r2))
    for batch in f.batches:
        persisted = {c.key for c in batch if isinstance(c, Persist) and c.table == "ride"}
        for c in batch:
            if isinstance(c, PublishEvent):
                assert c.event.ride_id in persisted
            if isinstance(c, Reply) and isinstance(c.message, schemas.RideAccepted) and c.message.state == "queued":
                assert c.message.ride_id in persisted


def test_assignment_uses_travel_time_not_straight_line_distance():
    # cart-near is 30 m from the pickup as the crow flies, but across the pond; cart-far is farther on the path.
    f = Fleet({"cart-near": (100.5, 82.5), "cart-far": (60.5, 20.5)})
    pickup = (100.5, 21.5)  # on the south path; cart-near sits on the north shore of the pond
    acc = f.request(pickup, "b", "r1")
    assert acc.cart_id == "cart-far"


def test_waiting_rides_are_matched_together_not_greedily():
    # Greedy by ride order would give ride 1 the cart nearest it, leaving ride 2 a very long trip.
    times = np.array([[10.0, 12.0], [11.0, 100.0]])
    pairs = match(times, ages_s=np.array([5.0, 4.0]))
    assert pairs == [(0, 1), (1, 0)]  # total 23 instead of 110


def _brute(times, ages, starve):
    import itertools

    rank = np.argsort(np.argsort(-ages, kind="stable"), kind="stable")
    best = np.inf
    n, m = times.shape
    k = min(n, m)
    for rides in itertools.combinations(range(n), k):
        for carts in itertools.permutations(range(m), k):
            total = 0.0
            for r, c in zip(rides, carts, strict=True):
                t = times[r, c]
                total += (t if np.isfinite(t) else 1e9) + 1e-6 * rank[r] - (1e6 if ages[r] > starve and np.isfinite(t) else 0)
            best = min(best, total)
    return best


@given(st.integers(1, 4), st.integers(1, 4), st.integers(0, 2**31))
def test_matching_equals_brute_force(n, m, seed):
    rng = np.random.default_rng(seed)
    times = rng.uniform(1, 300, size=(n, m)).round(0)  # rounded: ties happen
    times[rng.random((n, m)) < 0.15] = np.inf
    ages = rng.uniform(0, 900, size=n)
    pairs = match(times, ages, starve_after_s=600.0)
    rank = np.argsort(np.argsort(-ages, kind="stable"), kind="stable")
    got = sum(times[r, c] + 1e-6 * rank[r] - (1e6 if ages[r] > 600 else 0) for r, c in pairs)
    # Unreachable pairs are dropped from the result; count them as the brute force does.
    k = min(n, m)
    got += 1e9 * (k - len(pairs)) if len(pairs) < k else 0.0
    assert len({r for r, _ in pairs}) == len(pairs) and len({c for _, c in pairs}) == len(pairs)
    assert all(np.isfinite(times[r, c]) for r, c in pairs)
    assert got <= _brute(times, ages, 600.0) + 1e-3  # the brute force is the minimum: equal, within rounding


@given(st.integers(1, 6), st.booleans(), st.integers(0, 2**31))
def test_one_ride_or_one_cart_is_matched_as_linear_sum_assignment_matches_it(n, one_ride, seed):
    """A single row or column is matched without scipy (its import would delay the first route after a start):
    the same pair as scipy's linear_sum_assignment, ties (rounded times) and unreachable carts included."""
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(seed)
    shape = (1, n) if one_ride else (n, 1)
    times = rng.uniform(1, 5, size=shape).round(0)
    times[rng.random(shape) < 0.2] = np.inf
    ages = rng.uniform(0, 900, size=shape[0]).round(-2)
    rank = np.argsort(np.argsort(-ages, kind="stable"), kind="stable")
    cost = np.where(np.isfinite(times), times, 1e9) + 1e-6 * rank[:, None] - 1e6 * (ages > 600)[:, None] * np.isfinite(times)
    rows, cols = linear_sum_assignment(cost)
    expected = sorted((int(r), int(c)) for r, c in zip(rows, cols, strict=True) if np.isfinite(times[r, c]))
    assert match(times, ages, starve_after_s=600.0) == expected


def test_rides_queue_when_no_cart_is_free_and_are_served_oldest_first():
    f = Fleet({"cart-01": "clubhouse"})
    first = f.request("a", "b", "r1")
    second = f.request("c", "d", "r2")
    third = f.request("c", "d", "r3")
    assert first.state == "assigned"
    assert second.state == "queued" and second.queue_position == 0
    assert third.state == "queued" and third.queue_position == 1
    assert f.run_until(lambda: f.ride(second.ride_id).state == "assigned")
    assert f.ride(third.ride_id).state == "queued"  # same pickup, same cost: the older one went first
    assert f.run_until(lambda: f.done(first.ride_id, second.ride_id, third.ride_id), max_s=1200)
    for rid in (first.ride_id, second.ride_id, third.ride_id):
        assert f.states(rid)[-1] == "completed"


def test_repeated_request_returns_the_same_ride():
    f = Fleet({"cart-01": "clubhouse"})
    a = f.request("a", "d", "same-id")
    b = f.request("a", "d", "same-id")
    assert a.ride_id == b.ride_id and len(f.core.rides) == 1
    other = f.request("b", "c", "same-id")
    assert isinstance(other, schemas.RideRejected) and other.code == "duplicate_request"
    assert len(f.core.rides) == 1


@pytest.mark.parametrize(("pickup", "dropoff", "code", "text"), [
    ("tee-99", "a", "invalid_location", "no place 'tee-99'"),
    ("clubhous", "a", "invalid_location", "did you mean clubhouse"),
    ((5000.0, 5.0), "a", "invalid_location", "outside the course"),
    ("a", "a", "invalid_location", "same place"),
])
def test_bad_locations_are_rejected_with_a_helpful_message(pickup, dropoff, code, text):
    f = Fleet({"cart-01": "clubhouse"})
    reply = f.request(pickup, dropoff, "r1")
    assert isinstance(reply, schemas.RideRejected) and reply.code == code and text in reply.message
    assert not f.core.rides
    if pickup == "clubhous":
        assert reply.suggestions[0] == "clubhouse"


def test_unreachable_dropoff_is_rejected():
    f = Fleet({"cart-01": "clubhouse"})
    reply = f.request("a", (100.5, 60.5), "r1")  # the island in the pond
    assert isinstance(reply, schemas.RideRejected) and reply.code == "unreachable"
    assert "no cart path reaches" in reply.message
    snapped = f.request("a", (70.5, 78.5), "r2")  # in the pond, 1.5 m from the north shore path: snapped there
    assert isinstance(snapped, schemas.RideAccepted)


def test_cancel_before_boarding_sends_the_cart_off_the_path_and_frees_it():
    f = Fleet({"cart-01": "clubhouse"})
    ride = f.request("d", "a", "r1").ride_id
    f.run_until(lambda: f.ride(ride).state == "to_pickup")
    reply = f.cancel(ride)
    assert reply.ok and reply.message.state == "cancelled"
    last_cart, last_order = f.orders_sent[-1]
    # Not a bare cancel (it would stop on the path, in everyone's way): a park order to a spot off the path.
    assert last_cart == "cart-01" and not last_order.cancel and last_order.ride_id is None
    assert last_order.stops[-1].action == "park"
    assert f.core.carts["cart-01"].task == "park" and f.core._available(f.core.carts["cart-01"])
    assert f.run_until(lambda: f.carts["cart-01"].executor.status == "completed", max_s=60)
    end = f.carts["cart-01"].vehicle
    assert f.core.traffic.pull_offs.ok[f.course.xy_to_cell(end.x, end.y)]  # it waits off the path
    assert f.core.carts["cart-01"].task is None
    assert f.states(ride)[-1] == "cancelled"
    assert f.cancel(ride).message.state == "cancelled"  # cancelling again is harmless


def test_cancel_where_no_spot_off_the_path_is_near_stops_the_cart():
    f = Fleet({"cart-01": "clubhouse"})
    ride = f.request("d", "a", "r1").ride_id
    f.run_until(lambda: f.ride(ride).state == "to_pickup")
    f.core.traffic.pull_offs.ok[:] = False  # nowhere to pull off
    f.core.traffic.pull_offs._cache.clear()
    assert f.cancel(ride).ok
    last_cart, last_order = f.orders_sent[-1]
    assert last_cart == "cart-01" and last_order.cancel
    f.run_until(lambda: f.carts["cart-01"].vehicle.speed == 0.0, max_s=30)
    assert f.carts["cart-01"].executor.status == "cancelled" and f.core.carts["cart-01"].task is None


def test_only_the_rider_or_an_operator_can_cancel_a_ride():
    f = Fleet({"cart-01": "clubhouse"})
    ride = f.request("d", "a", "r1", secret="the-riders-own-secret").ride_id
    for wrong in ("someone-elses-secret", None):
        f.secrets.pop(ride, None)
        reply = f.cancel(ride, secret=wrong)
        assert not reply.ok and reply.message.code == "not_cancellable" and "secret" in reply.message.message
        assert f.ride(ride).state != "cancelled"
    # The same request id with another secret is not the same ride; with the same one it is.
    other = f.request("d", "a", "r1", secret="someone-elses-secret")
    assert isinstance(other, schemas.RideRejected) and other.code == "duplicate_request"
    assert f.request("d", "a", "r1", secret="the-riders-own-secret").ride_id == ride
    assert f.cancel(ride, secret="the-riders-own-secret").message.state == "cancelled"
    # A ride requested without a secret (a 1.0 client) can be cancelled by an operator only.
    token = object()
    f.apply(f.core.request(schemas.RideRequest(request_id="old", pickup=schemas.Location(place="d"),
                                               dropoff=schemas.Location(place="a")), token, f.t))
    unowned = f.core.by_request["old"]
    assert not f.cancel(unowned).ok
    assert f.cancel(unowned, operator=True).message.state == "cancelled"
    # The journal keeps a hash of the secret, never the secret itself.
    assert "the-riders-own-secret" not in str(f.core.rides[ride].to_json())


def test_cancel_after_boarding_is_refused():
    f = Fleet({"cart-01": "clubhouse"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state in ("boarding", "to_dropoff"))
    reply = f.cancel(ride)
    assert not reply.ok and reply.message.code == "not_cancellable" and "aboard" in reply.message.message
    unknown = f.cancel("ride-999999")
    assert not unknown.ok and unknown.message.code == "unknown_ride"


def test_cart_lost_before_pickup_gives_the_ride_to_another_cart_and_not_back():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("a", "b", "r1").ride_id
    first = f.ride(ride).cart_id
    other = "cart-02" if first == "cart-01" else "cart-01"
    f.run_until(lambda: f.ride(ride).state == "to_pickup")
    f.take_offline(first)
    assert f.run_until(lambda: f.ride(ride).cart_id == other, max_s=10)
    states = f.states(ride)
    assert "queued" in states[3:] and states.count("assigned") == 2
    # The lost cart comes back still running the old order: it is told to stop, and gets no ride.
    f.step(2.0)
    f.bring_online(first)
    f.step(0.5)
    cancels = [o for c, o in f.orders_sent if c == first and o.cancel]
    assert cancels, "the returning cart was not told to stop its old order"
    assert f.run_until(lambda: f.done(ride), max_s=900)
    assert f.ride(ride).cart_id == other and f.states(ride)[-1] == "completed"
    assert f.core.carts[first].task is None and f.core._available(f.core.carts[first])
    assert_lifecycle(f.states(ride))


def test_cart_lost_with_a_rider_aboard_raises_an_incident_and_sends_a_rescue():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.ride(ride).cart_id == "cart-01"
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.step(3.0)
    lost = f.carts["cart-01"].vehicle
    where = (lost.x, lost.y)
    f.take_offline("cart-01")
    lost.hold()  # it really broke down
    f.step(1.5)
    assert f.ride(ride).state in ("stranded", "assigned", "to_pickup")
    incident = next(iter(f.core.incidents.values()))
    assert incident.kind == "stranded_rider" and incident.cart_id == "cart-01" and not incident.resolved
    status = f.core.fleet_snapshot()
    assert status.incidents and status.incidents[0].cart_id == "cart-01"
    # cart-01 has rescue_after_s to come back with the rider before a rescue is sent; it does not.
    f.step(f.core.cfg.rescue_after_s - 3.0)
    assert f.ride(ride).state == "stranded" and f.ride(ride).cart_id is None
    assert not f.core._available(f.core.carts["cart-01"])
    assert f.run_until(lambda: f.ride(ride).cart_id == "cart-02", max_s=10)
    assert f.run_until(lambda: f.done(ride), max_s=900)
    states = f.states(ride)
    assert states[-1] == "completed" and "stranded" in states
    assert_lifecycle(states)
    assert f.core.incidents[incident.incident_id].resolved
    # The rescue stopped beside cart-01's last reported pose, clear of it (the rider walks a few metres).
    pickup = f.ride(ride).rescue_xy
    gap = np.hypot(pickup[0] - where[0], pickup[1] - where[1])
    assert f.core.traffic.separation <= gap < 15.0, gap


def test_mass_loss_waits_for_the_grace_period_before_reassigning():
    cfg = Config(site="test", speedup=10.0, settle_s=0.0, grace_s=5.0, boarding_s=10.0, alighting_s=5.0)
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c", "cart-03": "d", "cart-04": "e"}, cfg=cfg)
    rides = [f.request(p, q, f"r{i}").ride_id for i, (p, q) in enumerate([("a", "b"), ("f", "c"), ("b", "e")])]
    assert f.run_until(lambda: all(f.ride(r).cart_id for r in rides), max_s=30)
    f.step(1.0)
    assigned = {r: f.ride(r).cart_id for r in rides}
    for cid in ("cart-01", "cart-02", "cart-03"):
        f.take_offline(cid)  # the router went away
    f.step(3.0)
    assert {r: f.ride(r).cart_id for r in rides} == assigned  # nothing reassigned during the grace period
    assert f.core.counters.get("mass_losses") == 1
    for cid in ("cart-01", "cart-02", "cart-03"):
        f.bring_online(cid)
    f.step(5.0)
    assert {r: f.ride(r).cart_id for r in rides} == assigned
    assert f.run_until(lambda: f.done(*rides), max_s=900)
    for r in rides:
        assert "queued" not in f.states(r)[2:]


def test_low_battery_cart_is_not_assigned_and_goes_to_charge():
    f = Fleet({"cart-low": "clubhouse", "cart-ok": "d"}, battery={"cart-low": 0.1})
    f.step(0.2)
    charge = [o for c, o in f.orders_sent if c == "cart-low"]
    assert charge and charge[0].stops[-1].action == "charge"
    acc = f.request("a", "b", "r1")
    assert acc.cart_id == "cart-ok"  # cart-low is nearer but below its reserve
    assert f.run_until(lambda: f.carts["cart-low"].executor.mode == "charging", max_s=120)
    assert f.run_until(lambda: f.core.carts["cart-low"].task is None, max_s=3000, dt=1.0)
    assert f.carts["cart-low"].vehicle.battery >= 0.94  # charged to 95% (then a little idle drain)


def test_reports_from_a_cart_without_a_token_are_not_trusted():
    f = Fleet({"cart-01": "clubhouse"}, start_online=False)
    st = f.carts["cart-01"].state_message(f.t)
    f.apply(f.core.cart_state(st, f.t))
    assert f.core.counters.get("untrusted_reports") == 1
    assert isinstance(f.request("a", "b", "r1"), schemas.RideAccepted)
    assert f.ride("ride-000001").state == "queued"  # no trusted cart


def test_bad_request_is_answered_with_bad_request():
    f = Fleet({"cart-01": "clubhouse"})
    token = object()
    cmds = f.core.bad_request(token, "not msgpack", f.t)
    reply = next(c for c in cmds if isinstance(c, Reply))
    assert not reply.ok and reply.message.code == "bad_request" and reply.message.request_id is None
    assert f.core.counters["bad_messages"] == 1
    # what could still be read of the refused payload is echoed
    cmds = f.core.bad_request(token, "dropoff: is required", f.t, request_id="kiosk-1-0002", ride_id="ride-9")
    reply = next(c for c in cmds if isinstance(c, Reply))
    assert (reply.message.request_id, reply.message.ride_id) == ("kiosk-1-0002", "ride-9")


def _answer(f: Fleet, cmds: list) -> schemas.Message:
    f.apply(cmds)
    return next(c.message for c in cmds if isinstance(c, Reply))


def test_a_rides_status_is_shown_only_with_its_secret_or_to_an_operator():
    f = Fleet({"cart-01": "clubhouse"})
    ride = f.request("d", "a", "r1", secret="the-riders-own-secret").ride_id

    def status(secret=None, operator=False):
        return _answer(f, f.core.ride_status(schemas.RideStatusQuery(ride_id=ride, secret=secret), object(), f.t,
                                             operator=operator))

    for wrong in (None, "someone-elses-secret"):
        refused = status(wrong)
        assert isinstance(refused, schemas.RideRejected) and refused.code == "unknown_ride", refused
        assert refused.ride_id == ride and "secret" in refused.message
    assert f.core.counters["status_refused"] == 2
    mine = status("the-riders-own-secret")
    assert isinstance(mine, schemas.RideStatus) and mine.pickup == schemas.Location(place="d")
    assert isinstance(status(operator=True), schemas.RideStatus)
    # a ride requested without a secret (a 1.0 client) has no owner: its status is open, as in 1.0
    token = object()
    f.apply(f.core.request(schemas.RideRequest(request_id="old", pickup=schemas.Location(place="d"),
                                               dropoff=schemas.Location(place="a")), token, f.t))
    old = f.core.by_request["old"]
    assert isinstance(_answer(f, f.core.ride_status(schemas.RideStatusQuery(ride_id=old), object(), f.t)),
                      schemas.RideStatus)


def test_the_fleet_summary_gives_counts_and_an_eta_but_no_cart():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "b"})

    def summary(pickup=None):
        return _answer(f, f.core.fleet_summary(schemas.FleetSummaryQuery(pickup=pickup), object(), f.t))

    s0 = summary(schemas.Location(place="a"))
    assert (s0.carts_online, s0.carts_available, s0.rides_open, s0.rides_waiting) == (2, 2, 0, 0)
    # the nearest free cart (cart-01 at the clubhouse, 80 m of path from a) sets the ETA
    assert s0.pickup_eta_s == pytest.approx(f.planner.travel_times_to(f.planner.grid.cell_of("a"), [
        f.planner.grid.cell_of("clubhouse")])[0])
    assert summary().pickup_eta_s is None and s0.settling_s == 0.0
    wire = schemas.encode(s0)
    assert b"cart-01" not in wire and b"cart-02" not in wire  # no cart ids, no positions
    assert set(s0.to_wire()) == {"v", "type", "ts", "seq", "sender", "carts_online", "carts_available", "rides_open",
                                 "rides_waiting", "pickup_eta_s", "settling_s", "paused", "notice"}
    f.request("clubhouse", "a", "r1")
    f.request("b", "c", "r2")
    f.request("c", "d", "r3")  # two carts: one ride waits
    busy = summary(schemas.Location(place="a"))
    assert (busy.carts_available, busy.rides_open, busy.rides_waiting, busy.pickup_eta_s) == (0, 3, 1, None)
    bad = summary(schemas.Location(place="clubhous"))
    assert isinstance(bad, schemas.RideRejected) and bad.code == "invalid_location"
    assert bad.suggestions[0] == "clubhouse"


def test_how_long_the_dispatcher_still_settles_is_told():
    f = Fleet({"cart-01": "clubhouse"}, cfg=Config(site="test", speedup=10.0, settle_s=3.0))
    s = _answer(f, f.core.fleet_summary(schemas.FleetSummaryQuery(), object(), f.t + 1.0))
    assert s.settling_s == pytest.approx(2.0)
    assert f.core.fleet_snapshot(now=f.t + 1.0).settling_s == pytest.approx(2.0)
    assert f.core.settling_s(f.t + 5.0) == 0.0


def test_recovery_from_a_journal_left_by_a_killed_dispatcher(tmp_path):
    journal = Journal(tmp_path / "rides.sqlite")
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, journal=journal)
    r1 = f.request("a", "d", "r1").ride_id
    r2 = f.request("b", "c", "r2").ride_id
    r3 = f.request("e", "f", "r3").ride_id  # queued: only two carts
    assert f.run_until(lambda: f.ride(r1).state == "to_dropoff" or f.ride(r2).state == "to_dropoff")
    before = {r: f.ride(r).state for r in (r1, r2, r3)}
    # The process dies: no shutdown, no flush beyond what apply() committed. A new one starts on the file.
    journal.db.close()
    journal2 = Journal(tmp_path / "rides.sqlite")
    recovered = journal2.load()
    assert {r.ride_id: r.state for r in recovered.rides} == before
    g = Fleet({}, recovered=recovered, journal=journal2, t0=f.t + 2.0)
    g.carts = f.carts  # the same carts, still driving
    for core in g.carts.values():
        core._last_mono = g.t
    for cid in g.carts:
        g.bring_online(cid)
    assert g.run_until(lambda: g.done(r1, r2, r3), max_s=1500)
    for r in (r1, r2, r3):
        events = f.states(r) + g.states(r)
        assert events.count("completed") == 1, (r, events)
        assert_lifecycle(events)
    # No ride was ever given to two carts at once, and no cart held two rides.
    assigned = [(o.ride_id, c) for c, o in f.orders_sent + g.orders_sent if not o.cancel and o.ride_id]
    per_ride = {}
    for ride_id, cart in assigned:
        per_ride.setdefault(ride_id, set()).add(cart)
    assert all(len(carts) == 1 for carts in per_ride.values()), per_ride
    # Ids continue after the restart: a new ride does not reuse an old id.
    new = g.request("a", "b", "r4").ride_id
    assert new not in (r1, r2, r3)


def test_fleet_status_lists_carts_rides_and_counters():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    f.request("a", "d", "r1")
    f.step(0.5)
    fs = f.core.fleet_snapshot()
    assert [c.cart_id for c in fs.carts] == ["cart-01", "cart-02"]
    assert all(c.online and c.battery is not None and c.x is not None for c in fs.carts)
    assert len(fs.rides) == 1 and fs.counter("ride_requests") == 1 and fs.counter("carts_online") == 2
    assert schemas.decode(schemas.encode(fs)) == fs


def test_orders_are_resent_until_the_cart_reports_them():
    f = Fleet({"cart-01": "clubhouse"})
    f.online.discard("cart-01")  # the order will be lost on the way
    ride = f.request("a", "b", "r1").ride_id
    sent = len([o for c, o in f.orders_sent if c == "cart-01"])
    f.online.add("cart-01")
    f.run_until(lambda: len([o for c, o in f.orders_sent if c == "cart-01"]) > sent, max_s=10)
    assert f.run_until(lambda: f.done(ride), max_s=600)
    assert f.core.counters.get("orders_resent", 0) + f.core.counters.get("orders_replanned", 0) >= 1


def test_publish_order_payloads_are_valid_orders():
    f = Fleet({"cart-01": "clubhouse"})
    f.request("a", "d", "r1")
    orders = [c for b in f.batches for c in b if isinstance(c, PublishOrder)]
    assert orders
    for c in orders:
        back = schemas.decode(schemas.encode(c.order), expect=schemas.Order)
        actions = [s.action for s in back.stops if s.action != "wait"]
        assert actions[:2] == ["pickup", "dropoff"]
        # With traffic on, the cart then pulls off the path beside the drop-off (a park stop at the end).
        assert actions[2:] in ([], ["park"])
        assert back.stops[-1].index == len(back.waypoints) - 1


def test_reports_received_while_settling_are_acted_on_once():
    cfg = Config(site="test", speedup=10.0, settle_s=1.0, boarding_s=10.0, alighting_s=5.0)
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c", "cart-03": "d"}, cfg=cfg)
    ride = f.request("a", "b", "r1").ride_id
    assert f.ride(ride).state == "queued"  # nothing is assigned while settling
    f.step(1.5)
    orders = [o for _c, o in f.orders_sent if o.ride_id == ride]
    assert len(orders) == 1, [o.order_id for o in orders]
    events = f.states(ride)
    assert events.count("assigned") == 1 and len(events) == len(set(e.event_index for e in f.events[ride]))


def test_a_cart_reporting_a_fault_with_the_rider_aboard_is_handled_once():
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"})
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.carts["cart-01"].vehicle._battery = 0.0  # flat: the cart reports mode fault, and stays online
    f.step(3.0)
    assert f.states(ride).count("stranded") == 1
    assert len(f.core.incidents) == 1 and f.core.counters.get("carts_failed") == 1
    assert "reported fault" in f.core.incidents[next(iter(f.core.incidents))].text
    assert f.run_until(lambda: f.done(ride), max_s=900)
    assert f.states(ride)[-1] == "completed" and f.ride(ride).cart_id == "cart-02"


def test_a_make_way_order_to_an_unreachable_spot_is_a_route_error_not_a_crash():
    from dispatcher.errors import RouteError

    fleet = Fleet({"c01": "a"})
    start = fleet.planner.grid.cell_of("a")
    with pytest.raises(RouteError):
        fleet.core._build("park", start, target=(60, 100))  # the island in the pond: dry, but no way there
