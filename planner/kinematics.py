"""How fast a cart can drive a polyline: the speed-limit profile and the times it implies.

One model serves both sides: the simulated cart tracks its speed limit (``cart_agent.vehicle``) and the
dispatcher predicts arrival times with it (``planner.traffic``), so schedules and driving agree.
Units: metres, seconds (simulated), m/s, m/s^2; points in course metres.

``vmax`` is a speed ceiling in m/s: one number for the whole polyline, or an (n,) array of per-point ceilings
(a slow zone's cap on some points, :func:`planner.zones.cap_profile`). A point's ceiling holds *at* that point:
the cart brakes in time to reach it at or under it (as for a corner), and between two points it keeps under the
higher of their two ceilings (so under the cap all along a run of capped points, while it may speed up again
after the last one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Limits:
    """A cart's driving limits (the defaults are those of the simulated golf cart)."""

    max_speed_mps: float = 5.5
    max_accel_mps2: float = 1.5
    max_decel_mps2: float = 1.5
    max_lateral_accel_mps2: float = 1.0
    corner_floor_mps: float = 0.8  # never slower than this through a corner


def segment_lengths(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    return np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)


def ceilings(n: int, vmax) -> np.ndarray:
    """``vmax`` (m/s, a number or (n,) per-point ceilings) as a fresh (n,) float array."""
    v = np.asarray(vmax, dtype=float)
    if v.ndim == 0:
        return np.full(n, float(v))
    if v.shape != (n,):
        raise ValueError(f"vmax has {v.shape} ceilings for {n} points")
    return v.copy()


def segment_ceilings(vmax_points: np.ndarray) -> np.ndarray:
    """Per segment (n - 1,) the highest speed allowed between its two points: the higher of their ceilings."""
    return np.maximum(vmax_points[:-1], vmax_points[1:])


def corner_limits(points: np.ndarray, vmax, limits: Limits) -> np.ndarray:
    """Speed allowed at each point by the turn there (curvature over at most a few metres) and ``vmax`` (m/s,
    a number or per-point ceilings)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    limit = ceilings(len(pts), vmax)
    ceil = limit.copy()
    if len(pts) > 2:
        seg = segment_lengths(pts)
        d = np.diff(pts, axis=0)
        ang = np.arctan2(d[:, 1], d[:, 0])
        turn = np.abs((np.diff(ang) + np.pi) % (2 * np.pi) - np.pi)
        # A corner is driven as a turn over at most a few metres, however long the segments around it are.
        span = np.clip(0.5 * (seg[:-1] + seg[1:]), 0.5, 4.0)
        kappa = turn / span
        inner = np.minimum(ceil[1:-1], np.sqrt(limits.max_lateral_accel_mps2 / np.maximum(kappa, 1e-9)))
        limit[1:-1] = np.maximum(inner, np.minimum(limits.corner_floor_mps, ceil[1:-1]))
    return limit


def speed_limits(points: np.ndarray, vmax, limits: Limits, rest: np.ndarray | None = None) -> np.ndarray:
    """Highest speed at each point: ``vmax`` (m/s, a number or per-point ceilings), corners, coming to rest at
    ``rest`` points (a boolean mask; the last point always), and able to brake in time for every limit ahead (a
    lower ceiling ahead included)."""
    from ._kernels import brake_limits
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    limit = corner_limits(pts, vmax, limits)
    if rest is not None:
        limit[np.asarray(rest, dtype=bool)] = 0.0
    limit[-1] = 0.0
    seg = segment_lengths(pts)
    brake_limits(limit, seg, float(limits.max_decel_mps2))
    return limit


def pass_times(points: np.ndarray, vmax, limits: Limits, rest: np.ndarray | None = None) -> np.ndarray:
    """Seconds from leaving the first point (at rest) to reaching each point, under the speed limits (``vmax``:
    m/s, a number or per-point ceilings) and the acceleration limit, stopping at every ``rest`` point (dwell not
    included)."""
    from ._kernels import drive_times
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    n = len(pts)
    if n == 1:
        return np.zeros(1)
    vlim = speed_limits(pts, vmax, limits, rest)
    seg = segment_lengths(pts)
    rest_mask = np.zeros(n, dtype=bool) if rest is None else np.asarray(rest, dtype=bool)
    return drive_times(vlim, seg, rest_mask, float(limits.max_accel_mps2))
