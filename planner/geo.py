"""Georeference: course metres <-> WGS84 latitude/longitude.

Course frame: metres, x to grid-east (image right), y to grid-north (image up), origin at the bottom-left
corner of the grid. The grid may be rotated against true north by ``rotation_deg`` (clockwise, the bearing of
the course +y axis). The course plane is the local tangent plane (east, north, up) at the origin; conversion goes
through earth-centred coordinates (ECEF) on the WGS84 ellipsoid, so it is exact horizontally (no small-area
approximation) and inverts to well under a millimetre over a course.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_EP2 = (WGS84_A**2 - WGS84_B**2) / WGS84_B**2


def _geodetic_to_ecef(lat, lon, h):
    s = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * s
    return x, y, z


def _ecef_to_geodetic(x, y, z):
    """Bowring's closed form, then two fixed-point refinements: sub-micrometre near the surface."""
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    theta = np.arctan2(z * WGS84_A, p * WGS84_B)
    lat = np.arctan2(z + WGS84_EP2 * WGS84_B * np.sin(theta) ** 3, p - WGS84_E2 * WGS84_A * np.cos(theta) ** 3)
    for _ in range(2):
        s = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * s * s)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    return lat, lon


@dataclass(frozen=True)
class GeoReference:
    """Where the course sits on the earth.

    ``origin_lat``/``origin_lon``: WGS84 degrees of the course origin (bottom-left corner of the grid).
    ``rotation_deg``: bearing of the course +y axis, degrees clockwise from true north (0 = grid up is north).
    """

    origin_lat: float
    origin_lon: float
    rotation_deg: float = 0.0

    def __post_init__(self):
        if not (-90.0 < self.origin_lat < 90.0) or not (-180.0 <= self.origin_lon <= 180.0):
            raise ValueError(f"georeference origin ({self.origin_lat}, {self.origin_lon}) is not a WGS84 lat/lon")
        if not math.isfinite(self.rotation_deg):
            raise ValueError("georeference rotation_deg must be finite")

    def _frame(self):
        lat0 = math.radians(self.origin_lat)
        lon0 = math.radians(self.origin_lon)
        origin = np.array(_geodetic_to_ecef(lat0, lon0, 0.0))
        sl, cl = math.sin(lat0), math.cos(lat0)
        so, co = math.sin(lon0), math.cos(lon0)
        east = np.array([-so, co, 0.0])
        north = np.array([-sl * co, -sl * so, cl])
        up = np.array([cl * co, cl * so, sl])
        return origin, east, north, up

    def _to_en(self, x, y):
        t = math.radians(self.rotation_deg)
        ct, st = math.cos(t), math.sin(t)
        return x * ct + y * st, -x * st + y * ct

    def _from_en(self, e, n):
        t = math.radians(self.rotation_deg)
        ct, st = math.cos(t), math.sin(t)
        return e * ct - n * st, e * st + n * ct

    def to_latlon(self, x, y):
        """Course metres (x, y) -> WGS84 (lat, lon) in degrees. Accepts scalars or arrays."""
        e, n = self._to_en(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        origin, east, north, _ = self._frame()
        pt = origin[:, None] + np.outer(east, np.ravel(e)) + np.outer(north, np.ravel(n))
        lat, lon = _ecef_to_geodetic(pt[0], pt[1], pt[2])
        lat = np.degrees(lat).reshape(np.shape(e))
        lon = np.degrees(lon).reshape(np.shape(e))
        if lat.ndim == 0:
            return float(lat), float(lon)
        return lat, lon

    def from_latlon(self, lat, lon):
        """WGS84 (lat, lon) degrees -> course metres (x, y), projected onto the course plane."""
        lat_r = np.radians(np.asarray(lat, dtype=float))
        lon_r = np.radians(np.asarray(lon, dtype=float))
        px, py, pz = _geodetic_to_ecef(lat_r, lon_r, 0.0)
        origin, east, north, _ = self._frame()
        d = np.stack([np.ravel(px) - origin[0], np.ravel(py) - origin[1], np.ravel(pz) - origin[2]])
        e = (east @ d).reshape(np.shape(lat_r))
        n = (north @ d).reshape(np.shape(lat_r))
        x, y = self._from_en(e, n)
        if np.ndim(x) == 0:
            return float(x), float(y)
        return x, y
