"""Pull-off spots: places beside the cart-path network where a cart can wait without standing in anyone's way.

Pure (numpy and scipy only). Frames: cells (row, col) of the course grid; taken points in course metres.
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
        """Cells far enough off the paths and reachable (computed on first use, not while the dispatcher starts)."""
        if self._ok is None:
            from scipy import ndimage  # (imported on first use: it costs a start-up 0.2 s)

            course = self.course
            cheap = np.zeros(course.terrain.shape, dtype=bool)
            for t in course.terrains:
                if t.passable and t.cost_per_m <= 1.25:  # cart paths, bridges, parking, chargers: where carts drive
                    cheap |= course.terrain == t.id
            dist = ndimage.distance_transform_edt(~cheap, sampling=course.resolution_m)
            self._ok = (dist >= self.clearance_m) & (self.grid.grid.components == self.grid.main_component)
        return self._ok

    def near(self, cell: tuple[int, int], taken: np.ndarray | None = None, spacing_m: float = 0.0
             ) -> tuple[int, int] | None:
        """The pull-off spot nearest to ``cell`` (row, col) that is at least ``spacing_m`` from every ``taken``
        point ((K, 2) course metres: spots other carts are given or stand on), or None when there is none close
        by. So two carts are never sent to one spot, even when they finish while the dispatcher is away."""
        if cell not in self._cache:
            r, c = cell
            k = self.search_cells
            r0, c0 = max(r - k, 0), max(c - k, 0)
            rr, cc = np.nonzero(self.ok[r0 : r + k + 1, c0 : c + k + 1])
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
