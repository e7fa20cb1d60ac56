"""Compiled hot loops of the planner (numba, ``cache=True``).

Everything here works on a *flat* C-ordered float64 cost array of ``rows * cols`` cells, where a cell's value is
its cost per metre of travel (``inf`` = impassable). A move from a cell to one of its 8 neighbours costs
``step * cost[entered]`` with ``step`` 1 for orthogonal and sqrt(2) for diagonal moves, in grid-length units
(multiply by the resolution for metres). A diagonal move is allowed only when both orthogonal cells beside it
are passable (no corner cutting).

The search kernel (A* with either heuristic, and Dijkstra) takes its work arrays from the caller (see
:mod:`planner.workspace`) and never allocates anything proportional to the grid. A per-call *generation* stamp
marks which entries of the work arrays belong to the current search, so starting a new search costs O(1)
instead of clearing the arrays. Legal moves come from a per-cell byte (:func:`move_mask`, cached on the
CostGrid), and the priority queue is a ring of buckets with a heap only for the lowest one (see
:func:`search_kernel`): profiling showed three quarters of an expansion's time in the heap of the old kernel.
"""

from __future__ import annotations

import numpy as np
from numba import njit

SQRT2 = np.sqrt(2.0)
INF = np.inf

# Neighbour order: 4 orthogonal moves first, then 4 diagonals. Fixed order = deterministic results.
DR = np.array([-1, 0, 1, 0, -1, 1, 1, -1], dtype=np.int64)
DC = np.array([0, 1, 0, -1, 1, 1, -1, -1], dtype=np.int64)

# Status codes returned by the search kernel.
FOUND = 0
NO_PATH = -1
HEAP_FULL = -2  # the queue's arrays are too small: grow them and search again
OUT_OF_RANGE = -3  # a key jumped further than the buckets reach: widen the buckets and search again

# Search modes of :func:`search_kernel`.
OCTILE = 0  # A*, octile distance x the cheapest cost
LANDMARKS = 1  # A*, landmark (ALT) bound
DIJKSTRA = 2  # no heuristic, no goal: settle cells until the queue is empty or the targets are settled


@njit(cache=True, nogil=True)
def move_mask(cost, rows, cols):
    """Per cell, a byte whose bit k says the move in direction k (``DR``/``DC``) is legal: the cell and its
    neighbour passable and, for a diagonal, both cells beside it passable (no corner cutting). 0 when the cell is
    impassable. The searches read this instead of checking bounds and side cells on every move."""
    out = np.zeros(rows * cols, dtype=np.uint8)
    for r in range(rows):
        for c in range(cols):
            if not cost[r * cols + c] < INF:
                continue
            bits = 0
            for k in range(8):
                nr = r + DR[k]
                nc = c + DC[k]
                if nr < 0 or nr >= rows or nc < 0 or nc >= cols or not cost[nr * cols + nc] < INF:
                    continue
                if k >= 4 and not (cost[r * cols + nc] < INF and cost[nr * cols + c] < INF):
                    continue
                bits |= 1 << k
            out[r * cols + c] = bits
    return out


@njit(cache=True, nogil=True, inline="always")
def _before(f1, g1, n1, f2, g2, n2):
    """Queue order: smaller f first; on equal f, larger g (nearer the goal); then the smaller cell index."""
    if f1 != f2:
        return f1 < f2
    if g1 != g2:
        return g1 > g2
    return n1 < n2


@njit(cache=True, nogil=True, inline="always")
def _heap_push(hf, hg, hn, size, f, gg, n):
    """Insert (f, gg, n) into a binary heap of ``size`` items (the caller then counts one more)."""
    i = size
    while i > 0:
        q = (i - 1) >> 1
        if _before(f, gg, n, hf[q], hg[q], hn[q]):
            hf[i] = hf[q]
            hg[i] = hg[q]
            hn[i] = hn[q]
            i = q
        else:
            break
    hf[i] = f
    hg[i] = gg
    hn[i] = n


@njit(cache=True, nogil=True, inline="always")
def _heap_pop(hf, hg, hn, size):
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
            i = b
        else:
            break
    hf[i] = f
    hg[i] = gg
    hn[i] = n


@njit(cache=True, nogil=True, inline="always")
def _lowest_bit(x):
    """Index of the lowest set bit of ``x`` (0 < x < 2**32)."""
    b = 0
    if x & 0xFFFF == 0:
        x >>= 16
        b += 16
    if x & 0xFF == 0:
        x >>= 8
        b += 8
    if x & 0xF == 0:
        x >>= 4
        b += 4
    if x & 0x3 == 0:
        x >>= 2
        b += 2
    if x & 0x1 == 0:
        b += 1
    return b


@njit(cache=True, nogil=True, inline="always")
def _octile(r, c, gr, gc, scale):
    dr = abs(r - gr)
    dc = abs(c - gc)
    if dr > dc:
        return scale * (dr + (SQRT2 - 1.0) * dc)
    return scale * (dc + (SQRT2 - 1.0) * dr)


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
def search_kernel(cost, moves, cols, start, goal, mode, hscale, lm, act, margin, reverse, inv_delta,
                  targets, stop_at, g, parent, stamp, hcache, mark, hf, hg, hn, ef, eg, en, enext, head, occ, gen):
    """Exact best-first search from flat cell ``start``: A* to ``goal`` (``mode`` OCTILE or LANDMARKS) or a
    Dijkstra (``mode`` DIJKSTRA, ``goal`` -1).

    Heuristics: OCTILE is the octile distance times ``hscale`` (the cheapest cost; consistent, so a closed cell
    is never reopened); LANDMARKS the bound of :func:`_landmark_h` from table ``lm`` over landmarks ``act`` (a
    hair inconsistent through float32 rounding: a closed cell reached more cheaply is reopened). DIJKSTRA with
    ``reverse`` charges each move by the cell it leaves (costs *to* ``start``); with ``stop_at > 0`` it stops once
    that many of ``targets`` (flat cells) are settled (``mark``, int32, is scratch for them).

    The queue is a *bucket queue*: the keys f of the open cells lie within a window above the smallest (a move
    raises f by at most sqrt 2 x (largest cost + the heuristic's slope)), so they are sorted into buckets of
    width ``1 / inv_delta`` on a ring of ``head.size`` (a power of two) buckets; only the lowest bucket is kept
    as a binary heap (``hf``/``hg``/``hn``), the others are linked lists in the pool ``ef``/``eg``/``en``/
    ``enext``; a bitmap (``occ``, 32 buckets per int64) finds the next non-empty bucket without stepping through
    empty ones (f may climb thousands of bucket widths between expansions in a maze). Cells leave the queue in exactly the order of one heap over all keys: (f, larger g, smaller cell).
    A cheaper path to a queued cell queues it again; the stale entry is skipped when it comes up.

    Work arrays (at least ``rows * cols``): ``g`` (float64) cost so far, ``parent`` (int32), ``stamp`` (int32:
    ``gen`` once reached in this search, ``-gen`` once closed), ``hcache`` (float64, LANDMARKS only). Returns
    ``(status, expanded)``; on FOUND the path is in ``parent``, and for DIJKSTRA a cell's cost is final where
    ``stamp == -gen``.
    """
    nbuckets = head.size
    off = np.empty(8, dtype=np.int64)
    for k in range(8):
        off[k] = DR[k] * cols + DC[k]
    for b in range(nbuckets):
        head[b] = -1
    for b in range(occ.size):
        occ[b] = 0
    closed = -gen
    gr = 0
    gcol = 0
    if goal >= 0:
        gr = goal // cols
        gcol = goal - gr * cols
    na = act.size
    gvals = np.empty(2 * na)
    if mode == LANDMARKS:
        for j in range(na):
            gvals[2 * j] = lm[goal, 2 * act[j]]
            gvals[2 * j + 1] = lm[goal, 2 * act[j] + 1]
    remaining = 0
    if stop_at > 0:
        for t in targets:
            if mark[t] != gen:
                mark[t] = gen
                remaining += 1
        if remaining > stop_at:
            remaining = stop_at
    stamp[start] = gen
    g[start] = 0.0
    parent[start] = -1
    f0 = 0.0
    if mode == OCTILE:
        f0 = _octile(start // cols, start % cols, gr, gcol, hscale)
    elif mode == LANDMARKS:
        f0 = _landmark_h(lm, start, gvals, act, na, margin)
        hcache[start] = f0
    cb = np.int64(f0 * inv_delta)  # the bucket the heap holds
    hf[0] = f0
    hg[0] = 0.0
    hn[0] = start
    size = 1  # entries in the heap
    free = -1  # pool slots given back (a list through enext)
    top = 0  # pool slots never used start here
    listed = 0  # entries in bucket lists
    expanded = 0
    while True:
        if size == 0:  # move the next non-empty bucket into the heap
            if listed == 0:
                return (FOUND if mode == DIJKSTRA else NO_PATH), expanded
            # The bitmap says which buckets hold entries: find the first after cb around the ring (the bucket cb
            # itself is empty: what reaches it now goes to the heap).
            idx = (cb + 1) & (nbuckets - 1)
            w = idx >> 5
            word = occ[w] & (-(1 << (idx & 31)))
            while word == 0:
                w = (w + 1) & (occ.size - 1)
                word = occ[w]
            idx = (w << 5) + _lowest_bit(word)
            cb += (idx - cb) & (nbuckets - 1)
            occ[w] &= ~(1 << (idx & 31))
            e = head[idx]
            head[idx] = -1
            while e >= 0:
                nxt = enext[e]
                if size >= hn.size:
                    return HEAP_FULL, expanded
                if np.int64(ef[e] * inv_delta) != cb:  # it came round the ring early: f rose too far in a move
                    return OUT_OF_RANGE, expanded
                _heap_push(hf, hg, hn, size, ef[e], eg[e], en[e])
                size += 1
                listed -= 1
                enext[e] = free
                free = e
                e = nxt
        cur = hn[0]
        gcur = hg[0]
        size -= 1
        if size > 0:
            _heap_pop(hf, hg, hn, size)
        if stamp[cur] == closed or gcur > g[cur]:
            continue  # stale: the cell was closed or queued again more cheaply
        stamp[cur] = closed
        expanded += 1
        if cur == goal:
            return FOUND, expanded
        if stop_at > 0 and mark[cur] == gen:
            remaining -= 1
            if remaining <= 0:
                return FOUND, expanded
        bits = moves[cur]
        r = cur // cols
        c = cur - r * cols
        wcur = cost[cur]
        for k in range(8):
            if not (bits >> k) & 1:
                continue
            nb = cur + off[k]
            s = stamp[nb]
            if s == closed and mode != LANDMARKS:
                continue
            w = wcur if reverse else cost[nb]
            ng = gcur + (SQRT2 * w if k >= 4 else w)
            if s == gen:
                if ng >= g[nb]:
                    continue
                h = hcache[nb] if mode == LANDMARKS else 0.0
            elif s == closed:  # LANDMARKS only
                if ng >= g[nb]:
                    continue
                stamp[nb] = gen  # reopened
                h = hcache[nb]
            else:
                stamp[nb] = gen
                h = 0.0
                if mode == LANDMARKS:
                    h = _landmark_h(lm, nb, gvals, act, na, margin)
                    hcache[nb] = h
            if mode == OCTILE:
                h = _octile(r + DR[k], c + DC[k], gr, gcol, hscale)
            g[nb] = ng
            parent[nb] = cur
            nf = ng + h
            b = np.int64(nf * inv_delta)
            if b <= cb:
                if size >= hn.size:
                    return HEAP_FULL, expanded
                _heap_push(hf, hg, hn, size, nf, ng, nb)
                size += 1
            else:
                if free >= 0:
                    e = free
                    free = enext[e]
                else:
                    if top >= en.size:
                        return HEAP_FULL, expanded
                    e = top
                    top += 1
                ef[e] = nf
                eg[e] = ng
                en[e] = nb
                idx = b & (nbuckets - 1)
                enext[e] = head[idx]
                head[idx] = e
                occ[idx >> 5] |= 1 << (idx & 31)
                listed += 1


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
def trace_keys(parent, start, goal):
    """Walk ``parent`` back from ``goal`` to ``start``; return the flat cells (int64), start first."""
    n = 1
    cur = goal
    while cur != start:
        cur = parent[cur]
        n += 1
    out = np.empty(n, dtype=np.int64)
    cur = goal
    for i in range(n - 1, -1, -1):
        out[i] = cur
        if i > 0:
            cur = parent[cur]
    return out


@njit(cache=True, nogil=True)
def keys_to_cells(keys, cols):
    """Flat cells -> a (K, 2) int64 array of (row, col)."""
    out = np.empty((keys.size, 2), dtype=np.int64)
    for i in range(keys.size):
        r = keys[i] // cols
        out[i, 0] = r
        out[i, 1] = keys[i] - r * cols
    return out


@njit(cache=True, nogil=True)
def step_costs_kernel(cost, rows, cols, cells, out):
    """``out[i]`` = cost of the move from ``cells[i - 1]`` into ``cells[i]`` (a (K, 2) array of (row, col)):
    its length times the cost of the cell entered; inf for a move that is not to a passable 8-neighbour inside
    the grid or that cuts a corner; ``out[0]`` = 0."""
    out[0] = 0.0
    for i in range(1, cells.shape[0]):
        r0 = cells[i - 1, 0]
        c0 = cells[i - 1, 1]
        r = cells[i, 0]
        c = cells[i, 1]
        dr = abs(r - r0)
        dc = abs(c - c0)
        if max(dr, dc) != 1 or r < 0 or r >= rows or c < 0 or c >= cols or r0 < 0 or r0 >= rows or c0 < 0 \
                or c0 >= cols:
            out[i] = INF
            continue
        w = cost[r * cols + c]
        if dr + dc == 2:
            if not (cost[r0 * cols + c] < INF and cost[r * cols + c0] < INF):
                out[i] = INF
                continue
            w = SQRT2 * w
        out[i] = w


@njit(cache=True, nogil=True)
def erase_loops(keys, pos):
    """Indices into ``keys`` (cell ids below ``pos.size``) of the walk with its loops cut out: when the walk
    returns to a cell, everything since that cell's first visit is dropped. ``pos`` (int32) is scratch used as a
    sparse set: never cleared, an entry counts only if it points back at its own key, so nothing proportional to
    the grid is touched."""
    out = np.empty(keys.size, dtype=np.int64)  # kept keys
    idx = np.empty(keys.size, dtype=np.int64)  # their indices into keys
    n = 0
    for i in range(keys.size):
        k = keys[i]
        p = pos[k]
        if 0 <= p < n and out[p] == k:
            n = p + 1  # back at a cell already on the walk: cut the loop
            continue
        pos[k] = n
        out[n] = k
        idx[n] = i
        n += 1
    return idx[:n].copy()


@njit(cache=True, nogil=True)
def extract_field(dist, stamp, gen, out):
    """Copy settled values of a Dijkstra run into ``out`` (float64); every other cell becomes ``inf``."""
    for i in range(out.size):
        if stamp[i] == -gen:
            out[i] = dist[i]
        else:
            out[i] = INF


@njit(cache=True, nogil=True)
def gather_settled(dist, stamp, gen, cells, out):
    """``out[i]`` = settled cost of flat cell ``cells[i]``, or ``inf`` when it was not settled."""
    for i in range(cells.size):
        c = cells[i]
        if stamp[c] == -gen:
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


# --- the reservation table's spatial join (see planner.traffic.ReservationTable.window_arrays) ---------------------
@njit(cache=True, nogil=True)
def near_windows(pts, r, r_still, all_xy, all_in, all_out, all_own, skip_own, still_own, t_from, buf, rmax):
    """The unsafe windows of a route's points ``pts`` (course metres) in a reservation table held flat: every
    table point g closer than ``r[i]`` metres to route point i (``r_still[i]`` if g's owner stands at one point,
    ``still_own``) makes i unsafe from ``all_in[g] - buf`` to ``all_out[g] + buf`` (seconds). Consecutive table
    points of one owner near the same route point with overlapping windows make one window (a pass). Owners in
    ``skip_own`` and windows over before ``t_from`` are left out. Returns (point, lo, hi, owner), sorted by
    point, then owner and pass.

    A uniform grid of ``rmax``-metre squares over the route's box, filled with the table points inside it by a
    counting sort, so each route point looks at the 3 x 3 squares around it only."""
    n_pts = pts.shape[0]
    if n_pts == 0 or rmax <= 0.0:
        return np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64)
    x0 = pts[0, 0]
    y0 = pts[0, 1]
    x1 = x0
    y1 = y0
    for i in range(n_pts):
        x0 = min(x0, pts[i, 0])
        x1 = max(x1, pts[i, 0])
        y0 = min(y0, pts[i, 1])
        y1 = max(y1, pts[i, 1])
    x0 -= rmax
    y0 -= rmax
    x1 += rmax
    y1 += rmax
    nx = int((x1 - x0) / rmax) + 1
    ny = int((y1 - y0) / rmax) + 1
    head = np.zeros(nx * ny + 1, dtype=np.int64)
    n_all = all_xy.shape[0]
    where = np.full(n_all, -1, dtype=np.int64)
    t_lim = t_from - buf
    for g in range(n_all):
        if skip_own[all_own[g]] or all_out[g] < t_lim:
            continue
        x = all_xy[g, 0]
        y = all_xy[g, 1]
        if x < x0 or x > x1 or y < y0 or y > y1:
            continue
        c = int((x - x0) / rmax) * ny + int((y - y0) / rmax)
        where[g] = c
        head[c + 1] += 1
    for c in range(nx * ny):
        head[c + 1] += head[c]
    fill = head[:-1].copy()
    members = np.empty(head[nx * ny], dtype=np.int64)
    for g in range(n_all):  # in order of g, so each square's members are sorted
        c = where[g]
        if c >= 0:
            members[fill[c]] = g
            fill[c] += 1
    near = np.empty(64, dtype=np.int64)  # one route point's table points
    cap = max(16, 2 * n_pts)
    w_i = np.empty(cap, dtype=np.int64)
    w_lo = np.empty(cap)
    w_hi = np.empty(cap)
    w_own = np.empty(cap, dtype=np.int64)
    n = 0
    for i in range(n_pts):
        px = pts[i, 0]
        py = pts[i, 1]
        cx = int((px - x0) / rmax)
        cy = int((py - y0) / rmax)
        m = 0
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                c = ax * ny + ay
                for k in range(head[c], head[c + 1]):
                    g = members[k]
                    d = np.hypot(all_xy[g, 0] - px, all_xy[g, 1] - py)
                    if d <= (r_still[i] if still_own[all_own[g]] else r[i]):
                        if m == len(near):
                            near = _grown(near, 2 * m)
                        near[m] = g
                        m += 1
        if m == 0:
            continue
        cand = np.sort(near[:m])  # by owner, then the owner's points in order
        prev = -2
        prev_hi = 0.0
        for k in range(m):
            g = cand[k]
            lo = all_in[g] - buf
            hi = all_out[g] + buf
            if n > 0 and g == prev + 1 and all_own[g] == all_own[prev] and lo <= prev_hi:
                w_lo[n - 1] = min(w_lo[n - 1], lo)  # the same pass goes on
                w_hi[n - 1] = max(w_hi[n - 1], hi)
            else:
                if n == cap:
                    cap *= 2
                    w_i = _grown(w_i, cap)
                    w_lo = _grown(w_lo, cap)
                    w_hi = _grown(w_hi, cap)
                    w_own = _grown(w_own, cap)
                w_i[n] = i
                w_lo[n] = lo
                w_hi[n] = hi
                w_own[n] = all_own[g]
                n += 1
            prev = g
            prev_hi = hi
    return w_i[:n], w_lo[:n], w_hi[:n], w_own[:n]


@njit(cache=True, nogil=True)
def _grown(a, cap):
    b = np.empty(cap, dtype=a.dtype)
    b[: len(a)] = a
    return b
