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
from collections import deque
from dataclasses import dataclass

import numpy as np

from planner.kinematics import Limits
from planner.pulloffs import PullOffs
from planner.traffic import (
    INF,
    ReservationTable,
    Trajectory,
    halo,
    schedule_route,
    separation_m,
    stationary,
)

from .errors import FitError, RouteError

log = logging.getLogger(__name__)

TURN_RADIUS_M = 2.4  # the simulated cart's turning radius at full lock (wheelbase 1.65 m, 0.6 rad)
SWEEP_RADIUS_M = TURN_RADIUS_M + 0.3  # the circle kept clear while it turns (pure pursuit swings out a little)
TURN_AHEAD_M = 2.0  # how far on along its heading a cart turning round at a stop may run before it comes round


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
    free_at_wall: float = math.inf  # when that waypoint is clear of the others (wall s; inf: someone stays there)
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
        self.is_moving = lambda cart_id: False  # whether a cart still moves (the dispatcher sets it from poses)
        # A route checks its own end against earlier plans for this long; after that an idle cart makes way for
        # anyone planned earlier who needs the spot. Later plans see the end as taken until the cart moves.
        self.park_s = park_s
        self.limits = limits or Limits()
        self.plans = 0
        self.failures = 0
        # A route's slow-zone speed caps (planner.zones.speed_caps runs): the dispatcher's operator controls set it.
        self.caps_of = lambda wp: ()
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
        ignore = (*ignore, *self.close_behind(cart_id, wp, sweeps))
        sched = schedule_route(self.table, cart_id, wp, t0, dwell, vmax=vmax, limits=self.limits, park_s=self.park_s,
                               ignore=ignore, sweeps=sweeps, caps=self.caps_of(wp))
        self.plans += 1
        if not sched.ok:
            self.failures += 1
            blocker = sched.conflict[1] if sched.conflict else None
            index = sched.conflict[0] if sched.conflict else None
            free = self.epoch + sched.free_at / self.speedup if math.isfinite(sched.free_at) else math.inf
            return Plan(wp, [s for s in stops if s["action"] != "turn"], (), wall, False, blocker=blocker,
                        conflict_index=index, free_at_wall=free)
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

    def close_behind(self, cart_id: str, waypoints: np.ndarray, sweeps=None) -> tuple[str, ...]:
        """Carts standing for good (a reservation without end: idle, held, or the stretch a lost cart may stand on)
        already within the separation of the route's start that the route leads away from: it never comes closer to them than it starts (nor below the separation when it starts
        beyond it) and, once clear of them, never comes back within the separation. Every route from where two
        carts stand too close together would conflict at its first point; these are not kept clear of, so that
        either can pull away (a cart that stopped short beside an idle one, a pull-off beside a held cart).
        ``sweeps`` (waypoint index -> [(centre, radius)], as in :meth:`plan`): a turn whose circle comes closer
        to the standing cart than the start does is not leading away."""
        wp = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        circles = [(c, r) for group in (sweeps or {}).values() for c, r in group]
        reach = self.separation + 1.0
        out = []
        for owner in self.table.owners_near(wp[:1], reach):
            traj = self.table.get(owner)
            if owner == cart_id or traj is None or not np.isinf(traj.windows[1]).all():
                continue  # only carts that stay where they are (or within a stretch they may stand on) for good
            if self.is_moving(owner):
                continue  # held but still braking (it may roll toward the route): kept clear of like anyone else
            d = traj.tree.query(wp)[0] if len(traj.xy) > 1 else np.hypot(wp[:, 0] - traj.xy[0, 0],
                                                                          wp[:, 1] - traj.xy[0, 1])
            if d[0] >= reach:
                continue
            clear = np.nonzero(d >= reach)[0]
            first_clear = int(clear[0]) if len(clear) else len(d)
            # Never closer than it starts, and never below the separation if it starts above it (between two
            # points 1 m apart a route passes at most a few cm nearer a point than at either of them).
            floor = min(float(d[0]), self.separation + 0.1) - 0.05
            if first_clear == len(d) or np.any(d[first_clear:] < reach) or np.min(d[:first_clear]) < floor:
                continue
            if circles and np.min(traj.tree.query([c for c, _r in circles])[0]
                                  - np.array([r for _c, r in circles])) < floor:
                continue
            out.append(owner)
        return tuple(out)

    def needed_elsewhere(self, cart_id: str, xy: tuple[float, float], wall: float) -> bool:
        """True when another cart's reserved future passes within the separation of where this one stands."""
        return bool(self.owners_near(xy, wall, exclude=cart_id))

    def owners_near(self, xy: tuple[float, float], wall: float, exclude: str | None = None) -> list[str]:
        """Carts whose reserved future passes within the separation of a point (they must replan around it)."""
        now = self.fleet_time(wall)
        out = []
        near = self.table.owners_near(np.asarray(xy, dtype=float), self.separation + 1.0)
        for owner, traj in self.table.trajectories.items():
            if owner == exclude or owner not in near or len(traj.xy) < 2:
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
        near = self.table.owners_near(pts, self.separation + 1.0)
        for owner, traj in self.table.trajectories.items():
            if owner in skip or owner not in near or len(traj.xy) != 1:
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
                 corridors: list[np.ndarray] = (), corridor_factor: float = 4.0,
                 window: tuple[int, int, int, int] | None = None):
    """The planning grid changed for a detour: the surroundings of carts standing at ``obstacles`` (course metres)
    impassable, and the cells within ``radius_m`` of other carts' routes (``corridors``, (K, 2) arrays) made
    ``corridor_factor`` times dearer (4: dearer than the rough beside a path, yet not so dear that a long loop
    wins) so the detour keeps off them where there is room (alongside a path, on the rough) but may still share
    them where there is none. Cells near ``keep`` (the detour's own ends, cells of the whole grid) are left as they
    are. ``window`` (rows r0..r1, cols c0..c1, end exclusive): only that part of the grid is copied and changed,
    and the grid returned is that part (a cell (r, c) of it is (r0 + r, c0 + c) of the course). Raises RouteError
    if a kept cell is cut off."""
    from planner import CostGrid

    course = planner.course
    rows_all, cols_all = planner.grid.cost.shape
    w0, w1, v0, v1 = window if window is not None else (0, rows_all, 0, cols_all)
    cost = np.array(planner.grid.cost[w0:w1, v0:v1], copy=True)
    res = course.resolution_m
    kept = [course.cell_to_xy(*c) for c in keep]
    k = int(math.ceil(radius_m / res)) + 1
    rows, cols = cost.shape

    def disk(x, y, radius=radius_m):
        r, c = course.xy_to_cell(x, y)
        r, c = r - w0, c - v0
        r0, r1 = max(r - k, 0), min(r + k + 1, rows)
        c0, c1 = max(c - k, 0), min(c + k + 1, cols)
        if r0 >= r1 or c0 >= c1:
            return None
        rr, cc = np.ogrid[r0:r1, c0:c1]
        return (slice(r0, r1), slice(c0, c1)), (rr - r) ** 2 + (cc - c) ** 2 <= (radius / res) ** 2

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
        rows_c, cols_c = rows_c - w0, cols_c - v0
        r0, r1 = max(int(rows_c.min()) - k, 0), min(int(rows_c.max()) + k + 1, rows)
        c0, c1 = max(int(cols_c.min()) - k, 0), min(int(cols_c.max()) + k + 1, cols)
        if r0 < r1 and c0 < c1:
            seeds = np.ones((r1 - r0, c1 - c0), dtype=bool)
            inside = (rows_c >= r0) & (rows_c < r1) & (cols_c >= c0) & (cols_c < c1)
            seeds[rows_c[inside] - r0, cols_c[inside] - c0] = False
            from scipy import ndimage  # (imported on first use: it costs a start-up 0.2 s)

            near = ndimage.distance_transform_edt(seeds) <= radius_m / res
            cost[r0:r1, c0:c1][near] *= corridor_factor
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    for (x, y), near in zip(obstacles.tolist(), near_ends(obstacles).tolist(), strict=True):
        r = radius_m
        if near:  # beside our own start or goal: block only what leaves that cell (and a metre round it) free
            r = float(np.min(np.hypot(kept_xy[:, 0] - x, kept_xy[:, 1] - y))) - 1.5
            if r < 1.0:
                continue  # a cart standing at our own start or goal cannot be planned around
        d = disk(x, y, r)
        if d is not None:
            cost[d[0]][d[1]] = np.inf
    grid = CostGrid(cost, res)
    if window is None:
        # Costs only went up, so the planning grid's landmark bounds stay admissible: exact A* keeps its speed.
        grid.landmarks = planner.grid.grid.landmarks
    for cell in keep:
        if not grid.passable((cell[0] - w0, cell[1] - v0)):
            raise RouteError("no way around the carts standing on the route")
    return grid


# --- the dispatcher's traffic policy ----------------------------------------------------------------------------
OFF_RESERVATION_M = 1.5  # a held cart this far from every point of its reservation is reserved where it is
HOLD_S = 1.0e6  # (sim) schedule time of a stop-short wait: it ends only when a replan releases the cart
STALL_NOTICE_S = 120.0  # (sim) a ride waiting this long for a clear route is reported to the operator
TURN_S_PER_RAD = 12.0 / math.pi  # half a circle of 2.4 m radius at 0.8 m/s (9.4 s), plus slowing and pulling away
MAX_MOVERS = 8  # idle carts asked to make way for one route before it is detoured instead
MAKE_WAY_PER_TICK = 2  # idle carts sent out of the way unprompted per tick (each may try 8 spots); the rest wait
MAKE_WAY_COOLDOWN_S = 5.0  # (wall) a cart that could not make way is not asked again for this long
DETOUR_WAIT_S = 60.0  # (sim) a fit that fails on a place that clears within this is retried, not detoured
MAX_REPAIRS = 3  # local repairs of one route (each around the next conflict) before the fit gives up
DETOUR_BEFORE_M = 30.0  # a local repair leaves the route this far before it comes near the cart in the way
DETOUR_AFTER_M = 20.0  # and joins it again this far past
DETOUR_MARGIN_M = 40.0  # within this much room around that stretch
WIDE_MARGIN_M = 200.0  # round a cart standing for good where no local repair exists: the leg within this much room
BRAKE_M = 11.0  # braking distance from 5.5 m/s at 1.5 m/s^2 (10.1 m), rounded up


def _signed_turn(heading: float, here, there) -> float | None:
    """The turn (radians, -pi..pi, positive to the left) from ``heading`` toward ``there``; None if too close."""
    dx, dy = there[0] - here[0], there[1] - here[1]
    if math.hypot(dx, dy) < 0.5:
        return None
    return (math.atan2(dy, dx) - heading + math.pi) % (2 * math.pi) - math.pi


TURN_BACK_RAD = math.radians(120)  # a change of direction this sharp between stops is a turn-back (a U-turn)
TURN_BACK_SPAN = 3  # waypoints (2 m apart) either side of a waypoint over which its change of direction is taken


def _turn_backs(pts: np.ndarray) -> list[tuple[int, float, float]]:
    """Interior waypoints where a route turns back on itself: (index, inbound heading, signed turn in radians),
    one per turn-back (the sharpest waypoint of each run), from the directions over ``TURN_BACK_SPAN``
    waypoints either side (a rounded tip is spread over several)."""
    n = len(pts)
    k = TURN_BACK_SPAN
    if n < 2 * k + 1:
        return []
    mid = np.arange(k, n - k)
    inbound = np.arctan2(pts[mid, 1] - pts[mid - k, 1], pts[mid, 0] - pts[mid - k, 0])
    outbound = np.arctan2(pts[mid + k, 1] - pts[mid, 1], pts[mid + k, 0] - pts[mid, 0])
    turn = (outbound - inbound + np.pi) % (2 * np.pi) - np.pi
    out: list[tuple[int, float, float]] = []
    for j in np.flatnonzero(np.abs(turn) > TURN_BACK_RAD):
        if out and mid[j] - out[-1][0] <= k:  # the same turn-back: keep its sharpest waypoint
            if abs(turn[j]) > abs(out[-1][2]):
                out[-1] = (int(mid[j]), float(inbound[j]), float(turn[j]))
            continue
        out.append((int(mid[j]), float(inbound[j]), float(turn[j])))
    return out


def turn_back_centres(heading: float, here) -> list[tuple[float, float]]:
    """Centres (course metres) of the circles kept clear round the tip ``here`` of a turn-back driven without a
    stop, ``heading`` the way the cart comes in: one turning radius to either side, at the tip, 2 m on (it runs
    on before it comes round) and one radius back (it cuts back to its line on the way out)."""
    return _sweep_centres(heading, here, (1.0, -1.0), (-TURN_RADIUS_M, 0.0, TURN_AHEAD_M))


def _turn_centres(heading: float, here, turn: float) -> list[tuple[float, float]]:
    """Centres (course metres) of the circle a cart at ``here`` sweeps turning round at full lock: to the side it
    turns to, one turning radius off its heading; both sides when the target is nearly straight behind. Pure
    pursuit runs on a little before it comes round: a second circle TURN_AHEAD_M on."""
    sides = (1.0, -1.0) if abs(turn) > math.radians(160) else (math.copysign(1.0, turn),)
    return _sweep_centres(heading, here, sides, (0.0, TURN_AHEAD_M))


def _sweep_centres(heading: float, here, sides, aheads) -> list[tuple[float, float]]:
    """Points one turning radius to each of ``sides`` (+1 left, -1 right) of ``here`` (course metres), moved
    each of ``aheads`` metres along ``heading`` (radians)."""
    out = []
    for side in sides:
        for ahead in aheads:
            out.append((float(here[0]) + TURN_RADIUS_M * math.cos(heading + side * math.pi / 2)
                        + ahead * math.cos(heading),
                        float(here[1]) + TURN_RADIUS_M * math.sin(heading + side * math.pi / 2)
                        + ahead * math.sin(heading)))
    return out


class TrafficPolicy:
    """How the dispatcher keeps carts apart, on top of the reservation table (:class:`TrafficManager`).

    It fits every new or replanned route into the traffic (timed holds, idle carts asked to make way, a detour),
    stops a cart short when no clear route exists, replans the carts whose way a standing or held cart blocks,
    turns a lost cart into an obstacle (the stretch of its route where it may have stopped), rebuilds the
    reservations of recovered orders, allocates pull-off spots, keeps idle carts' reservations where they stand,
    and watches for near misses. Orders themselves are the dispatcher's (``core``): this class asks it to send,
    replan or persist them. Times: ``now`` wall seconds; the table runs on simulated fleet seconds.
    """

    def __init__(self, core, now: float, lost_skew_s: float = 0.5):
        self.core = core
        # (wall) how much later than the dispatcher a cut-off cart may notice that it is cut off (both sides drop a
        # dead link after the same lease; keep-alives every quarter lease make them differ by up to 0.5 s)
        self.lost_skew_s = lost_skew_s
        # (wall) how late a stop-short update may reach a moving cart, beyond what the stopping point allows for
        self.late_update_s = 0.5
        self.manager = TrafficManager(core.cfg.speedup, now, late_margin_s=core.cfg.late_margin_s)
        self.manager.is_moving = self._is_moving
        # Far enough off the paths that a cart turning round on a path (a sweep of 2 turning radii) passes clear.
        self.clear_m = self.manager.separation + 1.5 + 2 * TURN_RADIUS_M
        self.pull_offs = PullOffs(core.course, core.grid, self.clear_m)
        self.near_misses: deque[tuple[float, str, str, float, float, float]] = deque(maxlen=200)
        self._close_pairs: set[tuple[str, str]] = set()
        self._make_way_sent: dict[str, float] = {}
        self._make_way_failed: dict[str, float] = {}  # cart -> when it last could not make way (boxed in)
        self._moving: set[str] = set()
        self.held: dict[str, float] = {}  # cart -> when it was last told to stop short (or retried)
        self.lost_carts: set[str] = set()  # offline carts whose reservation is the stretch where they may stand
        self.needed: set[str] = set()  # standing carts some reserved route passes (found as routes enter the table)
        self.table.listeners.append(self._entered)
        self._held_since: dict[str, float] = {}  # cart -> when it was first stopped short (for the stall notice)

    # --- the table (also read by the viewer and the benchmarks) ------------------------------------------
    @property
    def table(self) -> ReservationTable:
        return self.manager.table

    @property
    def separation(self) -> float:
        return self.manager.separation

    @property
    def plans(self) -> int:
        return self.manager.plans

    @property
    def failures(self) -> int:
        return self.manager.failures

    def fleet_time(self, wall: float) -> float:
        return self.manager.fleet_time(wall)

    def plan(self, *args, **kwargs) -> Plan:
        return self.manager.plan(*args, **kwargs)

    def forget(self, cart_id: str) -> None:
        self.manager.forget(cart_id)

    def stand(self, cart_id: str, xy, now: float) -> None:
        self.manager.stand(cart_id, xy, now)
        self.lost_carts.discard(cart_id)

    def is_lost(self, cart_id: str) -> bool:
        return cart_id in self.lost_carts

    # --- fitting routes ------------------------------------------------------------------------------------
    def fit(self, cart, kind: str, start, now: float, ride=None, target=None) -> dict:
        """Build the order's route (the dispatcher's ``_build``) and fit it into the traffic: holds, or idle carts
        made to move, or a detour. Raises RouteError when no conflict-free route exists right now."""
        core = self.core
        built = core._build(kind, start, ride, target, cart_id=cart.cart_id)
        built["stops"] = self.with_turn(cart, built["wp"], built["stops"])
        plan = self.manager.plan(cart.cart_id, built["wp"], built["stops"], now)
        if not plan.ok and kind != "park":  # a cart making way never asks others to make way (no ping-pong)
            movers = [m for m in self.manager.standing_near_route(built["wp"], {cart.cart_id})
                      if self.can_make_way(m, now) and m not in self._moving][:MAX_MOVERS]
            self._moving.add(cart.cart_id)
            try:
                for m in movers:
                    if not core._budget():
                        break  # make-way work counts against the tick's budget too
                    self.make_way(core.carts[m], built["wp"], now)
            finally:
                self._moving.discard(cart.cart_id)
            if movers:
                plan = self.manager.plan(cart.cart_id, built["wp"], built["stops"], now)
        repairs = 0
        while not plan.ok and kind != "park" and repairs < MAX_REPAIRS and self._detour_may_help(plan, now):
            # Repair the route locally where the conflict is: around carts standing for good, and off the route
            # of the cart in the way where there is room (alongside a path, on the rough); then the next conflict.
            repairs += 1
            detour = self.local_detour(cart, built, plan)
            if detour is None and self._for_good(plan.blocker):
                # No way round near it: a cart standing for good (lost on the path, held) is gone round from the
                # stop before it to the stop after, over the whole leg if need be.
                detour = self.local_detour(cart, built, plan, wide=True)
            if detour is None:
                break
            detour["stops"] = self.with_turn(cart, detour["wp"], detour["stops"])
            plan = self.manager.plan(cart.cart_id, detour["wp"], detour["stops"], now)
            built = detour
            core._count("traffic_detours" if plan.ok else "traffic_detours_failed")
        if not plan.ok:
            core._count("traffic_unresolved")
            raise FitError(f"no route for {cart.cart_id} clear of the other carts right now"
                           + (f" ({plan.blocker} is in the way)" if plan.blocker else ""), plan.blocker,
                           self.table.owner_version.get(plan.blocker) if plan.blocker else None, plan.free_at_wall)
        if plan.holds:
            core._count("traffic_holds", plan.holds)
        built["stops"], built["schedule"], built["t0"] = plan.stops, plan.schedule, plan.t0_wall
        built["delay_s"] = plan.delay_s
        if built.get("pickup_index") is not None:
            built["eta_s"] = plan.arrival[built["pickup_index"]] + (plan.t0_wall - now) * core.cfg.speedup
            built["pickup_at_ts"] = plan.t0_wall + plan.arrival[built["pickup_index"]] / core.cfg.speedup
        self.lost_carts.discard(cart.cart_id)
        return built

    def _for_good(self, owner: str | None) -> bool:
        """Whether ``owner``'s reservation has no end (a cart standing, held, or lost where it may stand)."""
        traj = self.table.get(owner) if owner else None
        return traj is not None and bool(np.isinf(traj.windows[1]).all())

    def local_detour(self, cart, built: dict, plan: Plan, wide: bool = False) -> dict | None:
        """The route with its stretch past the cart in the way (``plan.blocker``) planned again in a window around
        it: from ``DETOUR_BEFORE_M`` before the route comes near that cart to ``DETOUR_AFTER_M`` past, within
        ``DETOUR_MARGIN_M`` of that stretch (no stop in between; ``wide``: from the stop before to the stop after,
        within ``WIDE_MARGIN_M``), on a copy of that window only with standing
        carts blocked out and the blocker's route made dearer (see :func:`blocked_grid`). None when no such
        repair exists (a stop lies where the blocker is, or there is no way round in the window)."""
        core = self.core
        blocker = self.table.get(plan.blocker) if plan.blocker else None
        wp = np.asarray(built["wp"], dtype=float)
        if blocker is None or len(wp) < 3:
            return None
        n = len(wp)
        j = min(max(plan.conflict_index or 0, 0), n - 1)
        dist, _ = blocker.tree.query(wp)
        near = dist < self.separation + 1.0  # where the table would find the conflict
        a = b = j
        while a > 0 and near[a - 1]:
            a -= 1
        while b < n - 1 and near[b + 1]:
            b += 1
        stops = sorted({int(st["index"]) for st in built["stops"] if st["action"] != "turn"})
        prev = max((i for i in stops if i <= j), default=0)
        nxt = min((i for i in stops if i > j), default=n - 1)
        if (a <= prev and prev > 0) or (b >= nxt and nxt < n - 1):
            return None  # a stop of the route is where the blocker is: no way round what one stops at
        along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(wp, axis=0).T))]
        k1 = max(int(np.searchsorted(along, along[a] - DETOUR_BEFORE_M)), prev)
        k2 = min(int(np.searchsorted(along, along[b] + DETOUR_AFTER_M)), nxt)
        margin = DETOUR_MARGIN_M
        if wide:
            k1, k2, margin = prev, nxt, WIDE_MARGIN_M
        if k2 <= k1 + 1:
            return None
        course, planner = core.course, core.planner
        seg = wp[k1 : k2 + 1]
        lo = course.xy_to_cell(*(seg.min(axis=0) - margin))
        hi = course.xy_to_cell(*(seg.max(axis=0) + margin))
        rows, cols = planner.grid.cost.shape
        window = (max(min(lo[0], hi[0]), 0), min(max(lo[0], hi[0]) + 1, rows),
                  max(min(lo[1], hi[1]), 0), min(max(lo[1], hi[1]) + 1, cols))
        start, goal = planner.cell_of_xy(*wp[k1]), planner.cell_of_xy(*wp[k2])
        corridors = [blocker.xy] if len(blocker.xy) > 1 and not np.isinf(blocker.t_out).all() else []
        standing = self.manager.standing_points(exclude={cart.cart_id})
        try:
            grid = blocked_grid(planner, standing, self.separation + 2.0, [start, goal], corridors, window=window)
            route = planner.plan(start, goal, grid=grid, origin=(window[0], window[2]))
        except RouteError:
            return None
        mid = route.waypoints
        shift = len(mid) - (k2 - k1 + 1)
        new = dict(built)
        new["wp"] = np.vstack([wp[:k1], mid, wp[k2 + 1 :]])
        new["stops"] = [dict(st, index=int(st["index"]) + (shift if int(st["index"]) >= k2 else 0))
                        for st in built["stops"] if st["action"] != "turn"]
        new["ends"] = [e + (shift if e >= k2 else 0) for e in built["ends"]]
        if built.get("pickup_index") is not None:
            new["pickup_index"] = built["pickup_index"] + (shift if built["pickup_index"] >= k2 else 0)
        new["length_m"] = float(np.sum(np.hypot(*np.diff(new["wp"], axis=0).T)))
        return new

    def _detour_may_help(self, plan: Plan, now: float) -> bool:
        """A detour costs a search; skip it when the place where the fit got stuck clears within
        ``DETOUR_WAIT_S`` anyway (waiting is then better, and the fit is retried then)."""
        if math.isfinite(plan.free_at_wall) and self.core.sim(plan.free_at_wall - now) < DETOUR_WAIT_S:
            self.core._count("traffic_detours_skipped")
            return False
        return True

    def with_turn(self, cart, wp: np.ndarray, stops: list[dict]) -> list[dict]:
        """Allow in the timing for turning round: at the start when the cart faces away from its route, and at a
        stop where the route doubles back. At full lock and a crawl a U-turn takes about 10 simulated seconds.
        Modelled as "turn" dwells, which shape the schedule but are not sent to the cart as stops."""
        extra = []
        heading = cart.pose.heading if cart.pose else (cart.state.heading if cart.state else None)
        pts = np.asarray(wp, dtype=float)
        if heading is not None and len(pts) >= 2:
            turn = _signed_turn(heading, pts[0], pts[min(3, len(pts) - 1)])
            if turn is not None and abs(turn) > math.radians(45):
                extra.append({"index": 0, "action": "turn", "dwell_s": TURN_S_PER_RAD * abs(turn),
                              "centres": _turn_centres(heading, pts[0], turn)})
        for s in stops:
            i = int(s["index"])
            if 0 < i < len(pts) - 1:
                back, ahead = pts[max(i - 3, 0)], pts[min(i + 3, len(pts) - 1)]
                inbound = math.atan2(pts[i][1] - back[1], pts[i][0] - back[0])
                turn = _signed_turn(inbound, pts[i], ahead)
                if turn is not None and abs(turn) > math.radians(45):
                    extra.append({"index": i, "action": "turn", "dwell_s": TURN_S_PER_RAD * abs(turn),
                                  "centres": _turn_centres(inbound, pts[i], turn)})
        taken = [0, *(int(s["index"]) for s in stops)]
        for i, inbound, turn in _turn_backs(pts):
            # A route that doubles back between stops (a local repair backing out of a dead end): the cart comes
            # round its tip at full lock, without stopping. Timed like a turn at a stop, and kept clear on both
            # sides (which way pure pursuit swings round depends on a hair).
            if all(abs(i - k) > TURN_BACK_SPAN for k in taken):
                extra.append({"index": i, "action": "turn", "dwell_s": TURN_S_PER_RAD * abs(turn),
                              "centres": turn_back_centres(inbound, pts[i])})
        return [*extra, *stops] if extra else stops

    # --- making way ----------------------------------------------------------------------------------------
    def can_make_way(self, cart_id: str, now: float | None = None) -> bool:
        """An idle (or charging) online cart that was not found boxed in a moment ago."""
        cart = self.core.carts.get(cart_id)
        st = cart.state if cart else None
        if now is not None and now - self._make_way_failed.get(cart_id, -1e18) < MAKE_WAY_COOLDOWN_S:
            return False
        return bool(cart and cart.online and st and cart.task in (None, "park") and st.mode in ("idle", "charging")
                    and not st.needs_update and cart.xy is not None)

    def make_way(self, cart, route: np.ndarray, now: float) -> bool:
        """Send an idle cart standing in the way of ``route`` to a nearby spot off it; False if it cannot go
        (then it is left alone for a few seconds: boxed in). Several spots are tried (those it can drive to
        without turning round first)."""
        core = self.core
        avoid = self.manager.standing_points(exclude=cart.cart_id)
        heading = cart.pose.heading if cart.pose else (cart.state.heading if cart.state else None)
        spots = make_way_spots(core.planner, cart.xy, route, avoid, self.clear_m, heading)
        self._moving.add(cart.cart_id)
        try:
            for spot in spots:
                try:
                    core._send_order(cart, "park", core.planner.cell_of_xy(*cart.xy), now, target=spot)
                    break
                except RouteError as exc:
                    log.debug("%s cannot make way to cell %s: %s", cart.cart_id, spot, exc)
            else:
                self._make_way_failed[cart.cart_id] = now
                core._count("traffic_boxed_in")
                return False
        finally:
            self._moving.discard(cart.cart_id)
        self._make_way_failed.pop(cart.cart_id, None)
        core._count("traffic_make_way")
        core._notice(now, "info", f"{cart.cart_id} moves out of the way of another cart's route")
        return True

    # --- stopping short and clearing the way -----------------------------------------------------------------
    def replan_or_hold(self, cart, rec, now: float, why: str) -> bool:
        """Replan a cart whose way is no longer clear; if no clear route exists, stop it short (see :meth:`hold`).
        False only if neither could be sent."""
        return self.core._replan(cart, rec, now, why) or self.hold(cart, rec, now, why)

    def hold(self, cart, rec, now: float, why: str) -> bool:
        """The last resort when no route clear of the other carts exists: an order update that keeps the route but
        stops the cart short, just past its braking distance, with a wait that has no end (the schedule releases
        it only in ~11 days). The whole way to the stopping point is reserved; the traffic tick tries to replan
        it every few seconds and the replan releases it. Carts whose routes pass the stopping point are replanned
        (or held) in turn. A cart never drives on into a cart that could not make way."""
        core = self.core
        goal = core._goal_of(rec)
        if not (cart.online and cart.xy is not None and rec.status == "active") or goal is None:
            return False
        ride, target = goal
        try:
            built = core._build(rec.kind, core.planner.cell_of_xy(*cart.xy), ride, target, cart_id=cart.cart_id)
        except RouteError as exc:
            log.info("cannot hold %s (%s): %s", rec.order_id, why, exc)
            return False
        wp = np.asarray(built["wp"], dtype=float)
        k = self.stop_short_index(cart, rec, wp, now)
        first_stop = min((int(st["index"]) for st in built["stops"]), default=len(wp))
        if first_stop <= k:  # a stop comes first: the cart stops there anyway, and waits just after it
            k = first_stop + 1
        if k >= len(wp) - 1:
            log.info("no stop short for %s (%s): its route ends within its braking distance", rec.order_id, why)
            return False
        stops = [*built["stops"], {"index": k, "action": "wait", "dwell_s": 0.0}]
        stops.sort(key=lambda st: (st["index"], st["action"] == "wait"))
        built["stops"] = stops
        built["schedule"] = tuple([0.0] * k + [HOLD_S] * (len(wp) - k))
        built["t0"] = now
        core._apply_built(rec, built, cart, now)
        rec.update_id += 1
        core._persist_order(rec)
        # Reserved beyond the stopping point by the braking distance again: an update that reaches the cart later
        # than planned finds it past its wait, and it stops as soon as it can, a few metres further on (§9).
        speed = cart.pose.speed if cart.pose else 0.0
        along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(wp, axis=0).T))]
        extra = speed * speed / (2.0 * self.manager.limits.max_decel_mps2) + speed * self.late_update_s * \
            core.cfg.speedup + 1.0
        k_res = int(min(np.searchsorted(along, along[k] + extra), len(wp) - 1)) if speed > 0.3 else k
        self.manager.hold(cart.cart_id, wp[: k_res + 1], now)
        self.held[cart.cart_id] = now
        self._held_since.setdefault(cart.cart_id, now)
        core._count("traffic_hold_short")
        core._notice(now, "warning", f"{cart.cart_id} stops short and waits: no route clear of the other carts "
                     f"({why}); retried every {3 * core.cfg.retry_s:.0f} s")
        core._publish_order(rec)
        self.clear_way(cart.cart_id, np.vstack([[cart.xy], wp[: k_res + 1]]), now, f"{cart.cart_id} waits in its way")
        return True

    def stop_short_index(self, cart, rec, wp: np.ndarray, now: float) -> int:
        """The waypoint of ``wp`` (a route from where the cart is) where a cart told to stop short can stop: past
        its braking distance and the way it covers before the update reaches it (the age of its pose, the
        delivery lead), but not past a timed wait its current order has ahead (a planned passing place)."""
        core = self.core
        speed = cart.pose.speed if cart.pose else 0.0
        if speed <= 0.3 or len(wp) < 2:
            return 0  # standing: it waits where it is
        delay_s = core.sim(max(0.0, now - cart.last_seen_ts)) + self.manager.start_lead_s * core.cfg.speedup
        ahead_m = speed * speed / (2.0 * self.manager.limits.max_decel_mps2) + speed * delay_s + 1.0
        st = cart.state
        if st is not None and st.order_id == rec.order_id and rec.waypoints:
            here = min(st.waypoint_index, len(rec.waypoints) - 1)
            waits = [int(s["index"]) for s in rec.stops if s["action"] == "wait" and int(s["index"]) >= here]
            if waits:
                to_wait = math.dist(cart.xy, rec.waypoints[here]) + core.planner.remaining_m(rec.waypoints, here,
                                                                                              min(waits))
                ahead_m = min(ahead_m, to_wait)
        along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(wp, axis=0).T))]
        return int(min(max(np.searchsorted(along, ahead_m), 1), len(wp) - 1))

    def clear_way(self, cart_id: str, xy, now: float, why: str) -> None:
        """Replan (or hold) the carts whose reserved routes pass the point(s) ``xy`` (course metres) where
        ``cart_id`` now stands or is held."""
        core = self.core
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        owners: list[str] = []
        for p in pts[::2] if len(pts) > 2 else pts:
            owners += [o for o in self.manager.owners_near(p, now, exclude=cart_id) if o not in owners]
        for owner in owners:
            other = core.carts.get(owner)
            rec = core.orders.get(other.order_id) if other and other.order_id else None
            if (other is not None and other.online and other.xy is not None and rec is not None
                    and rec.status == "active" and owner not in self.held):
                self.replan_or_hold(other, rec, now, why)

    @staticmethod
    def holding(rec) -> bool:
        """Whether an order (an OrderRecord) has its cart stopped short: its schedule ends in an endless wait."""
        return bool(rec is not None and rec.status == "active" and rec.schedule and rec.schedule[-1] >= HOLD_S)

    def released(self, cart_id: str) -> bool:
        """A new order or a replan replaces a stop short: True if the cart was held."""
        return self.held.pop(cart_id, None) is not None

    # --- lost carts, recovered orders, idle carts ------------------------------------------------------------
    def lost(self, cart, now: float) -> np.ndarray:
        """A cart went offline: it is dead where it was last seen, or cut off and braking to a stop (docs/protocol.md
        §8.6), at most as far along its route as it can have driven since its last report until it noticed (at
        top speed, and no further than its schedule, ``lost_skew_s`` from now), plus its braking distance. That
        stretch of its route is reserved from now on, until the cart is back; routes through it are planned
        again. Returns the points held (course metres)."""
        traj = self.table.get(cart.cart_id)
        if cart.cart_id in self.lost_carts and traj is not None:
            return traj.xy
        if cart.xy is None:
            return np.zeros((0, 2))
        here = np.asarray(cart.xy, dtype=float)
        pts = here.reshape(1, 2)
        if traj is not None and len(traj.xy) > 1:
            d = np.hypot(traj.xy[:, 0] - here[0], traj.xy[:, 1] - here[1])
            i0 = int(np.argmin(d))
            i1 = max(int(np.searchsorted(traj.t_in, self.fleet_time(now + self.lost_skew_s), side="right")), i0)
            along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(traj.xy[i0:], axis=0).T))]
            blind_s = self.core.sim(max(0.0, now - cart.last_seen_ts) + self.lost_skew_s)
            reach = min(along[min(i1 - i0, len(along) - 1)], self.manager.limits.max_speed_mps * blind_s) + BRAKE_M
            i2 = i0 + int(np.searchsorted(along, reach, side="right"))
            pts = np.vstack([here, traj.xy[i0 : min(i2, len(traj.xy))]])
        self.manager.hold(cart.cart_id, pts, now)
        self.held.pop(cart.cart_id, None)
        self.lost_carts.add(cart.cart_id)
        self.clear_way(cart.cart_id, pts, now, f"{cart.cart_id} is lost in its way")
        return pts

    def blocks(self, owner: str | None, xy) -> bool:
        """Whether the reservation of ``owner`` comes within the separation of the point ``xy`` (course metres)."""
        traj = self.table.get(owner) if owner else None
        if traj is None:
            return False
        pts = traj._all()[0]
        return bool(np.min(np.hypot(pts[:, 0] - xy[0], pts[:, 1] - xy[1])) < self.separation + 0.5)

    def spot_beside(self, xy, owner: str | None) -> tuple[float, float] | None:
        """Where a cart can stop beside a stranded cart near ``xy`` (course metres): the nearest of
        :meth:`spots_beside`, or None."""
        spots = self.spots_beside(xy, owner, 1)
        return spots[0] if spots else None

    def spots_beside(self, xy, owner: str | None, n: int = 4, within_m: float = 30.0,
                     clearance_m: float | None = None) -> list[tuple[float, float]]:
        """Up to ``n`` places (course metres) within ``within_m`` of ``xy`` where a cart can stop to take a rider
        from the stranded cart ``owner``: reachable cells at least ``clearance_m`` (default: the separation as the
        table checks it, plus 0.3 m) from every point its reservation holds, the nearest first, then the nearest
        in other directions (45 degrees apart at least), so that one of them can be reached from whichever side a
        rescue comes."""
        clearance = self.separation + 1.3 if clearance_m is None else clearance_m
        core = self.core
        traj = self.table.get(owner) if owner else None
        pts = np.asarray(traj._all()[0] if traj is not None else [xy], dtype=float).reshape(-1, 2)
        grid = core.planner.grid.grid
        rows, cols = grid.components.shape
        r0, c0 = core.course.xy_to_cell(*xy)
        k = int(math.ceil(within_m / core.course.resolution_m))
        rr, cc = np.mgrid[max(r0 - k, 0) : min(r0 + k + 1, rows), max(c0 - k, 0) : min(c0 + k + 1, cols)]
        rr, cc = rr.ravel(), cc.ravel()
        keep = grid.components[rr, cc] == core.planner.grid.main_component
        x, y = core.course.cell_to_xy(rr[keep], cc[keep])
        x, y = np.atleast_1d(np.asarray(x, dtype=float)), np.atleast_1d(np.asarray(y, dtype=float))
        if len(x) == 0:
            return []
        # clear of the reservation as the table checks it (the separation plus a metre for the spacing of points)
        clear = np.hypot(pts[None, :, 0] - x[:, None], pts[None, :, 1] - y[:, None]).min(axis=1) >= clearance
        d = np.hypot(x - xy[0], y - xy[1])
        ok = np.flatnonzero(clear & (d <= within_m))
        out: list[tuple[float, float]] = []
        angles: list[float] = []
        for i in ok[np.argsort(d[ok], kind="stable")]:
            a = math.atan2(y[i] - xy[1], x[i] - xy[0])
            if all(abs((a - b + math.pi) % (2 * math.pi) - math.pi) >= math.pi / 4 for b in angles):
                out.append((float(x[i]), float(y[i])))
                angles.append(a)
                if len(out) >= n:
                    break
        return out

    def reserve_order(self, cart, rec, now: float) -> None:
        """Reserve what an order already sent has the cart do (after a dispatcher restart, or when a cart thought
        lost turns out to have gone on): its waypoints from where the cart is, at the times of the order's own
        schedule (the time buffer covers small delays), its end spot from then on. A cart stopped short holds
        its whole way; an order without a schedule is held as it stands."""
        if not rec.waypoints:
            return
        self.lost_carts.discard(cart.cart_id)
        wp = np.asarray(rec.waypoints, dtype=float)
        st = cart.state
        i0 = 0
        if st is not None and st.order_id == rec.order_id:
            i0 = min(max(st.waypoint_index - 1, 0), len(wp) - 1)
        if rec.schedule and max(rec.schedule) >= HOLD_S:
            self.manager.hold(cart.cart_id, wp[i0:][: int(np.argmax(np.asarray(rec.schedule[i0:]) >= HOLD_S)) + 1],
                              now)
            return
        if not rec.schedule or rec.schedule_t0 is None:
            self.manager.hold(cart.cart_id, wp[i0:], now)
            return
        leave = self.fleet_time(rec.schedule_t0) + np.asarray(rec.schedule, dtype=float)
        arrive = leave.copy()
        for s in rec.stops:
            i = int(s["index"])
            if 0 <= i < len(arrive):
                arrive[i] = leave[i] - float(s.get("dwell_s", 0.0))
        arrive = np.minimum(arrive, leave)
        t_in, t_out = arrive[i0:].copy(), leave[i0:].copy()
        t_in[0] = min(t_in[0], self.fleet_time(now))
        t_out[-1] = INF
        self.table.put(Trajectory(cart.cart_id, wp[i0:], t_in, t_out))

    def taken_spots(self, exclude: str | None = None) -> np.ndarray:
        """Where carts stand or will end up (course metres): standing reservations and the ends of routes."""
        out = [t.xy[-1] for o, t in self.table.trajectories.items() if o != exclude and len(t.xy)]
        return np.asarray(out, dtype=float).reshape(-1, 2)

    def grid_changed(self) -> None:
        """The planning grid changed (the operator's restrictions): pull-off spots are found on the new one."""
        self.pull_offs = PullOffs(self.core.course, self.core.planner.grid, self.clear_m)

    def pull_off(self, dropoff: tuple[int, int], cart_id: str) -> tuple[int, int] | None:
        """A pull-off spot beside ``dropoff`` (row, col) that no other cart stands on or is sent to."""
        return self.pull_offs.near(dropoff, self.taken_spots(exclude=cart_id), self.separation + 1.0)

    def _is_moving(self, cart_id: str) -> bool:
        cart = self.core.carts.get(cart_id)
        return bool(cart is not None and cart.online and cart.pose is not None and cart.pose.speed > 0.3)

    def reserve_idle(self, cart, now: float) -> None:
        """An idle cart holds the spot it stands on (refreshed when it has moved). A cart still finishing an order
        (pulling off after a drop-off) keeps the reservation of that order's route."""
        if cart.xy is None or (cart.state is not None and cart.state.order_status == "active"
                               and not cart.state.needs_update):
            return
        traj = self.table.get(cart.cart_id)
        x, y = cart.xy
        if traj is None or len(traj.xy) != 1 or math.hypot(traj.xy[0, 0] - x, traj.xy[0, 1] - y) > 0.5:
            self.manager.stand(cart.cart_id, cart.xy, now)

    def _entered(self, traj: Trajectory) -> None:
        """A reservation entered the table: a route marks the standing carts it passes as needed elsewhere; a
        standing cart is marked if a route reserved before passes it. Checked once here, not every tick."""
        near = self.table.owners_near(traj.xy, self.separation + 1.0)
        near.discard(traj.owner)
        if len(traj.xy) == 1:
            x, y = traj.xy[0]
            since = traj.t_in[0]
            for owner in near:
                other = self.table.get(owner)
                if other is None or len(other.xy) < 2:
                    continue
                d = np.hypot(other.xy[:, 0] - x, other.xy[:, 1] - y)
                if np.any((d < self.separation + 1.0) & (other.t_out >= since)):
                    self.needed.add(traj.owner)
                    return
            return
        for owner in near:
            other = self.table.get(owner)
            if other is None or len(other.xy) != 1 or owner in self.lost_carts:
                continue
            d = np.hypot(traj.xy[:, 0] - other.xy[0, 0], traj.xy[:, 1] - other.xy[0, 1])
            if np.any(d < self.separation + 1.0):
                self.needed.add(owner)

    # --- every tick ------------------------------------------------------------------------------------------
    def tick(self, now: float, budget) -> None:
        """Keep the reservations of idle carts where they stand, send idle carts out of the way of routes that
        need their spot, retry carts stopped short, and watch for carts coming too close. Planning work stops
        when ``budget()`` (the tick's CPU budget) says so; the rest waits for the next tick."""
        core = self.core
        online = [c for c in core.carts.values() if c.online and c.xy is not None]
        for cart in online:
            if cart.task is None:
                self.reserve_idle(cart, now)
        quota = MAKE_WAY_PER_TICK
        for cid in sorted(self.needed):
            cart = core.carts.get(cid)
            if cart is None or not cart.online or cart.task is not None or cart.xy is None:
                self.needed.discard(cid)  # it got a job, or it is gone: no longer standing in anyone's way
                continue
            last = self._make_way_sent.get(cid, -1e18)
            if quota <= 0 or now - last <= 3 * core.cfg.retry_s or not self.can_make_way(cid, now) or not budget():
                continue  # later: it stays marked
            needers = self.manager.owners_near(cart.xy, now, exclude=cid)
            if not needers:
                self.needed.discard(cid)  # the routes that passed it are over or were planned anew
                continue
            quota -= 1
            self._make_way_sent[cid] = now
            route = np.vstack([self.table.get(o).xy for o in needers])
            if not self.make_way(cart, route, now):
                # It cannot move: the carts that need its spot plan around it instead.
                for owner in needers:
                    other = core.carts.get(owner)
                    rec = core.orders.get(other.order_id) if other and other.order_id else None
                    if (other and other.online and other.xy and rec is not None and rec.status == "active"
                            and owner not in self.held):
                        self.replan_or_hold(other, rec, now, f"{cart.cart_id} cannot leave its spot")
        for cart in online:
            # A cart whose order ends in an endless wait is held, whatever happened since it was told to stop
            # short (it went offline and came back, the dispatcher restarted): it is retried like any held cart.
            if cart.cart_id not in self.held and cart.order_id and self.holding(core.orders.get(cart.order_id)):
                self.held[cart.cart_id] = now - 3 * core.cfg.retry_s
                self._held_since.setdefault(cart.cart_id, now)
        for cid, since in list(self.held.items()):
            cart = core.carts.get(cid)
            rec = core.orders.get(cart.order_id) if cart and cart.order_id else None
            if cart is None or rec is None or rec.status != "active":
                self.held.pop(cid, None)
                continue
            traj = self.table.get(cid)
            if cart.online and cart.xy is not None and traj is not None and len(traj.xy) > 0:
                off = float(np.min(np.hypot(traj.xy[:, 0] - cart.xy[0], traj.xy[:, 1] - cart.xy[1])))
                if off > OFF_RESERVATION_M:
                    # It is where its reservation does not reach (its update came late, it stopped further on):
                    # reserve that too, and plan again the routes that pass there.
                    self.manager.hold(cid, np.vstack([traj.xy, [cart.xy]]), now)
                    core._count("traffic_off_reservation")
                    self.clear_way(cid, np.array([cart.xy]), now, f"{cid} stopped beyond its reserved way")
                elif (cart.pose is not None and cart.pose.speed < 0.05 and math.dist(traj.xy[-1], cart.xy) > 0.3
                        and cart.state is not None and cart.state.mode == "waiting"):
                    # It has stopped at its wait (not at a pickup on the way): reserve where it really stands.
                    self.manager.hold(cid, np.array([cart.xy]), now)
            if cart.online and cart.xy is not None and now - since >= 3 * core.cfg.retry_s and budget():
                self.held[cid] = now
                if (not core._replan(cart, rec, now, "retrying after a stop short") and cid in self._held_since
                        and core.sim(now - self._held_since[cid]) > STALL_NOTICE_S):
                    del self._held_since[cid]  # told once per stop short
                    core._count("traffic_stalls")
                    core._notice(now, "error", f"{cid} has waited stopped short for over {STALL_NOTICE_S:.0f} s: "
                                 "its way is blocked (a cart that cannot move, or a lane with no way round); "
                                 "clear the way or drive it out by hand")
        for cid in [c for c in self._held_since if c not in self.held]:
            del self._held_since[cid]
        self._watch_separation(online, now)

    def _watch_separation(self, online: list, now: float) -> None:
        core = self.core
        if len(online) < 2:
            self._close_pairs = set()
            return
        xy = np.array([c.xy for c in online])
        d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
        limit = self.separation - 1.0  # centre distance at which two cart bodies are 1 m apart... minus slack
        close = set()
        for i, j in zip(*np.nonzero(np.triu(d < limit, 1)), strict=True):
            pair = (online[i].cart_id, online[j].cart_id)
            close.add(pair)
            if pair not in self._close_pairs:
                core._count("near_misses")
                mx, my = (xy[i] + xy[j]) / 2
                self.near_misses.append((now, pair[0], pair[1], float(d[i, j]), float(mx), float(my)))
                core._notice(now, "warning", f"near miss: {pair[0]} and {pair[1]} {d[i, j]:.1f} m apart "
                             f"at ({mx:.0f}, {my:.0f}) m")
        self._close_pairs = close
