"""Exact A*, distance fields and costs_to against an independent reference (scipy's Dijkstra)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner import (
    CostGrid,
    CostGridError,
    ImpassableError,
    NoPathError,
    OutsideGridError,
    PlanningError,
    _kernels,
    astar,
    costs_to,
    distance_field,
    path_cost,
    workspace,
)
from planner.workspace import Workspace

from .planner_reference import assert_valid_path, reference_cost, reference_field


@st.composite
def grids(draw, max_side=14):
    rows = draw(st.integers(2, max_side))
    cols = draw(st.integers(2, max_side))
    seed = draw(st.integers(0, 2**32 - 1))
    blocked = draw(st.floats(0.0, 0.45))
    rng = np.random.default_rng(seed)
    cost = rng.choice([1.0, 1.5, 3.0, 7.25], size=(rows, cols))
    cost[rng.random((rows, cols)) < blocked] = np.inf
    free = np.argwhere(np.isfinite(cost))
    if len(free) < 2:
        cost[0, 0] = cost[-1, -1] = 1.0
        free = np.argwhere(np.isfinite(cost))
    i, j = rng.choice(len(free), size=2, replace=False)
    return cost, tuple(int(v) for v in free[i]), tuple(int(v) for v in free[j])


@given(grids())
def test_astar_is_optimal_and_valid(case):
    cost, start, goal = case
    ref = reference_cost(cost, start, goal)
    if not np.isfinite(ref):
        with pytest.raises(NoPathError):
            astar(cost, start, goal)
        return
    path = astar(cost, start, goal)
    total = assert_valid_path(cost, path.cells, start, goal)
    assert path.cost == pytest.approx(total, rel=1e-12, abs=1e-12)
    assert path.cost == pytest.approx(ref, rel=1e-9, abs=1e-9)
    assert path.expanded >= len(path)


@given(grids())
def test_distance_field_matches_reference(case):
    cost, start, _ = case
    field = distance_field(cost, start)
    ref = reference_field(cost, start)
    assert np.array_equal(np.isfinite(field), np.isfinite(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(field[fin], ref[fin], rtol=1e-9, atol=1e-9)


@given(grids())
def test_reverse_field_and_costs_to_give_cost_to_the_source(case):
    cost, start, goal = case
    rev = distance_field(cost, goal, reverse=True)
    want = reference_cost(cost, start, goal)
    assert rev[start] == pytest.approx(want, rel=1e-9, abs=1e-9) if np.isfinite(want) else np.isinf(rev[start])
    free = [tuple(int(v) for v in c) for c in np.argwhere(np.isfinite(cost))[:6]]
    got = costs_to(cost, [*free, start], goal)
    for cell, value in zip([*free, start], got, strict=True):
        ref = reference_cost(cost, cell, goal)
        if np.isfinite(ref):
            assert value == pytest.approx(ref, rel=1e-9, abs=1e-9)
        else:
            assert np.isinf(value)


def test_costs_to_skips_outside_and_blocked_cells():
    cost = np.ones((4, 4))
    cost[1, 1] = np.inf
    got = costs_to(cost, [(0, 0), (1, 1), (9, 9), (3, 3)], (3, 3))
    assert np.isinf(got[1]) and np.isinf(got[2])
    assert got[3] == 0.0
    assert got[0] == pytest.approx(reference_cost(cost, (0, 0), (3, 3)), rel=1e-9)


def test_no_corner_cutting_between_two_blocked_cells():
    cost = np.array([[1.0, np.inf], [np.inf, 1.0]])
    with pytest.raises(NoPathError, match=r"\(0, 0\).*\(1, 1\)"):
        astar(cost, (0, 0), (1, 1))


def test_diagonal_only_where_both_sides_are_open():
    cost = np.ones((3, 3))
    cost[0, 1] = np.inf
    path = astar(cost, (0, 0), (1, 1))
    # The diagonal (0,0)->(1,1) would cut the corner of (0,1): the path must go via (1,0).
    assert [tuple(c) for c in path.cells.tolist()] == [(0, 0), (1, 0), (1, 1)]
    assert path.cost == pytest.approx(2.0)


def test_straight_and_diagonal_costs():
    cost = np.full((5, 5), 2.0)
    assert astar(cost, (0, 0), (0, 4)).cost == pytest.approx(8.0)
    assert astar(cost, (0, 0), (4, 4)).cost == pytest.approx(8 * np.sqrt(2))
    assert astar(cost, (2, 2), (2, 2)).cost == 0.0


def test_ties_are_broken_deterministically():
    cost = np.ones((30, 30))
    first = astar(cost, (0, 0), (29, 17)).cells
    for _ in range(3):
        assert np.array_equal(astar(cost, (0, 0), (29, 17)).cells, first)


@pytest.mark.parametrize(
    ("start", "goal", "error", "pattern"),
    [
        ((-1, 0), (2, 2), OutsideGridError, r"start cell \(-1, 0\) is outside the 4 x 5 grid"),
        ((0, 0), (4, 0), OutsideGridError, r"goal cell \(4, 0\) is outside"),
        ((1, 1), (2, 2), ImpassableError, r"start cell \(1, 1\) is impassable"),
        ((0, 0), (1, 1), ImpassableError, r"goal cell \(1, 1\) is impassable"),
        (("a", 0), (1, 1), OutsideGridError, r"not a \(row, col\) cell"),
    ],
)
def test_errors_name_the_cell(start, goal, error, pattern):
    cost = np.ones((4, 5))
    cost[1, 1] = np.inf
    with pytest.raises(error, match=pattern):
        astar(cost, start, goal)
    assert issubclass(error, PlanningError)


def test_walled_off_goal_raises_no_path():
    cost = np.ones((6, 6))
    cost[:, 3] = np.inf
    with pytest.raises(NoPathError, match=r"no path from cell \(0, 0\) to cell \(5, 5\)"):
        astar(cost, (0, 0), (5, 5))


@pytest.mark.parametrize("bad", [np.array([[1.0, np.nan]]), np.array([[1.0, -2.0]]), np.ones(3), np.array([["a"]])])
def test_bad_cost_grids_are_rejected(bad):
    with pytest.raises(CostGridError):
        astar(bad, (0, 0), (0, 0))


def test_path_cost_recomputes_and_flags_illegal_steps():
    cost = np.ones((3, 3))
    assert path_cost(cost, np.array([[0, 0], [1, 1], [2, 2]])) == pytest.approx(2 * np.sqrt(2))
    assert np.isinf(path_cost(cost, np.array([[0, 0], [2, 2]])))


def test_workspace_is_reused_and_heap_grows_on_demand(monkeypatch):
    ws = Workspace(100)
    arrays = (ws.g, ws.stamp)
    ws.ensure(50)
    assert ws.g is arrays[0] and ws.stamp is arrays[1]
    # A search that needs a bigger heap than the workspace holds grows it and reruns, with the same answer.
    grows = []
    original = Workspace.grow_heap
    monkeypatch.setattr(Workspace, "grow_heap", lambda self: (grows.append(self.heap_n.size), original(self)))
    rng = np.random.default_rng(3)
    cost = rng.choice([1.0, 50.0], size=(120, 120))
    result = {}

    def run():  # a fresh thread has a fresh, minimal workspace
        workspace.get(cost.size).resize_queue(16)
        result["path"] = astar(CostGrid(cost), (0, 0), (119, 119))

    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert grows, "the heap never had to grow"
    assert result["path"].cost == pytest.approx(reference_cost(cost, (0, 0), (119, 119)), rel=1e-9)


@given(grids(max_side=16))
def test_landmark_heuristic_keeps_astar_optimal(case):
    cost, start, goal = case
    grid = CostGrid(cost)
    grid.prepare_landmarks(count=3)
    ref = reference_cost(cost, start, goal)
    if not np.isfinite(ref):
        with pytest.raises(NoPathError):
            astar(grid, start, goal, heuristic="landmarks")
        return
    path = astar(grid, start, goal, heuristic="landmarks")
    assert_valid_path(cost, path.cells, start, goal)
    assert path.cost == pytest.approx(ref, rel=1e-9, abs=1e-9)


def test_landmarks_expand_fewer_cells_on_the_course():
    from planner import load_course

    grid = load_course("default").planning_grid().grid
    course = load_course("default")
    start, goal = course.planning_grid().cell_of("charger-1"), course.planning_grid().cell_of("green-6")
    plain = astar(grid, start, goal, heuristic="octile")
    grid.prepare_landmarks(count=4)
    try:
        alt = astar(grid, start, goal)  # auto: uses the landmarks now
        assert alt.cost == pytest.approx(plain.cost, rel=1e-9)
        assert alt.expanded < 0.8 * plain.expanded
    finally:
        grid.landmarks = None  # the course is cached: leave it as other tests expect


def test_landmark_heuristic_must_be_prepared():
    with pytest.raises(PlanningError, match="prepare_landmarks"):
        astar(np.ones((3, 3)), (0, 0), (2, 2), heuristic="landmarks")
    with pytest.raises(PlanningError, match="heuristic must be one of"):
        astar(np.ones((3, 3)), (0, 0), (2, 2), heuristic="magic")


def test_search_queue_widens_its_buckets_when_a_move_jumps_past_the_ring(monkeypatch):
    rng = np.random.default_rng(5)
    cost = rng.choice([1.0, 7.0, np.inf], size=(40, 50), p=[0.6, 0.3, 0.1])
    cost[0, 0] = cost[39, 49] = 1.0
    grid = CostGrid(cost)
    # Buckets far too fine: one move jumps past the whole ring, so the kernel must report it and be rerun with
    # wider buckets, and still give the exact answer.
    monkeypatch.setattr(CostGrid, "bucket_scale", lambda self, mode: 1.0e6)
    scales = []
    original = _kernels.search_kernel
    monkeypatch.setattr(_kernels, "search_kernel", lambda *a: (scales.append(a[11]), original(*a))[1])
    field = distance_field(grid, (0, 0))
    assert len(set(scales)) > 2  # widened (halved) several times
    ref = reference_field(cost, (0, 0))
    assert np.array_equal(np.isfinite(field), np.isfinite(ref))
    assert np.allclose(field[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-9)
    if np.isfinite(ref[39, 49]):
        assert astar(grid, (0, 0), (39, 49), heuristic="octile").cost == pytest.approx(ref[39, 49], rel=1e-9)


@pytest.mark.parametrize("heuristic", ["octile", "landmarks"])
def test_a_fenced_search_never_enters_the_fence_and_is_optimal_inside_it(heuristic):
    from planner.search import _run_astar

    rng = np.random.default_rng(9)
    cost = rng.choice([1.0, 3.0, np.inf], size=(30, 40), p=[0.7, 0.2, 0.1])
    cost[0, 0] = cost[29, 39] = 1.0
    fence = np.array([r * 40 + 20 for r in range(0, 25)] + [25 * 40 + c for c in range(5, 21)], dtype=np.int64)
    walled = cost.copy()
    walled.flat[fence] = np.inf
    ref = reference_cost(walled, (0, 0), (29, 39))
    grid = CostGrid(cost)
    if heuristic == "landmarks":
        grid.prepare_landmarks(count=4)
    if not np.isfinite(ref):
        with pytest.raises(NoPathError):
            _run_astar(grid, 0, 29 * 40 + 39, heuristic, fence)
        return
    cells, _ = _run_astar(grid, 0, 29 * 40 + 39, heuristic, fence)
    assert not set((cells[:, 0] * 40 + cells[:, 1]).tolist()) & set(fence.tolist())
    assert path_cost(walled, cells) == pytest.approx(ref, rel=1e-9)
    assert astar(grid, (0, 0), (29, 39)).cost < ref  # the fence made it go round
