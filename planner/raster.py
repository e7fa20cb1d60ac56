"""Drawing terrain onto a course grid in course metres: ellipses, capsules, polylines, rectangles and polygons.

Frames as in :mod:`planner.course`: course metres (x east, y north) with the origin at the bottom-left corner of
the grid; cell (row, col) with row 0 at the top. A cell is drawn when its *centre* lies in the shape, so a shape
narrower than a cell may miss every cell: lines that must block or carry a cart are given at least half a cell
of half-width by their callers.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


class Canvas:
    """A terrain-id grid drawn on in course metres (x east, y north, origin bottom-left).

    Every ``*_mask`` method returns ``(window, mask)``: the slices of the grid the shape touches and a boolean
    mask over that window (None when the shape misses the grid); the drawing methods paint the mask.
    """

    def __init__(self, rows: int, cols: int, fill: int, res: float = 1.0):
        self.rows, self.cols, self.res = rows, cols, res
        self.grid = np.full((rows, cols), fill, dtype=np.uint8)

    def _window(self, xmin, xmax, ymin, ymax):
        c0 = max(int(math.floor(xmin / self.res)), 0)
        c1 = min(int(math.ceil(xmax / self.res)) + 1, self.cols)
        r0 = max(int(math.floor(self.rows - ymax / self.res)) - 1, 0)
        r1 = min(int(math.ceil(self.rows - ymin / self.res)) + 1, self.rows)
        if c0 >= c1 or r0 >= r1:
            return None
        cols = (np.arange(c0, c1) + 0.5) * self.res
        rows = (self.rows - np.arange(r0, r1) - 0.5) * self.res
        x, y = np.meshgrid(cols, rows)
        return (slice(r0, r1), slice(c0, c1)), x, y

    # --- masks -----------------------------------------------------------------------------------------------
    def capsule_mask(self, p0, p1, half_width):
        """Cells whose centre is within ``half_width`` metres of the segment p0-p1 (course metres)."""
        (x0, y0), (x1, y1) = p0, p1
        w = self._window(min(x0, x1) - half_width, max(x0, x1) + half_width,
                         min(y0, y1) - half_width, max(y0, y1) + half_width)
        if w is None:
            return None, None
        sl, x, y = w
        dx, dy = x1 - x0, y1 - y0
        length2 = dx * dx + dy * dy
        t = np.clip(((x - x0) * dx + (y - y0) * dy) / length2, 0.0, 1.0) if length2 > 0 else 0.0
        d = np.hypot(x - (x0 + t * dx), y - (y0 + t * dy))
        return sl, d <= half_width

    def polyline_mask(self, points, half_width) -> np.ndarray:
        """Full-grid mask of the cells within ``half_width`` metres of the polyline (course metres)."""
        out = np.zeros((self.rows, self.cols), dtype=bool)
        pts = [tuple(p) for p in points]
        if len(pts) == 1:
            pts = pts * 2
        for a, b in itertools.pairwise(pts):
            sl, mask = self.capsule_mask(a, b, half_width)
            if sl is not None:
                out[sl] |= mask
        return out

    def polygon_mask(self, outers, inners=()) -> np.ndarray:
        """Full-grid mask of the cells whose centre is inside any ring of ``outers`` and inside no ring of
        ``inners`` (each ring an (N, 2) array of course metres, closed or not; even-odd rule within a ring)."""
        out = np.zeros((self.rows, self.cols), dtype=bool)
        for ring in outers:
            out |= self._ring_mask(ring)
        for ring in inners:
            out &= ~self._ring_mask(ring)
        return out

    def _ring_mask(self, ring) -> np.ndarray:
        out = np.zeros((self.rows, self.cols), dtype=bool)
        pts = np.asarray(ring, dtype=float).reshape(-1, 2)
        if len(pts) < 3:
            return out
        x0, y0 = pts[:, 0], pts[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        flat = y0 != y1
        x0, y0, x1, y1 = x0[flat], y0[flat], x1[flat], y1[flat]
        res = self.res
        r_lo = max(int(math.floor(self.rows - pts[:, 1].max() / res)) - 1, 0)
        r_hi = min(int(math.ceil(self.rows - pts[:, 1].min() / res)) + 1, self.rows)
        col_x = (np.arange(self.cols) + 0.5) * res
        for r in range(r_lo, r_hi):
            yc = (self.rows - r - 0.5) * res
            hit = (np.minimum(y0, y1) <= yc) & (yc < np.maximum(y0, y1))
            if not hit.any():
                continue
            xs = np.sort(x0[hit] + (yc - y0[hit]) * (x1[hit] - x0[hit]) / (y1[hit] - y0[hit]))
            out[r] = (np.searchsorted(xs, col_x, side="right") % 2) == 1
        return out

    # --- painting --------------------------------------------------------------------------------------------
    def ellipse(self, xc, yc, rx, ry, terrain, angle_deg=0.0, where=None):
        r = max(rx, ry)
        w = self._window(xc - r, xc + r, yc - r, yc + r)
        if w is None:
            return
        sl, x, y = w
        a = math.radians(angle_deg)
        dx, dy = x - xc, y - yc
        u = dx * math.cos(a) + dy * math.sin(a)
        v = -dx * math.sin(a) + dy * math.cos(a)
        mask = (u / rx) ** 2 + (v / ry) ** 2 <= 1.0
        self._paint(sl, mask, terrain, where)

    def capsule(self, p0, p1, half_width, terrain, where=None):
        sl, mask = self.capsule_mask(p0, p1, half_width)
        if sl is not None:
            self._paint(sl, mask, terrain, where)

    def polyline(self, points, half_width, terrain, where=None):
        for a, b in itertools.pairwise(points):
            self.capsule(a, b, half_width, terrain, where)

    def rect(self, xmin, ymin, xmax, ymax, terrain, where=None):
        w = self._window(xmin, xmax, ymin, ymax)
        if w is None:
            return
        sl, x, y = w
        self._paint(sl, (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax), terrain, where)

    def paint_mask(self, mask: np.ndarray, terrain, where=None) -> None:
        """Paint a full-grid boolean mask (optionally only over cells whose terrain is in ``where``)."""
        self._paint((slice(None), slice(None)), mask, terrain, where)

    def _paint(self, sl, mask, terrain, where):
        view = self.grid[sl]
        if where is not None:
            mask = mask & np.isin(view, where)
        view[mask] = terrain

    def cell(self, x, y):
        return (int(self.rows - 1 - math.floor(y / self.res)), int(math.floor(x / self.res)))
