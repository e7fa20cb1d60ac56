"""Compile every numba kernel of the planner into its on-disk cache: ``python -m planner.warm`` (``make`` runs it).

numba compiles a kernel on its first call and, with ``cache=True``, keeps the machine code next to the source
(``planner/__pycache__``); a later process loads it in milliseconds instead of compiling for seconds. This runs
each kernel once, with the argument types the planner and the dispatcher use, on the built-in default course:
exact A* with both heuristics, distance fields both ways, both segmented splits (building a block graph),
smoothing, and the traffic and speed-model loops.
"""

from __future__ import annotations

import logging
import sys
import time

import numpy as np


def main() -> int:
    logging.basicConfig(level=logging.WARNING)
    t0 = time.perf_counter()
    from . import astar, costs_to, distance_field, load_course, segmented_astar, shortcut, to_waypoints
    from .smoothing import drop_jogs
    from .traffic import ReservationTable, schedule_route, stationary

    course = load_course("default")
    pg = course.planning_grid()
    grid = pg.grid
    a, b = pg.cell_of("clubhouse"), pg.cell_of("green-9")
    path = astar(grid, a, b, heuristic="octile")
    distance_field(grid, a)
    distance_field(grid, a, reverse=True)
    costs_to(grid, [a, b], pg.cell_of("tee-1"))
    grid.prepare_landmarks(1)
    astar(grid, a, b, heuristic="landmarks")
    for split in ("line", "guided"):
        for heuristic in ("octile", "landmarks"):
            path = segmented_astar(grid, a, b, segments=6, split=split, heuristic=heuristic)
    wp = to_waypoints(course, drop_jogs(grid, shortcut(grid, path)), cost=grid)[:, :2]
    table = ReservationTable()
    x, y = wp[len(wp) // 2]
    table.put(stationary("parked", float(x) + 2.0, float(y), 0.0, 60.0))  # someone to keep clear of
    schedule_route(table, "warm-up", wp, 0.0, {})
    grid.landmarks = None
    print(f"planner kernels compiled (or loaded) in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0 if np.isfinite(path.cost) else 1


if __name__ == "__main__":
    raise SystemExit(main())
