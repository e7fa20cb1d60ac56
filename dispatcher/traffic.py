"""Keeping carts apart: the dispatcher's side of space-time planning (see :mod:`planner.traffic`).

Every cart has one entry in a reservation table: its planned trajectory while it runs an order, or a
stationary reservation where it stands (idle, or offline: a cart that vanished is an obstacle where it was last
seen). A new route is fitted in by safe-interval planning along it: it gets timed holds at passing places, and
the order carries its schedule (earliest pass time per waypoint) so the cart keeps to it. Routes are fitted one
at a time: the cart planned first has priority, a replanned cart yields to everyone already in the table.

When a route cannot be fitted (a cart stands on it for good), the route is replanned around the standing
carts (a detour); an idle cart in the way of a route is first sent out of the way (a "make way" park order).
Clock: the table runs on fleet time = (wall - epoch) x speedup simulated seconds; orders carry
``schedule_t0`` (wall) and schedule entries in simulated seconds after it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from planner.kinematics import Limits
from planner.traffic import (
    INF,
    ReservationTable,
    Trajectory,
    halo,
    schedule_route,
    separation_m,
    stationary,
)

from .errors import RouteError

log = logging.getLogger(__name__)

TURN_RADIUS_M = 2.4  # the simulated cart's turning radius at full lock (wheelbase 1.65 m, 0.6 rad)
SWEEP_RADIUS_M = TURN_RADIUS_M + 0.3  # the circle kept clear while it turns (pure pursuit swings out a little)


@dataclass
class Plan:
    """A fitted route: waypoints (course metres), stops with any timed holds added, the schedule (simulated
    seconds after ``t0_wall``), the extra time the holds cost, and whether it is clear of every other cart."""

    waypoints: np.ndarray
    stops: list[dict]
    schedule: tuple[float, ...]
    t0_wall: float
    ok: bool
    delay_s: float = 0.0
    holds: int = 0
    blocker: str | None = None  # the cart whose reservation could not be avoided
    conflict_index: int | None = None  # the waypoint where it could not be avoided
    arrival: tuple[float, ...] = ()  # planned arrival at each waypoint, simulated seconds after t0_wall


class TrafficManager:
    """The fleet's reservation table and the rules for fitting routes into it."""

    def __init__(self, speedup: float, epoch_wall: float, separation: float | None = None,
                 time_buffer_s: float = 4.0, late_margin_s: float = 2.0, limits: Limits | None = None,
                 park_s: float = 30.0):
        self.speedup = speedup
        self.epoch = epoch_wall
        self.table = ReservationTable(separation if separation is not None else separation_m(), time_buffer_s)
        self.late_margin_s = late_margin_s
        self.start_lead_s = 0.25  # wall seconds between planning and the cart starting
        # A route checks its own end against earlier plans for this long; after that an idle cart makes way for
        # anyone planned earlier who needs the spot. Later plans see the end as taken until the cart moves.
        self.park_s = park_s
        self.limits = limits or Limits()
        self.plans = 0
        self.failures = 0
        self.delays: list[float] = []

    @property
    def separation(self) -> float:
        return self.table.separation

    def fleet_time(self, wall: float) -> float:
        """Simulated seconds since the epoch (the table's clock)."""
        return (wall - self.epoch) * self.speedup

    def stand(self, cart_id: str, xy: tuple[float, float], wall: float, until_wall: float | None = None) -> None:
        """Reserve the spot a cart stands on from now (until ``until_wall``, default: until it gets a route)."""
        until = INF if until_wall is None else self.fleet_time(until_wall)
        self.table.put(stationary(cart_id, float(xy[0]), float(xy[1]), self.fleet_time(wall), until))

    def hold(self, cart_id: str, waypoints: np.ndarray, wall: float) -> None:
        """Reserve the way of a cart told to stop short: every point of ``waypoints`` (course metres, from where
        it is to where it stops) from now until it gets a route again (it crawls there, so no finer timing)."""
        wp = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        t0 = self.fleet_time(wall)
        self.table.put(Trajectory(cart_id, wp, np.full(len(wp), t0), np.full(len(wp), INF)))

    def forget(self, cart_id: str) -> None:
        self.table.remove(cart_id)

    def plan(self, cart_id: str, waypoints: np.ndarray, stops: list[dict], wall: float, vmax: float = 5.5,
             ignore: tuple[str, ...] = ()) -> Plan:
        """Fit a route for ``cart_id`` starting now; on success its reservation replaces the cart's old one.
        Carts in ``ignore`` are not kept clear of (the stranded cart a rescue drives up to)."""
        wp = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        # The order reaches the cart a moment after planning (journal, network): start the schedule a little
        # later so the cart is not behind it from the outset (being early it simply keeps to it).
        wall = wall + self.start_lead_s
        t0 = self.fleet_time(wall)
        dwell: dict[int, float] = {}
        for s in stops:  # several entries at one waypoint add up (a stop and the turn after it)
            dwell[int(s["index"])] = dwell.get(int(s["index"]), 0.0) + float(s.get("dwell_s", 0.0))
        # A cart turning round sweeps a circle of one turning radius beside its waypoint (see the dispatcher's
        # turn centres; without them, every point within two radii of the waypoint).
        sweeps: dict[int, list[tuple[tuple[float, float], float]]] = {}
        for s in stops:
            if s["action"] == "turn":
                i = int(s["index"])
                if s.get("centres"):
                    sweeps.setdefault(i, []).extend((tuple(c), SWEEP_RADIUS_M) for c in s["centres"])
                else:  # side unknown: the disc of two radii around the point (reserved as two rings)
                    here = (float(wp[i, 0]), float(wp[i, 1]))
                    sweeps.setdefault(i, []).extend([(here, SWEEP_RADIUS_M), (here, 2 * SWEEP_RADIUS_M)])
        # After turning round the cart takes a few metres to get back onto its line: while it passes (or waits
        # at) the waypoints there it is somewhere in the swept circle, which is kept clear and reserved for them too.
        along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(wp, axis=0).T))] if len(wp) > 1 else np.zeros(1)
        for i in list(sweeps):
            j = i + 1
            while j < len(wp) and along[j] - along[i] <= 3 * TURN_RADIUS_M:
                sweeps.setdefault(j, []).extend(c for c in sweeps[i] if c not in sweeps.get(j, []))
                j += 1
        turns = set(sweeps)
        sched = schedule_route(self.table, cart_id, wp, t0, dwell, vmax=vmax, limits=self.limits, park_s=self.park_s,
                               ignore=ignore, sweeps=sweeps)
        self.plans += 1
        if not sched.ok:
            self.failures += 1
            blocker = sched.conflict[1] if sched.conflict else None
            index = sched.conflict[0] if sched.conflict else None
            return Plan(wp, [s for s in stops if s["action"] != "turn"], (), wall, False, blocker=blocker,
                        conflict_index=index)
        traj = sched.trajectory(cart_id, wp)
        # The end is held for park_s after arrival (and the last dwell). After that the spot counts as free: a cart
        # still standing there when someone's route needs it is sent to make way (the dispatcher's traffic tick),
        # and if it cannot go, the routes that need the spot are planned around it.
        traj.t_out[-1] = sched.t_in[-1] + dwell.get(len(wp) - 1, 0.0) + self.park_s
        if turns:  # a cart turning round sweeps a circle around the point: reserve it while it turns
            parts = [halo(c, r, sched.t_in[i], sched.t_out[i], n=12) for i in turns for c, r in sweeps[i]]
            traj.halo_xy = np.vstack([p[0] for p in parts])
            traj.halo_in = np.concatenate([p[1] for p in parts])
            traj.halo_out = np.concatenate([p[2] for p in parts])
        self.table.put(traj)
        out_stops = [dict(s) for s in stops if s["action"] != "turn"]  # turning is timed, not a stop
        have = {int(s["index"]) for s in out_stops}
        for i in sorted(sched.holds):
            if i not in have and 0 <= i < len(wp) - 1:  # a hold at 0: the cart waits where it stands
                out_stops.append({"index": int(i), "action": "wait", "dwell_s": 0.0})
        out_stops.sort(key=lambda s: (s["index"], s["action"] == "wait"))
        leave = sched.t_out.copy()
        leave[-1] = sched.t_in[-1] + dwell.get(len(wp) - 1, 0.0)  # the end is held for good in the table
        for s in stops:  # the cart may start turning round as soon as the stop itself is over
            if s["action"] == "turn":
                leave[int(s["index"])] -= float(s["dwell_s"])
        schedule = tuple(float(max(0.0, v - t0)) for v in leave)
        self.delays.append(sched.delay_s)
        del self.delays[:-500]
        arrival = tuple(float(max(0.0, v - t0)) for v in sched.t_in)
        return Plan(wp, out_stops, schedule, wall, True, sched.delay_s, len(sched.holds), arrival=arrival)

    def needed_elsewhere(self, cart_id: str, xy: tuple[float, float], wall: float) -> bool:
        """True when another cart's reserved future passes within the separation of where this one stands."""
        return bool(self.owners_near(xy, wall, exclude=cart_id))

    def owners_near(self, xy: tuple[float, float], wall: float, exclude: str | None = None) -> list[str]:
        """Carts whose reserved future passes within the separation of a point (they must replan around it)."""
        now = self.fleet_time(wall)
        out = []
        for owner, traj in self.table.trajectories.items():
            if owner == exclude or len(traj.xy) < 2:
                continue
            idx = traj.tree.query_ball_point([xy[0], xy[1]], self.separation + 1.0)
            t_out = traj.windows[1]
            if any(t_out[i] >= now for i in idx):
                out.append(owner)
        return out

    def standing_near_route(self, waypoints: np.ndarray, exclude) -> list[str]:
        """Carts with a stationary reservation (idle or offline) within the separation of a route."""
        out = []
        pts = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        skip = {exclude} if isinstance(exclude, str) else set(exclude)
        for owner, traj in self.table.trajectories.items():
            if owner in skip or len(traj.xy) != 1:
                continue
            d = np.hypot(pts[:, 0] - traj.xy[0, 0], pts[:, 1] - traj.xy[0, 1])
            if d.min() < self.separation + 1.0:
                out.append(owner)
        return out

    def standing_points(self, exclude=None) -> list[tuple[float, float]]:
        """Where carts stand (idle, vanished) or are held (stopped short: the whole way to the stop), course
        metres: walls for a detour."""
        skip = {exclude} if isinstance(exclude, str) else set(exclude or ())
        out = []
        for o, t in self.table.trajectories.items():
            if o in skip:
                continue
            if len(t.xy) == 1:
                out.append((float(t.xy[0, 0]), float(t.xy[0, 1])))
            elif np.isinf(t.windows[1]).all():  # held (see hold)
                out.extend((float(x), float(y)) for x, y in t.xy[::2])
        return out

    def late(self, late_s: float) -> bool:
        return late_s > self.late_margin_s


class PullOffs:
    """Spots beside the cart-path network where a cart can wait without standing in anyone's way.

    A cart that has dropped its rider pulls off to the nearest such spot (at least ``clearance_m`` from any cart
    path, bridge or parking cell, reachable, within ``search_m``), so that the path past a tee stays free.
    """

    def __init__(self, planner, clearance_m: float, search_m: float = 40.0):
        course = planner.course
        grid = planner.grid
        cheap = np.zeros(course.terrain.shape, dtype=bool)
        for t in course.terrains:
            if t.passable and t.cost_per_m <= 1.25:  # cart paths, bridges, parking, chargers: where carts drive
                cheap |= course.terrain == t.id
        dist = ndimage.distance_transform_edt(~cheap, sampling=course.resolution_m)
        self.ok = (dist >= clearance_m) & (grid.grid.components == grid.main_component)
        self.course = course
        self.search_cells = int(math.ceil(search_m / course.resolution_m))
        self._cache: dict[tuple[int, int], tuple[int, int] | None] = {}

    def near(self, cell: tuple[int, int]) -> tuple[int, int] | None:
        """The pull-off spot nearest to ``cell`` (row, col), or None when there is none close by."""
        if cell in self._cache:
            return self._cache[cell]
        r, c = cell
        k = self.search_cells
        r0, c0 = max(r - k, 0), max(c - k, 0)
        window = self.ok[r0 : r + k + 1, c0 : c + k + 1]
        rr, cc = np.nonzero(window)
        spot = None
        if len(rr):
            i = int(np.argmin((rr + r0 - r) ** 2 + (cc + c0 - c) ** 2))
            spot = (int(rr[i] + r0), int(cc[i] + c0))
        self._cache[cell] = spot
        return spot


def make_way_spots(planner, xy: tuple[float, float], route: np.ndarray, avoid: list[tuple[float, float]],
                   clearance: float, heading: float | None = None, near: int = 4, far: int = 8
                   ) -> list[tuple[int, int]]:
    """Reachable cells around ``xy`` (course metres), each at least ``clearance`` metres from the route and from
    the ``avoid`` points, for an idle cart to wait at out of the way, in the order to try them. Candidates lie on
    rings of 6 to 60 m (every 15 degrees). First up to ``near`` from the nearest two rings that have any: those
    ahead of ``heading`` (radians: the cart need not turn round) first, then nearest first. Then up to ``far``
    spread over every direction and distance (every third of the 24 nearest others), for when the near ones
    cannot be reached clear of the traffic."""
    grid = planner.grid
    course = planner.course
    r0, c0 = course.xy_to_cell(*xy)
    res = course.resolution_m
    route = np.asarray(route, dtype=float).reshape(-1, 2)
    labels = grid.grid.components
    found: list[tuple[int, bool, float, tuple[int, int]]] = []  # (ring, behind, distance m, cell)
    for ring, radius_m in enumerate((6, 9, 12, 16, 20, 25, 30, 40, 50, 60)):
        rad = int(math.ceil(radius_m / res))
        for k in range(0, 360, 15):
            a = math.radians(k)
            r = int(round(r0 - rad * math.sin(a)))
            c = int(round(c0 + rad * math.cos(a)))
            if not grid.grid.inside((r, c)) or labels[r, c] != grid.main_component:
                continue
            x, y = course.cell_to_xy(r, c)
            if np.min(np.hypot(route[:, 0] - x, route[:, 1] - y)) < clearance:
                continue
            if any(math.hypot(px - x, py - y) < clearance for px, py in avoid):
                continue
            behind = heading is not None and abs(
                (math.atan2(y - xy[1], x - xy[0]) - heading + math.pi) % (2 * math.pi) - math.pi) > math.pi / 3
            found.append((ring, behind, math.hypot(x - xy[0], y - xy[1]), (r, c)))
    rings = sorted({f[0] for f in found})[:2]
    first = sorted((b, d, cell) for ring, b, d, cell in found if ring in rings)[:near]
    chosen = [cell for _b, _d, cell in first]
    others = sorted((d, cell) for _ring, _b, d, cell in found)[:24]
    return chosen + [cell for _d, cell in others if cell not in chosen][::3][:far]


def blocked_grid(planner, obstacles: list[tuple[float, float]], radius_m: float, keep: list[tuple[int, int]],
                 corridors: list[np.ndarray] = (), corridor_factor: float = 4.0):
    """The planning grid changed for a detour: the surroundings of carts standing at ``obstacles`` (course metres)
    impassable, and the cells within ``radius_m`` of other carts' routes (``corridors``, (K, 2) arrays) made
    ``corridor_factor`` times dearer (4: dearer than the rough beside a path, yet not so dear that a long loop
    wins) so the detour keeps off them where there is room (alongside a path, on the rough) but may still share
    them where there is none. Cells near ``keep`` (the route's own start and goals) are left as they are. Raises
    RouteError if a kept cell is cut off."""
    from planner import CostGrid

    course = planner.course
    cost = np.array(planner.grid.cost, copy=True)
    res = course.resolution_m
    kept = [course.cell_to_xy(*c) for c in keep]
    k = int(math.ceil(radius_m / res)) + 1
    rows, cols = cost.shape

    def disk(x, y):
        r, c = course.xy_to_cell(x, y)
        r0, r1 = max(r - k, 0), min(r + k + 1, rows)
        c0, c1 = max(c - k, 0), min(c + k + 1, cols)
        if r0 >= r1 or c0 >= c1:
            return None
        rr, cc = np.ogrid[r0:r1, c0:c1]
        return (slice(r0, r1), slice(c0, c1)), (rr - r) ** 2 + (cc - c) ** 2 <= (radius_m / res) ** 2

    kept_xy = np.asarray(kept, dtype=float).reshape(-1, 2)

    def near_ends(pts: np.ndarray) -> np.ndarray:
        """For each point (course metres), whether it is near the route's own start or goals."""
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        if len(kept_xy) == 0 or len(pts) == 0:
            return np.zeros(len(pts), dtype=bool)
        d = np.hypot(pts[:, None, 0] - kept_xy[None, :, 0], pts[:, None, 1] - kept_xy[None, :, 1])
        return (d < radius_m + 1.0).any(axis=1)

    centres = [np.asarray(pts, dtype=float).reshape(-1, 2) for pts in corridors]
    centres = np.vstack(centres) if centres else np.zeros((0, 2))
    if len(centres):
        centres = centres[~near_ends(centres)]
    if len(centres):
        # Mark the corridor centres on a window around them and grow them by the radius in one distance transform.
        rows_c, cols_c = course.xy_to_cell(centres[:, 0], centres[:, 1])
        r0, r1 = max(int(rows_c.min()) - k, 0), min(int(rows_c.max()) + k + 1, rows)
        c0, c1 = max(int(cols_c.min()) - k, 0), min(int(cols_c.max()) + k + 1, cols)
        seeds = np.ones((r1 - r0, c1 - c0), dtype=bool)
        inside = (rows_c >= r0) & (rows_c < r1) & (cols_c >= c0) & (cols_c < c1)
        seeds[rows_c[inside] - r0, cols_c[inside] - c0] = False
        near = ndimage.distance_transform_edt(seeds) <= radius_m / res
        cost[r0:r1, c0:c1][near] *= corridor_factor
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    for (x, y), skip in zip(obstacles.tolist(), near_ends(obstacles).tolist(), strict=True):
        if skip:
            continue  # a cart standing at our own start or goal cannot be planned around
        d = disk(x, y)
        if d is not None:
            cost[d[0]][d[1]] = np.inf
    grid = CostGrid(cost, res)
    # Costs only went up, so the planning grid's landmark bounds stay admissible: exact A* keeps its speed.
    grid.landmarks = planner.grid.grid.landmarks
    for cell in keep:
        if not grid.passable(cell):
            raise RouteError("no way around the carts standing on the route")
    return grid
