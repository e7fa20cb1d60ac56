"""A coarse graph that guides segmented search: blocks of cells joined by their exact local costs.

The simplest guide, A* on a grid coarsened by taking each block's cheapest cell, can be fooled: a block that
holds a scrap of cart path looks cheap even when no route runs through it, so the coarse plan may follow the
wrong corridor. Here each block of ``factor x factor`` cells gets a representative cell (its cheapest passable
cell nearest the block centre, in the largest connected region), and each pair of neighbouring blocks is joined
by the exact cost between their representatives within the rectangle of blocks they span (2 blocks, or 2 x 2
for a diagonal pair: a small Dijkstra inside it). A route
on this graph is made of real local paths, so its cost tracks the fine optimum closely, and its nodes are good
split points: they lie on the route a cart would drive (in the spirit of HPA*).

Building it is one tiny search per pair of neighbouring blocks (about 4 per block), done once per grid.
Frame: cells (row, col); costs in grid units as everywhere in the planner.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import time

import numpy as np
from numba import njit

from .grid import Cell, CostGrid

log = logging.getLogger(__name__)

SQRT2 = math.sqrt(2.0)
_DR = np.array([-1, 0, 1, 0, -1, 1, 1, -1], dtype=np.int64)
_DC = np.array([0, 1, 0, -1, 1, 1, -1, -1], dtype=np.int64)


@njit(cache=True, nogil=True)
def _local_cost(cost, cols, r_lo, r_hi, c_lo, c_hi, sr, sc, tr, tc):
    """Exact cost from (sr, sc) to (tr, tc) moving only inside rows [r_lo, r_hi) x cols [c_lo, c_hi)."""
    h = r_hi - r_lo
    w = c_hi - c_lo
    n = h * w
    dist = np.full(n, np.inf)
    done = np.zeros(n, dtype=np.bool_)
    start = (sr - r_lo) * w + (sc - c_lo)
    goal = (tr - r_lo) * w + (tc - c_lo)
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, cur = heapq.heappop(heap)
        if done[cur]:
            continue
        done[cur] = True
        if cur == goal:
            return d
        r = cur // w
        c = cur - r * w
        for k in range(8):
            nr = r + _DR[k]
            nc = c + _DC[k]
            if nr < 0 or nr >= h or nc < 0 or nc >= w:
                continue
            wv = cost[(nr + r_lo) * cols + nc + c_lo]
            if not wv < np.inf:
                continue
            if k >= 4:
                if not (cost[(r + r_lo) * cols + nc + c_lo] < np.inf and cost[(nr + r_lo) * cols + c + c_lo] < np.inf):
                    continue
                nd = d + SQRT2 * wv
            else:
                nd = d + wv
            nb = nr * w + nc
            if nd < dist[nb]:
                dist[nb] = nd
                heapq.heappush(heap, (nd, nb))
    return np.inf


@njit(cache=True, nogil=True)
def _graph_astar(indptr, indices, weights, rep, s, t, hscale):
    """A* over the block graph (CSR) with octile distance between representatives x ``hscale``.
    Returns (parent array, cost to t) with parent[s] = -1; cost inf when t is not reached."""
    n = indptr.size - 1
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    tr = rep[t, 0]
    tc = rep[t, 1]
    g[s] = 0.0
    heap = [(0.0, s)]
    while heap:
        _f, u = heapq.heappop(heap)
        if closed[u]:
            continue
        closed[u] = True
        if u == t:
            return parent, g[t]
        gu = g[u]
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            nd = gu + weights[e]
            if nd < g[v]:
                g[v] = nd
                parent[v] = u
                dr = abs(rep[v, 0] - tr)
                dc = abs(rep[v, 1] - tc)
                h = hscale * (max(dr, dc) + (SQRT2 - 1.0) * min(dr, dc))
                heapq.heappush(heap, (nd + h, v))
    return parent, np.inf


@njit(cache=True, nogil=True)
def _representatives(cost, main, f, brows, bcols):
    """Per block: the cheapest passable cell of the main region, nearest the block centre; (-1, -1) if none."""
    rows, cols = cost.shape
    rep = np.full((brows, bcols, 2), -1, dtype=np.int64)
    centre = (f - 1) / 2.0
    for br in range(brows):
        for bc in range(bcols):
            best_c = np.inf
            best_d = np.inf
            for r in range(br * f, min((br + 1) * f, rows)):
                for c in range(bc * f, min((bc + 1) * f, cols)):
                    v = cost[r, c]
                    if not (v < np.inf and main[r, c]):
                        continue
                    d = (r - br * f - centre) ** 2 + (c - bc * f - centre) ** 2
                    if v < best_c or (v == best_c and d < best_d):
                        best_c = v
                        best_d = d
                        rep[br, bc, 0] = r
                        rep[br, bc, 1] = c
    return rep


@njit(cache=True, nogil=True)
def _edges(flat, rows, cols, f, rep, node):
    """Directed edges between neighbouring blocks: exact cost between representatives inside the rectangle of
    blocks the pair spans."""
    brows, bcols = node.shape
    n = brows * bcols * 8
    src = np.empty(n, dtype=np.int64)
    dst = np.empty(n, dtype=np.int64)
    w = np.empty(n, dtype=np.float64)
    m = 0
    offsets = ((0, 1), (1, -1), (1, 0), (1, 1))
    for br in range(brows):
        for bc in range(bcols):
            a = node[br, bc]
            if a < 0:
                continue
            for dr, dc in offsets:
                nr = br + dr
                nc = bc + dc
                if nr < 0 or nr >= brows or nc < 0 or nc >= bcols or node[nr, nc] < 0:
                    continue
                b = node[nr, nc]
                r_lo = min(br, nr) * f
                r_hi = min((max(br, nr) + 1) * f, rows)
                c_lo = min(bc, nc) * f
                c_hi = min((max(bc, nc) + 1) * f, cols)
                there = _local_cost(flat, cols, r_lo, r_hi, c_lo, c_hi, rep[br, bc, 0], rep[br, bc, 1],
                                    rep[nr, nc, 0], rep[nr, nc, 1])
                if there < np.inf:
                    # The cost is charged on the cell entered, so the way back differs slightly.
                    back = _local_cost(flat, cols, r_lo, r_hi, c_lo, c_hi, rep[nr, nc, 0], rep[nr, nc, 1],
                                       rep[br, bc, 0], rep[br, bc, 1])
                    src[m] = a
                    dst[m] = b
                    w[m] = there
                    m += 1
                    src[m] = b
                    dst[m] = a
                    w[m] = back
                    m += 1
    return src[:m], dst[:m], w[:m]


class BlockGraph:
    """Blocks of ``factor`` cells with representatives and exact local costs between neighbouring blocks."""

    def __init__(self, grid: CostGrid, factor: int):
        t0 = time.perf_counter()
        self.grid = grid
        self.factor = f = int(factor)
        self.brows = -(-grid.rows // f)
        self.bcols = -(-grid.cols // f)
        labels = grid.components
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        main = labels == int(np.argmax(sizes))
        rep = _representatives(grid.cost, main, f, self.brows, self.bcols)
        node = -np.ones((self.brows, self.bcols), dtype=np.int64)
        valid = rep[:, :, 0] >= 0
        node[valid] = np.arange(int(valid.sum()))
        self.rep = rep
        self.node = node
        self.cells = rep[valid]  # node -> representative cell
        src, dst, w = _edges(grid.flat, grid.rows, grid.cols, f, rep, node)
        order = np.argsort(src, kind="stable")
        src, dst, w = src[order], dst[order], w[order]
        self.indptr = np.searchsorted(src, np.arange(len(self.cells) + 1)).astype(np.int64)
        self.indices = dst
        self.weights = w
        self.seconds = time.perf_counter() - t0
        log.info("block graph: %d blocks of %d x %d cells, %d edges, in %.1f s", len(self.cells), f, f, len(w),
                 self.seconds)

    def node_of(self, cell: Cell) -> int:
        return int(self.node[cell[0] // self.factor, cell[1] // self.factor])

    def route(self, start: Cell, goal: Cell) -> tuple[list[Cell], list[float]] | None:
        """Representative cells of the coarse route between the blocks of ``start`` and ``goal`` with their
        cumulative costs (Dijkstra on the block graph), or None when the blocks are not joined."""
        s, t = self.node_of(start), self.node_of(goal)
        if s < 0 or t < 0:
            return None
        if s == t:
            return [], []
        parent, total = _graph_astar(self.indptr, self.indices, self.weights, self.cells, s, t, self.grid.min_cost)
        if not math.isfinite(total):
            return None
        nodes = [t]
        while nodes[-1] != s:
            nodes.append(int(parent[nodes[-1]]))
        nodes.reverse()
        cum = [0.0]
        for u, v in itertools.pairwise(nodes):
            lo, hi = self.indptr[u], self.indptr[u + 1]
            k = lo + int(np.flatnonzero(self.indices[lo:hi] == v)[0])
            cum.append(cum[-1] + float(self.weights[k]))
        cells = [tuple(int(x) for x in self.cells[n]) for n in nodes]
        return cells, cum
