"""Exact search on a cost grid: A* between two cells, and Dijkstra distance fields.

Frame: cells ``(row, col)``, row 0 at the top. Costs are in grid-length units (see :mod:`planner.grid`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import workspace
from .errors import NoPathError, PlanningError
from .grid import Cell, CostGrid

SQRT2 = float(np.sqrt(2.0))
_LM_MARGIN = 1.0e-3  # see planner.landmarks.MARGIN


@dataclass(frozen=True, eq=False)
class Path:
    """A planned grid path.

    ``cells``: (K, 2) int64 array of (row, col), start first, goal last, each step to an 8-neighbour.
    ``cost``: sum over moves of step length (1 or sqrt 2, in cells) times the cost of the cell entered.
    ``expanded``: nodes expanded by the search(es) that produced it.
    ``split_points``: for segmented searches, the (row, col) junctions actually used (start and goal excluded).
    """

    cells: np.ndarray
    cost: float
    expanded: int
    split_points: tuple[Cell, ...] = field(default=())

    def __len__(self) -> int:
        return int(self.cells.shape[0])

    @property
    def start(self) -> Cell:
        return int(self.cells[0, 0]), int(self.cells[0, 1])

    @property
    def goal(self) -> Cell:
        return int(self.cells[-1, 0]), int(self.cells[-1, 1])

    def length_cells(self) -> float:
        """Geometric length in cells (multiply by the resolution for metres)."""
        d = np.abs(np.diff(self.cells, axis=0))
        return float(np.sum(np.where(d.sum(axis=1) == 2, SQRT2, 1.0)))


def path_cost(grid: Any, cells: np.ndarray) -> float:
    """Recompute the cost of a cell sequence under the grid's cost model (inf if any step is illegal)."""
    g = CostGrid.of(grid)
    return float(step_costs(g, cells).sum())


def step_costs(grid: CostGrid, cells: np.ndarray) -> np.ndarray:
    """Per-cell cost of entering ``cells[i]`` from ``cells[i-1]`` (0 for the first cell; inf for illegal moves)."""
    from . import _kernels
    cells = np.ascontiguousarray(cells, dtype=np.int64).reshape(-1, 2)
    out = np.zeros(cells.shape[0], dtype=np.float64)
    if cells.shape[0] >= 2:
        _kernels.step_costs_kernel(grid.flat, grid.rows, grid.cols, cells, out)
    return out


HEURISTICS = ("auto", "octile", "landmarks")
_NO_LANDMARKS = np.zeros((1, 2), dtype=np.float32)
_NONE = np.zeros(0, dtype=np.int64)


def _search(grid: CostGrid, s: int, t: int, mode: int, lm=None, act=_NONE, reverse: bool = False,
            targets: np.ndarray = _NONE, stop_at: int = 0, fence: np.ndarray | None = None
            ) -> tuple[workspace.Workspace, int, int]:
    """Run :func:`planner._kernels.search_kernel` in this thread's workspace, growing the queue (or widening its
    buckets) and rerunning when a search needs it. ``fence``: flat cells the search treats as closed (it never
    enters them). Returns (workspace, status, expanded)."""
    from . import _kernels
    ws = workspace.get(grid.rows * grid.cols)
    hcache = ws.ensure_hcache() if mode == _kernels.LANDMARKS else ws.g
    table = lm.table if lm is not None else _NO_LANDMARKS
    inv_delta = grid.bucket_scale(mode)
    expanded = 0
    while True:
        gen = ws.next_gen()
        if fence is not None:
            ws.stamp[fence] = -gen
            ws.g[fence] = -np.inf  # never "reached more cheaply" (landmark searches may reopen closed cells)
        status, n = _kernels.search_kernel(
            grid.flat, grid.moves, grid.cols, s, t, mode, grid.min_cost, table, act, _LM_MARGIN, reverse, inv_delta,
            targets, stop_at, ws.g, ws.parent, ws.stamp, hcache, ws.mark, *ws.queue, gen,
        )
        expanded += n
        if status == _kernels.HEAP_FULL:
            ws.grow_heap()
        elif status == _kernels.OUT_OF_RANGE:
            inv_delta /= 2.0
        else:
            return ws, status, n


def _run_astar(grid: CostGrid, s: int, t: int, heuristic: str = "auto", fence: np.ndarray | None = None,
               flat: bool = False) -> tuple[np.ndarray, int]:
    """Run A* between flat cells; return (cells, expanded) or raise NoPathError.

    ``heuristic``: "octile" (octile distance x cheapest cost), "landmarks" (needs grid.prepare_landmarks()), or
    "auto" (landmarks when prepared, else octile). ``fence``: flat cells not to enter (see :func:`_search`).
    ``flat``: the cells as flat indices (int64), not (row, col) pairs.
    """
    from . import _kernels
    if heuristic not in HEURISTICS:
        raise PlanningError(f"heuristic must be one of {', '.join(HEURISTICS)}, got {heuristic!r}")
    lm = grid.landmarks if heuristic != "octile" else None
    if heuristic == "landmarks" and lm is None:
        raise PlanningError("heuristic='landmarks' needs grid.prepare_landmarks() first")
    if lm is not None:
        ws, status, expanded = _search(grid, s, t, _kernels.LANDMARKS, lm, lm.active(s, t), fence=fence)
    else:
        ws, status, expanded = _search(grid, s, t, _kernels.OCTILE, fence=fence)
    if status == _kernels.NO_PATH:
        sr, sc = divmod(s, grid.cols)
        tr, tc = divmod(t, grid.cols)
        raise NoPathError(f"no path from cell ({sr}, {sc}) to cell ({tr}, {tc}) ({expanded} cells searched)")
    if flat:
        return _kernels.trace_keys(ws.parent, s, t), expanded
    return _kernels.trace_path(ws.parent, s, t, grid.cols), expanded


def astar(cost: Any, start: Any, goal: Any, heuristic: str = "auto") -> Path:
    """Optimal 8-neighbour path from ``start`` to ``goal`` (both ``(row, col)``), with no corner cutting.

    ``cost`` is a 2-D array (cost per metre, ``np.inf`` impassable), a :class:`CostGrid`, or a course (then its
    default planning grid is used and ``start``/``goal`` may be place names). Ties are broken deterministically.
    ``heuristic``: "octile", "landmarks" (see :meth:`CostGrid.prepare_landmarks`) or "auto" (landmarks when
    the grid has them). Every heuristic is admissible: the path is optimal whichever is used.
    Raises OutsideGridError, ImpassableError or NoPathError (all PlanningError).
    """
    grid, start, goal = _resolve(cost, start, goal)
    s = grid.check(start, "start")
    t = grid.check(goal, "goal")
    cells, expanded = _run_astar(grid, s, t, heuristic)
    return Path(cells=cells, cost=float(step_costs(grid, cells).sum()), expanded=int(expanded))


def _resolve(cost: Any, start: Any, goal: Any) -> tuple[CostGrid, Any, Any]:
    """Coerce the grid; resolve place names through a course or planning grid when one is given."""
    resolver = getattr(cost, "cell_of", None)
    if resolver is None and hasattr(cost, "planning_grid") and callable(cost.planning_grid):
        resolver = cost.planning_grid().cell_of
    if resolver is not None:
        start = resolver(start) if isinstance(start, str) else start
        goal = resolver(goal) if isinstance(goal, str) else goal
    return CostGrid.of(cost), start, goal


def distance_field(cost: Any, source: Any, reverse: bool = False) -> np.ndarray:
    """Exact cost from ``source`` (row, col) to every cell, as a 2-D float64 array (inf = unreachable).

    With ``reverse=True`` it is the cost *from* every cell *to* ``source`` instead (the two differ because a move
    is charged by the cell it enters). One call answers "how far is every cart from this pickup".
    """
    from . import _kernels
    grid, source, _ = _resolve(cost, source, None)
    s = grid.check(source, "source")
    ws, _, _ = _search(grid, s, -1, _kernels.DIJKSTRA, reverse=reverse)
    out = np.empty(grid.rows * grid.cols, dtype=np.float64)
    _kernels.extract_field(ws.g, ws.stamp, ws.gen, out)
    return out.reshape(grid.rows, grid.cols)


def costs_to(cost: Any, cells: Any, goal: Any) -> np.ndarray:
    """Exact path cost from each of ``cells`` (a sequence of (row, col)) to ``goal``; inf where unreachable.

    One reverse Dijkstra from ``goal`` that stops once every reachable cell of ``cells`` is settled, so the
    cost of asking for a few carts near a pickup is far less than a full field. Cells outside the grid or on
    impassable ground get inf.
    """
    from . import _kernels
    grid, goal, _ = _resolve(cost, goal, None)
    t = grid.check(goal, "goal")
    arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    out = np.full(arr.shape[0], np.inf)
    valid = [i for i, (r, c) in enumerate(arr) if grid.passable((int(r), int(c))) and grid.connected((r, c), divmod(t, grid.cols))]
    if not valid:
        return out
    flat = np.array([arr[i, 0] * grid.cols + arr[i, 1] for i in valid], dtype=np.int64)
    ws, _, _ = _search(grid, t, -1, _kernels.DIJKSTRA, reverse=True, targets=flat, stop_at=len(set(flat.tolist())))
    got = np.empty(flat.size, dtype=np.float64)
    _kernels.gather_settled(ws.g, ws.stamp, ws.gen, flat, got)
    out[valid] = got
    return out
