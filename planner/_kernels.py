"""Compiled hot loops of the planner (numba, ``cache=True``).

Everything here works on a *flat* C-ordered float64 cost array of ``rows * cols`` cells, where a cell's value is
its cost per metre of travel (``inf`` = impassable). A move from a cell to one of its 8 neighbours costs
``step * cost[entered]`` with ``step`` 1 for orthogonal and sqrt(2) for diagonal moves, in grid-length units
(multiply by the resolution for metres). A diagonal move is allowed only when both orthogonal cells beside it
are passable (no corner cutting).

The search kernels take their work arrays from the caller (see :mod:`planner.workspace`) and never allocate
anything proportional to the grid. A per-call *generation* stamp marks which entries of the work arrays belong
to the current search, so starting a new search costs O(1) instead of clearing the arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit

SQRT2 = np.sqrt(2.0)
INF = np.inf

# Neighbour order: 4 orthogonal moves first, then 4 diagonals. Fixed order = deterministic results.
DR = np.array([-1, 0, 1, 0, -1, 1, 1, -1], dtype=np.int64)
DC = np.array([0, 1, 0, -1, 1, 1, -1, -1], dtype=np.int64)

# Status codes returned by the kernels.
FOUND = 0
NO_PATH = -1
HEAP_FULL = -2


@njit(cache=True, nogil=True)
def grid_stats(cost):
    """Return (smallest finite cost, number of NaN or negative entries, number of finite entries)."""
    best = INF
    bad = 0
    finite = 0
    for i in range(cost.size):
        v = cost[i]
        if v != v or v < 0.0:
            bad += 1
        elif v < INF:
            finite += 1
            if v < best:
                best = v
    return best, bad, finite


@njit(cache=True, nogil=True, inline="always")
def _before(f1, g1, n1, f2, g2, n2):
    """Heap order: smaller f first; on equal f, larger g (nearer the goal); then the smaller cell index."""
    if f1 != f2:
        return f1 < f2
    if g1 != g2:
        return g1 > g2
    return n1 < n2


@njit(cache=True, nogil=True, inline="always")
def _pop(hf, hg, hn, pos, size):
    """Remove the root of a heap of ``size`` items (size already decremented); sift the last item down."""
    f = hf[size]
    gg = hg[size]
    n = hn[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        b = left
        right = left + 1
        if right < size and _before(hf[right], hg[right], hn[right], hf[left], hg[left], hn[left]):
            b = right
        if _before(hf[b], hg[b], hn[b], f, gg, n):
            hf[i] = hf[b]
            hg[i] = hg[b]
            hn[i] = hn[b]
            pos[hn[i]] = i
            i = b
        else:
            break
    hf[i] = f
    hg[i] = gg
    hn[i] = n
    pos[n] = i


@njit(cache=True, nogil=True, inline="always")
def _rise(hf, hg, hn, pos, i, f, gg, n):
    """Place item (f, gg, n) at slot ``i`` or above it (insert or decrease-key), moving parents down."""
    while i > 0:
        q = (i - 1) >> 1
        if _before(f, gg, n, hf[q], hg[q], hn[q]):
            hf[i] = hf[q]
            hg[i] = hg[q]
            hn[i] = hn[q]
            pos[hn[i]] = i
            i = q
        else:
            break
    hf[i] = f
    hg[i] = gg
    hn[i] = n
    pos[n] = i


@njit(cache=True, nogil=True, inline="always")
def _octile(r, c, gr, gc, scale):
    dr = abs(r - gr)
    dc = abs(c - gc)
    if dr > dc:
        return scale * (dr + (SQRT2 - 1.0) * dc)
    return scale * (dc + (SQRT2 - 1.0) * dr)


@njit(cache=True, nogil=True)
def astar_kernel(cost, rows, cols, start, goal, hscale, g, parent, stamp, pos, hf, hg, hn, gen):
    """Exact A* from flat cell ``start`` to flat cell ``goal``.

    ``hscale`` is the smallest finite cost in the grid: octile distance times it is a consistent heuristic, so
    a closed cell is never reopened. Work arrays: ``g`` (float64), ``parent``/``stamp``/``pos`` (int32) of at
    least ``rows * cols``; ``hf``/``hg`` (float64) and ``hn`` (int32) form an indexed binary heap of f, g and
    cell. ``pos`` is a cell's heap slot, -1 once closed. Returns ``(status, expanded)``; on ``FOUND`` the path
    is in ``parent``.
    """
    cap = hn.size
    gr = goal // cols
    gcol = goal - gr * cols
    sr = start // cols
    sc = start - sr * cols
    stamp[start] = gen
    g[start] = 0.0
    parent[start] = -1
    hf[0] = _octile(sr, sc, gr, gcol, hscale)
    hg[0] = 0.0
    hn[0] = start
    pos[start] = 0
    size = 1
    expanded = 0
    while size > 0:
        cur = hn[0]
        size -= 1
        if size > 0:
            _pop(hf, hg, hn, pos, size)
        pos[cur] = -1  # closed
        expanded += 1
        if cur == goal:
            return FOUND, expanded
        r = cur // cols
        c = cur - r * cols
        gcur = g[cur]
        for k in range(8):
            nr = r + DR[k]
            nc = c + DC[k]
            if nr < 0 or nr >= rows or nc < 0 or nc >= cols:
                continue
            nb = nr * cols + nc
            w = cost[nb]
            if not w < INF:
                continue
            if k >= 4:
                if not (cost[r * cols + nc] < INF and cost[nr * cols + c] < INF):
                    continue
                ng = gcur + SQRT2 * w
            else:
                ng = gcur + w
            if stamp[nb] == gen:
                p = pos[nb]
                if p < 0 or ng >= g[nb]:
                    continue
            else:
                if size >= cap:
                    return HEAP_FULL, expanded
                stamp[nb] = gen
                p = size
                size += 1
            g[nb] = ng
            parent[nb] = cur
            _rise(hf, hg, hn, pos, p, ng + _octile(nr, nc, gr, gcol, hscale), ng, nb)
    return NO_PATH, expanded


@njit(cache=True, nogil=True)
def trace_path(parent, start, goal, cols):
    """Walk ``parent`` back from ``goal`` to ``start``; return a (K, 2) int64 array of (row, col), start first."""
    n = 1
    cur = goal
    while cur != start:
        cur = parent[cur]
        n += 1
    out = np.empty((n, 2), dtype=np.int64)
    cur = goal
    for i in range(n - 1, -1, -1):
        r = cur // cols
        out[i, 0] = r
        out[i, 1] = cur - r * cols
        if i > 0:
            cur = parent[cur]
    return out


@njit(cache=True, nogil=True)
def dijkstra_kernel(cost, rows, cols, source, reverse, dist, stamp, pos, mark, hf, hg, hn, gen, targets, stop_at):
    """Exact single-source Dijkstra (no heuristic), stopping early once ``stop_at`` targets are settled.

    With ``reverse=False`` ``dist`` receives the cost from ``source`` to each cell; with ``reverse=True`` the cost
    *from* each cell *to* ``source`` (each move is charged by the cell it leaves, which is the cell entered by
    the forward move). A cell's value is final when ``stamp == gen`` and ``pos == -1`` (settled); see
    :func:`extract_field`. ``targets`` holds flat cells; ``stop_at <= 0`` settles every reachable cell.
    ``mark`` (int32) is scratch for the target set. Returns ``(status, settled)``.
    """
    cap = hn.size
    remaining = 0
    if stop_at > 0:
        for t in targets:
            if mark[t] != gen:
                mark[t] = gen
                remaining += 1
        if remaining > stop_at:
            remaining = stop_at
    stamp[source] = gen
    dist[source] = 0.0
    hf[0] = 0.0
    hg[0] = 0.0
    hn[0] = source
    pos[source] = 0
    size = 1
    settled = 0
    while size > 0:
        cur = hn[0]
        size -= 1
        if size > 0:
            _pop(hf, hg, hn, pos, size)
        pos[cur] = -1
        settled += 1
        if stop_at > 0 and mark[cur] == gen:
            remaining -= 1
            if remaining <= 0:
                return FOUND, settled
        r = cur // cols
        c = cur - r * cols
        dcur = dist[cur]
        wcur = cost[cur]
        for k in range(8):
            nr = r + DR[k]
            nc = c + DC[k]
            if nr < 0 or nr >= rows or nc < 0 or nc >= cols:
                continue
            nb = nr * cols + nc
            w = cost[nb]
            if not w < INF:
                continue
            if reverse:
                w = wcur
            if k >= 4:
                if not (cost[r * cols + nc] < INF and cost[nr * cols + c] < INF):
                    continue
                nd = dcur + SQRT2 * w
            else:
                nd = dcur + w
            if stamp[nb] == gen:
                p = pos[nb]
                if p < 0 or nd >= dist[nb]:
                    continue
            else:
                if size >= cap:
                    return HEAP_FULL, settled
                stamp[nb] = gen
                p = size
                size += 1
            dist[nb] = nd
            _rise(hf, hg, hn, pos, p, nd, 0.0, nb)
    return FOUND, settled


@njit(cache=True, nogil=True)
def extract_field(dist, stamp, pos, gen, out):
    """Copy settled values of a Dijkstra run into ``out`` (float64); every other cell becomes ``inf``."""
    for i in range(out.size):
        if stamp[i] == gen and pos[i] == -1:
            out[i] = dist[i]
        else:
            out[i] = INF


@njit(cache=True, nogil=True)
def gather_settled(dist, stamp, pos, gen, cells, out):
    """``out[i]`` = settled cost of flat cell ``cells[i]``, or ``inf`` when it was not settled."""
    for i in range(cells.size):
        c = cells[i]
        if stamp[c] == gen and pos[c] == -1:
            out[i] = dist[c]
        else:
            out[i] = INF


@njit(cache=True, nogil=True)
def line_cost(cost, rows, cols, r0, c0, r1, c1):
    """Cost of the straight segment between the centres of cells (r0, c0) and (r1, c1), in grid units.

    The segment is walked cell by cell (Amanatides-Woo); each cell it passes through is charged its cost times
    the length of the segment inside it. A segment that passes exactly through a cell corner must have both
    cells beside that corner passable (the no-corner-cutting rule of the grid moves). Returns ``inf`` when the
    segment touches an impassable cell.
    """
    r = r0
    c = c0
    dr = r1 - r0
    dc = c1 - c0
    length = np.sqrt(dr * dr + dc * dc)
    if length == 0.0:
        return 0.0
    step_r = 1 if dr > 0 else -1
    step_c = 1 if dc > 0 else -1
    # Parametric distance t in [0, 1] along the segment to the next horizontal / vertical cell boundary.
    t_delta_r = abs(1.0 / dr) if dr != 0 else INF
    t_delta_c = abs(1.0 / dc) if dc != 0 else INF
    t_max_r = 0.5 * t_delta_r
    t_max_c = 0.5 * t_delta_c
    t = 0.0
    total = 0.0
    eps = 1e-12
    while True:
        w = cost[r * cols + c]
        if not w < INF:
            return INF
        t_next = min(t_max_r, t_max_c, 1.0)
        total += (t_next - t) * length * w
        if t_next >= 1.0 - eps:
            break
        t = t_next
        if abs(t_max_r - t_max_c) < eps:
            # Through a corner: both side cells must be passable, then step diagonally.
            if not (cost[(r + step_r) * cols + c] < INF and cost[r * cols + c + step_c] < INF):
                return INF
            r += step_r
            c += step_c
            t_max_r += t_delta_r
            t_max_c += t_delta_c
        elif t_max_r < t_max_c:
            r += step_r
            t_max_r += t_delta_r
        else:
            c += step_c
            t_max_c += t_delta_c
        if r < 0 or r >= rows or c < 0 or c >= cols:
            return INF
    return total


@njit(cache=True, nogil=True)
def shortcut_kernel(cost, rows, cols, cells, step_cost):
    """Greedy line-of-sight shortcutting of a grid path.

    ``cells`` is a (K, 2) path; ``step_cost[i]`` the grid cost of the move into ``cells[i]`` (0 for i = 0).
    From each kept vertex the kernel jumps to the farthest later vertex whose straight segment is passable and
    no dearer than the grid path it replaces. Returns the indices of the kept vertices (first and last kept).
    """
    k = cells.shape[0]
    keep = np.empty(k, dtype=np.int64)
    nkeep = 0
    prefix = np.empty(k, dtype=np.float64)
    acc = 0.0
    for i in range(k):
        acc += step_cost[i]
        prefix[i] = acc
    a = 0
    keep[nkeep] = 0
    nkeep += 1
    while a < k - 1:
        best = a + 1
        j = a + 2
        misses = 0
        while j < k:
            lc = line_cost(cost, rows, cols, cells[a, 0], cells[a, 1], cells[j, 0], cells[j, 1])
            if lc <= prefix[j] - prefix[a] + 1e-9:
                best = j
                misses = 0
            else:
                misses += 1
                if misses > 8:
                    break
            j += 1
        keep[nkeep] = best
        nkeep += 1
        a = best
    return keep[:nkeep].copy()


@njit(cache=True, nogil=True, inline="always")
def _landmark_h(lm, nb, gvals, act, na, margin):
    """Differential heuristic: max over active landmarks L of d(L,goal) - d(L,n) and d(n,L) - d(goal,L).

    ``lm[n, 2l]`` = d(L_l -> n), ``lm[n, 2l + 1]`` = d(n -> L_l) (float32). ``margin`` covers float32 rounding so
    the estimate stays a lower bound (admissible).
    """
    best = 0.0
    for j in range(na):
        l2 = 2 * act[j]
        a = gvals[2 * j] - lm[nb, l2]
        b = lm[nb, l2 + 1] - gvals[2 * j + 1]
        if a > best:
            best = a
        if b > best:
            best = b
    best -= margin
    return best if best > 0.0 else 0.0


@njit(cache=True, nogil=True)
def astar_landmark_kernel(cost, rows, cols, start, goal, lm, act, margin, g, parent, stamp, pos, hcache,
                          hf, hg, hn, gen):
    """Exact A* with a landmark (ALT) heuristic; same work arrays as :func:`astar_kernel` plus ``hcache``.

    The float32 landmark table makes the heuristic admissible but possibly a hair inconsistent, so a closed
    cell that is reached more cheaply is reopened (rare); the result is optimal either way.
    """
    cap = hn.size
    na = act.size
    gvals = np.empty(2 * na)
    for j in range(na):
        gvals[2 * j] = lm[goal, 2 * act[j]]
        gvals[2 * j + 1] = lm[goal, 2 * act[j] + 1]
    stamp[start] = gen
    g[start] = 0.0
    parent[start] = -1
    h0 = _landmark_h(lm, start, gvals, act, na, margin)
    hcache[start] = h0
    hf[0] = h0
    hg[0] = 0.0
    hn[0] = start
    pos[start] = 0
    size = 1
    expanded = 0
    while size > 0:
        cur = hn[0]
        size -= 1
        if size > 0:
            _pop(hf, hg, hn, pos, size)
        pos[cur] = -1
        expanded += 1
        if cur == goal:
            return FOUND, expanded
        r = cur // cols
        c = cur - r * cols
        gcur = g[cur]
        for k in range(8):
            nr = r + DR[k]
            nc = c + DC[k]
            if nr < 0 or nr >= rows or nc < 0 or nc >= cols:
                continue
            nb = nr * cols + nc
            w = cost[nb]
            if not w < INF:
                continue
            if k >= 4:
                if not (cost[r * cols + nc] < INF and cost[nr * cols + c] < INF):
                    continue
                ng = gcur + SQRT2 * w
            else:
                ng = gcur + w
            if stamp[nb] == gen:
                if ng >= g[nb]:
                    continue
                p = pos[nb]
                if p < 0:  # reopen
                    if size >= cap:
                        return HEAP_FULL, expanded
                    p = size
                    size += 1
                h = hcache[nb]
            else:
                if size >= cap:
                    return HEAP_FULL, expanded
                stamp[nb] = gen
                h = _landmark_h(lm, nb, gvals, act, na, margin)
                hcache[nb] = h
                p = size
                size += 1
            g[nb] = ng
            parent[nb] = cur
            _rise(hf, hg, hn, pos, p, ng + h, ng, nb)
    return NO_PATH, expanded


# --- safe-interval scheduling along a route (see planner.traffic) -----------------------------------------------
@njit(cache=True, nogil=True)
def safe_intervals_kernel(n, w_off, w_lo, w_hi, t0):
    """Per point 0..n-1, the free time intervals left by its unsafe windows ``w_lo/w_hi[w_off[i]:w_off[i+1]]``
    (sorted by start; they may overlap), from ``t0`` on. Returns flat ``(iv_off, iv_lo, iv_hi)``."""
    iv_off = np.zeros(n + 1, dtype=np.int64)
    iv_lo = np.empty(n + len(w_lo), dtype=np.float64)
    iv_hi = np.empty(n + len(w_lo), dtype=np.float64)
    m = 0
    for i in range(n):
        cur = t0
        for k in range(w_off[i], w_off[i + 1]):
            lo = w_lo[k]
            hi = w_hi[k]
            if hi <= cur:
                continue
            if lo > cur:
                iv_lo[m] = cur
                iv_hi[m] = lo
                m += 1
            if hi > cur:
                cur = hi
            if cur == INF:
                break
        if cur < INF:
            iv_lo[m] = cur
            iv_hi[m] = INF
            m += 1
        iv_off[i + 1] = m
    return iv_off, iv_lo[:m], iv_hi[:m]


@njit(cache=True, nogil=True)
def sipp_kernel(iv_off, iv_lo, iv_hi, t0, travel, dwell, stop_loss, last_stay, can_hold):
    """Earliest-arrival pass over (waypoint, safe interval) along a route of ``n = len(iv_off) - 1`` waypoints:
    ``travel[i]`` seconds to drive from i to i + 1, ``dwell[i]`` seconds to stand at i, ``stop_loss`` seconds lost
    by a hold (allowed at waypoint i only where ``can_hold[i]``), ``last_stay`` seconds to stand at the end.
    Moving from i to i + 1 must fall inside a safe interval
    of both. Returns ``(ok, leave, reach)``: ``leave[i]`` is the time to leave waypoint i after a hold there, or NaN;
    ``reach`` the last waypoint the pass could get to (-1 when not even the start is safe now; n - 1 and not ok:
    the end cannot be stood at for ``last_stay``)."""
    n = len(iv_off) - 1
    m = len(iv_lo)
    best = np.full(m, INF)
    parent = np.full(m, -1, dtype=np.int64)
    left = np.zeros(m)
    waited = np.zeros(m, dtype=np.bool_)
    hold_leave = np.full(n, np.nan)
    reach = -1
    for k in range(iv_off[0], iv_off[1]):
        if iv_lo[k] <= t0 < iv_hi[k]:
            best[k] = t0
            reach = 0
    for i in range(n - 1):
        if reach < i:
            break
        stay = dwell[i]
        for k in range(iv_off[i], iv_off[i + 1]):
            arrive = best[k]
            if arrive == INF:
                continue
            hi_i = iv_hi[k]
            ready = arrive + stay  # must stand here at least this long
            if ready > hi_i:
                continue
            for k2 in range(iv_off[i + 1], iv_off[i + 2]):
                lo = iv_lo[k2]
                hi = iv_hi[k2]
                leave = ready if ready >= lo else lo
                w = leave > ready + 1e-9
                if w and not can_hold[i]:
                    continue
                cand = leave + travel[i] + (stop_loss if w else 0.0)
                if cand >= min(hi, hi_i):
                    continue
                if cand < best[k2]:
                    best[k2] = cand
                    parent[k2] = k
                    left[k2] = leave
                    waited[k2] = w
                    reach = i + 1
    kbest = -1
    tbest = INF
    for k in range(iv_off[n - 1], iv_off[n]):
        if best[k] < INF and best[k] + last_stay <= iv_hi[k] and best[k] < tbest:
            tbest = best[k]
            kbest = k
    if kbest < 0:
        return False, hold_leave, reach
    k = kbest
    for i in range(n - 1, 0, -1):
        if waited[k]:
            hold_leave[i - 1] = left[k]
        k = parent[k]
    return True, hold_leave, reach


# --- the speed model's loops (see planner.kinematics) ------------------------------------------------------------
@njit(cache=True, nogil=True)
def brake_limits(limit, seg, decel):
    """In place: lower each point's speed limit (m/s) so the cart can brake at ``decel`` m/s^2 over the segments
    ``seg`` (metres) in time for every limit ahead."""
    for i in range(len(limit) - 2, -1, -1):
        reach = np.sqrt(limit[i + 1] ** 2 + 2.0 * decel * seg[i])
        if reach < limit[i]:
            limit[i] = reach


@njit(cache=True, nogil=True)
def drive_times(vlim, seg, rest, accel):
    """Seconds from leaving point 0 (at rest) to reaching each point: speeds under ``vlim`` (m/s) reached by
    accelerating at ``accel`` m/s^2 over ``seg`` (metres), starting from rest after every ``rest`` point."""
    n = len(vlim)
    v = np.zeros(n)
    for i in range(1, n):
        start = 0.0 if rest[i - 1] else v[i - 1]
        v[i] = min(vlim[i], np.sqrt(start * start + 2.0 * accel * seg[i - 1]))
    times = np.zeros(n)
    for i in range(1, n):
        v0 = 0.0 if rest[i - 1] else v[i - 1]
        avg = 0.5 * (v0 + v[i])
        if avg < 1e-6:  # from rest to rest over a short gap: accelerate half way, brake the rest
            avg = 0.5 * np.sqrt(accel * seg[i - 1])
        times[i] = times[i - 1] + seg[i - 1] / max(avg, 0.05)
    return times
