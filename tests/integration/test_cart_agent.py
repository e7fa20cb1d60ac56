"""A real fleet-cart process against a test-side router: orders, hostile payloads, router restart, SIGTERM."""

from __future__ import annotations

import time

import msgpack
import numpy as np

import schemas
from planner import load_course, segmented_astar, shortcut, to_waypoints
from planner.smoothing import drop_jogs
from schemas import Order, Stop

from .harness import wait_until

SPEEDUP = "20"


def start_cart(procs, port, cart="cart-01", *extra):
    return procs.start(cart, "fleet-cart", "--id", cart, "--site", "demo", "--connect", f"tcp/127.0.0.1:{port}",
                       "--course", "default", "--start", "clubhouse", "--speedup", SPEEDUP, "--wait", *extra)


def route_order(state, goal="tee-1", order_id="o-1", update=0, cart="cart-01"):
    course = load_course("default")
    grid = course.planning_grid()
    path = segmented_astar(grid, grid.snap_xy(state.x, state.y), goal, segments=4, split="guided")
    wp = to_waypoints(course, drop_jogs(grid, shortcut(grid, path)), spacing_m=2.0, corner_radius_m=3.0, cost=grid)
    pts = tuple((float(x), float(y)) for x, y in wp[:, :2])
    return Order(order_id=order_id, order_update_id=update, cart_id=cart, ride_id="ride-1", waypoints=pts,
                 stops=(Stop(index=len(pts) - 1, action="dropoff", dwell_s=5.0),)), np.array(pts)


def test_order_moves_the_cart_along_it_to_completion(procs, port, probe_factory):
    procs.router(port)
    cart = start_cart(procs, port)
    probe = probe_factory(port)
    state = wait_until(lambda: probe.last_state("cart-01"), 30, "the cart's first state")
    assert state.mode == "idle" and state.order_status == "none"
    order, pts = route_order(state)
    probe.put(probe.keys.order("cart-01"), schemas.encode(order))
    wait_until(lambda: (s := probe.last_state("cart-01")) and s.order_status == "completed", 60, "order completion")
    final = probe.last_state("cart-01")
    assert final.stops_done == 1 and final.last_action == "dropoff" and final.order_id == "o-1"
    assert np.hypot(final.x - pts[-1, 0], final.y - pts[-1, 1]) < 0.6
    # Every pose while driving lay close to the route.
    with probe.lock:
        poses = [(p.x, p.y) for p in probe.poses["cart-01"]]
    dev = [np.min(np.hypot(pts[:, 0] - x, pts[:, 1] - y)) for x, y in poses]
    assert max(dev) < 2.5  # waypoints are 2 m apart: distance to the nearest one
    assert cart.alive()


def test_garbage_and_oversized_payloads_do_not_stop_it(procs, port, probe_factory):
    procs.router(port)
    cart = start_cart(procs, port)
    probe = probe_factory(port)
    wait_until(lambda: probe.last_state("cart-01"), 30, "the cart's first state")
    key = probe.keys.order("cart-01")
    bad = [b"", b"\xc1", b"\xff" * 100, msgpack.packb([1, 2, 3]), msgpack.packb({"type": "order", "v": "1.0"}),
           msgpack.packb({"v": "9.0", "type": "order"}), b"\x00" * (schemas.MAX_PAYLOAD + 10),
           msgpack.packb({"v": "1.0", "type": "order", "order_id": "o/../x", "order_update_id": 0,
                          "cart_id": "cart-01", "waypoints": [[0, 0]]}),
           msgpack.packb({"v": "1.0", "type": "order", "order_id": "o", "order_update_id": 0, "cart_id": "cart-01",
                          "waypoints": [[float("nan"), 0.0]]})]
    for payload in bad:
        probe.put(key, payload)
    wait_until(lambda: (s := probe.last_state("cart-01")) and s.rejected_messages >= len(bad), 20,
               "the cart to count every bad payload")
    state = probe.last_state("cart-01")
    assert "malformed_order" in {e.code for e in state.errors}
    # Still alive and still obeying orders.
    order, _ = route_order(state, goal="charger-2")
    probe.put(key, schemas.encode(order))
    wait_until(lambda: (s := probe.last_state("cart-01")) and s.order_status == "completed", 60, "order completion")
    assert cart.alive()


def test_router_restart_brings_the_cart_back(procs, port, probe_factory):
    router = procs.router(port)
    cart = start_cart(procs, port)
    probe = probe_factory(port)
    wait_until(lambda: probe.alive.get("cart-01"), 30, "the cart's liveliness token")
    mark = len(probe.alive_log)
    router.kill()
    wait_until(lambda: probe.alive.get("cart-01") is False, 10, "the token to vanish with the router")
    procs.router(port, name="router-2")
    wait_until(lambda: [up for _t, c, up in probe.alive_log[mark:] if c == "cart-01"][-1:] == [True], 20,
               "the cart's token to return after the router restart")
    before = probe.count_poses("cart-01")
    wait_until(lambda: probe.count_poses("cart-01") > before + 10, 10, "poses to resume")
    assert cart.alive()


def test_sigterm_exits_cleanly_and_quickly(procs, port, probe_factory):
    procs.router(port)
    cart = start_cart(procs, port)
    probe = probe_factory(port)
    wait_until(lambda: probe.alive.get("cart-01"), 30, "the cart's liveliness token")
    t0 = time.monotonic()
    cart.signal(15)
    cart.popen.wait(10)
    elapsed = time.monotonic() - t0
    assert cart.popen.returncode == 0
    # By itself and cleanly, well before any stop deadline (systemd's is 15 s). Not a speed check: 1.0-2.2 s were
    # measured on the shared 2-core machine alone, 2.1-3.0 s while the whole suite ran (the old 2 s bound failed).
    assert elapsed < 5.0, f"took {elapsed:.2f} s to exit"
    wait_until(lambda: probe.alive.get("cart-01") is False, 5, "the token to be withdrawn")


def test_bad_settings_give_clear_errors(procs, port):
    bad_id = procs.start("bad-id", "fleet-cart", "--id", "cart/01", "--connect", f"tcp/127.0.0.1:{port}")
    bad_place = procs.start("bad-place", "fleet-cart", "--id", "c1", "--start", "clubhous",
                            "--connect", f"tcp/127.0.0.1:{port}")
    no_router = procs.start("no-router", "fleet-cart", "--id", "c2", "--connect", f"tcp/127.0.0.1:{port}")
    for proc in (bad_id, bad_place, no_router):
        proc.popen.wait(30)
    assert bad_id.popen.returncode == 2 and "contains '/'" in bad_id.log_text()
    assert bad_place.popen.returncode == 2 and "did you mean clubhouse" in bad_place.log_text()
    assert no_router.popen.returncode == 3 and "--wait" in no_router.log_text()
    assert "Traceback" not in bad_id.log_text() + bad_place.log_text() + no_router.log_text()
