"""The vehicle behind a cart agent: one interface, and a simulated golf cart that implements it.

Frame: course metres (x east, y north); heading in radians counter-clockwise from +x (east); speed in m/s;
time in seconds of *simulated* time (the agent scales wall time by ``--speedup``).

A real drive-by-wire cart replaces :class:`SimulatedVehicle` by implementing :class:`Vehicle`: it is given a
path to follow to its end (where it stops), with speed caps over runs of its points (slow zones), can be told to
hold (brake to a stop), and reports its pose, speed, progress along the path and battery. Everything else
(orders, stops, dwell times, reporting) lives in the agent.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import numpy as np

from planner.errors import PlannerError
from planner.kinematics import Limits, segment_ceilings, speed_limits
from planner.zones import cap_profile

from .errors import VehicleError


@dataclass(frozen=True)
class VehiclePose:
    """Pose in the course frame: (x, y) metres, heading radians CCW from east, speed m/s (>= 0)."""

    x: float
    y: float
    heading: float
    speed: float


class Vehicle(abc.ABC):
    """What the agent needs from a cart. All positions in course metres, speeds in m/s."""

    @abc.abstractmethod
    def pose(self) -> VehiclePose:
        """The current pose."""

    @abc.abstractmethod
    def follow(self, points: np.ndarray, max_speed_mps: float, caps=()) -> None:
        """Drive along ``points`` ((K, 2) course metres) to the last one and stop there; replaces any path.

        ``caps``: speed caps ``(first, last, max_mps)`` over runs of ``points`` (indices into this path,
        inclusive; a slow zone). A vehicle MUST reach ``points[first]`` at or under ``max_mps`` (braking before
        it within its deceleration limit) and MUST NOT exceed it anywhere between ``points[first]`` and
        ``points[last]``; after ``last`` it may speed up again. Caps combine with ``max_speed_mps`` and with
        :meth:`set_speed_limit` as a minimum: the lowest of them applies."""

    @abc.abstractmethod
    def hold(self) -> None:
        """Brake to a stop (within the deceleration limit) and stay stopped until the next :meth:`follow`."""

    @abc.abstractmethod
    def set_speed_limit(self, mps: float | None) -> None:
        """Drive no faster than ``mps`` until changed (None: the path's own limits, its caps included). Used to
        keep to a schedule; it never raises a cap of the path."""

    @property
    @abc.abstractmethod
    def progress(self) -> int:
        """Index in the current path of the next point not yet passed (len(points) once arrived)."""

    @property
    @abc.abstractmethod
    def arrived(self) -> bool:
        """True when stopped at the end of the path, or holding and stopped, or with no path at all."""

    @property
    @abc.abstractmethod
    def battery(self) -> float:
        """State of charge, 0..1."""

    @abc.abstractmethod
    def set_charging(self, on: bool) -> None:
        """Start or stop charging (only meaningful while stopped at a charger)."""

    @property
    @abc.abstractmethod
    def charging(self) -> bool:
        """True while charging."""

    def step(self, dt: float) -> None:  # noqa: B027 - a real vehicle moves by itself
        """Advance a simulation by ``dt`` seconds; a real vehicle does nothing here."""


@dataclass(frozen=True)
class VehicleConfig:
    """Limits and parameters of the simulated cart (SI units)."""

    wheelbase_m: float = 1.65
    half_width_m: float = 0.6
    max_speed_mps: float = 5.5
    max_accel_mps2: float = 1.5
    max_decel_mps2: float = 1.5
    max_lateral_accel_mps2: float = 1.0
    max_steer_rad: float = 0.6
    lookahead_min_m: float = 1.5
    lookahead_gain_s: float = 0.6
    arrive_tolerance_m: float = 0.3
    drain_per_m: float = 1.0 / 40_000.0  # a full battery drives 40 km
    drain_per_s_idle: float = 1.0 / (48 * 3600.0)
    charge_per_s: float = 1.0 / 3600.0  # empty to full in an hour
    max_step_s: float = 0.05

    def limits(self) -> Limits:
        """The driving limits in the form the planner's timing model uses (same model, same numbers)."""
        return Limits(self.max_speed_mps, self.max_accel_mps2, self.max_decel_mps2, self.max_lateral_accel_mps2,
                      corner_floor_mps=0.8)


class TrackPath:
    """A polyline to follow, with arc lengths and a speed-limit profile (curvature, speed caps over runs of
    points, stopping at the end). ``caps``: ``(first, last, max_mps)`` over indices of ``points``."""

    def __init__(self, points: np.ndarray, max_speed: float, cfg: VehicleConfig, caps=()):
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise VehicleError("a path needs at least one finite point")
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.hypot(*np.diff(pts, axis=0).T) > 1e-6
        self.points = pts
        self.index_map = np.nonzero(keep)[0]  # positions of the kept points in the caller's array
        p = pts[keep]
        self.p = p
        seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])
        vmax = min(max_speed, cfg.max_speed_mps)
        try:
            ceiling = cap_profile(len(pts), caps, vmax)
        except (TypeError, ValueError, PlannerError) as exc:
            raise VehicleError(f"bad speed caps for a path of {len(pts)} points: {exc}") from None
        # A dropped duplicate point shares its place with the kept point before it: the lower ceiling holds.
        ceiling = np.minimum.reduceat(ceiling, self.index_map)
        limit = speed_limits(p, ceiling, cfg.limits()) if len(p) > 1 else np.zeros(1)
        self.limit = limit
        self.ceiling = ceiling  # per kept point, m/s
        self.seg_ceiling = segment_ceilings(ceiling)  # per segment: never faster between its two points
        self.vmax = vmax
        self.decel = cfg.max_decel_mps2

    def project(self, x: float, y: float, seg_hint: int | None, s_min: float = 0.0) -> tuple[int, float]:
        """Segment index and arc position (metres) of the closest point, searching a window forward of
        ``seg_hint`` (the whole path when ``seg_hint`` is None: joining a path, the cart starts at its nearest
        point). Progress never goes back: the arc position is at least ``s_min`` (the cart's last one), so a route
        that turns back on itself (out to a point and back the same way) is followed round its tip instead of
        being found again on the way out, which would keep the cart circling there."""
        if len(self.p) == 1:
            return 0, 0.0
        lo = 0 if seg_hint is None else seg_hint
        hi = len(self.p) - 1 if seg_hint is None else min(seg_hint + 25, len(self.p) - 1)
        a = self.p[lo:hi]
        b = self.p[lo + 1 : hi + 1]
        ab = b - a
        seg_s = self.s[lo:hi]
        seg_len = self.s[lo + 1 : hi + 1] - seg_s
        denom = np.maximum((ab * ab).sum(axis=1), 1e-12)
        t = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / denom, 0.0, 1.0)
        if s_min > 0.0:  # no point behind the last arc position (a segment wholly behind it offers its end)
            t = np.maximum(t, np.clip((s_min - seg_s) / np.maximum(seg_len, 1e-12), 0.0, 1.0))
        qx = a[:, 0] + t * ab[:, 0]
        qy = a[:, 1] + t * ab[:, 1]
        k = int(np.argmin((qx - x) ** 2 + (qy - y) ** 2))
        i = lo + k
        return i, max(float(self.s[i] + t[k] * (self.s[i + 1] - self.s[i])), min(s_min, self.length))

    def point_at(self, s: float) -> tuple[float, float]:
        s = min(max(s, 0.0), self.length)
        i = int(np.searchsorted(self.s, s, side="right") - 1)
        i = min(i, len(self.p) - 2) if len(self.p) > 1 else 0
        if len(self.p) == 1:
            return float(self.p[0, 0]), float(self.p[0, 1])
        ds = self.s[i + 1] - self.s[i]
        t = (s - self.s[i]) / ds if ds > 0 else 0.0
        q = self.p[i] + t * (self.p[i + 1] - self.p[i])
        return float(q[0]), float(q[1])

    def speed_limit(self, s: float) -> float:
        """Highest speed allowed at arc position ``s``: able to brake for the next point's limit, and the end."""
        if len(self.p) == 1:
            return 0.0
        i = int(np.searchsorted(self.s, s, side="right"))
        if i >= len(self.p):
            return 0.0
        top = self.seg_ceiling[i - 1] if i > 0 else self.ceiling[0]
        return float(min(top, math.sqrt(self.limit[i] ** 2 + 2.0 * self.decel * max(self.s[i] - s, 0.0))))


class SimulatedVehicle(Vehicle):
    """A kinematic bicycle model tracking its path with pure pursuit.

    Speed follows the path's limit profile (curvature-limited, braking for the end of the path) within the
    acceleration limits; steering is limited to ``max_steer_rad``. Battery drains with distance driven (and a
    little while idle) and fills while charging.
    """

    def __init__(self, x: float, y: float, heading: float = 0.0, battery: float = 1.0,
                 config: VehicleConfig | None = None):
        self.cfg = config or VehicleConfig()
        if not all(math.isfinite(v) for v in (x, y, heading)):
            raise VehicleError("initial pose must be finite")
        self.x, self.y, self.heading = float(x), float(y), float(heading)
        self.speed = 0.0
        self.steer = 0.0
        self._battery = min(max(float(battery), 0.0), 1.0)
        self._charging = False
        self._path: TrackPath | None = None
        self._seg = 0
        self._s = 0.0
        self._holding = False
        self._cap: float | None = None
        self.odometer_m = 0.0

    # --- interface ----------------------------------------------------------------------------------------
    def pose(self) -> VehiclePose:
        return VehiclePose(self.x, self.y, self.heading, self.speed)

    def follow(self, points: np.ndarray, max_speed_mps: float, caps=()) -> None:
        self._path = TrackPath(points, max_speed_mps, self.cfg, caps)
        self._seg, self._s = self._path.project(self.x, self.y, None)
        self._holding = False
        self._charging = False

    def hold(self) -> None:
        self._holding = True

    def set_speed_limit(self, mps: float | None) -> None:
        self._cap = None if mps is None else max(0.0, float(mps))

    @property
    def progress(self) -> int:
        path = self._path
        if path is None:
            return 0
        if self.speed <= 1e-3 and self._at_end():
            return len(path.points)
        # The next kept point strictly ahead of the arc position, mapped to the caller's indices.
        k = int(np.searchsorted(path.s, self._s + 1e-6, side="left"))
        k = min(k, len(path.index_map) - 1)
        return int(path.index_map[k])

    @property
    def arrived(self) -> bool:
        if self.speed > 1e-3:
            return False
        if self._holding or self._path is None:
            return True
        return self._at_end()

    def _at_end(self) -> bool:
        """Within the arrival tolerance of the end of the path (wherever the cart holds)."""
        if self._path is None:
            return True
        remaining = self._path.length - self._s
        end = self._path.p[-1]
        return remaining <= self.cfg.arrive_tolerance_m or math.hypot(end[0] - self.x, end[1] - self.y) <= self.cfg.arrive_tolerance_m

    @property
    def battery(self) -> float:
        return self._battery

    def set_charging(self, on: bool) -> None:
        self._charging = bool(on) and self.speed < 1e-3

    @property
    def charging(self) -> bool:
        return self._charging

    @property
    def remaining_m(self) -> float:
        return 0.0 if self._path is None else max(self._path.length - self._s, 0.0)

    # --- simulation ---------------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        if not (dt >= 0 and math.isfinite(dt)):
            raise VehicleError(f"time step must be a non-negative number of seconds, got {dt}")
        while dt > 1e-12:
            h = min(dt, self.cfg.max_step_s)
            self._step(h)
            dt -= h

    def _step(self, dt: float) -> None:
        cfg = self.cfg
        if self._charging:
            self._battery = min(1.0, self._battery + cfg.charge_per_s * dt)
        else:
            self._battery = max(0.0, self._battery - cfg.drain_per_s_idle * dt)
        path = self._path
        if path is None or self._battery <= 0.0:
            target = 0.0
        else:
            self._seg, self._s = path.project(self.x, self.y, self._seg, self._s)
            # The limit where the cart will be after this step: it then never lags behind a braking curve (for a
            # corner, a speed cap or the end), which would grow as it slows (the curve steepens).
            target = 0.0 if self._holding else path.speed_limit(self._s + self.speed * dt)
            if self._cap is not None:
                target = min(target, self._cap)
            remaining = path.length - self._s
            end = path.p[-1]
            if not self._holding and (remaining <= cfg.arrive_tolerance_m
                                      or math.hypot(end[0] - self.x, end[1] - self.y) <= cfg.arrive_tolerance_m):
                target = 0.0
            # Pure pursuit toward the point one lookahead ahead along the path.
            lookahead = max(cfg.lookahead_min_m, cfg.lookahead_gain_s * self.speed)
            tx, ty = path.point_at(self._s + lookahead)
            if remaining < lookahead:
                tx, ty = float(end[0]), float(end[1])
            dx, dy = tx - self.x, ty - self.y
            dist = math.hypot(dx, dy)
            if dist > 1e-6:
                alpha = math.atan2(dy, dx) - self.heading
                alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
                if abs(alpha) > math.pi / 2:
                    # The target is behind us: creep while turning toward it at full lock.
                    target = min(target, 0.8)
                    self.steer = math.copysign(cfg.max_steer_rad, alpha if alpha != 0.0 else 1.0)
                else:
                    kappa = 2.0 * math.sin(alpha) / max(dist, 1e-6)
                    self.steer = max(-cfg.max_steer_rad, min(cfg.max_steer_rad, math.atan(cfg.wheelbase_m * kappa)))
                # Do not take the current steering faster than the lateral-acceleration limit allows.
                curv = abs(math.tan(self.steer)) / cfg.wheelbase_m
                if curv > 1e-6:
                    target = min(target, max(math.sqrt(cfg.max_lateral_accel_mps2 / curv), 0.8))
        dv = target - self.speed
        dv = max(-cfg.max_decel_mps2 * dt, min(cfg.max_accel_mps2 * dt, dv))
        new_speed = max(0.0, self.speed + dv)
        avg = 0.5 * (self.speed + new_speed)
        self.speed = new_speed
        if avg > 0.0:
            self.x += avg * math.cos(self.heading) * dt
            self.y += avg * math.sin(self.heading) * dt
            self.heading += avg / cfg.wheelbase_m * math.tan(self.steer) * dt
            self.heading = (self.heading + math.pi) % (2 * math.pi) - math.pi
            self.odometer_m += avg * dt
            self._battery = max(0.0, self._battery - cfg.drain_per_m * avg * dt)
        if self._holding and self.speed <= 1e-3:
            self.speed = 0.0
