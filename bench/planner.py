"""Planner benchmarks: exact A* against other libraries, the paper's tables, segmented A*, memory and start-up.

Part ``planner`` of ``python -m bench.run``. Every timing is the median of several repetitions after an untimed
warm-up, and every comparison is measured side by side in the same run on the same queries; nothing here asserts
a timing (the goals are reported as met or not). Path costs are always recomputed under fairway's cost model
(:func:`planner.path_cost`: 8 neighbours, a move costs its length, 1 or sqrt 2, times the cost of the cell
entered, no corner cutting), so a faster solver that returns a worse (or illegal) path shows it.
"""

from __future__ import annotations

import gc
import heapq
import json
import logging
import math
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

import planner
from planner import CostGrid, astar, load_course, path_cost, segmented_astar
from planner import workspace as ws_mod
from planner.generator import PAPER_QUERIES

from .report import DOCS, ROOT, Section, median

log = logging.getLogger("bench.planner")

SQRT2 = math.sqrt(2.0)
IMAGES = DOCS / "images"
PAPER_IMAGE = "planner-paper-paths.png"
CURVE_IMAGE = "planner-segmented-vs-n.png"
WORST_IMAGE = {"line": "planner-default-worst-line-split.png", "guided": "planner-default-worst-guided-split.png"}

# The paper's figures (Chen et al., Tables 1 and 2): time saved vs traditional A*, per query, N = 2, 4, 6.
PAPER_SAVED = {2: (49, 49, 46), 4: (55, 53, 62), 6: (64, 62, 71)}
PAPER_TABLE1 = ((0.1583, 0.0800), (0.1246, 0.0633), (0.1736, 0.0928))  # A* s, improved A* s (N = 2)


@dataclass(frozen=True)
class Config:
    quick: bool
    reps: int  # timed repetitions of a fast solver per query (after one untimed warm-up call)
    default_queries: int  # part 1, default course
    slow_queries: int  # part 1, networkx / pure Python / pathfinding (the first queries of the default set)
    slow_reps: int
    big_queries: int  # part 1, 4000 x 4000 course
    big_reps: int
    big_min_dist: float  # part 1, 4000 x 4000 course: query length (straight line, cells)
    paper_repeat: int  # part 2: batches per variant (each batch >= paper_batch_s)
    paper_batch_s: float
    seg_queries: int  # part 3
    seg_reps: int
    cold_runs: int  # part 4: fresh processes per cache state


FULL = Config(False, reps=5, default_queries=20, slow_queries=4, slow_reps=3, big_queries=8, big_reps=3,
              big_min_dist=2000.0, paper_repeat=9, paper_batch_s=0.05, seg_queries=100, seg_reps=3, cold_runs=2)
QUICK = Config(True, reps=2, default_queries=5, slow_queries=1, slow_reps=1, big_queries=1, big_reps=1,
               big_min_dist=600.0, paper_repeat=3, paper_batch_s=0.01, seg_queries=8, seg_reps=1, cold_runs=1)

DEFAULT_MIN_DIST = 500.0
QUICK_SLOW_DIST = 150.0
BIG_SIZE = 4000
SEG_NS = (2, 4, 6, 8)
SPLITS = ("line", "guided")
HEURS = ("octile", "landmarks")


# --- helpers -----------------------------------------------------------------------------------------------
def long_queries(grid: CostGrid, component: int, n: int, min_dist: float, seed: int) -> list[tuple[tuple, tuple]]:
    """``n`` seeded (start, goal) pairs of cells of one connected component, more than ``min_dist`` cells apart."""
    rng = np.random.default_rng(seed)
    cells = np.flatnonzero(grid.components.ravel() == component)
    out: list[tuple[tuple, tuple]] = []
    while len(out) < n:
        a, b = cells[rng.integers(cells.size, size=2)]
        (ar, ac), (br, bc) = divmod(int(a), grid.cols), divmod(int(b), grid.cols)
        if math.hypot(ar - br, ac - bc) > min_dist:
            out.append(((ar, ac), (br, bc)))
    return out


def measure(fns: dict[str, Callable[[], Any]], reps: int, warm: bool = True) -> tuple[dict[str, Any], dict[str, float]]:
    """Run each function once for its result (untimed when ``warm``), then ``reps`` interleaved timed rounds.

    Returns (results, median seconds per call). Interleaving spreads the noise of a shared machine over all
    the solvers alike.
    """
    results: dict[str, Any] = {}
    times: dict[str, list[float]] = {k: [] for k in fns}
    for k, fn in fns.items():
        t0 = time.perf_counter()
        results[k] = fn()
        if not warm:
            times[k].append(time.perf_counter() - t0)
    for _ in range(reps - (0 if warm else 1)):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return results, {k: median(v) for k, v in times.items()}


def batch_times(fns: dict[str, Callable[[], Any]], repeat: int, batch_s: float) -> dict[str, float]:
    """Median seconds per call of very short functions, timed in batches of at least ``batch_s`` seconds.

    The batches of all the functions are interleaved (one batch of each per round), so a change in the load of a
    shared machine hits them alike.
    """
    number = {}
    for k, fn in fns.items():
        fn()
        t0 = time.perf_counter()
        fn()
        number[k] = max(1, int(batch_s / max(time.perf_counter() - t0, 1e-7)))
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(number[k]):
                fn()
            out[k].append((time.perf_counter() - t0) / number[k])
    return {k: median(v) for k, v in out.items()}


def relaxed_cost(cost: np.ndarray, cells: np.ndarray) -> float:
    """Cost under fairway's step model but with corner cutting allowed (to price paths that cut corners)."""
    cells = np.asarray(cells, dtype=np.int64)
    d = np.abs(np.diff(cells, axis=0))
    step = np.where(d.sum(axis=1) == 2, SQRT2, 1.0)
    return float(np.sum(step * cost[cells[1:, 0], cells[1:, 1]]))


def corner_cuts(cost: np.ndarray, cells: np.ndarray) -> int:
    """Diagonal moves of a path that squeeze past an impassable cell (illegal in fairway's model)."""
    cells = np.asarray(cells, dtype=np.int64)
    a, b = cells[:-1], cells[1:]
    diag = np.abs(b - a).sum(axis=1) == 2
    side1 = cost[a[:, 0], b[:, 1]]
    side2 = cost[b[:, 0], a[:, 1]]
    return int(np.sum(diag & ~((side1 < np.inf) & (side2 < np.inf))))


def turns(cells: np.ndarray) -> int:
    """Direction changes along a cell path (a smoothness measure)."""
    d = np.diff(np.asarray(cells, dtype=np.int64), axis=0)
    return int(np.sum(np.any(d[1:] != d[:-1], axis=1))) if len(d) > 1 else 0


def pct(x: float, digits: int = 1) -> str:
    if not math.isfinite(x):
        return "inf"
    v = round(x, digits)
    return f"{v + 0.0:.{digits}f}%"  # + 0.0 turns -0.0 into 0.0


def ms(seconds: float) -> str:
    v = seconds * 1e3
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}" if v >= 1 else f"{v:.3f}"


def xr(ratio: float) -> str:
    return f"{ratio:.2f}x" if ratio < 10 else f"{ratio:.0f}x"


def overhead(cost: float, optimum: float) -> float:
    return (cost / optimum - 1.0) * 100.0 if math.isfinite(cost) else math.inf


# --- competitors -------------------------------------------------------------------------------------------
def python_astar(flat: list[float], rows: int, cols: int, start: tuple, goal: tuple, hscale: float):
    """Plain pure-Python heapq A* under fairway's cost model (octile heuristic times the cheapest cost).

    Lazy deletion (stale heap entries skipped when popped); a closed cell is never reopened (the heuristic is
    consistent). Returns (cells as (K, 2) array, expanded) or (None, expanded).
    """
    inf = math.inf
    k = SQRT2 - 1.0
    n = rows * cols
    s = start[0] * cols + start[1]
    t = goal[0] * cols + goal[1]
    gr, gc = goal
    g = [inf] * n
    parent = [-1] * n
    closed = bytearray(n)
    g[s] = 0.0
    dr, dc = abs(start[0] - gr), abs(start[1] - gc)
    heap = [(hscale * (dr + k * dc if dr > dc else dc + k * dr), s)]
    pop, push = heapq.heappop, heapq.heappush
    expanded = 0
    found = False
    while heap:
        _, cur = pop(heap)
        if closed[cur]:
            continue
        closed[cur] = 1
        expanded += 1
        if cur == t:
            found = True
            break
        r, c = divmod(cur, cols)
        gcur = g[cur]
        up = r > 0 and flat[cur - cols] < inf
        down = r < rows - 1 and flat[cur + cols] < inf
        left = c > 0 and flat[cur - 1] < inf
        right = c < cols - 1 and flat[cur + 1] < inf
        for ok, nb, step in ((up, cur - cols, 1.0), (right, cur + 1, 1.0), (down, cur + cols, 1.0),
                             (left, cur - 1, 1.0), (up and right, cur - cols + 1, SQRT2),
                             (down and right, cur + cols + 1, SQRT2), (down and left, cur + cols - 1, SQRT2),
                             (up and left, cur - cols - 1, SQRT2)):
            if not ok or closed[nb]:
                continue
            w = flat[nb]
            if w == inf:
                continue
            ng = gcur + step * w
            if ng < g[nb]:
                g[nb] = ng
                parent[nb] = cur
                nr, nc = divmod(nb, cols)
                dr, dc = abs(nr - gr), abs(nc - gc)
                push(heap, (ng + hscale * (dr + k * dc if dr > dc else dc + k * dr), nb))
    if not found:
        return None, expanded
    out = [t]
    while out[-1] != s:
        out.append(parent[out[-1]])
    out.reverse()
    return np.array([divmod(x, cols) for x in out], dtype=np.int64), expanded


def pyastar2d_model_pops(flat: list[float], rows: int, cols: int, start: tuple, goal: tuple) -> int:
    """Heap pops of pyastar2d's search, re-enacted in Python (its source, ``astar.cpp``, does not count them).

    Its model: 8 neighbours with corner cutting, a move costs the weight of the cell entered, Chebyshev
    heuristic, lazy deletion with no closed set (a stale entry is expanded again). Used only to count work.
    """
    s = start[0] * cols + start[1]
    t = goal[0] * cols + goal[1]
    gr, gc = goal
    cost = [math.inf] * (rows * cols)
    cost[s] = 0.0
    heap = [(0.0, s)]
    pops = 0
    while heap:
        _, cur = heapq.heappop(heap)
        if cur == t:
            break
        pops += 1
        r, c = divmod(cur, cols)
        base = cost[cur]
        for nr in (r - 1, r, r + 1):
            if not 0 <= nr < rows:
                continue
            for nc in (c - 1, c, c + 1):
                if 0 <= nc < cols and (nr != r or nc != c):
                    nb = nr * cols + nc
                    new = base + flat[nb]
                    if new < cost[nb]:
                        cost[nb] = new
                        heapq.heappush(heap, (new + max(abs(nr - gr), abs(nc - gc)), nb))
    return pops


def networkx_graph(cost: np.ndarray):
    """The same 8-neighbour graph in networkx: nodes are flat cell indices, edges carry their step length.

    Undirected (a move's cost depends on the cell entered, so it is charged by a weight function, not stored),
    and a diagonal edge exists only when both cells beside it are passable (no corner cutting).
    """
    import networkx as nx

    rows, cols = cost.shape
    ok = cost < np.inf
    idx = np.arange(rows * cols).reshape(rows, cols)
    graph = nx.Graph()
    graph.add_nodes_from(idx[ok].tolist())
    h = ok[:, :-1] & ok[:, 1:]
    graph.add_edges_from(zip(idx[:, :-1][h].tolist(), idx[:, 1:][h].tolist(), strict=True), s=1.0)
    v = ok[:-1, :] & ok[1:, :]
    graph.add_edges_from(zip(idx[:-1, :][v].tolist(), idx[1:, :][v].tolist(), strict=True), s=1.0)
    sq = ok[:-1, :-1] & ok[:-1, 1:] & ok[1:, :-1] & ok[1:, 1:]
    graph.add_edges_from(zip(idx[:-1, :-1][sq].tolist(), idx[1:, 1:][sq].tolist(), strict=True), s=SQRT2)
    graph.add_edges_from(zip(idx[:-1, 1:][sq].tolist(), idx[1:, :-1][sq].tolist(), strict=True), s=SQRT2)
    return graph


def networkx_solver(graph, cost: np.ndarray, hscale: float):
    import networkx as nx

    cols = cost.shape[1]
    flat = cost.ravel().tolist()
    k = SQRT2 - 1.0

    def weight(u, v, d):
        return d["s"] * flat[v]

    def heuristic(u, v):
        dr = abs(u // cols - v // cols)
        dc = abs(u % cols - v % cols)
        return hscale * (dr + k * dc if dr > dc else dc + k * dr)

    def solve(s, t):
        nodes = nx.astar_path(graph, s[0] * cols + s[1], t[0] * cols + t[1], heuristic=heuristic, weight=weight)
        return np.array([divmod(x, cols) for x in nodes], dtype=np.int64)

    return solve


def pathfinding_solver(cost: np.ndarray):
    """python-pathfinding's AStarFinder, diagonal moves only when both side cells are free (no corner cutting).

    pathfinding 1.0.23 reads a cell's weight as ``float(matrix[y][x])`` (0 = obstacle), so fairway's costs are
    passed unchanged (1, 1.2, 3, 5); its move cost is step (1 or sqrt 2) x weight of the cell entered and its
    heuristic octile x the smallest weight: the same model as ours.
    """
    from pathfinding.core.diagonal_movement import DiagonalMovement
    from pathfinding.core.grid import Grid
    from pathfinding.finder.a_star import AStarFinder

    matrix = np.where(cost < np.inf, cost, 0.0)
    grid = Grid(matrix=matrix)
    finder = AStarFinder(diagonal_movement=DiagonalMovement.only_when_no_obstacle)

    def solve(s, t):
        path, runs = finder.find_path(grid.node(s[1], s[0]), grid.node(t[1], t[0]), grid)
        return np.array([(n.y, n.x) for n in path], dtype=np.int64), runs

    return solve, grid


# --- part 1: exact A* against other libraries --------------------------------------------------------------
@dataclass
class Row:
    name: str
    queries: int
    times: list[float]  # median s per query
    ratios: list[float]  # solver time / fairway astar time, per query
    overheads: list[float]  # % over the optimum under fairway's model (inf = illegal path)
    expanded: list[int] | None = None
    note: str = ""


def competitor_rows(rows: list[Row]) -> list[list]:
    out = []
    for r in rows:
        finite = [o for o in r.overheads if math.isfinite(o)]
        illegal = len(r.overheads) - len(finite)
        cost = f"{pct(median(finite), 2)} / {pct(max(finite), 2)}" if finite else "-"
        if illegal:
            cost += f" ({illegal} of {len(r.overheads)} illegal)"
        out.append([r.name, r.queries, ms(median(r.times)), xr(median(r.ratios)) if r.ratios else "1x (reference)",
                     f"{median(r.expanded):,.0f}" if r.expanded else "n/a", cost, r.note])
    return out


COMPETITOR_HEADER = ["solver", "queries", "median ms / query", "time vs fairway astar (median of per-query ratios)",
                     "expanded (median)", "path cost over optimum: median / worst", "notes"]


def _slow_row(name: str, solve, short, queries, ours, opt, reps: int, g, note: str) -> Row:
    """Time a slow solver (``solve(s, t) -> (cells, expanded or None)``) on ``queries``; warm it up first.

    fairway's ``ours(s, t)`` is timed in the same interleaved rounds, so the ratio holds even if the load of the
    machine changes between the parts of the run.
    """
    solve(*short)
    times, ratios, overs, expanded = [], [], [], []
    for i, (s, t) in enumerate(queries):
        res, tm = measure({"x": lambda s=s, t=t: solve(s, t), "ours": lambda s=s, t=t: ours(s, t)}, reps,
                          warm=False)
        cells, n = res["x"]
        times.append(tm["x"])
        ratios.append(tm["x"] / tm["ours"])
        overs.append(overhead(path_cost(g, cells), opt[i]))
        expanded.append(n)
        log.info("  %s query %d/%d: %.2f s (fairway %.3f s)", name.split()[0], i + 1, len(queries), tm["x"],
                 tm["ours"])
    return Row(name, len(queries), times, ratios, overs, None if None in expanded else expanded, note)


def _networkx_row(g, short, queries, ours, opt, reps: int) -> Row:
    log.info("part 1: networkx graph build")
    t0 = time.perf_counter()
    gc.disable()  # millions of small objects: the cyclic collector would only slow the build down
    try:
        graph = networkx_graph(g.cost)
    finally:
        gc.enable()
    build = time.perf_counter() - t0
    solve = networkx_solver(graph, g.cost, g.min_cost)
    log.info("  built in %.1f s (%d nodes, %d edges); %d queries x %d reps", build, graph.number_of_nodes(),
             graph.number_of_edges(), len(queries), reps)
    return _slow_row("networkx 3.6.1 `astar_path`", lambda s, t: (solve(s, t), None), short, queries, ours, opt,
                     reps, g, f"graph of {graph.number_of_nodes():,} nodes / {graph.number_of_edges():,} edges built "
                     f"once in {build:.1f} s (not counted); weight = function of the entered cell")


def _pathfinding_row(g, short, queries, ours, opt, reps: int) -> Row:
    log.info("part 1: pathfinding grid build")
    t0 = time.perf_counter()
    gc.disable()
    try:
        solve, grid = pathfinding_solver(g.cost)
    finally:
        gc.enable()
    build = time.perf_counter() - t0
    solve(*short)
    t0 = time.perf_counter()
    grid.cleanup()
    clean = time.perf_counter() - t0
    log.info("  built in %.1f s; %d queries x %d reps", build, len(queries), reps)
    return _slow_row("pathfinding 1.0.23 `AStarFinder`", solve, short, queries, ours, opt, reps, g,
                     f"float weights (no int mapping needed); grid of node objects built once in {build:.1f} s "
                     f"(not counted); each search first resets every node ({clean * 1e3:.0f} ms, counted)")


def bench_competitors(cfg: Config, default_pg, big_pg, lm_info: dict) -> tuple[Section, dict]:
    import pyastar2d

    sec = Section("Planner: exact A* against other libraries")
    facts: dict[str, Any] = {}
    g = default_pg.grid
    queries = long_queries(g, default_pg.main_component, cfg.default_queries, DEFAULT_MIN_DIST, seed=1)
    weights = g.cost.astype(np.float32)
    assert weights.min() >= 1.0, "pyastar2d needs every weight >= 1 (its heuristic assumes it)"
    astar(default_pg, *queries[0], heuristic="octile")  # warm-up (JIT or cache load, work arrays)
    astar(default_pg, *queries[0], heuristic="landmarks")
    pyastar2d.astar_path(weights, *queries[0], allow_diagonal=True)

    log.info("part 1: default course, %d queries x %d reps: fairway astar vs pyastar2d", len(queries), cfg.reps)
    ours_t, ours_res, py_t, py_paths, alt_t, alt_res = [], [], [], [], [], []
    for i, (s, t) in enumerate(queries):
        res, tm = measure({"ours": lambda s=s, t=t: astar(default_pg, s, t, heuristic="octile"),
                           "alt": lambda s=s, t=t: astar(default_pg, s, t, heuristic="landmarks"),
                           "pyastar2d": lambda s=s, t=t: pyastar2d.astar_path(weights, s, t, allow_diagonal=True)},
                          cfg.reps)
        ours_t.append(tm["ours"])
        ours_res.append(res["ours"])
        alt_t.append(tm["alt"])
        alt_res.append(res["alt"])
        py_t.append(tm["pyastar2d"])
        py_paths.append(res["pyastar2d"])
        log.info("  query %d/%d %s -> %s: ours %s ms (landmarks %s ms), pyastar2d %s ms", i + 1, len(queries), s, t,
                 ms(tm["ours"]), ms(tm["alt"]), ms(tm["pyastar2d"]))
    opt = [p.cost for p in ours_res]
    alt_over = [overhead(p.cost, o) for p, o in zip(alt_res, opt, strict=True)]
    py_over = [overhead(path_cost(g, p), o) for p, o in zip(py_paths, opt, strict=True)]
    py_relaxed = [overhead(relaxed_cost(g.cost, p), o) for p, o in zip(py_paths, opt, strict=True)]
    py_cuts = [corner_cuts(g.cost, p) for p in py_paths]
    rows = [Row("fairway `planner.astar` (numba), octile heuristic", len(queries), ours_t, [], [0.0] * len(queries),
                [p.expanded for p in ours_res], "optimal (the reference)"),
            Row("pyastar2d 1.1.4 (C++)", len(queries), py_t, [a / b for a, b in zip(py_t, ours_t, strict=True)], py_over,
                None, f"different model (see below); {median(py_cuts):.0f} corner cuts per path (median); "
                f"cost with cuts allowed: {pct(median(py_relaxed), 2)} median, {pct(max(py_relaxed), 2)} worst")]

    # Slow competitors: the first queries of the same set, default course only. (Quick mode: the queries that
    # expand fewest cells among a few more than QUICK_SLOW_DIST cells long, to keep the smoke run short.)
    if cfg.quick:
        candidates = long_queries(g, default_pg.main_component, 8, QUICK_SLOW_DIST, seed=4)
        slow = sorted(candidates, key=lambda q: astar(default_pg, *q, heuristic="octile").expanded)[: cfg.slow_queries]
        slow_ours, slow_opt, slow_exp, slow_py = [], [], [], []
        for s, t in slow:
            res, tm = measure({"ours": lambda s=s, t=t: astar(default_pg, s, t, heuristic="octile"),
                               "pyastar2d": lambda s=s, t=t: pyastar2d.astar_path(weights, s, t, allow_diagonal=True)},
                              cfg.reps)
            slow_ours.append(tm["ours"])
            slow_py.append(tm["pyastar2d"])
            slow_opt.append(res["ours"].cost)
            slow_exp.append(res["ours"].expanded)
    else:
        slow = queries[: cfg.slow_queries]
        slow_ours = ours_t[: cfg.slow_queries]
        slow_py = py_t[: cfg.slow_queries]
        slow_opt = opt[: cfg.slow_queries]
        slow_exp = [p.expanded for p in ours_res[: cfg.slow_queries]]
    log.info("part 1: pure-Python heapq A*, %d queries x %d reps", len(slow), cfg.slow_reps)
    short = (queries[0][0], queries[0][0])  # a trivial query, to warm each solver up
    flat = g.cost.ravel().tolist()

    def ours(s, t):
        return astar(default_pg, s, t, heuristic="octile")

    rows.append(_slow_row("pure-Python heapq A* (bench/planner.py)", lambda s, t: python_astar(
        flat, g.rows, g.cols, s, t, g.min_cost), short, slow, ours, slow_opt, cfg.slow_reps, g,
        "same model and heuristic"))
    rows.append(_networkx_row(g, short, slow, ours, slow_opt, cfg.slow_reps))
    rows.append(_pathfinding_row(g, short, slow, ours, slow_opt, cfg.slow_reps))
    rows.append(Row(f"fairway `planner.astar`, landmark heuristic ({lm_info['count']} landmarks)", len(queries), alt_t,
                    [a / b for a, b in zip(alt_t, ours_t, strict=True)], alt_over, [p.expanded for p in alt_res],
                    f"as the dispatcher runs it: `grid.prepare_landmarks({lm_info['count']})` once at start "
                    f"({lm_info['default_s']:.1f} s, {lm_info['default_bpc']:.0f} B/cell; not counted)"))
    log.info("part 1: counting pyastar2d's heap pops (its model re-enacted in Python), %d queries", len(slow))
    py_pops = [pyastar2d_model_pops(flat, g.rows, g.cols, s, t) for s, t in slow]
    ns_theirs = median([tp / n * 1e9 for tp, n in zip(slow_py, py_pops, strict=True)])
    ns_ours = median([to / n * 1e9 for to, n in zip(slow_ours, slow_exp, strict=True)])
    rows[1].note += (f"; its search, re-enacted in Python on the slow solvers' {len(slow)} queries, pops "
                     f"{median(py_pops):,.0f} cells (median) where ours expands {median(slow_exp):,.0f}, i.e. "
                     f"{ns_theirs:.0f} ns per pop against our {ns_ours:.0f} ns per expansion")

    ratio_py = median(ours_t) / median(py_t)
    ratio_py_q = median([a / b for a, b in zip(ours_t, py_t, strict=True)])
    ratio_alt_q = median([a / b for a, b in zip(alt_t, py_t, strict=True)])
    # networkx against the landmark search on the same queries (full mode: the slow queries are the first ones)
    nx_alt = (math.nan if cfg.quick else
              median([r * o / a for r, o, a in zip(rows[3].ratios, ours_t, alt_t, strict=False)]))
    nx_ratio = median(rows[3].ratios)  # rows: ours, pyastar2d, pure Python, networkx, pathfinding
    facts.update(ours_vs_pyastar=ratio_py_q, alt_vs_pyastar=ratio_alt_q, nx_ratio=nx_ratio)

    # The 4000 x 4000 course: fairway vs pyastar2d only.
    bg = big_pg.grid
    bqueries = long_queries(bg, big_pg.main_component, cfg.big_queries, cfg.big_min_dist, seed=2)
    if cfg.quick:  # the straight-line shortest of a few, to keep the smoke run short
        candidates = long_queries(bg, big_pg.main_component, 20, cfg.big_min_dist, seed=2)
        bqueries = sorted(candidates, key=lambda q: math.dist(*q))[: cfg.big_queries]
    bweights = bg.cost.astype(np.float32)
    log.info("part 1: %d x %d course, %d queries x %d reps: fairway astar vs pyastar2d", bg.rows, bg.cols,
             len(bqueries), cfg.big_reps)
    big_alt = bg.landmarks is not None
    fns_big = {"ours": lambda s, t: astar(big_pg, s, t, heuristic="octile"),
               "pyastar2d": lambda s, t: pyastar2d.astar_path(bweights, s, t, allow_diagonal=True)}
    if big_alt:
        fns_big["alt"] = lambda s, t: astar(big_pg, s, t, heuristic="landmarks")
    for fn in fns_big.values():
        fn(*bqueries[0])
    b_ours, b_py, b_exp, b_over, b_relaxed, b_cuts, b_alt, b_alt_res, b_alt_over = [], [], [], [], [], [], [], [], []
    for i, (s, t) in enumerate(bqueries):
        res, tm = measure({k: (lambda fn=fn, s=s, t=t: fn(s, t)) for k, fn in fns_big.items()},
                          cfg.big_reps, warm=i > 0)  # the first query was just run as the warm-up
        b_ours.append(tm["ours"])
        b_py.append(tm["pyastar2d"])
        if big_alt:
            b_alt.append(tm["alt"])
            b_alt_res.append(res["alt"])
            b_alt_over.append(overhead(res["alt"].cost, res["ours"].cost))
        b_exp.append(res["ours"].expanded)
        b_over.append(overhead(path_cost(bg, res["pyastar2d"]), res["ours"].cost))
        b_relaxed.append(overhead(relaxed_cost(bg.cost, res["pyastar2d"]), res["ours"].cost))
        b_cuts.append(corner_cuts(bg.cost, res["pyastar2d"]))
        log.info("  query %d/%d: ours %.2f s (%d expanded), pyastar2d %.2f s", i + 1, len(bqueries), tm["ours"],
                 res["ours"].expanded, tm["pyastar2d"])
    brows = [Row("fairway `planner.astar` (numba), octile heuristic", len(bqueries), b_ours, [], [0.0] * len(bqueries),
                 b_exp, "optimal (the reference)"),
             Row("pyastar2d 1.1.4 (C++)", len(bqueries), b_py, [a / b for a, b in zip(b_py, b_ours, strict=True)], b_over,
                 None, f"{median(b_cuts):.0f} corner cuts per path (median); cost with cuts allowed: "
                 f"{pct(median(b_relaxed), 2)} median, {pct(max(b_relaxed), 2)} worst")]
    if big_alt:
        brows.append(Row(f"fairway `planner.astar`, landmark heuristic ({lm_info['count']} landmarks)", len(bqueries),
                         b_alt, [a / b for a, b in zip(b_alt, b_ours, strict=True)], b_alt_over, [p.expanded for p in b_alt_res],
                         f"`prepare_landmarks({lm_info['count']})` took {lm_info['big_s']:.0f} s and "
                         f"{lm_info['big_bpc']:.0f} B/cell ({lm_info['big_bytes'] / 2**30:.1f} GiB; not counted)"))
    big_ratio_q = median([a / b for a, b in zip(b_ours, b_py, strict=True)])
    big_alt_q = median([a / b for a, b in zip(b_alt, b_py, strict=True)]) if big_alt else math.nan
    facts.update(big_ours_vs_pyastar=big_ratio_q, big_alt_vs_pyastar=big_alt_q, big_rows=bg.rows, big_cols=bg.cols)

    sec.add(f"Queries: seeded random pairs of reachable cells (the planning grid's main component) more than "
            f"{DEFAULT_MIN_DIST:.0f} cells apart on the default course and more than {cfg.big_min_dist:.0f} apart "
            f"on the {bg.rows} x {bg.cols} course. Fast solvers: median of {cfg.reps} (default) / {cfg.big_reps} (large) "
            f"timed runs per query after an untimed one, all solvers interleaved. Slow solvers (pure Python, "
            f"networkx, pathfinding) ran on the default course only, "
            + (f"on {len(slow)} short queries of their own (quick mode), "
               if cfg.quick else f"on the first {len(slow)} of its queries, ") +
            f"median of {cfg.slow_reps} runs each after a warm-up on a trivial query, interleaved with as many runs "
            "of fairway's astar on the same query. \"Time vs fairway\" is the "
            "solver's time over ours on the same query (above 1x = slower than fairway), median over the queries; "
            "\"path cost over optimum\" is the solver's path priced by `planner.path_cost` against our optimum "
            "(an illegal path, one that cuts a corner, costs inf).")
    sec.add("")
    sec.add(f"### Default course ({g.cols} x {g.rows} cells, footprint-inflated planning grid, "
            f"{len(queries)} queries)")
    sec.add("")
    sec.table(COMPETITOR_HEADER, competitor_rows(rows))
    sec.add(f"### Generated {bg.rows} x {bg.cols} course ({len(bqueries)} queries)")
    sec.add("")
    sec.add("`bench/bigcourse.py`: the default course mirror-tiled to 4000 x 4000 cells (same terrain classes and "
            f"costs, cart-path network continued across the seams). {bg.passable_cells:,} passable cells.")
    sec.add("")
    sec.table(COMPETITOR_HEADER, competitor_rows(brows))
    def verdict(r):
        return "met" if r <= 1.0 else ("not met, but within the 'done' bar" if r <= 1.25 else "not met")

    alt_exact = max(abs(o) for o in alt_over + b_alt_over)
    sec.add("### Goals")
    sec.add("")
    sec.add(f"- fairway's time / pyastar2d's on the default course (goal at most 1.0x, done at <= 1.25x): with the "
            f"octile heuristic **{ratio_py_q:.2f}x** (median of per-query ratios; {ratio_py:.2f}x as a ratio of "
            f"median times): **{verdict(ratio_py_q)}**; with the landmark heuristic (prepared once, as the "
            f"dispatcher does) **{ratio_alt_q:.2f}x: {verdict(ratio_alt_q)}**. On the {bg.rows} x {bg.cols} course: "
            f"{big_ratio_q:.2f}x octile" + (f", {big_alt_q:.2f}x landmarks." if big_alt else
                                             " (landmarks not prepared on it in quick mode)."))
    sec.add(f"- networkx's time / fairway's (goal at least 30x): **{nx_ratio:.0f}x** against the octile search: "
            f"**{'met' if nx_ratio >= 30 else 'not met'}**"
            + (f"; {nx_alt:.0f}x against the landmark search." if math.isfinite(nx_alt) else "."))
    sec.add(f"- The landmark search returned the optimal cost on every query (largest difference from the octile "
            f"search's cost: {alt_exact:.1e}%).")
    sec.add("")
    illegal = sum(not math.isfinite(o) for o in py_over + b_over)
    dearer = min(py_relaxed + b_relaxed) > 0
    sec.add("pyastar2d does not solve the same problem: in its C++ a move costs the weight of the cell entered "
            "whatever its direction (a diagonal is as cheap as a straight step, where ours costs sqrt 2 times "
            "more), its heuristic is the Chebyshev distance times 1, and a diagonal may squeeze between two "
            "impassable cells (corner cutting, which a cart cannot do). Its paths are optimal for its model; "
            f"under ours {illegal} of its {len(py_over) + len(b_over)} paths are illegal (they cut corners), and "
            + ("all of them are dearer than our optimum even with the corner rule waived"
               if dearer else "some are no dearer than our optimum once the corner rule is waived")
            + " (the 'cost with cuts allowed' figures). It does not report how many cells it expands (the count "
            "in the table re-enacts its search in Python). It also "
            "copies the whole weight array on every call (`weights.flatten()`). Its impassable cells are "
            "`np.inf` weights (never entered: `inf + x < inf` is false) and it requires every weight >= 1, which "
            "holds here (the cheapest cell, cart path, costs 1).")
    sec.add("")
    sec.add("Per query on the default course (straight-line distance in cells, times in ms, costs under our model):")
    sec.add("")
    prow = []
    for (s, t), to, ta, tp, r, ra, p, cuts in zip(queries, ours_t, alt_t, py_t, ours_res, alt_res, py_paths, py_cuts,
                                                  strict=True):
        prow.append([f"{s} -> {t}", f"{math.hypot(s[0] - t[0], s[1] - t[1]):.0f}", ms(to), ms(ta), ms(tp),
                     xr(to / tp), xr(ta / tp), f"{r.expanded:,} / {ra.expanded:,}", f"{r.cost:.1f}",
                     f"{relaxed_cost(g.cost, p):.1f}", cuts])
    sec.table(["query", "distance", "fairway octile ms", "fairway landmarks ms", "pyastar2d ms",
               "octile / pyastar2d", "landmarks / pyastar2d", "expanded: octile / landmarks", "optimal cost",
               "pyastar2d cost (cuts allowed)", "pyastar2d corner cuts"], prow)
    facts["queries"] = queries
    return sec, facts


# --- part 2: the paper's tables ------------------------------------------------------------------------------
def bench_paper(cfg: Config) -> Section:
    course = load_course("paper-75x120")
    grid = CostGrid(course.cost, course.resolution_m)  # the raw grid (a point robot), built once
    log.info("part 2: paper-75x120 (%d x %d), %d queries, N = 2, 4, 6, line and guided", grid.rows, grid.cols,
             len(PAPER_QUERIES))
    variants = [("line", n) for n in (2, 4, 6)] + [("guided", n) for n in (2, 4, 6)]
    res: dict[tuple, dict] = {}
    for qi, (s, t) in enumerate(PAPER_QUERIES):
        fns: dict[str, Callable[[], Any]] = {"exact": lambda s=s, t=t: astar(grid, s, t)}
        res[(qi, "exact", 1)] = {"path": astar(grid, s, t)}
        for split, n in variants:
            fns[f"{split}{n}"] = lambda s=s, t=t, n=n, split=split: segmented_astar(grid, s, t, segments=n,
                                                                                   split=split)
            res[(qi, split, n)] = {"path": segmented_astar(grid, s, t, segments=n, split=split)}
        tm = batch_times(fns, cfg.paper_repeat, cfg.paper_batch_s)
        res[(qi, "exact", 1)]["t"] = tm["exact"]
        for split, n in variants:
            res[(qi, split, n)]["t"] = tm[f"{split}{n}"]
        log.info("  query %d: exact %.0f us, line N=2 %.0f us", qi + 1, tm["exact"] * 1e6, tm["line2"] * 1e6)
    # The fixed cost of one search call: A* between two neighbouring free cells (2 cells expanded).
    trivial = batch_times({"t": lambda: astar(grid, (0, 0), (0, 1))}, cfg.paper_repeat, cfg.paper_batch_s)["t"]

    def saved(qi, split, n):
        return (1.0 - res[(qi, split, n)]["t"] / res[(qi, "exact", 1)]["t"]) * 100.0

    def saved_exp(qi, split, n):
        return (1.0 - res[(qi, split, n)]["path"].expanded / res[(qi, "exact", 1)]["path"].expanded) * 100.0

    def over(qi, split, n):
        return overhead(res[(qi, split, n)]["path"].cost, res[(qi, "exact", 1)]["path"].cost)

    sec = Section("Planner: the paper's Tables 1 and 2 (paper-75x120)")
    sec.add("The paper's three queries (`planner.generator.PAPER_QUERIES`, its 1-indexed cells minus one) on "
            "`load_course(\"paper-75x120\")`'s raw cost grid (`course.cost`: free = 1, obstacle = inf, no "
            "footprint inflation, as the paper plans a point), wrapped once in a `CostGrid` that every call "
            "reuses. `segmented_astar(grid, s, g, segments=N, split=...)` against `astar(grid, s, g)`; "
            f"median of {cfg.paper_repeat} batches of calls (each batch >= {cfg.paper_batch_s * 1e3:.0f} ms). "
            "Time saved = 1 - segmented time / exact time (the paper's 'efficiency'); negative = slower. "
            "Expanded saved is the same for the number of cells expanded (machine-independent: the paper's own "
            "argument, 44 x 44 + 44 x 44 < 88 x 88). The paper ran MATLAB on an i5-3230M.")
    sec.add("")
    sec.add("### Table 1: N = 2, the paper's (line) split")
    sec.add("")
    rows = []
    for qi, (s, t) in enumerate(PAPER_QUERIES):
        e, l2 = res[(qi, "exact", 1)], res[(qi, "line", 2)]
        pa, pi = PAPER_TABLE1[qi]
        rows.append([qi + 1, f"({s[0] + 1}, {s[1] + 1})", f"({t[0] + 1}, {t[1] + 1})", f"{e['t'] * 1e6:.0f}",
                     f"{l2['t'] * 1e6:.0f}", pct(saved(qi, 'line', 2), 0),
                     f"{pa:.4f} / {pi:.4f} s: {PAPER_SAVED[2][qi]}%",
                     f"{e['path'].expanded:,} / {l2['path'].expanded:,} ({pct(saved_exp(qi, 'line', 2), 0)})",
                     f"{e['path'].cost:.2f} / {l2['path'].cost:.2f} ({pct(over(qi, 'line', 2), 2)})"])
    sec.table(["group", "source", "destination", "A* us", "segmented us", "time saved",
               "paper: A* / improved, saved", "expanded: A* / segmented (saved)", "path cost: A* / segmented (longer)"],
              rows)
    sec.add("### Table 2: time saved for N = 2, 4, 6 (ours, paper's in brackets)")
    sec.add("")
    rows = []
    for qi in range(len(PAPER_QUERIES)):
        for split in SPLITS:
            rows.append([qi + 1, split]
                        + [f"{pct(saved(qi, split, n), 0)} ({PAPER_SAVED[n][qi]}%)" for n in (2, 4, 6)]
                        + [" / ".join(pct(saved_exp(qi, split, n), 0) for n in (2, 4, 6))])
    sec.table(["group", "split", "N = 2", "N = 4", "N = 6", "expanded saved, N = 2 / 4 / 6"], rows)
    sec.add("### Path cost and shape against the optimum")
    sec.add("")
    rows = []
    for qi in range(len(PAPER_QUERIES)):
        e = res[(qi, "exact", 1)]["path"]
        rows.append([qi + 1, "exact A*", "-", f"{e.cost:.2f}", "0.00%", turns(e.cells)])
        for split, n in variants:
            p = res[(qi, split, n)]["path"]
            rows.append([qi + 1, split, n, f"{p.cost:.2f}", pct(over(qi, split, n), 2), turns(p.cells)])
    sec.table(["group", "method", "N", "path cost (= length in cells: free ground costs 1)", "longer than optimal",
               "turns"], rows)
    all_over = [over(qi, sp, n) for qi in range(3) for sp, n in variants]
    line_over = [over(qi, "line", n) for qi in range(3) for n in (2, 4, 6)]
    line_saved = [saved(qi, "line", n) for qi in range(3) for n in (2, 4, 6)]
    exp_saved = [saved_exp(qi, "line", n) for qi in range(3) for n in (2, 4, 6)]
    more_turns = sum(turns(res[(qi, "line", n)]["path"].cells) > turns(res[(qi, "exact", 1)]["path"].cells)
                     for qi in range(3) for n in (2, 4, 6))
    sec.add(f"**The paper's claim that its paths are shorter than A*'s is false here, as it must be**: exact A* "
            f"is optimal, so no joined path can be shorter. Of the 18 segmented paths "
            f"{'none' if min(all_over) > -1e-9 else 'SOME (a bug!)'} is shorter (smallest "
            f"overhead {pct(min(all_over), 2)}); the line split's are up to {pct(max(line_over), 2)} longer. "
            "(A shorter 'A*' path in the paper's Fig. 4 could only come from a non-optimal A*, e.g. a heuristic "
            "that overestimates, or from measuring length differently from the search's cost.) Nor are they "
            f"smoother here: the line split's paths have more turns than exact A*'s in {more_turns} of 9 cases "
            "(which of several equal-cost optimal paths exact A* returns depends on its tie-breaking, so turns are "
            "a weak measure of smoothness; `planner.shortcut` smooths any of them).")
    sec.add("")
    exact_us = [res[(qi, "exact", 1)]["t"] * 1e6 for qi in range(3)]
    lo, hi = min(exp_saved), max(exp_saved)
    sec.add(f"Expanded cells: the line split expands from {pct(-lo, 0) + ' more' if lo < 0 else pct(lo, 0) + ' fewer'}"
            f" to {pct(hi, 0)} fewer cells than exact A* (more when a split point off the optimal route makes the "
            f"two searches fan out), but wall time saved is {pct(min(line_saved), 0)} to {pct(max(line_saved), 0)}: "
            f"on this 9,000-cell grid an exact search takes {min(exact_us):.0f}-{max(exact_us):.0f} us, of which "
            f"about {trivial * 1e6:.0f} us is the fixed cost of any search call (A* between two neighbouring cells), "
            "and every extra segment adds such a call plus split-point placement, joining the pieces (loop "
            "erasure) and re-pricing the path; the guided split also plans its coarse route. So "
            "segmenting saves time only when the searches it avoids are large: the paper's 0.1 s searches (MATLAB) "
            "were dominated by per-node work, ours are not at this size (see the default course below).")
    sec.add("")
    _paper_image(course, res)
    sec.add(f"![paper-75x120: exact A* (green), line split N = 4 (black), guided N = 4 (blue dashed); start o, "
            f"goal x](images/{PAPER_IMAGE})")
    return sec


def _terrain_rgb(course) -> np.ndarray:
    lut = np.zeros((256, 3), dtype=np.uint8)
    for t in course.terrains:
        lut[t.id] = t.color
    return lut[course.terrain]


def _paper_image(course, res) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    IMAGES.mkdir(parents=True, exist_ok=True)
    rgb = _terrain_rgb(course)
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.9), constrained_layout=True)
    for qi, ax in enumerate(axes):
        s, t = PAPER_QUERIES[qi]
        ax.imshow(rgb, interpolation="nearest")
        for key, style, label in (((qi, "exact", 1), dict(color="#1a9e1a", lw=2.6), "exact A*"),
                                  ((qi, "line", 4), dict(color="black", lw=1.4), "line split, N = 4"),
                                  ((qi, "guided", 4), dict(color="#1f5fd0", lw=1.4, ls="--"), "guided, N = 4")):
            p = res[key]["path"]
            ax.plot(p.cells[:, 1], p.cells[:, 0], label=f"{label}: {p.cost:.1f}", **style)
            if key[1] != "exact":
                for r, c in p.split_points:
                    ax.plot(c, r, marker="s", ms=4, color=style["color"], mfc="none")
        ax.plot(s[1], s[0], "o", color="black", ms=6)
        ax.plot(t[1], t[0], "x", color="black", ms=8, mew=2)
        ax.set_title(f"group {qi + 1}: ({s[0] + 1}, {s[1] + 1}) -> ({t[0] + 1}, {t[1] + 1})", fontsize=10)
        ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
        ax.set_xlabel("column (m)")
        ax.set_ylabel("row (m)")
    fig.suptitle("paper-75x120 (white free, red obstacle): path cost in the legend; squares = split points",
                 fontsize=10)
    fig.savefig(IMAGES / PAPER_IMAGE, dpi=110)
    plt.close(fig)


# --- part 3: segmented A* on the default course --------------------------------------------------------------
def bench_segmented(cfg: Config, pg) -> tuple[Section, dict]:
    g = pg.grid
    queries = long_queries(g, pg.main_component, cfg.seg_queries, DEFAULT_MIN_DIST, seed=3)
    variants = [(sp, n) for sp in SPLITS for n in SEG_NS]
    s0, t0_ = queries[0]
    for h in HEURS:  # warm-up: JIT, work arrays, the block graph of the guided split (kept on the grid)
        astar(pg, s0, t0_, heuristic=h)
        for sp, n in variants:
            segmented_astar(pg, s0, t0_, segments=n, split=sp, heuristic=h)
    log.info("part 3: default course, %d queries x %d reps, exact + %d segmented variants, octile and landmarks",
             len(queries), cfg.seg_reps, len(variants))
    speed: dict[tuple, list[float]] = {v: [] for v in variants}
    over: dict[tuple, list[float]] = {v: [] for v in variants}
    lm_speed: dict[tuple, list[float]] = {v: [] for v in variants}
    lm_over: dict[tuple, list[float]] = {v: [] for v in variants}
    exact_t: list[float] = []
    lm_exact_t: list[float] = []
    failures: dict[tuple, int] = {v: 0 for v in variants}
    worst: dict[str, tuple[float, int, dict]] = {sp: (-1.0, 0, {}) for sp in SPLITS}  # N = 6: overhead, query
    t_start = time.perf_counter()
    for i, (s, t) in enumerate(queries):
        fns: dict[str, Callable[[], Any]] = {}
        for h in HEURS:
            pre = "" if h == "octile" else "lm-"
            fns[f"{pre}exact"] = lambda s=s, t=t, h=h: astar(pg, s, t, heuristic=h)
            for sp, n in variants:
                fns[f"{pre}{sp}{n}"] = lambda s=s, t=t, sp=sp, n=n, h=h: segmented_astar(
                    pg, s, t, segments=n, split=sp, heuristic=h)
        try:
            res, tm = measure(fns, cfg.seg_reps)
        except planner.PlanningError as exc:  # reported, not fatal
            log.warning("  query %d failed: %s", i + 1, exc)
            for v in variants:
                failures[v] += 1
            continue
        opt = res["exact"].cost
        exact_t.append(tm["exact"])
        lm_exact_t.append(tm["lm-exact"])
        for sp, n in variants:
            key = f"{sp}{n}"
            speed[(sp, n)].append(tm["exact"] / tm[key])
            over[(sp, n)].append(overhead(res[key].cost, opt))
            lm_speed[(sp, n)].append(tm["lm-exact"] / tm[f"lm-{key}"])
            lm_over[(sp, n)].append(overhead(res[f"lm-{key}"].cost, opt))
        for sp in SPLITS:
            o6 = over[(sp, 6)][-1]
            if o6 > worst[sp][0]:
                worst[sp] = (o6, i, {"exact": res["exact"], "line": res["line6"], "guided": res["guided6"]})
        if (i + 1) % 10 == 0 or i + 1 == len(queries):
            log.info("  %d/%d queries (%.0f s)", i + 1, len(queries), time.perf_counter() - t_start)

    sec = Section("Planner: segmented A* on the default course")
    sec.add(f"{len(queries)} seeded queries between reachable cells more than {DEFAULT_MIN_DIST:.0f} cells apart on "
            f"the default course's planning grid ({g.cols} x {g.rows}); exact A* and every variant timed on the "
            f"same query, median of {cfg.seg_reps} interleaved runs after an untimed one. Speed-up = exact time / "
            "segmented time on the same query (median over the queries); overhead = path cost over the optimum "
            f"(median / 90th percentile / worst). Exact A* (octile heuristic, every search in this table): "
            f"{ms(median(exact_t))} ms per query (median). The guided split's time includes its coarse route (the "
            "block graph itself is built once per grid and kept).")
    sec.add("")
    rows = []
    for sp, n in variants:
        ov = over[(sp, n)]
        rows.append([sp, n, xr(median(speed[(sp, n)])), f"{np.percentile(speed[(sp, n)], 10):.2f}x",
                     pct(median(ov), 2), pct(float(np.percentile(ov, 90)), 2), pct(max(ov), 2),
                     f"{sum(o > 2.0 for o in ov)} / {len(ov)}", f"{sum(o > 1e-9 for o in ov)} / {len(ov)}"])
    sec.table(["split", "N", "speed-up (median)", "speed-up (10th pct)", "overhead median", "overhead p90",
               "overhead worst", "queries > 2% over", "queries not optimal"], rows)
    if any(failures.values()):
        sec.add(f"Failures (PlanningError): {failures}")
        sec.add("")
    g6s, g6w = median(speed[("guided", 6)]), max(over[("guided", 6)])
    met = g6s >= 3.0 and g6w <= 2.0
    sec.add(f"**Goal (guided, N = 6: at least 3x faster than exact A*, worst overhead at most 2%)**: speed-up "
            f"{g6s:.2f}x, worst overhead {pct(g6w, 2)}: **{'met' if met else 'not met'}**"
            + ("" if met else f" ({'speed' if g6s < 3.0 else ''}{' and ' if g6s < 3.0 and g6w > 2.0 else ''}"
                              f"{'worst-case overhead' if g6w > 2.0 else ''} misses)") + ".")
    line_bad = {n: sum(o > 2.0 for o in over[("line", n)]) for n in SEG_NS}
    sec.add("")
    sec.add("The paper's line split is more than 2% worse than optimal on "
            + ", ".join(f"{line_bad[n]} of {len(over[('line', n)])} queries at N = {n}" for n in SEG_NS) + ".")
    sec.add("")
    lm_rows = []
    for sp, n in variants:
        lm_rows.append([sp, n, xr(median(lm_speed[(sp, n)])), f"{np.percentile(lm_speed[(sp, n)], 10):.2f}x",
                        f"{sum(x < 1.0 for x in lm_speed[(sp, n)])} / {len(lm_speed[(sp, n)])}",
                        pct(median(lm_over[(sp, n)]), 2), pct(max(lm_over[(sp, n)]), 2)])
    sec.add("### With the landmark heuristic (as the dispatcher runs: exact A* and every segment use it)")
    sec.add("")
    sec.add(f"Same queries and runs; exact A* with landmarks: {ms(median(lm_exact_t))} ms per query (median), "
            f"{median([a / b for a, b in zip(exact_t, lm_exact_t, strict=True)]):.2f}x faster than with the octile "
            "heuristic. Speed-up here is over exact A* with landmarks.")
    sec.add("")
    sec.table(["split", "N", "speed-up (median)", "speed-up (10th pct)", "queries slower than exact",
               "overhead median", "overhead worst"], lm_rows)
    lg6 = median(lm_speed[("guided", 6)])
    cost_diff = max(abs(a - b) for v in variants for a, b in zip(lm_over[v], over[v], strict=True))
    sec.add(f"Guided N = 6 against exact A* when both use landmarks: **{lg6:.2f}x** "
            f"({'meets' if lg6 >= 3.0 else 'misses'} the 3x goal). The split points are the same as in the octile "
            "runs and every segment is optimal either way (same segment costs), so the joined costs differ only "
            "through `join_cells`' loop erasure: a detour into a pocket and back is cut out only when the way back "
            "retraces the same cells, which depends on how each heuristic breaks ties (largest difference in "
            f"overhead: {cost_diff:.2f} points).")
    sec.add("")
    _curve_image(speed, over, lm_speed)
    sec.add(f"![speed-up and path-cost overhead against N, line vs guided](images/{CURVE_IMAGE})")
    sec.add("")
    for sp in SPLITS:
        o6, qi, paths = worst[sp]
        if not paths:
            continue
        s, t = queries[qi]
        _worst_image(pg, s, t, paths, WORST_IMAGE[sp])
        sec.add(f"The query where the {sp} split at N = 6 did worst ({s} -> {t}, {pct(o6, 1)} over):")
        sec.add("")
        sec.add(f"![worst {sp}-split query on the default course: exact, line N = 6, guided N = 6]"
                f"(images/{WORST_IMAGE[sp]})")
        sec.add("")
    facts = {"g6_speed": g6s, "g6_worst": g6w, "line_bad": line_bad, "lm_g6_speed": lg6,
             "table": {f"{sp}{n}": (median(speed[(sp, n)]), median(over[(sp, n)]), max(over[(sp, n)]))
                       for sp, n in variants}}
    return sec, facts


def _curve_image(speed, over, lm_speed) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    IMAGES.mkdir(parents=True, exist_ok=True)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    colors = {"line": "black", "guided": "#1f5fd0"}
    for sp in SPLITS:
        sp_med = [median(speed[(sp, n)]) for n in SEG_NS]
        lo = [float(np.percentile(speed[(sp, n)], 10)) for n in SEG_NS]
        hi = [float(np.percentile(speed[(sp, n)], 90)) for n in SEG_NS]
        a1.plot(SEG_NS, sp_med, "o-", color=colors[sp], label=f"{sp} (median)")
        a1.fill_between(SEG_NS, lo, hi, color=colors[sp], alpha=0.12)
        a1.plot(SEG_NS, [median(lm_speed[(sp, n)]) for n in SEG_NS], "^:", color=colors[sp],
                label=f"{sp}, landmarks (vs exact with landmarks)")
        a2.plot(SEG_NS, [median(over[(sp, n)]) for n in SEG_NS], "o-", color=colors[sp], label=f"{sp} median")
        a2.plot(SEG_NS, [max(over[(sp, n)]) for n in SEG_NS], "s--", color=colors[sp], label=f"{sp} worst")
    a1.axhline(1.0, color="grey", lw=0.8)
    a1.axhline(3.0, color="#c03030", lw=0.8, ls=":", label="goal 3x")
    a1.set_xlabel("segments N")
    a1.set_ylabel("speed-up over exact A* (x)")
    a1.set_title("speed-up (band: 10th-90th percentile)", fontsize=10)
    a1.set_xticks(SEG_NS)
    a1.legend(fontsize=8)
    a2.axhline(2.0, color="#c03030", lw=0.8, ls=":", label="goal 2% (worst)")
    a2.set_xlabel("segments N")
    a2.set_ylabel("path cost over optimum (%)")
    a2.set_title("length overhead", fontsize=10)
    a2.set_xticks(SEG_NS)
    a2.set_yscale("symlog", linthresh=1.0)
    a2.set_ylim(bottom=0.0)
    a2.legend(fontsize=8)
    fig.suptitle("segmented A* on the default course's planning grid", fontsize=10)
    fig.savefig(IMAGES / CURVE_IMAGE, dpi=110)
    plt.close(fig)


def _worst_image(pg, s, t, paths, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    course = pg.course
    rgb = _terrain_rgb(course).astype(np.float32) / 255.0
    blocked = ~(pg.cost < np.inf) & (course.cost < np.inf)  # passable ground closed by the footprint
    rgb[blocked] = rgb[blocked] * 0.6
    fig, ax = plt.subplots(figsize=(10, 7.6), constrained_layout=True)
    ax.imshow(rgb, interpolation="nearest")
    opt = paths["exact"].cost
    for key, style, label in (("exact", dict(color="#ff2020", lw=2.2), "exact A*"),
                              ("line", dict(color="black", lw=1.3), "line split, N = 6"),
                              ("guided", dict(color="#00d0ff", lw=1.3, ls="--"), "guided, N = 6")):
        p = paths[key]
        ax.plot(p.cells[:, 1], p.cells[:, 0], label=f"{label}: cost {p.cost:.0f} ({pct(overhead(p.cost, opt), 1)})",
                **style)
        for r, c in p.split_points:
            ax.plot(c, r, marker="s", ms=6, color=style["color"], mfc="none", mew=1.5)
    ax.plot(s[1], s[0], "o", color="white", mec="black", ms=8)
    ax.plot(t[1], t[0], "X", color="white", mec="black", ms=10)
    ax.legend(loc="lower left", fontsize=8, framealpha=0.9)
    ax.set_title(f"default course, {s} -> {t}: squares = split points (darkened: closed by the cart footprint)",
                 fontsize=10)
    fig.savefig(IMAGES / name, dpi=90)
    plt.close(fig)


# --- part 4: memory and start-up -----------------------------------------------------------------------------
FIRST_CALL = r"""
import json, sys, time
t0 = time.perf_counter()
import planner
t1 = time.perf_counter()
pg = planner.load_course("default").planning_grid()
t2 = time.perf_counter()
s, g = (tuple(x) for x in json.loads(sys.argv[1]))
planner.astar(pg, s, g, heuristic="octile")
t3 = time.perf_counter()
planner.astar(pg, s, g, heuristic="octile")
t4 = time.perf_counter()
pg.grid.prepare_landmarks(int(sys.argv[2]))
t5 = time.perf_counter()
planner.astar(pg, s, g, heuristic="landmarks")
t6 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "grid": t2 - t1, "first": t3 - t2, "second": t4 - t3, "lm": t5 - t4,
                  "lm_first": t6 - t5}))
"""


def _fresh_process(query, cache_dir: str, landmarks: int) -> dict[str, float]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", FIRST_CALL, json.dumps(query), str(landmarks)], capture_output=True, text=True,
                         cwd=ROOT, env=env, timeout=600, check=True)
    wall = time.perf_counter() - t0
    got = json.loads(out.stdout.strip().splitlines()[-1])
    got["wall"] = wall
    return got


def bench_startup(cfg: Config, default_pg, big_pg, big_build: dict, lm_info: dict, query) -> Section:
    sec = Section("Planner: memory and first-call latency")
    rows = []
    for name, grid in (("default", default_pg.grid), (f"{big_pg.grid.rows} x {big_pg.grid.cols}", big_pg.grid)):
        cells = grid.rows * grid.cols
        w = ws_mod.Workspace(cells)
        rows.append([name, f"{cells:,}", f"{w.nbytes / 2**20:,.0f}", f"{w.nbytes / cells:.1f}"])
        del w
    cur = ws_mod.get(0)
    sec.add("Work arrays (`planner.workspace.Workspace(cells)`, fresh; 24 bytes per cell plus a heap of a "
            "quarter of the cells at 20 bytes a slot; a landmark search adds an 8-byte-per-cell heuristic cache on "
            "first use):")
    sec.add("")
    sec.table(["grid", "cells", "workspace MiB", "bytes per cell"], rows)
    big_lm = (f"{lm_info['big_s']:.0f} s, {lm_info['big_bytes'] / 2**20:,.0f} MiB" if math.isfinite(lm_info["big_s"])
              else f"not prepared in quick mode ({lm_info['big_bytes'] / 2**20:,.0f} MiB at that rate)")
    sec.add(f"Landmark tables (`grid.prepare_landmarks({lm_info['count']})`, two float32 distances per landmark and "
            f"cell): {lm_info['default_bpc']:.0f} B/cell; default course {lm_info['default_s']:.1f} s to prepare, "
            f"{big_pg.grid.rows} x {big_pg.grid.cols}: {big_lm}.")
    sec.add("")
    sec.add(f"After every search of this run the thread's workspace holds {cur.capacity:,} cells in "
            f"{cur.nbytes / 2**20:,.0f} MiB ({cur.nbytes / max(cur.capacity, 1):.1f} B/cell; its heap has "
            f"{cur.heap_n.size:,} slots, so it {'grew' if cur.heap_n.size > max(1024, cur.capacity // 4) else 'never grew'}"
            " during the 4000 x 4000 searches).")
    sec.add("")
    cells = big_pg.grid.rows * big_pg.grid.cols
    sec.add(f"Building the {big_pg.grid.rows} x {big_pg.grid.cols} planning grid (`course.planning_grid()`: "
            f"footprint inflation by an exact distance transform, component labels, place snapping) took "
            f"{big_build['seconds']:.1f} s; numpy memory traced during the build peaked at "
            f"{big_build['peak'] / 2**20:,.0f} MiB ({big_build['peak'] / cells:.0f} B/cell) and "
            f"{big_build['kept'] / 2**20:,.0f} MiB ({big_build['kept'] / cells:.0f} B/cell) stayed allocated "
            "(raw cost, inflated cost, labels). pyastar2d needs its float32 weights (4 B/cell) plus, per call, "
            "a copy of them and its own cost and parent arrays.")
    sec.add("")
    log.info("part 4: first call in fresh processes (%d cold, %d warm)", cfg.cold_runs, cfg.cold_runs)
    cold, warm = [], []
    for _ in range(cfg.cold_runs):
        with tempfile.TemporaryDirectory(prefix="fairway-numba-") as d:
            cold.append(_fresh_process(query, d, lm_info["count"]))
            warm.append(_fresh_process(query, d, lm_info["count"]))
            if cfg.cold_runs > 1:
                warm.append(_fresh_process(query, d, lm_info["count"]))
    rows = []
    for label, runs in (("empty numba cache (JIT compile)", cold), ("warm numba cache (cache load)", warm)):
        rows.append([label, len(runs)] + [ms(median([r[k] for r in runs])) for k in
                                          ("import", "grid", "first", "second", "lm", "lm_first", "wall")])
    sec.add(f"First call in a fresh process (`{sys.executable.replace(str(ROOT) + '/', '')} -c ...`, "
            f"NUMBA_CACHE_DIR set to a new temporary directory; query {tuple(query[0])} -> {tuple(query[1])}, "
            "median of the runs, ms):")
    sec.add("")
    sec.table(["numba cache", "runs", "import planner", "load default + planning grid", "first astar (octile)",
               "second astar", f"prepare_landmarks({lm_info['count']})", "first astar (landmarks)",
               "whole process"], rows)
    sec.add("The planning-grid step is the footprint inflation (scipy) and component labels; the first astar "
            "compiles (or loads) the search and path-tracing kernels and allocates the work arrays; preparing the "
            "landmarks compiles (or loads) the Dijkstra kernels, and the first landmark search its own kernel.")
    return sec


# --- entry point ---------------------------------------------------------------------------------------------
def run(quick: bool) -> list[Section]:
    cfg = QUICK if quick else FULL
    t_all = time.perf_counter()
    log.info("planner bench (%s mode)", "quick" if quick else "full")
    default_pg = load_course("default").planning_grid()
    from .bigcourse import make_big

    log.info("building the %d x %d course and its planning grid", BIG_SIZE, BIG_SIZE)
    big_course = make_big(BIG_SIZE)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    t0 = time.perf_counter()
    big_pg = big_course.planning_grid()
    seconds = time.perf_counter() - t0
    kept, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    big_build = {"seconds": seconds, "peak": peak - before, "kept": kept - before}
    log.info("  built in %.1f s (peak %.0f MiB)", seconds, (peak - before) / 2**20)
    # The landmark heuristic, prepared as the dispatcher does at start (8 landmarks). Every search below names
    # its heuristic explicitly ("octile" or "landmarks"), so preparing them changes nothing else.
    lm_count = 8
    lm = default_pg.grid.prepare_landmarks(lm_count)
    cells = default_pg.grid.rows * default_pg.grid.cols
    lm_info = {"count": lm_count, "default_s": lm.seconds, "default_bpc": lm.nbytes / cells}
    log.info("landmarks on the default course: %.1f s", lm.seconds)
    big_cells = big_pg.grid.rows * big_pg.grid.cols
    lm_info["big_bpc"] = lm.nbytes / cells  # the same per cell on any grid
    lm_info["big_bytes"] = lm_info["big_bpc"] * big_cells
    lm_info["big_s"] = math.nan
    if not quick:
        log.info("landmarks on the %d x %d course (about a minute)", big_pg.grid.rows, big_pg.grid.cols)
        blm = big_pg.grid.prepare_landmarks(lm_count)
        lm_info.update(big_s=blm.seconds, big_bytes=blm.nbytes, big_bpc=blm.nbytes / big_cells)
        log.info("  prepared in %.0f s", blm.seconds)

    sections = []
    sec1, facts1 = bench_competitors(cfg, default_pg, big_pg, lm_info)
    sections.append(sec1)
    sections.append(bench_paper(cfg))
    sec3, facts3 = bench_segmented(cfg, default_pg)
    sections.append(sec3)
    sections.append(bench_startup(cfg, default_pg, big_pg, big_build, lm_info, facts1["queries"][0]))
    summary = Section("Planner: summary")
    big_alt = facts1["big_alt_vs_pyastar"]
    summary.add(f"- exact A*: fairway / pyastar2d time = {facts1['ours_vs_pyastar']:.2f}x with the octile heuristic "
                f"and {facts1['alt_vs_pyastar']:.2f}x with landmarks on the default course (goal <= 1.0x, done "
                f"<= 1.25x); {facts1['big_ours_vs_pyastar']:.2f}x octile"
                + (f" and {big_alt:.2f}x landmarks" if math.isfinite(big_alt) else "")
                + f" on {facts1['big_rows']} x {facts1['big_cols']}; networkx / fairway (octile) = "
                f"{facts1['nx_ratio']:.0f}x (goal >= 30x). pyastar2d's paths cut corners (illegal under fairway's "
                "model).")
    summary.add(f"- segmented, guided N = 6: {facts3['g6_speed']:.2f}x faster than exact A* (octile; "
                f"{facts3['lm_g6_speed']:.2f}x when both use landmarks), worst overhead "
                f"{pct(facts3['g6_worst'], 2)} (goal >= 3x and <= 2%). Line split > 2% over optimal: "
                + ", ".join(f"{v} at N = {n}" for n, v in facts3["line_bad"].items()) + f" (of {cfg.seg_queries}).")
    summary.add(f"- mode: {'quick (smoke run: few queries and repetitions)' if quick else 'full'}; "
                f"part ran in {time.perf_counter() - t_all:.0f} s.")
    log.info("planner bench done in %.0f s", time.perf_counter() - t_all)
    return [summary, *sections]
