"""Routes for orders: the planner behind the dispatcher, with the costs it needs for assignment.

Frames: cells (row, col) of the course's planning grid; waypoints in course metres. Costs are the planner's
terrain-weighted cells (1 per metre on cart paths at 1 m resolution); travel times are cost x resolution /
``cruise_mps`` seconds (simulated time).
"""

from __future__ import annotations

import importlib
import logging
import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from planner import CostGrid, PlanningError, astar, distance_field, segmented_astar, shortcut, to_waypoints
from planner.segmented import default_block_size
from planner.smoothing import drop_jogs, polyline_cost

from .errors import RouteError

SCIPY_MODULES = ("scipy.ndimage", "scipy.optimize", "scipy.spatial")  # what assignment, pull-offs, traffic use
log = logging.getLogger(__name__)

METHODS = ("guided", "exact", "line")
CRUISE_MPS = 4.5  # average over a route: 5.5 m/s on straights, slower in corners and at stops
FIELD_CACHE = 48


@dataclass(frozen=True)
class Route:
    """A drivable route: ``waypoints`` (K, 2) course metres, ``length_m``, grid ``cost``, planning time in ms."""

    waypoints: np.ndarray
    length_m: float
    cost: float
    planning_ms: float

    def travel_s(self, cruise_mps: float = CRUISE_MPS) -> float:
        return self.length_m / cruise_mps


class RoutePlanner:
    """Plans cart routes on one course's planning grid (``method``: guided, exact or line).

    ``cache`` (a planner.tables.TableCache) keeps the planning grid, landmark heuristic and block graph on disk.
    :meth:`prepare_in_background` loads the planner's code and then builds (or reads) those tables on a thread
    while the dispatcher already serves. Two steps: :attr:`ready` once the code is loaded (the dispatcher may
    plan and assign from then on), :attr:`tables_ready` once the tables are in place; until then routes are
    planned by exact A* (correct, only slower) and nothing builds a table on the caller's thread.
    """

    def __init__(self, course, method: str = "guided", segments: int = 6, spacing_m: float = 2.0,
                 corner_radius_m: float = 3.0, cruise_mps: float = CRUISE_MPS, cache=None):
        if method not in METHODS:
            raise RouteError(f"planner method must be one of {', '.join(METHODS)}, got {method!r}")
        self.course = course
        self.cache = cache
        self.grid = course.planning_grid(cache=cache)
        self.base = self.grid  # the course's own planning grid; self.grid is it with the operator's restrictions
        self.restricted = False
        self.method = method
        self.segments = segments
        self.spacing_m = spacing_m
        self.corner_radius_m = corner_radius_m
        self.cruise_mps = cruise_mps
        self._fields: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._fields_lock = threading.Lock()  # the warm-up thread fills the field cache too
        self.planning_ms: list[float] = []  # recent planning times, for metrics
        self.planned = 0  # routes planned so far (planning_ms keeps the last 200 of them)
        self.ready = True  # routes can be planned: the code is loaded (False while prepare_in_background() loads it)
        self.tables_ready = True  # the method's tables are in place (until then: exact A*)
        self.ready_s: float | None = None  # seconds the preparation took until tables_ready
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    # --- start-up ------------------------------------------------------------------------------------------
    def prepare(self, landmarks: int = 8, places: bool = True, code: bool = True) -> None:
        """Load the kernels (``code``: :meth:`load_kernels`), then set :attr:`ready`: from then on routes are
        planned, by exact A* until the tables are in place. Then import the scipy modules the dispatcher uses on
        first use, load or build the tables (the landmark heuristic when ``landmarks`` > 0, the block graph of the
        guided split), try the method once and set :attr:`tables_ready`; then (``places``) the travel-time field
        of every named place. Progress goes to the log."""
        t0 = time.perf_counter()
        if code:
            try:
                self.load_kernels()
            except Exception:  # (the kernels then compile or load on first use: slower, still correct)
                log.exception("planner: loading its kernels failed")
            self.ready = True
            log.info("planner: planning from %.1f s on (exact A* until its tables are ready)", time.perf_counter() - t0)
        # What matching several rides, detours and traffic import on first use (the loop waits for an import
        # under way here if it needs the module first).
        for module in SCIPY_MODULES:
            importlib.import_module(module)
        # The tables are the course's own, also when the operator's restrictions are in force (restored from the
        # journal before the warm-up starts): a restricted grid borrows the landmark bounds, which stay admissible.
        base = self.base
        grid = base.grid
        try:
            if landmarks and not self._stopping.is_set():
                grid.prepare_landmarks(landmarks, cache=self.cache)
                restricted = self.grid
                if restricted is not base:
                    restricted.grid.landmarks = grid.landmarks
                log.info("planner: landmark heuristic ready (%.1f s)", time.perf_counter() - t0)
            if self.method == "guided" and not self._stopping.is_set():
                grid.block_graph(default_block_size(grid), cache=self.cache)
                log.info("planner: block graph ready (%.1f s)", time.perf_counter() - t0)
            names = sorted(self.course.places)
            if names and not self._stopping.is_set():  # loads the kernels of the method (the guided split's)
                self._trial_route(base.cell_of(names[0]), base.cell_of(names[-1]))
        except Exception:  # never leave the dispatcher without planning: it falls back to exact A*
            log.exception("planner: preparing the tables failed; routes are planned by exact A*")
            self.method = "exact"
        self.ready_s = time.perf_counter() - t0
        self.ready = self.tables_ready = True
        log.info("planner ready in %.1f s (cache: %s)", self.ready_s,
                 f"{self.cache.hits} tables read, {self.cache.misses} built" if self.cache else "off")
        if places:
            names = sorted(self.course.places)
            for i, name in enumerate(names, 1):
                if self._stopping.is_set():
                    return
                self.travel_times_to(self.grid.cell_of(name), [])
                if i % 8 == 0 or i == len(names):
                    log.info("planner: travel times to %d/%d places precomputed", i, len(names))

    def load_kernels(self) -> None:
        """Import the search, smoothing and traffic kernels and load their machine code (from numba's on-disk cache,
        which ``make`` fills; compiled when it is cold) with one exact trial route: numba's import, its typing
        context and the kernels' cache, about 0.5 s on a quiet machine. The first step of :meth:`prepare`: on the
        warm-up thread, the dispatcher answers meanwhile (nothing it needs for an answer or to accept a ride is
        imported here), and it plans only once this is done (:attr:`ready`), so it does not wait for the thread's
        imports or kernel loads. What a first route needs besides: no scipy (one ride is matched without it,
        pull-off spots are found with numpy)."""
        t0 = time.perf_counter()
        names = sorted(self.course.places)
        if names:
            self._trial_route(self.base.cell_of(names[0]), self.base.cell_of(names[-1]), "exact")
        # The kernels of the first assignment a trial route may not need (a travel-time field, a jog dropped), on a
        # grid of a few cells: their machine code is the same for any grid.
        tiny = CostGrid(np.ones((3, 3)))
        distance_field(tiny, (0, 0), reverse=True)
        polyline_cost(tiny, np.array([[0, 0], [2, 2]]))
        log.info("planner: kernels loaded in %.1f s", time.perf_counter() - t0)

    def prepare_in_background(self, landmarks: int = 8, places: bool = True, code: bool = True) -> threading.Thread:
        """Run :meth:`prepare` on a daemon thread; :attr:`tables_ready` (and with ``code`` :attr:`ready`) is False
        until it has them in place."""
        self.tables_ready = False
        if code:
            self.ready = False
        self._thread = threading.Thread(target=self.prepare, args=(landmarks, places, code), name="planner-warm-up",
                                        daemon=True)
        self._thread.start()
        return self._thread

    def stop_preparing(self, timeout: float = 10.0) -> None:
        """Ask a background preparation to stop after its current step and wait for it (at shutdown: a thread
        left inside a compiled kernel while the interpreter exits may crash it)."""
        self._stopping.set()
        if self._thread is not None and self._thread.is_alive():
            log.info("waiting for the planner's warm-up to stop")
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.info("the planner's warm-up is still in a step after %.0f s; leaving it (nothing of it is "
                         "written half-done)", timeout)

    def _trial_route(self, a: tuple[int, int], b: tuple[int, int], method: str | None = None) -> None:
        from planner.traffic import stationary

        from .traffic import TrafficManager  # (a trial manager of its own: the core's is not touched here)

        try:
            route = self._plan(a, b, self.base, method or self.method)  # (the course's tables; ready or not yet)
        except RouteError as exc:
            log.warning("planner: the trial route from the first place to the last failed: %s", exc)
            return
        trial = TrafficManager(1.0, 0.0)
        x, y = route.waypoints[len(route.waypoints) // 2][:2]
        trial.table.put(stationary("warm-up-other", float(x) + 2.0, float(y), 0.0, 60.0))  # someone to keep clear of
        trial.plan("warm-up", route.waypoints, [], 0.0)

    # --- the operator's restrictions ------------------------------------------------------------------------
    def restricted_grid(self, cost: np.ndarray | None, block: np.ndarray | None):
        """A planning grid for the operator's restrictions (planner.restrictions: ``cost`` with closed areas,
        ``block`` the cells cart-path-only closes), or the course's own grid when both are None. Nothing changes
        until it is passed to :meth:`use_grid` (so that a command can be checked before it applies)."""
        if cost is None and block is None:
            return self.base
        from planner import PlanningGrid

        t0 = time.perf_counter()
        grid = PlanningGrid(self.course, self.base.half_width_m, self.base.margin_m, cost=cost, block=block)
        log.info("planner: restricted planning grid built in %.0f ms (%d of %d cells open)",
                 (time.perf_counter() - t0) * 1000.0, grid.grid.passable_cells, self.base.grid.passable_cells)
        return grid

    def use_grid(self, grid) -> None:
        """Plan on ``grid`` (from :meth:`restricted_grid`) from now on. Travel-time fields are dropped; while
        restricted, routes are planned by exact A* with the course's landmark bounds (which stay admissible: a
        restriction only removes cells), since the guided split's block graph is the course's own."""
        if grid is not self.base:
            grid.grid.landmarks = self.base.grid.landmarks
        self.grid = grid
        self.restricted = grid is not self.base
        with self._fields_lock:
            self._fields.clear()

    def allowed_on(self, grid, cell: tuple[int, int]) -> bool:
        """Whether a cart may be at ``cell`` on ``grid`` (its main network)."""
        r, c = cell
        return bool(grid.grid.inside((r, c)) and grid.grid.components[r, c] == grid.main_component)

    def allowed(self, cell: tuple[int, int]) -> bool:
        """Whether a cart may be at ``cell`` under the restrictions in force."""
        return self.allowed_on(self.grid, cell)

    def allowed_points(self, xy: np.ndarray) -> np.ndarray:
        """Mask of the (N, 2) points (course metres) a cart may be at under the restrictions in force."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        rows, cols = self.course.xy_to_cell(xy[:, 0], xy[:, 1])
        grid = self.grid.grid
        inside = (rows >= 0) & (rows < grid.rows) & (cols >= 0) & (cols < grid.cols)
        ok = np.zeros(len(xy), dtype=bool)
        ok[inside] = grid.components[rows[inside], cols[inside]] == self.grid.main_component
        return ok

    def allowed_near(self, cell: tuple[int, int], grid=None) -> tuple[tuple[int, int], float]:
        """The cell a cart may use nearest to ``cell`` (on ``grid``, default the one in force), and how far it is in
        metres (0 when ``cell`` is allowed)."""
        grid = self.grid if grid is None else grid
        if self.allowed_on(grid, cell):
            return cell, 0.0
        near = grid.snap(cell)
        return near, math.hypot(near[0] - cell[0], near[1] - cell[1]) * self.course.resolution_m

    # --- locations -----------------------------------------------------------------------------------------
    def cell_of_xy(self, x: float, y: float) -> tuple[int, int]:
        """The reachable planning cell nearest to course metres (x, y), on the course's own grid: a cart standing
        where the operator's restrictions do not allow is led out by :meth:`plan`."""
        return self.base.snap_xy(x, y)

    def xy_of_cell(self, cell: tuple[int, int]) -> tuple[float, float]:
        return self.course.cell_to_xy(*cell)

    # --- routes --------------------------------------------------------------------------------------------
    def plan(self, start: tuple[int, int], goal: tuple[int, int], grid=None,
             origin: tuple[int, int] | None = None) -> Route:
        """A smoothed, drivable route between two reachable cells (on ``grid``, a CostGrid, when given: e.g. with
        standing carts blocked out). ``origin``: ``grid`` is the part of the course grid whose cell (0, 0) is that
        course cell (a detour's window); ``start`` and ``goal`` are course cells either way. Raises RouteError when
        there is none."""
        # A one-off grid has no block graph to guide with; before the tables are ready, plan exactly.
        method = self.method if grid is None and self.tables_ready and not self.restricted else "exact"
        if grid is None and self.restricted:
            route = self._plan_restricted(start, goal)
        else:
            route = self._plan(start, goal, grid, method, origin)
        self.planning_ms.append(route.planning_ms)
        self.planned += 1
        del self.planning_ms[:-200]
        return route

    def _plan(self, start, goal, grid, method: str, origin: tuple[int, int] | None = None) -> Route:
        t0 = time.perf_counter()
        grid = self.grid if grid is None else grid
        if origin is not None:
            return self._plan_window(start, goal, grid, origin, t0)
        try:
            if start == goal:
                cells = np.array([start], dtype=np.int64)
                cost = 0.0
            else:
                if method == "exact":
                    path = astar(grid, start, goal)
                else:
                    split = "guided" if method == "guided" else "line"
                    path = segmented_astar(grid, start, goal, segments=self.segments, split=split)
                cells = drop_jogs(grid, shortcut(grid, path))
                cost = path.cost
        except PlanningError as exc:
            raise RouteError(str(exc)) from None
        wp = to_waypoints(self.course, cells, spacing_m=self.spacing_m, corner_radius_m=self.corner_radius_m,
                          cost=grid)[:, :2]
        length = float(np.sum(np.hypot(*np.diff(wp, axis=0).T))) if len(wp) > 1 else 0.0
        ms = (time.perf_counter() - t0) * 1000.0
        return Route(wp, length, float(cost) * self.course.resolution_m, ms)

    def _plan_restricted(self, start, goal) -> Route:
        """A route under the restrictions: to the allowed cell nearest the goal, and, from a start the
        restrictions do not allow (a cart standing in a closed area or on turf), first the shortest way out on
        the course's own grid."""
        goal, _ = self.allowed_near(goal)
        if self.allowed(start):
            return self._plan(start, goal, None, "exact")
        exit_cell, _ = self.allowed_near(start)
        out = self._plan(start, exit_cell, self.base, "exact")
        if exit_cell == goal:
            return out
        rest = self._plan(exit_cell, goal, None, "exact")
        wp = rest.waypoints if len(out.waypoints) < 2 else np.vstack([out.waypoints, rest.waypoints[1:]])
        return Route(wp, out.length_m + rest.length_m, out.cost + rest.cost, out.planning_ms + rest.planning_ms)

    def _plan_window(self, start, goal, grid, origin, t0: float) -> Route:
        r0, c0 = origin
        try:
            path = astar(grid, (start[0] - r0, start[1] - c0), (goal[0] - r0, goal[1] - c0))
            cells = drop_jogs(grid, shortcut(grid, path)) + np.array([r0, c0], dtype=np.int64)
        except PlanningError as exc:
            raise RouteError(str(exc)) from None
        # Corners are rounded against the course's planning grid (the window changes only what others occupy).
        wp = to_waypoints(self.course, cells, spacing_m=self.spacing_m, corner_radius_m=self.corner_radius_m,
                          cost=self.grid)[:, :2]
        length = float(np.sum(np.hypot(*np.diff(wp, axis=0).T))) if len(wp) > 1 else 0.0
        ms = (time.perf_counter() - t0) * 1000.0
        return Route(wp, length, float(path.cost) * self.course.resolution_m, ms)

    def travel_times_to(self, goal: tuple[int, int], starts: list[tuple[int, int]]) -> np.ndarray:
        """Travel time (s) from each start cell to ``goal`` from one reverse distance field (inf if unreachable).

        Fields are cached per goal cell (most pickups are named places), so a busy tee costs one Dijkstra. Under
        the operator's restrictions the goal is the allowed cell nearest to it, and a start they do not allow is
        inf (such a cart is led out before it is given a ride).
        """
        grid = self.grid  # (the warm-up thread computes fields too: one grid for the whole computation)
        if grid is not self.base:
            goal, _ = self.allowed_near(goal)
        with self._fields_lock:
            field = self._fields.get(goal)
            if field is not None:
                self._fields.move_to_end(goal)
        if field is None:
            field = distance_field(grid, goal, reverse=True).astype(np.float32)
            with self._fields_lock:
                if grid is not self.grid:
                    return self.travel_times_to(goal, starts)  # the restrictions changed meanwhile
                self._fields[goal] = field
                while len(self._fields) > FIELD_CACHE:
                    self._fields.popitem(last=False)
        if not starts:
            return np.zeros(0)
        idx = np.asarray(starts, dtype=np.int64)
        cost = field[idx[:, 0], idx[:, 1]].astype(np.float64)
        return cost * self.course.resolution_m / self.cruise_mps

    def reachable(self, a: tuple[int, int], b: tuple[int, int]) -> bool:
        if self.restricted:
            a, b = self.allowed_near(a)[0], self.allowed_near(b)[0]
        return self.grid.grid.connected(a, b)

    def remaining_m(self, waypoints: list[tuple[float, float]], start_index: int, end_index: int) -> float:
        """Metres along ``waypoints`` from index ``start_index`` to ``end_index``."""
        if end_index <= start_index:
            return 0.0
        pts = np.asarray(waypoints[start_index : end_index + 1], dtype=float)
        return float(np.sum(np.hypot(*np.diff(pts, axis=0).T))) if len(pts) > 1 else 0.0


def resolve_location(course, grid, loc, max_snap_m: float = 30.0) -> tuple[float, float, str | None]:
    """A Location -> course metres of a reachable point and the place's name (None for a point), or raise
    LocationError with a message that says what is valid.

    Place names match without regard to case, spaces or dashes ("Tee 7" is tee-7). A point (course metres, or
    WGS84 through the course's georeference) must lie on the course and not on its out-of-bounds ground; a point
    a cart cannot stand on (a green, a bunker, beside a tree) is moved to the nearest ground a cart can reach, at
    most ``max_snap_m`` away (the caller tells the rider where: see RideAccepted.pickup_xy).
    """
    from planner import UnknownPlaceError

    from .errors import LocationError

    if loc.place is not None:
        try:
            place = course.place(loc.place)
        except UnknownPlaceError as exc:
            raise LocationError(f"no place {loc.place!r} on course {course.name}"
                                + (f"; did you mean {', '.join(exc.suggestions)}?" if exc.suggestions else "")
                                + f" (places: {course.place_summary(40)}; or x,y in course metres, or geo:LAT,LON)",
                                suggestions=tuple(exc.suggestions)) from None
        x, y = course.cell_to_xy(*grid.cell_of(place.name))
        return x, y, place.name
    if loc.x is not None:
        x, y = loc.x, loc.y
    else:
        x, y = course.latlon_to_xy(loc.lat, loc.lon)
    if not course.contains_xy(x, y):
        raise LocationError(f"({x:.1f}, {y:.1f}) m is outside the course: course metres run from (0, 0) at its "
                            f"bottom-left corner to ({course.width_m:.0f}, {course.height_m:.0f}), x east, y north")
    raw = course.xy_to_cell(x, y)
    terrain = next((t for t in course.terrains if t.id == int(course.terrain[raw])), None)
    cell = grid.snap_xy(x, y)
    sx, sy = course.cell_to_xy(*cell)
    near = f"the nearest point a cart can reach is ({sx:.1f}, {sy:.1f}) m, {math.hypot(sx - x, sy - y):.0f} m away"
    if terrain is not None and terrain.name == OUT_OF_BOUNDS:
        raise LocationError(f"({x:.1f}, {y:.1f}) m is out of bounds, outside the playing area; {near}: ask for "
                            "that point or a place")
    label = grid.grid.components[raw]
    if label != 0 and label != grid.main_component:
        raise LocationError(f"({x:.1f}, {y:.1f}) m is on ground that no cart path reaches (an island or a fenced "
                            "area); choose a point on a cart path or a named place", code="unreachable")
    if math.hypot(sx - x, sy - y) > max_snap_m:
        raise LocationError(f"({x:.1f}, {y:.1f}) m is {math.hypot(sx - x, sy - y):.0f} m from the nearest ground a "
                            f"cart can reach (limit {max_snap_m:.0f} m): {near}; choose a point on a cart path or "
                            "a place")
    return sx, sy, None


OUT_OF_BOUNDS = "out_of_bounds"  # the terrain class of a course's ground outside the playing area
