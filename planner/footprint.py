"""The cart's footprint: a planning grid in which impassable ground is inflated by the cart's size.

A cart is planned as a point at its centre. For that point never to bring the cart's body onto impassable
ground, every cell whose centre is closer than ``half_width_m + margin_m`` to impassable ground (or to the edge
of the map) is made impassable too. Clearance is measured with an exact Euclidean distance transform between cell
centres, minus half a cell diagonal (0.707 cells): a lower bound on the distance from a cell centre to the
nearest point of any impassable cell, so the inflation errs on the safe side (by at most 0.21 cells).

Places that fall inside the inflated band (a tee marker on the edge of the cart path) are snapped to the nearest
cell that is passable and reachable from the main network, so a ride to them can always be planned.
"""

from __future__ import annotations

import logging

import numpy as np

from . import tables
from .errors import CourseError
from .grid import Cell, CostGrid

log = logging.getLogger(__name__)

CART_HALF_WIDTH_M = 0.6  # half the width of a cart, metres (planning grids use it unless told otherwise)
CART_MARGIN_M = 0.3  # safety margin kept between a cart's side and impassable ground, metres


def inflate(cost: np.ndarray, radius_m: float, resolution_m: float = 1.0) -> np.ndarray:
    """Return a copy of ``cost`` where cells with clearance below ``radius_m`` metres are impassable (inf).

    Clearance of a cell = distance from its centre to the nearest impassable cell centre (or map edge) minus
    half a cell diagonal, a lower bound on the true distance to impassable ground. The map edge is impassable.
    """
    from scipy import ndimage  # (imported on first use: a planning grid read from the cache needs none of it)

    blocked = ~(np.asarray(cost) < np.inf)
    padded = np.pad(blocked, 1, constant_values=True)
    dist = ndimage.distance_transform_edt(~padded, sampling=resolution_m)[1:-1, 1:-1]
    clearance = dist - 0.5 * np.sqrt(2.0) * resolution_m
    out = np.array(cost, dtype=np.float64, copy=True)
    out[clearance < radius_m - 1e-9] = np.inf
    return out


class PlanningGrid:
    """A course's cost grid inflated for one cart footprint, with places snapped onto reachable cells.

    ``grid``: the :class:`CostGrid` to plan on. ``clearance_m``: half-width plus margin. ``place_cells``: name ->
    (row, col) to plan to. ``snapped``: name -> (drawn cell, snapped cell, distance in metres) for places moved.
    """

    def __init__(self, course, half_width_m: float = CART_HALF_WIDTH_M, margin_m: float = CART_MARGIN_M,
                 cache=None, cost: np.ndarray | None = None, block: np.ndarray | None = None):
        """``cost``: a terrain cost array to use instead of the course's, inflated like it; ``block``: a boolean
        mask of cells where the cart's centre may not be, applied after the inflation (the operator's
        restrictions, planner.restrictions). A grid with either is never cached."""
        if half_width_m < 0 or margin_m < 0:
            raise CourseError("cart half-width and margin must be >= 0 metres")
        self.course = course
        self.half_width_m = float(half_width_m)
        self.margin_m = float(margin_m)
        self.clearance_m = self.half_width_m + self.margin_m
        self.place_cells: dict[str, Cell] = {}
        self.snapped: dict[str, tuple[Cell, Cell, float]] = {}
        if cost is not None or block is not None:
            cache = None
        key = f"{tables.course_digest(course)}-{self.half_width_m!r}-{self.margin_m!r}"
        cached = cache.load("planning-grid", key) if cache is not None else None
        if cached is not None and cached["cost"].shape == course.terrain.shape \
                and cached["cells"].shape == (len(course.places), 2):
            self._from_tables(cached)
            log.info("planning grid read from the cache")
            return
        inflated = inflate(course.cost if cost is None else cost, self.clearance_m, course.resolution_m)
        if block is not None:
            inflated[block] = np.inf
        self.grid = CostGrid(inflated, course.resolution_m)
        labels = self.grid.components
        if self.grid.passable_cells == 0:
            raise CourseError(f"{course.source}: no cell has {self.clearance_m} m of clearance for the cart")
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        self.main_component = int(np.argmax(sizes))
        for name, place in course.places.items():
            r, c = place.cell
            cell = place.cell
            if labels[r, c] != self.main_component:
                cell = self.grid.nearest_passable(place.cell, component_of=self._main_cell())
                dist = float(np.hypot(cell[0] - r, cell[1] - c)) * course.resolution_m
                self.snapped[name] = (place.cell, cell, dist)
                log.debug("place %s snapped from %s to %s (%.1f m)", name, place.cell, cell, dist)
            self.place_cells[name] = cell
        if cache is not None:
            cache.store("planning-grid", key, self._tables())

    def _tables(self) -> dict[str, np.ndarray]:
        names = sorted(self.course.places)
        return {"cost": self.grid.cost, "labels": self.grid.components.astype(np.int32),
                "main": np.array([self.main_component]), "cells": np.array([self.place_cells[n] for n in names],
                                                                           dtype=np.int64).reshape(-1, 2)}

    def _from_tables(self, t: dict[str, np.ndarray]) -> None:
        self.grid = CostGrid(t["cost"], self.course.resolution_m)
        self.grid.set_components(t["labels"])
        self.main_component = int(t["main"][0])
        for name, cell in zip(sorted(self.course.places), t["cells"].tolist(), strict=True):
            cell = (int(cell[0]), int(cell[1]))
            drawn = self.course.places[name].cell
            if cell != drawn:
                self.snapped[name] = (drawn, cell, float(np.hypot(cell[0] - drawn[0], cell[1] - drawn[1]))
                                      * self.course.resolution_m)
            self.place_cells[name] = cell

    def _main_cell(self) -> Cell:
        cached = getattr(self, "_main_cell_cache", None)
        if cached is None:
            idx = int(np.argmax(self.grid.components.ravel() == self.main_component))
            cached = divmod(idx, self.grid.cols)
            self._main_cell_cache = cached
        return cached

    @property
    def cost(self) -> np.ndarray:
        return self.grid.cost

    def cell_of(self, name: str) -> Cell:
        """The (row, col) to plan to for a place name (snapped); unknown names raise UnknownPlaceError."""
        return self.place_cells[self.course.place(name).name]

    def snap(self, cell: Cell) -> Cell:
        """The nearest reachable (main-network) cell to any (row, col), e.g. a cart's measured position."""
        r, c = int(cell[0]), int(cell[1])
        rows, cols = self.grid.components.shape
        if 0 <= r < rows and 0 <= c < cols and self.grid.components[r, c] == self.main_component:
            return (r, c)
        return self.grid.nearest_passable((r, c), component_of=self._main_cell())

    def snap_xy(self, x: float, y: float) -> Cell:
        """Nearest reachable cell to course metres (x, y)."""
        return self.snap(self.course.xy_to_cell(x, y))
