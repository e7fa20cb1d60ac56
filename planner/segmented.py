"""Segmented (divide-and-conquer) A*: the method of Chen et al. for golf-cart path planning, and a guided variant.

The paper splits a query into N segments at N - 1 points on the straight line from start to goal (a blocked
point is moved to the nearest passable cell), plans each segment with A*, and joins the pieces. Each piece is
short, so the searches are small; but the join is optimal only if the split points lie on an optimal route,
which a straight line across a lake does not.

``split="guided"`` takes the split points from a route on the grid's block graph instead (entrances on block
borders joined by exact local costs, see :mod:`planner.blockgraph`): they lie on a real path at most a little
dearer than the optimum, and the joined path costs no more than that path. A segment whose stretch of the
route crosses only exact entrances is that stretch's cells (no search: no cheaper path crosses those borders
where it does); the others are searched.

Frame: cells ``(row, col)``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from . import workspace
from .errors import NoPathError, PlanningError
from .grid import Cell, CostGrid
from .search import Path, _resolve, _run_astar, step_costs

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


def default_block_size(grid: CostGrid) -> int:
    """Block size of the guiding graph: about 5,000 blocks (at least 4 x 4 cells), 12 on a 1000 x 720 grid."""
    return max(4, round(math.sqrt(grid.rows * grid.cols / 5000.0)))


def guided_split_points(grid: CostGrid, start: Cell, goal: Cell, segments: int,
                        factor: int | None = None) -> tuple[list[Cell], int]:
    """N - 1 split points on the coarse route of the grid's block graph (see planner.blockgraph), cut at equal
    fractions of its cost; returns (points, graph nodes expanded). None are needed (an empty list) when start
    and goal share a block.
    """
    plan = _guided_plan(grid, start, goal, segments, factor)
    return plan.points, plan.expanded


class _GuidedPlan(NamedTuple):
    """What guides the segments: ``points`` the split points; per segment either ``pieces[k]`` (its stretch of
    the coarse route as flat cells, taken as it is) with ``piece_costs[k]``, or ``fences[k]`` (the fence its A*
    is confined to); ``expanded`` the graph nodes the coarse search expanded."""

    points: list[Cell]
    pieces: list[np.ndarray | None]
    piece_costs: list[float]
    fences: list[np.ndarray | None]
    expanded: int


def _guided_plan(grid: CostGrid, start: Cell, goal: Cell, segments: int, factor: int | None) -> _GuidedPlan:
    """Split points on the coarse route and, per segment, how it is planned. A stretch of the route that passes
    only exact entrances (where every legal move across the border is a transition, see planner.blockgraph) is
    a cheapest path between its ends among all that cross the borders where it does: it is expanded into its
    cells (``pieces``), no search. Any other segment gets an A* *fenced* to the parts of blocks its stretch
    passes through (the cells joined inside a block to a route node): the stretch lies inside, so the segment
    costs at most the stretch."""
    graph = grid.block_graph(factor or default_block_size(grid))
    found = graph.route(start, goal)
    if found is None:
        return _GuidedPlan([], [], [], [], 0)
    flat, cum, total = found.cells, found.cum, found.cost
    s, t = start[0] * grid.cols + start[1], goal[0] * grid.cols + goal[1]
    cut = [0]
    for k in range(1, segments):
        i = int(np.argmin(np.abs(cum - total * k / segments)))
        if i > cut[-1] and flat[i] != s and flat[i] != t:
            cut.append(i)
    cut.append(len(flat) - 1)
    points = [divmod(int(flat[i]), grid.cols) for i in cut[1:-1]]
    last = len(cut) - 2
    pieces: list[np.ndarray | None] = []
    piece_costs: list[float] = []
    groups, searched = [], []
    out = np.empty(graph.route_cells(found) + len(cut), dtype=np.int64)  # every stretch (they share their ends)
    m = 0
    for k in range(last + 1):
        i, j = cut[k], cut[k + 1]
        if graph.exact_stretch(found, i, j):
            piece = graph.refine(found, i, j, out[m:])
            m += piece.size
            pieces.append(piece)
            piece_costs.append((total if k == last else float(cum[j])) - (0.0 if k == 0 else float(cum[i])))
            continue
        pieces.append(None)
        piece_costs.append(0.0)
        part = [flat[i : j + 1]]
        if k == 0:
            part.append(np.array([s]))
        if k == last:
            part.append(np.array([t]))
        groups.append(np.concatenate(part))
        searched.append(k)
    fences: list[np.ndarray | None] = [None] * (last + 1)
    for k, fence in zip(searched, graph.fences(groups), strict=True):
        fences[k] = fence
    return _GuidedPlan(points, pieces, piece_costs, fences, found.expanded)


def join_cells(pieces: list[np.ndarray], cols: int | None = None, scratch: np.ndarray | None = None) -> np.ndarray:
    """Concatenate segment paths (each starting where the previous ended) and erase loops.

    The result visits no cell twice: when the walk returns to a cell it already visited, the loop between the
    two visits is cut out (both ends are the same cell, so every remaining step is still an 8-neighbour move).
    ``cols`` and ``scratch`` (int32, at least rows x cols, e.g. a workspace's ``parent``) spare an allocation.
    """
    from . import _kernels
    cells = np.concatenate([pieces[0]] + [p[1:] for p in pieces[1:]], axis=0).astype(np.int64).reshape(-1, 2)
    if cols is None or scratch is None:
        lo = cells.min(axis=0)
        cells_rel = cells - lo
        cols = int(cells_rel[:, 1].max()) + 1
        keys = cells_rel[:, 0] * cols + cells_rel[:, 1]
        scratch = np.empty(int(keys.max()) + 1, dtype=np.int32)
    else:
        keys = cells[:, 0] * cols + cells[:, 1]
    return cells[_kernels.erase_loops(keys, scratch)]


def segmented_astar(cost: Any, start: Any, goal: Any, segments: int = 4, split: str = "line",
                    coarse_factor: int | None = None, heuristic: str = "auto") -> Path:
    """A* in ``segments`` pieces joined at split points; feasible, near-optimal, and faster on long queries.

    ``split="line"`` is the paper's method; ``split="guided"`` places the split points on the coarse route of
    the grid's block graph (built on first use and kept on the CostGrid: pass a CostGrid, not an array, to reuse
    it). ``coarse_factor`` is its block size (default :func:`default_block_size`).
    ``cost``, ``start`` and ``goal`` are as for :func:`planner.astar`. If a segment has no path (a split point
    landed in a pocket cut off from the route), that split point is dropped and the segment extended to the next
    one, so the result exists whenever start and goal are connected. ``heuristic`` is passed to each segment's
    A* (see :func:`planner.astar`).
    """
    from . import _kernels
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
    plan = None
    if segments == 1 or start == goal:
        points: list[Cell] = []
    elif split == "line":
        points = line_split_points(grid, start, goal, segments)
    else:
        if not grid.connected(start, goal):
            raise NoPathError(f"no path from cell {start} to cell {goal} (not connected)")
        plan = _guided_plan(grid, start, goal, segments, coarse_factor)
        points, expanded = plan.points, plan.expanded
    waypoints = [start, *[p for p in points if p != start and p != goal], goal]
    if plan is not None and len(plan.pieces) != len(waypoints) - 1:
        plan = None
    pieces: list[np.ndarray] = []
    used: list[Cell] = []
    ws = workspace.get(grid.rows * grid.cols)
    octile = heuristic == "octile" or (heuristic == "auto" and grid.landmarks is None)
    cost = 0.0  # the pieces' costs: with the (consistent) octile heuristic, each search's exact cost to its goal
    i = 0
    while i < len(waypoints) - 1:
        a = waypoints[i]
        j = i + 1
        if plan is not None and plan.pieces[i] is not None:  # a stretch of the route through exact entrances
            pieces.append(plan.pieces[i])
            cost += plan.piece_costs[i]
            if j < len(waypoints) - 1:
                used.append(waypoints[j])
            i = j
            continue
        fence = plan.fences[i] if plan is not None else None
        while True:
            b = waypoints[j]
            try:
                cells, n = _run_astar(grid, a[0] * grid.cols + a[1], b[0] * grid.cols + b[1], heuristic, fence,
                                      flat=True)
                expanded += n
                cost += float(ws.g[b[0] * grid.cols + b[1]])
                break
            except NoPathError:
                if fence is not None:
                    fence = None  # (cannot happen: the coarse route runs inside the fence) search unfenced
                    continue
                if j == len(waypoints) - 1:
                    raise NoPathError(f"no path from cell {start} to cell {goal}") from None
                j += 1  # drop an unreachable split point
        pieces.append(cells)
        if j < len(waypoints) - 1:
            used.append(b)
        i = j
    keys = np.concatenate([pieces[0]] + [p[1:] for p in pieces[1:]])
    kept = _kernels.erase_loops(keys, ws.parent)
    cut = kept.size < keys.size
    joined = _kernels.keys_to_cells(keys[kept] if cut else keys, grid.cols)
    if cut or not octile:  # (a landmark search may reopen a cell: its goal's g can exceed its path's cost)
        cost = float(step_costs(grid, joined).sum())
    return Path(cells=joined, cost=cost, expanded=int(expanded), split_points=tuple(used))
