"""The importer on the real Crescent Hill extract (planner/data/osm, ODbL): names, reachability, cart-path routes,
and the georeference checked against the OSM coordinates, read here independently of the importer."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from dispatcher.routes import RoutePlanner
from planner import load_course
from planner.check import check_course
from planner.generator import OSM_SOURCES
from planner.osm import STOP_RADIUS_M, import_osm

SOURCE = OSM_SOURCES / "crescent-hill.osm"
EARTH_R = 6371008.8


@pytest.fixture(scope="module")
def imported():
    return import_osm(SOURCE, course_name="crescent-hill")


@pytest.fixture(scope="module")
def osm():
    """The extract as plain dicts: nodes id -> (lat, lon), node tags, ways id -> (refs, tags)."""
    root = ET.parse(SOURCE).getroot()
    nodes, node_tags, ways = {}, {}, {}
    for n in root.iter("node"):
        nodes[n.get("id")] = (float(n.get("lat")), float(n.get("lon")))
        tags = {t.get("k"): t.get("v") for t in n.findall("tag")}
        if tags:
            node_tags[n.get("id")] = tags
    for w in root.iter("way"):
        ways[w.get("id")] = ([nd.get("ref") for nd in w.findall("nd")], {t.get("k"): t.get("v") for t in w.findall("tag")})
    return {"nodes": nodes, "node_tags": node_tags, "ways": ways}


def metres(lat0, lon0, lat, lon):
    """Equirectangular metres east/north of (lat0, lon0): independent of planner.geo, good to mm over metres."""
    k = math.pi / 180 * EARTH_R
    return ((np.asarray(lon) - lon0) * k * math.cos(math.radians(lat0)), (np.asarray(lat) - lat0) * k)


def features(osm, golf):
    """golf=tee|green elements: (osm id, ref or None, [(lat, lon)...])."""
    out = []
    for wid, (refs, tags) in osm["ways"].items():
        if tags.get("golf") == golf:
            out.append((f"way {wid}", tags.get("ref"), [osm["nodes"][r] for r in refs]))
    for nid, tags in osm["node_tags"].items():
        if tags.get("golf") == golf:
            out.append((f"node {nid}", tags.get("ref"), [osm["nodes"][nid]]))
    return out


def distance_to(point, shape):
    """Metres from a (lat, lon) to a polygon or point given as (lat, lon) vertices (0 inside the polygon)."""
    lat0, lon0 = point
    x, y = metres(lat0, lon0, [p[0] for p in shape], [p[1] for p in shape])
    if len(shape) == 1:
        return float(math.hypot(x[0], y[0]))
    inside = False
    best = math.inf
    for i in range(len(shape) - 1):
        x0, y0, x1, y1 = x[i], y[i], x[i + 1], y[i + 1]
        if (y0 > 0) != (y1 > 0) and x0 - y0 * (x1 - x0) / (y1 - y0) > 0:
            inside = not inside
        dx, dy = x1 - x0, y1 - y0
        t = max(0.0, min(1.0, -(x0 * dx + y0 * dy) / (dx * dx + dy * dy))) if dx or dy else 0.0
        best = min(best, math.hypot(x0 + t * dx, y0 + t * dy))
    return 0.0 if inside else best


def test_every_tee_and_green_with_a_ref_is_named_and_those_without_are_reported(imported, osm):
    places = imported.course.places
    for golf in ("tee", "green"):
        feats = features(osm, golf)
        with_ref = [f for f in feats if f[1]]
        named = [n for n in places if re.fullmatch(rf"{golf}-\d+[a-z]?(-[a-z]+)?", n)]
        assert len(named) == len(with_ref), (golf, named)
        assert {f"{golf}-{f[1]}" for f in with_ref} <= set(named)
        missing = {f[0] for f in feats if not f[1]}
        reported = {i.osm for i in imported.report.of_kind("no-ref") if i.text.startswith(golf)}
        assert reported == missing and missing
    # Several tees of one hole are told apart: hole 2 has three tee areas and a tee point.
    assert {"tee-2", "tee-2b", "tee-2c", "tee-2d"} <= set(places)
    assert imported.report.of_kind("no-clubhouse") and imported.report.of_kind("chargers-placed")


def test_every_named_tee_and_green_is_reachable_from_the_clubhouse(imported):
    course = imported.course
    pg = course.planning_grid()
    home = pg.cell_of("clubhouse")
    named = [n for n, p in course.places.items() if p.kind in ("tee", "green")]
    assert len(named) >= 20
    for name in named:
        assert pg.grid.connected(home, pg.cell_of(name)), name
        assert name not in pg.snapped, name  # drawn where the cart has room: the dispatcher does not move it
    report = check_course(course)
    assert not report.unreachable and not report.problems, report.text()


def test_routes_between_places_keep_to_the_cart_path(imported):
    course = imported.course
    planner = RoutePlanner(course)
    grid = planner.grid
    cheap = course.cost <= 1.25
    fractions = {}
    for a, b in [("clubhouse", "tee-5"), ("clubhouse", "green-7"), ("green-1", "tee-2"), ("green-3", "tee-4"),
                 ("green-8", "tee-9"), ("green-9", "clubhouse"), ("tee-7", "green-6")]:
        wp = planner.plan(grid.cell_of(a), grid.cell_of(b)).waypoints
        # Sample the drivable route every 0.25 m and ask what terrain each point is on.
        seg = np.diff(wp, axis=0)
        n = np.maximum(1, np.ceil(np.hypot(*seg.T) / 0.25)).astype(int)
        pts = np.concatenate([wp[i] + seg[i] * (np.arange(k) / k)[:, None] for i, k in enumerate(n)])
        rows, cols = course.xy_to_cell(pts[:, 0], pts[:, 1])
        fractions[(a, b)] = float(cheap[rows, cols].mean())
    assert min(fractions.values()) >= 0.9, fractions
    # Against the shortest line on the rough, the path is the longer way round but the one taken.
    route = planner.plan(grid.cell_of("clubhouse"), grid.cell_of("green-7"))
    line = math.dist(course.cell_to_xy(*grid.cell_of("clubhouse")), course.cell_to_xy(*grid.cell_of("green-7")))
    assert route.length_m > line


def test_the_georeference_round_trips_osm_coordinates_within_half_a_cell(imported, osm):
    course = imported.course
    half_diag = course.resolution_m * math.sqrt(2) / 2
    ll = np.array(list(osm["nodes"].values()))
    rows, cols = course.latlon_to_cell(ll[:, 0], ll[:, 1])
    inside = (rows >= 0) & (rows < course.rows) & (cols >= 0) & (cols < course.cols)
    assert inside.sum() > 1000
    lat, lon = course.cell_to_latlon(rows[inside], cols[inside])
    for (la, lo), (cla, clo) in zip(ll[inside], zip(lat, lon, strict=True), strict=True):
        dx, dy = metres(la, lo, cla, clo)
        assert math.hypot(dx, dy) <= half_diag + 1e-3
    # The terrain sits where OSM has it: the middle of every tee and green area is that class on the grid.
    ids = {t.name: t.id for t in course.terrains}
    for golf in ("tee", "green"):
        for osm_id, _ref, shape in features(osm, golf):
            if len(shape) == 1:
                continue
            pts = np.array(shape[:-1])
            r, c = course.latlon_to_cell(pts[:, 0].mean(), pts[:, 1].mean())
            assert course.terrain[r, c] == ids[golf], osm_id


def test_places_round_trip_to_the_osm_features_they_stand_for(imported, osm):
    course = imported.course
    half_diag = course.resolution_m * math.sqrt(2) / 2
    for name, place in course.places.items():
        m = re.fullmatch(r"(tee|green)-(\d+)[a-z]?(-[a-z]+)?", name)
        if not m:
            continue
        lat, lon = course.cell_to_latlon(*place.cell)
        osm_id = re.search(r"OSM ((?:way|node) \d+)", place.note).group(1)
        shape = next(s for i, ref, s in features(osm, m.group(1)) if i == osm_id)
        assert next(ref for i, ref, _s in features(osm, m.group(1)) if i == osm_id) == m.group(2)
        d = distance_to((lat, lon), shape)
        noted = float(re.search(r"(\d+) m from it", place.note).group(1))
        assert d <= STOP_RADIUS_M, name
        assert abs(d - noted) <= 0.5 + 2 * half_diag, (name, d, noted)
    # The clubhouse stands on the cart path's end node: back to its OSM coordinates within half a cell.
    club = course.places["clubhouse"]
    node = re.search(r"node (\d+)", club.note).group(1)
    lat, lon = course.cell_to_latlon(*club.cell)
    dx, dy = metres(*osm["nodes"][node], lat, lon)
    assert math.hypot(dx, dy) <= half_diag + 1e-3


def test_the_builtin_course_is_the_import_with_its_attribution(imported):
    shipped = load_course("crescent-hill")
    assert np.array_equal(shipped.terrain, imported.course.terrain)
    assert shipped.places == imported.course.places
    assert "OpenStreetMap contributors" in shipped.attribution and "ODbL" in shipped.attribution
    from planner.course import DATA_DIR

    assert "ODbL" in (DATA_DIR / "crescent-hill.attribution.txt").read_text()
