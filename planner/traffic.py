"""Space-time reservations: routes that never bring two carts closer than a safety distance.

Every cart's plan is a :class:`Trajectory`: points in course metres, each with the time window (simulated
seconds on the fleet clock) during which the cart is there: a moment while driving, longer while it dwells at a
stop or holds, and open-ended where it parks. A :class:`ReservationTable` holds the trajectories of the fleet.

A new route is fitted into the table by :func:`schedule_route`: safe-interval planning along the route. For
every waypoint the table gives the intervals when some other cart is within the separation distance of it;
the route is then timed with the cart's speed model (:mod:`planner.kinematics`), and wherever it would pass a
waypoint inside an unsafe interval, a timed hold is inserted at the latest earlier waypoint where waiting is
itself safe (a passing place), until the whole route is clear. The holds go into the order, so the cart waits
there. Routes are fitted one at a time in priority order (older rides first): prioritized planning.

Separation: carts are bounded by circles of ``cart_radius_m``; keeping centres ``2 * radius + margin`` apart keeps
bodies ``margin`` apart. :func:`min_separation` checks recorded or simulated trajectories against that.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .kinematics import Limits, pass_times

CART_RADIUS_M = math.hypot(1.2, 0.6)  # half length 1.2 m, half width 0.6 m
SAFETY_MARGIN_M = 1.0
INF = math.inf


def separation_m(cart_radius_m: float = CART_RADIUS_M, margin_m: float = SAFETY_MARGIN_M) -> float:
    """Centre-to-centre distance that keeps two cart bodies ``margin_m`` apart."""
    return 2.0 * cart_radius_m + margin_m


@dataclass
class Trajectory:
    """A cart's plan: ``xy`` (M, 2) course metres; the cart is at point m from ``t_in[m]`` to ``t_out[m]``
    (simulated seconds; equal while driving, later while it dwells or holds).

    ``halo`` points (with their own time windows) widen the reservation where the cart leaves its line, e.g. a
    circle around a point where it turns round; they count for conflicts but not for :meth:`position`.
    """

    owner: str
    xy: np.ndarray
    t_in: np.ndarray
    t_out: np.ndarray
    halo_xy: np.ndarray | None = None
    halo_in: np.ndarray | None = None
    halo_out: np.ndarray | None = None
    _tree: cKDTree | None = field(default=None, repr=False)

    def _all(self):
        if self.halo_xy is None or len(self.halo_xy) == 0:
            return self.xy, self.t_in, self.t_out
        return (np.vstack([self.xy, self.halo_xy]), np.concatenate([self.t_in, self.halo_in]),
                np.concatenate([self.t_out, self.halo_out]))

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self._all()[0])
        return self._tree

    @property
    def windows(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_in, t_out) of every point the tree holds (line points, then halo points)."""
        _, t_in, t_out = self._all()
        return t_in, t_out

    @property
    def t_start(self) -> float:
        return float(self.t_in[0])

    @property
    def t_end(self) -> float:
        """When the cart reaches its last point (it may stay there longer: see ``t_out[-1]``)."""
        return float(self.t_in[-1])

    def position(self, t: float) -> tuple[float, float]:
        """Where the plan puts the cart at time ``t`` (clamped to the ends)."""
        if t <= self.t_in[0]:
            return float(self.xy[0, 0]), float(self.xy[0, 1])
        i = int(np.searchsorted(self.t_in, t, side="right") - 1)
        if i >= len(self.xy) - 1 or t <= self.t_out[i]:
            return float(self.xy[i, 0]), float(self.xy[i, 1])
        span = self.t_in[i + 1] - self.t_out[i]
        a = (t - self.t_out[i]) / span if span > 0 else 1.0
        p = self.xy[i] + a * (self.xy[i + 1] - self.xy[i])
        return float(p[0]), float(p[1])


def halo(centre, radius: float, t_in: float, t_out: float, n: int = 8):
    """Points on a circle around ``centre`` held from ``t_in`` to ``t_out`` (a turning cart's sweep)."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    pts = np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])
    return pts, np.full(n, t_in), np.full(n, t_out)


def stationary(owner: str, x: float, y: float, t_from: float, t_to: float = INF) -> Trajectory:
    """A cart standing at (x, y) from ``t_from`` to ``t_to`` (an idle or offline cart)."""
    return Trajectory(owner, np.array([[x, y]], dtype=float), np.array([t_from]), np.array([t_to]))


def densify(xy: np.ndarray, t_in: np.ndarray, t_out: np.ndarray, step_m: float = 1.0):
    """Insert points so consecutive ones are at most ``step_m`` apart (times interpolated while moving)."""
    out_xy, out_in, out_out = [xy[:1]], [t_in[:1]], [t_out[:1]]
    for i in range(1, len(xy)):
        d = float(np.hypot(*(xy[i] - xy[i - 1])))
        n = int(d // step_m)
        if n >= 1:
            f = np.arange(1, n + 1) / (n + 1)
            out_xy.append(xy[i - 1] + f[:, None] * (xy[i] - xy[i - 1]))
            tt = t_out[i - 1] + f * (t_in[i] - t_out[i - 1])
            out_in.append(tt)
            out_out.append(tt)
        out_xy.append(xy[i : i + 1])
        out_in.append(t_in[i : i + 1])
        out_out.append(t_out[i : i + 1])
    return np.concatenate(out_xy), np.concatenate(out_in), np.concatenate(out_out)


class ReservationTable:
    """The fleet's trajectories, one per cart, queried by place: "when is someone else near here?"."""

    def __init__(self, separation: float | None = None, time_buffer_s: float = 2.0):
        self.separation = separation_m() if separation is None else separation
        self.time_buffer_s = time_buffer_s
        self.trajectories: dict[str, Trajectory] = {}
        self.version = 0  # bumped on every change, so a viewer can tell when to redraw

    def put(self, traj: Trajectory) -> None:
        xy, t_in, t_out = densify(np.asarray(traj.xy, float), np.asarray(traj.t_in, float),
                                  np.asarray(traj.t_out, float))
        self.trajectories[traj.owner] = Trajectory(traj.owner, xy, t_in, t_out, traj.halo_xy, traj.halo_in,
                                                   traj.halo_out)
        self.version += 1

    def remove(self, owner: str) -> None:
        if self.trajectories.pop(owner, None) is not None:
            self.version += 1

    def get(self, owner: str) -> Trajectory | None:
        return self.trajectories.get(owner)

    def unsafe_windows(self, points: np.ndarray, exclude=None, radius=None, t_from: float = -INF
                       ) -> list[list[tuple[float, float, str]]]:
        """For each point, merged time windows (start, end, owner) when another cart is within ``radius``
        (default: the separation plus one metre for the spacing of points; a per-point array is allowed),
        widened by the time buffer. ``exclude``: an owner or a collection of owners to leave out (the cart
        itself, a cart being rescued). Windows that end before ``t_from`` are of no interest and skipped."""
        skip = {exclude} if isinstance(exclude, str) else set(exclude or ())
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        r = np.full(len(pts), self.separation + 1.0) if radius is None else np.broadcast_to(
            np.asarray(radius, dtype=float), (len(pts),))
        out: list[list[tuple[float, float, str]]] = [[] for _ in range(len(pts))]
        if len(pts) == 0:
            return out
        buf = self.time_buffer_s
        rmax = float(r.max())
        lo_xy = pts.min(axis=0) - rmax
        hi_xy = pts.max(axis=0) + rmax
        route_tree = None
        for owner, traj in self.trajectories.items():
            if owner in skip:
                continue
            t_in, t_out = traj.windows
            if float(t_out.max()) + buf < t_from:
                continue  # over before this route starts
            all_xy = traj.tree.data
            if (all_xy[:, 0].max() < lo_xy[0] or all_xy[:, 0].min() > hi_xy[0]
                    or all_xy[:, 1].max() < lo_xy[1] or all_xy[:, 1].min() > hi_xy[1]):
                continue  # nowhere near
            if route_tree is None:
                route_tree = cKDTree(pts)
            pairs = route_tree.sparse_distance_matrix(traj.tree, rmax, output_type="ndarray")
            if len(pairs) == 0:
                continue
            i, j, d = pairs["i"], pairs["j"], pairs["v"]
            keep = d <= r[i]
            i, j = i[keep], j[keep]
            lo = t_in[j] - buf
            hi = t_out[j] + buf
            keep = hi >= t_from
            i, lo, hi = i[keep], lo[keep], hi[keep]
            if len(i) == 0:
                continue
            j = j[keep]
            # One window per pass: consecutive points of the trajectory (1 m apart, times in order) near the same
            # point, with overlapping windows, are one window. Windows of separate passes may still overlap;
            # every user of the windows allows for that.
            order = np.lexsort((j, i))
            i, j, lo, hi = i[order], j[order], lo[order], hi[order]
            starts = np.flatnonzero(np.r_[True, (i[1:] != i[:-1]) | (j[1:] != j[:-1] + 1) | (lo[1:] > hi[:-1])])
            run_lo = np.minimum.reduceat(lo, starts)
            run_hi = np.maximum.reduceat(hi, starts)
            for k, a, b in zip(i[starts].tolist(), run_lo.tolist(), run_hi.tolist(), strict=True):
                out[k].append((a, b, owner))
        for k in range(len(out)):
            if len(out[k]) > 1:
                out[k].sort()
        return out


@dataclass
class Schedule:
    """A timed route: per waypoint the arrival ``t_in`` and departure ``t_out`` (simulated seconds), the holds
    (waypoint index -> hold until), and whether it is clear of every reservation."""

    t_in: np.ndarray
    t_out: np.ndarray
    holds: dict[int, float]
    ok: bool
    conflict: tuple[int, str] | None = None  # (waypoint, owner) that could not be avoided
    iterations: int = 0
    nominal_end: float = 0.0  # arrival at the last waypoint with no holds

    @property
    def delay_s(self) -> float:
        """How much later than unhindered the route ends (the price of keeping clear of the others)."""
        return float(self.t_in[-1] - self.nominal_end)

    def trajectory(self, owner: str, xy: np.ndarray) -> Trajectory:
        return Trajectory(owner, np.asarray(xy, float), self.t_in.copy(), self.t_out.copy())


def time_route(xy: np.ndarray, t0: float, vmax: float, limits: Limits, dwell: dict[int, float],
               holds: dict[int, float]) -> tuple[np.ndarray, np.ndarray]:
    """Arrival and departure times at each waypoint: driving rest-to-rest between stops and holds, dwelling
    ``dwell[i]`` seconds at stop i, holding at i until ``holds[i]``."""
    n = len(xy)
    rest = np.zeros(n, dtype=bool)
    for i in list(dwell) + list(holds):
        if 0 <= i < n:
            rest[i] = True
    rest[0] = True
    t_in = np.zeros(n)
    t_out = np.zeros(n)
    t = t0
    start = 0
    marks = sorted(i for i in range(1, n) if rest[i]) + ([n - 1] if not rest[n - 1] else [])
    t_in[0] = t0
    t_out[0] = max(t0 + dwell.get(0, 0.0), holds.get(0, t0))
    t = t_out[0]
    for end in marks:
        piece = xy[start : end + 1]
        rel = pass_times(piece, vmax, limits)
        t_in[start + 1 : end + 1] = t + rel[1:]
        t_out[start + 1 : end + 1] = t + rel[1:]
        arrive = t + rel[-1]
        leave = arrive + dwell.get(end, 0.0)
        if end in holds:
            leave = max(leave, holds[end])
        t_out[end] = leave
        t = leave
        start = end
    return t_in, t_out


def schedule_route(table: ReservationTable, owner: str, xy: np.ndarray, t0: float, dwell: dict[int, float],
                   vmax: float = 5.5, limits: Limits | None = None, park_s: float = 30.0,
                   min_hold_index: int = 0, attempts: int = 3, ignore: tuple[str, ...] = (),
                   sweeps: dict[int, list[tuple[tuple[float, float], float]]] | None = None) -> Schedule:
    """Fit a route into the table: the earliest timing, with holds at waypoints, such that no waypoint is passed
    (or stood at) while another cart is within the separation. ``dwell`` maps stop waypoints to dwell seconds;
    the cart then stands at the last waypoint for ``park_s`` more seconds (after that the dispatcher moves an idle
    cart out of the way of anyone who needs the spot; ``inf`` reserves it for good). Holds are placed at or after
    ``min_hold_index``. Carts in ``ignore`` are not kept clear of (a rescue cart must drive up to the cart it
    rescues). ``sweeps`` maps a waypoint to circles (centre in course metres, radius in metres) the cart sweeps
    while it stands there (turning round, off its line): they are kept clear as well, for as long as it stays.

    Safe-interval planning along the route: for each waypoint the table's unsafe windows leave safe intervals;
    a forward pass keeps, per safe interval of each waypoint, the earliest arrival, waiting only at waypoints
    whose interval allows it. The resulting holds are checked with the exact speed model; if that still finds
    a conflict (stopping and starting take time the pass only estimates) the pass is repeated with wider time
    margins.
    """
    limits = limits or Limits()
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    skip = {owner, *ignore}
    windows = table.unsafe_windows(xy, exclude=skip, t_from=t0)
    circles = [(i, c, r) for i, cs in (sweeps or {}).items() if 0 <= i < len(xy) for c, r in cs]
    if circles:  # a point within the separation of a swept circle is within separation + radius of its centre
        extra = table.unsafe_windows(np.array([c for _i, c, _r in circles], dtype=float), exclude=skip,
                                     radius=np.array([table.separation + 1.0 + r for _i, _c, r in circles]), t_from=t0)
        for (i, _c, _r), w in zip(circles, extra, strict=True):
            if w:
                windows[i] = sorted(windows[i] + w)
    nominal_in, nominal_out = time_route(xy, t0, vmax, limits, dwell, {})
    nominal = float(nominal_in[-1])
    travel = nominal_in[1:] - nominal_out[:-1]  # driving time of each segment without holds
    stop_loss = vmax / limits.max_accel_mps2  # time lost braking to a hold and pulling away again
    pad = 0.0
    last = None
    for attempt in range(attempts):
        holds = _sipp(windows, t0, travel, dwell, stop_loss + pad, park_s, min_hold_index)
        if holds is None:
            t_in, t_out = nominal_in, nominal_out
            hit = _first_conflict(windows, t_in, _parked(t_out, park_s))
            conflict = (hit[0], hit[1][2]) if hit else None
            return Schedule(t_in, _parked(t_out, park_s), {}, False, conflict, attempt, nominal)
        t_in, t_out = time_route(xy, t0, vmax, limits, dwell, holds)
        hit = _first_conflict(windows, t_in, _parked(t_out, park_s))
        last = Schedule(t_in, _parked(t_out, park_s), holds, hit is None, None if hit is None else (hit[0], hit[1][2]),
                        attempt, nominal)
        if hit is None:
            return last
        pad += 2.0
    return last


def _parked(t_out: np.ndarray, park_s: float) -> np.ndarray:
    out = t_out.copy()
    out[-1] = out[-1] + park_s
    return out


def _safe_intervals(windows: list[tuple[float, float, str]], t0: float) -> list[tuple[float, float]]:
    free = []
    cur = t0
    for lo, hi, _ in windows:
        if hi <= cur:
            continue
        if lo > cur:
            free.append((cur, lo))
        cur = max(cur, hi)
        if not math.isfinite(cur):
            break
    if math.isfinite(cur):
        free.append((cur, INF))
    return free


def _sipp(windows, t0, travel, dwell, stop_loss, park_s, min_hold_index):
    """Earliest-arrival pass over (waypoint, safe interval); returns holds {waypoint: leave at} or None."""
    n = len(windows)
    intervals = [_safe_intervals(sorted(w), t0) for w in windows]
    # best[i][k] = (arrival, parent k at i-1, departure from i-1, waited at i-1)
    best: list[list[tuple[float, int, float, bool] | None]] = [[None] * len(iv) for iv in intervals]
    for k, (a, b) in enumerate(intervals[0]):
        if a <= t0 < b:
            best[0][k] = (t0, -1, t0, False)
    for i in range(n - 1):
        stay = dwell.get(i, 0.0)
        for k, entry in enumerate(best[i]):
            if entry is None:
                continue
            arrive = entry[0]
            hi_i = intervals[i][k][1]
            ready = arrive + stay  # must stand here at least this long
            if ready > hi_i:
                continue
            for k2, (lo, hi) in enumerate(intervals[i + 1]):
                # Moving from i to i+1 the cart is near both: the whole move must fall inside a safe interval
                # of each (this also rules out swapping places with a cart coming the other way).
                leave = max(ready, lo)
                waited = leave > ready + 1e-9
                if waited and i < min_hold_index:
                    continue
                cand = leave + travel[i] + (stop_loss if waited else 0.0)
                if cand >= min(hi, hi_i):
                    continue
                old = best[i + 1][k2]
                if old is None or cand < old[0]:
                    best[i + 1][k2] = (cand, k, leave, waited)
    last_stay = dwell.get(n - 1, 0.0) + park_s
    finals = [(e[0], k) for k, e in enumerate(best[n - 1]) if e is not None
              and e[0] + last_stay <= intervals[n - 1][k][1]]
    if not finals:
        return None
    _, k = min(finals)
    holds = {}
    for i in range(n - 1, 0, -1):
        _arrival, parent, leave, waited = best[i][k]
        if waited:
            holds[i - 1] = leave
        k = parent
    return holds


def _clear(windows: list[tuple[float, float, str]], a: float, b: float) -> bool:
    return all(not (lo < b and hi > a) for lo, hi, _ in windows)


def _first_conflict(windows, t_in, t_out):
    for j in range(len(t_in)):
        for w in windows[j]:
            if w[0] < t_out[j] and w[1] > t_in[j]:
                return j, w
    return None


# --- checking ---------------------------------------------------------------------------------------------------
def min_separation(tracks: dict[str, tuple[np.ndarray, np.ndarray]], dt: float = 0.1
                   ) -> dict[tuple[str, str], tuple[float, float]]:
    """Minimum centre distance over time for every pair of carts.

    ``tracks`` maps a cart to (times (K,), positions (K, 2)) in course metres, e.g. recorded poses; positions
    between samples are interpolated, and only times both carts were observed count. Returns
    {(a, b): (min distance m, time of it)}.
    """
    out = {}
    for (a, (ta, pa)), (b, (tb, pb)) in itertools.combinations(sorted(tracks.items()), 2):
        lo = max(ta[0], tb[0])
        hi = min(ta[-1], tb[-1])
        if hi < lo:
            continue
        t = np.arange(lo, hi + dt, dt)
        xa = np.interp(t, ta, pa[:, 0])
        ya = np.interp(t, ta, pa[:, 1])
        xb = np.interp(t, tb, pb[:, 0])
        yb = np.interp(t, tb, pb[:, 1])
        d = np.hypot(xa - xb, ya - yb)
        k = int(np.argmin(d))
        out[(a, b)] = (float(d[k]), float(t[k]))
    return out


def violations(tracks: dict[str, tuple[np.ndarray, np.ndarray]], limit_m: float, dt: float = 0.1):
    """Pairs whose minimum centre distance fell below ``limit_m``: {(a, b): (distance, time)}."""
    return {k: v for k, v in min_separation(tracks, dt).items() if v[0] < limit_m}
