"""Areas an operator draws on the course: polygons in course metres, and which cells or points they cover.

Frame: course metres (x east, y north, (0, 0) at the map's bottom-left corner), the frame of
:meth:`planner.course.Course.cell_to_xy`. A polygon is an (M, 2) array of its corners, M >= 3, either winding,
closed implicitly (the last corner joins the first). Cells are (row, col) of the course grid; a cell is covered
when its centre is inside the polygon or within ``dilate_m`` metres of its edge.

Used for the operator's closed areas (cells a cart may not enter) and slow zones (a speed limit over the
waypoints inside).
"""

from __future__ import annotations

import numpy as np

from .errors import CourseError

MAX_CORNERS = 200  # corners per polygon
MIN_AREA_M2 = 1.0  # a polygon smaller than this is refused (a typo, not an area)


def check_polygon(points, course=None) -> np.ndarray:
    """``points`` as an (M, 2) float array of course metres, or raise CourseError saying what is wrong: fewer
    than 3 or more than MAX_CORNERS corners, non-finite values, no area, or (with ``course``) no corner on the
    course."""
    try:
        poly = np.asarray(points, dtype=float).reshape(-1, 2)
    except (TypeError, ValueError):
        raise CourseError("a polygon is a list of [x, y] corners in course metres") from None
    if len(poly) < 3:
        raise CourseError(f"a polygon needs at least 3 corners, got {len(poly)}")
    if len(poly) > MAX_CORNERS:
        raise CourseError(f"a polygon has at most {MAX_CORNERS} corners, got {len(poly)}")
    if not np.all(np.isfinite(poly)):
        raise CourseError("a polygon's corners must be finite numbers (course metres)")
    if polygon_area(poly) < MIN_AREA_M2:
        raise CourseError(f"the polygon encloses {polygon_area(poly):.2f} m², less than {MIN_AREA_M2:.0f} m²: are "
                          "its corners in course metres, in order round the area?")
    if course is not None:
        inside = (poly[:, 0] >= 0) & (poly[:, 0] <= course.width_m) & (poly[:, 1] >= 0) & (poly[:, 1] <= course.height_m)
        if not inside.any():
            lo, hi = poly.min(axis=0), poly.max(axis=0)
            raise CourseError(f"the polygon ({lo[0]:.0f}..{hi[0]:.0f}, {lo[1]:.0f}..{hi[1]:.0f}) m lies off course "
                              f"{course.name}, whose metres run from (0, 0) to ({course.width_m:.0f}, "
                              f"{course.height_m:.0f}), x east, y north (lat/lon corners need the geo form)")
    return poly


def polygon_area(poly: np.ndarray) -> float:
    """Area in square metres (shoelace formula; either winding)."""
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


def points_in_polygon(points, poly: np.ndarray) -> np.ndarray:
    """Boolean mask of the (N, 2) ``points`` (course metres) inside ``poly`` (even-odd rule; a point on an edge
    may fall either way)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    px, py = pts[:, 0], pts[:, 1]
    inside = np.zeros(len(pts), dtype=bool)
    x0, y0 = poly[-1]
    for x1, y1 in poly:
        crosses = (y1 > py) != (y0 > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (px < x_at)
        x0, y0 = x1, y1
    return inside


def distance_to_edges(points, poly: np.ndarray) -> np.ndarray:
    """Distance in metres from each of the (N, 2) ``points`` to the nearest edge of ``poly``."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    best = np.full(len(pts), np.inf)
    a = poly
    b = np.roll(poly, -1, axis=0)
    for (ax, ay), (bx, by) in zip(a, b, strict=True):
        dx, dy = bx - ax, by - ay
        seg2 = dx * dx + dy * dy
        t = np.zeros(len(pts)) if seg2 == 0 else np.clip(((pts[:, 0] - ax) * dx + (pts[:, 1] - ay) * dy) / seg2, 0, 1)
        d = np.hypot(pts[:, 0] - (ax + t * dx), pts[:, 1] - (ay + t * dy))
        np.minimum(best, d, out=best)
    return best


def covers(points, poly: np.ndarray, dilate_m: float = 0.0) -> np.ndarray:
    """Mask of the (N, 2) ``points`` inside ``poly`` or within ``dilate_m`` metres of its edge."""
    inside = points_in_polygon(points, poly)
    if dilate_m > 0:
        inside |= distance_to_edges(points, poly) <= dilate_m
    return inside


def polygon_cells(course, poly: np.ndarray, dilate_m: float = 0.0) -> np.ndarray:
    """Boolean (rows, cols) mask of the course cells whose centre ``poly`` covers (dilated by ``dilate_m``
    metres). Only the polygon's bounding box is scanned."""
    mask = np.zeros(course.shape, dtype=bool)
    res = course.resolution_m
    lo = poly.min(axis=0) - dilate_m - res
    hi = poly.max(axis=0) + dilate_m + res
    c0, c1 = max(int(lo[0] // res), 0), min(int(hi[0] // res) + 1, course.cols)
    # rows count down from the top: y = (rows - row - 0.5) * res
    r0, r1 = max(int(course.rows - hi[1] / res), 0), min(int(course.rows - lo[1] / res) + 1, course.rows)
    if c0 >= c1 or r0 >= r1:
        return mask
    rr, cc = np.mgrid[r0:r1, c0:c1]
    xs, ys = course.cell_to_xy(rr.ravel(), cc.ravel())
    hit = covers(np.column_stack([xs, ys]), poly, dilate_m)
    mask[rr.ravel()[hit], cc.ravel()[hit]] = True
    return mask
