"""Segmented (divide-and-conquer) A*: the method of Chen et al. for golf-cart path planning, and a guided variant.

The paper splits a query into N segments at N - 1 points on the straight line from start to goal (a blocked
point is moved to the nearest passable cell), plans each segment with A*, and joins the pieces. Each piece is
short, so the searches are small; but the join is optimal only if the split points lie on an optimal route,
which a straight line across a lake does not.

``split="guided"`` takes the split points from an exact plan on a coarsened grid instead (see
:meth:`planner.grid.CostGrid.coarse`): they lie along the route a cart would really take, so the joined path
stays close to optimal while keeping the speed-up.

Frame: cells ``(row, col)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import NoPathError, PlanningError
from .grid import Cell, CostGrid
from .search import Path, _resolve, _run_astar, astar, step_costs

SPLITS = ("line", "guided")


def line_split_points(grid: CostGrid, start: Cell, goal: Cell, segments: int) -> list[Cell]:
    """The paper's N - 1 split points: evenly spaced on the start-goal line, rounded to cells.

    A blocked point moves to the nearest passable cell (Euclidean), ties going to the one nearest the goal
    (the paper's "neighbouring point with the shortest heuristic distance").
    """
    points = []
    dr = (goal[0] - start[0]) / segments
    dc = (goal[1] - start[1]) / segments
    for k in range(1, segments):
        cell = (math.floor(start[0] + k * dr + 0.5), math.floor(start[1] + k * dc + 0.5))
        if not grid.passable(cell):
            cell = grid.nearest_passable(cell, toward=goal)
        points.append(cell)
    return points


def default_coarse_factor(grid: CostGrid) -> int:
    """Block size for the guiding plan: the coarse grid holds about 20,000 cells (at least 2 x 2 blocks)."""
    return max(2, math.ceil(math.sqrt(grid.rows * grid.cols / 20000.0)))


def guided_split_points(grid: CostGrid, start: Cell, goal: Cell, segments: int,
                        factor: int | None = None) -> tuple[list[Cell], int]:
    """N - 1 split points along a coarse plan of the route; returns (points, coarse nodes expanded).

    With the grid's block graph (exact local costs between block representatives, see planner.blockgraph) the
    split points are representatives on the coarse route, cut at equal fractions of its cost. Without it the
    grid coarsened by block minimum is planned with A* and each cut's block is mapped to its cheapest cell
    nearest the block centre that is reachable from ``start``.
    """
    f = factor or default_coarse_factor(grid)
    graph = grid.block_graph(f)
    if graph is not None:
        found = graph.route(start, goal)
        if found is not None:
            cells, cum = found
            if len(cells) <= 2:
                return [], len(cells)
            total = cum[-1]
            points: list[Cell] = []
            for k in range(1, segments):
                i = int(np.searchsorted(cum, total * k / segments))
                i = min(max(i, 1), len(cells) - 2)
                if cells[i] not in points and cells[i] != start and cells[i] != goal:
                    points.append(cells[i])
            return points, len(cells)
    coarse = grid.coarse(f)
    cs = (start[0] // f, start[1] // f)
    cg = (goal[0] // f, goal[1] // f)
    if cs == cg:
        return [], 0
    route = astar(coarse, cs, cg)
    cum = np.cumsum(step_costs(coarse, route.cells))
    total = cum[-1]
    points = []
    labels = grid.components
    want = labels[start[0], start[1]]
    for k in range(1, segments):
        i = int(np.searchsorted(cum, total * k / segments))
        i = min(max(i, 1), len(route) - 2) if len(route) > 2 else min(i, len(route) - 1)
        br, bc = int(route.cells[i, 0]), int(route.cells[i, 1])
        r0, c0 = br * f, bc * f
        block = grid.cost[r0 : r0 + f, c0 : c0 + f]
        ok = (block < np.inf) & (labels[r0 : r0 + f, c0 : c0 + f] == want)
        if ok.any():
            rr, cc = np.nonzero(ok)
            centre = (f - 1) / 2.0
            key = np.lexsort((np.hypot(rr - centre, cc - centre), block[rr, cc]))
            cell = (r0 + int(rr[key[0]]), c0 + int(cc[key[0]]))
        else:
            cell = grid.nearest_passable((r0 + f // 2, c0 + f // 2), toward=goal, component_of=start)
        if cell not in points and cell != start and cell != goal:
            points.append(cell)
    return points, route.expanded


def join_cells(pieces: list[np.ndarray]) -> np.ndarray:
    """Concatenate segment paths (each starting where the previous ended) and erase loops.

    The result visits no cell twice: when the walk returns to a cell it already visited, the loop between the
    two visits is cut out (both ends are the same cell, so every remaining step is still an 8-neighbour move).
    """
    seq = [pieces[0]] + [p[1:] for p in pieces[1:]]
    cells = np.concatenate(seq, axis=0)
    out: list[tuple[int, int]] = []
    index: dict[tuple[int, int], int] = {}
    for r, c in cells.tolist():
        key = (r, c)
        seen = index.get(key)
        if seen is not None:
            for dropped in out[seen + 1 :]:
                index.pop(dropped, None)
            del out[seen + 1 :]
            continue
        index[key] = len(out)
        out.append(key)
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def segmented_astar(cost: Any, start: Any, goal: Any, segments: int = 4, split: str = "line",
                    coarse_factor: int | None = None, heuristic: str = "auto") -> Path:
    """A* in ``segments`` pieces joined at split points; feasible, near-optimal, and faster on long queries.

    ``split="line"`` is the paper's method; ``split="guided"`` places the split points on a coarse exact plan.
    ``cost``, ``start`` and ``goal`` are as for :func:`planner.astar`. If a segment has no path (a split point
    landed in a pocket cut off from the route), that split point is dropped and the segment extended to the next
    one, so the result exists whenever start and goal are connected. ``heuristic`` is passed to each segment's
    A* (see :func:`planner.astar`).
    """
    if not isinstance(segments, int) or isinstance(segments, bool) or segments < 1:
        raise PlanningError(f"segments must be a positive integer, got {segments!r}")
    if split not in SPLITS:
        raise PlanningError(f"split must be one of {SPLITS}, got {split!r}")
    grid, start, goal = _resolve(cost, start, goal)
    s = grid.check(start, "start")
    t = grid.check(goal, "goal")
    start = divmod(s, grid.cols)
    goal = divmod(t, grid.cols)
    expanded = 0
    if segments == 1 or start == goal:
        points: list[Cell] = []
    elif split == "line":
        points = line_split_points(grid, start, goal, segments)
    else:
        if not grid.connected(start, goal):
            raise NoPathError(f"no path from cell {start} to cell {goal} (not connected)")
        points, expanded = guided_split_points(grid, start, goal, segments, coarse_factor)
    waypoints = [start, *[p for p in points if p != start and p != goal], goal]
    pieces: list[np.ndarray] = []
    used: list[Cell] = []
    i = 0
    while i < len(waypoints) - 1:
        a = waypoints[i]
        j = i + 1
        while True:
            b = waypoints[j]
            try:
                cells, n = _run_astar(grid, a[0] * grid.cols + a[1], b[0] * grid.cols + b[1], heuristic)
                expanded += n
                break
            except NoPathError:
                if j == len(waypoints) - 1:
                    raise NoPathError(f"no path from cell {start} to cell {goal}") from None
                j += 1  # drop an unreachable split point
        pieces.append(cells)
        if j < len(waypoints) - 1:
            used.append(b)
        i = j
    joined = join_cells(pieces)
    return Path(cells=joined, cost=float(step_costs(grid, joined).sum()), expanded=int(expanded),
                split_points=tuple(used))
