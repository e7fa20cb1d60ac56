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
    mapgen,
    path_cost,
    segmented_astar,
    shortcut,
    to_waypoints,
)
from planner.segmented import default_block_size, guided_split_points, join_cells, line_split_points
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


def test_block_graph_edges_are_real_moves_and_exact_local_costs():
    from planner.blockgraph import BlockGraph

    from .planner_reference import reference_cost

    rng = np.random.default_rng(4)
    cost = rng.choice([1.0, 3.0, np.inf], size=(24, 30), p=[0.6, 0.3, 0.1])
    grid = CostGrid(cost)
    graph = BlockGraph(grid, 6)
    inside = across = 0
    for u in range(len(graph.cells)):
        for e in range(graph.indptr[u], graph.indptr[u + 1]):
            (ra, ca), (rb, cb) = divmod(int(graph.cells[u]), 30), divmod(int(graph.cells[graph.indices[e]]), 30)
            if (ra // 6, ca // 6) == (rb // 6, cb // 6):
                # Two nodes of one block: the exact cost of the cheapest path that stays inside the block.
                r0, c0 = ra // 6 * 6, ca // 6 * 6
                window = cost[r0 : r0 + 6, c0 : c0 + 6]
                assert graph.weights[e] == pytest.approx(reference_cost(window, (ra - r0, ca - c0), (rb - r0, cb - c0)))
                inside += 1
            else:
                # Across a border: one legal move, costing its length times the cell entered.
                assert max(abs(ra - rb), abs(ca - cb)) == 1
                assert graph.weights[e] == pytest.approx(path_cost(cost, np.array([[ra, ca], [rb, cb]])))
                across += 1
    assert inside > 50 and across > 50


@given(grids(max_side=24), st.integers(2, 6))
def test_coarse_route_costs_a_real_path_and_guided_costs_no_more(case, factor):
    from planner.blockgraph import BlockGraph

    cost, start, goal = case
    grid = CostGrid(cost)
    if not grid.connected(start, goal):
        return
    found = BlockGraph(grid, factor).route(start, goal)
    best = astar(grid, start, goal)
    if found is None:  # same block: no guide needed
        assert (start[0] // factor, start[1] // factor) == (goal[0] // factor, goal[1] // factor)
        return
    cum, total = found.cum, found.cost
    assert total >= best.cost - 1e-9  # the coarse route is a path a cart can drive...
    assert np.all(np.diff(cum) >= 0) and cum[-1] <= total + 1e-9
    guided = segmented_astar(grid, start, goal, segments=4, split="guided", coarse_factor=factor)
    assert guided.cost <= total + 1e-9  # ...and the joined segments cost no more than it


@given(grids(max_side=24), st.integers(2, 6))
def test_a_refined_coarse_route_is_a_legal_path_that_costs_what_the_route_does(case, factor):
    from planner.blockgraph import BlockGraph

    cost, start, goal = case
    grid = CostGrid(cost)
    if not grid.connected(start, goal):
        return
    graph = BlockGraph(grid, factor)
    found = graph.route(start, goal)
    if found is None:
        return
    last = len(found.nodes) - 1
    flat = graph.refine(found, 0, last)
    cells = np.stack(np.divmod(flat, grid.cols), axis=1)
    assert_valid_path(cost, cells, start, goal)  # contiguous 8-neighbour moves, no obstacle, no corner cut
    assert path_cost(grid, cells) == pytest.approx(found.cost)
    # Stretches join where they meet, and each passes the route's nodes at its ends.
    mid = last // 2
    if 0 < mid < last:
        head, tail = graph.refine(found, 0, mid), graph.refine(found, mid, last)
        assert head[-1] == tail[0] == found.cells[mid]
        assert np.array_equal(np.concatenate([head, tail[1:]]), flat)


def test_every_move_across_a_short_entrance_is_a_transition():
    from planner.blockgraph import BlockGraph

    # Walls between 6 x 6 blocks with gaps: two cells across the border of columns 5 | 6, one (of cost 3) across
    # 11 | 12, and a long gap (rows 0-6 of 11 | 12: sparse, only some of its pairs are transitions).
    cost = np.full((12, 18), np.inf)
    cost[:, 0:5] = cost[:, 7:11] = cost[:, 13:18] = 1.0
    cost[1:3, 5:7] = 1.0
    cost[9, 11:13] = 3.0
    cost[0:7, 11:13] = 1.0
    graph = BlockGraph(CostGrid(cost), 6)
    assert graph.EXACT_RUN >= 2
    node = {int(c): i for i, c in enumerate(graph.cells)}
    edges = {(int(graph.cells[u]), int(graph.cells[graph.indices[e]])) for u in range(len(graph.cells))
             for e in range(graph.indptr[u], graph.indptr[u + 1])}
    moves = [(r, 5, r + dr, 6) for r in (1, 2) for dr in (-1, 0, 1) if 1 <= r + dr <= 2] + [(9, 11, 9, 12)]
    for r0, c0, r1, c1 in moves:  # straight across and diagonally: all legal moves of the short gaps
        a, b = r0 * 18 + c0, r1 * 18 + c1
        assert (a, b) in edges and (b, a) in edges
        assert not graph.loose[node[a]] and not graph.loose[node[b]]
    long_nodes = [node[r * 18 + 11] for r in range(7) if r * 18 + 11 in node]
    assert 0 < len(long_nodes) < 7
    assert graph.loose[long_nodes].all()


def test_on_a_maze_the_coarse_route_is_optimal_and_no_segment_is_searched():
    # Every entrance of a maze with two-cell corridors (one-cell walls: blocks of 6 put every border on a wall) is
    # short: every legal move across a border is a transition, so the coarse route is a cheapest path and the
    # guided split takes it as it is.
    from planner.blockgraph import BlockGraph

    cost = mapgen.make("maze", 120, 150, seed=2)
    grid = CostGrid(cost)
    graph = grid.block_graph(6)
    assert isinstance(graph, BlockGraph) and not graph.loose.any()
    cells = np.argwhere(mapgen.main_region(cost))
    rng = np.random.default_rng(3)
    for _ in range(6):
        a, b = (tuple(int(v) for v in cells[i]) for i in rng.integers(len(cells), size=2))
        found = graph.route(a, b)
        if found is None:
            continue
        best = astar(grid, a, b)
        guided = segmented_astar(grid, a, b, segments=6, split="guided", coarse_factor=6)
        assert_valid_path(cost, guided.cells, a, b)
        assert found.cost == pytest.approx(best.cost)
        assert guided.cost == pytest.approx(best.cost)
        assert guided.expanded == found.expanded  # graph nodes only: no cell was searched
        many = segmented_astar(grid, a, b, segments=60, split="guided", coarse_factor=6)  # stretches of a node or two
        assert many.cost == pytest.approx(best.cost)


def corridor_map() -> np.ndarray:
    """Two one-cell corridors through the same row of 6 x 6 blocks, A on each block's row 1 and B on its row 3
    (nearer the block centre), joined only at the west end; A then turns south-east and runs as a staircase two
    cells wide through the corners of blocks."""
    cost = np.full((36, 72), np.inf)
    cost[1, 1:60] = 1.0  # corridor A
    cost[3, 1:60] = 1.0  # corridor B, in the same blocks
    cost[1:4, 1] = 1.0  # joined only at the west end
    for k in range(30):  # A turns and runs diagonally, through block corners
        cost[1 + k, 59 + k // 3 : 61 + k // 3] = 1.0
    return cost


@pytest.mark.parametrize("segments", [2, 4, 6])
def test_guided_follows_a_corridor_beside_another_and_through_block_corners(segments):
    # With one representative cell per block (the graph before entrances), every block's cell was on corridor B
    # and guided N = 4 and 6 were 17-18% over the optimum here; entrances keep the two corridors apart.
    grid = CostGrid(corridor_map())
    start, goal = (1, 8), (30, 68)
    best = astar(grid, start, goal)
    guided = segmented_astar(grid, start, goal, segments=segments, split="guided", coarse_factor=6)
    line = segmented_astar(grid, start, goal, segments=segments, split="line")
    assert_valid_path(grid.cost, guided.cells, start, goal)
    assert guided.cost <= best.cost * 1.02
    assert guided.cost <= line.cost
    assert all(r == 1 for r, c in guided.split_points if c < 59)  # on corridor A, never on B


@pytest.mark.parametrize("family", mapgen.FAMILIES)
def test_guided_stays_within_two_percent_on_every_map_family(family):
    cost = mapgen.make(family, 150, 210, seed=3)
    grid = CostGrid(cost)
    cells = np.argwhere(mapgen.main_region(cost))
    rng = np.random.default_rng(11)
    guided_over, line_over = [], []
    while len(guided_over) < 8:
        a, b = (tuple(int(v) for v in cells[i]) for i in rng.integers(len(cells), size=2))
        if np.hypot(a[0] - b[0], a[1] - b[1]) < 100:
            continue
        best = astar(grid, a, b).cost
        guided = segmented_astar(grid, a, b, segments=6, split="guided", coarse_factor=8)
        assert_valid_path(cost, guided.cells, a, b)
        guided_over.append(guided.cost / best - 1)
        line_over.append(segmented_astar(grid, a, b, segments=6, split="line").cost / best - 1)
    assert max(guided_over) <= 0.02
    assert np.median(guided_over) <= np.median(line_over) + 1e-12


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
    assert grid.grid.block_graph(default_block_size(grid.grid), build=False) is not None  # built once, kept
