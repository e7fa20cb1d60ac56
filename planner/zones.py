"""Areas an operator draws on the course: polygons in course metres, and which cells or points they cover.

Frame: course metres (x east, y north, (0, 0) at the map's bottom-left corner), the frame of
:meth:`planner.course.Course.cell_to_xy`. A polygon is an (M, 2) array of its corners, M >= 3, either winding,
closed implicitly (the last corner joins the first). Cells are (row, col) of the course grid; a cell is covered
when its centre is inside the polygon or within ``dilate_m`` metres of its edge.

Used for the operator's closed areas (cells a cart may not enter) and slow zones (a speed limit over the
waypoints inside): :func:`speed_caps` turns slow zones into the runs of waypoints an order caps (protocol
``Order.speed_caps``), :func:`cap_profile` those runs into a per-waypoint speed ceiling (m/s) for
:mod:`planner.kinematics`.
"""

from __future__ import annotations

import numpy as np

from .errors import CourseError, PlannerError

MAX_CORNERS = 200  # corners per polygon
MIN_AREA_M2 = 1.0  # a polygon smaller than this is refused (a typo, not an area)
MAX_CAPS = 100  # speed-cap runs per order (the protocol's limit on Order.speed_caps)
MIN_CAP_MPS, MAX_CAP_MPS = 0.1, 15.0  # a slow zone's speed limit, m/s (the protocol's range)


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


def speed_caps(waypoints, zones, margin_m: float = 3.0) -> tuple[tuple[int, int, float], ...]:
    """The runs of ``waypoints`` ((K, 2) course metres) that slow zones cap: ``(first, last, max_mps)`` with
    waypoint indices ``first <= last`` (inclusive), in increasing order, never overlapping, at most MAX_CAPS.

    ``zones`` is a sequence of ``(polygon, max_mps)``: a polygon ((M, 2) course metres, see :func:`check_polygon`)
    and its speed limit in m/s (MIN_CAP_MPS .. MAX_CAP_MPS). A waypoint is capped when it lies inside a zone's
    polygon or within ``margin_m`` metres of its edge, so that the cart is already slow when its body crosses
    the edge (waypoints are about 2 m apart; the cart's half length is 1.2 m). Where zones overlap the lower
    limit wins; neighbouring runs with equal limits are one run. When there would be more than MAX_CAPS runs,
    neighbouring runs are merged, cheapest first (the fewest waypoints slowed down that were not, or were
    less, ties to the earlier pair), into one run at the lower of their limits: a limit is never raised, only
    waypoints between or beside the runs get slower. Raises CourseError for a bad polygon or limit.
    """
    pts = np.asarray(waypoints, dtype=float).reshape(-1, 2)
    if not np.all(np.isfinite(pts)):
        raise CourseError("waypoints must be finite course metres")
    if not (np.isfinite(margin_m) and margin_m >= 0):
        raise CourseError(f"the margin round a slow zone is metres >= 0, got {margin_m!r}")
    ceiling = np.full(len(pts), np.inf)
    for k, zone in enumerate(zones):
        try:
            points, max_mps = zone
        except (TypeError, ValueError):
            raise CourseError(f"slow zone {k} must be (polygon, max_mps)") from None
        poly = check_polygon(points)
        try:
            limit = float(max_mps)
        except (TypeError, ValueError):
            raise CourseError(f"slow zone {k}: the speed limit must be a number of m/s, got {max_mps!r}") from None
        if not (MIN_CAP_MPS <= limit <= MAX_CAP_MPS):
            raise CourseError(f"slow zone {k}: a speed limit of {max_mps!r} m/s is outside "
                              f"{MIN_CAP_MPS}..{MAX_CAP_MPS} m/s")
        lo = poly.min(axis=0) - margin_m
        hi = poly.max(axis=0) + margin_m
        near = np.flatnonzero((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1]))
        if len(near):
            hit = near[covers(pts[near], poly, margin_m)]
            ceiling[hit] = np.minimum(ceiling[hit], limit)
    return _merge_runs(_runs(ceiling), MAX_CAPS)


def _runs(ceiling: np.ndarray) -> list[tuple[int, int, float]]:
    """Maximal runs of consecutive waypoints with the same finite ceiling."""
    capped = np.isfinite(ceiling)
    if not capped.any():
        return []
    change = np.flatnonzero(ceiling[1:] != ceiling[:-1]) + 1  # inf == inf: an uncapped stretch is one piece
    starts = np.r_[0, change]
    ends = np.r_[change - 1, len(ceiling) - 1]
    return [(int(a), int(b), float(ceiling[a])) for a, b in zip(starts, ends, strict=True) if capped[a]]


def _merge_runs(runs: list[tuple[int, int, float]], limit: int) -> tuple[tuple[int, int, float], ...]:
    """At most ``limit`` runs: merge neighbours, the pair that slows the fewest waypoints first, at the lower
    limit (equal limits that end up touching are one run anyway)."""
    a = np.array([r[0] for r in runs], dtype=np.int64)
    b = np.array([r[1] for r in runs], dtype=np.int64)
    v = np.array([r[2] for r in runs], dtype=float)
    while len(a) > limit:
        # Cost of merging run j with run j + 1: the uncapped waypoints between them, plus the faster run's.
        cost = a[1:] - b[:-1] - 1
        cost = cost + np.where(v[:-1] > v[1:], b[:-1] - a[:-1] + 1, np.where(v[:-1] < v[1:], b[1:] - a[1:] + 1, 0))
        j = int(np.argmin(cost))  # the first of the cheapest
        b[j], v[j] = b[j + 1], min(v[j], v[j + 1])
        a, b, v = np.delete(a, j + 1), np.delete(b, j + 1), np.delete(v, j + 1)
    # A merged run may now touch a neighbour with the same limit: one run.
    join = np.flatnonzero((a[1:] == b[:-1] + 1) & (v[1:] == v[:-1])) + 1
    if len(join):
        keep = np.ones(len(a), dtype=bool)
        keep[join] = False
        ends = b[np.r_[np.flatnonzero(keep)[1:] - 1, len(a) - 1]]
        a, b, v = a[keep], ends, v[keep]
    return tuple((int(x), int(y), float(z)) for x, y, z in zip(a, b, v, strict=True))


def cap_profile(n: int, caps, vmax: float) -> np.ndarray:
    """Per-waypoint speed ceiling (n,) in m/s: ``vmax`` where no run of ``caps`` (``(first, last, max_mps)``,
    waypoint indices inclusive, as made by :func:`speed_caps`) covers a waypoint, else the lowest covering cap
    (never above ``vmax``). Raises PlannerError for a run outside 0 .. n - 1."""
    out = np.full(int(n), float(vmax))
    for first, last, mps in caps:
        if not (0 <= first <= last < n):
            raise PlannerError(f"a speed cap over waypoints {first}..{last} does not fit a route of {n} waypoints")
        np.minimum(out[first : last + 1], float(mps), out=out[first : last + 1])
    return out
