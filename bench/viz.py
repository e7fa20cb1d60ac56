"""The rerun tick (dispatcher.viz.FleetViz.log_tick): its cost per tick, with and without the finished rides the
dispatcher keeps in memory, for a moving and for a standing fleet; and the recording's size per minute.

A synthetic dispatcher state (the attributes log_tick reads: carts with poses and states, their orders, open and
finished rides, counters, notices, planner times) on the default course, logged to an .rrd file in a temporary
directory. Side by side in one run: 100 carts that all move every tick vs the same carts standing still; 0 vs
20,000 finished rides (the core keeps up to 20,000 in memory).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections import deque
from pathlib import Path
from types import SimpleNamespace

from dispatcher.model import Cart, OrderRecord, Ride
from planner import load_course
from schemas import CartState, Location, Pose

from .report import Section

TICK_S = 0.1


def fake_core(course, carts: int, open_rides: int, finished: int):
    """What FleetViz.log_tick reads of a Dispatcher, filled with plausible values (course metres)."""
    places = list(course.places.values())
    core = SimpleNamespace(carts={}, orders={}, rides={}, open_rides={}, incidents={}, notices=deque(maxlen=500),
                           notice_count=0, counters={"near_misses": 0}, near_misses=deque(maxlen=200),
                           metrics={"loop_busy_s": 0.0}, cfg=SimpleNamespace(speedup=1.0), traffic=None,
                           planner=SimpleNamespace(planning_ms=[5.0] * 200, planned=200))
    for i in range(carts):
        x, y = course.cell_to_xy(*places[i % len(places)].cell)
        cid = f"cart-{i:03d}"
        st = CartState(cart_id=cid, boot_id="b0", mode="driving", battery=0.8, x=x, y=y, heading=0.0)
        cart = Cart(cid, online=True, state=st, pose=Pose(cart_id=cid, x=x, y=y, heading=0.0))
        oid = f"o-{i:06d}"
        wp = [(x + k, y) for k in range(300)]
        core.orders[oid] = OrderRecord(order_id=oid, cart_id=cid, kind="ride", update_id=0, waypoints=wp, stops=[])
        cart.order_id = oid
        core.carts[cid] = cart
    for i in range(finished + open_rides):
        a, b = places[i % len(places)], places[(i + 3) % len(places)]
        ride = Ride(ride_id=f"ride-{i:06d}", request_id=f"r{i}", pickup=Location(place=a.name),
                    dropoff=Location(place=b.name), pickup_xy=course.cell_to_xy(*a.cell),
                    dropoff_xy=course.cell_to_xy(*b.cell), state="completed" if i < finished else "queued")
        core.rides[ride.ride_id] = ride
        if i >= finished:
            core.open_rides[ride.ride_id] = ride
        else:  # their orders stay in memory too
            oid = f"o-done-{i:06d}"
            core.orders[oid] = OrderRecord(order_id=oid, cart_id="cart-000", kind="ride", update_id=0, waypoints=[],
                                           stops=[], status="done")
    return core


def move(core, t: float) -> None:
    for i, cart in enumerate(core.carts.values()):
        p = cart.pose
        cart.pose = Pose(cart_id=p.cart_id, x=p.x + 0.5, y=p.y + 0.1 * math.sin(t + i), heading=0.1 * i)


def measure(course, finished: int, moving: bool, ticks: int) -> dict:
    from dispatcher.viz import FleetViz

    core = fake_core(course, carts=100, open_rides=80, finished=finished)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.rrd"
        viz = FleetViz(course, rrd_path=str(path))
        now = 1.8e9
        viz.log_tick(core, now)  # the first tick logs everything
        cpu = 0.0
        for _ in range(ticks):
            now += TICK_S
            core.metrics["loop_busy_s"] += 0.01
            if moving:
                move(core, now)
            t0 = time.thread_time()
            viz.log_tick(core, now)
            cpu += time.thread_time() - t0
        viz.close()
        size = path.stat().st_size
    return {"tick_us": cpu / ticks * 1e6, "mb_min": size / 2**20 / (ticks * TICK_S) * 60}


def run(quick: bool) -> list[Section]:
    course = load_course("default")
    ticks = 100 if quick else 600
    rows, results = [], {}
    for moving in (True, False):
        for finished in (0, 20_000):
            r = measure(course, finished, moving, ticks)
            results[(moving, finished)] = r
            rows.append(["all moving" if moving else "standing", f"{finished:,}", f"{r['tick_us']:,.0f}",
                         f"{r['mb_min']:.2f}"])
    s = Section("rerun tick: cost per tick, 100 carts, 80 open rides")
    s.add(f"`FleetViz.log_tick` on a synthetic dispatcher state of the default course, {ticks} ticks of "
          f"{TICK_S:g} s, logged to an .rrd file; CPU time of the calling thread per tick (rerun encodes and writes "
          "on its own threads). 100 carts, each with an active order of 300 waypoints, 80 open rides; the "
          "finished rides (and their ended orders) are what the core keeps in memory.")
    s.add()
    s.table(["fleet", "finished rides in memory", "µs per tick", "recording MB/min"], rows)
    moving = results[(True, 20_000)]["tick_us"] / results[(True, 0)]["tick_us"]
    standing = results[(False, 0)]["tick_us"] / results[(True, 0)]["tick_us"]
    s.add(f"- 20,000 finished rides in memory vs none: {moving:.2f}x the cost of a tick (the tick walks the carts and "
          f"the open rides only). A standing fleet costs {standing:.2f}x a moving one: what did not change is not "
          "logged again (everything is, every 10 s).")
    return [s]
