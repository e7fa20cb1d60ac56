"""Deterministic generator of the built-in courses (``python -m planner.generator --out planner/data``).

- ``paper-75x120``: the 75 x 120 m course of Chen et al. at 1 m (their Fig. 2): free ground and obstacles
  (greens, bunkers, ponds, trees) only, so the paper's queries (1,1)->(75,90), (1,1)->(75,40), (1,1)->(45,90)
  can be rerun. Rows are the paper's first coordinate (1..75), columns the second (1..120).
- ``crescent-hill``: a real 9-hole course imported from OpenStreetMap (``data/osm/crescent-hill.osm``, ODbL) by
  :mod:`planner.osm`.
- ``default``: a 9-hole course of 1000 x 720 cells at 1 m: tees, fairways, greens, bunkers, a lake and a creek,
  woods and tree lines, a clubhouse with parking and chargers, a halfway hut, and a 3 m cart-path network (with
  bridges over the creek) that joins them. Cart paths are cheapest, rough dearer, fairways dearer still;
  greens, tees, bunkers, water, trees and buildings are impassable.

Everything is drawn from fixed numbers and a seeded random generator, so the output is identical on every run
(the committed files under ``planner/data`` are checked against a fresh generation by the tests).
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
from pathlib import Path as FsPath

import numpy as np

from .course import Course, Place, Terrain, save_course
from .geo import GeoReference
from .raster import Canvas

log = logging.getLogger(__name__)

INF = math.inf

DEFAULT_TERRAINS = (
    Terrain(0, "out_of_bounds", (40, 40, 40), INF),
    Terrain(1, "rough", (107, 142, 35), 3.0),
    Terrain(2, "fairway", (124, 205, 76), 5.0),
    Terrain(3, "green", (46, 139, 87), INF),
    Terrain(4, "tee", (154, 205, 50), INF),
    Terrain(5, "bunker", (232, 216, 160), INF),
    Terrain(6, "water", (48, 112, 208), INF),
    Terrain(7, "trees", (30, 90, 30), INF),
    Terrain(8, "cart_path", (160, 160, 160), 1.0),
    Terrain(9, "bridge", (139, 90, 43), 1.0),
    Terrain(10, "building", (176, 48, 48), INF),
    Terrain(11, "parking", (200, 200, 200), 1.2),
    Terrain(12, "charger", (255, 215, 0), 1.0),
)
T = {t.name: t.id for t in DEFAULT_TERRAINS}

PAPER_TERRAINS = (
    Terrain(0, "free", (255, 255, 255), 1.0),
    Terrain(1, "obstacle", (220, 30, 30), INF),
)


# --- default course -----------------------------------------------------------------------------------------
# Each hole: tee (x, y), green (x, y), the side of the hole its cart path runs on (+1 left, -1 right of the
# direction of play), and whether the path between this green and the next tee runs through woods.
HOLES = (
    ((440, 120), (170, 190), -1),
    ((115, 235), (105, 520), -1),
    ((150, 590), (405, 655), +1),
    ((440, 610), (470, 405), +1),
    ((560, 420), (610, 640), -1),
    ((670, 665), (895, 640), +1),
    ((935, 600), (915, 385), -1),
    ((875, 330), (715, 250), -1),
    ((735, 185), (600, 120), -1),
)
CLUBHOUSE = (500.0, 55.0)
HALFWAY_HUT = (515.0, 395.0)


def _unit(a, b):
    dx, dy = b[0] - a[0], b[1] - a[1]
    n = math.hypot(dx, dy)
    return dx / n, dy / n


def _offset(p, direction, side, dist):
    ux, uy = direction
    # Left of the direction (ux, uy) is (-uy, ux).
    return (p[0] - side * uy * dist, p[1] + side * ux * dist)


def _creek_points(x0=330.0, x1=1000.0, y0=370.0, slope=-0.09, amp=22.0, wave=210.0, step=6.0):
    xs = np.arange(x0, x1 + step, step)
    ys = y0 + slope * (xs - x0) + amp * np.sin((xs - x0) / wave * 2 * math.pi)
    return list(zip(xs.tolist(), ys.tolist(), strict=True))


def make_default(rows: int = 720, cols: int = 1000, seed: int = 7) -> Course:
    """The built-in 9-hole course (see the module doc)."""
    rng = np.random.default_rng(seed)
    cv = Canvas(rows, cols, T["rough"])
    # Woods: random clumps across the property; fairways, greens and paths drawn later clear them.
    for _ in range(900):
        x, y = rng.uniform(0, cols), rng.uniform(0, rows)
        r = rng.uniform(3.0, 8.0)
        cv.ellipse(x, y, r, r * rng.uniform(0.6, 1.0), T["trees"], angle_deg=rng.uniform(0, 180))
    # Tree lines between neighbouring holes.
    for tee, green, side in HOLES:
        u = _unit(tee, green)
        a = _offset(tee, u, -side, 32)
        b = _offset(green, u, -side, 32)
        n = int(math.hypot(b[0] - a[0], b[1] - a[1]) // 9)
        for i in range(n + 1):
            t = i / max(n, 1)
            cv.ellipse(a[0] + t * (b[0] - a[0]) + rng.normal(0, 2), a[1] + t * (b[1] - a[1]) + rng.normal(0, 2),
                       rng.uniform(3, 5), rng.uniform(3, 5), T["trees"])
    # Water: a lake in the middle, a pond by hole 7, and a creek from the lake to the east edge.
    cv.ellipse(300, 385, 75, 48, T["water"], angle_deg=20)
    cv.ellipse(850, 480, 34, 24, T["water"], angle_deg=-30)
    creek = _creek_points()
    cv.polyline(creek, 4.0, T["water"])
    # Holes: fairway, bunkers, green, tee box.
    for k, (tee, green, _side) in enumerate(HOLES, start=1):
        u = _unit(tee, green)
        length = math.hypot(green[0] - tee[0], green[1] - tee[1])
        f0 = (tee[0] + u[0] * 35, tee[1] + u[1] * 35)
        f1 = (green[0] - u[0] * 12, green[1] - u[1] * 12)
        width = 17.0 + 3.0 * math.sin(k)
        cv.capsule(f0, f1, width, T["fairway"])
        angle = math.degrees(math.atan2(u[1], u[0]))
        for frac, lat, rx in ((0.55, 1, 7), (0.7, -1, 6)):
            if length < 200 and frac < 0.6:
                continue
            p = (tee[0] + u[0] * length * frac, tee[1] + u[1] * length * frac)
            cv.ellipse(*_offset(p, u, lat, width - 2), rx, 4, T["bunker"], angle_deg=angle)
        cv.ellipse(*_offset(green, u, 1, 16), 6, 4, T["bunker"], angle_deg=angle + 60)
        cv.ellipse(*_offset(green, u, -1, 15), 5, 3.5, T["bunker"], angle_deg=angle - 50)
        cv.ellipse(green[0] + u[0] * 2, green[1] + u[1] * 2, 15, 12, T["green"], angle_deg=angle)
        tb0 = (tee[0] - u[0] * 8, tee[1] - u[1] * 8)
        tb1 = (tee[0] + u[0] * 8, tee[1] + u[1] * 8)
        cv.capsule(tb0, tb1, 5.0, T["tee"])
    # Cart paths. Places sit on the path beside each tee and green.
    places: dict[str, tuple[float, float, str]] = {}
    network: list[list[tuple[float, float]]] = []
    for k, (tee, green, side) in enumerate(HOLES, start=1):
        u = _unit(tee, green)
        length = math.hypot(green[0] - tee[0], green[1] - tee[1])
        p0 = _offset(tee, u, side, 12)
        mid1 = _offset((tee[0] + u[0] * length / 3, tee[1] + u[1] * length / 3), u, side, 30)
        mid2 = _offset((tee[0] + u[0] * 2 * length / 3, tee[1] + u[1] * 2 * length / 3), u, side, 30)
        p3 = _offset(green, u, side, 24)
        network.append([p0, mid1, mid2, p3])
        places[f"tee-{k}"] = (*p0, "tee")
        places[f"green-{k}"] = (*p3, "green")
    for k in range(1, 9):
        network.append([network[k - 1][-1], network[k][0]])
    apron = (CLUBHOUSE[0], CLUBHOUSE[1] + 22)
    network.append([apron, (apron[0] - 40, apron[1] + 20), network[0][0]])
    network.append([network[8][-1], (CLUBHOUSE[0] + 60, CLUBHOUSE[1] + 35), apron])
    # Service road from the clubhouse to the halfway hut, crossing the middle of the course.
    hut_stop = (HALFWAY_HUT[0], HALFWAY_HUT[1] - 14)
    network.append([apron, (505, 160), (540, 260), (525, 330), hut_stop])
    network.append([network[3][-1], hut_stop, network[4][0]])
    # A connector along the west side of the lake, from hole 1's green to hole 4's path.
    network.append([network[0][-1], (215, 300), (245, 455), network[3][2]])
    # Woods corridors: the connectors green 2 -> tee 3 and green 6 -> tee 7 run through dense trees, which
    # makes them one lane wide once the cart's footprint is taken into account.
    for seg in (network[10], network[14]):  # green 2 -> tee 3, green 6 -> tee 7
        for a, b in itertools.pairwise(seg):
            cv.capsule(a, b, 6.0, T["trees"], where=[T["rough"]])
    # Paths are 3 m wide in the open; bridges and paths through woods are 4 m wide, which leaves a single lane
    # (about 2 m for a cart's centre) once the footprint is taken off both sides.
    for seg in network:
        cv.polyline(seg, 2.0, T["bridge"], where=[T["water"]])
        cv.polyline(seg, 2.0, T["cart_path"], where=[T["trees"]])
        cv.polyline(seg, 1.5, T["cart_path"], where=[T["rough"], T["fairway"]])
    # Clubhouse, parking, chargers, halfway hut.
    cx, cy = CLUBHOUSE
    cv.rect(cx - 45, cy - 30, cx + 110, cy + 30, T["parking"])
    cv.rect(cx - 30, cy - 15, cx + 10, cy + 12, T["building"])
    places["clubhouse"] = (apron[0], apron[1], "clubhouse")
    places["parking"] = (cx + 45.0, cy + 5.0, "parking")
    for i in range(4):
        x = cx + 30 + 18 * i
        cv.rect(x - 2.5, cy - 27, x + 2.5, cy - 19, T["charger"])
        places[f"charger-{i + 1}"] = (x, cy - 23.0, "charger")
    hx, hy = HALFWAY_HUT
    cv.rect(hx - 14, hy - 18, hx + 14, hy + 10, T["parking"])
    cv.rect(hx - 7, hy - 2, hx + 7, hy + 7, T["building"])
    places["halfway-hut"] = (hut_stop[0], hut_stop[1], "halfway_hut")
    # Out of bounds: a 4 m strip around the property.
    cv.grid[:4, :] = T["out_of_bounds"]
    cv.grid[-4:, :] = T["out_of_bounds"]
    cv.grid[:, :4] = T["out_of_bounds"]
    cv.grid[:, -4:] = T["out_of_bounds"]
    course_places = {}
    for name, (x, y, kind) in places.items():
        course_places[name] = Place(name, cv.cell(x, y), kind)
    return Course(
        name="default",
        description="fairway's built-in 9-hole course (generated by planner.generator; 1 cell = 1 m)",
        resolution_m=1.0,
        terrain=cv.grid,
        terrains=DEFAULT_TERRAINS,
        georef=GeoReference(origin_lat=46.5163, origin_lon=6.6290, rotation_deg=12.0),
        places=course_places,
        source="planner.generator:default",
    )


def make_paper(seed: int = 2019) -> Course:
    """The paper's 75 x 120 m grid (Fig. 2 of Chen et al.): free ground and red obstacles at 1 m."""
    rng = np.random.default_rng(seed)
    rows, cols = 75, 120
    cv = Canvas(rows, cols, 0)
    # A pond across the middle, greens and bunkers, and tree clumps, laid out like the paper's figure.
    cv.ellipse(58, 40, 16, 9, 1, angle_deg=25)          # pond
    cv.ellipse(92, 55, 8, 6, 1)                         # green
    cv.ellipse(30, 18, 7, 5, 1, angle_deg=-20)          # green
    cv.ellipse(85, 22, 10, 4, 1, angle_deg=70)          # bunker
    cv.capsule((20, 50), (40, 62), 3, 1)                # tree line
    cv.capsule((70, 8), (100, 10), 2.5, 1)              # tree line
    cv.capsule((105, 35), (110, 70), 3, 1)              # tree line
    for _ in range(14):
        x, y = rng.uniform(5, cols - 5), rng.uniform(5, rows - 5)
        r = rng.uniform(2, 4)
        cv.ellipse(x, y, r, r, 1)
    # Keep the paper's query cells (1-indexed (row, col)) free.
    for r, c in ((1, 1), (75, 90), (75, 40), (45, 90)):
        cv.grid[r - 1, c - 1] = 0
    places = {
        "start": Place("start", (0, 0), "query"),
        "goal-1": Place("goal-1", (74, 89), "query"),
        "goal-2": Place("goal-2", (74, 39), "query"),
        "goal-3": Place("goal-3", (44, 89), "query"),
    }
    return Course(
        name="paper-75x120",
        description="the 75 x 120 m course of Chen et al., Fig. 2 (1 m cells; white free, red obstacle)",
        resolution_m=1.0,
        terrain=cv.grid,
        terrains=PAPER_TERRAINS,
        georef=GeoReference(origin_lat=29.5300, origin_lon=106.6100, rotation_deg=0.0),
        places=places,
        source="planner.generator:paper-75x120",
    )


PAPER_QUERIES = (((0, 0), (74, 89)), ((0, 0), (74, 39)), ((0, 0), (44, 89)))
"""Table 1 of the paper, 0-indexed (row, col): (1,1)->(75,90), (1,1)->(75,40), (1,1)->(45,90)."""

OSM_SOURCES = FsPath(__file__).resolve().parent / "data" / "osm"


def make_crescent_hill() -> Course:
    """Crescent Hill Golf Course (Louisville, KY), imported from the OpenStreetMap extract in data/osm with the
    importer's defaults (1 m cells; clubhouse guessed and chargers placed as its report says)."""
    from .osm import import_osm

    return import_osm(OSM_SOURCES / "crescent-hill.osm", course_name="crescent-hill").course


GENERATORS = {"default": make_default, "paper-75x120": make_paper, "crescent-hill": make_crescent_hill}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Regenerate fairway's built-in courses (deterministic).")
    parser.add_argument("--out", default=str(FsPath(__file__).parent / "data"), help="output directory")
    parser.add_argument("names", nargs="*", default=list(GENERATORS), help="courses to write")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = FsPath(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.names:
        course = GENERATORS[name]()
        path = save_course(course, out / f"{name}.toml")
        log.info("wrote %s (%d x %d cells, %d places)", path, course.rows, course.cols, len(course.places))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
