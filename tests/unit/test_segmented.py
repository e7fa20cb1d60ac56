"""Segmented A* (the paper's straight-line split points and guided ones), joining, and smoothing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner import (
    CostGrid,
    NoPathError,
    PlanningError,
    astar,
    load_course,
    segmented_astar,
    shortcut,
    to_waypoints,
)
from planner.segmented import guided_split_points, join_cells, line_split_points
from planner.smoothing import polyline_cost

from .planner_reference import assert_valid_path
from .test_search import grids


@given(grids(max_side=20), st.integers(1, 7), st.sampled_from(["line", "guided"]))
def test_segmented_paths_are_valid_and_never_beat_optimal(case, n, split):
    cost, start, goal = case
    try:
        best = astar(cost, start, goal)
    except NoPathError:
        with pytest.raises(NoPathError):
            segmented_astar(cost, start, goal, segments=n, split=split)
        return
    path = segmented_astar(cost, start, goal, segments=n, split=split)
    total = assert_valid_path(cost, path.cells, start, goal)
    assert path.cost == pytest.approx(total, rel=1e-12)
    assert path.cost >= best.cost - 1e-9


def test_line_split_points_are_the_papers():
    grid = CostGrid(np.ones((100, 100)))
    assert line_split_points(grid, (0, 0), (90, 60), 3) == [(30, 20), (60, 40)]
    assert line_split_points(grid, (0, 0), (99, 99), 1) == []


def test_blocked_line_split_point_moves_to_the_nearest_passable_cell():
    cost = np.ones((41, 41))
    cost[15:26, 15:26] = np.inf  # the midpoint (20, 20) is in a block 11 cells wide
    grid = CostGrid(cost)
    (p,) = line_split_points(grid, (0, 0), (40, 40), 2)
    assert grid.passable(p)
    assert np.hypot(p[0] - 20, p[1] - 20) == pytest.approx(6.0)  # nearest free cells are 6 away, e.g. (14, 20)


def test_unreachable_split_point_is_dropped_not_fatal():
    cost = np.ones((30, 30))
    cost[10:20, 10:20] = np.inf
    cost[14:16, 14:16] = 1.0  # a passable pocket sealed inside the block, right on the start-goal line
    path = segmented_astar(cost, (0, 0), (29, 29), segments=2)
    assert_valid_path(cost, path.cells, (0, 0), (29, 29))
    assert path.split_points == ()


def test_join_cells_erases_loops():
    a = np.array([[0, 0], [0, 1], [0, 2], [1, 2]])
    b = np.array([[1, 2], [1, 1], [0, 1], [0, 0], [1, 0]])
    out = join_cells([a, b])
    assert [tuple(c) for c in out.tolist()] == [(0, 0), (1, 0)]


def test_guided_split_points_follow_the_route_around_a_lake():
    cost = np.full((120, 120), 3.0)
    cost[20:100, 30:90] = np.inf  # a lake between start and goal
    cost[5:115, 10] = 1.0  # a cheap cart path around its west side
    cost[5, 10:110] = 1.0
    cost[115, 10:110] = 1.0
    grid = CostGrid(cost)
    start, goal = (60, 10), (60, 110)
    best = astar(grid, start, goal)
    guided = segmented_astar(grid, start, goal, segments=4, split="guided")
    line = segmented_astar(grid, start, goal, segments=4, split="line")
    assert guided.cost <= best.cost * 1.02
    assert line.cost > guided.cost
    points, _ = guided_split_points(grid, start, goal, 4)
    assert len(points) == 3 and all(grid.passable(p) for p in points)


def test_segment_count_and_split_are_validated():
    with pytest.raises(PlanningError, match="segments must be a positive integer"):
        segmented_astar(np.ones((3, 3)), (0, 0), (2, 2), segments=0)
    with pytest.raises(PlanningError, match="split must be one of"):
        segmented_astar(np.ones((3, 3)), (0, 0), (2, 2), split="zigzag")


def test_guided_on_the_default_course_is_close_to_optimal():
    grid = load_course("default").planning_grid()
    best = astar(grid, "clubhouse", "green-6")
    path = segmented_astar(grid, "clubhouse", "green-6", segments=6, split="guided")
    assert path.cost <= best.cost * 1.02
    assert path.expanded < best.expanded


def test_shortcut_is_passable_and_no_dearer():
    grid = load_course("default").planning_grid()
    path = astar(grid, "tee-1", "green-3")
    verts = shortcut(grid, path)
    assert len(verts) < len(path) / 4
    assert tuple(verts[0]) == path.start and tuple(verts[-1]) == path.goal
    assert polyline_cost(grid, verts) <= path.cost + 1e-6


def test_shortcut_never_crosses_a_wall_or_cuts_a_corner():
    cost = np.ones((10, 10))
    cost[0:8, 5] = np.inf
    path = astar(cost, (0, 0), (0, 9))
    verts = shortcut(cost, path)
    assert np.isfinite(polyline_cost(cost, verts))
    diagonal_corner = np.ones((3, 3))
    diagonal_corner[0, 1] = diagonal_corner[1, 0] = np.inf
    assert np.isinf(polyline_cost(diagonal_corner, np.array([[1, 1], [0, 0]])))
    assert np.isinf(polyline_cost(diagonal_corner, np.array([[0, 0], [2, 2]])))


def test_waypoints_are_in_course_metres_with_headings():
    course = load_course("default")
    verts = np.array([[700, 10], [700, 20], [690, 20]])
    wp = to_waypoints(course, verts)
    assert wp[0, :2].tolist() == [10.5, 19.5]
    assert wp[0, 2] == pytest.approx(0.0)  # east
    assert wp[1, 2] == pytest.approx(np.pi / 2)  # north (row decreases = y increases)
    assert wp[2, 2] == pytest.approx(np.pi / 2)
    dense = to_waypoints(course, verts, spacing_m=2.0)
    steps = np.hypot(*np.diff(dense[:, :2], axis=0).T)
    assert steps.max() <= 2.0 + 1e-9 and len(dense) == 11


def test_block_graph_edges_are_exact_local_costs():
    from planner.blockgraph import BlockGraph

    from .planner_reference import reference_cost

    rng = np.random.default_rng(4)
    cost = rng.choice([1.0, 3.0, np.inf], size=(24, 30), p=[0.6, 0.3, 0.1])
    grid = CostGrid(cost)
    graph = BlockGraph(grid, 6)
    checked = 0
    for u in range(len(graph.cells)):
        for e in range(graph.indptr[u], graph.indptr[u + 1]):
            v = graph.indices[e]
            (ra, ca), (rb, cb) = graph.cells[u], graph.cells[v]
            # The local search may use the rectangle of blocks spanned by the pair (2 blocks, or 2 x 2 for a
            # diagonal pair) and nothing outside it.
            r_lo, c_lo = min(ra // 6, rb // 6) * 6, min(ca // 6, cb // 6) * 6
            r_hi, c_hi = (max(ra // 6, rb // 6) + 1) * 6, (max(ca // 6, cb // 6) + 1) * 6
            window = cost[r_lo:r_hi, c_lo:c_hi]
            ref = reference_cost(window, (ra - r_lo, ca - c_lo), (rb - r_lo, cb - c_lo))
            assert graph.weights[e] == pytest.approx(ref, rel=1e-9)
            checked += 1
    assert checked > 20


def test_guided_with_the_block_graph_stays_within_two_percent():
    grid = load_course("default").planning_grid()
    rng = np.random.default_rng(8)
    cells = np.argwhere(grid.grid.components == grid.main_component)
    worst = 0.0
    for _ in range(12):
        a, b = (tuple(int(v) for v in cells[i]) for i in rng.integers(len(cells), size=2))
        best = astar(grid, a, b)
        path = segmented_astar(grid, a, b, segments=6, split="guided")
        assert_valid_path(grid.cost, path.cells, a, b)
        worst = max(worst, path.cost / best.cost - 1)
    assert worst <= 0.02
    assert grid.grid.block_graph(6) is not None  # built on first use for a course grid, then cached
