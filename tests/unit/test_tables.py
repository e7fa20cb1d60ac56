"""The planner's table cache (planner.tables): round trips, keys, and corrupt, partial or unwritable files."""

from __future__ import annotations

import logging
import os

import numpy as np
import pytest

from planner import CostGrid, astar, load_course, mapgen, tables
from planner.blockgraph import BlockGraph
from planner.course import Course
from planner.tables import TableCache, course_digest


@pytest.fixture
def cache(tmp_path):
    return TableCache(tmp_path / "cache")


def small_course() -> Course:
    return load_course("paper-75x120")


def test_planning_grid_read_back_is_the_one_built(cache):
    built = Course(**{k: getattr(small_course(), k) for k in ("name", "resolution_m", "terrain", "terrains", "georef",
                                                              "places")}).planning_grid(cache=cache)
    assert cache.misses == 1 and cache.hits == 0
    again = small_course().planning_grid(cache=cache)  # a fresh course object: nothing kept in memory
    assert cache.hits == 1
    assert np.array_equal(again.cost, built.cost)
    assert np.array_equal(again.grid.components, built.grid.components)
    assert again.main_component == built.main_component
    assert again.place_cells == built.place_cells and again.snapped == built.snapped


def test_landmarks_and_block_graph_read_back_give_the_same_searches(cache):
    cost = mapgen.make("caves", 90, 120, seed=4)
    grid = CostGrid(cost)
    lm = grid.prepare_landmarks(3, cache=cache)
    graph = grid.block_graph(8, cache=cache)
    other = CostGrid(cost.copy())  # same content, new object: keyed by content
    lm2 = other.prepare_landmarks(3, cache=cache)
    graph2 = other.block_graph(8, cache=cache)
    assert cache.hits == 2 and cache.misses == 2
    assert np.array_equal(lm.table, lm2.table) and lm.cells == lm2.cells
    for name in BlockGraph.TABLES:
        assert np.array_equal(getattr(graph, name), getattr(graph2, name)), name
    cells = np.argwhere(mapgen.main_region(cost))
    a, b = (tuple(int(v) for v in cells[i]) for i in (0, len(cells) - 1))
    assert astar(other, a, b, heuristic="landmarks").cost == pytest.approx(astar(grid, a, b, heuristic="octile").cost)
    r1, r2 = graph.route(a, b), graph2.route(a, b)
    assert np.array_equal(r1.cells, r2.cells) and r1.cost == r2.cost


def test_a_changed_course_or_footprint_is_a_different_key(cache):
    course = small_course()
    course.planning_grid(cache=cache)
    changed = small_course()
    changed.terrain[10, 10] = 1 - changed.terrain[10, 10]  # one cell: obstacle <-> free
    assert course_digest(changed) != course_digest(course)
    changed.planning_grid(cache=cache)
    small_course().planning_grid(0.7, 0.3, cache=cache)
    assert cache.misses == 3 and cache.hits == 0
    assert len(list(cache.directory.glob("planning-grid-*.npz"))) == 3


@pytest.mark.parametrize("damage", ["flip", "truncate", "empty", "other-key"])
def test_a_corrupt_or_partial_file_is_rebuilt_not_trusted(cache, damage, caplog):
    grid = CostGrid(mapgen.make("maze", 60, 80, seed=2))
    first = grid.prepare_landmarks(2, cache=cache)
    path = cache.path("landmarks", f"{grid.digest}-2")
    data = path.read_bytes()
    if damage == "flip":  # a bit flipped inside the table's data: the member's CRC no longer matches
        i = len(data) // 2
        path.write_bytes(data[:i] + bytes([data[i] ^ 0x40]) + data[i + 1 :])
    elif damage == "truncate":  # a write cut short (as if the rename had not protected it)
        path.write_bytes(data[: len(data) // 3])
    elif damage == "empty":
        path.write_bytes(b"")
    else:  # a sound file that was written for another key (renamed by hand)
        other = CostGrid(mapgen.make("maze", 60, 80, seed=3))
        other.prepare_landmarks(2, cache=cache)
        os.replace(cache.path("landmarks", f"{other.digest}-2"), path)
    with caplog.at_level(logging.WARNING, logger="planner.tables"):
        again = CostGrid(grid.cost.copy()).prepare_landmarks(2, cache=cache)
    assert "ignoring the cached landmarks table" in caplog.text
    assert np.array_equal(again.table, first.table)  # rebuilt...
    assert cache.load("landmarks", f"{grid.digest}-2") is not None  # ...and written again, soundly


def test_writes_leave_no_temporary_files_and_an_unwritable_directory_only_costs_speed(tmp_path, caplog):
    cache = TableCache(tmp_path / "c")
    grid = CostGrid(mapgen.make("open", 40, 50, seed=1))
    grid.prepare_landmarks(1, cache=cache)
    assert [p.name for p in cache.directory.iterdir() if not p.name.endswith(".npz")] == []
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    with caplog.at_level(logging.WARNING, logger="planner.tables"):
        lm = CostGrid(mapgen.make("open", 40, 50, seed=9)).prepare_landmarks(1, cache=TableCache(blocked / "sub"))
    assert lm.table.shape[1] == 2
    assert "could not cache the landmarks table" in caplog.text


def test_cache_directory_comes_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("FAIRWAY_CACHE", str(tmp_path / "here"))
    assert tables.default_cache_dir() == tmp_path / "here"
    monkeypatch.delenv("FAIRWAY_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert tables.default_cache_dir() == tmp_path / "xdg" / "fairway"
    assert TableCache().directory == tmp_path / "xdg" / "fairway"
    assert TableCache(tmp_path / "x").directory == tmp_path / "x"
