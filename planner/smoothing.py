"""From a grid path to something a cart can drive: line-of-sight shortcuts, then waypoints in course metres.

Shortcuts: a stretch of the grid path is replaced by the straight segment between its ends when that segment
crosses only passable cells (no corner cutting, see :func:`planner._kernels.line_cost`) and is no dearer than
the stretch it replaces. Because the planning grid is already inflated by the cart's footprint, a passable
segment keeps the cart body clear of obstacles.

Waypoints: (x, y, heading) in the course frame: metres, x east, y north; heading in radians, counter-clockwise
from +x (east), the direction of travel toward the next waypoint.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from . import _kernels
from .grid import CostGrid
from .search import Path, step_costs


def shortcut(cost: Any, path: Path | np.ndarray) -> np.ndarray:
    """Vertices (M, 2) of (row, col) of the shortcut path; first and last cells are kept."""
    grid = CostGrid.of(cost)
    cells = np.ascontiguousarray(path.cells if isinstance(path, Path) else path, dtype=np.int64)
    if cells.shape[0] <= 2:
        return cells.copy()
    keep = _kernels.shortcut_kernel(grid.flat, grid.rows, grid.cols, cells, step_costs(grid, cells))
    return cells[keep]


def polyline_cost(cost: Any, vertices: np.ndarray) -> float:
    """Cost of the straight segments joining ``vertices`` (grid units); inf if a segment is blocked."""
    grid = CostGrid.of(cost)
    v = np.asarray(vertices, dtype=np.int64)
    return float(sum(_kernels.line_cost(grid.flat, grid.rows, grid.cols, int(a[0]), int(a[1]), int(b[0]), int(b[1]))
                     for a, b in itertools.pairwise(v)))


def to_waypoints(course, vertices: np.ndarray, spacing_m: float | None = None) -> np.ndarray:
    """(row, col) vertices -> (K, 3) array of (x, y, heading) in the course frame.

    With ``spacing_m`` the straight segments are resampled so that no two consecutive waypoints are farther
    apart than that (the vertices are kept). Heading is that of the segment leaving a waypoint; the last
    waypoint keeps the heading of the segment that reaches it.
    """
    v = np.asarray(vertices, dtype=np.int64)
    x, y = course.cell_to_xy(v[:, 0], v[:, 1])
    pts = np.column_stack([np.atleast_1d(x), np.atleast_1d(y)])
    if spacing_m is not None and len(pts) > 1:
        out = [pts[:1]]
        for a, b in itertools.pairwise(pts):
            n = max(1, int(np.ceil(np.hypot(*(b - a)) / spacing_m - 1e-9)))
            t = np.arange(1, n + 1)[:, None] / n
            out.append(a + (b - a) * t)
        pts = np.concatenate(out)
    heading = np.zeros(len(pts))
    if len(pts) > 1:
        d = np.diff(pts, axis=0)
        seg = np.arctan2(d[:, 1], d[:, 0])
        heading[:-1] = seg
        heading[-1] = seg[-1]
    return np.column_stack([pts, heading])
