"""A coarse graph that guides segmented search: entrances on block borders joined by exact local costs (HPA*).

The grid is cut into blocks of ``factor x factor`` cells. Wherever passable cells face each other across a
block border, a maximal run of such facing pairs is an *entrance*; it gets one or more *transitions*: the
middle of a short run, the two ends of a longer one and points at most ``factor // 2`` apart in between. Each
transition is a pair of nodes (the cell on either side) joined by the move across; a block corner whose
diagonal move is legal is a transition too. Inside each block every node is joined to every other node it can
reach without leaving the block, by the exact cost of that local path (one small Dijkstra per node).

Every edge is a real move or a real path, so the cost of any route on the graph is the cost of a path a cart
can drive: the coarse optimum is never below the fine one. It is rarely much above it: a route is bent only
where it crosses a border (to the nearest transition of the same entrance, at most ``factor // 4`` cells
along the border), and, unlike one representative cell per block, a corridor that passes through a block's
corner or two corridors that share a block keep their own nodes and are never joined where the grid does not
join them. A query joins its start and goal to the nodes of their blocks by the same local search and runs A*
on the graph; the nodes on the route are the split points of guided segmented A*, and the segments between
them can only be cheaper than the coarse route between them (each segment is an exact A*), so the joined
path costs at most what the coarse route does.

Building is one local search per node (about 0.1 s for a 1000 x 720 grid), done once per grid.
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
SENTINEL = 1.0e15  # stands for "unreachable" in the landmark tables (differences of two sentinels are 0)
_DR = np.array([-1, 0, 1, 0, -1, 1, 1, -1], dtype=np.int64)
_DC = np.array([0, 1, 0, -1, 1, 1, -1, -1], dtype=np.int64)


@njit(cache=True, nogil=True)
def _run_points(lo, hi, spacing, out, m):
    """Append to ``out`` (from index m) the transition positions of a run of facing pairs ``lo..hi``: its
    middle when it is short, else both ends and points at most ``spacing`` apart between. Returns the count."""
    n = hi - lo + 1
    if n <= 3:
        out[m] = lo + (n - 1) // 2
        return m + 1
    parts = -(-(n - 1) // spacing)  # ceil
    for k in range(parts + 1):
        out[m] = lo + (k * (n - 1)) // parts
        m += 1
    return m


@njit(cache=True, nogil=True)
def _transitions(cost, rows, cols, f, spacing):
    """Transitions across block borders: arrays (a, b, step) of flat cells on either side and the move's length
    (1 across an edge, sqrt 2 across a corner). An entrance is a run of facing pairs of the same two costs, so
    a cart path that crosses a border through rough gets a transition of its own."""
    cap = 4 * rows * cols // max(f, 1) + 16
    a = np.empty(cap, dtype=np.int64)
    b = np.empty(cap, dtype=np.int64)
    step = np.empty(cap, dtype=np.float64)
    pts = np.empty(rows + cols + 8, dtype=np.int64)
    m = 0
    # Vertical borders (between columns c - 1 and c) and horizontal ones (rows r - 1 and r), one block at a time.
    for c in range(f, cols, f):
        for r0 in range(0, rows, f):
            r1 = min(r0 + f, rows)
            r = r0
            while r < r1:
                wa = cost[r * cols + c - 1]
                wb = cost[r * cols + c]
                if wa < INF and wb < INF:
                    lo = r
                    while r + 1 < r1 and cost[(r + 1) * cols + c - 1] == wa and cost[(r + 1) * cols + c] == wb:
                        r += 1
                    k = _run_points(lo, r, spacing, pts, 0)
                    for i in range(k):
                        a[m] = pts[i] * cols + c - 1
                        b[m] = pts[i] * cols + c
                        step[m] = 1.0
                        m += 1
                r += 1
    for r in range(f, rows, f):
        for c0 in range(0, cols, f):
            c1 = min(c0 + f, cols)
            c = c0
            while c < c1:
                wa = cost[(r - 1) * cols + c]
                wb = cost[r * cols + c]
                if wa < INF and wb < INF:
                    lo = c
                    while c + 1 < c1 and cost[(r - 1) * cols + c + 1] == wa and cost[r * cols + c + 1] == wb:
                        c += 1
                    k = _run_points(lo, c, spacing, pts, 0)
                    for i in range(k):
                        a[m] = (r - 1) * cols + pts[i]
                        b[m] = r * cols + pts[i]
                        step[m] = 1.0
                        m += 1
                c += 1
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
                step[m] = SQRT2
                m += 1
                a[m] = ne
                b[m] = sw
                step[m] = SQRT2
                m += 1
    return a[:m], b[:m], step[:m]


@njit(cache=True, nogil=True)
def _local_dijkstra(cost, cols, r_lo, r_hi, c_lo, c_hi, source, reverse, dist, stamp, gen, hf, hg, hn):
    """Exact costs from flat cell ``source`` to the cells of rows [r_lo, r_hi) x cols [c_lo, c_hi), moving only
    inside that window (``reverse``: costs from each cell *to* ``source``, each move charged by the cell it
    leaves). ``dist``/``stamp`` are window-sized scratch (index (r - r_lo) * w + c - c_lo), valid where
    ``stamp == gen``; the heap arrays ``hf``/``hg``/``hn`` need room for 8 entries per window cell."""
    w = c_hi - c_lo
    s = (source // cols - r_lo) * w + (source % cols - c_lo)
    dist[s] = 0.0
    stamp[s] = gen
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
            _heap_push(hf, hg, hn, size, nd, 0.0, nb)
            size += 1


@njit(cache=True, nogil=True)
def _intra_edges(cost, rows, cols, f, block_ptr, block_cells):
    """Edges between the nodes of each block: the exact cost of the cheapest path inside the block, in both
    directions. ``block_cells[block_ptr[k]:block_ptr[k + 1]]`` are the flat cells of block k's nodes."""
    bcols = -(-cols // f)
    nblocks = block_ptr.size - 1
    total = 0
    for k in range(nblocks):
        n = block_ptr[k + 1] - block_ptr[k]
        total += n * (n - 1)
    src = np.empty(total, dtype=np.int64)
    dst = np.empty(total, dtype=np.int64)
    wt = np.empty(total, dtype=np.float64)
    dist = np.empty(f * f)
    stamp = np.zeros(f * f, dtype=np.int64)
    hf = np.empty(8 * f * f + 8)
    hg = np.empty(8 * f * f + 8)
    hn = np.empty(8 * f * f + 8, dtype=np.int64)
    gen = 0
    m = 0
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
            _local_dijkstra(cost, cols, r_lo, r_hi, c_lo, c_hi, block_cells[i], False, dist, stamp, gen, hf, hg,
                            hn)
            for j in range(lo, hi):
                if j == i:
                    continue
                t = block_cells[j]
                lt = (t // cols - r_lo) * w + (t % cols - c_lo)
                if stamp[lt] == gen:
                    src[m] = i
                    dst[m] = j
                    wt[m] = dist[lt]
                    m += 1
    return src[:m], dst[:m], wt[:m]


@njit(cache=True, nogil=True)
def _block_costs(cost, rows, cols, f, cell, reverse, block_ptr, block_cells):
    """Exact costs inside the block of flat ``cell`` from it to each node of that block (``reverse``: from each
    node to it); inf where the node cannot be reached without leaving the block."""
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
    _local_dijkstra(cost, cols, r_lo, r_hi, c_lo, c_hi, cell, reverse, dist, stamp, 1, hf, hg, hn)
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
    Returns (parent, g, exit node used or -1, total cost or inf, nodes expanded); sources have parent -1.
    """
    n = indptr.size - 1
    nl = lm_from.shape[1]
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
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
                h = 0.0
                if astar:
                    h = _graph_h(v, node_cells, cols, hscale, tr, tc, lm_from, lm_to, goal_from, goal_to, nl)
                _heap_push(hf, hg, hn, size, nd + h, 0.0, v)
                size += 1
    return parent, g, best_exit, best, expanded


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
    optimum), ``expanded`` the graph nodes its search expanded."""

    cells: np.ndarray
    cum: np.ndarray
    cost: float
    expanded: int


class BlockGraph:
    """Entrances on the borders of ``factor x factor`` blocks, joined by exact local costs (see module doc).

    ``cells``: flat cell of each node; ``indptr``/``indices``/``weights``: the directed edges (CSR);
    ``block_ptr``: the nodes of block k (row-major index of the block) are ``block_ptr[k]:block_ptr[k + 1]``;
    ``lm_from``/``lm_to``: (nodes, LANDMARKS) graph distances from and to a few landmark nodes (farthest-point
    picks), which make the coarse A* a landmark (ALT) search (unreachable: ``SENTINEL``); ``part``/``out_ptr``/
    ``out_cells``: the parts of blocks and where each is left (see :func:`_block_parts`), for the fences.
    """

    TABLES = ("cells", "indptr", "indices", "weights", "block_ptr", "lm_from", "lm_to", "part", "out_ptr", "out_cells")
    LANDMARKS = 8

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
        a, b, step = _transitions(grid.flat, grid.rows, grid.cols, f, max(1, f // 2))
        cells, inverse = np.unique(np.concatenate((a, b)), return_inverse=True)
        na, nb = inverse[: a.size], inverse[a.size :]
        # Number the nodes block by block, so that each block's nodes are contiguous.
        block = (cells // grid.cols // f) * self.bcols + (cells % grid.cols) // f
        order = np.argsort(block, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        cells, block = cells[order], block[order]
        na, nb = rank[na], rank[nb]
        self.cells = cells
        self.block_ptr = np.searchsorted(block, np.arange(self.brows * self.bcols + 1)).astype(np.int64)
        isrc, idst, iw = _intra_edges(grid.flat, grid.rows, grid.cols, f, self.block_ptr, cells)
        # The move across a border costs its length times the cost of the cell entered.
        src = np.concatenate((isrc, na, nb))
        dst = np.concatenate((idst, nb, na))
        w = np.concatenate((iw, step * grid.flat[cells[nb]], step * grid.flat[cells[na]]))
        order = np.lexsort((w, dst, src))
        src, dst, w = src[order], dst[order], w[order]
        keep = np.ones(src.size, dtype=bool)  # one edge per (src, dst): the cheapest
        keep[1:] = (src[1:] != src[:-1]) | (dst[1:] != dst[:-1])
        src, dst, w = src[keep], dst[keep], w[keep]
        self.indptr = np.searchsorted(src, np.arange(len(cells) + 1)).astype(np.int64)
        self.indices = dst.astype(np.int64)
        self.weights = w.astype(np.float64)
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
                                 empty_f, np.array([node], dtype=np.int64), np.zeros(1), empty_i, empty_f)[1]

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
        src_cost = _block_costs(g.flat, g.rows, g.cols, self.factor, s, False, self.block_ptr, self.cells)
        dst_cost = _block_costs(g.flat, g.rows, g.cols, self.factor, t, True, self.block_ptr, self.cells)
        ok_s, ok_t = np.isfinite(src_cost), np.isfinite(dst_cost)
        if not ok_s.any() or not ok_t.any():
            return None
        # The goal's own landmark distances, through the nodes of its block (as if it were a node of the graph).
        fwd_t = _block_costs(g.flat, g.rows, g.cols, self.factor, t, False, self.block_ptr, self.cells)
        goal_from = np.min(self.lm_from[dst_nodes] + dst_cost[:, None], axis=0)
        goal_to = np.min(self.lm_to[dst_nodes] + fwd_t[:, None], axis=0)
        goal_from = np.where(goal_from < SENTINEL, goal_from, SENTINEL)
        goal_to = np.where(goal_to < SENTINEL, goal_to, SENTINEL)
        parent, g, exit_node, total, expanded = _graph_search(
            self.indptr, self.indices, self.weights, self.cells, g.cols, g.min_cost, t, self.lm_from, self.lm_to,
            goal_from, goal_to, src_nodes[ok_s], src_cost[ok_s], dst_nodes[ok_t], dst_cost[ok_t])
        if exit_node < 0:
            return None
        nodes = _route_of(parent, exit_node)
        return CoarseRoute(self.cells[nodes], g[nodes], float(total), int(expanded))  # g: from the start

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
