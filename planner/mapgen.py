"""Seeded generators of grid maps of other kinds than a golf course, to test and benchmark the planner on.

Each generator returns a ``(rows, cols)`` float64 cost array: free cells cost 1, obstacles are ``inf`` (the
convention of the published grid benchmarks). The same arguments give the same map on every machine. Families:

- ``open``: open terrain with scattered obstacles (rocks, copses and ponds of many sizes);
- ``city``: city streets: irregular blocks of buildings between streets 2 to 8 cells wide, with alleys,
  courtyards, plazas and a few diagonal avenues;
- ``caves``: caverns joined by winding corridors one and two cells wide;
- ``warehouse``: long racks with one- to three-cell aisles between them, cross aisles, and walls with doorways;
- ``maze``: a perfect maze with two-cell corridors and one-cell walls.

Only the largest connected region is meant to be planned on (:func:`main_region`); the generators keep most
free cells in it. Frame: cells ``(row, col)``, row 0 at the top. Pure: numpy and scipy only.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

INF = math.inf
FAMILIES = ("open", "city", "caves", "warehouse", "maze")


def _cost(free: np.ndarray) -> np.ndarray:
    return np.where(free, 1.0, INF)


def main_region(cost: np.ndarray) -> np.ndarray:
    """Boolean mask of the largest 4-connected region of passable cells (with no corner cutting, 8-neighbour
    reachability is 4-connectivity)."""
    labels, n = ndimage.label(np.isfinite(cost))
    if n == 0:
        return np.zeros(cost.shape, dtype=bool)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def _disc(shape, r, c, radius) -> tuple[slice, slice, np.ndarray]:
    """Slices and mask of a disc of ``radius`` cells at (r, c), clipped to ``shape``."""
    rad = int(math.ceil(radius))
    r0, c0 = min(max(int(r) - rad, 0), shape[0]), min(max(int(c) - rad, 0), shape[1])
    r1, c1 = max(min(int(r) + rad + 1, shape[0]), r0), max(min(int(c) + rad + 1, shape[1]), c0)
    rr, cc = np.ogrid[r0:r1, c0:c1]
    return slice(r0, r1), slice(c0, c1), (rr - r) ** 2 + (cc - c) ** 2 <= radius**2


def open_terrain(rows: int, cols: int, seed: int = 0, coverage: float = 0.22) -> np.ndarray:
    """Open ground with scattered obstacles: blobs of many sizes (a few large, many small) until about
    ``coverage`` of the map is blocked."""
    rng = np.random.default_rng(seed)
    blocked = np.zeros((rows, cols), dtype=bool)
    target = coverage * rows * cols
    while blocked.sum() < target:
        size = float(np.clip(rng.pareto(1.8) * 2.5 + 1.0, 1.0, min(rows, cols) / 30))
        r, c = rng.uniform(0, rows), rng.uniform(0, cols)
        for _ in range(int(rng.integers(1, 5))):  # a blob of overlapping discs
            rs, cs, disc = _disc(blocked.shape, r, c, size * rng.uniform(0.5, 1.0))
            blocked[rs, cs] |= disc
            r += rng.normal(0, size)
            c += rng.normal(0, size)
        if rng.random() < 0.3:  # and some long thin obstacles (walls, hedges)
            length = rng.uniform(5, min(rows, cols) / 6)
            angle = rng.uniform(0, math.pi)
            for t in np.arange(0, length, 0.5):
                rr, cc = int(r + t * math.sin(angle)), int(c + t * math.cos(angle))
                if 0 <= rr < rows and 0 <= cc < cols:
                    blocked[rr, cc] = True
    return _cost(~blocked)


def city(rows: int, cols: int, seed: int = 0) -> np.ndarray:
    """City streets: blocks of 12 to 60 cells between streets 2 to 8 cells wide, buildings inside each block
    with narrow alleys and courtyards, a few plazas and diagonal avenues."""
    rng = np.random.default_rng(seed)
    free = np.zeros((rows, cols), dtype=bool)

    def cuts(n):
        out, x = [], 0
        while x < n:
            out.append(x)
            x += int(rng.integers(14, 64))
        return out

    row_cuts, col_cuts = cuts(rows), cuts(cols)
    widths_r = rng.integers(2, 9, size=len(row_cuts))
    widths_c = rng.integers(2, 9, size=len(col_cuts))
    for x, w in zip(row_cuts, widths_r, strict=True):
        free[x : x + w, :] = True
    for x, w in zip(col_cuts, widths_c, strict=True):
        free[:, x : x + w] = True
    # Inside each block: a few alleys (1-2 cells) and courtyards; some blocks are plazas or parks.
    edges_r = [*row_cuts, rows]
    edges_c = [*col_cuts, cols]
    for i in range(len(row_cuts)):
        for j in range(len(col_cuts)):
            r0, r1 = edges_r[i] + widths_r[i], edges_r[i + 1]
            c0, c1 = edges_c[j] + widths_c[j], edges_c[j + 1]
            if r1 - r0 < 4 or c1 - c0 < 4:
                continue
            u = rng.random()
            if u < 0.06:
                free[r0:r1, c0:c1] = True  # a plaza
            elif u < 0.45:
                w = int(rng.integers(1, 3))
                if rng.random() < 0.5:
                    a = int(rng.integers(r0 + 1, r1 - w))
                    free[a : a + w, c0:c1] = True  # an alley across the block
                else:
                    a = int(rng.integers(c0 + 1, c1 - w))
                    free[r0:r1, a : a + w] = True
            elif u < 0.6 and r1 - r0 > 10 and c1 - c0 > 10:
                free[r0 + 3 : r1 - 3, c0 + 3 : c1 - 3] = True  # a courtyard...
                a = int(rng.integers(c0 + 3, c1 - 4))
                free[r0:r1 - 3, a : a + 1] = True  # ...reached by a one-cell passage from the street
    for _ in range(max(1, (rows + cols) // 600)):  # diagonal avenues
        r, c = rng.uniform(0, rows), rng.uniform(0, cols)
        angle = rng.uniform(0, math.pi)
        w = rng.uniform(1.5, 3.5)
        for t in np.arange(-max(rows, cols), max(rows, cols), 0.7):
            rs, cs, disc = _disc(free.shape, r + t * math.sin(angle), c + t * math.cos(angle), w)
            if disc.size:
                free[rs, cs] |= disc
    return _cost(free)


def _winding_walk(free: np.ndarray, rng, start, goal, width: int, wiggle: float) -> None:
    """Carve a corridor ``width`` cells wide from ``start`` toward ``goal`` along a random, drifting walk of
    orthogonal steps (so that even a one-cell corridor is passable without cutting corners)."""
    rows, cols = free.shape
    r, c = float(start[0]), float(start[1])
    ri, ci = int(start[0]), int(start[1])
    heading = math.atan2(goal[0] - r, goal[1] - c)
    for _ in range(8 * (rows + cols)):
        want = math.atan2(goal[0] - r, goal[1] - c)
        turn = (want - heading + math.pi) % (2 * math.pi) - math.pi
        heading += 0.25 * turn + rng.normal(0, wiggle)
        r += math.sin(heading)
        c += math.cos(heading)
        tr = min(max(int(round(r)), 1), rows - width - 1)
        tc = min(max(int(round(c)), 1), cols - width - 1)
        while (ri, ci) != (tr, tc):  # one orthogonal step at a time
            if ri != tr and (ci == tc or rng.random() < 0.5):
                ri += 1 if tr > ri else -1
            else:
                ci += 1 if tc > ci else -1
            free[ri : ri + width, ci : ci + width] = True
        if abs(ri - goal[0]) <= 1 and abs(ci - goal[1]) <= 1:
            return


def caves(rows: int, cols: int, seed: int = 0) -> np.ndarray:
    """Caverns (smoothed random fields, like cellular-automaton caves) joined by winding corridors one and two
    cells wide; many caverns are reached only through such corridors."""
    rng = np.random.default_rng(seed)
    noise = ndimage.gaussian_filter(rng.random((rows, cols)), sigma=6.0)
    hi = np.quantile(noise, 0.80)
    chambers = noise > hi  # about 20% in blobs
    labels, n = ndimage.label(chambers)
    sizes = ndimage.sum(chambers, labels, index=np.arange(1, n + 1))
    keep = np.flatnonzero(sizes >= 30) + 1
    chambers = np.isin(labels, keep)
    free = chambers.copy()
    labels, n = ndimage.label(chambers)
    centres = [tuple(int(v) for v in ndimage.center_of_mass(chambers, labels, i)) for i in range(1, n + 1)]
    centres = [c for c in centres if chambers[c]] or [(rows // 2, cols // 2)]
    pts = np.array(centres, dtype=float)
    # Join each chamber to one or two of its nearest neighbours by a corridor of width 1 or 2.
    for i, p in enumerate(pts):
        d = np.hypot(*(pts - p).T)
        d[i] = np.inf
        for j in np.argsort(d)[: int(rng.integers(1, 3))]:
            if not math.isfinite(d[j]):
                continue
            _winding_walk(free, rng, centres[i], centres[int(j)], int(rng.integers(1, 3)), 0.35)
    # A few long corridors across the map, so long routes must use them.
    for _ in range(max(2, (rows + cols) // 250)):
        a = centres[int(rng.integers(len(centres)))]
        b = centres[int(rng.integers(len(centres)))]
        _winding_walk(free, rng, a, b, int(rng.integers(1, 3)), 0.5)
    free[0, :] = free[-1, :] = False
    free[:, 0] = free[:, -1] = False
    return _cost(free)


def warehouse(rows: int, cols: int, seed: int = 0) -> np.ndarray:
    """Warehouse halls: racks two cells deep in long rows with aisles one to three cells wide, cross aisles
    every 20 to 60 cells, halls separated by walls with a few doorways, and some blocked bays."""
    rng = np.random.default_rng(seed)
    free = np.ones((rows, cols), dtype=bool)
    hall_w = int(rng.integers(180, 320))
    halls = list(range(0, cols, hall_w))
    for h0 in halls:
        h1 = min(h0 + hall_w, cols)
        vertical = rng.random() < 0.5  # racks run north-south or east-west in this hall
        length = rows if vertical else h1 - h0
        across = (h1 - h0) if vertical else rows
        x = 3
        while x < across - 3:
            aisle = int(rng.integers(1, 4))
            rack = 2
            cross = []
            y = int(rng.integers(3, 10))
            while y < length - 3:
                seg = int(rng.integers(20, 60))
                cross.append((y, min(y + seg, length - 3)))
                y += seg + int(rng.integers(2, 5))
            for y0, y1 in cross:
                if vertical:
                    free[y0:y1, h0 + x : h0 + x + rack] = False
                else:
                    free[x : x + rack, h0 + y0 : h0 + y1] = False
            x += rack + aisle
        if h1 < cols:  # a wall between halls, with doorways
            free[:, h1 - 1 : h1 + 1] = False
            for _ in range(int(rng.integers(2, 5))):
                d = int(rng.integers(5, rows - 8))
                free[d : d + int(rng.integers(2, 4)), h1 - 1 : h1 + 1] = True
    for _ in range(max(1, rows * cols // 60000)):  # blocked bays (stock on the floor)
        r, c = int(rng.integers(0, rows - 20)), int(rng.integers(0, cols - 20))
        free[r : r + int(rng.integers(6, 20)), c : c + int(rng.integers(6, 20))] = False
    free[0, :] = free[-1, :] = False
    free[:, 0] = free[:, -1] = False
    return _cost(free)


def maze(rows: int, cols: int, seed: int = 0, corridor: int = 2, wall: int = 1) -> np.ndarray:
    """A perfect maze (one way between any two points; randomized depth-first carving) with corridors
    ``corridor`` cells wide and walls ``wall`` cells thick."""
    rng = np.random.default_rng(seed)
    pitch = corridor + wall
    mr, mc = (rows - wall) // pitch, (cols - wall) // pitch
    free = np.zeros((rows, cols), dtype=bool)
    seen = np.zeros((mr, mc), dtype=bool)

    def room(i, j):
        r, c = wall + i * pitch, wall + j * pitch
        free[r : r + corridor, c : c + corridor] = True

    stack = [(int(rng.integers(mr)), int(rng.integers(mc)))]
    seen[stack[0]] = True
    room(*stack[0])
    steps = ((0, 1), (1, 0), (0, -1), (-1, 0))
    while stack:
        i, j = stack[-1]
        options = [(i + di, j + dj) for di, dj in steps if 0 <= i + di < mr and 0 <= j + dj < mc
                   and not seen[i + di, j + dj]]
        if not options:
            stack.pop()
            continue
        ni, nj = options[int(rng.integers(len(options)))]
        seen[ni, nj] = True
        room(ni, nj)
        r0, c0 = wall + min(i, ni) * pitch, wall + min(j, nj) * pitch  # knock down the wall between
        if ni != i:
            free[r0 + corridor : r0 + pitch, c0 : c0 + corridor] = True
        else:
            free[r0 : r0 + corridor, c0 + corridor : c0 + pitch] = True
        stack.append((ni, nj))
    return _cost(free)


def make(family: str, rows: int, cols: int, seed: int = 0) -> np.ndarray:
    """The map of ``family`` (one of :data:`FAMILIES`), ``rows`` x ``cols`` cells, from ``seed``."""
    generators = {"open": open_terrain, "city": city, "caves": caves, "warehouse": warehouse, "maze": maze}
    if family not in generators:
        raise ValueError(f"map family must be one of {', '.join(FAMILIES)}, got {family!r}")
    return generators[family](rows, cols, seed)
