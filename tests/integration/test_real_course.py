"""A real course in real processes: a dispatcher and carts on ``crescent-hill`` (imported from OpenStreetMap)
serve rides between its tees and greens, and no two carts ever come closer than the separation (from poses)."""

from __future__ import annotations

import numpy as np

from planner.traffic import min_separation, separation_m, violations

from .harness import Site, wait_until

SPEEDUP = 5.0  # poses every 0.1 simulated second: fine enough to measure the separation
COURSE = ("--course", "crescent-hill")
CARTS = [("cart-01", "clubhouse"), ("cart-02", "tee-5"), ("cart-03", "green-6"), ("cart-04", "green-3")]
# Two waves of golfers: the first four at once (carts meet on the single cart-path loop), then four more.
WAVES = [[("clubhouse", "tee-1"), ("tee-5", "green-5"), ("green-6", "tee-7"), ("green-3", "tee-4")],
         [("green-1", "tee-2"), ("green-2", "tee-3"), ("green-8", "tee-9"), ("tee-7b", "green-7")]]


def test_carts_on_the_real_course_complete_rides_between_tees_and_greens_apart(procs, port, tmp_path, probe_factory):
    site = Site(procs, port, tmp_path, probe_factory, speedup=SPEEDUP)
    site.dispatcher("dispatcher", *COURSE)
    for cid, start in CARTS:
        site.cart(cid, start, *COURSE)
    site.wait_online(len(CARTS))
    rides = []
    for w, wave in enumerate(WAVES):
        ids = [site.request(a, b, f"ch-{w}-{i}").ride_id for i, (a, b) in enumerate(wave)]
        rides += ids
        wait_until(lambda ids=ids: all("boarding" in site.states(r) or site.ended(r) for r in ids), 240,
                   f"wave {w + 1} to be picked up")
    wait_until(lambda: site.ended(*rides), 300, "every ride to end")
    states = {r: site.states(r) for r in rides}
    assert all(s[-1] == "completed" for s in states.values()), states
    with site.probe.lock:
        tracks = {cid: (np.array([p.ts for p in poses]) * SPEEDUP, np.array([(p.x, p.y) for p in poses]))
                  for cid, poses in site.probe.poses.items()}
    assert set(tracks) == {cid for cid, _ in CARTS}
    moved = {cid: float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) for cid, (_t, xy) in tracks.items()}
    assert sum(moved.values()) > 1000, moved  # real distances on a 1.1 km course
    closest = min(min_separation(tracks, dt=0.05).values())
    assert not violations(tracks, separation_m(), dt=0.05), f"closest approach {closest}"
    assert site.client.fleet().counter("near_misses") == 0
