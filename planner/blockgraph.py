"""A coarse graph that guides segmented search: entrances on block borders joined by exact local costs (HPA*).

The grid is cut into blocks of ``factor x factor`` cells. Wherever passable cells face each other across a
block border, a maximal run of such facing pairs is an *entrance*; it gets one or more *transitions*. A short
entrance (at most ``BlockGraph.EXACT_RUN`` = 2 pairs, e.g. a two-cell corridor) is *exact*: every pair is a
transition, and the two diagonal moves between neighbouring pairs are transitions too, so every legal move
across it is one. A longer entrance is *sparse*: the middle of a run of 3, else the two ends and points at most
``factor // 2`` apart in between; its nodes are marked ``loose`` (a path may cross it between them). Each
transition is a pair of nodes (the cell on either side) joined by the move across; a block corner whose
diagonal move is legal is a transition too. Inside each block every node is joined to every other node it can
reach without leaving the block, by the exact cost of that local path (one small Dijkstra per node), and every
edge keeps its path as moves (one byte each), so a route expands into its cells without a search.

Every edge is a real move or a real path, so the cost of any route on the graph is the cost of a path a cart
can drive: the coarse optimum is never below the fine one. It is rarely much above it: a route is bent only
where it crosses a sparse entrance (to its nearest transition, at most ``factor // 4`` cells along the
border); where it crosses only exact ones, no path that crosses the borders where it does is cheaper (between
two crossings a path stays in one block, where the edge is the exact cost), so on a map whose entrances are all
short (a maze of two-cell corridors) the coarse route is a cheapest path. Unlike one representative cell per
block, a corridor that passes through a block's corner or two corridors that share a block keep their own
nodes and are never joined where the grid does not join them. A query joins its start and goal to the nodes of
their blocks by the same local search and runs A* on the graph; see :mod:`planner.segmented` for how guided
segmented A* uses the route (its nodes are the split points; a stretch through exact entrances is taken as it
is, any other segment is an exact A* fenced to the blocks of its stretch, so the joined path costs at most what
the coarse route does).

Building is one local search per node (0.1-0.8 s for a 1000 x 720 grid), done once per grid.
Frame: cells (row, col); costs in grid units as everywhere in the planner.
"""

from __future__ import annotations

import logging
import math
import time
from typing import NamedTuple

import numpy as np
from numba import njit

from . import workspace
from ._kernels import _heap_pop, _heap_push
from .grid import Cell, CostGrid

log = logging.getLogger(__name__)

SQRT2 = math.sqrt(2.0)
INF = math.inf
NO_MOVE = 255  # the parent move of a local search's source (see _local_dijkstra)
SENTINEL = 1.0e15  # stands for "unreachable" in the landmark tables (differences of two sentinels are 0)
_DR = np.array([-1, 0, 1, 0, -1, 1, 1, -1], dtype=np.int64)
_DC = np.array([0, 1, 0, -1, 1, 1, -1, -1], dtype=np.int64)
_MOVE_OF = np.full(9, 255, dtype=np.int64)  # (dr + 1) * 3 + (dc + 1) -> index of the move (dr, dc)
_MOVE_OF[(_DR + 1) * 3 + (_DC + 1)] = np.arange(8)


@njit(cache=True, nogil=True)
def _run_points(lo, hi, spacing, exact_run, out, m):
    """Append to ``out`` (from index m) the transition positions of a run of facing pairs ``lo..hi``: every pair
    of a run of at most ``exact_run`` pairs, the middle of a run of up to 3, else both ends and points at most
    ``spacing`` apart between. Returns the new count."""
    n = hi - lo + 1
    if n <= exact_run:
        for i in range(n):
            out[m] = lo + i
            m += 1
        return m
    if n <= 3:
        out[m] = lo + (n - 1) // 2
        return m + 1
    parts = -(-(n - 1) // spacing)  # ceil
    for k in range(parts + 1):
        out[m] = lo + (k * (n - 1)) // parts
        m += 1
    return m


@njit(cache=True, nogil=True)
def _border(cost, a0, b0, along, n, spacing, exact_run, pts, loose, a, b, step, sparse, m):
    """The transitions across one block border: cells ``a0 + i * along`` (one side) facing ``b0 + i * along``
    (the other), i < n. Appends to ``a``/``b``/``step``/``sparse`` from index m (see :func:`_transitions`);
    ``pts``/``loose`` are scratch of at least n + 1 entries. Returns the new count."""
    k = 0
    i = 0
    while i < n:
        wa = cost[a0 + i * along]
        wb = cost[b0 + i * along]
        if wa < INF and wb < INF:
            lo = i
            while i + 1 < n and cost[a0 + (i + 1) * along] == wa and cost[b0 + (i + 1) * along] == wb:
                i += 1
            k0 = k
            k = _run_points(lo, i, spacing, exact_run, pts, k)
            for j in range(k0, k):
                loose[j] = i - lo + 1 > exact_run
        i += 1
    for j in range(k):
        p = pts[j]
        a[m] = a0 + p * along
        b[m] = b0 + p * along
        step[m] = 1.0
        sparse[m] = loose[j]
        m += 1
        if j + 1 < k and pts[j + 1] == p + 1:  # two neighbouring pairs: the diagonal moves between them too
            q = p + 1
            a[m] = a0 + p * along
            b[m] = b0 + q * along
            a[m + 1] = a0 + q * along
            b[m + 1] = b0 + p * along
            step[m] = SQRT2
            step[m + 1] = SQRT2
            sparse[m] = loose[j] or loose[j + 1]
            sparse[m + 1] = sparse[m]
            m += 2
    return m


@njit(cache=True, nogil=True)
def _transitions(cost, rows, cols, f, spacing, exact_run):
    """Transitions across block borders: arrays (a, b, step, sparse) of flat cells on either side, the move's
    length (1 straight across, sqrt 2 diagonally) and whether it belongs to a *sparse* entrance (a run longer
    than ``exact_run``, whose transitions are a few of its pairs: a path may cross it elsewhere). An entrance is a
    run of facing pairs of the same two costs, so a cart path that crosses a border through rough gets a
    transition of its own. Neighbouring transition pairs are joined by their two diagonal moves as well, and a
    block corner whose diagonal move is legal is a transition; so where every entrance of a border is at most
    ``exact_run`` pairs long, every legal move across it is a transition."""
    cap = 12 * rows * cols // max(f, 1) + 16
    a = np.empty(cap, dtype=np.int64)
    b = np.empty(cap, dtype=np.int64)
    step = np.empty(cap, dtype=np.float64)
    sparse = np.empty(cap, dtype=np.bool_)
    pts = np.empty(max(rows, cols) + 8, dtype=np.int64)
    loose = np.empty(max(rows, cols) + 8, dtype=np.bool_)
    m = 0
    for c in range(f, cols, f):  # vertical borders (between columns c - 1 and c), one block at a time
        for r0 in range(0, rows, f):
            m = _border(cost, r0 * cols + c - 1, r0 * cols + c, cols, min(r0 + f, rows) - r0, spacing, exact_run,
                        pts, loose, a, b, step, sparse, m)
    for r in range(f, rows, f):  # horizontal borders (between rows r - 1 and r)
        for c0 in range(0, cols, f):
            m = _border(cost, (r - 1) * cols + c0, r * cols + c0, 1, min(c0 + f, cols) - c0, spacing, exact_run,
                        pts, loose, a, b, step, sparse, m)
    # Block corners: a legal diagonal move between the two diagonal blocks (all four cells passable).
    for r in range(f, rows, f):
        for c in range(f, cols, f):
            nw = (r - 1) * cols + c - 1
            ne = (r - 1) * cols + c
            sw = r * cols + c - 1
            se = r * cols + c
            if cost[nw] < INF and cost[ne] < INF and cost[sw] < INF and cost[se] < INF:
                a[m] = nw
                b[m] = se
                a[m + 1] = ne
                b[m + 1] = sw
                step[m] = SQRT2
                step[m + 1] = SQRT2
                sparse[m] = False
                sparse[m + 1] = False
                m += 2
    return a[:m], b[:m], step[:m], sparse[:m]


@njit(cache=True, nogil=True)
def _local_dijkstra(cost, cols, r_lo, r_hi, c_lo, c_hi, source, reverse, dist, stamp, gen, par, hf, hg, hn):
    """Exact costs from flat cell ``source`` to the cells of rows [r_lo, r_hi) x cols [c_lo, c_hi), moving only
    inside that window (``reverse``: costs from each cell *to* ``source``, each move charged by the cell it
    leaves). ``dist``/``stamp``/``par`` are window-sized scratch (index (r - r_lo) * w + c - c_lo), valid where
    ``stamp == gen``: ``par`` (uint8) the move (index into ``_DR``/``_DC``) by which the cell was reached, so
    the cheapest path to it is traced back (see :func:`_refine`; ``NO_MOVE`` at the source); the heap arrays
    ``hf``/``hg``/``hn`` need room for 8 entries per window cell."""
    w = c_hi - c_lo
    s = (source // cols - r_lo) * w + (source % cols - c_lo)
    dist[s] = 0.0
    stamp[s] = gen
    par[s] = NO_MOVE
    hf[0] = 0.0
    hg[0] = 0.0
    hn[0] = s
    size = 1
    while size > 0:
        d = hf[0]
        cur = hn[0]
        size -= 1
        if size > 0:
            _heap_pop(hf, hg, hn, size)
        if d > dist[cur]:
            continue
        lr = cur // w
        lc = cur - lr * w
        r = lr + r_lo
        c = lc + c_lo
        wcur = cost[r * cols + c]
        for k in range(8):
            nr = r + _DR[k]
            nc = c + _DC[k]
            if nr < r_lo or nr >= r_hi or nc < c_lo or nc >= c_hi:
                continue
            wv = cost[nr * cols + nc]
            if not wv < INF:
                continue
            if k >= 4 and not (cost[r * cols + nc] < INF and cost[nr * cols + c] < INF):
                continue
            if reverse:
                wv = wcur
            nd = d + (SQRT2 * wv if k >= 4 else wv)
            nb = (nr - r_lo) * w + nc - c_lo
            if stamp[nb] == gen and nd >= dist[nb]:
                continue
            dist[nb] = nd
            stamp[nb] = gen
            par[nb] = k
            _heap_push(hf, hg, hn, size, nd, 0.0, nb)
            size += 1


@njit(cache=True, nogil=True)
def _intra_edges(cost, rows, cols, f, block_ptr, block_cells):
    """Edges between the nodes of each block: the exact cost of the cheapest path inside the block, in both
    directions. ``block_cells[block_ptr[k]:block_ptr[k + 1]]`` are the flat cells of block k's nodes. Returns
    (src, dst, cost, path_ptr, path_moves): edge e's path is the moves ``path_moves[path_ptr[e]:path_ptr[e + 1]]``
    (indices into ``_DR``/``_DC``) from its source's cell to its destination's."""
    bcols = -(-cols // f)
    nblocks = block_ptr.size - 1
    total = 0
    for k in range(nblocks):
        n = block_ptr[k + 1] - block_ptr[k]
        total += n * (n - 1)
    src = np.empty(total, dtype=np.int64)
    dst = np.empty(total, dtype=np.int64)
    wt = np.empty(total, dtype=np.float64)
    ptr = np.zeros(total + 1, dtype=np.int64)
    moves = np.empty(max(16, total * f), dtype=np.uint8)
    dist = np.empty(f * f)
    stamp = np.zeros(f * f, dtype=np.int64)
    par = np.empty(f * f, dtype=np.uint8)
    hf = np.empty(8 * f * f + 8)
    hg = np.empty(8 * f * f + 8)
    hn = np.empty(8 * f * f + 8, dtype=np.int64)
    gen = 0
    m = 0
    nm = 0
    for k in range(nblocks):
        lo = block_ptr[k]
        hi = block_ptr[k + 1]
        if hi - lo < 2:
            continue
        r_lo = (k // bcols) * f
        c_lo = (k % bcols) * f
        r_hi = min(r_lo + f, rows)
        c_hi = min(c_lo + f, cols)
        w = c_hi - c_lo
        for i in range(lo, hi):
            gen += 1
            _local_dijkstra(cost, cols, r_lo, r_hi, c_lo, c_hi, block_cells[i], False, dist, stamp, gen, par, hf,
                            hg, hn)
            ls = (block_cells[i] // cols - r_lo) * w + block_cells[i] % cols - c_lo
            for j in range(lo, hi):
                if j == i:
                    continue
                t = block_cells[j]
                lt = (t // cols - r_lo) * w + (t % cols - c_lo)
                if stamp[lt] != gen:
                    continue
                src[m] = i
                dst[m] = j
                wt[m] = dist[lt]
                n = 0  # the path's length, then its moves, traced back from the target
                cur = lt
                while cur != ls:
                    mv = par[cur]
                    cur -= _DR[mv] * w + _DC[mv]
                    n += 1
                if nm + n > moves.size:
                    grown = np.empty(2 * moves.size + n, dtype=np.uint8)
                    grown[:nm] = moves[:nm]
                    moves = grown
                cur = lt
                for q in range(nm + n - 1, nm - 1, -1):
                    mv = par[cur]
                    moves[q] = mv
                    cur -= _DR[mv] * w + _DC[mv]
                nm += n
                m += 1
                ptr[m] = nm
    return src[:m], dst[:m], wt[:m], ptr[: m + 1], moves[:nm].copy()


@njit(cache=True, nogil=True)
def _edge_paths(eid, ptr, moves, cross):
    """The move strings of the final edges: edge e is intra-block edge ``eid[e]`` (its moves ``moves[ptr[eid[e]]:
    ptr[eid[e] + 1]]``) or, where ``eid[e] < 0``, the one move ``cross[e]`` across a border. Returns
    (path_ptr, path_moves)."""
    n = eid.size
    out_ptr = np.zeros(n + 1, dtype=np.int64)
    for e in range(n):
        out_ptr[e + 1] = out_ptr[e] + (ptr[eid[e] + 1] - ptr[eid[e]] if eid[e] >= 0 else 1)
    out = np.empty(out_ptr[n], dtype=np.uint8)
    for e in range(n):
        if eid[e] >= 0:
            out[out_ptr[e] : out_ptr[e + 1]] = moves[ptr[eid[e]] : ptr[eid[e] + 1]]
        else:
            out[out_ptr[e]] = cross[e]
    return out_ptr, out


@njit(cache=True, nogil=True)
def _refine(path_ptr, path_moves, cols, edges, head, head_tree, head_f, first, last, tail_tree, tail, out):
    """The cells of a stretch of a coarse route (flat, into ``out``; returns how many): from flat cell ``head``
    to node cell ``first`` along ``head_tree`` (the parent moves of a forward local search from ``head`` in its
    block, window origin ``head_f`` = (row, col, width); skipped when ``head == first``), along the paths of
    ``edges``, then from node cell ``last`` to flat cell ``tail`` along ``tail_tree`` (a reverse local search
    from ``tail``, same window layout in ``head_f[3:]``; skipped when ``last == tail``)."""
    m = 0
    out[m] = head
    m += 1
    if first != head:  # traced back from ``first``, then reversed in place
        r_lo, c_lo, w = head_f[0], head_f[1], head_f[2]
        cur = first
        while cur != head:
            out[m] = cur
            m += 1
            r = cur // cols
            mv = head_tree[(r - r_lo) * w + cur - r * cols - c_lo]
            cur -= _DR[mv] * cols + _DC[mv]
        out[1:m] = out[1:m][::-1].copy()
    cur = first
    for i in range(edges.size):
        e = edges[i]
        for q in range(path_ptr[e], path_ptr[e + 1]):
            mv = path_moves[q]
            cur += _DR[mv] * cols + _DC[mv]
            out[m] = cur
            m += 1
    if last != tail:  # a reverse search: each cell's parent move leads from the cell towards ``tail``
        r_lo, c_lo, w = head_f[3], head_f[4], head_f[5]
        cur = last
        while cur != tail:
            r = cur // cols
            mv = tail_tree[(r - r_lo) * w + cur - r * cols - c_lo]
            cur -= _DR[mv] * cols + _DC[mv]
            out[m] = cur
            m += 1
    return m


@njit(cache=True, nogil=True)
def _block_costs(cost, rows, cols, f, cell, reverse, block_ptr, block_cells, par):
    """Exact costs inside the block of flat ``cell`` from it to each node of that block (``reverse``: from each
    node to it); inf where the node cannot be reached without leaving the block. ``par`` (uint8, f * f) gets the
    local search's parent moves (see :func:`_local_dijkstra`)."""
    bcols = -(-cols // f)
    k = (cell // cols // f) * bcols + (cell % cols) // f
    lo = block_ptr[k]
    hi = block_ptr[k + 1]
    out = np.full(hi - lo, INF)
    r_lo = (k // bcols) * f
    c_lo = (k % bcols) * f
    r_hi = min(r_lo + f, rows)
    c_hi = min(c_lo + f, cols)
    w = c_hi - c_lo
    dist = np.empty(f * f)
    stamp = np.zeros(f * f, dtype=np.int64)
    hf = np.empty(8 * f * f + 8)
    hg = np.empty(8 * f * f + 8)
    hn = np.empty(8 * f * f + 8, dtype=np.int64)
    _local_dijkstra(cost, cols, r_lo, r_hi, c_lo, c_hi, cell, reverse, dist, stamp, 1, par, hf, hg, hn)
    for j in range(lo, hi):
        t = block_cells[j]
        lt = (t // cols - r_lo) * w + (t % cols - c_lo)
        if stamp[lt] == 1:
            out[j - lo] = dist[lt]
    return out


@njit(cache=True, nogil=True, inline="always")
def _graph_h(v, node_cells, cols, hscale, tr, tc, lm_from, lm_to, goal_from, goal_to, nl):
    """Lower bound on the cost from node ``v`` to the goal (see :func:`_graph_search`)."""
    dr = abs(node_cells[v] // cols - tr)
    dc = abs(node_cells[v] % cols - tc)
    h = hscale * (max(dr, dc) + (SQRT2 - 1.0) * min(dr, dc))
    for k in range(nl):
        a = goal_from[k] - lm_from[v, k]
        if a > h:
            h = a
        b = lm_to[v, k] - goal_to[k]
        if b > h:
            h = b
    return h


@njit(cache=True, nogil=True)
def _graph_search(indptr, indices, weights, node_cells, cols, hscale, goal, lm_from, lm_to, goal_from, goal_to,
                  src_nodes, src_cost, dst_nodes, dst_cost):
    """Best-first search over the graph (CSR) from several sources (``src_cost[i]`` to reach ``src_nodes[i]``).

    With exits (``dst_cost[i]`` from node ``dst_nodes[i]`` to flat cell ``goal``) it is A* to the goal; its
    heuristic is the larger of the octile distance to ``goal`` times ``hscale`` (the cheapest cost) and the
    landmark bound max over landmarks L of d(L, goal) - d(L, n) and d(n, L) - d(goal, L) (``lm_from[n, l]`` =
    d(L_l, n), ``lm_to[n, l]`` = d(n, L_l); ``goal_from``/``goal_to`` the same for the goal): both consistent,
    since every edge is a real path. Without exits it is a Dijkstra from the sources over the whole graph.
    Returns (parent, parent edge, g, exit node used or -1, total cost or inf, nodes expanded); sources have
    parent (and parent edge) -1.
    """
    n = indptr.size - 1
    nl = lm_from.shape[1]
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    pedge = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    exit_cost = np.full(n, np.inf)
    for i in range(dst_nodes.size):
        if dst_cost[i] < exit_cost[dst_nodes[i]]:
            exit_cost[dst_nodes[i]] = dst_cost[i]
    astar = dst_nodes.size > 0
    tr = goal // cols
    tc = goal % cols
    cap = indices.size + src_nodes.size + 1  # (np.empty: only what is pushed is ever touched)
    hf = np.empty(cap)
    hg = np.empty(cap)
    hn = np.empty(cap, dtype=np.int64)
    size = 0
    for i in range(src_nodes.size):
        u = src_nodes[i]
        if src_cost[i] < g[u]:
            g[u] = src_cost[i]
            h = 0.0
            if astar:
                h = _graph_h(u, node_cells, cols, hscale, tr, tc, lm_from, lm_to, goal_from, goal_to, nl)
            _heap_push(hf, hg, hn, size, g[u] + h, 0.0, u)
            size += 1
    best = np.inf
    best_exit = -1
    expanded = 0
    while size > 0:
        fu = hf[0]
        u = hn[0]
        size -= 1
        if size > 0:
            _heap_pop(hf, hg, hn, size)
        if fu >= best:
            break
        if closed[u]:
            continue
        closed[u] = True
        expanded += 1
        gu = g[u]
        if gu + exit_cost[u] < best:
            best = gu + exit_cost[u]
            best_exit = u
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            nd = gu + weights[e]
            if nd < g[v] and not closed[v]:
                g[v] = nd
                parent[v] = u
                pedge[v] = e
                h = 0.0
                if astar:
                    h = _graph_h(v, node_cells, cols, hscale, tr, tc, lm_from, lm_to, goal_from, goal_to, nl)
                _heap_push(hf, hg, hn, size, nd + h, 0.0, v)
                size += 1
    return parent, pedge, g, best_exit, best, expanded


@njit(cache=True, nogil=True)
def _route_of(parent, last):
    """The nodes from a source to ``last`` along ``parent``."""
    n = 1
    u = last
    while parent[u] >= 0:
        u = parent[u]
        n += 1
    nodes = np.empty(n, dtype=np.int64)
    u = last
    for i in range(n - 1, -1, -1):
        nodes[i] = u
        u = parent[u]
    return nodes


@njit(cache=True, nogil=True)
def _block_parts(cost, rows, cols, f):
    """The parts of blocks: ``part`` (int32 per cell) numbers the cells joined inside their block (4-neighbour
    flood fill; -1 impassable); ``out_ptr``/``out_cells`` list, for part k, the passable cells of other blocks
    8-adjacent to it (where a search leaves it). No legal move joins two parts of one block (a diagonal move needs
    both cells beside it, and they would join them), so every way out of a part is listed."""
    n = rows * cols
    part = np.full(n, -1, dtype=np.int32)
    stack = np.empty(f * f + 1, dtype=np.int64)
    starts = np.empty(n + 1, dtype=np.int64)  # first cell of each part, in flood order (cells below)
    order = np.empty(n, dtype=np.int64)
    nparts = 0
    m = 0
    for br in range(0, rows, f):
        for bc in range(0, cols, f):
            r1 = min(br + f, rows)
            c1 = min(bc + f, cols)
            for r in range(br, r1):
                for c in range(bc, c1):
                    u0 = r * cols + c
                    if part[u0] >= 0 or not cost[u0] < INF:
                        continue
                    part[u0] = nparts
                    starts[nparts] = m
                    top = 1
                    stack[0] = u0
                    while top > 0:
                        top -= 1
                        u = stack[top]
                        order[m] = u
                        m += 1
                        ur = u // cols
                        uc = u - ur * cols
                        for d in range(4):
                            vr = ur + _DR[d]
                            vc = uc + _DC[d]
                            if vr < br or vr >= r1 or vc < bc or vc >= c1:
                                continue
                            v = vr * cols + vc
                            if part[v] < 0 and cost[v] < INF:
                                part[v] = nparts
                                stack[top] = v
                                top += 1
                    nparts += 1
    starts[nparts] = m
    out_ptr = np.zeros(nparts + 1, dtype=np.int64)
    out_cells = np.empty(16, dtype=np.int32)
    seen = np.full(n, -1, dtype=np.int32)  # last part that listed the cell
    k_out = 0
    for k in range(nparts):
        for j in range(starts[k], starts[k + 1]):
            u = order[j]
            ur = u // cols
            uc = u - ur * cols
            br = ur // f * f
            bc = uc // f * f
            if not (ur == br or ur == min(br + f, rows) - 1 or uc == bc or uc == min(bc + f, cols) - 1):
                continue  # inside the block: every neighbour is in the block
            for d in range(8):
                vr = ur + _DR[d]
                vc = uc + _DC[d]
                if vr < 0 or vr >= rows or vc < 0 or vc >= cols or (vr // f == ur // f and vc // f == uc // f):
                    continue
                v = vr * cols + vc
                if cost[v] < INF and seen[v] != k:
                    seen[v] = k
                    if k_out >= out_cells.size:
                        grown = np.empty(2 * out_cells.size, dtype=np.int32)
                        grown[:k_out] = out_cells[:k_out]
                        out_cells = grown
                    out_cells[k_out] = v
                    k_out += 1
        out_ptr[k + 1] = k_out
    return part, out_ptr, out_cells[:k_out].copy()


@njit(cache=True, nogil=True)
def _fences(part, out_ptr, out_cells, seeds, seed_ptr, stamp, gen0):
    """One fence per group of seed cells (group k: flat cells ``seeds[seed_ptr[k]:seed_ptr[k + 1]]``), as flat
    cells (concatenated) and offsets: the cells where a search leaves the parts of blocks the seeds lie in (see
    :func:`_block_parts`), less those in one of these parts. A search that treats them as closed stays in those
    parts. ``stamp`` (int32, at least one entry per part) is scratch, never cleared: ``gen0 + 2k`` marks group
    k's parts and ``gen0 + 2k + 1`` those already listed (the caller reserves these numbers, see
    :meth:`planner.workspace.Workspace.reserve_gens`)."""
    groups = seed_ptr.size - 1
    out = np.empty(1024, dtype=np.int64)
    ptr = np.zeros(groups + 1, dtype=np.int64)
    m = 0
    for k in range(groups):
        mine = gen0 + 2 * k
        listed = mine + 1
        for i in range(seed_ptr[k], seed_ptr[k + 1]):
            p = part[seeds[i]]
            if p >= 0:
                stamp[p] = mine
        for i in range(seed_ptr[k], seed_ptr[k + 1]):
            p = part[seeds[i]]
            if p < 0 or stamp[p] == listed:
                continue
            stamp[p] = listed
            for j in range(out_ptr[p], out_ptr[p + 1]):
                v = out_cells[j]
                q = part[v]
                if stamp[q] == mine or stamp[q] == listed:
                    continue  # a part of this group: not a way out
                if m >= out.size:
                    grown = np.empty(2 * out.size, dtype=np.int64)
                    grown[:m] = out[:m]
                    out = grown
                out[m] = v
                m += 1
        ptr[k + 1] = m
    return out[:m], ptr


class CoarseRoute(NamedTuple):
    """A route on the block graph: ``cells`` the flat cells of the nodes it passes (start and goal excluded),
    ``cum`` the cost from the start to each, ``cost`` the whole route's cost (a real path's: at least the
    optimum), ``expanded`` the graph nodes its search expanded; ``nodes`` those nodes and ``edges`` the edges
    between them (``edges[k]`` from node k to node k + 1), ``start``/``goal`` the flat cells it joins,
    ``head_tree``/``tail_tree`` the parent moves of the local searches from the start and to the goal in their
    blocks and ``window`` their blocks' (first row, first column, width) (see :meth:`BlockGraph.refine`)."""

    cells: np.ndarray
    cum: np.ndarray
    cost: float
    expanded: int
    nodes: np.ndarray
    edges: np.ndarray
    start: int
    goal: int
    head_tree: np.ndarray
    tail_tree: np.ndarray
    window: np.ndarray


class BlockGraph:
    """Entrances on the borders of ``factor x factor`` blocks, joined by exact local costs (see module doc).

    ``cells``: flat cell of each node; ``indptr``/``indices``/``weights``: the directed edges (CSR);
    ``block_ptr``: the nodes of block k (row-major index of the block) are ``block_ptr[k]:block_ptr[k + 1]``;
    ``lm_from``/``lm_to``: (nodes, LANDMARKS) graph distances from and to a few landmark nodes (farthest-point
    picks), which make the coarse A* a landmark (ALT) search (unreachable: ``SENTINEL``); ``part``/``out_ptr``/
    ``out_cells``: the parts of blocks and where each is left (see :func:`_block_parts`), for the fences;
    ``loose``: per node, whether it is a transition of a sparse entrance; ``path_ptr``/``path_moves``: edge e's
    path as moves (indices into ``_DR``/``_DC``), ``path_moves[path_ptr[e]:path_ptr[e + 1]]``.
    """

    TABLES = ("cells", "indptr", "indices", "weights", "block_ptr", "lm_from", "lm_to", "part", "out_ptr", "out_cells",
              "loose", "path_ptr", "path_moves")
    LANDMARKS = 8
    EXACT_RUN = 2

    def __init__(self, grid: CostGrid, factor: int, tables: dict[str, np.ndarray] | None = None):
        t0 = time.perf_counter()
        self.grid = grid
        self.factor = f = int(factor)
        if f < 2:
            raise ValueError(f"block size must be at least 2 cells, got {factor}")
        self.brows = -(-grid.rows // f)
        self.bcols = -(-grid.cols // f)
        if tables is not None:  # from a cache (see planner.tables): keyed by this grid's digest
            for name in self.TABLES:
                setattr(self, name, tables[name])
        else:
            self._build()
        self.seconds = time.perf_counter() - t0
        log.info("block graph: %d entrance nodes on %d blocks of %d x %d cells, %d edges, %s in %.2f s",
                 len(self.cells), self.brows * self.bcols, f, f, len(self.weights),
                 "read from the cache" if tables is not None else "built", self.seconds)

    def _build(self) -> None:
        grid, f = self.grid, self.factor
        a, b, step, sparse = _transitions(grid.flat, grid.rows, grid.cols, f, max(1, f // 2), self.EXACT_RUN)
        cells, inverse = np.unique(np.concatenate((a, b)), return_inverse=True)
        na, nb = inverse[: a.size], inverse[a.size :]
        loose = np.zeros(cells.size, dtype=bool)
        loose[na[sparse]] = True
        loose[nb[sparse]] = True
        # Number the nodes block by block, so that each block's nodes are contiguous.
        block = (cells // grid.cols // f) * self.bcols + (cells % grid.cols) // f
        order = np.argsort(block, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        cells, block, loose = cells[order], block[order], loose[order]
        na, nb = rank[na], rank[nb]
        self.cells = cells
        self.loose = loose
        self.block_ptr = np.searchsorted(block, np.arange(self.brows * self.bcols + 1)).astype(np.int64)
        isrc, idst, iw, iptr, imoves = _intra_edges(grid.flat, grid.rows, grid.cols, f, self.block_ptr, cells)
        # The move across a border costs its length times the cost of the cell entered.
        src = np.concatenate((isrc, na, nb))
        dst = np.concatenate((idst, nb, na))
        w = np.concatenate((iw, step * grid.flat[cells[nb]], step * grid.flat[cells[na]]))
        eid = np.concatenate((np.arange(isrc.size), np.full(2 * na.size, -1))).astype(np.int64)
        order = np.lexsort((w, dst, src))
        src, dst, w, eid = src[order], dst[order], w[order], eid[order]
        keep = np.ones(src.size, dtype=bool)  # one edge per (src, dst): the cheapest
        keep[1:] = (src[1:] != src[:-1]) | (dst[1:] != dst[:-1])
        src, dst, w, eid = src[keep], dst[keep], w[keep], eid[keep]
        self.indptr = np.searchsorted(src, np.arange(len(cells) + 1)).astype(np.int64)
        self.indices = dst.astype(np.int64)
        self.weights = w.astype(np.float64)
        # Each edge's path as moves (a border crossing: its one move), so a route expands into its cells.
        across = eid < 0
        a_rc, b_rc = np.divmod(cells[src[across]], grid.cols), np.divmod(cells[dst[across]], grid.cols)
        cross = np.zeros(src.size, dtype=np.uint8)
        cross[across] = _MOVE_OF[(b_rc[0] - a_rc[0] + 1) * 3 + (b_rc[1] - a_rc[1] + 1)]
        self.path_ptr, self.path_moves = _edge_paths(eid, iptr, imoves, cross)
        self._landmarks(src, dst, w)
        self.part, self.out_ptr, self.out_cells = _block_parts(grid.flat, grid.rows, grid.cols, f)

    def _landmarks(self, src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> None:
        """Distances from and to ``LANDMARKS`` nodes picked farthest-first in the largest part of the graph."""
        n = len(self.cells)
        k = min(self.LANDMARKS, n)
        order = np.argsort(dst, kind="stable")  # the reversed graph, for distances *to* a landmark
        r_indptr = np.searchsorted(dst[order], np.arange(n + 1)).astype(np.int64)
        r_indices, r_weights = src[order].astype(np.int64), w[order].astype(np.float64)
        self.lm_from = np.full((n, k), SENTINEL)
        self.lm_to = np.full((n, k), SENTINEL)
        if n == 0:
            return
        none = np.zeros((n, 0))
        empty_i, empty_f = np.zeros(0, dtype=np.int64), np.zeros(0)

        def dijkstra(indptr, indices, weights, node):
            return _graph_search(indptr, indices, weights, self.cells, self.grid.cols, 0.0, 0, none, none, empty_f,
                                 empty_f, np.array([node], dtype=np.int64), np.zeros(1), empty_i, empty_f)[2]

        labels = self.grid.components[np.divmod(self.cells, self.grid.cols)]
        main = np.flatnonzero(labels == np.bincount(labels).argmax())
        nearest = dijkstra(self.indptr, self.indices, self.weights, int(main[len(main) // 2]))
        for i in range(k):
            node = int(np.argmax(np.where(np.isfinite(nearest), nearest, -1.0)))
            fwd = dijkstra(self.indptr, self.indices, self.weights, node)
            self.lm_from[:, i] = np.where(np.isfinite(fwd), fwd, SENTINEL)
            rev = dijkstra(r_indptr, r_indices, r_weights, node)
            self.lm_to[:, i] = np.where(np.isfinite(rev), rev, SENTINEL)
            nearest = fwd if i == 0 else np.minimum(nearest, fwd)

    @classmethod
    def cached(cls, grid: CostGrid, factor: int, cache) -> BlockGraph:
        """The block graph of ``grid`` from ``cache`` (a planner.tables.TableCache), or built and stored there."""
        key = f"{grid.digest}-{int(factor)}"
        tables = cache.load("blockgraph", key)
        if tables is not None:
            return cls(grid, factor, tables)
        graph = cls(grid, factor)
        cache.store("blockgraph", key, graph.tables())
        return graph

    def tables(self) -> dict[str, np.ndarray]:
        """The arrays that make up the graph (for a cache; :class:`BlockGraph` takes them back as ``tables``)."""
        return {name: getattr(self, name) for name in self.TABLES}

    def block_of(self, cell: Cell) -> int:
        return (cell[0] // self.factor) * self.bcols + cell[1] // self.factor

    def route(self, start: Cell, goal: Cell) -> CoarseRoute | None:
        """The coarse route from ``start`` to ``goal`` (see :class:`CoarseRoute`); None when the two share a block
        (no guide needed) or no route exists."""
        g = self.grid
        if self.block_of(start) == self.block_of(goal):
            return None
        s = start[0] * g.cols + start[1]
        t = goal[0] * g.cols + goal[1]
        ks, kt = self.block_of(start), self.block_of(goal)
        src_nodes = np.arange(self.block_ptr[ks], self.block_ptr[ks + 1], dtype=np.int64)
        dst_nodes = np.arange(self.block_ptr[kt], self.block_ptr[kt + 1], dtype=np.int64)
        if src_nodes.size == 0 or dst_nodes.size == 0:
            return None
        f = self.factor
        head_tree = np.empty(f * f, dtype=np.uint8)
        tail_tree = np.empty(f * f, dtype=np.uint8)
        scratch = np.empty(f * f, dtype=np.uint8)
        src_cost = _block_costs(g.flat, g.rows, g.cols, f, s, False, self.block_ptr, self.cells, head_tree)
        dst_cost = _block_costs(g.flat, g.rows, g.cols, f, t, True, self.block_ptr, self.cells, tail_tree)
        ok_s, ok_t = np.isfinite(src_cost), np.isfinite(dst_cost)
        if not ok_s.any() or not ok_t.any():
            return None
        # The goal's own landmark distances, through the nodes of its block (as if it were a node of the graph).
        fwd_t = _block_costs(g.flat, g.rows, g.cols, f, t, False, self.block_ptr, self.cells, scratch)
        goal_from = np.min(self.lm_from[dst_nodes] + dst_cost[:, None], axis=0)
        goal_to = np.min(self.lm_to[dst_nodes] + fwd_t[:, None], axis=0)
        goal_from = np.where(goal_from < SENTINEL, goal_from, SENTINEL)
        goal_to = np.where(goal_to < SENTINEL, goal_to, SENTINEL)
        parent, pedge, dist, exit_node, total, expanded = _graph_search(
            self.indptr, self.indices, self.weights, self.cells, g.cols, g.min_cost, t, self.lm_from, self.lm_to,
            goal_from, goal_to, src_nodes[ok_s], src_cost[ok_s], dst_nodes[ok_t], dst_cost[ok_t])
        if exit_node < 0:
            return None
        nodes = _route_of(parent, exit_node)
        window = np.array([s // g.cols // f * f, s % g.cols // f * f, 0, t // g.cols // f * f, t % g.cols // f * f, 0])
        window[2] = min(window[1] + f, g.cols) - window[1]
        window[5] = min(window[4] + f, g.cols) - window[4]
        return CoarseRoute(self.cells[nodes], dist[nodes], float(total), int(expanded), nodes, pedge[nodes[1:]], s,
                           t, head_tree, tail_tree, window)  # dist: from the start

    def exact_stretch(self, route: CoarseRoute, i: int, j: int) -> bool:
        """Whether the stretch of ``route`` through its nodes i..j crosses block borders only at exact entrances
        (every legal move across those borders there is a transition, see :func:`_transitions`): then no path
        between its ends that crosses the borders where it does is cheaper."""
        return not self.loose[route.nodes[i : j + 1]].any()

    def refine(self, route: CoarseRoute, i: int, j: int, out: np.ndarray | None = None) -> np.ndarray:
        """The cells (flat, int64) of the stretch of ``route`` through its nodes i..j, from the start when i == 0
        and to the goal when j is its last node: the in-block paths and the moves across borders its edges stand
        for, so it costs exactly what the route does there. ``out`` (int64, with room for
        ``route_cells(route, i, j)`` cells) spares an allocation."""
        last = len(route.nodes) - 1
        head = route.start if i == 0 else int(route.cells[i])
        tail = route.goal if j == last else int(route.cells[j])
        if out is None:
            out = np.empty(self.route_cells(route, i, j), dtype=np.int64)
        m = _refine(self.path_ptr, self.path_moves, self.grid.cols, route.edges[i:j], head, route.head_tree,
                    route.window, int(route.cells[i]), int(route.cells[j]), route.tail_tree, tail, out)
        return out[:m]

    def route_cells(self, route: CoarseRoute, i: int = 0, j: int | None = None) -> int:
        """An upper bound on the cells of the stretch of ``route`` through its nodes i..j (all by default)."""
        j = len(route.nodes) - 1 if j is None else j
        e = route.edges[i:j]
        return int((self.path_ptr[e + 1] - self.path_ptr[e]).sum()) + 2 * self.factor ** 2 + 1

    def fences(self, groups: list[np.ndarray]) -> list[np.ndarray]:
        """For each array of flat cells, the fence around the parts of blocks those cells lie in (see
        :func:`_fences`): closed to a search, it keeps the search in those parts."""
        g = self.grid
        seeds = np.concatenate(groups).astype(np.int64) if groups else np.zeros(0, dtype=np.int64)
        seed_ptr = np.cumsum([0] + [len(a) for a in groups]).astype(np.int64)
        ws = workspace.get(g.rows * g.cols)
        gen0 = ws.reserve_gens(2 * len(groups))
        cells, ptr = _fences(self.part, self.out_ptr, self.out_cells, seeds, seed_ptr, ws.mark, gen0)
        return [cells[ptr[k] : ptr[k + 1]] for k in range(len(groups))]

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.tables().values()))
