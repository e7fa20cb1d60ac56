"""The seeded map generators used by the planner tests and benchmarks (planner.mapgen)."""

from __future__ import annotations

import numpy as np
import pytest

from planner import mapgen


@pytest.mark.parametrize("family", mapgen.FAMILIES)
def test_maps_are_seeded_free_or_blocked_and_mostly_one_region(family):
    a = mapgen.make(family, 140, 200, seed=5)
    assert a.shape == (140, 200) and a.dtype == np.float64
    assert np.array_equal(a, mapgen.make(family, 140, 200, seed=5))  # same seed, same map
    assert not np.array_equal(a, mapgen.make(family, 140, 200, seed=6))
    assert set(np.unique(a)) <= {1.0, np.inf}
    free = np.isfinite(a)
    assert 0.1 < free.mean() < 0.9
    assert mapgen.main_region(a).sum() >= 0.5 * free.sum()


def test_maze_corridors_are_two_cells_wide_and_caves_have_one_cell_corridors():
    maze = np.isfinite(mapgen.maze(90, 120, seed=1))
    # Every free cell of the maze lies in a free 2 x 2 square (a two-cell corridor), and no 3 x 3 square is free.
    sq2 = maze[:-1, :-1] & maze[1:, :-1] & maze[:-1, 1:] & maze[1:, 1:]
    covered = np.zeros_like(maze)
    for dr in (0, 1):
        for dc in (0, 1):
            covered[dr : dr + sq2.shape[0], dc : dc + sq2.shape[1]] |= sq2
    assert np.array_equal(covered, maze)
    assert not (sq2[:-1, :-1] & sq2[1:, 1:] & sq2[:-1, 1:] & sq2[1:, :-1]).any()
    caves = np.isfinite(mapgen.caves(200, 300, seed=2))
    # A free cell with both vertical neighbours blocked lies in a one-cell (east-west) corridor.
    narrow = caves[1:-1, 1:-1] & ~caves[:-2, 1:-1] & ~caves[2:, 1:-1]
    assert narrow.sum() > 50


def test_unknown_family_is_refused():
    with pytest.raises(ValueError, match="map family must be one of"):
        mapgen.make("swamp", 10, 10)
