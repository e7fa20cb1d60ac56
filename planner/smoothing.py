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

from .grid import CostGrid
from .search import Path, step_costs


def shortcut(cost: Any, path: Path | np.ndarray) -> np.ndarray:
    """Vertices (M, 2) of (row, col) of the shortcut path; first and last cells are kept."""
    from . import _kernels
    grid = CostGrid.of(cost)
    cells = np.ascontiguousarray(path.cells if isinstance(path, Path) else path, dtype=np.int64)
    if cells.shape[0] <= 2:
        return cells.copy()
    keep = _kernels.shortcut_kernel(grid.flat, grid.rows, grid.cols, cells, step_costs(grid, cells))
    return cells[keep]


def drop_jogs(cost: Any, vertices: np.ndarray, min_segment_cells: float = 2.5) -> np.ndarray:
    """Remove vertices that make a segment shorter than ``min_segment_cells`` when the line that skips them is
    passable. Such jogs come from the grid (a one-cell step onto a cart path) and would ask a cart for a turn
    tighter than it can drive. The result may cost a little more than the input; it stays collision-free.
    """
    from . import _kernels
    grid = CostGrid.of(cost)
    v = [tuple(int(a) for a in row) for row in np.asarray(vertices, dtype=np.int64)]
    changed = True
    while changed and len(v) > 2:
        changed = False
        for i in range(1, len(v) - 1):
            short_in = np.hypot(v[i][0] - v[i - 1][0], v[i][1] - v[i - 1][1]) < min_segment_cells
            short_out = np.hypot(v[i + 1][0] - v[i][0], v[i + 1][1] - v[i][1]) < min_segment_cells
            if (short_in or short_out) and np.isfinite(
                    _kernels.line_cost(grid.flat, grid.rows, grid.cols, *v[i - 1], *v[i + 1])):
                del v[i]
                changed = True
                break
    return np.array(v, dtype=np.int64).reshape(-1, 2)


def polyline_cost(cost: Any, vertices: np.ndarray) -> float:
    """Cost of the straight segments joining ``vertices`` (grid units); inf if a segment is blocked."""
    from . import _kernels
    grid = CostGrid.of(cost)
    v = np.asarray(vertices, dtype=np.int64)
    return float(sum(_kernels.line_cost(grid.flat, grid.rows, grid.cols, int(a[0]), int(a[1]), int(b[0]), int(b[1]))
                     for a, b in itertools.pairwise(v)))


def round_corners(course, cost: Any, pts: np.ndarray, radius_m: float, step_m: float = 0.5) -> np.ndarray:
    """Replace each corner of a polyline (course metres) by a circular arc of up to ``radius_m``.

    A cart cannot turn on the spot; an arc it can follow keeps it on the planned line. The arc is tangent to both
    segments, never uses more than half of either, and is kept only if every point of it lies on a passable
    cell of ``cost`` (else a radius half as large is tried, down to 0.25 m, else the corner stays).
    """
    grid = CostGrid.of(cost)
    pts = np.asarray(pts, dtype=float)
    if len(pts) < 3 or radius_m <= 0:
        return pts.copy()
    out = [pts[0]]
    prev_cut = 0.0  # length of the previous segment already used by the previous arc
    for i in range(1, len(pts) - 1):
        a, v, b = pts[i - 1], pts[i], pts[i + 1]
        lin, lout = np.hypot(*(v - a)), np.hypot(*(b - v))
        if lin < 1e-9 or lout < 1e-9:
            out.append(v)
            prev_cut = 0.0
            continue
        uin, uout = (v - a) / lin, (b - v) / lout
        turn = np.arctan2(uin[0] * uout[1] - uin[1] * uout[0], float(np.dot(uin, uout)))
        if abs(turn) < np.radians(3.0):
            out.append(v)
            prev_cut = 0.0
            continue
        arc = None
        r = radius_m
        while r >= 0.25:
            t = min(r * np.tan(abs(turn) / 2), 0.5 * lin, max(lin - prev_cut, 0.0), 0.5 * lout)
            rr = t / np.tan(abs(turn) / 2)
            p1 = v - uin * t
            normal = np.array([-uin[1], uin[0]]) * np.sign(turn)  # toward the inside of the turn
            centre = p1 + normal * rr
            n = max(2, int(np.ceil(rr * abs(turn) / step_m)) + 1)
            start = np.arctan2(p1[1] - centre[1], p1[0] - centre[0])
            angles = start + np.sign(turn) * np.linspace(0.0, abs(turn), n)
            cand = centre + rr * np.column_stack([np.cos(angles), np.sin(angles)])
            rows, cols = course.xy_to_cell(cand[:, 0], cand[:, 1])
            inside = (rows >= 0) & (rows < grid.rows) & (cols >= 0) & (cols < grid.cols)
            if inside.all() and np.all(np.isfinite(grid.cost[rows, cols])):
                arc, prev_cut = cand, t
                break
            r /= 2
        if arc is None:
            out.append(v)
            prev_cut = 0.0
        else:
            out.extend(arc)
    out.append(pts[-1])
    return np.array(out)


def to_waypoints(course, vertices: np.ndarray, spacing_m: float | None = None, corner_radius_m: float = 0.0,
                 cost: Any = None) -> np.ndarray:
    """(row, col) vertices -> (K, 3) array of (x, y, heading) in the course frame.

    With ``corner_radius_m`` (and the planning ``cost`` grid to check against) corners are rounded into arcs a
    cart can follow, see :func:`round_corners`. With ``spacing_m`` the straight segments are resampled so that no
    two consecutive waypoints are farther apart than that (the vertices are kept). Heading is that of the
    segment leaving a waypoint; the last waypoint keeps the heading of the segment that reaches it.
    """
    v = np.asarray(vertices, dtype=np.int64)
    x, y = course.cell_to_xy(v[:, 0], v[:, 1])
    pts = np.column_stack([np.atleast_1d(x), np.atleast_1d(y)])
    if corner_radius_m > 0 and len(pts) > 2:
        pts = round_corners(course, cost if cost is not None else course.planning_grid(), pts, corner_radius_m)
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
