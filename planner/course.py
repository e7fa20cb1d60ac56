"""Course maps: terrain classes on a grid, their costs, a georeference and named places.

A course is stored as two files side by side: a colour-coded PNG (one colour per terrain class, one pixel per
cell) and a TOML sidecar that names the image and holds the terrain table, georeference and places.

Frames (see also ``docs/architecture.md``):
- cell ``(row, col)``: row 0 is the top row of the image (the north edge when ``rotation_deg`` is 0);
- course metres ``(x, y)``: x east (image right), y north (image up), origin at the bottom-left corner of the
  grid, so a cell centre is ``x = (col + 0.5) * res``, ``y = (rows - row - 0.5) * res``;
- WGS84 ``(lat, lon)`` degrees through :class:`planner.geo.GeoReference`.
"""

from __future__ import annotations

import difflib
import hashlib
import math
import re
import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from .errors import CourseError, UnknownPlaceError
from .geo import GeoReference

DATA_DIR = FsPath(__file__).resolve().parent / "data"
BUILTIN = ("default", "paper-75x120", "crescent-hill")


@dataclass(frozen=True)
class Terrain:
    """One terrain class. ``cost_per_m`` is the travel-cost multiplier of a metre on it; inf = impassable."""

    id: int
    name: str
    color: tuple[int, int, int]
    cost_per_m: float

    @property
    def passable(self) -> bool:
        return math.isfinite(self.cost_per_m)


@dataclass(frozen=True)
class Place:
    """A named location. ``cell`` is (row, col) as drawn on the map (before footprint snapping). ``note`` says
    where the place came from (e.g. the OpenStreetMap feature an imported tee stands for); it is kept in the TOML."""

    name: str
    cell: tuple[int, int]
    kind: str = "place"
    note: str = ""


@dataclass(eq=False)
class Course:
    """A course map. ``terrain`` is a (rows, cols) uint8 array of terrain ids; see the module doc for frames."""

    name: str
    resolution_m: float
    terrain: np.ndarray
    terrains: tuple[Terrain, ...]
    georef: GeoReference
    places: dict[str, Place] = field(default_factory=dict)
    description: str = ""
    source: str = "<memory>"
    attribution: str = ""  # who the map data is from and its licence (shipped beside the files when not empty)

    def __post_init__(self):
        where = self.source
        if not (isinstance(self.resolution_m, int | float) and math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise CourseError(f"{where}: resolution_m must be a positive number of metres, got {self.resolution_m!r}")
        self.resolution_m = float(self.resolution_m)
        if self.terrain.ndim != 2 or self.terrain.size == 0:
            raise CourseError(f"{where}: terrain grid must be a non-empty 2-D array")
        self.terrain = np.ascontiguousarray(self.terrain, dtype=np.uint8)
        ids = [t.id for t in self.terrains]
        if len(set(ids)) != len(ids):
            raise CourseError(f"{where}: terrain ids are not unique: {ids}")
        names = [t.name for t in self.terrains]
        if len(set(names)) != len(names):
            raise CourseError(f"{where}: terrain names are not unique: {names}")
        lut = self._lut()
        used = np.unique(self.terrain)
        missing = [int(u) for u in used if math.isnan(lut[u])]
        if missing:
            r, c = np.argwhere(self.terrain == missing[0])[0]
            raise CourseError(f"{where}: cell ({r}, {c}) has terrain id {missing[0]} that the terrain table lacks")
        for place in self.places.values():
            self._check_place(place)
        self._planning: dict[tuple[float, float], Any] = {}

    # --- terrain and cost --------------------------------------------------------------------------------
    def _lut(self) -> np.ndarray:
        lut = np.full(256, np.nan)
        for t in self.terrains:
            if not 0 <= t.id <= 255:
                raise CourseError(f"{self.source}: terrain {t.name!r} id {t.id} is not in 0..255")
            if not (t.cost_per_m > 0):
                raise CourseError(f"{self.source}: terrain {t.name!r} cost_per_m must be > 0 (or impassable)")
            lut[t.id] = t.cost_per_m
        return lut

    @property
    def rows(self) -> int:
        return int(self.terrain.shape[0])

    @property
    def cols(self) -> int:
        return int(self.terrain.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    @property
    def width_m(self) -> float:
        return self.cols * self.resolution_m

    @property
    def height_m(self) -> float:
        return self.rows * self.resolution_m

    @cached_property
    def cost(self) -> np.ndarray:
        """Raw cost per metre of each cell (float64, inf impassable), before footprint inflation."""
        out = self._lut()[self.terrain]
        out.flags.writeable = False
        return out

    def terrain_named(self, name: str) -> Terrain:
        for t in self.terrains:
            if t.name == name:
                return t
        raise CourseError(f"{self.source}: no terrain class {name!r}; classes: {', '.join(t.name for t in self.terrains)}")

    # --- frames ------------------------------------------------------------------------------------------
    def cell_to_xy(self, row, col):
        """Cell (row, col) -> course metres (x, y) of the cell centre. Scalars or arrays."""
        res = self.resolution_m
        x = (np.asarray(col, dtype=float) + 0.5) * res
        y = (self.rows - np.asarray(row, dtype=float) - 0.5) * res
        if x.ndim == 0:
            return float(x), float(y)
        return x, y

    def xy_to_cell(self, x, y):
        """Course metres (x, y) -> the (row, col) of the cell containing the point (may be outside the grid)."""
        res = self.resolution_m
        if isinstance(x, (float, int)) and isinstance(y, (float, int)):  # the common case, without numpy's overhead
            return self.rows - 1 - math.floor(y / res), math.floor(x / res)
        col = np.floor(np.asarray(x, dtype=float) / res).astype(np.int64)
        row = (self.rows - 1 - np.floor(np.asarray(y, dtype=float) / res)).astype(np.int64)
        if col.ndim == 0:
            return int(row), int(col)
        return row, col

    def contains_xy(self, x: float, y: float) -> bool:
        return 0.0 <= x < self.width_m and 0.0 <= y < self.height_m

    def xy_to_latlon(self, x, y):
        """Course metres -> WGS84 (lat, lon) degrees."""
        return self.georef.to_latlon(x, y)

    def latlon_to_xy(self, lat, lon):
        """WGS84 (lat, lon) degrees -> course metres."""
        return self.georef.from_latlon(lat, lon)

    def cell_to_latlon(self, row, col):
        return self.xy_to_latlon(*self.cell_to_xy(row, col))

    def latlon_to_cell(self, lat, lon):
        return self.xy_to_cell(*self.latlon_to_xy(lat, lon))

    # --- places ------------------------------------------------------------------------------------------
    def _check_place(self, place: Place) -> None:
        r, c = place.cell
        if not (0 <= r < self.rows and 0 <= c < self.cols):
            raise CourseError(f"{self.source}: place {place.name!r} at cell ({r}, {c}) is outside the "
                              f"{self.rows} x {self.cols} grid")
        t = int(self.terrain[r, c])
        if not math.isfinite(self._lut()[t]):
            name = next(x.name for x in self.terrains if x.id == t)
            raise CourseError(f"{self.source}: place {place.name!r} at cell ({r}, {c}) is on impassable {name}")

    def place(self, name: str) -> Place:
        """The place called ``name``, matched without regard to case, spaces, dashes or underscores ("Tee 7",
        "TEE-7" and "tee_7" are ``tee-7``); an unknown name raises UnknownPlaceError listing the nearest names."""
        place = self.places.get(name)
        if place is None:
            place = self._place_keys.get(_place_key(name))
        if place is None:
            raise UnknownPlaceError(name, self.name, self.suggest_places(name), self.place_summary())
        return place

    @cached_property
    def _place_keys(self) -> dict[str, Place]:
        keys: dict[str, list[Place]] = {}
        for place in self.places.values():
            keys.setdefault(_place_key(place.name), []).append(place)
        return {k: v[0] for k, v in keys.items() if len(v) == 1}  # an ambiguous spelling matches nothing

    def suggest_places(self, name: str, n: int = 3) -> list[str]:
        """Valid place names spelled like ``name`` (difflib's similarity ratio of their ``_place_key``), at most
        ``n``, closest first and, between equally close names, in alphabetical order (empty when none is close)."""
        by_key = {_place_key(p): p for p in sorted(self.places)}
        return [by_key[k] for k in _closest(_place_key(name), sorted(by_key), n, 0.6)]

    def place_summary(self, limit: int = 12) -> str:
        """The course's place names in short: numbered runs folded ("tee-1 … tee-9"), e.g. for an error message."""
        return fold_names(list(self.places), limit)

    def nearest_place(self, x: float, y: float) -> tuple[Place, float] | None:
        """The named place nearest to course metres (x, y) and its distance in metres (None: no places)."""
        if not self.places:
            return None
        xy = self._place_xy
        d = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
        i = int(np.argmin(d))
        return self._place_list[i], float(d[i])

    @cached_property
    def _place_list(self) -> list[Place]:
        return list(self.places.values())

    @cached_property
    def _place_xy(self) -> np.ndarray:
        return np.array([self.cell_to_xy(*p.cell) for p in self._place_list], dtype=float).reshape(-1, 2)

    def places_of_kind(self, kind: str) -> list[Place]:
        return [p for p in self.places.values() if p.kind == kind]

    # --- planning ------------------------------------------------------------------------------------------
    def planning_grid(self, half_width_m: float | None = None, margin_m: float | None = None, cache=None):
        """The footprint-inflated planning grid for a cart of this half-width plus a safety margin, metres (kept on
        the course; the defaults are planner.footprint's CART_HALF_WIDTH_M and CART_MARGIN_M; with ``cache``, a
        planner.tables.TableCache, read from disk or built and written there)."""
        from .footprint import CART_HALF_WIDTH_M, CART_MARGIN_M, PlanningGrid

        half_width_m = CART_HALF_WIDTH_M if half_width_m is None else half_width_m
        margin_m = CART_MARGIN_M if margin_m is None else margin_m
        key = (float(half_width_m), float(margin_m))
        grid = self._planning.get(key)
        if grid is None:
            grid = PlanningGrid(self, *key, cache=cache)
            self._planning[key] = grid
        return grid


# --- files -------------------------------------------------------------------------------------------------
def fold_names(names: list[str], limit: int = 12) -> str:
    """Names in short, sorted, with numbered runs folded: ``clubhouse, charger-1 … charger-4, tee-1 … tee-9``."""
    runs: dict[str, list[int]] = {}
    single: list[str] = []
    for name in names:
        m = re.fullmatch(r"(.*?)(\d+)", name)
        if m:
            runs.setdefault(m.group(1), []).append(int(m.group(2)))
        else:
            single.append(name)
    parts = sorted(single)
    for prefix, nums in sorted(runs.items()):
        nums.sort()
        if len(nums) == 1:
            parts.append(f"{prefix}{nums[0]}")
        elif nums == list(range(nums[0], nums[-1] + 1)):
            parts.append(f"{prefix}{nums[0]}{', ' if len(nums) == 2 else ' … '}{prefix}{nums[-1]}")
        else:
            parts.append(", ".join(f"{prefix}{n}" for n in nums))
    return ", ".join(parts[:limit]) + (", …" if len(parts) > limit else "")


def _place_key(name: str) -> str:
    """How place names are compared: lower case, letters and digits only ("Tee 7" -> "tee7")."""
    return re.sub(r"[^0-9a-z]", "", str(name).lower())


def _parse_color(value: Any, where: str) -> tuple[int, int, int]:
    if isinstance(value, str) and len(value) == 7 and value.startswith("#"):
        try:
            return (int(value[1:3], 16), int(value[3:5], 16), int(value[5:7], 16))
        except ValueError:
            pass
    raise CourseError(f"{where}: colour must look like \"#rrggbb\", got {value!r}")


def _need(table: dict, key: str, kind: type | tuple[type, ...], where: str):
    if key not in table:
        raise CourseError(f"{where}: missing {key!r}")
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, kind):
        raise CourseError(f"{where}: {key!r} must be {getattr(kind, '__name__', kind)}, got {value!r}")
    return value


def resolve_course_path(name_or_path: str | FsPath) -> FsPath:
    """A built-in course name or a path to a course TOML -> the TOML path (raises CourseError if absent)."""
    text = str(name_or_path)
    if text in BUILTIN or (not text.endswith(".toml") and (DATA_DIR / f"{text}.toml").exists()):
        return DATA_DIR / f"{text}.toml"
    path = FsPath(text)
    if not path.exists():
        close = difflib.get_close_matches(text, BUILTIN, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise CourseError(f"course {text!r} is neither a built-in course ({', '.join(BUILTIN)}) nor an existing "
                          f"file{hint}")
    return path


def _decode_terrain(image_path: FsPath, terrains: list[Terrain]) -> np.ndarray:
    """The terrain class id (uint8) of every pixel of the map image; CourseError for a colour of no class."""
    from PIL import Image  # (a dispatcher reading the terrain from its table cache needs none of it)

    colors = [t.color for t in terrains]
    try:
        with Image.open(image_path) as im:
            rgb = np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as exc:
        raise CourseError(f"{image_path}: cannot read the map image: {exc}") from None
    packed = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) | rgb[..., 2]
    keys = np.array([(r << 16) | (g << 8) | b for (r, g, b) in colors], dtype=np.int64)
    order = np.argsort(keys)
    idx = np.searchsorted(keys[order], packed)
    idx = np.clip(idx, 0, len(keys) - 1)
    ok = keys[order][idx] == packed
    if not ok.all():
        r, c = np.argwhere(~ok)[0]
        px = tuple(int(v) for v in rgb[r, c])
        raise CourseError(f"{image_path}: unknown colour #{px[0]:02x}{px[1]:02x}{px[2]:02x} at pixel ({r}, {c}); "
                          f"known colours: {', '.join(f'{t.name}=#{t.color[0]:02x}{t.color[1]:02x}{t.color[2]:02x}' for t in terrains)}")
    return np.array([t.id for t in terrains], dtype=np.uint8)[order][idx]


def load_course(name_or_path: str | FsPath, cache=None) -> Course:
    """Load a built-in course by name (``"default"``, ``"paper-75x120"``, ``"crescent-hill"``) or a course TOML by
    path. With ``cache`` (a planner.tables.TableCache) the terrain grid decoded from the map image is kept there,
    keyed by the TOML's and the image's bytes (and this module's code): a later load reads it back instead of
    decoding the image (a dispatcher's start-up)."""
    path = resolve_course_path(name_or_path)
    where = str(path)
    try:
        text = path.read_text(encoding="utf-8")
        meta = tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise CourseError(f"{where}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CourseError(f"{where}: not valid TOML: {exc}") from None
    name = _need(meta, "name", str, where)
    res = _need(meta, "resolution_m", (int, float), where)
    image_name = _need(meta, "image", str, where)
    geo = _need(meta, "georef", dict, where)
    try:
        georef = GeoReference(
            float(_need(geo, "origin_lat", (int, float), f"{where} [georef]")),
            float(_need(geo, "origin_lon", (int, float), f"{where} [georef]")),
            float(geo.get("rotation_deg", 0.0)),
        )
    except (ValueError, TypeError) as exc:
        raise CourseError(f"{where} [georef]: {exc}") from None
    terrains = []
    for tname, t in _need(meta, "terrain", dict, where).items():
        tw = f"{where} [terrain.{tname}]"
        if not isinstance(t, dict):
            raise CourseError(f"{tw}: must be a table")
        tid = _need(t, "id", int, tw)
        color = _parse_color(t.get("color"), tw)
        if t.get("impassable", False) is True:
            cost = math.inf
        else:
            cost = float(_need(t, "cost_per_m", (int, float), tw))
            if not (math.isfinite(cost) and cost > 0):
                raise CourseError(f"{tw}: cost_per_m must be a positive finite number (or set impassable = true)")
        terrains.append(Terrain(tid, tname, color, cost))
    if not terrains:
        raise CourseError(f"{where}: the terrain table is empty")
    colors = [t.color for t in terrains]
    if len(set(colors)) != len(colors):
        raise CourseError(f"{where}: two terrain classes share a colour")
    image_path = path.parent / image_name
    key = None
    ids = None
    if cache is not None:
        try:
            digest = hashlib.sha256(text.encode())
            digest.update(image_path.read_bytes())
            digest.update(FsPath(__file__).read_bytes())
            key = digest.hexdigest()[:32]
        except OSError as exc:
            raise CourseError(f"{image_path}: cannot read the map image: {exc}") from None
        cached = cache.load("terrain", key)
        if cached is not None:
            ids = cached["ids"]
    if ids is None:
        ids = _decode_terrain(image_path, terrains)
        if cache is not None:
            cache.store("terrain", key, {"ids": ids})
    rows = ids.shape[0]
    places = {}
    for pname, p in meta.get("places", {}).items():
        pw = f"{where} [places.{pname}]"
        if not isinstance(p, dict):
            raise CourseError(f"{pw}: must be a table with x and y (course metres)")
        x = float(_need(p, "x", (int, float), pw))
        y = float(_need(p, "y", (int, float), pw))
        if not (math.isfinite(x) and math.isfinite(y)):
            raise CourseError(f"{pw}: x and y must be finite")
        col = math.floor(x / res)
        row = rows - 1 - math.floor(y / res)
        places[pname] = Place(pname, (row, col), str(p.get("kind", "place")), str(p.get("note", "")))
    return Course(name=name, resolution_m=float(res), terrain=ids, terrains=tuple(terrains), georef=georef,
                  places=places, description=str(meta.get("description", "")), source=where,
                  attribution=str(meta.get("attribution", "")))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t") + '"'
    raise TypeError(f"cannot write {v!r} to TOML")


def _toml_key(k: str) -> str:
    return k if all(ch.isalnum() or ch in "-_" for ch in k) else _toml_value(k)


def attribution_path(toml_path: str | FsPath) -> FsPath:
    """Where the attribution of a course's map data is kept: ``<stem>.attribution.txt`` beside its TOML."""
    toml_path = FsPath(toml_path)
    return toml_path.with_name(toml_path.stem + ".attribution.txt")


def save_course(course: Course, toml_path: str | FsPath) -> FsPath:
    """Write ``course`` as ``<stem>.png`` + the TOML at ``toml_path`` (and, when the course has an attribution,
    ``<stem>.attribution.txt``: a map made from others' data ships with their attribution); returns the TOML path."""
    toml_path = FsPath(toml_path)
    image_path = toml_path.with_suffix(".png")
    lut = np.zeros((256, 3), dtype=np.uint8)
    for t in course.terrains:
        lut[t.id] = t.color
    from PIL import Image

    Image.fromarray(lut[course.terrain]).save(image_path, optimize=True)
    lines = [
        "# fairway course map: the PNG holds one pixel per cell, coloured by terrain class.",
        "# Frames: cell (row, col) with row 0 at the top of the image; course metres (x east, y north) from the",
        "# bottom-left corner of the grid. Places are given in course metres.",
        f"name = {_toml_value(course.name)}",
        f"description = {_toml_value(course.description)}",
        f"resolution_m = {_toml_value(course.resolution_m)}",
        f"image = {_toml_value(image_path.name)}",
    ]
    if course.attribution:
        lines.append(f"attribution = {_toml_value(course.attribution)}")
    lines += [
        "",
        "[georef]  # WGS84 of the course origin; rotation = bearing of course +y, degrees clockwise from north",
        f"origin_lat = {_toml_value(course.georef.origin_lat)}",
        f"origin_lon = {_toml_value(course.georef.origin_lon)}",
        f"rotation_deg = {_toml_value(course.georef.rotation_deg)}",
    ]
    for t in course.terrains:
        lines += ["", f"[terrain.{_toml_key(t.name)}]", f"id = {t.id}",
                  f'color = "#{t.color[0]:02x}{t.color[1]:02x}{t.color[2]:02x}"']
        lines.append(f"cost_per_m = {_toml_value(t.cost_per_m)}" if t.passable else "impassable = true")
    for p in course.places.values():
        x, y = course.cell_to_xy(*p.cell)
        lines += ["", f"[places.{_toml_key(p.name)}]", f"x = {_toml_value(x)}", f"y = {_toml_value(y)}",
                  f"kind = {_toml_value(p.kind)}"]
        if p.note:
            lines.append(f"note = {_toml_value(p.note)}")
    toml_path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    if course.attribution:
        attribution_path(toml_path).write_text(
            f"{course.name}: {image_path.name} and {toml_path.name}\n\n{course.attribution}\n", encoding="utf-8")
    return toml_path


def _closest(word: str, names: list[str], n: int, cutoff: float) -> list[str]:
    """What ``difflib.get_close_matches`` returns, but with ties in alphabetical order (it puts them in reverse)."""
    matcher = difflib.SequenceMatcher()
    matcher.set_seq2(word)
    scored = []
    for x in names:
        matcher.set_seq1(x)
        if matcher.real_quick_ratio() >= cutoff and matcher.quick_ratio() >= cutoff and matcher.ratio() >= cutoff:
            scored.append((-matcher.ratio(), x))
    return [x for _, x in sorted(scored)[:n]]
