"""Pull-off spots: places beside the cart-path network where a cart can wait without standing in anyone's way.

Pure (numpy only). Frames: cells (row, col) of the course grid; taken points in course metres.
"""

from __future__ import annotations

import math

import numpy as np


class PullOffs:
    """Spots beside the cart-path network where a cart can wait without standing in anyone's way.

    A cart that has dropped its rider pulls off to the nearest such spot (at least ``clearance_m`` from any cart
    path, bridge or parking cell, reachable, within ``search_m``), so that the path past a tee stays free.
    """

    def __init__(self, course, grid, clearance_m: float, search_m: float = 40.0):
        self.course = course
        self.grid = grid
        self.clearance_m = clearance_m
        self.search_cells = int(math.ceil(search_m / course.resolution_m))
        self._ok: np.ndarray | None = None
        self._cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}  # cell -> spots nearest first

    @property
    def ok(self) -> np.ndarray:
        """Cells far enough off the paths and reachable, on the whole course (computed on first use)."""
        if self._ok is None:
            self._ok = self._ok_in(0, self.course.terrain.shape[0], 0, self.course.terrain.shape[1])
        return self._ok

    def _ok_in(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """:attr:`ok` of the cells [r0:r1, c0:c1] (from the whole-course array once that exists). A cell is far
        enough when no cell where carts drive lies within ``clearance_m`` of it (centre to centre): those cells
        lie in the window padded by the clearance, so a window costs a small part of the whole course (which
        took 0.1-0.2 s on the default course, on the first route after a start)."""
        if self._ok is not None:
            return self._ok[r0:r1, c0:c1]
        course = self.course
        res = course.resolution_m
        rows, cols = course.terrain.shape
        k = int(math.ceil(self.clearance_m / res))
        w0, w1, v0, v1 = max(r0 - k, 0), min(r1 + k, rows), max(c0 - k, 0), min(c1 + k, cols)
        terrain = course.terrain[w0:w1, v0:v1]
        cheap = np.zeros(terrain.shape, dtype=bool)
        for t in course.terrains:
            if t.passable and t.cost_per_m <= 1.25:  # cart paths, bridges, parking, chargers: where carts drive
                cheap |= terrain == t.id
        near = np.zeros((r1 - r0, c1 - c0), dtype=bool)
        for di in range(-k, k + 1):
            for dj in range(-k, k + 1):
                if np.sqrt((di * res) ** 2 + (dj * res) ** 2) >= self.clearance_m:
                    continue
                # near[i, j] |= cheap[i + di, j + dj], for the window's cells whose neighbour is inside the course
                a0, a1 = max(r0, w0 - di), min(r1, w1 - di)
                b0, b1 = max(c0, v0 - dj), min(c1, v1 - dj)
                if a0 < a1 and b0 < b1:
                    near[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0] |= cheap[a0 + di - w0 : a1 + di - w0,
                                                                         b0 + dj - v0 : b1 + dj - v0]
        return ~near & (self.grid.grid.components[r0:r1, c0:c1] == self.grid.main_component)

    def near(self, cell: tuple[int, int], taken: np.ndarray | None = None, spacing_m: float = 0.0
             ) -> tuple[int, int] | None:
        """The pull-off spot nearest to ``cell`` (row, col) that is at least ``spacing_m`` from every ``taken``
        point ((K, 2) course metres: spots other carts are given or stand on), or None when there is none close
        by. So two carts are never sent to one spot, even when they finish while the dispatcher is away."""
        if cell not in self._cache:
            r, c = cell
            k = self.search_cells
            r0, c0 = max(r - k, 0), max(c - k, 0)
            r1, c1 = min(r + k + 1, self.course.terrain.shape[0]), min(c + k + 1, self.course.terrain.shape[1])
            rr, cc = np.nonzero(self._ok_in(r0, r1, c0, c1))
            rr, cc = rr + r0, cc + c0
            order = np.argsort((rr - r) ** 2 + (cc - c) ** 2, kind="stable")
            if len(self._cache) > 1024:
                self._cache.clear()
            self._cache[cell] = (rr[order], cc[order])
        rr, cc = self._cache[cell]
        if len(rr) == 0:
            return None
        if taken is None or len(taken) == 0 or spacing_m <= 0:
            return int(rr[0]), int(cc[0])
        xs = (cc + 0.5) * self.course.resolution_m
        ys = (self.course.terrain.shape[0] - rr - 0.5) * self.course.resolution_m
        taken = np.asarray(taken, dtype=float).reshape(-1, 2)
        taken = taken[np.hypot(taken[:, 0] - xs[0], taken[:, 1] - ys[0]) < 3 * self.search_cells * self.course.resolution_m + spacing_m]
        d = np.hypot(taken[None, :, 0] - xs[:, None], taken[None, :, 1] - ys[:, None])
        i = np.flatnonzero((d >= spacing_m).all(axis=1))
        return (int(rr[i[0]]), int(cc[i[0]])) if len(i) else None
