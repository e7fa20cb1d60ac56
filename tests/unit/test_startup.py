"""Start-up: the dispatcher serves while the planner prepares its tables (dispatcher.routes.RoutePlanner)."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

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


def test_before_it_is_ready_the_planner_plans_exactly_and_builds_no_table_on_the_callers_thread(tmp_path):
    planner = RoutePlanner(small_course(), cache=TableCache(tmp_path))
    grid = planner.grid
    gate = threading.Event()
    original = planner.prepare

    def slow_prepare(*args):
        gate.wait(30)  # hold the preparation until the test has planned a route
        original(*args)

    planner.prepare = slow_prepare
    thread = planner.prepare_in_background(landmarks=2, places=True)
    assert not planner.ready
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


def test_load_code_loads_the_kernels_the_loop_uses_and_builds_no_table(tmp_path):
    """In a fresh interpreter (here every module is already imported by other tests): after load_code(), the search
    and traffic kernels have machine code and scipy is imported, so the loop never waits for the warm-up thread to
    import or load them; the tables are still left to the warm-up thread (the planning grid read from the cache)."""
    script = """
import sys
from dispatcher.routes import SCIPY_MODULES, RoutePlanner
from planner.tables import TableCache
from tests.unit.fleet_sim import small_course
planner = RoutePlanner(small_course(), cache=TableCache(sys.argv[1]))
from planner import _kernels
assert not any(m in sys.modules for m in SCIPY_MODULES), "scipy imported too early"
assert not _kernels.search_kernel.signatures and not _kernels.sipp_kernel.signatures, "kernels loaded too early"
planner.load_code()
assert all(m in sys.modules for m in SCIPY_MODULES), "scipy not imported"
assert _kernels.search_kernel.signatures and _kernels.sipp_kernel.signatures, "kernels not loaded"
assert planner.grid.grid.landmarks is None and (planner.cache.hits, planner.cache.misses) == (1, 0)  # the grid
print("ok")
"""
    RoutePlanner(small_course(), cache=TableCache(tmp_path))  # the planning grid in the cache, as in a restart
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
