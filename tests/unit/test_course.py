"""Course maps: files, frames, georeference, places, footprint inflation and the deterministic generator."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
from PIL import Image

from planner import (
    Course,
    CourseError,
    GeoReference,
    Place,
    Terrain,
    UnknownPlaceError,
    inflate,
    load_course,
    save_course,
)
from planner.generator import GENERATORS, PAPER_QUERIES

TERRAINS = (Terrain(0, "grass", (0, 200, 0), 2.0), Terrain(1, "path", (128, 128, 128), 1.0),
            Terrain(2, "water", (0, 0, 255), math.inf))


def small_course(**kw) -> Course:
    grid = np.zeros((20, 30), dtype=np.uint8)
    grid[10, :] = 1
    grid[2:6, 5:12] = 2
    args = dict(name="small", resolution_m=0.5, terrain=grid, terrains=TERRAINS,
                georef=GeoReference(46.5, 6.6, 30.0), places={"a": Place("a", (10, 0)), "b": Place("b", (10, 29))})
    args.update(kw)
    return Course(**args)


def test_save_and_load_round_trip(tmp_path):
    course = small_course()
    save_course(course, tmp_path / "small.toml")
    back = load_course(tmp_path / "small.toml")
    assert back.name == "small" and back.resolution_m == 0.5
    assert np.array_equal(back.terrain, course.terrain)
    assert back.terrains == course.terrains
    assert back.georef == course.georef
    assert back.places == course.places
    assert np.array_equal(back.cost, course.cost)


def test_the_terrain_is_read_back_from_a_table_cache_and_a_changed_map_is_decoded_again(tmp_path):
    """A dispatcher reads a course's terrain from its table cache instead of decoding the PNG; the key is the
    files' bytes, so an edited map image (or TOML) is decoded again, never served stale."""
    from planner.tables import TableCache

    course = small_course()
    save_course(course, tmp_path / "small.toml")
    cache = TableCache(tmp_path / "cache")
    first = load_course(tmp_path / "small.toml", cache=cache)
    again = load_course(tmp_path / "small.toml", cache=cache)
    assert (cache.misses, cache.hits) == (1, 1)
    assert np.array_equal(again.terrain, course.terrain) and again.terrain.dtype == first.terrain.dtype
    image = np.asarray(Image.open(tmp_path / "small.png").convert("RGB")).copy()
    image[0, 0] = TERRAINS[2].color  # a pixel of water where there was grass
    Image.fromarray(image).save(tmp_path / "small.png")
    edited = load_course(tmp_path / "small.toml", cache=cache)
    assert (cache.misses, cache.hits) == (2, 1)
    assert edited.terrain[0, 0] == 2 and np.array_equal(edited.terrain[1:], course.terrain[1:])


def test_builtin_courses_load():
    default = load_course("default")
    assert default.cols >= 1000 and default.rows >= 700
    kinds = {p.kind for p in default.places.values()}
    assert {"tee", "green", "clubhouse", "halfway_hut", "charger"} <= kinds
    assert {f"tee-{k}" for k in range(1, 10)} <= set(default.places)
    names = {t.name for t in default.terrains}
    assert {"cart_path", "rough", "green", "bunker", "water", "trees", "bridge"} <= names
    cost = {t.name: t.cost_per_m for t in default.terrains}
    assert cost["cart_path"] < cost["rough"] and all(math.isinf(cost[n]) for n in ("green", "bunker", "water"))
    paper = load_course("paper-75x120")
    assert paper.shape == (75, 120)
    for s, g in PAPER_QUERIES:
        assert np.isfinite(paper.cost[s]) and np.isfinite(paper.cost[g])


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_generator_is_deterministic_and_matches_the_shipped_files(name, tmp_path):
    a = GENERATORS[name]()
    b = GENERATORS[name]()
    assert np.array_equal(a.terrain, b.terrain) and a.places == b.places
    save_course(a, tmp_path / f"{name}.toml")
    shipped = load_course(name)
    fresh = load_course(tmp_path / f"{name}.toml")
    assert np.array_equal(fresh.terrain, shipped.terrain), "planner/data is stale: run `make courses`"
    assert fresh.places == shipped.places


def test_default_course_places_are_all_reachable_from_the_clubhouse():
    course = load_course("default")
    grid = course.planning_grid()
    home = grid.cell_of("clubhouse")
    for name in course.places:
        assert grid.grid.connected(home, grid.cell_of(name)), name


def test_cell_xy_round_trip_and_frame():
    course = small_course()
    # Row 0 is the top; y grows upward from the bottom-left corner.
    assert course.cell_to_xy(19, 0) == (0.25, 0.25)
    assert course.cell_to_xy(0, 29) == (14.75, 9.75)
    rows, cols = np.meshgrid(np.arange(course.rows), np.arange(course.cols), indexing="ij")
    x, y = course.cell_to_xy(rows, cols)
    r2, c2 = course.xy_to_cell(x, y)
    assert np.array_equal(r2, rows) and np.array_equal(c2, cols)


@pytest.mark.parametrize("rotation", [0.0, 12.0, -75.0, 180.0])
def test_latlon_round_trip(rotation):
    geo = GeoReference(46.5163, 6.6290, rotation)
    x = np.array([0.0, 10.0, 999.5, 250.25, -30.0])
    y = np.array([0.0, 700.0, 5.0, 333.3, 80.0])
    lat, lon = geo.to_latlon(x, y)
    x2, y2 = geo.from_latlon(lat, lon)
    np.testing.assert_allclose(x2, x, atol=1e-4)
    np.testing.assert_allclose(y2, y, atol=1e-4)


def test_georeference_direction_and_scale():
    geo = GeoReference(46.5, 6.6, 0.0)
    lat0, lon0 = geo.to_latlon(0.0, 0.0)
    assert (lat0, lon0) == pytest.approx((46.5, 6.6), abs=1e-12)
    lat_n, lon_n = geo.to_latlon(0.0, 1000.0)
    # One kilometre north is about 0.008998 degrees of latitude at 46.5 N (WGS84 meridian radius 6.367e6 m).
    assert lat_n - 46.5 == pytest.approx(1000.0 / 6367_000 * 180 / math.pi, rel=5e-3)
    assert lon_n == pytest.approx(6.6, abs=1e-9)
    rotated = GeoReference(46.5, 6.6, 90.0)  # course +y points east
    lat_e, lon_e = rotated.to_latlon(0.0, 1000.0)
    assert lat_e == pytest.approx(46.5, abs=1e-4) and lon_e > 6.6


def test_unknown_place_lists_nearest_names():
    course = load_course("default")
    with pytest.raises(UnknownPlaceError) as info:
        course.place("tee-77")
    assert "tee-7" in info.value.suggestions
    assert "did you mean" in str(info.value)
    with pytest.raises(UnknownPlaceError) as info:
        course.place("Clubhous")
    assert info.value.suggestions[0] == "clubhouse"
    # equally close names come in alphabetical order (difflib alone gives tee-9, tee-8, tee-7)
    assert course.suggest_places("tee-") == ["tee-1", "tee-2", "tee-3"]
    assert course.suggest_places("tee-77") == ["tee-7", "tee-1", "tee-2"]
    assert course.suggest_places("Tee 77") == ["tee-7", "tee-1", "tee-2"]  # spelled without regard to case, spaces
    assert course.suggest_places("zzz") == []  # nothing close: no suggestion (the error lists the places instead)


def _write(tmp_path, toml_text, image=None):
    if image is None:
        image = np.zeros((4, 6, 3), dtype=np.uint8)
        image[...] = (0, 200, 0)
    Image.fromarray(image).save(tmp_path / "c.png")
    path = tmp_path / "c.toml"
    path.write_text(toml_text)
    return path


BASE = """name = "c"
resolution_m = 1.0
image = "c.png"
[georef]
origin_lat = 46.5
origin_lon = 6.6
[terrain.grass]
id = 0
color = "#00c800"
cost_per_m = 2.0
[terrain.water]
id = 1
color = "#0000ff"
impassable = true
"""


def test_bad_files_name_the_file_and_the_problem(tmp_path):
    image = np.zeros((4, 6, 3), dtype=np.uint8)
    image[...] = (0, 200, 0)
    image[2, 3] = (9, 9, 9)
    path = _write(tmp_path, BASE, image)
    with pytest.raises(CourseError, match=r"c\.png: unknown colour #090909 at pixel \(2, 3\)"):
        load_course(path)
    path = _write(tmp_path, BASE + "[places.far]\nx = 50.0\ny = 1.0\n")
    with pytest.raises(CourseError, match=r"c\.toml: place 'far' at cell \(2, 50\) is outside the 4 x 6 grid"):
        load_course(path)
    image = np.zeros((4, 6, 3), dtype=np.uint8)
    image[...] = (0, 0, 255)
    path = _write(tmp_path, BASE + "[places.wet]\nx = 1.5\ny = 1.5\n", image)
    with pytest.raises(CourseError, match=r"place 'wet' at cell \(2, 1\) is on impassable water"):
        load_course(path)
    path = _write(tmp_path, BASE.replace("resolution_m = 1.0", "resolution_m = -1"))
    with pytest.raises(CourseError, match="resolution_m must be a positive number"):
        load_course(path)
    path = _write(tmp_path, BASE.replace('color = "#0000ff"', 'color = "blue"'))
    with pytest.raises(CourseError, match=r"\[terrain.water\]: colour must look like"):
        load_course(path)
    path = _write(tmp_path, BASE.replace("origin_lat = 46.5\n", ""))
    with pytest.raises(CourseError, match="missing 'origin_lat'"):
        load_course(path)
    path = _write(tmp_path, "name = [")
    with pytest.raises(CourseError, match="not valid TOML"):
        load_course(path)
    with pytest.raises(CourseError, match="neither a built-in course"):
        load_course(tmp_path / "missing.toml")


def test_inflation_keeps_the_cart_clear_of_obstacles():
    cost = np.ones((21, 21))
    cost[10, 10] = np.inf
    out = inflate(cost, radius_m=0.9, resolution_m=1.0)
    # Neighbours of the obstacle (0.5 m and 0.71 m from its edge or corner) are blocked; two cells away is free.
    assert np.isinf(out[10, 11]) and np.isinf(out[11, 11]) and np.isinf(out[9, 10]) and np.isinf(out[9, 9])
    assert np.isfinite(out[10, 12]) and np.isfinite(out[12, 11]) and np.isfinite(out[12, 12])
    # The map edge counts as an obstacle.
    assert np.isinf(out[0, 5]) and np.isfinite(out[1, 5])
    # Nothing passable was made cheaper or dearer.
    assert np.all(out[np.isfinite(out)] == 1.0)


def test_place_inside_the_inflation_is_snapped_to_a_reachable_cell():
    grid = np.zeros((20, 30), dtype=np.uint8)
    grid[:, 15] = 2  # a wall of water; the place sits right against it
    course = small_course(terrain=grid, places={"edge": Place("edge", (10, 14)), "far": Place("far", (10, 2))})
    pg = course.planning_grid(half_width_m=0.6, margin_m=0.3)
    assert "edge" in pg.snapped
    drawn, snapped, dist = pg.snapped["edge"]
    assert drawn == (10, 14)
    assert pg.grid.passable(snapped) and pg.grid.connected(snapped, pg.cell_of("far"))
    assert dist == pytest.approx(math.hypot(snapped[0] - 10, snapped[1] - 14) * 0.5)
    assert "far" not in pg.snapped


def test_builtin_files_are_package_data(tmp_path):
    # A copy elsewhere loads the same (image resolved next to the TOML, not the cwd).
    from planner.course import DATA_DIR

    shutil.copy(DATA_DIR / "paper-75x120.toml", tmp_path)
    shutil.copy(DATA_DIR / "paper-75x120.png", tmp_path)
    assert np.array_equal(load_course(tmp_path / "paper-75x120.toml").terrain, load_course("paper-75x120").terrain)
