"""Start-up: the dispatcher serves while the planner prepares its tables (dispatcher.routes.RoutePlanner)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

import schemas
from dispatcher.core import Persist
from dispatcher.routes import RoutePlanner
from planner.segmented import default_block_size
from planner.tables import TableCache

from .fleet_sim import Fleet, small_course


def test_rides_are_accepted_and_journaled_while_the_planner_prepares_and_assigned_once_it_is_ready():
    f = Fleet({"cart-01": "clubhouse"})
    f.planner.ready = False  # as between prepare_in_background() and the end of its thread
    acc = f.request("a", "d", "r1")
    assert isinstance(acc, schemas.RideAccepted) and acc.state == "queued" and acc.cart_id is None
    assert any(isinstance(c, Persist) and c.table == "ride" and c.key == acc.ride_id for b in f.batches for c in b)
    f.run_until(lambda: False, max_s=3.0)  # ticks go by: still not assigned
    assert f.ride(acc.ride_id).state == "queued" and not f.orders_sent
    f.planner.ready = True
    assert f.run_until(lambda: f.ride(acc.ride_id).state != "queued", max_s=2.0)
    assert f.ride(acc.ride_id).cart_id == "cart-01"
    assert f.run_until(lambda: f.done(acc.ride_id))
    assert f.states(acc.ride_id)[-1] == "completed"


def test_once_its_kernels_are_loaded_the_planner_plans_exactly_and_builds_no_table_on_the_callers_thread(tmp_path):
    planner = RoutePlanner(small_course(), cache=TableCache(tmp_path))
    grid = planner.grid
    gate, reached = threading.Event(), threading.Event()
    original = grid.grid.prepare_landmarks

    def slow_landmarks(*args, **kwargs):  # hold the tables until the test has planned a route
        reached.set()
        gate.wait(30)
        return original(*args, **kwargs)

    grid.grid.prepare_landmarks = slow_landmarks
    thread = planner.prepare_in_background(landmarks=2, places=True)
    assert not planner.tables_ready
    assert reached.wait(60)
    assert planner.ready and not planner.tables_ready  # the kernels are loaded: the dispatcher plans
    route = planner.plan(grid.cell_of("a"), grid.cell_of("d"))
    assert route.length_m > 100
    factor = default_block_size(grid.grid)
    assert grid.grid.block_graph(factor, build=False) is None and grid.grid.landmarks is None
    gate.set()
    thread.join(60)
    assert planner.ready and planner.ready_s is not None
    assert grid.grid.landmarks is not None and grid.grid.block_graph(factor, build=False) is not None
    assert len(planner._fields) == len(planner.course.places)  # every place's travel times, precomputed
    # The tables went to the cache: a second planner reads them back instead of building them.
    again = RoutePlanner(small_course(), cache=TableCache(tmp_path))
    again.prepare(landmarks=2, places=False)
    assert again.cache.hits == 3 and again.cache.misses == 0


def test_pull_off_spots_are_those_of_the_distance_transform_and_need_no_whole_course_field():
    """PullOffs (numpy only, window by window) agrees with the Euclidean distance transform of the whole course
    that it replaces, and near() leaves the whole-course array uncomputed (0.1-0.2 s on the first route)."""
    from scipy import ndimage

    from planner.pulloffs import PullOffs

    course = small_course()
    rng = np.random.default_rng(7)
    noisy = course.terrain.copy()
    noisy[rng.random(noisy.shape) < 0.03] = 1  # scattered path cells: many distances to check
    course = dataclasses.replace(course, terrain=noisy)
    grid = course.planning_grid()
    cheap = np.isin(course.terrain, [t.id for t in course.terrains if t.passable and t.cost_per_m <= 1.25])
    for clearance in (3.0, 5.0, 7.3, 9.9):
        windows, whole = PullOffs(course, grid, clearance), PullOffs(course, grid, clearance)
        edt = ndimage.distance_transform_edt(~cheap, sampling=course.resolution_m) >= clearance
        assert (whole.ok == (edt & (grid.grid.components == grid.main_component))).all()
        cells = [(int(r), int(c)) for r, c in zip(rng.integers(0, 120, 150), rng.integers(0, 200, 150), strict=True)]
        assert [windows.near(c) for c in cells] == [whole.near(c) for c in cells]
        assert windows._ok is None  # found window by window


def test_after_load_kernels_the_first_ride_is_routed_without_scipy_or_another_kernel_load(tmp_path):
    """In a fresh interpreter (here every module is already imported by other tests), as the dispatcher restarts:
    the planning grid read from the cache, then load_kernels() (the warm-up thread's first step). It imports none
    of the scipy modules the dispatcher uses (0.3 s) and builds no table, and then the first ride, matched and routed exactly (the tables not ready
    yet) with its pull-off spot, needs neither scipy nor another kernel: what the dispatcher waits for before it
    plans is numba's import and its kernels' machine code, nothing else."""
    script = """
import functools, sys
import numba
from dispatcher.routes import SCIPY_MODULES, RoutePlanner
from planner.tables import TableCache
from tests.unit import fleet_sim
cache = TableCache(sys.argv[1])
fleet_sim.RoutePlanner = functools.partial(RoutePlanner, cache=cache)
f = fleet_sim.Fleet({"cart-01": "clubhouse", "cart-02": "a"})
from planner import _kernels
def loaded():
    return {k: len(v.signatures) for k, v in vars(_kernels).items() if isinstance(v, numba.core.registry.CPUDispatcher)}
scipy = lambda: [m for m in SCIPY_MODULES if m in sys.modules]  # (numba imports scipy's base package itself)
assert not scipy(), f"scipy imported too early: {scipy()[:3]}"
assert not any(loaded().values()), "kernels loaded too early"
f.planner.load_kernels()
kernels = loaded()
assert all(kernels[k] for k in ("search_kernel", "sipp_kernel", "extract_field", "line_cost", "shortcut_kernel")), kernels
assert not scipy(), f"load_kernels imported {scipy()[:3]}"
assert f.planner.grid.grid.landmarks is None and (cache.hits, cache.misses) == (1, 0)  # the grid, no table
f.planner.tables_ready = False  # as between load_kernels() and the tables
ride = f.request("clubhouse", "b", "r1")
assert ride.state == "assigned", ride
assert not scipy(), f"the first ride imported {scipy()[:3]}"
assert loaded() == kernels, [k for k, n in loaded().items() if n != kernels[k]]
print("ok")
"""
    RoutePlanner(small_course(), cache=TableCache(tmp_path))  # the planning grid in the cache, as in a restart
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
