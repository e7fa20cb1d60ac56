"""Space-time reservations: routes that never bring two carts closer than a safety distance.

Every cart's plan is a :class:`Trajectory`: points in course metres, each with the time window (simulated
seconds on the fleet clock) during which the cart is there: a moment while driving, longer while it dwells at a
stop or holds, and open-ended where it parks. A :class:`ReservationTable` holds the trajectories of the fleet.

A new route is fitted into the table by :func:`schedule_route`: safe-interval planning (SIPP) along the route.
For every waypoint the table gives the windows when some other cart is within the separation distance of it,
which leave safe intervals; a compiled earliest-arrival pass over (waypoint, safe interval) finds where to wait
(a passing place) and until when, the result is re-timed with the cart's speed model
(:mod:`planner.kinematics`) and checked again. The holds go into the order, so the cart waits there. Routes are
fitted one at a time in the order they are planned: prioritized planning.

Separation: carts are bounded by circles of ``cart_radius_m``; keeping centres ``2 * radius + margin`` apart keeps
bodies ``margin`` apart. :func:`min_separation` checks recorded or simulated trajectories against that.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .kinematics import Limits, pass_times
from .zones import cap_profile

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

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
    _cache: tuple | None = field(default=None, repr=False)  # (xy, t_in, t_out) of line and halo points

    def _all(self):
        """Line and halo points with their windows; computed once (a trajectory is not changed once the table
        holds it)."""
        if self._cache is None:
            if self.halo_xy is None or len(self.halo_xy) == 0:
                xy, t_in, t_out = self.xy, self.t_in, self.t_out
            else:
                xy = np.vstack([self.xy, self.halo_xy])
                t_in = np.concatenate([self.t_in, self.halo_in])
                t_out = np.concatenate([self.t_out, self.halo_out])
            self._cache = (xy, t_in, t_out)
        return self._cache

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            from scipy.spatial import cKDTree  # (imported on first use: it costs a start-up 0.2 s)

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
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(xy) < 2:
        return xy, np.asarray(t_in, dtype=float), np.asarray(t_out, dtype=float)
    d = np.hypot(*np.diff(xy, axis=0).T)
    extra = (d // step_m).astype(np.int64)  # points inserted after point i (i < n - 1)
    counts = np.r_[extra + 1, 1]  # each original point plus what follows it
    start = np.repeat(np.arange(len(xy)), counts)  # the original point each output point follows
    k = np.arange(len(start)) - np.repeat(np.cumsum(counts) - counts, counts)  # 0 = the original point itself
    nxt = np.minimum(start + 1, len(xy) - 1)
    f = np.where(k > 0, k / np.repeat(np.r_[extra + 1, 1], counts), 0.0)
    out_xy = xy[start] + f[:, None] * (xy[nxt] - xy[start])
    t_in, t_out = np.asarray(t_in, dtype=float), np.asarray(t_out, dtype=float)
    with np.errstate(invalid="ignore"):  # after an open-ended stay (inf) only the point itself is kept
        moving = t_out[start] + f * (t_in[nxt] - t_out[start])
    interp = (k > 0) & np.isfinite(moving)  # after an open-ended stay the inserted points share its window
    out_in = np.where(interp, moving, t_in[start])
    out_out = np.where(interp, moving, t_out[start])
    return out_xy, out_in, out_out


BUCKET_M = 16.0  # side of the squares (course metres) by which the table finds the trajectories near a place


def _buckets(xy: np.ndarray, grow: int = 0) -> set[tuple[int, int]]:
    """The BUCKET_M squares holding the points ``xy`` (course metres), grown by ``grow`` squares each way."""
    keys = np.unique(np.floor(np.asarray(xy, dtype=float).reshape(-1, 2) / BUCKET_M).astype(np.int64), axis=0)
    if grow:
        d = np.arange(-grow, grow + 1)
        dx, dy = np.meshgrid(d, d)
        keys = np.unique((keys[:, None, :] + np.column_stack([dx.ravel(), dy.ravel()])[None]).reshape(-1, 2), axis=0)
    return set(map(tuple, keys.tolist()))


class ReservationTable:
    """The fleet's trajectories, one per cart, queried by place: "when is someone else near here?".

    A spatial index (squares of BUCKET_M metres -> the owners with points in them) is kept up to date on every
    :meth:`put` and :meth:`remove`, so a query looks only at the trajectories near its points. ``version`` goes up
    on every change, ``owner_version[owner]`` when that owner's entry changes; ``listeners`` are called with each
    new trajectory (the dispatcher finds idle carts a new route needs to pass)."""

    def __init__(self, separation: float | None = None, time_buffer_s: float = 2.0):
        self.separation = separation_m() if separation is None else separation
        self.time_buffer_s = time_buffer_s
        self.trajectories: dict[str, Trajectory] = {}
        self.version = 0  # bumped on every change, so a viewer can tell when to redraw
        self.owner_version: dict[str, int] = {}
        self.listeners: list = []
        self._index: dict[tuple[int, int], set[str]] = {}
        self._owner_keys: dict[str, set[tuple[int, int]]] = {}
        self._flat: tuple | None = None  # every reserved point in flat arrays (see _points)

    def put(self, traj: Trajectory) -> None:
        xy, t_in, t_out = densify(np.asarray(traj.xy, float), np.asarray(traj.t_in, float),
                                  np.asarray(traj.t_out, float))
        entry = Trajectory(traj.owner, xy, t_in, t_out, traj.halo_xy, traj.halo_in, traj.halo_out)
        self._unindex(traj.owner)
        self.trajectories[traj.owner] = entry
        keys = _buckets(entry._all()[0])
        self._owner_keys[traj.owner] = keys
        for key in keys:
            self._index.setdefault(key, set()).add(traj.owner)
        self._changed(traj.owner)
        for listener in self.listeners:
            listener(entry)

    def remove(self, owner: str) -> None:
        if self.trajectories.pop(owner, None) is not None:
            self._unindex(owner)
            self._changed(owner)

    def _changed(self, owner: str) -> None:
        self._flat = None
        self.version += 1
        self.owner_version[owner] = self.owner_version.get(owner, 0) + 1

    def _unindex(self, owner: str) -> None:
        for key in self._owner_keys.pop(owner, ()):
            owners = self._index.get(key)
            if owners is not None:
                owners.discard(owner)
                if not owners:
                    del self._index[key]

    def owners_near(self, points: np.ndarray, radius: float) -> set[str]:
        """Owners with a point (or halo point) possibly within ``radius`` metres of ``points`` (a superset)."""
        out: set[str] = set()
        index = self._index
        for key in _buckets(points, grow=int(math.ceil(radius / BUCKET_M))):
            owners = index.get(key)
            if owners:
                out |= owners
        return out

    def get(self, owner: str) -> Trajectory | None:
        return self.trajectories.get(owner)

    def window_arrays(self, points: np.ndarray, exclude=None, radius=None, t_from: float = -INF,
                      still_slack: float = 0.0) -> Windows:
        """The time windows when another cart is within ``radius`` of each point (default: the separation plus
        one metre for the spacing of points; a per-point array is allowed), widened by the time buffer, sorted
        by point then start. One window per pass: consecutive points of a trajectory (1 m apart, times in order)
        near the same point, with overlapping windows, make one window; windows of separate passes or of
        different carts may overlap. ``exclude``: an owner or a collection of owners to leave out (the cart
        itself, a cart being rescued). Windows that end before ``t_from`` are of no interest and skipped.
        ``still_slack`` metres come off the radius for a cart standing at a single point (no spacing of its
        points to allow for), when the points themselves are exact (a swept circle, not a route's waypoints)."""
        from ._kernels import near_windows

        skip = {exclude} if isinstance(exclude, str) else set(exclude or ())
        pts = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2))
        r = np.full(len(pts), self.separation + 1.0) if radius is None else np.array(  # (a writable copy: one
            np.broadcast_to(np.asarray(radius, dtype=float), (len(pts),)))              # kernel signature)
        names, xy, t_in, t_out, own, still = self._points()
        empty = np.zeros(0, dtype=np.int64)
        if not len(pts) or not len(xy):
            return Windows(len(pts), empty, np.zeros(0), np.zeros(0), empty, [])
        buf = self.time_buffer_s
        skip_own = np.array([name in skip for name in names], dtype=bool)
        # One compiled join of the route's points with every reserved point, passes merged into windows.
        point, lo, hi, o = near_windows(pts, r, r - still_slack, xy, t_in, t_out, own, skip_own, still,
                                        float(t_from), buf, float(r.max()))
        present = np.unique(o)
        return Windows(len(pts), point, lo, hi, np.searchsorted(present, o),
                       [names[k] for k in present.tolist()]).sorted()

    def _points(self):
        """Every reserved point, flat (built again after a change): (owner names, xy (N, 2) course metres, t_in,
        t_out (N,) seconds, owner index (N,), per owner: stands at one point); owner by owner, each one's points in
        order."""
        if self._flat is None:
            names = list(self.trajectories)
            alls = [self.trajectories[name]._all() for name in names]
            sizes = np.array([len(a[0]) for a in alls], dtype=np.int64)
            if len(alls):
                xy = np.ascontiguousarray(np.concatenate([a[0] for a in alls]), dtype=float)
                t_in = np.concatenate([a[1] for a in alls]).astype(float, copy=False)
                t_out = np.concatenate([a[2] for a in alls]).astype(float, copy=False)
            else:
                xy, t_in, t_out = np.zeros((0, 2)), np.zeros(0), np.zeros(0)
            own = np.repeat(np.arange(len(names), dtype=np.int64), sizes)
            still = np.array([len(t.xy) == 1 and t.halo_xy is None for t in self.trajectories.values()], dtype=bool)
            self._flat = (names, xy, t_in, t_out, own, still)
        return self._flat


@dataclass
class Windows:
    """Unsafe time windows of a route's points, flat: window k is ``[lo[k], hi[k]]`` (seconds) at point
    ``point[k]``, caused by cart ``owners[owner[k]]``."""

    n: int
    point: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    owner: np.ndarray
    owners: list[str]

    def sorted(self) -> Windows:
        order = np.lexsort((self.hi, self.lo, self.point))
        return Windows(self.n, self.point[order], self.lo[order], self.hi[order], self.owner[order], self.owners)

    def offsets(self) -> np.ndarray:
        """``offsets[i]:offsets[i + 1]`` are the windows of point i (the windows must be sorted)."""
        return np.searchsorted(self.point, np.arange(self.n + 1))

    def with_extra(self, points: np.ndarray, extra: Windows) -> Windows:
        """These windows and ``extra``'s (computed for other points), the latter put at ``points[j]``."""
        owners = list(self.owners)
        remap = np.array([_index(owners, o) for o in extra.owners], dtype=np.int64)
        return Windows(self.n, np.r_[self.point, np.asarray(points, dtype=np.int64)[extra.point]],
                       np.r_[self.lo, extra.lo], np.r_[self.hi, extra.hi],
                       np.r_[self.owner, remap[extra.owner] if len(extra.owner) else extra.owner], owners).sorted()

    def blocking(self, i: int) -> tuple[tuple[int, str] | None, float]:
        """What keeps a route from getting past point ``i``: (i, the owner whose window there lasts longest), and
        when point i is clear of every window (inf: someone stands there for good)."""
        k = np.flatnonzero(self.point == i)
        if len(k) == 0:
            return None, INF
        j = int(k[np.argmax(self.hi[k])])
        return (int(i), self.owners[int(self.owner[j])]), float(self.hi[k].max())

    def first_conflict(self, t_in: np.ndarray, t_out: np.ndarray) -> tuple[int, str] | None:
        """The first point (and the cart) whose window overlaps the time the route is there, or None."""
        hit = np.flatnonzero((self.lo < t_out[self.point]) & (self.hi > t_in[self.point]))
        if len(hit) == 0:
            return None
        k = int(hit[0])
        return int(self.point[k]), self.owners[int(self.owner[k])]


def _index(items: list[str], item: str) -> int:
    if item not in items:
        items.append(item)
    return items.index(item)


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
    free_at: float = INF  # when no fit was found: when the conflict's waypoint is clear of others (inf: for good)

    @property
    def delay_s(self) -> float:
        """How much later than unhindered the route ends (the price of keeping clear of the others)."""
        return float(self.t_in[-1] - self.nominal_end)

    def trajectory(self, owner: str, xy: np.ndarray) -> Trajectory:
        return Trajectory(owner, np.asarray(xy, float), self.t_in.copy(), self.t_out.copy())


def time_route(xy: np.ndarray, t0: float, vmax: float, limits: Limits, dwell: dict[int, float],
               holds: dict[int, float], caps=()) -> tuple[np.ndarray, np.ndarray]:
    """Arrival and departure times at each waypoint: driving rest-to-rest between stops and holds, dwelling
    ``dwell[i]`` seconds at stop i, holding at i until ``holds[i]``. ``caps``: speed-cap runs ``(first, last,
    max_mps)`` over waypoint indices (an order's ``speed_caps``, :func:`planner.zones.speed_caps`): the cart
    brakes to reach ``first`` at or under the cap and stays under it to ``last``."""
    n = len(xy)
    ceiling = cap_profile(n, caps, vmax) if caps else vmax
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
        rel = pass_times(piece, ceiling if not caps else ceiling[start : end + 1], limits)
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
                   sweeps: dict[int, list[tuple[tuple[float, float], float]]] | None = None,
                   caps=()) -> Schedule:
    """Fit a route into the table: the earliest timing, with holds at waypoints, such that no waypoint is passed
    (or stood at) while another cart is within the separation. ``dwell`` maps stop waypoints to dwell seconds;
    the cart then stands at the last waypoint for ``park_s`` more seconds (after that the dispatcher moves an idle
    cart out of the way of anyone who needs the spot; ``inf`` reserves it for good). Holds are placed at or after
    ``min_hold_index``. Carts in ``ignore`` are not kept clear of (a rescue cart must drive up to the cart it
    rescues). ``sweeps`` maps a waypoint to circles (centre in course metres, radius in metres) the cart sweeps
    while it stands there (turning round, off its line): they are kept clear as well, for as long as it stays.
    ``caps``: the order's speed-cap runs ``(first, last, max_mps)`` (slow zones, :func:`planner.zones.speed_caps`),
    timed as the cart drives them (:func:`time_route`).

    Safe-interval planning along the route: for each waypoint the table's unsafe windows leave safe intervals;
    a forward pass keeps, per safe interval of each waypoint, the earliest arrival, waiting only at waypoints
    whose interval allows it. The resulting holds are checked with the exact speed model; if that still finds
    a conflict (stopping and starting take time the pass only estimates) the pass is repeated with wider time
    margins.
    """
    from ._kernels import safe_intervals_kernel, sipp_kernel
    limits = limits or Limits()
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    skip = {owner, *ignore}
    windows = _leaving(table, xy, table.window_arrays(xy, exclude=skip, t_from=t0))
    circles = [(i, c, r) for i, cs in (sweeps or {}).items() if 0 <= i < len(xy) for c, r in cs]
    if circles:  # a point within the separation of a swept circle is within separation + radius of its centre
        extra = table.window_arrays(np.array([c for _i, c, _r in circles], dtype=float), exclude=skip,
                                    radius=np.array([table.separation + 1.0 + r for _i, _c, r in circles]), t_from=t0,
                                    still_slack=1.0)
        windows = windows.with_extra(np.array([i for i, _c, _r in circles]), extra)
    iv_off, iv_lo, iv_hi = safe_intervals_kernel(len(xy), windows.offsets(), windows.lo, windows.hi, float(t0))
    nominal_in, nominal_out = time_route(xy, t0, vmax, limits, dwell, {}, caps)
    nominal = float(nominal_in[-1])
    travel = nominal_in[1:] - nominal_out[:-1]  # driving time of each segment without holds
    dwell_arr = np.zeros(len(xy))
    for i, v in dwell.items():
        if 0 <= i < len(xy):
            dwell_arr[i] += v
    last_stay = float(dwell_arr[-1] + park_s)
    can_hold = np.arange(len(xy)) >= min_hold_index
    stop_loss = vmax / limits.max_accel_mps2  # time lost braking to a hold and pulling away again
    pad = 0.0
    last = None
    for attempt in range(attempts):
        ok, leave, reach = sipp_kernel(iv_off, iv_lo, iv_hi, float(t0), travel, dwell_arr, stop_loss + pad,
                                       last_stay, can_hold)
        if not ok:
            conflict, free_at = windows.blocking(min(reach + 1, len(xy) - 1))
            return Schedule(nominal_in, _parked(nominal_out, park_s), {}, False, conflict, attempt, nominal, free_at)
        holds = {int(i): float(leave[i]) for i in np.flatnonzero(~np.isnan(leave))}
        t_in, t_out = time_route(xy, t0, vmax, limits, dwell, holds, caps)
        conflict = windows.first_conflict(t_in, _parked(t_out, park_s))
        free_at = windows.blocking(conflict[0])[1] if conflict is not None else INF
        last = Schedule(t_in, _parked(t_out, park_s), holds, conflict is None, conflict, attempt, nominal, free_at)
        if conflict is None:
            return last
        pad += 2.0
    return last


def _leaving(table: ReservationTable, xy: np.ndarray, windows: Windows) -> Windows:
    """Carts parked close together (a cart barn, a queue at the clubhouse) must be able to leave: the windows of
    a cart standing at one point within the separation of the route's start are dropped at the first waypoints,
    as long as the route moves away from it (it never comes closer than it already is). A turn at the start is
    still kept clear of them (its swept circle is checked apart)."""
    if not len(windows.point):
        return windows
    drop = np.zeros(len(windows.point), dtype=bool)
    for o, owner in enumerate(windows.owners):
        traj = table.get(owner)
        if traj is None or len(traj.xy) != 1:
            continue
        d = np.hypot(xy[:, 0] - traj.xy[0, 0], xy[:, 1] - traj.xy[0, 1])
        if d[0] >= table.separation + 1.0:
            continue
        bad = np.flatnonzero((d[1:] < d[0] - 0.05) | (d[1:] >= table.separation + 1.0))  # closer than at the start
        prefix = int(bad[0]) + 1 if len(bad) else len(d)  # waypoints 0 .. prefix - 1 only move away
        drop |= (windows.owner == o) & (windows.point < prefix)
    if not drop.any():
        return windows
    keep = ~drop
    return Windows(windows.n, windows.point[keep], windows.lo[keep], windows.hi[keep], windows.owner[keep],
                   windows.owners)


def _parked(t_out: np.ndarray, park_s: float) -> np.ndarray:
    out = t_out.copy()
    out[-1] = out[-1] + park_s
    return out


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
