"""Courses benchmark: the real course imported from OpenStreetMap (crescent-hill) beside the generated ``default``.

Part ``courses`` of ``python -m bench.run``. On each course, side by side in one run:

1. Import and check: ``planner.osm.import_osm`` of the extract and ``planner.check.check_course`` (seconds).
2. Planning: exact A*, the paper's line split and the guided split (N = 6) on the course's planning grid, on
   seeded long queries (reachable cells more than 500 m apart) and on the golfers' trips between its places
   (``dispatcher.demo.course_trips``): time against exact A* and path cost and length against the optimum.
3. The fleet: the real dispatcher and cart cores in one process (tests/unit/fleet_sim.py), traffic on, the same
   number of carts and the same seeded stream of the course's trips, a rider every 10 simulated seconds: wait
   (request to boarding) and trip (boarding to drop-off) times in simulated seconds, rides completed, closest
   approach of two carts.

Nothing here asserts a timing; ratios are measured side by side in the same run.
"""

from __future__ import annotations

import logging
import random
import sys
import time
from pathlib import Path

import numpy as np

from planner import astar, load_course, segmented_astar

from .planner import long_queries, measure, ms, overhead, pct, xr
from .report import Section, median

ROOT = Path(__file__).resolve().parent.parent
log = logging.getLogger("bench.courses")

COURSES = ("default", "crescent-hill")
MIN_DIST_M = 500.0
N = 6


def path_length_m(path, res: float) -> float:
    d = np.abs(np.diff(np.asarray(path.cells, dtype=np.int64), axis=0))
    return float(np.sum(np.where(d.sum(axis=1) == 2, np.sqrt(2.0), 1.0))) * res


def import_and_check() -> dict:
    from planner.check import check_course
    from planner.generator import OSM_SOURCES
    from planner.osm import import_osm

    t0 = time.perf_counter()
    result = import_osm(OSM_SOURCES / "crescent-hill.osm", course_name="crescent-hill")
    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    report = check_course(result.course)
    t_check = time.perf_counter() - t0
    return {"import_s": t_import, "check_s": t_check, "issues": len(result.report.issues),
            "places": len(result.course.places), "problems": len(report.problems), "warnings": len(report.warnings),
            "cells": result.course.rows * result.course.cols}


def planning(name: str, reps: int, n_long: int) -> dict:
    from dispatcher.demo import course_trips

    course = load_course(name)
    pg = course.planning_grid()
    g = pg.grid
    res = course.resolution_m
    sets = {"long": long_queries(g, pg.main_component, n_long, MIN_DIST_M / res, seed=5),
            "trips": [(pg.cell_of(a), pg.cell_of(b)) for a, b in course_trips(course.places)[0]]}
    s0, t0_ = sets["long"][0]
    astar(pg, s0, t0_, heuristic="octile")
    for split in ("line", "guided"):  # warm-up: JIT, work arrays, the guided split's block graph
        segmented_astar(pg, s0, t0_, segments=N, split=split, heuristic="octile")
    out = {"cells": g.rows * g.cols, "passable": g.passable_cells}
    for kind, queries in sets.items():
        rows = {"exact": [], "line": [], "guided": []}
        for s, t in queries:
            fns = {"exact": lambda s=s, t=t: astar(pg, s, t, heuristic="octile"),
                   "line": lambda s=s, t=t: segmented_astar(pg, s, t, segments=N, split="line", heuristic="octile"),
                   "guided": lambda s=s, t=t: segmented_astar(pg, s, t, segments=N, split="guided",
                                                              heuristic="octile")}
            got, tm = measure(fns, reps)
            opt, opt_len = got["exact"].cost, path_length_m(got["exact"], res)
            for k in rows:
                rows[k].append((tm[k], tm["exact"] / tm[k], overhead(got[k].cost, opt),
                                path_length_m(got[k], res) / opt_len - 1.0 if opt_len else 0.0, opt_len))
        out[kind] = rows
        log.info("  %s: %s queries on %s", kind, len(queries), name)
    return out


def fleet(name: str, n_carts: int, n_rides: int, seed: int) -> dict:
    sys.path.insert(0, str(ROOT))
    from dispatcher.core import Config
    from dispatcher.demo import ride_stream, start_places
    from planner.traffic import min_separation, separation_m
    from tests.unit.fleet_sim import Fleet

    course = load_course(name)
    names = sorted(course.places)
    starts = start_places(names)
    cfg = Config(site="bench", speedup=5.0, settle_s=0.0, boarding_s=20.0, alighting_s=15.0, traffic=True)
    f = Fleet({f"c{i:02d}": starts[i % len(starts)] for i in range(n_carts)}, speedup=5.0, on_course=course, cfg=cfg)
    f.record = True
    rng = random.Random(seed)
    rides = []
    t_wall = time.perf_counter()
    for i, (a, b) in enumerate(ride_stream(rng, n_rides, names)):
        rides.append(f.request(a, b, f"b-{i}").ride_id)
        f.run_until(lambda: False, max_s=2.0, dt=0.05)  # a new rider every 10 simulated seconds
    f.run_until(lambda: f.done(*rides), max_s=1500, dt=0.05)
    waits, trips = [], []
    for r in rides:
        h = dict((s, t) for s, t in reversed(f.core.rides[r].history))  # first time of each state
        if f.core.rides[r].state == "completed":
            waits.append((h["boarding"] - h["requested"]) * f.speedup)
            trips.append((h["completed"] - h["boarding"]) * f.speedup)
    seps = min_separation(f.track_arrays(), dt=0.1)
    c = f.core.counters
    return {"rides": len(rides), "completed": len(trips), "waits": waits, "trips": trips,
            "closest": min(d for d, _ in seps.values()), "too_close": sum(d < separation_m() for d, _ in seps.values()),
            "holds": c.get("traffic_holds", 0), "detours": c.get("traffic_detours", 0),
            "make_way": c.get("traffic_make_way", 0), "wall_s": time.perf_counter() - t_wall}


def run(quick: bool) -> list[Section]:
    logging.getLogger("dispatcher").setLevel(logging.WARNING)
    logging.getLogger("cart_agent").setLevel(logging.WARNING)
    t_all = time.perf_counter()
    reps, n_long = (1, 6) if quick else (3, 40)
    n_carts, n_rides, seeds = (4, 10, (1,)) if quick else (6, 30, (1, 2, 3))
    log.info("courses bench: import and check crescent-hill")
    ic = import_and_check()
    plan = {}
    for name in COURSES:
        log.info("planning on %s", name)
        plan[name] = planning(name, reps, n_long)
    runs = {}
    for name in COURSES:
        runs[name] = []
        for seed in seeds:
            log.info("fleet on %s, seed %d", name, seed)
            runs[name].append(fleet(name, n_carts, n_rides, seed))
            log.info("  %s", {k: v for k, v in runs[name][-1].items() if k not in ("waits", "trips")})

    s1 = Section("Courses: a real course from OpenStreetMap beside the generated one")
    s1.add(f"`crescent-hill` is imported from the OpenStreetMap extract in `planner/data/osm` (© OpenStreetMap "
           f"contributors, ODbL): {ic['cells']:,} cells at 1 m, {ic['places']} places, {ic['issues']} items in the "
           f"import report. `import_osm` took {ic['import_s']:.2f} s and `check_course` {ic['check_s']:.2f} s "
           f"({ic['problems']} problems, {ic['warnings']} warnings). Mode: {'quick' if quick else 'full'}; part ran in "
           f"{time.perf_counter() - t_all:.0f} s.")
    s1.add()
    rows = []
    for name in COURSES:
        p = plan[name]
        rows.append([name, f"{p['cells']:,}", f"{p['passable']:,}"])
    s1.table(["course", "cells", "cells with room for the cart"], rows)

    s2 = Section("Courses: exact, line-split and guided-split A* on both courses")
    s2.add(f"Exact A* (octile heuristic) against segmented A* with N = {N}, the paper's line split and the guided "
           f"split, on the course's footprint-inflated planning grid, median of {reps} interleaved timed runs per "
           f"query after an untimed one. Long: {n_long} seeded pairs of reachable cells more than {MIN_DIST_M:.0f} m "
           "apart. Trips: every golfers' trip between the course's places that the demo makes (`course_trips`). "
           "Speed-up = exact time / segmented time on the same query (median of the per-query ratios); cost "
           "overhead = path cost over the optimum; length = path length over the optimal path's length "
           "(median / worst).")
    s2.add()
    rows = []
    facts = {}
    for name in COURSES:
        for kind in ("long", "trips"):
            r = plan[name][kind]
            n = len(r["exact"])
            opt_len = median([x[4] for x in r["exact"]])
            for method in ("exact", "line", "guided"):
                xs = r[method]
                over = [x[2] for x in xs]
                length = [x[3] * 100 for x in xs]
                speed = median([x[1] for x in xs])
                facts[(name, kind, method)] = (speed, max(over))
                rows.append([name, f"{kind} ({n}, {opt_len:.0f} m)", method, ms(median([x[0] for x in xs])),
                             "1x (reference)" if method == "exact" else xr(speed),
                             f"{pct(median(over), 2)} / {pct(max(over), 2)}",
                             f"{pct(median(length), 2)} / {pct(max(length), 2)}",
                             f"{sum(o > 2.0 for o in over)} / {n}"])
    s2.table(["course", "queries (n, median optimal length)", "method", "median ms", "speed-up vs exact",
              "cost overhead median / worst", "length over optimal median / worst", "queries > 2% dearer"], rows)
    g_d, g_c = facts[("default", "long", "guided")], facts[("crescent-hill", "long", "guided")]
    l_d, l_c = facts[("default", "long", "line")], facts[("crescent-hill", "long", "line")]
    s2.add(f"Guided split, long queries: {xr(g_c[0])} faster than exact A* on crescent-hill (worst overhead "
           f"{pct(g_c[1], 2)}) against {xr(g_d[0])} on default (worst {pct(g_d[1], 2)}); the line split: "
           f"{xr(l_c[0])} (worst {pct(l_c[1], 2)}) against {xr(l_d[0])} (worst {pct(l_d[1], 2)}). The golfers' "
           "trips are short (tens of metres to a few hundred), where splitting a search only adds work: there the "
           "segmented searches are slower than exact A*. Cost is what the planner minimises; a path can be shorter "
           "than the optimum and dearer (the line split cutting across the rough) or longer and as cheap (keeping "
           "to the cart path), hence the two columns.")
    s2.add()

    s3 = Section("Courses: the fleet's wait and trip times on both courses")
    s3.add(f"{n_carts} carts, {n_rides} rides per run, seeds {', '.join(map(str, seeds))}: the demo's seeded stream of "
           "the course's own trips (`dispatcher.demo.ride_stream`), a new rider every 10 simulated seconds, traffic on "
           "(space-time reservations), boarding 20 s and alighting 15 s; carts start at the demo's start places. "
           "Times in simulated seconds over every completed ride of the runs; closest approach from the carts' "
           f"simulated positions every 0.1 s (separation {2 * 1.342 + 1:.2f} m).")
    s3.add()
    rows = []
    for name in COURSES:
        rs = runs[name]
        waits = [w for r in rs for w in r["waits"]]
        trips = [t for r in rs for t in r["trips"]]
        rows.append([name, f"{sum(r['completed'] for r in rs)}/{sum(r['rides'] for r in rs)}",
                     float(np.mean(waits)), float(np.percentile(waits, 95)), float(np.mean(trips)),
                     float(np.percentile(trips, 95)), min(r["closest"] for r in rs), sum(r["too_close"] for r in rs),
                     f"{sum(r['holds'] for r in rs)} / {sum(r['detours'] for r in rs)} / "
                     f"{sum(r['make_way'] for r in rs)}", sum(r["wall_s"] for r in rs)])
    s3.table(["course", "completed", "wait mean s", "wait p95 s", "trip mean s", "trip p95 s", "closest approach m",
              "pairs too close", "holds / detours / make-way", "wall s"], rows)
    d, c = rows
    s3.add(f"On the real course the mean wait is {c[2] / d[2]:.2f}x and the mean trip {c[4] / d[4]:.2f}x those on "
           f"default; {c[1]} against {d[1]} rides completed, closest approach {c[6]:.2f} m against {d[6]:.2f} m. "
           f"A rider every 10 s is more than {n_carts} carts can serve at once (a ride takes a pickup drive, "
           "35 s of boarding and alighting and the trip), so riders queue and the waits grow over a run alike on "
           "both courses: they compare the courses, not a fleet size.")
    return [s1, s2, s3]
