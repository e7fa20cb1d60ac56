"""Start-up: the dispatcher serves while the planner prepares its tables (dispatcher.routes.RoutePlanner)."""

from __future__ import annotations

import threading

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
