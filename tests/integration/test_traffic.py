"""Conflict-free routes through real processes: carts meeting head-on keep their distance, measured from poses."""

from __future__ import annotations

import numpy as np

from planner.traffic import CART_RADIUS_M, SAFETY_MARGIN_M, min_separation, violations

from ..unit.test_traffic import CROSSING
from .harness import Site, wait_until

SPEEDUP = 5.0  # poses every 0.1 simulated second = 0.55 m apart at full speed: fine enough to measure
# The ten carts of the unit test, each a real fleet-cart process: head-on pairs in both one-lane woods corridors,
# on the service road, and at the clubhouse, the halfway hut and the parking.
PAIRS = [(cid, pickup, dropoff) for cid, _start, pickup, dropoff in CROSSING]


def test_head_on_carts_in_real_processes_never_come_too_close(procs, port, tmp_path, probe_factory):
    site = Site(procs, port, tmp_path, probe_factory, speedup=SPEEDUP)
    site.dispatcher()
    for cid, start, _ in PAIRS:
        site.cart(cid, start)
    site.wait_online(len(PAIRS))
    rides = [site.request(start, goal, f"t-{cid}").ride_id for cid, start, goal in PAIRS]
    wait_until(lambda: site.ended(*rides), 300, "every ride to end")
    assert all(site.states(r)[-1] == "completed" for r in rides), {r: site.states(r) for r in rides}
    with site.probe.lock:
        tracks = {cid: (np.array([p.ts for p in poses]) * SPEEDUP,
                        np.array([(p.x, p.y) for p in poses])) for cid, poses in site.probe.poses.items()}
    assert set(tracks) == {cid for cid, _, _ in PAIRS}
    limit = 2 * CART_RADIUS_M + SAFETY_MARGIN_M
    closest = min(min_separation(tracks, dt=0.05).values())
    assert not violations(tracks, limit, dt=0.05), f"closest approach {closest}"
    fleet = site.client.fleet()
    assert fleet.counter("near_misses") == 0
    assert fleet.counter("traffic_holds") + fleet.counter("traffic_detours") + fleet.counter("traffic_make_way") >= 1
