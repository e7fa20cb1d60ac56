"""A whole site in real processes: dispatcher (as router), carts, riders; faults injected by signals."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

import schemas
from dispatcher.model import lifecycle_errors

from .harness import Site, wait_until

RIDES = [("clubhouse", "tee-1"), ("green-1", "tee-2"), ("green-2", "tee-3"), ("green-4", "halfway-hut"),
         ("halfway-hut", "tee-5"), ("green-9", "clubhouse"), ("parking", "clubhouse"), ("green-3", "tee-4"),
         ("tee-8", "green-8"), ("green-5", "tee-6")]


def assert_served_once(site: Site, ride_id: str) -> None:
    states = site.states(ride_id)  # events, or the ride's history where some events were missed
    assert not lifecycle_errors(states), (ride_id, states, lifecycle_errors(states))
    assert states.count("completed") == 1, (ride_id, states)
    boarded = {e.cart_id for e in site.events(ride_id) if e.state == "boarding"}
    assert len(boarded) <= 1 or "stranded" in states, (ride_id, boarded)


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """Scenario 1 with a recording: 3 carts, 10 rides, then a clean stop of everything."""
    from .harness import Probe, Processes, free_port

    tmp = tmp_path_factory.mktemp("run")
    procs = Processes(tmp)
    port = free_port()
    probes = []

    def probe_factory(p):
        probes.append(Probe(p))
        return probes[-1]

    site = Site(procs, port, tmp, probe_factory)
    rrd = tmp / "fleet.rrd"
    result = {"site": site, "rrd": rrd, "procs": procs}
    try:
        disp = site.dispatcher("dispatcher", "--rrd", str(rrd))
        for cid, start in (("cart-01", "clubhouse"), ("cart-02", "parking"), ("cart-03", "halfway-hut")):
            site.cart(cid, start)
        site.wait_online(3)
        ids = []
        for i, (a, b) in enumerate(RIDES):
            ids.append(site.request(a, b, f"s1-{i}").ride_id)
            time.sleep(0.3)  # riders arrive one after another
        wait_until(lambda: site.ended(*ids), 240, "all 10 rides to end")
        result["ids"] = ids
        result["states"] = {r: site.states(r) for r in ids}
        result["events"] = {r: site.events(r) for r in ids}
        result["fleet"] = site.client.fleet(include_finished=True)
        for p in reversed(procs.procs):
            if p is not disp:
                p.stop()
        # 20 s, as fleet-demo gives it: it flushes the recording, which took 4.8 s on a loaded machine (and the
        # 5 s default deadline SIGKILLed it while the whole suite ran on a load of 12)
        result["dispatcher_rc"] = disp.stop(timeout=20.0)
        yield result
    except Exception:
        print(procs.dump())
        raise
    finally:
        procs.stop_all()
        for p in probes:
            p.close()


def test_three_carts_serve_ten_rides_once_each_in_lifecycle_order(recorded_run):
    site = recorded_run["site"]
    for ride_id in recorded_run["ids"]:
        assert recorded_run["states"][ride_id][-1] == "completed", (ride_id, recorded_run["states"][ride_id])
        assert_served_once(site, ride_id)
    fleet = recorded_run["fleet"]
    assert fleet.counter("rides_completed") == 10
    assert recorded_run["dispatcher_rc"] == 0


def test_the_recording_verifies_and_shows_map_poses_and_routes(recorded_run):
    rrd = Path(recorded_run["rrd"])
    rerun_cli = Path(sys.executable).parent / "rerun"
    out = subprocess.run([str(rerun_cli), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60,
                         env={"CI": "1", "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stdout + out.stderr
    from rerun.chunk import RrdReader

    entities = set(RrdReader(str(rrd)).stream().collect().schema().entity_paths())
    assert {"/map", "/places", "/legend", "/fleet/carts", "/fleet/routes", "/log/rides"} <= entities
    assert len(RrdReader(str(rrd)).blueprints()) == 1, "the recording carries its layout"
    labels, markers, routes = set(), 0, 0
    for chunk in RrdReader(str(rrd)).stream().filter(content="/fleet/**"):
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if chunk.entity_path == "/fleet/carts" and "Points2D:labels" in names:
            for row in batch.column("Points2D:labels").to_pylist():
                labels.update(name for v in row or [] for name in re.findall(r"cart-\d+", str(v)))
            markers += batch.num_rows
        if chunk.entity_path == "/fleet/routes" and "LineStrips2D:strips" in names:
            routes += sum(len(r or []) for r in batch.column("LineStrips2D:strips").to_pylist())
    assert {"cart-01", "cart-02", "cart-03"} <= labels
    assert markers >= 50  # carts logged whenever they moved
    assert routes >= 10  # at least one route per ride


def test_cart_killed_on_its_way_to_a_pickup_hands_the_ride_over(procs, port, tmp_path, probe_factory):
    site = Site(procs, port, tmp_path, probe_factory)
    site.dispatcher()
    carts = {cid: site.cart(cid, start) for cid, start in (("cart-01", "clubhouse"), ("cart-02", "parking"))}
    site.wait_online(2)
    ride = site.request("green-6", "tee-7", "kill-1").ride_id  # far from both carts
    first = wait_until(lambda: next((e.cart_id for e in site.events(ride) if e.state == "to_pickup"), None), 30,
                       "the ride to be on its way")
    time.sleep(0.5)
    carts[first].signal(signal.SIGKILL)
    other = next(c for c in carts if c != first)
    wait_until(lambda: any(e.state == "assigned" and e.cart_id == other for e in site.events(ride)), 15,
               "the ride to be reassigned")
    wait_until(lambda: site.ended(ride), 180, "the ride to end")
    assert site.states(ride)[-1] == "completed"
    assert_served_once(site, ride)
    assert [e.cart_id for e in site.events(ride) if e.state == "boarding"] == [other]


def test_hung_cart_goes_offline_within_the_lease_and_rejoins_free(procs, port, tmp_path, probe_factory):
    site = Site(procs, port, tmp_path, probe_factory)
    site.dispatcher()
    carts = {cid: site.cart(cid, start) for cid, start in (("cart-01", "clubhouse"), ("cart-02", "parking"))}
    site.wait_online(2)
    ride = site.request("green-6", "tee-7", "stop-1").ride_id
    hung = wait_until(lambda: next((e.cart_id for e in site.events(ride) if e.state == "to_pickup"), None), 30,
                      "the ride to be on its way")
    other = next(c for c in carts if c != hung)
    t0 = time.monotonic()
    carts[hung].signal(signal.SIGSTOP)
    wait_until(lambda: not next(c for c in site.client.fleet().carts if c.cart_id == hung).online, 10,
               "the hung cart to be marked offline")
    offline_after = time.monotonic() - t0
    assert offline_after <= 3.0, f"marked offline after {offline_after:.1f} s"
    wait_until(lambda: any(e.state == "assigned" and e.cart_id == other for e in site.events(ride)), 10,
               "the ride to be reassigned")
    time.sleep(1.0)
    carts[hung].signal(signal.SIGCONT)

    def rejoined_free():
        c = next(c for c in site.client.fleet().carts if c.cart_id == hung)
        return c.online and c.available and c.ride_id is None

    wait_until(rejoined_free, 20, "the cart to rejoin as free")
    wait_until(lambda: (s := site.probe.last_state(hung)) and s.order_status in ("cancelled", "none"), 10,
               "the old order to be cancelled on the cart")
    wait_until(lambda: site.ended(ride), 180, "the ride to end")
    events = site.events(ride)
    assert events[-1].state == "completed"
    after = events[[e.state for e in events].index("queued", 2):]
    assert hung not in {e.cart_id for e in after}, "the old ride was given back to the hung cart"


def test_dispatcher_killed_and_restarted_on_its_journal_loses_nothing(procs, port, tmp_path, probe_factory):
    site = Site(procs, port, tmp_path, probe_factory)
    disp = site.dispatcher()
    for cid, start in (("cart-01", "clubhouse"), ("cart-02", "parking"), ("cart-03", "halfway-hut")):
        site.cart(cid, start)
    site.wait_online(3)
    ids = [site.request(a, b, f"crash-{i}").ride_id for i, (a, b) in enumerate(RIDES[:7])]
    wait_until(lambda: any(site.states(r)[-1:] in (["to_pickup"], ["to_dropoff"]) for r in ids), 30,
               "rides to be under way")
    disp.kill()
    time.sleep(1.0)
    site.dispatcher("dispatcher-2")
    wait_until(lambda: site.ended(*ids), 300, "every ride to end after the restart")
    for r in ids:
        assert site.states(r)[-1] == "completed", (r, site.states(r))
        assert_served_once(site, r)
    fleet = site.client.fleet(include_finished=True)
    assert len({r.ride_id for r in fleet.rides}) == len(fleet.rides)
    assert {r.ride_id for r in fleet.rides} >= set(ids)
    # A repeated request after the restart returns the same ride (idempotency survives the crash).
    assert site.request(*RIDES[0], "crash-0").ride_id == ids[0]


def hostile_payloads(keys: schemas.Keys) -> list[tuple[str, bytes]]:
    pose = schemas.encode(schemas.Pose(cart_id="cart-01", x=1.0, y=2.0, heading=0.0))
    junk = [b"", b"\xc1", b"\xff" * 64, msgpack.packb([1, 2]), msgpack.packb({"v": "1.0", "type": "order"}),
            msgpack.packb({"v": "7.0", "type": "pose"}), msgpack.packb({"type": "ride_request", "v": "1.0",
                                                                        "request_id": "x/y", "pickup": 5}),
            b"\x91" * 5000, pose, b"\x00" * (schemas.MAX_PAYLOAD + 100)]
    targets = [keys.order("cart-01"), keys.order("cart-02"), keys.state("cart-01"), keys.pose("cart-02"),
               keys.ride_event("ride-000001"), keys.cart_alive("cart-01")]
    return [(k, j) for k in targets for j in junk]


def test_hostile_client_cannot_stop_the_site(procs, port, tmp_path, probe_factory):
    site = Site(procs, port, tmp_path, probe_factory)
    disp = site.dispatcher()
    carts = [site.cart(cid, start) for cid, start in (("cart-01", "clubhouse"), ("cart-02", "parking"))]
    site.wait_online(2)
    ids = [site.request(a, b, f"hostile-{i}").ride_id for i, (a, b) in enumerate(RIDES[:4])]
    probe = site.probe
    queries = [site.probe.keys.ride_request, site.probe.keys.ride_cancel, site.probe.keys.ride_status,
               site.probe.keys.fleet_status]
    junk = hostile_payloads(site.probe.keys)
    t_end = time.monotonic() + 6.0
    answers = 0
    while time.monotonic() < t_end:
        for key, payload in junk:
            probe.put(key, payload)
        for key in queries:
            for payload in (b"\xc1", msgpack.packb({"v": "1.0", "type": "pose"}), b"\x00" * (schemas.MAX_PAYLOAD + 1)):
                for ok, data in probe.query(key, payload, timeout=5.0):
                    answers += 1
                    reply = schemas.decode(data)
                    assert not ok and reply.code == "bad_request", reply
    assert answers > 0
    wait_until(lambda: site.ended(*ids), 240, "every ride to end despite the noise")
    assert all(site.states(r)[-1] == "completed" for r in ids)
    assert disp.alive() and all(c.alive() for c in carts)
    fleet = site.client.fleet()
    assert fleet.counter("bad_messages") > 100
    assert site.probe.last_state("cart-01").rejected_messages > 10
