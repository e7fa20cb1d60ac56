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


# --- safe-interval scheduling: the straightforward Python version of planner._kernels.sipp_kernel ----------------
INF = float("inf")


def safe_intervals(windows: list[tuple[float, float, str]], t0: float) -> list[tuple[float, float]]:
    free = []
    cur = t0
    for lo, hi, _ in windows:
        if hi <= cur:
            continue
        if lo > cur:
            free.append((cur, lo))
        cur = max(cur, hi)
        if cur == INF:
            break
    if cur != INF:
        free.append((cur, INF))
    return free


def sipp(windows, t0, travel, dwell, stop_loss, park_s, min_hold_index):
    """Earliest-arrival pass over (waypoint, safe interval); returns (holds {waypoint: leave at} or None, the last
    waypoint the pass got to, -1 if not even the start)."""
    n = len(windows)
    intervals = [safe_intervals(sorted(w), t0) for w in windows]
    # best[i][k] = (arrival, parent k at i-1, departure from i-1, waited at i-1)
    best: list[list[tuple[float, int, float, bool] | None]] = [[None] * len(iv) for iv in intervals]
    for k, (a, b) in enumerate(intervals[0]):
        if a <= t0 < b:
            best[0][k] = (t0, -1, t0, False)
    reach = 0 if any(best[0]) else -1
    for i in range(n - 1):
        stay = dwell.get(i, 0.0)
        for k, entry in enumerate(best[i]):
            if entry is None:
                continue
            arrive = entry[0]
            hi_i = intervals[i][k][1]
            ready = arrive + stay  # must stand here at least this long
            if ready > hi_i:
                continue
            for k2, (lo, hi) in enumerate(intervals[i + 1]):
                # Moving from i to i+1 the cart is near both: the whole move must fall inside a safe interval
                # of each (this also rules out swapping places with a cart coming the other way).
                leave = max(ready, lo)
                waited = leave > ready + 1e-9
                if waited and i < min_hold_index:
                    continue
                cand = leave + travel[i] + (stop_loss if waited else 0.0)
                if cand >= min(hi, hi_i):
                    continue
                old = best[i + 1][k2]
                if old is None or cand < old[0]:
                    best[i + 1][k2] = (cand, k, leave, waited)
                    reach = i + 1
    last_stay = dwell.get(n - 1, 0.0) + park_s
    finals = [(e[0], k) for k, e in enumerate(best[n - 1]) if e is not None
              and e[0] + last_stay <= intervals[n - 1][k][1]]
    if not finals:
        return None, reach
    _, k = min(finals)
    holds = {}
    for i in range(n - 1, 0, -1):
        _arrival, parent, leave, waited = best[i][k]
        if waited:
            holds[i - 1] = leave
        k = parent
    return holds, reach




# --- unsafe windows: the one-trajectory-at-a-time version of planner.traffic.ReservationTable.window_arrays ---------
def window_arrays(table, points, exclude=None, radius=None, t_from=-INF, still_slack=0.0):
    """(point, lo, hi, owner name) of every unsafe window, as a sorted list (the table's answer, computed plainly)."""
    import numpy as np
    from scipy.spatial import cKDTree

    skip = {exclude} if isinstance(exclude, str) else set(exclude or ())
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    r = np.full(len(pts), table.separation + 1.0) if radius is None else np.broadcast_to(
        np.asarray(radius, dtype=float), (len(pts),))
    buf = table.time_buffer_s
    out = []
    for owner, traj in table.trajectories.items():
        if owner in skip:
            continue
        t_in, t_out = traj.windows
        xy = traj._all()[0]
        still = len(traj.xy) == 1 and traj.halo_xy is None
        for i, p in enumerate(pts):
            near = cKDTree(xy).query_ball_point(p, r[i] - (still_slack if still else 0.0))
            near = sorted(j for j in near if t_out[j] + buf >= t_from)
            run = None
            for j in near:
                lo, hi = t_in[j] - buf, t_out[j] + buf
                if run is not None and j == run[2] + 1 and lo <= run[3]:
                    run = (run[0], min(run[1], lo), j, hi, max(run[4], hi))
                else:
                    if run is not None:
                        out.append((i, run[1], run[4], owner))
                    run = (i, lo, j, hi, hi)
            if run is not None:
                out.append((i, run[1], run[4], owner))
    return sorted(out)
