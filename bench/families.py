"""Segmented A* on every kind of map: the paper's line split and the guided split against exact A*.

Part ``families`` of ``python -m bench.run``. Maps: the default course's planning grid, the five generated
families of :mod:`planner.mapgen` at 1000 x 720 cells (free cells cost 1, obstacles impassable; seed 1), and the
real course (``crescent-hill``, an OpenStreetMap import) when it is installed. On each, 100 seeded queries
between cells of the main region more than 500 cells apart (straight line); for each query exact A* and the
line and guided splits at N = 2, 4, 6, 8 (every search with the octile heuristic) are timed side by side: the
median of 3 interleaved runs after an untimed one (1 in quick mode, with 10 queries). Speed-up = exact time /
segmented time on the same query; overhead = path cost over the optimum. The guided split's time includes its
coarse route; its block graph is built once per map beforehand (build time in the table).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

import planner
from planner import CostGrid, astar, mapgen, segmented_astar
from planner.segmented import default_block_size

from .planner import SEG_NS, SPLITS, long_queries, measure, ms, overhead, pct, xr
from .report import DOCS, Section, median

log = logging.getLogger("bench.families")

ROWS, COLS = 720, 1000
MIN_DIST = 500.0
REAL_COURSE = "crescent-hill"
IMAGE = "planner-families-worst-guided.png"


def maps() -> list[tuple[str, Callable[[], CostGrid], str]]:
    """(name, grid factory, note) for every map of the part."""
    def course_grid(name):
        return lambda: planner.load_course(name).planning_grid().grid

    out = [("default course", course_grid("default"), "the built-in 9-hole course (terrain costs 1 to 5)")]
    notes = {"open": "open terrain with scattered obstacles", "city": "city streets 2-8 cells wide, alleys",
             "caves": "caverns joined by winding 1-2 cell corridors", "warehouse": "racks with 1-3 cell aisles",
             "maze": "perfect maze, 2-cell corridors"}
    for fam in mapgen.FAMILIES:
        out.append((fam, lambda fam=fam: CostGrid(mapgen.make(fam, ROWS, COLS, seed=1)), notes[fam]))
    try:
        planner.load_course(REAL_COURSE)
        out.append((REAL_COURSE, course_grid(REAL_COURSE), "the real course (OSM import)"))
    except planner.CourseError:
        log.info("no course %r installed: the real course is left out", REAL_COURSE)
    return out


def main_component(grid: CostGrid) -> int:
    sizes = np.bincount(grid.components.ravel())
    sizes[0] = 0
    return int(np.argmax(sizes))


def bench_map(name: str, grid: CostGrid, n_queries: int, reps: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    graph = grid.block_graph(default_block_size(grid))
    build_s = time.perf_counter() - t0
    queries = long_queries(grid, main_component(grid), n_queries, MIN_DIST, seed=5)
    variants = [(sp, n) for sp in SPLITS for n in SEG_NS]
    s0, t0_ = queries[0]
    astar(grid, s0, t0_, heuristic="octile")
    for sp, n in variants:
        segmented_astar(grid, s0, t0_, segments=n, split=sp, heuristic="octile")
    speed = {v: [] for v in variants}
    over = {v: [] for v in variants}
    exact_t: list[float] = []
    worst = (-1.0, None)
    t_start = time.perf_counter()
    for i, (s, t) in enumerate(queries):
        fns: dict[str, Callable[[], Any]] = {"exact": lambda s=s, t=t: astar(grid, s, t, heuristic="octile")}
        for sp, n in variants:
            fns[f"{sp}{n}"] = lambda s=s, t=t, sp=sp, n=n: segmented_astar(grid, s, t, segments=n, split=sp,
                                                                             heuristic="octile")
        res, tm = measure(fns, reps)
        opt = res["exact"].cost
        exact_t.append(tm["exact"])
        for sp, n in variants:
            speed[(sp, n)].append(tm["exact"] / tm[f"{sp}{n}"])
            over[(sp, n)].append(overhead(res[f"{sp}{n}"].cost, opt))
        if over[("guided", 6)][-1] > worst[0]:
            worst = (over[("guided", 6)][-1], {"exact": res["exact"], "line": res["line6"], "guided": res["guided6"]})
        if (i + 1) % 25 == 0 or i + 1 == len(queries):
            log.info("  %s: %d/%d queries (%.0f s)", name, i + 1, len(queries), time.perf_counter() - t_start)
    return {"name": name, "grid": grid, "speed": speed, "over": over, "exact_t": exact_t, "build_s": build_s,
            "nodes": len(graph.cells), "edges": len(graph.weights), "graph_mb": graph.nbytes / 2**20,
            "block": graph.factor, "worst": worst, "queries": len(queries)}


def _image(results: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    cols = 4
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), constrained_layout=True)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    for ax, r in zip(axes.ravel(), results, strict=False):
        grid = r["grid"]
        img = np.where(np.isfinite(grid.cost), 1.0 - 0.5 * (grid.cost - grid.min_cost) / max(grid.max_cost, 1.0), 0.0)
        ax.imshow(img, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        _, paths = r["worst"]
        opt = paths["exact"].cost
        pts = np.vstack([p.cells for p in paths.values()])
        (r0, c0), (r1, c1) = pts.min(axis=0) - 25, pts.max(axis=0) + 25
        for key, style in (("exact", dict(color="#ff2020", lw=1.8)), ("line", dict(color="#ff9900", lw=0.9)),
                           ("guided", dict(color="#00b0ff", lw=1.0, ls="--"))):
            p = paths[key]
            ax.plot(p.cells[:, 1], p.cells[:, 0], label=f"{key}: {pct(overhead(p.cost, opt), 1)}", **style)
        ax.set_xlim(max(c0, 0), min(c1, grid.cols - 1))
        ax.set_ylim(min(r1, grid.rows - 1), max(r0, 0))
        ax.legend(loc="lower left", fontsize=7, framealpha=0.85)
        ax.set_title(f"{r['name']}: worst guided N = 6 query", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("exact A* (red), line split (orange) and guided split (blue, dashed), N = 6, on the query where the "
                 "guided split did worst", fontsize=10)
    (DOCS / "images").mkdir(parents=True, exist_ok=True)
    fig.savefig(DOCS / "images" / IMAGE, dpi=80)
    plt.close(fig)


def run(quick: bool) -> list[Section]:
    n_queries, reps = (10, 1) if quick else (100, 3)
    t_all = time.perf_counter()
    results = []
    names = []
    for name, make, note in maps():
        log.info("families: %s", name)
        t0 = time.perf_counter()
        grid = make()
        log.info("  map made in %.1f s", time.perf_counter() - t0)
        r = bench_map(name, grid, n_queries, reps)
        r["note"] = note
        results.append(r)
        names.append(name)
    sec = Section("Planner: segmented A* on every kind of map")
    sec.add(__doc__.split("\n\n", 1)[1].replace("\n", " ").strip())
    sec.add("")
    if REAL_COURSE not in names:
        sec.add(f"The real course (`{REAL_COURSE}`, the OSM import) was not installed when this ran (it was not on "
                "main yet): the generated families stand in for it.")
        sec.add("")
    rows = []
    for r in results:
        g6, l6 = ("guided", 6), ("line", 6)
        go, lo = r["over"][g6], r["over"][l6]
        rows.append([r["name"], f"{r['grid'].cols} x {r['grid'].rows}", ms(median(r["exact_t"])),
                     xr(median(r["speed"][g6])), f"{np.percentile(r['speed'][g6], 10):.2f}x",
                     f"{pct(median(go), 2)} / {pct(float(np.percentile(go, 90)), 2)} / {pct(max(go), 2)}",
                     xr(median(r["speed"][l6])),
                     f"{pct(median(lo), 2)} / {pct(float(np.percentile(lo, 90)), 2)} / {pct(max(lo), 2)}",
                     f"{sum(a > b + 1e-9 for a, b in zip(go, lo, strict=True))} / {len(go)} (by at most "
                     f"{max([a - b for a, b in zip(go, lo, strict=True)] + [0.0]):.2f} points)"])
    sec.add("### N = 6 on every map")
    sec.add("")
    sec.table(["map", "cells", "exact A* ms (median)", "guided speed-up (median)", "guided speed-up (10th pct)",
               "guided overhead median / p90 / worst", "line speed-up (median)", "line overhead median / p90 / worst",
               "queries where guided is dearer than line"], rows)
    goals = []
    for r in results:
        g6 = ("guided", 6)
        worst_ok = max(r["over"][g6]) <= 2.0
        speed_ok = median(r["speed"][g6]) >= 3.0
        line_ok = (median(r["over"][g6]) <= median(r["over"][("line", 6)]) + 1e-9
                   and max(r["over"][g6]) <= max(r["over"][("line", 6)]) + 1e-9)
        goals.append(f"{r['name']}: worst {pct(max(r['over'][g6]), 2)} ({'met' if worst_ok else 'NOT met'}), "
                     f"{xr(median(r['speed'][g6]))} ({'met' if speed_ok else 'NOT met'}), median and worst no worse "
                     f"than line: {'yes' if line_ok else 'NO'}")
    sec.add("**Goals (guided, N = 6: worst at most 2% over the optimum, at least 3x faster than exact A* with the "
            "octile heuristic, never worse than the line split)**: " + "; ".join(goals) + ".")
    sec.add("")
    _image(results)
    sec.add(f"![the worst guided query on each map](images/{IMAGE})")
    sec.add("")
    for r in results:
        sec.add(f"### {r['name']} ({r['note']})")
        sec.add("")
        sec.add(f"{r['grid'].cols} x {r['grid'].rows} cells, {r['grid'].passable_cells:,} passable; {r['queries']} "
                f"queries; exact A* {ms(median(r['exact_t']))} ms per query (median). Block graph: blocks of "
                f"{r['block']} x {r['block']} cells, {r['nodes']:,} entrance nodes, {r['edges']:,} edges, "
                f"{r['graph_mb']:.1f} MiB, built in {r['build_s']:.2f} s.")
        sec.add("")
        rows = []
        for sp in SPLITS:
            for n in SEG_NS:
                ov, spd = r["over"][(sp, n)], r["speed"][(sp, n)]
                rows.append([sp, n, xr(median(spd)), f"{np.percentile(spd, 10):.2f}x", pct(median(ov), 2),
                             pct(float(np.percentile(ov, 90)), 2), pct(max(ov), 2), f"{sum(o > 2.0 for o in ov)}"])
        sec.table(["split", "N", "speed-up (median)", "speed-up (10th pct)", "overhead median", "overhead p90",
                   "overhead worst", "queries > 2% over"], rows)
    sec.add(f"Part ran in {time.perf_counter() - t_all:.0f} s ({'quick' if quick else 'full'} mode).")
    return [sec]


