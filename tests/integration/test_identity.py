"""Identity and authority (issue 15), attacked with real processes over the rendered deploy/ configs.

Each attack is judged by what its target receives, never by whether the attacker's call raised:
- a kiosk that copies the dispatcher's session ids and wins the reconnect race after a router restart: the
  dispatcher answers riders and drives carts again within 10 s, and the router names the squatter;
- a rider cancelling or reading another rider's ride: the ride goes on, its details stay hidden; a rider sees the
  fleet's counts, not its carts;
- a cart that declares publishers on its pose and state keys: every sample reaches the dispatcher;
- a revoked kiosk: refused, while the other kiosks, whose files were not touched, go on working;
- a rider cut off from the router while its ride goes on: its advanced subscriber recovers every event it missed.
"""

from __future__ import annotations

import contextlib
import json
import re
import threading
import time
from pathlib import Path

import pytest
import zenoh
import zenoh.ext as zext

import schemas
from dispatcher.ride_cli import Client, Refused, Unavailable

from .harness import free_port, wait_until
from .netproxy import FreezableProxy
from .test_deploy import SITE, certs, open_with, read_json5, render, render_site  # noqa: F401 (certs: a fixture)

BLOCK = zenoh.CongestionControl.BLOCK
K = schemas.Keys(SITE)
LOC = schemas.Location


def client_cfg(out: Path, name: str, **connect) -> dict:
    cfg = read_json5(out / f"{name}.json5")
    cfg["connect"].update(connect)
    return cfg


def events_of_every_ride(session: zenoh.Session, into: list) -> object:
    """What any kiosk may do: follow every ride's events (an advanced subscriber: what it subscribed too late
    for comes from the dispatcher's history and heartbeats). Returns the subscriber (keep it referenced)."""
    def cb(sample: zenoh.Sample) -> None:
        with contextlib.suppress(schemas.SchemaError):
            into.append(schemas.decode(sample.payload.to_bytes(), expect=schemas.RideEvent))

    return zext.declare_advanced_subscriber(session, K.all_ride_events, cb,
                                            history=zext.HistoryConfig(detect_late_publishers=False),
                                            recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True))


class Sessions:
    """Zenoh sessions opened by the test, all closed at the end."""

    def __init__(self):
        self.open: list[zenoh.Session] = []

    def __call__(self, cfg: dict) -> zenoh.Session:
        s = open_with(cfg)
        self.open.append(s)
        return s

    def close(self) -> None:
        for s in reversed(self.open):
            with contextlib.suppress(zenoh.ZError):
                s.close()


@pytest.fixture
def sessions():
    made = Sessions()
    yield made
    made.close()


def start_site(procs, out: Path, tmp: Path, port: int, carts=("cart-01",), speedup: str = "20", *extra: str):
    endpoint = f"tls/127.0.0.1:{port}"
    router = procs.start("router", "fleet-router", "--zenoh-config", str(out / "router.json5"))
    router.wait_log("READY", 20)
    dispatcher = procs.start("dispatcher", "fleet-dispatcher", "--site", SITE, "--connect", endpoint,
                             "--zenoh-config", str(out / "dispatcher.json5"), "--db", str(tmp / "rides.sqlite"),
                             "--no-warmup", "--settle-s", "1", "--speedup", speedup, "--boarding-s", "10",
                             "--alighting-s", "5", *extra)
    for c in carts:
        procs.start(c, "fleet-cart", "--id", c, "--site", SITE, "--zenoh-config", str(out / f"cart-{c}.json5"),
                    "--connect", endpoint, "--start", "clubhouse", "--speedup", speedup, "--wait")
    dispatcher.wait_log("READY", 60)
    return router, dispatcher


def session_ids(dispatcher) -> tuple[str, str]:
    """The dispatcher's fleet and rider session ids, from its log (in deployment: only the operator sees them)."""
    m = re.search(r"fleet session ([0-9a-f]+), rider session ([0-9a-f]+)", dispatcher.log_text())
    assert m, dispatcher.log_text()[-2000:]
    return m.group(1), m.group(2)


def free_carts(client: Client, n: int, timeout: float = 60.0) -> None:
    """Wait until the riders' summary shows ``n`` free carts and a dispatcher that assigns rides (settled)."""
    wait_until(lambda: (s := _summary(client)) is not None and s.carts_available >= n and s.settling_s == 0,
               timeout, f"{n} free carts and a settled dispatcher in the riders' summary", interval=0.3)


def _summary(client: Client):
    try:
        return client.summary()
    except (Unavailable, Refused):
        return None


def test_a_kiosk_cannot_lock_the_dispatcher_out(procs, certs, tmp_path, sessions):  # noqa: F811
    port = free_port()
    out = render_site(tmp_path, certs, port)
    router, dispatcher = start_site(procs, out, tmp_path, port)
    rider = Client(sessions(client_cfg(out, "kiosk-kiosk-1")), SITE, timeout=3.0, sender="kiosk-1")
    free_carts(rider, 1)
    fleet_id, rider_id = session_ids(dispatcher)

    # What a rider learns: every reply names the session that sent it, the rider session, never the fleet one.
    replies = list(rider.session.get(K.fleet_summary, timeout=3.0))
    learned = {str(r.replier_id.zid) for r in replies if r.ok is not None}
    assert learned == {rider_id} and fleet_id != rider_id, (learned, fleet_id, rider_id)

    # The attack: kiosk-2 takes both ids (the fleet id as if it had leaked too) and races every 10 ms for the
    # reconnect after a router restart (the deploy guide restarts the router to add a cart or a password).
    squatters: dict[str, zenoh.Session] = {}

    def squat(zid: str) -> None:
        cfg = client_cfg(out, "kiosk-kiosk-2", timeout_ms=15_000,
                         retry={"period_init_ms": 10, "period_max_ms": 20, "period_increase_factor": 1})
        cfg["id"] = zid
        with contextlib.suppress(zenoh.ZError):  # the dispatcher won this id back: try again at the next restart
            squatters[zid] = open_with(cfg)

    for attempt in range(3):  # the squatter retries 50 times faster than the dispatcher: it nearly always wins
        router.stop()
        threads = [threading.Thread(target=squat, args=(z,), daemon=True) for z in (fleet_id, rider_id)
                   if z not in squatters]
        for t in threads:
            t.start()
        router = procs.start(f"router-{attempt + 2}", "fleet-router", "--zenoh-config", str(out / "router.json5"))
        router.wait_log("READY", 20)
        back = time.monotonic()
        for t in threads:
            t.join(20)
        if set(squatters) == {fleet_id, rider_id}:
            break
    try:
        assert set(squatters) == {fleet_id, rider_id}, "the squatters did not get in first"
        # The target: the dispatcher answers riders again, hears its cart and drives it, within 10 s.
        wait_until(lambda: (s := _summary(rider)) is not None and s.carts_available == 1, 10,
                   "the dispatcher to answer and see its cart again after the router restart", interval=0.2)
        recovered_s = time.monotonic() - back
        print(f"the dispatcher answered again {recovered_s:.1f} s after the router was back")
        assert recovered_s < 10.0
        ride = rider.request(LOC(place="clubhouse"), LOC(place="tee-1"))
        wait_until(lambda: rider.status(ride.ride_id).state == "completed", 60, "the ride to be driven")
        assert all(s.info.routers_zid() for s in squatters.values()), "the squatters gave up: proves nothing"
        replies = list(rider.session.get(K.fleet_summary, timeout=3.0))
        fresh = {str(r.replier_id.zid) for r in replies if r.ok is not None}
        assert fresh and not fresh & {fleet_id, rider_id}, "the dispatcher answers with a fresh id"
        # The router says who held the ids, at warning level.
        wait_until(lambda: router.log_text().count("session id clash") >= 2, 10, "the router to log the clash")
        clash = [ln for ln in router.log_text().splitlines() if "session id clash" in ln]
        assert all("WARNING" in ln and "kiosk-2" in ln for ln in clash), clash
        assert {fleet_id, rider_id} <= {i for ln in clash for i in re.findall(r"the id ([0-9a-f]+)", ln)}
        assert "its id is probably held by another client" in dispatcher.log_text()
    finally:
        for s in squatters.values():
            s.close()


def test_a_rider_controls_only_their_own_ride_and_sees_only_counts(procs, certs, tmp_path, sessions):  # noqa: F811
    port = free_port()
    out = render_site(tmp_path, certs, port)
    # speed-up 1: the cart is still on its way when the other rider tries to cancel (the ride is cancellable)
    start_site(procs, out, tmp_path, port, ("cart-01",), "1")
    owner = Client(sessions(client_cfg(out, "kiosk-kiosk-1")), SITE, timeout=5.0, sender="kiosk-1")
    other_session = sessions(client_cfg(out, "kiosk-kiosk-2"))
    other = Client(other_session, SITE, timeout=5.0, sender="kiosk-2")
    operator = Client(sessions(client_cfg(out, "operator-ops-1")), SITE, timeout=5.0, sender="ops-1")
    free_carts(owner, 1)
    seen_by_other: list[schemas.RideEvent] = []
    _sub = events_of_every_ride(other_session, seen_by_other)

    acc = owner.request(LOC(place="tee-3"), LOC(place="green-3"))
    ride = acc.ride_id
    wait_until(lambda: any(e.ride_id == ride for e in seen_by_other), 10, "the other kiosk to see the ride's events")

    # The other rider knows the ride id but not its secret: cancel and status are refused.
    for secret in (None, "a-guess-at-the-secret-000"):
        with pytest.raises(Refused) as refused:
            other.cancel(ride, reason="not mine", secret=secret)
        assert refused.value.msg.code == "not_cancellable" and "secret" in refused.value.msg.message
        with pytest.raises(Refused) as hidden:
            other.status(ride, secret=secret)
        assert hidden.value.msg.code == "unknown_ride"
    # The target: the ride goes on and its cart drives to the pickup.
    mine = owner.status(ride)
    assert mine.state in ("assigned", "to_pickup") and mine.pickup == LOC(place="tee-3"), mine
    wait_until(lambda: owner.status(ride).state == "to_pickup", 20, "the cart to drive to the pickup")
    cart = next(c for c in operator.fleet().carts if c.cart_id == "cart-01")
    assert cart.ride_id == ride and cart.order_id is not None, cart
    assert not [e for e in seen_by_other if e.ride_id == ride and e.state == "cancelled"]

    # A rider's fleet view: counts, no carts; the full status is for operators (a kiosk's query goes unanswered).
    summary = other.summary(LOC(place="clubhouse"))
    assert (summary.carts_online, summary.carts_available, summary.rides_open) == (1, 0, 1), summary
    with pytest.raises(Unavailable):
        Client(other_session, SITE, timeout=1.5).fleet()
    with pytest.raises(Unavailable):
        Client(other_session, SITE, timeout=1.5).status(ride, operator=True)
    assert [c.cart_id for c in operator.fleet().carts] == ["cart-01"]
    assert operator.status(ride, operator=True).pickup == LOC(place="tee-3")

    # The owner cancels with the secret; an operator cancels any ride.
    assert owner.cancel(ride, reason="changed my mind").state == "cancelled"
    second = other.request(LOC(place="tee-2"), LOC(place="green-2")).ride_id
    assert operator.cancel(second, reason="course closed", operator=True).state == "cancelled"
    assert other.status(second).reason == "course closed"


def poses_through_a_declared_publisher(procs, certs, base: Path, sessions, strip_rule: bool) -> list[str]:  # noqa: F811
    """40 poses from cart-01's declared publisher: those that reach a dispatcher-credential subscriber."""
    port = free_port()
    out = render_site(base, certs, port)
    if strip_rule:
        cfg = read_json5(out / "router.json5")
        acl = cfg["access_control"]
        acl["rules"] = [r for r in acl["rules"] if r["id"] != "carts-publishers-learn"]
        for policy in acl["policies"]:
            policy["rules"] = [r for r in policy["rules"] if r != "carts-publishers-learn"]
        (out / "router.json5").write_text(json.dumps(cfg))
    router = procs.start(f"router-{base.name}", "fleet-router", "--zenoh-config", str(out / "router.json5"))
    router.wait_log("READY", 20)
    disp = sessions(client_cfg(out, "dispatcher"))
    cart = sessions(client_cfg(out, "cart-cart-01"))
    poses: list[str] = []
    states: list[str] = []
    _subs = [disp.declare_subscriber(K.all_poses, lambda s: poses.append(s.payload.to_string())),
             disp.declare_subscriber(K.all_states, lambda s: states.append(s.payload.to_string()))]
    n = iter(range(10_000))  # the subscriptions are in place once a plain put gets through
    wait_until(lambda: (cart.put(K.state("cart-01"), f"ping{next(n)}", congestion_control=BLOCK), states)[1], 10,
               "the dispatcher's subscription")
    pub = cart.declare_publisher(K.pose("cart-01"), congestion_control=BLOCK)
    for i in range(40):  # paced as a cart sends them (50 Hz here): a burst would beat the router's answer
        pub.put(f"pose-{i}")
        time.sleep(0.02)
    cart.put(K.state("cart-01"), "after", congestion_control=BLOCK)  # on the same link, after the 40 poses
    wait_until(lambda: "after" in states, 10, "the state sent after the poses")
    if not strip_rule:
        wait_until(lambda: len(poses) == 40, 5, "all 40 poses")
    pub.undeclare()
    router.stop()
    return list(poses)


def test_a_cart_with_declared_publishers_gets_every_sample_through(procs, certs, tmp_path, sessions):  # noqa: F811
    """The router tells a declared publisher who subscribes (egress declare_subscriber). Under an access control
    without that rule the publisher sends its first sample and nothing after it (the control run)."""
    rendered = poses_through_a_declared_publisher(procs, certs, tmp_path / "rendered", sessions, False)
    assert rendered == [f"pose-{i}" for i in range(40)]
    control = poses_through_a_declared_publisher(procs, certs, tmp_path / "control", sessions, True)
    assert len(control) < 40, control  # the rule is what makes it work


def test_a_revoked_kiosk_is_refused_while_the_others_work(procs, certs, tmp_path, sessions):  # noqa: F811
    port = free_port()
    kiosks = ["kiosk-1", "kiosk-2", "kiosk-3"]
    out = render_site(tmp_path, certs, port, kiosks=kiosks)
    router, _ = start_site(procs, out, tmp_path, port, ())
    riders = {k: Client(sessions(client_cfg(out, f"kiosk-{k}")), SITE, timeout=3.0, sender=k) for k in kiosks}
    for k, c in riders.items():
        wait_until(lambda c=c: _summary(c) is not None, 20, f"{k} to be answered")
    files = {k: (out / f"kiosk-{k}.json5").read_bytes() for k in kiosks}

    # Revoke kiosk-2 (lost or stolen): drop it from the site, render again, restart the router.
    render_site(tmp_path, certs, port, kiosks=["kiosk-1", "kiosk-3"])
    assert not (out / "kiosk-kiosk-2.json5").exists()
    assert all((out / f"kiosk-{k}.json5").read_bytes() == files[k] for k in ("kiosk-1", "kiosk-3"))
    router.stop()
    procs.start("router-2", "fleet-router", "--zenoh-config", str(out / "router.json5")).wait_log("READY", 20)

    # The others' sessions (opened before, never touched) reconnect and are answered.
    for k in ("kiosk-1", "kiosk-3"):
        wait_until(lambda k=k: _summary(riders[k]) is not None, 15, f"{k} to be answered after the restart")
    # kiosk-2's old session cannot reconnect, and its copy of the old files cannot log in any more.
    with pytest.raises(Unavailable):
        riders["kiosk-2"].summary()
    assert not riders["kiosk-2"].session.info.routers_zid()
    cfg = json.loads("\n".join(ln for ln in files["kiosk-2"].decode().splitlines() if not ln.startswith("//")))
    cfg["connect"]["timeout_ms"] = 2000
    with pytest.raises(zenoh.ZError):
        open_with(cfg).close()
    assert riders["kiosk-1"].request(LOC(place="clubhouse"), LOC(place="tee-1")).state == "queued"  # no cart


def test_ride_events_missed_while_cut_off_are_recovered(procs, certs, tmp_path, sessions):  # noqa: F811
    port = free_port()
    out = render_site(tmp_path, certs, port)
    start_site(procs, out, tmp_path, port, ("cart-01",), "10")
    proxy = FreezableProxy(port)
    try:
        # kiosk-1 goes through the proxy (the certificate names 127.0.0.1, so TLS does not mind); kiosk-2 does not
        cut_cfg = client_cfg(out, "kiosk-kiosk-1", endpoints=[f"tls/127.0.0.1:{proxy.port}"])
        rider = Client(sessions(cut_cfg), SITE, timeout=5.0, sender="kiosk-1")
        plain_session = sessions(client_cfg(out, "kiosk-kiosk-2"))
        plain: list[schemas.RideEvent] = []  # a plain subscriber still gets the events as they happen

        def on_plain(sample: zenoh.Sample) -> None:
            with contextlib.suppress(schemas.SchemaError):
                plain.append(schemas.decode(sample.payload.to_bytes(), expect=schemas.RideEvent))

        _sub = plain_session.declare_subscriber(K.all_ride_events, on_plain)
        free_carts(rider, 1)

        acc = rider.request(LOC(place="tee-1"), LOC(place="green-1"))
        ride = acc.ride_id
        followed: list[schemas.RideEvent] = []
        lost: list[int] = []
        follower = rider.follow(ride, followed.append, lost.append)  # after the request: history gives 0..2
        try:
            wait_until(lambda: {e.event_index for e in followed} >= {0, 1, 2}, 10, "the ride's first events")
            proxy.cut()
            wait_until(lambda: not rider.session.info.routers_zid(), 10, "kiosk-1 to be cut off")
            # while cut off, the ride moves on: the other kiosk sees boarding, then to_dropoff
            wait_until(lambda: any(e.ride_id == ride and e.state == "to_dropoff" for e in plain), 90,
                       "the ride to move on while kiosk-1 is cut off")
            before = {e.event_index for e in followed}
            assert 5 not in before, "kiosk-1 was not cut off"
            proxy.restore()
            wait_until(lambda: {e.event_index for e in followed} >= {0, 1, 2, 3, 4, 5}, 15,
                       "kiosk-1 to recover the events it missed")
            wait_until(lambda: any(e.state == "completed" for e in followed), 90, "the ride to end")
        finally:
            follower.undeclare()
        indices = sorted({e.event_index for e in followed})
        assert indices == list(range(7)), indices
        assert [e.state for e in sorted({e.event_index: e for e in followed}.values(), key=lambda e: e.event_index)] \
            == ["requested", "queued", "assigned", "to_pickup", "boarding", "to_dropoff", "completed"]
        assert lost == [], "Zenoh recovered everything: nothing is reported lost"
        # (the plain subscription may have reached the dispatcher after the ride's first events)
        assert {4, 5, 6} <= {e.event_index for e in plain if e.ride_id == ride}
        # A subscriber that comes after the ride ended still gets all of it, from the dispatcher's history.
        late: list[schemas.RideEvent] = []
        follower = rider.follow(ride, late.append)
        try:
            wait_until(lambda: len({e.event_index for e in late}) == 7, 10, "a late subscriber to get the history")
        finally:
            follower.undeclare()
    finally:
        proxy.close()
