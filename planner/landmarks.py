"""Landmark (ALT) heuristic for exact A*: distances to and from a few landmark cells bound every query.

For any landmark L and cells n, t: d(n, t) >= d(L, t) - d(L, n) and d(n, t) >= d(n, L) - d(t, L) (triangle
inequality on the directed graph of moves). The largest such bound over the landmarks is an admissible
heuristic that, unlike the octile distance times the cheapest terrain cost, knows about lakes, woods and
cart paths, so A* expands far fewer cells while still returning an optimal path.

Landmarks are chosen by farthest-point selection on the largest connected region; each costs one forward and
one reverse Dijkstra to prepare and 8 bytes per cell (two float32 tables).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from .search import distance_field

log = logging.getLogger(__name__)

SENTINEL = 1.0e9  # stands for "unreachable" in the float32 tables (differences of two sentinels are 0)
MARGIN = 1.0e-3  # absolute slack covering float32 rounding of the tables (values up to ~1e5)


class Landmarks:
    """Distance tables for ``count`` landmarks of a CostGrid: ``table[n, 2l]`` = d(L_l -> n), ``[n, 2l+1]`` =
    d(n -> L_l), in the grid's cost units, float32."""

    def __init__(self, grid, count: int = 8, tables: dict[str, np.ndarray] | None = None):
        if count < 1:
            raise ValueError("count must be >= 1")
        t0 = time.perf_counter()
        self.count = count
        if tables is not None:  # from a cache: checked there against the grid's digest
            self.table = tables["table"]
            self.cells = [tuple(int(v) for v in c) for c in tables["cells"]]
            self.seconds = time.perf_counter() - t0
            return
        labels = grid.components
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        main = int(np.argmax(sizes))
        cells = np.argwhere(labels == main)
        if cells.size == 0:
            raise ValueError("the grid has no passable cell")
        n = grid.rows * grid.cols
        self.table = np.empty((n, 2 * count), dtype=np.float32)
        self.cells: list[tuple[int, int]] = []
        seed = tuple(int(v) for v in cells[len(cells) // 2])
        nearest = distance_field(grid, seed)
        nearest = np.where(np.isfinite(nearest), nearest, -1.0)
        for i in range(count):
            idx = int(np.argmax(nearest))
            cell = divmod(idx, grid.cols)
            self.cells.append(cell)
            fwd = distance_field(grid, cell)
            rev = distance_field(grid, cell, reverse=True)
            self.table[:, 2 * i] = np.where(np.isfinite(fwd), fwd, SENTINEL).ravel()
            self.table[:, 2 * i + 1] = np.where(np.isfinite(rev), rev, SENTINEL).ravel()
            reach = np.where(np.isfinite(fwd), fwd, -1.0)
            nearest = reach if i == 0 else np.minimum(nearest, reach)
        self.seconds = time.perf_counter() - t0
        log.info("prepared %d landmarks in %.1f s (%.0f MB)", count, self.seconds, self.table.nbytes / 1e6)

    @classmethod
    def cached(cls, grid, count: int, cache) -> Landmarks:
        """The landmarks of ``grid`` from ``cache`` (a planner.tables.TableCache), or built and stored there."""
        key = f"{grid.digest}-{count}"
        tables = cache.load("landmarks", key)
        if tables is not None and tables["table"].shape == (grid.rows * grid.cols, 2 * count):
            lm = cls(grid, count, tables)
            log.info("landmark heuristic read from the cache in %.2f s", lm.seconds)
            return lm
        lm = cls(grid, count)
        cache.store("landmarks", key, {"table": lm.table, "cells": np.array(lm.cells, dtype=np.int64)})
        return lm

    def active(self, start: int, goal: int, k: int = 4) -> np.ndarray:
        """The ``k`` landmarks that give the largest bound for this query (flat cells)."""
        t = self.table
        fwd = t[goal, 0::2].astype(np.float64) - t[start, 0::2]
        rev = t[start, 1::2].astype(np.float64) - t[goal, 1::2]
        best = np.maximum(fwd, rev)
        return np.argsort(-best, kind="stable")[: min(k, self.count)].astype(np.int64)

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes)
