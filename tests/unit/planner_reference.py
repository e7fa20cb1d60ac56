"""An independent reference for the planner tests: the same 8-neighbour graph solved by scipy's Dijkstra."""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

SQRT2 = np.sqrt(2.0)


def grid_graph(cost: np.ndarray) -> csr_matrix:
    """Directed graph of legal moves: into any passable 8-neighbour, diagonals only without corner cutting.

    The weight of a move is its length in cells (1 or sqrt 2) times the cost of the cell entered.
    """
    rows, cols = cost.shape
    ok = np.isfinite(cost)
    src, dst, w = [], [], []
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)):
        for r in range(rows):
            for c in range(cols):
                nr, nc = r + dr, c + dc
                if not (ok[r, c] and 0 <= nr < rows and 0 <= nc < cols and ok[nr, nc]):
                    continue
                if dr and dc and not (ok[r, nc] and ok[nr, c]):
                    continue
                src.append(r * cols + c)
                dst.append(nr * cols + nc)
                w.append((SQRT2 if dr and dc else 1.0) * cost[nr, nc])
    n = rows * cols
    return csr_matrix((w, (src, dst)), shape=(n, n))


def reference_cost(cost: np.ndarray, start, goal) -> float:
    """Optimal path cost from start to goal (inf if unreachable)."""
    g = grid_graph(cost)
    d = dijkstra(g, directed=True, indices=start[0] * cost.shape[1] + start[1])
    return float(d[goal[0] * cost.shape[1] + goal[1]])


def reference_field(cost: np.ndarray, source) -> np.ndarray:
    g = grid_graph(cost)
    return dijkstra(g, directed=True, indices=source[0] * cost.shape[1] + source[1]).reshape(cost.shape)


def assert_valid_path(cost: np.ndarray, cells: np.ndarray, start, goal) -> float:
    """Check a path is legal (8-neighbour steps, passable, no corner cutting, no repeats); return its cost."""
    cells = np.asarray(cells)
    assert tuple(cells[0]) == tuple(start), f"path starts at {tuple(cells[0])}, not {tuple(start)}"
    assert tuple(cells[-1]) == tuple(goal), f"path ends at {tuple(cells[-1])}, not {tuple(goal)}"
    assert len({tuple(c) for c in cells.tolist()}) == len(cells), "path repeats a cell"
    total = 0.0
    for (r0, c0), (r1, c1) in zip(cells[:-1].tolist(), cells[1:].tolist(), strict=True):
        dr, dc = r1 - r0, c1 - c0
        assert max(abs(dr), abs(dc)) == 1, f"step ({r0},{c0})->({r1},{c1}) is not to an 8-neighbour"
        assert np.isfinite(cost[r1, c1]), f"step into impassable cell ({r1},{c1})"
        if dr and dc:
            assert np.isfinite(cost[r0, c1]) and np.isfinite(cost[r1, c0]), f"corner cut at ({r0},{c0})->({r1},{c1})"
        total += (SQRT2 if dr and dc else 1.0) * cost[r1, c1]
    return total
