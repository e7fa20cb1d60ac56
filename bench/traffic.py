"""Traffic benchmark: the cost of planning a new ride into a busy fleet, and the delay conflict avoidance adds.

Everything runs in one process on the default course with the real dispatcher core and real cart cores (the
in-process fleet used by the unit tests; no network), so the numbers are the planner's and the core's alone.

1. Planning time for a new ride with 20 active carts: 20 carts are given rides, then each further request's
   ``Dispatcher.request`` call (matching, route planning, fitting into the reservation table) is timed.
   Goal: p95 at most 100 ms.
2. Delay: the same seeded stream of rides run with traffic on and off; trip time (request to completion) and
   the closest approach of any two carts (from their simulated positions).
3. Dense runs: 14 carts, 40 rides, six seeds: every ride completed? closest approach, last resorts used.
"""

from __future__ import annotations

import logging
import random
import sys
import time
from pathlib import Path

import numpy as np

from .report import Section

ROOT = Path(__file__).resolve().parent.parent
log = logging.getLogger(__name__)

PLACES_FROM = ["clubhouse", "parking", "halfway-hut"] + [f"green-{k}" for k in range(1, 10)] + [f"tee-{k}" for k in range(1, 10)]


def _fleet(n_carts: int, traffic: bool, speedup: float = 10.0, record: bool = False):
    sys.path.insert(0, str(ROOT))
    from dispatcher.core import Config
    from planner import load_course
    from tests.unit.fleet_sim import Fleet

    course = load_course("default")
    starts = {f"c{i:02d}": PLACES_FROM[i % len(PLACES_FROM)] for i in range(n_carts)}
    cfg = Config(site="bench", speedup=speedup, settle_s=0.0, boarding_s=20.0, alighting_s=15.0, traffic=traffic)
    fleet = Fleet(starts, speedup=speedup, on_course=course, cfg=cfg)
    fleet.record = record
    return fleet


def _pairs(rng: random.Random, n: int) -> list[tuple[str, str]]:
    out = []
    while len(out) < n:
        a, b = rng.sample(PLACES_FROM, 2)
        out.append((a, b))
    return out


def planning_time(quick: bool) -> dict:
    """21 carts: 20 on rides, 1 free. Each trial requests a ride (matched to the free cart, routed, fitted into
    the table of the 20 others), is timed, and is cancelled again at once (the cart then pulls off the path, as
    after any cancel: the next trial waits, at most 5 s, until it stands off the path again)."""
    fleet = _fleet(21, traffic=True)
    fleet.core.planner.grid.grid.prepare_landmarks(8)
    for name in fleet.course.places:  # as fleet-dispatcher's warm-up does: travel-time fields of every place
        fleet.core.planner.travel_times_to(fleet.core.grid.cell_of(name), [])
    rng = random.Random(5)
    warm = [fleet.request(a, b, f"warm-{i}").ride_id for i, (a, b) in enumerate(_pairs(rng, 20))]
    fleet.step(2.0)  # the 20 carts are under way
    busy = sum(1 for c in fleet.core.carts.values() if c.task == "ride")
    times, assigned, plans0, fails0 = [], 0, fleet.core.traffic.plans, fleet.core.traffic.failures
    n = 30 if quick else 120
    for i, (a, b) in enumerate(_pairs(rng, n)):
        t0 = time.perf_counter()
        reply = fleet.request(a, b, f"new-{i}")
        times.append((time.perf_counter() - t0) * 1000.0)
        assigned += reply.state == "assigned"
        cart = fleet.core.rides[reply.ride_id].cart_id
        fleet.cancel(reply.ride_id)  # the cart pulls off the path again, out of everyone's way
        fleet.step(0.1)
        if cart is not None:
            fleet.run_until(lambda cart=cart: fleet.core.carts[cart].task is None, max_s=5.0)
    still = sum(1 for r in warm if fleet.core.rides[r].state not in ("queued",))
    return {"busy": busy, "times": times, "assigned": assigned, "n": n, "plans": fleet.core.traffic.plans - plans0,
            "failures": fleet.core.traffic.failures - fails0, "still": still}


def delay(quick: bool) -> dict:
    from planner.traffic import CART_RADIUS_M, SAFETY_MARGIN_M, min_separation

    out = {}
    n_carts, n_rides = (8, 16) if quick else (12, 36)
    for traffic in (False, True):
        fleet = _fleet(n_carts, traffic=traffic, speedup=5.0, record=True)
        rng = random.Random(11)
        rides = []
        t_start = time.perf_counter()
        for i, (a, b) in enumerate(_pairs(rng, n_rides)):
            rides.append(fleet.request(a, b, f"d-{i}").ride_id)
            fleet.run_until(lambda: False, max_s=2.0, dt=0.05)  # a new rider every 10 simulated seconds
        fleet.run_until(lambda rides=rides, fleet=fleet: fleet.done(*rides), max_s=900, dt=0.05)
        trips = []
        for r in rides:
            h = fleet.core.rides[r].history
            if h[-1][0] == "completed":
                trips.append((h[-1][1] - h[0][1]) * fleet.speedup)
        tracks = fleet.track_arrays()
        seps = min_separation(tracks, dt=0.1)
        limit = 2 * CART_RADIUS_M + SAFETY_MARGIN_M
        out[traffic] = {
            "completed": len(trips), "rides": len(rides), "trip_mean": float(np.mean(trips)),
            "trip_p95": float(np.percentile(trips, 95)), "closest": min(d for d, _ in seps.values()),
            "violating_pairs": sum(1 for d, _ in seps.values() if d < limit), "counters": dict(fleet.core.counters),
            "wall_s": time.perf_counter() - t_start,
        }
        log.info("traffic=%s: %s", traffic, {k: v for k, v in out[traffic].items() if k != "counters"})
    return out


def dense(quick: bool) -> list[dict]:
    """14 carts and 40 rides (a new rider every 10 simulated seconds) per seed, traffic on: whether every ride
    completes, the closest approach of any two carts over the run, and how often the last resorts were used."""
    from planner.traffic import min_separation, separation_m

    out = []
    for seed in (1, 2) if quick else (1, 2, 3, 4, 5, 6):
        fleet = _fleet(14, traffic=True, speedup=5.0, record=True)
        rng = random.Random(seed)
        rides = []
        for i, (a, b) in enumerate(_pairs(rng, 40)):
            rides.append(fleet.request(a, b, f"s-{i}").ride_id)
            fleet.run_until(lambda: False, max_s=2.0, dt=0.05)
        fleet.run_until(lambda rides=rides, fleet=fleet: fleet.done(*rides), max_s=1500, dt=0.05)
        tracks = fleet.track_arrays()
        seps = min_separation(tracks, dt=0.1)
        c = fleet.core.counters
        out.append({"seed": seed, "rides": len(rides),
                    "completed": sum(1 for r in rides if fleet.core.rides[r].state == "completed"),
                    "closest": min(d for d, _ in seps.values()),
                    "too_close": sum(1 for d, _ in seps.values() if d < separation_m()),
                    "near": c.get("near_misses", 0), "holds": c.get("traffic_holds", 0),
                    "make_way": c.get("traffic_make_way", 0), "detours": c.get("traffic_detours", 0),
                    "short": c.get("traffic_hold_short", 0), "stalls": c.get("traffic_stalls", 0),
                    "sim_s": (fleet.t - 1.0e9) * fleet.speedup})
        log.info("dense seed %d: %s", seed, out[-1])
    return out


def run(quick: bool) -> list[Section]:
    logging.getLogger("dispatcher").setLevel(logging.WARNING)
    logging.getLogger("cart_agent").setLevel(logging.WARNING)
    log.info("planning time with 20 active carts")
    pt = planning_time(quick)
    t = np.array(pt["times"])
    s1 = Section("Traffic: planning a new ride into a fleet of 20 active carts")
    s1.add(f"{len(t)} requests into a fleet of 21 carts, {pt['busy']} of them driving rides: each request is "
           "matched to the free cart, routed (guided segmented A*, landmark heuristic) and fitted into the "
           "reservation table of the others (timed holds, a detour, or idle carts asked to make way), then cancelled "
           "again so that every trial meets the same fleet. Time of the whole `Dispatcher.request` call:")
    s1.add()
    s1.table(["p50 ms", "p95 ms", "max ms", "goal p95", "assigned at once", "fits tried", "fits that failed first"],
             [[float(np.percentile(t, 50)), float(np.percentile(t, 95)), float(t.max()), "<= 100 ms",
               f"{pt['assigned']}/{pt['n']}", pt["plans"], pt["failures"]]])
    log.info("delay with and without conflict avoidance")
    d = delay(quick)
    s2 = Section("Traffic: the delay conflict avoidance adds against independent routes")
    s2.add("The same seeded stream of rides on the default course (a new request every 10 simulated seconds), "
           "run with every cart planned alone and with space-time reservations. Trip = request to completion, "
           "simulated seconds. Closest approach: minimum centre distance of any two carts over the run (bodies are "
           f"1 m apart at {2 * 1.342 + 1:.2f} m).")
    s2.add()
    rows = []
    for traffic in (False, True):
        r = d[traffic]
        c = r["counters"]
        rows.append(["reservations" if traffic else "independent", f"{r['completed']}/{r['rides']}", r["trip_mean"],
                     r["trip_p95"], r["closest"], r["violating_pairs"],
                     f"{c.get('traffic_holds', 0)} / {c.get('traffic_detours', 0)} / {c.get('traffic_make_way', 0)}"
                     f" / {c.get('traffic_hold_short', 0)}", c.get("near_misses", 0)])
    s2.table(["planning", "completed", "trip mean s", "trip p95 s", "closest approach m", "pairs too close",
              "holds / detours / make-way / stops short", "near misses seen by the dispatcher"], rows)
    on, off = d[True], d[False]
    s2.add(f"Conflict avoidance adds {on['trip_mean'] - off['trip_mean']:+.1f} s ({(on['trip_mean'] / off['trip_mean'] - 1) * 100:+.1f}%) "
           f"to the mean trip and {on['trip_p95'] - off['trip_p95']:+.1f} s to the p95; "
           + ("it removes every close approach" if on["violating_pairs"] == 0 else
              f"**{on['violating_pairs']} pairs still came closer than the margin** (a bug to fix)")
           + f" ({off['violating_pairs']} pairs came closer than the margin without it).")
    log.info("dense traffic, several seeds")
    rows = dense(quick)
    s3 = Section("Traffic: dense runs, several seeds")
    s3.add("14 carts, 40 rides per run (a new rider every 10 simulated seconds, seeded random trips between the "
           "course's places), traffic on; closest approach from the carts' simulated positions every 0.1 s, "
           f"against the separation of {2 * 1.342 + 1:.2f} m. Stops short and stalls are the last resorts "
           "(a cart stopped because no clear route existed; a ride or cart reported to the operator after 120 s).")
    s3.add()
    s3.table(["seed", "completed", "closest approach m", "pairs too close", "near misses", "holds", "make-way",
              "detours", "stops short", "stalls reported", "simulated s"],
             [[r["seed"], f"{r['completed']}/{r['rides']}", r["closest"], r["too_close"], r["near"], r["holds"],
               r["make_way"], r["detours"], r["short"], r["stalls"], r["sim_s"]] for r in rows])
    done = sum(r["completed"] for r in rows)
    total = sum(r["rides"] for r in rows)
    s3.add(f"In all: {done}/{total} rides completed, {sum(r['too_close'] for r in rows)} pairs closer than the "
           f"separation, closest approach {min(r['closest'] for r in rows):.2f} m.")
    return [s1, s2, s3]
