"""The OpenStreetMap importer on small OSM documents written here: every tag rule and every gap it reports."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import CourseError, load_course, save_course
from planner.check import check_course
from planner.errors import OsmImportError
from planner.geo import GeoReference
from planner.osm import ATTRIBUTION, import_osm, join_rings, load_places_arg, parse_width

BASE = GeoReference(47.0, 8.0)  # the documents are drawn in metres east/north of this point


class Doc:
    """An OSM XML document drawn in metres (x east, y north of BASE)."""

    def __init__(self):
        self.nodes: dict[int, tuple[float, float, dict]] = {}
        self.ways: list[tuple[int, list[int], dict]] = []
        self.relations: list[tuple[int, list[tuple[str, int, str]], dict]] = []
        self._next = 1

    def node(self, x: float, y: float, **tags) -> int:
        nid = self._next
        self._next += 1
        self.nodes[nid] = (x, y, tags)
        return nid

    def way(self, pts, closed: bool = False, wid: int | None = None, **tags) -> int:
        refs = [p if isinstance(p, int) else self.node(*p) for p in pts]
        if closed:
            refs.append(refs[0])
        wid = wid or 1000 + len(self.ways)
        self.ways.append((wid, refs, tags))
        return wid

    def rect(self, x0, y0, x1, y1, **tags) -> int:
        return self.way([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], closed=True, **tags)

    def relation(self, members, **tags) -> int:
        rid = 5000 + len(self.relations)
        self.relations.append((rid, members, tags))
        return rid

    def xml(self, drop_nodes=()) -> bytes:
        def tag_xml(tags):
            return "".join(f'<tag k="{k.replace("_colon_", ":")}" v="{v}"/>' for k, v in tags.items())

        out = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">',
               '<meta osm_base="2025-01-01T00:00:00Z"/>']
        for nid, (x, y, tags) in self.nodes.items():
            if nid in drop_nodes:
                continue
            lat, lon = BASE.to_latlon(x, y)
            out.append(f'<node id="{nid}" lat="{lat:.9f}" lon="{lon:.9f}">{tag_xml(tags)}</node>')
        for wid, refs, tags in self.ways:
            out.append(f'<way id="{wid}">' + "".join(f'<nd ref="{r}"/>' for r in refs) + tag_xml(tags) + "</way>")
        for rid, members, tags in self.relations:
            out.append(f'<relation id="{rid}">' + "".join(f'<member type="{t}" ref="{r}" role="{role}"/>'
                                                          for t, r, role in members) + tag_xml(tags) + "</relation>")
        out.append("</osm>")
        return "\n".join(out).encode()


def course_doc() -> Doc:
    """A 200 x 120 m course area with a straight cart path along y = 60 and a tee and green of hole 1 beside it."""
    d = Doc()
    d.rect(0, 0, 200, 120, leisure="golf_course", name="Test Links")
    d.way([(10, 60), (190, 60)], golf="cartpath", highway="path", golf_cart="yes")
    d.rect(20, 66, 30, 74, golf="tee", ref="1")
    d.rect(170, 66, 184, 78, golf="green", ref="1")
    return d


def terrain_at(course, x, y) -> str:
    r, c = course.xy_to_cell(*result_xy(course, x, y))
    return next(t.name for t in course.terrains if t.id == course.terrain[r, c])


def result_xy(course, x, y):
    """Document metres (east/north of BASE) -> course metres (the course's own origin and plane)."""
    return course.latlon_to_xy(*BASE.to_latlon(x, y))


def test_a_simple_course_imports_with_terrain_places_georeference_and_attribution(tmp_path):
    res = import_osm(course_doc().xml())
    c = res.course
    assert c.name == "test-links" and c.georef.rotation_deg == 0.0
    assert 200 <= c.width_m <= 225 and 120 <= c.height_m <= 145  # the area plus the margin
    assert terrain_at(c, 100, 60) == "cart_path" and terrain_at(c, 100, 90) == "rough"
    assert terrain_at(c, 25, 70) == "tee" and terrain_at(c, 177, 72) == "green"
    assert terrain_at(c, -5, 60) == "out_of_bounds"  # outside the course area
    tee = c.places["tee-1"]
    assert c.terrain_named("cart_path").id == c.terrain[tee.cell] and "way" in tee.note
    x, y = c.cell_to_xy(*tee.cell)
    tx, ty = result_xy(c, 25, 62)
    assert math.hypot(x - tx, y - ty) < 6  # on the path beside the tee
    assert {"tee-1", "green-1", "clubhouse", "charger-1"} <= set(c.places)
    assert c.attribution.startswith(ATTRIBUTION)
    save_course(c, tmp_path / "t.toml")
    back = load_course(tmp_path / "t.toml")
    assert back.places == c.places and np.array_equal(back.terrain, c.terrain)
    assert back.attribution == c.attribution
    assert "OpenStreetMap" in (tmp_path / "t.attribution.txt").read_text()


def test_multipolygon_inner_ring_is_a_hole_and_split_outer_ways_are_joined():
    d = course_doc()
    a = d.node(60, 80)
    b = d.node(140, 80)
    # The outer ring of a lake in two ways, the inner ring an island.
    w1 = d.way([a, (60, 110), (140, 110), b])
    w2 = d.way([b, (100, 85), a])
    island = d.rect(90, 92, 110, 102)
    d.relation([("way", w1, "outer"), ("way", w2, "outer"), ("way", island, "inner")], type="multipolygon",
               natural="water")
    c = import_osm(d.xml()).course
    assert terrain_at(c, 75, 100) == "water"
    assert terrain_at(c, 100, 97) == "rough"  # the island is a hole in the water
    assert terrain_at(c, 100, 115) == "rough"  # outside the lake


def test_a_way_with_a_missing_node_is_drawn_from_the_nodes_present_and_reported():
    d = course_doc()
    gone = d.node(100, 30)
    wid = d.way([(40, 30), gone, (60, 30), (150, 30)], golf="cartpath")
    res = import_osm(d.xml(drop_nodes={gone}))
    issues = res.report.of_kind("missing-node")
    assert [i.osm for i in issues] == [f"way {wid}"] and "1 of 4 nodes" in issues[0].text
    assert terrain_at(res.course, 100, 30) == "cart_path"  # between the nodes that are there


def test_a_tee_without_ref_is_drawn_reported_and_not_named():
    d = course_doc()
    wid = d.rect(60, 66, 70, 74, golf="tee")
    res = import_osm(d.xml())
    issue = next(i for i in res.report.of_kind("no-ref"))
    assert issue.osm == f"way {wid}" and issue.where is not None
    lat, lon = issue.where
    x, y = BASE.from_latlon(lat, lon)
    assert 60 <= x <= 70 and 66 <= y <= 74
    assert terrain_at(res.course, 65, 70) == "tee"
    assert sorted(n for n in res.course.places if n.startswith("tee")) == ["tee-1"]


def test_two_tees_of_one_hole_are_told_apart_the_back_tee_first():
    d = course_doc()
    front = d.rect(60, 66, 70, 74, golf="tee", ref="1")
    red = d.rect(100, 66, 108, 72, golf="tee", ref="1", tee="red")
    res = import_osm(d.xml())
    places = res.course.places
    assert {"tee-1", "tee-1b", "tee-1-red"} <= set(places)
    assert "way 1002" in places["tee-1"].note  # the tee farthest from green 1 (x 20-30) is tee-1
    assert f"way {front}" in places["tee-1b"].note and f"way {red}" in places["tee-1-red"].note
    xs = [res.course.cell_to_xy(*places[n].cell)[0] for n in ("tee-1", "tee-1b", "tee-1-red")]
    assert xs[0] < xs[1] < xs[2]


def test_a_path_crosses_water_only_on_a_bridge():
    def doc(bridge: bool) -> bytes:
        d = Doc()
        d.rect(0, 0, 200, 120, leisure="golf_course")
        d.rect(90, 0, 110, 120, natural="water")  # a river across the whole course
        west, east = d.node(20, 60), d.node(180, 60)
        b0, b1 = d.node(85, 60), d.node(115, 60)
        d.way([west, b0], golf="cartpath")
        d.way([b0, b1], golf="cartpath", **({"bridge": "yes", "layer": "1"} if bridge else {}))
        d.way([b1, east], golf="cartpath")
        d.rect(20, 66, 30, 74, golf="tee", ref="1")
        d.rect(170, 66, 184, 78, golf="green", ref="1")
        return d.xml()

    ok = import_osm(doc(True))
    c = ok.course
    assert terrain_at(c, 100, 60) == "bridge" and terrain_at(c, 100, 80) == "water"
    assert not ok.report.of_kind("blocked-path")
    pg = c.planning_grid()
    assert pg.grid.connected(pg.cell_of("tee-1"), pg.cell_of("green-1"))
    bad = import_osm(doc(False))
    assert terrain_at(bad.course, 100, 60) == "water"
    issue = bad.report.of_kind("blocked-path")[0]
    assert "water" in issue.text and "bridge" in issue.text
    report = check_course(bad.course)
    far = [n for n in report.unreachable if n in ("tee-1", "green-1")]
    assert len(far) == 1, report.text()
    gap = report.unreachable[far[0]]
    assert "water" in gap.blocked_by and 18 <= gap.width_m <= 26


def test_clubhouse_parking_and_chargers_from_the_data():
    d = course_doc()
    d.rect(40, 40, 60, 52, building="clubhouse")
    d.rect(70, 36, 110, 54, amenity="parking")
    d.node(80, 50, amenity="charging_station")
    d.way([(50, 52), (50, 60)], highway="service")
    res = import_osm(d.xml())
    p = res.course.places
    assert p["clubhouse"].kind == "clubhouse" and "guessed" not in p["clubhouse"].note
    assert p["parking"].kind == "parking" and terrain_at(res.course, 90, 45) == "parking"
    assert [n for n in p if p[n].kind == "charger"] == ["charger-1"]
    assert not res.report.of_kind("chargers-placed") and not res.report.of_kind("no-clubhouse")


def test_no_clubhouse_is_guessed_at_the_cart_path_end_and_chargers_are_placed_beside_it():
    d = course_doc()
    d.way([(10, 60), (10, 5)], highway="service")  # the path's west end meets a service road
    res = import_osm(d.xml(), chargers=3)
    c = res.course
    club = c.places["clubhouse"]
    assert "guessed" in club.note and res.report.of_kind("no-clubhouse")
    cx, cy = c.cell_to_xy(*club.cell)
    ex, ey = result_xy(c, 10, 60)
    assert math.hypot(cx - ex, cy - ey) < 2
    chargers = [p for p in c.places.values() if p.kind == "charger"]
    assert len(chargers) == 3 and res.report.of_kind("chargers-placed")
    pg = c.planning_grid()
    for a in chargers:
        assert c.terrain[a.cell] == c.terrain_named("charger").id
        assert pg.grid.connected(pg.cell_of(a.name), pg.cell_of("clubhouse"))
        for b in chargers:
            if a is not b:
                assert math.dist(a.cell, b.cell) * c.resolution_m >= 8.0
        # Off the drivable network: a cart charging there stands in nobody's way.
        path = np.argwhere(c.terrain == c.terrain_named("cart_path").id)
        assert np.min(np.hypot(*(path - np.array(a.cell)).T)) * c.resolution_m >= 4.0
    none = import_osm(d.xml(), chargers=0)
    assert not [p for p in none.course.places.values() if p.kind == "charger"]
    assert none.report.of_kind("no-charger")
    assert check_course(none.course).problems


def test_hole_lines_number_tees_and_greens_and_places_can_be_given_by_hand():
    d = course_doc()
    d.rect(60, 66, 70, 74, golf="tee")
    d.rect(120, 66, 130, 74, golf="green")
    d.way([(65, 70), (125, 70)], golf="hole", ref="2", par="3")
    lat, lon = BASE.to_latlon(100, 61)
    res = import_osm(d.xml(), places=load_places_arg([f"halfway-hut={lat},{lon}"]))
    assert {"tee-2", "green-2", "halfway-hut"} <= set(res.course.places)
    assert not res.report.of_kind("no-ref")
    assert "given by hand" in res.course.places["halfway-hut"].note


def test_unknown_tags_and_features_outside_are_reported_not_drawn():
    d = course_doc()
    d.rect(100, 90, 104, 94, man_made="tower")
    d.way([(40, 100), (80, 100)], highway="footway")
    d.node(177, 72, golf="pin")
    d.rect(300, 300, 320, 320, building="yes")  # far outside the course area
    res = import_osm(d.xml())
    texts = [i.text for i in res.report.of_kind("unknown-tag")]
    assert any("man_made=tower" in t for t in texts) and any("highway=footway" in t for t in texts)
    assert any("golf=pin" in t for t in texts)
    assert res.report.used["ways outside the course area (ignored)"] == 1
    assert terrain_at(res.course, 60, 100) == "rough"
    text = res.report.text()
    assert "man_made=tower" in text and "tee-1" in text


def test_resolution_and_the_outside_class():
    fine = import_osm(course_doc().xml(), resolution_m=0.5)
    coarse = import_osm(course_doc().xml(), resolution_m=1.0)
    assert fine.course.rows == pytest.approx(2 * coarse.course.rows, abs=2)
    assert terrain_at(fine.course, 25, 70) == "tee"
    keep = import_osm(course_doc().xml(), outside="rough")
    assert terrain_at(keep.course, -5, 60) == "rough"


def test_no_course_area_takes_the_bounds():
    d = Doc()
    d.way([(10, 60), (190, 60)], golf="cartpath")
    d.rect(20, 66, 30, 74, golf="tee", ref="1")
    (s, w), (n, e) = BASE.to_latlon(0, 0), BASE.to_latlon(200, 120)
    xml = d.xml().replace(b'<meta', f'<bounds minlat="{s}" minlon="{w}" maxlat="{n}" maxlon="{e}"/><meta'.encode())
    res = import_osm(xml)
    assert res.report.of_kind("no-course-area") and "tee-1" in res.course.places


@pytest.mark.parametrize(("doc", "what"), [
    (b"", "not an OSM XML file"),
    (b"<osm version='0.6'><node id='1' lat='x' lon='2'/>", "not valid XML"),
    (b"<gpx></gpx>", "not <osm>"),
    (b"<osm version='0.6'></osm>", "no nodes"),
    (b"<osm version='0.6'><node id='1' lat='47' lon='8'/></osm>", "no leisure=golf_course"),
])
def test_unusable_documents_raise_a_clear_error(doc, what):
    with pytest.raises(OsmImportError, match=what):
        import_osm(doc)


def test_a_course_with_no_room_for_a_cart_is_unusable():
    d = Doc()
    d.rect(0, 0, 40, 30, leisure="golf_course")
    d.rect(-5, -5, 45, 35, natural="water")
    with pytest.raises(OsmImportError, match="room for a cart"):
        import_osm(d.xml())


def test_bad_arguments_and_helpers():
    with pytest.raises(OsmImportError, match="resolution"):
        import_osm(course_doc().xml(), resolution_m=0)
    with pytest.raises(OsmImportError, match="outside class"):
        import_osm(course_doc().xml(), outside="lava")
    with pytest.raises(CourseError, match="NAME=LAT,LON"):
        load_places_arg(["clubhouse=47.0"])
    assert parse_width("3") == 3.0 and parse_width("10 ft") == pytest.approx(3.048)
    assert parse_width("2,5 m") == 2.5 and parse_width("wide") is None
    rings, open_ = join_rings([[1, 2, 3], [3, 4, 1], [7, 8]])
    assert rings == [[1, 2, 3, 4, 1]] and open_ == [[7, 8]]
