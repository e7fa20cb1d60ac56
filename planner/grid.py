"""A validated planning cost grid.

Frame: cells are ``(row, col)``, row 0 at the top (north edge) of the map. A cell's value is the cost per
metre of driving through it (dimensionless multiplier of distance; ``inf`` = impassable). Costs are charged in
grid-length units: a move into a cell costs ``step * cost[cell]`` with ``step`` 1 (orthogonal) or sqrt(2)
(diagonal); multiply by ``resolution_m`` for cost-weighted metres.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import CostGridError, ImpassableError, OutsideGridError

Cell = tuple[int, int]
SQRT2 = float(np.sqrt(2.0))


class CostGrid:
    """A 2-D float64 cost array (C-contiguous, read-only view) with the facts the searches need cached.

    Build one once and reuse it: constructing it scans the grid (O(cells)); the searches then start in O(1).
    """

    def __init__(self, cost: Any, resolution_m: float = 1.0):
        arr = np.asarray(cost)
        if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
            raise CostGridError(f"cost grid must be a non-empty 2-D array, got shape {arr.shape}")
        if not np.issubdtype(arr.dtype, np.number):
            raise CostGridError(f"cost grid must be numeric, got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.float64).view()
        arr.flags.writeable = False
        self.cost = arr
        self.flat = arr.reshape(-1)
        self.rows, self.cols = arr.shape
        self.resolution_m = float(resolution_m)
        bad = int(np.count_nonzero(~(arr >= 0.0)))  # NaN or negative (numpy, so no kernel is loaded yet)
        if bad:
            raise CostGridError(f"cost grid has {bad} NaN or negative entries; use np.inf for impassable cells")
        passable = arr[arr < np.inf]
        self.min_cost = float(passable.min()) if passable.size else 0.0
        self.max_cost = float(passable.max()) if passable.size else 0.0
        self.passable_cells = int(passable.size)
        self._moves: np.ndarray | None = None
        self._digest: str | None = None
        self._labels: np.ndarray | None = None
        self.landmarks = None  # a planner.landmarks.Landmarks once prepare_landmarks() ran
        self._block_graphs: dict[int, object] = {}

    @property
    def digest(self) -> str:
        """Digest of the grid's shape and costs (keys its tables in a :class:`planner.tables.TableCache`)."""
        if self._digest is None:
            from .tables import grid_digest

            self._digest = grid_digest(self.cost)
        return self._digest

    def block_graph(self, factor: int, build: bool = True, cache=None):
        """The block graph that guides segmented search at this block size (see planner.blockgraph), built on
        first use (or None if not built yet and not ``build``); with ``cache`` (a TableCache) read from it or
        built and written to it."""
        graph = self._block_graphs.get(factor)
        if graph is None and build:
            from .blockgraph import BlockGraph

            graph = BlockGraph.cached(self, factor, cache) if cache is not None else BlockGraph(self, factor)
            self._block_graphs[factor] = graph
        return graph

    def set_block_graph(self, graph) -> None:
        """Install a block graph built elsewhere (another thread, or from a cache) for its block size."""
        self._block_graphs[graph.factor] = graph

    def prepare_landmarks(self, count: int = 8, cache=None):
        """Precompute the landmark heuristic (one forward and one reverse Dijkstra per landmark), or read it from
        ``cache`` (a TableCache; written there when built); exact A* on this grid then uses it by default.
        Returns the Landmarks."""
        from .landmarks import Landmarks

        if self.landmarks is None or self.landmarks.count != count:
            self.landmarks = Landmarks.cached(self, count, cache) if cache is not None else Landmarks(self, count)
        return self.landmarks

    @property
    def moves(self) -> np.ndarray:
        """Per cell, the byte of legal moves (see :func:`planner._kernels.move_mask`), built on first use."""
        from . import _kernels  # (on first use: numba costs a start-up 0.4 s)
        if self._moves is None:
            self._moves = _kernels.move_mask(self.flat, self.rows, self.cols)
        return self._moves

    def bucket_scale(self, mode: int) -> float:
        """Buckets per cost unit for the search queue in ``mode`` (see :func:`planner._kernels.search_kernel`):
        the ring of buckets must span the largest rise of f in one move, sqrt 2 x the largest cost, plus the
        heuristic's largest change (sqrt 2 x the cheapest cost for the octile distance; up to the cost of the
        move back, plus float32 slack, for landmarks)."""
        from . import _kernels  # (on first use: numba costs a start-up 0.4 s)
        from .workspace import BUCKETS

        rise = SQRT2 * self.max_cost
        if mode == _kernels.OCTILE:
            rise += SQRT2 * self.min_cost
        elif mode == _kernels.LANDMARKS:
            rise = 2.0 * rise + 1.0
        return (BUCKETS - 2) / max(rise, 1e-9)

    @classmethod
    def of(cls, cost: Any) -> CostGrid:
        """Coerce a CostGrid, an object with a ``grid`` attribute (a course's planning grid) or an array."""
        if isinstance(cost, CostGrid):
            return cost
        grid = getattr(cost, "grid", None)
        if isinstance(grid, CostGrid):
            return grid
        planning = getattr(cost, "planning_grid", None)
        if callable(planning):
            return planning().grid
        return cls(cost)

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    def inside(self, cell: Cell) -> bool:
        r, c = cell
        return 0 <= r < self.rows and 0 <= c < self.cols

    def passable(self, cell: Cell) -> bool:
        """True when the cell is inside the grid and not impassable."""
        return self.inside(cell) and bool(self.cost[cell[0], cell[1]] < np.inf)

    def check(self, cell: Any, what: str) -> int:
        """Validate a (row, col) cell as a search endpoint; return its flat index or raise a PlanningError."""
        try:
            r, c = (int(cell[0]), int(cell[1]))
        except (TypeError, ValueError, IndexError):
            raise OutsideGridError(f"{what} {cell!r} is not a (row, col) cell") from None
        if len(cell) != 2:
            raise OutsideGridError(f"{what} {cell!r} is not a (row, col) cell")
        if not self.inside((r, c)):
            raise OutsideGridError(f"{what} cell ({r}, {c}) is outside the {self.rows} x {self.cols} grid")
        if not self.cost[r, c] < np.inf:
            raise ImpassableError(f"{what} cell ({r}, {c}) is impassable")
        return r * self.cols + c

    @property
    def components(self) -> np.ndarray:
        """Connected-component label per cell (0 = impassable).

        With no corner cutting, every allowed diagonal move can be replaced by two orthogonal ones, so
        8-neighbour reachability equals 4-connectivity of the passable cells.
        """
        if self._labels is None:
            from scipy import ndimage

            self._labels, _ = ndimage.label(self.cost < np.inf)
        return self._labels

    def set_components(self, labels: np.ndarray) -> None:
        """Install component labels computed before (from a cache): they must be those of this grid."""
        if labels.shape != self.cost.shape:
            raise CostGridError(f"component labels of shape {labels.shape} do not fit the {self.shape} grid")
        self._labels = labels

    def connected(self, a: Cell, b: Cell) -> bool:
        """True when a path joins the two (passable) cells."""
        lab = self.components
        return bool(lab[a[0], a[1]] != 0 and lab[a[0], a[1]] == lab[b[0], b[1]])

    def nearest_passable(self, cell: Cell, toward: Cell | None = None, component_of: Cell | None = None) -> Cell:
        """The passable cell nearest (Euclidean, in cells) to ``cell``, which may lie outside the grid.

        Ties break by distance to ``toward`` (when given), then by (row, col). With ``component_of`` the cell
        must also be reachable from that cell. Raises OutsideGridError if no such cell exists.
        """
        r0 = min(max(int(round(cell[0])), 0), self.rows - 1)
        c0 = min(max(int(round(cell[1])), 0), self.cols - 1)
        offset = float(np.hypot(r0 - cell[0], c0 - cell[1]))
        want = self.components[component_of[0], component_of[1]] if component_of is not None else None
        radius = 2
        while True:
            rlo, rhi = max(r0 - radius, 0), min(r0 + radius, self.rows - 1)
            clo, chi = max(c0 - radius, 0), min(c0 + radius, self.cols - 1)
            ok = self.cost[rlo : rhi + 1, clo : chi + 1] < np.inf
            if want is not None:
                ok &= self.components[rlo : rhi + 1, clo : chi + 1] == want
            rr, cc = np.nonzero(ok)
            if rr.size:
                rr = rr + rlo
                cc = cc + clo
                d = np.hypot(rr - cell[0], cc - cell[1])
                tie = np.hypot(rr - toward[0], cc - toward[1]) if toward is not None else np.zeros_like(d)
                i = np.lexsort((cc, rr, tie, d))[0]
                whole = rlo == 0 and clo == 0 and rhi == self.rows - 1 and chi == self.cols - 1
                # Every cell outside the window is at least (radius + 1 - offset) away.
                if d[i] <= radius + 1 - offset or whole:
                    return int(rr[i]), int(cc[i])
            elif rlo == 0 and clo == 0 and rhi == self.rows - 1 and chi == self.cols - 1:
                raise OutsideGridError(f"no passable cell near ({cell[0]}, {cell[1]})")
            radius *= 2
