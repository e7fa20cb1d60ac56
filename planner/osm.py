"""Import a golf course from OpenStreetMap (OSM XML 0.6) as a fairway course: terrain grid, georeference, places.

    result = import_osm("crescent-hill.osm", resolution_m=1.0, course_name="crescent-hill")
    save_course(result.course, "out/crescent-hill.toml")
    print(result.report.text())            # everything the importer could not use, and what it guessed

Pure: the standard library's ``xml.etree`` reads the file, numpy and scipy draw and measure; nothing networked.

What becomes what (tags as the OSM wiki's golf mapping uses them; docs/courses.md has the full guide):

- the course area: ``leisure=golf_course`` (way or multipolygon; the largest one when there are several). Cells
  outside it get the ``outside`` class (``out_of_bounds``, impassable, unless told otherwise);
- areas (closed ways and multipolygons, inner rings are holes), painted in this order so the later wins:
  rough (``golf=rough``, ``landuse=grass``...), fairway (``golf=fairway|driving_range``), trees
  (``natural=wood|scrub``, ``landuse=forest``), bunker (``golf=bunker``, ``natural=sand``), water
  (``natural=water``, ``golf=water_hazard|lateral_water_hazard``, ``water=*``...), parking (``amenity=parking``),
  tee, green, building (``building=*``), out of bounds (``golf=out_of_bounds``). Unmapped ground inside the course
  is rough;
- lines: water (``waterway=stream|ditch|drain|river|canal``), tree rows, barriers (``barrier=fence|wall|hedge``...),
  then the drivable network on top: ``golf=cartpath``, ``highway=service`` and any ``highway=*`` with
  ``golf_cart=yes|designated|permissive`` (``golf_cart=no`` is respected), ``width`` metres wide (default
  ``path_width_m`` for paths, ``road_width_m`` for service roads). A drivable line does not cross water or a
  building unless it is tagged ``bridge=*`` (then it is a bridge);
- nodes: ``natural=tree`` (a 2 m trunk-and-crown disk), ``golf=tee`` points;
- places (on the drivable network beside the feature they stand for, see :func:`import_osm`): ``tee-N`` and
  ``green-N`` from ``ref`` (or the ``golf=hole`` line that starts or ends there); several tees of one hole are
  ``tee-N`` (the one farthest from the green), then ``tee-N-<colour>`` (``tee=*``/``colour=*``) or ``tee-Nb``,
  ``tee-Nc``...; ``clubhouse``; ``parking``; ``charger-N`` (``amenity=charging_station``, or placed by the importer
  beside the clubhouse when the data has none).

Frames: the course plane is the local tangent plane at the bottom-left corner of the grid (planner.geo: exact ECEF
conversions), grid up = true north (``rotation_deg`` 0). Course metres: x east, y north from that corner.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import numpy as np
from scipy import ndimage

from .course import Course, Place, Terrain
from .errors import CourseError, OsmImportError
from .footprint import CART_HALF_WIDTH_M, CART_MARGIN_M, inflate
from .generator import DEFAULT_TERRAINS
from .geo import GeoReference
from .raster import Canvas

INF = math.inf
OSM_TERRAINS = (*DEFAULT_TERRAINS, Terrain(13, "barrier", (120, 70, 150), INF))
"""The terrain table of imported courses: the built-in course's classes plus ``barrier`` (fences, walls)."""
T = {t.name: t.id for t in OSM_TERRAINS}
DRIVE_MAX_COST = 1.25  # terrain classes this cheap are where carts drive (cart path, bridge, parking, charger)

ATTRIBUTION = ("Map data © OpenStreetMap contributors, available under the Open Database License (ODbL 1.0): "
               "https://www.openstreetmap.org/copyright. This course map is derived from it and is licensed under "
               "the ODbL 1.0 too.")

STOP_RADIUS_M = 60.0  # a tee or green place goes on the drivable network if it passes this close
CHARGER_SPACING_M = 8.0  # chargers the importer places are this far apart (fleet-cart parks carts 8 m apart)
CHARGER_OFF_PATH_M = (4.0, 25.0)  # ... and this far from the drivable network, so a charging cart blocks no one
CHARGER_ROOM_M = 2.5  # ... with this much room to impassable ground
CHARGER_SEARCH_M = 200.0  # ... within this distance of the clubhouse
TREE_RADIUS_M = 2.0
MIN_AREA_M2 = 100.0  # places go only where a connected area with room for the cart is at least this big

ROUGH_TAGS = {("golf", "rough"), ("landuse", "grass"), ("landuse", "meadow"), ("natural", "grassland"),
              ("natural", "heath"), ("leisure", "park"), ("landuse", "recreation_ground")}
WATER_AREA_TAGS = {("natural", "water"), ("golf", "water_hazard"), ("golf", "lateral_water_hazard"),
                   ("landuse", "reservoir"), ("landuse", "basin"), ("waterway", "riverbank"), ("natural", "wetland")}
TREE_AREA_TAGS = {("natural", "wood"), ("natural", "scrub"), ("landuse", "forest")}
BUNKER_TAGS = {("golf", "bunker"), ("natural", "sand")}
PAINT_ORDER = ("rough", "fairway", "trees", "bunker", "water", "parking", "tee", "green", "building",
               "out_of_bounds")
WATER_LINES = {"stream", "ditch", "drain", "river", "canal"}
BARRIERS = {"fence", "wall", "hedge", "retaining_wall", "guard_rail", "city_wall", "jersey_barrier"}
CART_OK = {"yes", "designated", "permissive"}
WALK_ONLY = {"footway", "path", "cycleway", "steps", "pedestrian", "bridleway", "track"}
PRIMARY_KEYS = ("golf", "highway", "building", "landuse", "natural", "leisure", "amenity", "barrier", "waterway",
                "man_made", "railway", "power", "tourism", "shop", "sport", "area:highway", "surface")
GOLF_USED = {"tee", "green", "fairway", "rough", "bunker", "water_hazard", "lateral_water_hazard", "cartpath",
             "hole", "clubhouse", "driving_range", "out_of_bounds"}


# --- the report ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Issue:
    """One thing the importer could not use, or had to guess. ``kind`` is a short code (``missing-node``,
    ``no-ref``, ``unknown-tag``...), ``text`` says what happened and what to do, ``osm`` names the element
    (``"way 123"``), ``where`` is WGS84 (lat, lon) degrees when known."""

    kind: str
    text: str
    osm: str = ""
    where: tuple[float, float] | None = None

    def line(self) -> str:
        at = f" at {self.where[0]:.6f}, {self.where[1]:.6f}" if self.where else ""
        return f"[{self.kind}] {self.osm + ': ' if self.osm else ''}{self.text}{at}"


@dataclass
class ImportReport:
    """What an import used (``used``: feature counts by class) and everything it could not use (``issues``)."""

    source: str
    used: Counter = field(default_factory=Counter)
    issues: list[Issue] = field(default_factory=list)
    places: dict[str, str] = field(default_factory=dict)  # place name -> how it was placed

    def add(self, kind: str, text: str, osm: str = "", where: tuple[float, float] | None = None) -> None:
        self.issues.append(Issue(kind, text, osm, where))

    def of_kind(self, kind: str) -> list[Issue]:
        return [i for i in self.issues if i.kind == kind]

    def text(self) -> str:
        out = [f"import of {self.source}"]
        out.append("used: " + (", ".join(f"{n} {k}" for k, n in sorted(self.used.items())) or "nothing"))
        out.append(f"places ({len(self.places)}):")
        out += [f"  {name}: {how}" for name, how in self.places.items()]
        out.append(f"not used or guessed ({len(self.issues)}):" if self.issues else "nothing left unused")
        out += [f"  {i.line()}" for i in self.issues]
        return "\n".join(out)


@dataclass
class ImportResult:
    course: Course
    report: ImportReport


# --- reading OSM XML -------------------------------------------------------------------------------------------
@dataclass
class Way:
    id: int
    refs: list[int]
    tags: dict[str, str]

    @property
    def closed(self) -> bool:
        return len(self.refs) >= 4 and self.refs[0] == self.refs[-1]


@dataclass
class Relation:
    id: int
    members: list[tuple[str, int, str]]  # (type, ref, role)
    tags: dict[str, str]


@dataclass
class OsmData:
    """An OSM XML document: nodes (id -> (lat, lon) degrees), tags of tagged nodes, ways, relations, <bounds>."""

    nodes: dict[int, tuple[float, float]] = field(default_factory=dict)
    node_tags: dict[int, dict[str, str]] = field(default_factory=dict)
    ways: dict[int, Way] = field(default_factory=dict)
    relations: dict[int, Relation] = field(default_factory=dict)
    bounds: tuple[float, float, float, float] | None = None  # minlat, minlon, maxlat, maxlon
    base: str = ""  # <meta osm_base>: when the data was taken


def _tags(elem) -> dict[str, str]:
    return {t.get("k", ""): t.get("v", "") for t in elem.findall("tag")}


def parse_osm(source: str | FsPath | bytes, report: ImportReport | None = None) -> OsmData:
    """Read OSM XML 0.6 from a path (or the document itself as bytes). Raises OsmImportError when it cannot be
    read at all; elements it cannot use (a node without a valid position) go to ``report``."""
    report = report if report is not None else ImportReport(str(source))
    if isinstance(source, bytes):
        raw, where = source, "<document>"
    else:
        where = str(source)
        try:
            raw = FsPath(source).read_bytes()
        except OSError as exc:
            raise OsmImportError(f"{where}: cannot read: {exc.strerror or exc}") from None
    head = raw[:64].lstrip()
    if head[:1] != b"<":
        hint = (" (it looks like OSM PBF: convert it with `osmium cat FILE.osm.pbf -o FILE.osm`)"
                if b"OSMHeader" in raw[:64] else "")
        raise OsmImportError(f"{where}: not an OSM XML file{hint}")
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as exc:
        raise OsmImportError(f"{where}: not valid XML ({exc}); export OSM XML from openstreetmap.org or Overpass "
                             "(`out body; >; out skel qt;`)") from None
    if root.tag != "osm":
        raise OsmImportError(f"{where}: the root element is <{root.tag}>, not <osm>: not an OSM XML file")
    data = OsmData()
    b = root.find("bounds")
    if b is not None:
        try:
            data.bounds = tuple(float(b.get(k)) for k in ("minlat", "minlon", "maxlat", "maxlon"))
        except (TypeError, ValueError):
            report.add("bad-bounds", "the <bounds> element has no valid numbers: ignored")
    meta = root.find("meta")
    data.base = meta.get("osm_base", "") if meta is not None else ""
    bad_nodes = 0
    for elem in root:
        if elem.get("action") == "delete" or elem.get("visible") == "false":
            continue
        try:
            eid = int(elem.get("id", ""))
        except ValueError:
            if elem.tag in ("node", "way", "relation"):
                report.add("bad-id", f"a <{elem.tag}> without a numeric id: ignored")
            continue
        if elem.tag == "node":
            try:
                lat, lon = float(elem.get("lat", "")), float(elem.get("lon", ""))
                if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                    raise ValueError
            except ValueError:
                bad_nodes += 1
                report.add("bad-node", "no valid lat/lon: ignored (the ways using it miss a node)", f"node {eid}")
                continue
            data.nodes[eid] = (lat, lon)
            tags = _tags(elem)
            if tags:
                data.node_tags[eid] = tags
        elif elem.tag == "way":
            refs = []
            for nd in elem.findall("nd"):
                try:
                    refs.append(int(nd.get("ref", "")))
                except ValueError:
                    refs.append(-1)
            data.ways[eid] = Way(eid, refs, _tags(elem))
        elif elem.tag == "relation":
            members = []
            for m in elem.findall("member"):
                try:
                    members.append((m.get("type", ""), int(m.get("ref", "")), m.get("role", "")))
                except ValueError:
                    continue
            data.relations[eid] = Relation(eid, members, _tags(elem))
    if not data.nodes:
        raise OsmImportError(f"{where}: the file holds no nodes with a position: nothing to import")
    return data


# --- classification ----------------------------------------------------------------------------------------------
def area_class(tags: dict[str, str]) -> str | None:
    """The terrain class an area with these tags paints, or None (not an area fairway draws)."""
    golf = tags.get("golf")
    if golf in ("tee", "green", "fairway", "bunker", "rough", "driving_range", "out_of_bounds", "clubhouse",
                "water_hazard", "lateral_water_hazard"):
        return {"driving_range": "fairway", "clubhouse": "building", "water_hazard": "water",
                "lateral_water_hazard": "water"}.get(golf, golf)
    if tags.get("building", "no") != "no":
        return "building"
    items = set(tags.items())
    if items & WATER_AREA_TAGS or "water" in tags:
        return "water"
    if tags.get("amenity") == "parking":
        return "parking"
    if items & BUNKER_TAGS:
        return "bunker"
    if items & TREE_AREA_TAGS:
        return "trees"
    if items & ROUGH_TAGS:
        return "rough"
    return None


def drivable(tags: dict[str, str]) -> bool:
    """Whether a line with these tags is part of the cart network (see the module doc)."""
    if tags.get("golf_cart") == "no":
        return False
    if tags.get("golf") == "cartpath":
        return True
    if "highway" not in tags:
        return False
    return tags["highway"] == "service" or tags.get("golf_cart") in CART_OK


def parse_width(value: str) -> float | None:
    """A ``width`` tag in metres ("3", "3.5 m", "10 ft", "10'"), or None when it is not a width."""
    m = re.fullmatch(r"\s*([0-9]+(?:[.,][0-9]+)?)\s*(m|metres?|meters?|ft|feet|')?\s*", value or "")
    if not m:
        return None
    v = float(m.group(1).replace(",", "."))
    if m.group(2) in ("ft", "feet", "'"):
        v *= 0.3048
    return v if 0 < v < 100 else None


def _describe(tags: dict[str, str]) -> str:
    keys = [k for k in ("golf", "leisure", "building", "highway", "natural", "amenity", "barrier", "waterway",
                        "landuse") if k in tags]
    text = ", ".join(f"{k}={tags[k]}" for k in keys[:2])
    if "ref" in tags:
        text += f", ref={tags['ref']}"
    if "name" in tags:
        text += f", '{tags['name']}'"
    return text or "untagged"


def _primary(tags: dict[str, str]) -> str:
    for k in PRIMARY_KEYS:
        if k in tags:
            return f"{k}={tags[k]}"
    return "untagged" if not tags else f"{next(iter(tags))}={next(iter(tags.values()))}"


def _unused_hint(tag: str) -> str:
    key, _, value = tag.partition("=")
    if key == "highway" and value in WALK_ONLY:
        return "not for carts; tag golf_cart=yes where carts may drive on it"
    if key == "highway":
        return "a road carts may not use; tag golf_cart=yes if they do"
    if tag == "untagged":
        return "a way with no tags and in no relation"
    return "not a tag fairway draws"


def join_rings(chains: list[list[int]]) -> tuple[list[list[int]], list[list[int]]]:
    """Join ways (node-id lists) end to end into closed rings. Returns (rings, chains that do not close)."""
    todo = [list(c) for c in chains if len(c) >= 2]
    rings, open_ = [], []
    while todo:
        cur = todo.pop(0)
        while cur[0] != cur[-1]:
            for i, c in enumerate(todo):
                if c[0] == cur[-1]:
                    cur += c[1:]
                elif c[-1] == cur[-1]:
                    cur += c[::-1][1:]
                elif c[-1] == cur[0]:
                    cur = c + cur[1:]
                elif c[0] == cur[0]:
                    cur = c[::-1] + cur[1:]
                else:
                    continue
                del todo[i]
                break
            else:
                break
        (rings if cur[0] == cur[-1] and len(cur) >= 4 else open_).append(cur)
    return rings, open_


# --- the importer ---------------------------------------------------------------------------------------------
@dataclass
class _Area:
    osm: str
    tags: dict[str, str]
    cls: str
    outers: list[np.ndarray]  # rings in course metres
    inners: list[np.ndarray]
    cells: tuple[np.ndarray, np.ndarray] | None = None  # (rows, cols) of the cells inside, once drawn


@dataclass
class _Feature:
    """A tee, green, clubhouse, parking or charger: cells it covers and where it is."""

    osm: str
    tags: dict[str, str]
    cells: tuple[np.ndarray, np.ndarray]
    latlon: tuple[float, float]
    xy: tuple[float, float]


class _Importer:
    def __init__(self, data: OsmData, report: ImportReport, resolution_m: float, outside: str, margin_m: float,
                 path_width_m: float, road_width_m: float):
        self.data = data
        self.report = report
        self.res = resolution_m
        self.outside = outside
        self.margin_m = margin_m
        self.path_width_m = path_width_m
        self.road_width_m = road_width_m
        members = [m for r in data.relations.values() for m in r.members if m[0] == "way"]
        self.member_ways = {ref for _t, ref, _role in members}

    # --- frames ----------------------------------------------------------------------------------------------
    def set_frame(self, rings_latlon: list[np.ndarray]) -> None:
        """Grid = bounding box of the course area (in the tangent plane at its corner) plus the margin."""
        lat = np.concatenate([r[:, 0] for r in rings_latlon])
        lon = np.concatenate([r[:, 1] for r in rings_latlon])
        guess = GeoReference(float(lat.min()), float(lon.min()))
        for _ in range(2):  # the corner's own tangent plane turns by micro-radians from the guess's: redo once
            x, y = guess.from_latlon(lat, lon)
            corner = guess.to_latlon(float(x.min()) - self.margin_m, float(y.min()) - self.margin_m)
            guess = GeoReference(*corner)
        self.georef = guess
        x, y = guess.from_latlon(lat, lon)
        self.cols = int(math.ceil((float(x.max()) + self.margin_m) / self.res))
        self.rows = int(math.ceil((float(y.max()) + self.margin_m) / self.res))
        if self.rows * self.cols > 40_000_000:
            raise OsmImportError(f"the course area is {self.cols * self.res:.0f} x {self.rows * self.res:.0f} m: "
                                 f"{self.rows * self.cols:,} cells at {self.res} m is too many; use a coarser "
                                 "--resolution")
        ids = np.fromiter(self.data.nodes.keys(), dtype=np.int64, count=len(self.data.nodes))
        ll = np.array(list(self.data.nodes.values()), dtype=float).reshape(-1, 2)
        nx, ny = guess.from_latlon(ll[:, 0], ll[:, 1])
        self.xy = {int(i): (float(a), float(b)) for i, a, b in zip(ids, np.atleast_1d(nx), np.atleast_1d(ny),
                                                                   strict=True)}
        self.canvas = Canvas(self.rows, self.cols, T["rough"], self.res)

    def inside_grid(self, pts: np.ndarray) -> bool:
        return bool(np.any((pts[:, 0] >= 0) & (pts[:, 0] <= self.cols * self.res)
                           & (pts[:, 1] >= 0) & (pts[:, 1] <= self.rows * self.res)))

    def points(self, refs: list[int]) -> np.ndarray:
        return np.array([self.xy[r] for r in refs if r in self.xy], dtype=float).reshape(-1, 2)

    def latlon_of(self, x: float, y: float) -> tuple[float, float]:
        lat, lon = self.georef.to_latlon(x, y)
        return (round(lat, 7), round(lon, 7))

    def cell_latlon(self, cell) -> tuple[float, float]:
        return self.latlon_of((cell[1] + 0.5) * self.res, (self.rows - cell[0] - 0.5) * self.res)

    # --- the course area -------------------------------------------------------------------------------------
    def course_area(self) -> tuple[list[np.ndarray], list[np.ndarray], dict[str, str], str]:
        """The course area: outer and inner rings as (N, 2) arrays of WGS84 (lat, lon), its tags and what it is
        ("way 1", "relation 2", or "bounds" when the extract maps no course area)."""
        cands = []
        for w in self.data.ways.values():
            if w.tags.get("leisure") != "golf_course":
                continue
            if w.closed and all(r in self.data.nodes for r in w.refs):
                cands.append(([w.refs], [], w.tags, f"way {w.id}"))
            else:
                self.report.add("open-area", "tagged leisure=golf_course but not a closed ring of nodes in the file: "
                                "not used as the course area", f"way {w.id}")
        for r in self.data.relations.values():
            if r.tags.get("leisure") == "golf_course" and r.tags.get("type") in ("multipolygon", "boundary"):
                outers, inners = self.relation_rings(r)
                if outers:
                    cands.append((outers, inners, r.tags, f"relation {r.id}"))

        def latlon(rings):
            return [np.array([self.data.nodes[n] for n in ring], dtype=float) for ring in rings]

        def area(c):  # shoelace in degrees: enough to rank courses by size
            return sum(abs(float(np.sum(ll[:-1, 0] * ll[1:, 1] - ll[1:, 0] * ll[:-1, 1]))) for ll in latlon(c[0]))

        if cands:
            cands.sort(key=area, reverse=True)
            for other in cands[1:]:
                self.report.add("other-course", f"a second golf course ({_describe(other[2])}) in the extract: "
                                f"not imported (the largest, {cands[0][3]}, is)", other[3])
            outers, inners, tags, osm = cands[0]
            return latlon(outers), latlon(inners), tags, osm
        if self.data.bounds is None:
            raise OsmImportError(f"{self.report.source}: no leisure=golf_course area and no <bounds>: cannot tell "
                                 "where the course is; map the course boundary (leisure=golf_course)")
        self.report.add("no-course-area", "no leisure=golf_course area: the whole extract (its <bounds>) is taken as "
                        "the course; draw the course boundary in OSM")
        s, w, n, e = self.data.bounds
        return [np.array([(s, w), (s, e), (n, e), (n, w), (s, w)])], [], {}, "bounds"

    def relation_rings(self, rel: Relation) -> tuple[list[list[int]], list[list[int]]]:
        outer, inner = [], []
        for typ, ref, role in rel.members:
            if typ != "way":
                continue
            way = self.data.ways.get(ref)
            if way is None:
                self.report.add("missing-member", f"member way {ref} ({role or 'outer'}) is not in the file",
                                f"relation {rel.id}")
                continue
            refs = [n for n in way.refs if n in self.data.nodes]
            if len(refs) < len(way.refs):
                self.report.add("missing-node", f"member way {ref}: {len(way.refs) - len(refs)} of {len(way.refs)} "
                                "nodes are not in the file; the ring is drawn from the nodes present",
                                f"relation {rel.id}")
            (inner if role == "inner" else outer).append(refs)
        outers, open_o = join_rings(outer)
        inners, open_i = join_rings(inner)
        for chain in open_o + open_i:
            self.report.add("open-ring", f"a ring of {len(chain)} nodes does not close (members missing?): not drawn",
                            f"relation {rel.id}")
        return outers, inners

    # --- drawing -----------------------------------------------------------------------------------------------
    def set_area(self, outers: list[np.ndarray], inners: list[np.ndarray]) -> None:
        """The course area (rings of WGS84 (lat, lon)) as a mask over the grid: what is drawn and reported."""
        def metres(rings):
            return [np.column_stack(self.georef.from_latlon(r[:, 0], r[:, 1])) for r in rings]

        self.area = self.canvas.polygon_mask(metres(outers), metres(inners))
        if self.outside == "keep":
            self.area[:] = True

    def line_in_area(self, pts: np.ndarray) -> bool:
        """Whether a polyline (course metres) touches the course area."""
        rows = self.rows - 1 - np.floor(pts[:, 1] / self.res).astype(int)
        cols = np.floor(pts[:, 0] / self.res).astype(int)
        ok = (rows >= 0) & (rows < self.rows) & (cols >= 0) & (cols < self.cols)
        if self.area[rows[ok], cols[ok]].any():
            return True
        return bool((self.canvas.polyline_mask(pts, self.res) & self.area).any())

    def collect(self) -> tuple[list[_Area], list[tuple[Way, str]]]:
        """Areas and lines in the course area to draw; what it holds that fairway does not draw goes to the
        report (features wholly outside the course area are only counted)."""
        areas: list[_Area] = []
        lines: list[tuple[Way, str]] = []
        unused: Counter = Counter()
        outside = cut = 0

        def add_area(a: _Area) -> bool:
            mask = self.canvas.polygon_mask(a.outers, a.inners)
            if not (mask & self.area).any():
                return False
            a.cells = np.nonzero(mask)
            areas.append(a)
            return True

        for rel in self.data.relations.values():
            if rel.tags.get("type") not in ("multipolygon", "boundary") or rel.tags.get("leisure") == "golf_course":
                continue
            cls = area_class(rel.tags)
            if cls is None:
                continue
            outers, inners = self.relation_rings(rel)
            o = [self.points(r) for r in outers]
            if o and any(self.inside_grid(p) for p in o):
                add_area(_Area(f"relation {rel.id}", rel.tags, cls, o, [self.points(r) for r in inners]))
        for way in self.data.ways.values():
            tags = way.tags
            pts = self.points(way.refs)
            if len(pts) == 0 or not self.inside_grid(pts) or tags.get("leisure") == "golf_course":
                outside += tags.get("leisure") != "golf_course"
                cut += len(pts) < len(way.refs)
                continue
            missing = len(way.refs) - len(pts)
            cls = area_class(tags) if tags.get("area") != "no" else None
            is_line = drivable(tags) or tags.get("waterway") in WATER_LINES or tags.get("barrier") in BARRIERS \
                or tags.get("natural") == "tree_row"
            if cls is not None and not (is_line and tags.get("area") != "yes"):
                if len(pts) < 3 or not add_area(_Area(f"way {way.id}", tags, cls, [pts], [])):
                    outside += 1
                    cut += missing > 0
                    continue
                if not way.closed and way.id not in self.member_ways:
                    self.report.add("open-area", f"{_describe(tags)}: tagged as an area but the way does not close: "
                                    "drawn as if closed (close it in OSM)", f"way {way.id}", self.node_latlon(way.refs))
                if missing:
                    self.report.add("missing-node", f"{_describe(tags)}: {missing} of {len(way.refs)} nodes are not "
                                    "in the file; drawn from the nodes present (its shape is approximate)",
                                    f"way {way.id}")
                continue
            if not self.line_in_area(pts):
                outside += 1
                cut += missing > 0
                continue
            if is_line:
                if missing:
                    self.report.add("missing-node", f"{_describe(tags)}: {missing} of {len(way.refs)} nodes are not "
                                    "in the file; drawn between the nodes present", f"way {way.id}")
                lines.append((way, "drive" if drivable(tags) else "other"))
            elif tags.get("golf") == "hole":
                continue
            elif tags.get("golf") and tags["golf"] not in GOLF_USED:
                self.report.add("unknown-tag", f"golf={tags['golf']} is not a tag fairway draws: ignored",
                                f"way {way.id}")
            elif tags and not tags.get("type"):
                unused[_primary(tags)] += 1
            elif not tags and way.id not in self.member_ways:
                unused["untagged"] += 1
        golf_nodes: Counter = Counter()
        for nid, tags in self.data.node_tags.items():
            golf = tags.get("golf")
            if golf and golf not in GOLF_USED and nid in self.xy and self.line_in_area(np.array([self.xy[nid]])):
                golf_nodes[golf] += 1
        for golf, n in sorted(golf_nodes.items()):
            self.report.add("unknown-tag", f"{n} node{'s' if n > 1 else ''} golf={golf}: not used")
        if outside:
            self.report.used["ways outside the course area (ignored)"] = outside
        if cut:
            self.report.add("cut-ways", f"{cut} ways outside the course area are cut at the extract's bounds (nodes "
                            "missing from the file): ignored with the rest of the outside")
        for tag, n in sorted(unused.items()):
            self.report.add("unknown-tag", f"{n} way{'s' if n > 1 else ''} {tag} in the course area: not drawn "
                            f"({_unused_hint(tag)})")
        return areas, lines

    def node_latlon(self, refs: list[int]) -> tuple[float, float] | None:
        for r in refs:
            if r in self.data.nodes:
                return self.data.nodes[r]
        return None

    def draw(self, areas: list[_Area], lines: list[tuple[Way, str]]) -> None:
        cv = self.canvas
        rank = {c: i for i, c in enumerate(PAINT_ORDER)}
        for a in sorted(areas, key=lambda a: rank[a.cls]):
            cv.grid[a.cells] = T[a.cls]
            self.report.used[a.cls] += 1
        for nid, tags in self.data.node_tags.items():
            if tags.get("natural") == "tree" and nid in self.xy:
                x, y = self.xy[nid]
                cv.ellipse(x, y, TREE_RADIUS_M, TREE_RADIUS_M, T["trees"])
                self.report.used["tree"] += 1
        half = 0.5 * self.res  # the least half-width that leaves no gap between cells on a diagonal line
        drive = []
        for way, what in lines:
            tags = way.tags
            runs = self.runs(way.refs)
            if what == "drive":
                drive.append((way, runs))
                continue
            if tags.get("waterway") in WATER_LINES:
                cls, width = "water", self.width(way, 2.0)
            elif tags.get("natural") == "tree_row":
                cls, width = "trees", self.width(way, 4.0)
            else:
                cls, width = "barrier", self.width(way, 0.3)
            for run in runs:
                cv.paint_mask(cv.polyline_mask(run, max(width / 2, half)), T[cls])
            self.report.used[cls + " line"] += 1
        no_cross = [T["water"], T["building"]]
        for way, runs in drive:
            tags = way.tags
            road = tags.get("highway") == "service" and tags.get("golf") != "cartpath"
            width = self.width(way, self.road_width_m if road else self.path_width_m)
            bridge = tags.get("bridge", "no") != "no"
            for run in runs:
                mask = cv.polyline_mask(run, max(width / 2, half))
                if bridge:
                    cv.paint_mask(mask, T["bridge"])
                    continue
                blocked = mask & np.isin(cv.grid, no_cross)
                if blocked.any():
                    what = "water" if np.any(cv.grid[blocked] == T["water"]) else "a building"
                    r, c = np.argwhere(blocked)[0]
                    self.report.add("blocked-path", f"{_describe(tags)} crosses {what} over "
                                    f"{blocked.sum() * self.res ** 2:.0f} m² without bridge=*: not drivable there "
                                    "(tag the crossing bridge=yes if there is a bridge)", f"way {way.id}",
                                    self.cell_latlon((r, c)))
                cv.paint_mask(mask & ~blocked, T["cart_path"])
            self.report.used["bridge" if bridge else ("service road" if road else "cart path")] += 1
            if tags.get("oneway") in ("yes", "-1"):
                self.report.add("oneway", "oneway is not kept: fairway plans every path both ways",
                                f"way {way.id}")

    def width(self, way: Way, default: float) -> float:
        if "width" not in way.tags:
            return default
        w = parse_width(way.tags["width"])
        if w is None:
            self.report.add("bad-width", f"width={way.tags['width']!r} is not a width in metres: {default} m used",
                            f"way {way.id}")
            return default
        return w

    def runs(self, refs: list[int]) -> list[np.ndarray]:
        """Consecutive stretches of a way whose nodes are all in the file, in course metres."""
        out, cur = [], []
        for r in refs:
            if r in self.xy:
                cur.append(self.xy[r])
            else:
                if cur:
                    out.append(np.array(cur))
                cur = []
        if cur:
            out.append(np.array(cur))
        return out

    def apply_outside(self) -> None:
        """Cells outside the course area get the outside class (unless it is "keep")."""
        if self.outside != "keep":
            self.canvas.grid[~self.area] = T[self.outside]


def _place_kind(name: str) -> str:
    for prefix, kind in (("tee-", "tee"), ("green-", "green"), ("charger", "charger"), ("clubhouse", "clubhouse"),
                         ("parking", "parking")):
        if name.startswith(prefix):
            return kind
    return "place"


def _suffixes():
    yield ""
    yield from "bcdefghijklmnopqrstuvwxyz"


def import_osm(source: str | FsPath | bytes, resolution_m: float = 1.0, course_name: str | None = None,
               outside: str = "out_of_bounds", path_width_m: float = 3.0, road_width_m: float = 4.0,
               margin_m: float = 10.0, chargers: int = 4, places: dict[str, tuple[float, float]] | None = None,
               stop_radius_m: float = STOP_RADIUS_M) -> ImportResult:
    """An OSM XML extract (a path, or the document as bytes) -> a course and the report of what was not used.

    ``resolution_m``: metres per cell. ``outside``: the terrain class of cells outside the course area
    (``"keep"``: draw the data there too). ``path_width_m``/``road_width_m``: width of cart paths and service
    roads without a ``width`` tag. ``margin_m``: grid margin around the course area. ``chargers``: how many
    charger places to put beside the clubhouse when the data maps none (0: none). ``places``: extra or corrected
    places, name -> WGS84 (lat, lon) degrees (kind from the name: ``tee-*``, ``green-*``, ``charger*``...).

    A place stands on the nearest drivable cell (cart path, bridge, parking) with room for the cart and reachable
    from the main network, within ``stop_radius_m`` of its feature; failing that on the nearest reachable cell.

    Raises OsmImportError when the result would be unusable (unreadable file, no course area, no room for a cart).
    """
    if not (isinstance(resolution_m, int | float) and 0.1 <= resolution_m <= 10):
        raise OsmImportError(f"resolution must be 0.1 to 10 metres per cell, got {resolution_m!r}")
    if outside != "keep" and outside not in T:
        raise OsmImportError(f"outside class {outside!r} is not a terrain class ({', '.join(T)}) or 'keep'")
    for what, v in (("path width", path_width_m), ("road width", road_width_m)):
        if not (0.5 <= v <= 30):
            raise OsmImportError(f"{what} must be 0.5 to 30 metres, got {v!r}")
    if chargers < 0 or chargers > 50:
        raise OsmImportError(f"chargers must be 0 to 50, got {chargers}")
    where = "<document>" if isinstance(source, bytes) else str(source)
    report = ImportReport(where)
    data = parse_osm(source, report)
    imp = _Importer(data, report, float(resolution_m), outside, margin_m, path_width_m, road_width_m)
    outers, inners, course_tags, course_osm = imp.course_area()
    imp.set_frame(outers)
    imp.set_area(outers, inners)
    areas, lines = imp.collect()
    imp.draw(areas, lines)
    imp.apply_outside()
    grid = imp.canvas.grid
    lut = np.array([t.cost_per_m for t in sorted(OSM_TERRAINS, key=lambda t: t.id)])
    cost = lut[grid]
    planning = inflate(cost, CART_HALF_WIDTH_M + CART_MARGIN_M, imp.res)
    labels, count = ndimage.label(planning < INF)
    if count == 0:
        raise OsmImportError(f"{where}: no cell of the course has room for a cart "
                             f"({2 * (CART_HALF_WIDTH_M + CART_MARGIN_M):.1f} m wide): nothing to drive on")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    main = labels == int(np.argmax(sizes))
    # Places go on ground with room for the cart in any area big enough to matter (not a sliver the footprint
    # leaves between obstacles), reachable from the rest or not: fleet-course check reports those that are not.
    roomy = (sizes * imp.res ** 2 >= MIN_AREA_M2)[labels] & (labels > 0)
    cheap = cost <= DRIVE_MAX_COST
    if not (cheap & roomy).any():
        report.add("no-network", "no cart path or service road with room for a cart: places stand on the rough")
    picker = _PlacePicker(imp, cheap & roomy, roomy, stop_radius_m)
    named = _name_places(imp, areas, picker, report, places or {})
    if not any(p.kind == "charger" for p in named.values()) and chargers:
        _place_chargers(imp, named, cost, main, cheap, chargers, report)
    elif not any(p.kind == "charger" for p in named.values()):
        report.add("no-charger", "no charger mapped (amenity=charging_station) and none asked for: the dispatcher "
                   "will never send a cart to charge")
    name = course_name or _slug(course_tags.get("name", "")) or FsPath(where).stem or "osm-course"
    title = course_tags.get("name", name)
    base = f", data as of {data.base}" if data.base else ""
    course = Course(
        name=name,
        description=f"{title}: imported from OpenStreetMap ({course_osm}{base}) by planner.osm at "
                    f"{imp.res:g} m per cell",
        resolution_m=imp.res, terrain=grid, terrains=OSM_TERRAINS, georef=imp.georef, places=named,
        source=where, attribution=ATTRIBUTION + (f" Data as of {data.base}." if data.base else ""))
    return ImportResult(course, report)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


class _PlacePicker:
    """Finds, for the cells of a feature, the nearest drivable cell with room for the cart (or any reachable one)."""

    def __init__(self, imp: _Importer, good: np.ndarray, reachable: np.ndarray, radius_m: float):
        self.imp = imp
        self.radius_m = radius_m
        self.good_any = bool(good.any())
        self.d_good, self.i_good = ndimage.distance_transform_edt(~good, sampling=imp.res, return_indices=True) \
            if self.good_any else (None, None)
        self.d_ok, self.i_ok = ndimage.distance_transform_edt(~reachable, sampling=imp.res, return_indices=True)

    def pick(self, cells: tuple[np.ndarray, np.ndarray]) -> tuple[tuple[int, int], float, bool]:
        """(cell, metres from the feature, on the drivable network?) for a feature's (rows, cols) cells."""
        rr, cc = cells
        if self.good_any:
            d = self.d_good[rr, cc]
            k = int(np.argmin(d))
            if d[k] <= self.radius_m:
                r, c = int(rr[k]), int(cc[k])
                return (int(self.i_good[0, r, c]), int(self.i_good[1, r, c])), float(d[k]), True
        d = self.d_ok[rr, cc]
        k = int(np.argmin(d))
        r, c = int(rr[k]), int(cc[k])
        return (int(self.i_ok[0, r, c]), int(self.i_ok[1, r, c])), float(d[k]), False


def _feature_of(imp: _Importer, osm: str, tags: dict[str, str], cells, latlon=None) -> _Feature | None:
    rr, cc = cells
    if len(rr) == 0:
        return None
    r, c = float(np.mean(rr)), float(np.mean(cc))
    xy = ((c + 0.5) * imp.res, (imp.rows - r - 0.5) * imp.res)
    return _Feature(osm, tags, cells, latlon or imp.latlon_of(*xy), xy)


def _node_feature(imp: _Importer, nid: int, tags: dict[str, str]) -> _Feature | None:
    if nid not in imp.xy:
        return None
    x, y = imp.xy[nid]
    r, c = imp.rows - 1 - math.floor(y / imp.res), math.floor(x / imp.res)
    if not (0 <= r < imp.rows and 0 <= c < imp.cols):
        return None
    return _Feature(f"node {nid}", tags, (np.array([r]), np.array([c])), imp.data.nodes[nid], (x, y))


def _refs(tags: dict[str, str]) -> list[str]:
    return [r.strip() for r in tags.get("ref", "").split(";") if r.strip()]


def _name_places(imp: _Importer, areas: list[_Area], picker: _PlacePicker, report: ImportReport,
                 extra: dict[str, tuple[float, float]]) -> dict[str, Place]:
    feats: dict[str, list[_Feature]] = {"tee": [], "green": [], "clubhouse": [], "parking": [], "charger": []}
    inside = imp.canvas.grid != T[imp.outside] if imp.outside != "keep" else None

    def is_in(f: _Feature) -> bool:
        return inside is None or bool(inside[f.cells[0], f.cells[1]].any())

    def kind_of(tags) -> str | None:
        if tags.get("golf") in ("tee", "green"):
            return tags["golf"]
        if (tags.get("golf") == "clubhouse" or tags.get("building") == "clubhouse" or tags.get("amenity") == "clubhouse"
                or (re.search(r"club ?house|pro ?shop", tags.get("name", ""), re.I) and "building" in tags)):
            return "clubhouse"
        if tags.get("amenity") == "parking":
            return "parking"
        if tags.get("amenity") == "charging_station":
            return "charger"
        return None

    for a in areas:
        kind = kind_of(a.tags)
        if kind and a.cells is not None:
            f = _feature_of(imp, a.osm, a.tags, a.cells)
            if f and is_in(f):
                feats[kind].append(f)
    for nid, tags in imp.data.node_tags.items():
        kind = kind_of(tags)
        if kind:
            f = _node_feature(imp, nid, tags)
            if f and is_in(f):
                feats[kind].append(f)
                imp.report.used[f"{kind} point"] += 1
    _refs_from_holes(imp, feats, report)
    out: dict[str, Place] = {}

    def put(name: str, kind: str, f: _Feature, what: str) -> None:
        cell, dist, on_path = picker.pick(f.cells)
        where = "on the cart network" if on_path else "on the ground beside it (no cart path within "
        where += "" if on_path else f"{picker.radius_m:.0f} m)"
        note = f"{what}, OSM {f.osm}: {where}, {dist:.0f} m from it"
        out[name] = Place(name, cell, kind, note)
        report.places[name] = note

    for kind in ("tee", "green"):
        by_ref: dict[str, list[_Feature]] = {}
        for f in sorted(feats[kind], key=lambda f: f.osm):
            refs = _refs(f.tags)
            if not refs:
                report.add("no-ref", f"{kind} without ref (hole number): not named; add ref=N in OSM, or map a "
                           f"golf=hole line from its tee to its green, or pass --place {kind}-N=LAT,LON", f.osm,
                           f.latlon)
                continue
            for ref in refs:
                if not re.fullmatch(r"[A-Za-z0-9]+", ref):
                    report.add("bad-ref", f"ref={ref!r} is not a hole number: not named", f.osm, f.latlon)
                    continue
                by_ref.setdefault(ref, []).append(f)
        for ref in sorted(by_ref, key=lambda r: (not r.isdigit(), int(r) if r.isdigit() else 0, r)):
            group = by_ref[ref]
            order = "in OSM id order"
            if kind == "tee":
                greens = [g for g in feats["green"] if ref in _refs(g.tags)]
                if greens:
                    gx, gy = greens[0].xy
                    group = sorted(group, key=lambda f: -math.hypot(f.xy[0] - gx, f.xy[1] - gy))
                    order = f"from the back: farthest from green {ref} first"
            colours = [f.tags.get("tee") or f.tags.get("colour") for f in group]
            suffixes = _suffixes()
            for i, f in enumerate(group):
                colour = colours[i]
                if i > 0 and colour and colours.count(colour) == 1 and re.fullmatch(r"[a-z]+", colour.lower()):
                    name = f"{kind}-{ref}-{colour.lower()}"
                else:
                    name = f"{kind}-{ref}{next(suffixes)}"
                    while name in out:
                        name = f"{kind}-{ref}{next(suffixes)}"
                what = f"{kind} of hole {ref}" + (f" ({i + 1} of {len(group)}, {order})" if len(group) > 1 else "")
                put(name, kind, f, what)
    for kind in ("clubhouse", "parking", "charger"):
        for i, f in enumerate(sorted(feats[kind], key=lambda f: f.osm)):
            name = kind if kind != "charger" else "charger"
            name = f"{name}-{i + 1}" if (kind == "charger" or i > 0) else name
            put(name, kind, f, kind + (f" '{f.tags['name']}'" if f.tags.get("name") else ""))
    if not feats["clubhouse"] and "clubhouse" not in extra:
        _guess_clubhouse(imp, picker, out, report)
    if not feats["parking"] and "parking" not in extra:
        report.add("no-parking", "no parking mapped (amenity=parking) in the course area: no parking place")
    for name, (lat, lon) in extra.items():
        x, y = imp.georef.from_latlon(lat, lon)
        r, c = imp.rows - 1 - math.floor(y / imp.res), math.floor(x / imp.res)
        if not (0 <= r < imp.rows and 0 <= c < imp.cols):
            raise OsmImportError(f"place {name} at {lat}, {lon} is outside the course's grid "
                                 f"({imp.cols * imp.res:.0f} x {imp.rows * imp.res:.0f} m)")
        f = _Feature(f"given point {lat}, {lon}", {}, (np.array([r]), np.array([c])), (lat, lon), (x, y))
        was = " (replaces the one from the data)" if name in out else ""
        put(name, _place_kind(name), f, "given by hand" + was)
    return out


def _refs_from_holes(imp: _Importer, feats: dict[str, list[_Feature]], report: ImportReport) -> None:
    """Tees and greens without ref take the ref of a golf=hole line that starts (tee) or ends (green) on them."""
    holes = [w for w in imp.data.ways.values() if w.tags.get("golf") == "hole" and _refs(w.tags)]
    for hole in holes:
        pts = imp.points(hole.refs)
        if len(pts) < 2:
            continue
        for kind, end in (("tee", pts[0]), ("green", pts[-1])):
            best, best_d = None, 20.0
            for i, f in enumerate(feats[kind]):
                if _refs(f.tags):
                    continue
                rr, cc = f.cells
                d = float(np.min(np.hypot((cc + 0.5) * imp.res - end[0], (imp.rows - rr - 0.5) * imp.res - end[1])))
                if d <= best_d:
                    best, best_d = i, d
            if best is not None:
                f = feats[kind][best]
                feats[kind][best] = _Feature(f.osm, {**f.tags, "ref": _refs(hole.tags)[0]}, f.cells, f.latlon, f.xy)
                report.used[f"{kind} ref from golf=hole"] += 1


def _guess_clubhouse(imp: _Importer, picker: _PlacePicker, out: dict[str, Place], report: ImportReport) -> None:
    """No clubhouse in the data: carts leave from the clubhouse on most courses, so take an end of a cart path,
    one that meets a service road first (an end that joins the same path again, closing a loop, is no end)."""
    at_node: dict[int, list[Way]] = {}
    for w in imp.data.ways.values():
        if "highway" in w.tags or w.tags.get("golf") == "cartpath":
            for n in set(w.refs):
                at_node.setdefault(n, []).append(w)
    ends = []
    for w in sorted((w for w in imp.data.ways.values() if w.tags.get("golf") == "cartpath"), key=lambda w: w.id):
        for n in (w.refs[0], w.refs[-1]):
            if n not in imp.xy or w.refs.count(n) > 1:
                continue
            others = [o for o in at_node.get(n, ()) if o.id != w.id]
            if any(o.tags.get("golf") == "cartpath" for o in others):
                continue  # the path goes on in another way: not an end
            service = any(o.tags.get("highway") == "service" for o in others)
            ends.append((not service, w.id, n))
    ends.sort()
    f = _node_feature(imp, ends[0][2], {}) if ends else None
    if f is None:
        report.add("no-clubhouse", "no clubhouse mapped (golf=clubhouse or building=clubhouse) and no end of a cart "
                   "path to guess it from: no clubhouse place; map it in OSM or pass --place clubhouse=LAT,LON")
        return
    no_service, wid, nid = ends[0]
    cell, dist, _ = picker.pick(f.cells)
    beside = "" if no_service else " where it meets a service road"
    note = f"guessed: no clubhouse in the data; the end of the cart path (OSM way {wid}, node {nid}){beside}"
    out["clubhouse"] = Place("clubhouse", cell, "clubhouse", note)
    report.places["clubhouse"] = note + f", {dist:.0f} m from it"
    report.add("no-clubhouse", "no clubhouse mapped (golf=clubhouse or building=clubhouse): the clubhouse place is "
               f"the end of the cart path (way {wid}){beside}, where carts usually leave from; map the clubhouse in "
               "OSM or pass --place clubhouse=LAT,LON", f"node {nid}", imp.data.nodes[nid])


def _place_chargers(imp: _Importer, named: dict[str, Place], cost: np.ndarray, main: np.ndarray, cheap: np.ndarray,
                    n: int, report: ImportReport) -> None:
    """The data maps no charger: put ``n`` charger pads on open ground beside the drivable network near the
    clubhouse (else the parking, else the first place), CHARGER_SPACING_M apart, and paint them."""
    anchor_place = named.get("clubhouse") or named.get("parking") or next(iter(named.values()), None)
    if anchor_place is None:
        report.add("no-charger", "no charger mapped and no place to put chargers beside: no chargers")
        return
    res = imp.res
    d_path = ndimage.distance_transform_edt(~cheap, sampling=res)
    d_wall = ndimage.distance_transform_edt(np.isfinite(cost), sampling=res)
    lo, hi = CHARGER_OFF_PATH_M
    ok = main & ~cheap & (d_path >= lo) & (d_path <= hi) & (d_wall >= CHARGER_ROOM_M)
    ar, ac = anchor_place.cell
    rr, cc = np.nonzero(ok)
    d = np.hypot(rr - ar, cc - ac) * res
    near = d <= CHARGER_SEARCH_M
    order = np.argsort(d[near], kind="stable")
    rr, cc = rr[near][order], cc[near][order]
    taken: list[tuple[int, int]] = []
    others = [p.cell for p in named.values()]
    spacing = CHARGER_SPACING_M / res
    for r, c in zip(rr.tolist(), cc.tolist(), strict=True):
        if all(math.hypot(r - a, c - b) >= spacing for a, b in taken + others):
            taken.append((r, c))
            if len(taken) == n:
                break
    if not taken:
        report.add("no-charger", f"no charger mapped and no open ground within {CHARGER_SEARCH_M:.0f} m of "
                   f"{anchor_place.name} for one: no chargers; map amenity=charging_station or add [places.charger-1]")
        return
    for i, cell in enumerate(taken, start=1):
        x, y = (cell[1] + 0.5) * res, (imp.rows - cell[0] - 0.5) * res
        imp.canvas.ellipse(x, y, 1.5, 1.5, T["charger"])
        note = (f"placed by the importer: the data maps no charger; a pad on open ground "
                f"{d_path[cell]:.0f} m off the cart network near the {anchor_place.name}")
        named[f"charger-{i}"] = Place(f"charger-{i}", cell, "charger", note)
        report.places[f"charger-{i}"] = note
    report.add("chargers-placed", f"no charger mapped (amenity=charging_station): {len(taken)} charger places put "
               f"on open ground beside the cart network near the {anchor_place.name}, {CHARGER_SPACING_M:.0f} m apart; "
               "move them to the real chargers (x, y of [places.charger-N] in the TOML) or map them in OSM",
               where=imp.cell_latlon(taken[0]))


def load_places_arg(values: list[str]) -> dict[str, tuple[float, float]]:
    """``NAME=LAT,LON`` strings (command line) -> {name: (lat, lon)}; raises CourseError naming a bad one."""
    out = {}
    for v in values:
        name, sep, rest = v.partition("=")
        try:
            if not sep or not re.fullmatch(r"[A-Za-z0-9_-]+", name):
                raise ValueError
            lat_s, lon_s = rest.split(",")
            lat, lon = float(lat_s), float(lon_s)
            if not (-90 <= lat <= 90 and -180 <= lon <= 180):
                raise ValueError
        except ValueError:
            raise CourseError(f"--place {v!r}: use NAME=LAT,LON in WGS84 degrees, e.g. clubhouse=38.2610,-85.6833"
                              ) from None
        out[name] = (lat, lon)
    return out
