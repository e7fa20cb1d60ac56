"""Reusable work arrays for the search kernels.

A search over a grid of N cells needs per-cell scratch (cost-so-far, parent, a generation stamp and a target
mark) plus a priority queue. Allocating and clearing those on every call would cost more than a short search
itself, so one :class:`Workspace` per thread is kept and grown when a larger grid arrives. A generation counter
makes the per-cell arrays valid for the current search only, so no clearing is needed.

The queue (see :func:`planner._kernels.search_kernel`) is a ring of ``BUCKETS`` bucket heads, a binary heap for
the lowest bucket and a pool of list entries for the others; both start at an eighth of the grid's cells and
double only when a search needs more.

Memory: 20 bytes per cell (float64 + 3 x int32), 8 more for landmark searches, plus 44 bytes per queue slot
(20 in the heap, 24 in the pool) and 34 KiB of bucket heads and their bitmap.
"""

from __future__ import annotations

import threading

import numpy as np

_INT32_MAX = np.iinfo(np.int32).max
BUCKETS = 8192  # ring of bucket heads (a power of two); finer buckets keep the heap of the lowest one small


class Workspace:
    """Scratch arrays for grids of up to ``capacity`` cells. Not thread-safe: one per thread (see :func:`get`)."""

    def __init__(self, capacity: int = 0):
        self.capacity = 0
        self.gen = 0
        self.g = np.empty(0, dtype=np.float64)
        self.parent = np.empty(0, dtype=np.int32)
        self.stamp = np.empty(0, dtype=np.int32)
        self.mark = np.empty(0, dtype=np.int32)
        self.hcache = np.empty(0, dtype=np.float64)
        self.head = np.empty(BUCKETS, dtype=np.int32)
        self.occupied = np.zeros(BUCKETS // 32, dtype=np.int64)
        self.resize_queue(0)
        if capacity:
            self.ensure(capacity)

    def ensure(self, cells: int) -> None:
        """Make room for a grid of ``cells`` cells (allocates only when the grid is larger than any before)."""
        if cells <= self.capacity:
            return
        self.capacity = cells
        self.g = np.empty(cells, dtype=np.float64)
        self.parent = np.empty(cells, dtype=np.int32)
        self.stamp = np.zeros(cells, dtype=np.int32)
        self.mark = np.zeros(cells, dtype=np.int32)
        self.hcache = np.empty(0, dtype=np.float64)  # allocated on the first landmark search
        self.gen = 0
        if self.heap_n.size < max(1024, cells // 8):
            self.resize_queue(max(1024, cells // 8))

    def resize_queue(self, slots: int) -> None:
        """Give the queue ``slots`` heap slots and as many pool entries."""
        self.heap_f = np.empty(slots, dtype=np.float64)
        self.heap_g = np.empty(slots, dtype=np.float64)
        self.heap_n = np.empty(slots, dtype=np.int32)
        self.pool_f = np.empty(slots, dtype=np.float64)
        self.pool_g = np.empty(slots, dtype=np.float64)
        self.pool_n = np.empty(slots, dtype=np.int32)
        self.pool_next = np.empty(slots, dtype=np.int32)

    def ensure_hcache(self) -> np.ndarray:
        """Per-cell heuristic cache for landmark searches (8 bytes per cell, allocated on first use)."""
        if self.hcache.size < self.capacity:
            self.hcache = np.empty(self.capacity, dtype=np.float64)
        return self.hcache

    def next_gen(self) -> int:
        """Start a new search: return a generation number not used since the stamps were last cleared."""
        self.gen += 1
        if self.gen >= _INT32_MAX:
            self.stamp.fill(0)
            self.mark.fill(0)
            self.gen = 1
        return self.gen

    def reserve_gens(self, n: int) -> int:
        """Reserve ``n`` consecutive generation numbers (for marks of several kinds in one pass, e.g. the fences of
        planner.blockgraph in ``mark``); returns the first."""
        if self.gen + n >= _INT32_MAX:
            self.stamp.fill(0)
            self.mark.fill(0)
            self.gen = 0
        first = self.gen + 1
        self.gen += n
        return first

    def grow_heap(self) -> None:
        """Double the queue (called when a search reports HEAP_FULL; the search is then rerun)."""
        self.resize_queue(max(2 * self.heap_n.size, 1024))

    @property
    def queue(self) -> tuple[np.ndarray, ...]:
        """The queue's arrays in the order :func:`planner._kernels.search_kernel` takes them."""
        return (self.heap_f, self.heap_g, self.heap_n, self.pool_f, self.pool_g, self.pool_n, self.pool_next,
                self.head, self.occupied)

    @property
    def nbytes(self) -> int:
        """Bytes held by all work arrays."""
        return sum(a.nbytes for a in (self.g, self.parent, self.stamp, self.mark, self.hcache, *self.queue))


_local = threading.local()


def get(cells: int) -> Workspace:
    """This thread's workspace, grown to hold ``cells`` cells."""
    ws = getattr(_local, "ws", None)
    if ws is None:
        ws = Workspace()
        _local.ws = ws
    ws.ensure(cells)
    return ws
