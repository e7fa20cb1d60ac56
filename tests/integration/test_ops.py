"""The operators' controls through the real ``fleet-ops`` command against real processes (issue 12).

A dispatcher (the site's router) and real ``fleet-cart`` processes on loopback; every control is given with the
``fleet-ops`` executable as an operator types it, and what it did is read from what the carts really did (their
orders and poses, seen by a probe) and from what riders are told (``fleet-ride``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

import schemas
from planner import load_course
from planner.restrictions import TURF
from planner.zones import covers

from .harness import Site, wait_until

BIN = Path(sys.executable).parent
SPEEDUP = 20.0


def ops(site: Site, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``fleet-ops ARGS`` against the site, as an operator types it."""
    out = subprocess.run([str(BIN / "fleet-ops"), "--connect", site.endpoint, "--timeout", "10", *args],
                         capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL,
                         env=dict(os.environ, CI="1"))
    assert "Traceback" not in out.stdout + out.stderr, out.stdout + out.stderr
    return out


def ride_cli(site: Site, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "fleet-ride"), "--connect", site.endpoint, "--timeout", "10", *args],
                          capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
                          env=dict(os.environ, CI="1", XDG_STATE_HOME=str(site.tmp / "state")))


class Orders:
    """Every order (not cancel) the carts were sent, as the probe saw it on cart/*/order."""

    def __init__(self, site: Site):
        self.lock = threading.Lock()
        self.seen: list[tuple[float, schemas.Order]] = []
        self.sub = site.probe.session.declare_subscriber(site.probe.keys.all_orders, self._on)

    def _on(self, sample) -> None:
        try:
            msg = schemas.decode(sample.payload.to_bytes())
        except schemas.SchemaError:
            return
        if isinstance(msg, schemas.Order) and not msg.cancel:
            with self.lock:
                self.seen.append((time.time(), msg))

    def since(self, t0: float) -> list[schemas.Order]:
        with self.lock:
            return [o for t, o in self.seen if t >= t0]

    def when(self, ride_id: str) -> float:
        """When the first order of the ride was seen (unix s)."""
        with self.lock:
            return next(t for t, o in self.seen if o.ride_id == ride_id)


def poses_since(site: Site, cart: str, t0: float) -> np.ndarray:
    with site.probe.lock:
        return np.array([(p.x, p.y, p.speed) for p in site.probe.poses.get(cart, []) if p.ts >= t0]).reshape(-1, 3)


def test_out_of_service_pause_closed_area_recall_and_a_restart(procs, port, tmp_path, probe_factory):
    site = Site(procs, port, tmp_path, probe_factory, speedup=SPEEDUP)
    disp = site.dispatcher("dispatcher")
    for cid, start in (("cart-01", "clubhouse"), ("cart-02", "tee-1"), ("cart-03", "halfway-hut")):
        site.cart(cid, start)
    site.wait_online(3)
    orders = Orders(site)

    # out of service: the cart at the clubhouse is not given the clubhouse's ride
    out = ops(site, "--as", "sam", "out-of-service", "cart-01", "--reason", "flat tyre")
    assert out.returncode == 0, out.stderr
    assert "cart-01 is out of service" in out.stdout and "out of service: cart-01" in out.stdout
    ride = site.request("clubhouse", "tee-2", "ops-1").ride_id
    wait_until(lambda: site.ended(ride), 240, "the clubhouse ride to end")
    assert site.states(ride)[-1] == "completed"
    assert not any(o.ride_id == ride and o.cart_id == "cart-01" for o in orders.since(0)), "cart-01 served it"
    table = ride_cli(site, "fleet", "--operator")
    assert table.returncode == 0 and "out of service" in table.stdout, table.stdout
    assert ops(site, "in-service", "cart-01").returncode == 0

    # pause: a rider is told why; resume takes rides again
    out = ops(site, "pause", "--reason", "lightning")
    assert out.returncode == 0 and "PAUSED: lightning" in out.stdout, out.stdout
    refused = ride_cli(site, "request", "--from", "tee-3", "--to", "green-3")
    assert refused.returncode == 1 and "lightning" in refused.stderr, refused.stderr
    assert ops(site, "resume").returncode == 0

    # a closed area round the halfway hut: no route enters it, and cart-03 standing inside is led out
    course = load_course("default")
    hx, hy = course.cell_to_xy(*course.places["halfway-hut"].cell)
    square = [(hx - 40, hy - 40), (hx + 40, hy - 40), (hx + 40, hy + 40), (hx - 40, hy + 40)]  # 41 m to open ground
    t_closed = time.time()
    out = ops(site, "close-area", *[f"{x:.1f},{y:.1f}" for x, y in square], "--name", "hut works")
    assert out.returncode == 0 and "area-1 is closed" in out.stdout, out.stdout + out.stderr
    poly = np.array(square)
    wait_until(lambda: (p := site.probe.last_pose("cart-03")) is not None and not covers([(p.x, p.y)], poly, 1.0)[0],
               120, "cart-03 to be led out of the closed area")
    t_led_out = time.time()
    inside = ride_cli(site, "request", "--from", f"{hx:.1f},{hy:.1f}", "--to", "tee-1")
    assert inside.returncode == 1 and "area-1 (hut works) is closed" in inside.stderr, inside.stderr
    across = site.request("tee-4", "tee-5", "ops-2").ride_id  # their shortest route passes the hut
    wait_until(lambda: site.ended(across), 300, "the ride past the closed area to end")
    assert site.states(across)[-1] == "completed"
    later = orders.since(t_closed)
    assert later, "no order was sent after the area was closed"
    for o in later:  # inside the area only on the way out of it (a prefix of the route), never back in
        inside = covers(np.asarray(o.waypoints), poly, 0.9)
        first_out = int(np.argmin(inside)) if not inside.all() else len(inside)
        assert not inside[first_out:].any(), f"order {o.order_id} enters the closed area"
    for cid in ("cart-01", "cart-02", "cart-03"):
        xy = poses_since(site, cid, t_led_out)  # once cart-03 is out, no cart is inside
        assert not covers(xy[:, :2], poly, 0.0).any(), f"{cid} drove into the closed area"

    # a restart of the dispatcher (kill -9) keeps the standing orders
    assert ops(site, "pause", "--reason", "frost").returncode == 0
    disp.kill()
    site.dispatcher("dispatcher-2")
    site.wait_online(3)
    status = ops(site, "status")
    assert status.returncode == 0, status.stderr
    assert "PAUSED: frost" in status.stdout and "area-1: closed 'hut works'" in status.stdout, status.stdout
    assert ride_cli(site, "request", "--from", "tee-3", "--to", "green-3").returncode == 1

    # recall: every cart ends at the barn (a charger, or parked near the car park)
    out = ops(site, "recall", "--reason", "end of day")
    assert out.returncode == 0 and "RECALLED" in out.stdout, out.stdout
    barn = [course.cell_to_xy(*course.places[n].cell) for n in ("charger-1", "charger-2", "charger-3", "parking")]

    def at_barn(cid: str) -> bool:
        st = site.probe.last_state(cid)
        return (st is not None and st.mode in ("idle", "charging") and st.order_status != "active"
                and min(np.hypot(st.x - x, st.y - y) for x, y in barn) < 60.0)

    wait_until(lambda: all(at_barn(c) for c in ("cart-01", "cart-02", "cart-03")), 300, "every cart at the barn")
    out = ops(site, "resume")
    assert out.returncode == 0 and "3 recalled carts are back in service" in out.stdout, out.stdout
    assert ops(site, "lift", "area-1").returncode == 0

    # a slow zone round the clubhouse, typed in km/h: the cart's speed inside stays under it (from its poses)
    cx, cy = course.cell_to_xy(*course.places["clubhouse"].cell)
    zone = [(cx - 60, cy - 60), (cx + 60, cy - 60), (cx + 60, cy + 60), (cx - 60, cy + 60)]
    out = ops(site, "slow-zone", *[f"{x:.1f},{y:.1f}" for x, y in zone], "--max-speed", "9km/h", "--name", "clubhouse")
    assert out.returncode == 0 and "area-2: at most 2.5 m/s" in out.stdout, out.stdout + out.stderr
    t_slow = time.time()
    ride = site.request("clubhouse", "tee-3", "ops-3").ride_id
    wait_until(lambda: site.ended(ride), 240, "a ride out of the slow zone to end")
    assert site.states(ride)[-1] == "completed"
    poly = np.array(zone)
    speeds_in, speeds_out = [], []
    for cid in ("cart-01", "cart-02", "cart-03"):
        p = poses_since(site, cid, t_slow)
        if len(p):
            inside = covers(p[:, :2], poly)
            speeds_in += list(p[inside, 2])
            speeds_out += list(p[~inside, 2])
    assert len(speeds_in) > 50 and max(speeds_in) <= 2.5 + 0.01, max(speeds_in, default=None)
    assert max(speeds_out) > 4.0, "no cart drove fast outside the zone: the check shows nothing"


def test_cart_path_only_on_the_real_course_keeps_every_route_and_cart_on_the_paths(procs, port, tmp_path,
                                                                                    probe_factory):
    course_args = ("--course", "crescent-hill")
    site = Site(procs, port, tmp_path, probe_factory, speedup=SPEEDUP)
    site.dispatcher("dispatcher", *course_args)
    site.cart("cart-01", "tee-4", *course_args)
    site.wait_online(1)
    orders = Orders(site)
    course = load_course("crescent-hill")
    ids = [t.id for t in course.terrains if t.name in TURF]
    turf = np.isin(course.terrain, ids)
    off_turf_m = ndimage.distance_transform_edt(turf) * course.resolution_m  # metres from a turf cell to paved

    def on_turf(xy: np.ndarray, slack_m: float) -> np.ndarray:
        rows, cols = course.xy_to_cell(xy[:, 0], xy[:, 1])
        return off_turf_m[rows, cols] > slack_m

    first = site.request("tee-4", "green-1", "cpo-0").ride_id  # across the course: over the turf when allowed
    wait_until(lambda: site.ended(first), 300, "the first ride to end")
    before = next(o for o in orders.since(0) if o.ride_id == first)
    assert on_turf(np.asarray(before.waypoints), 0.0).any(), "the route did not use the turf: nothing to show"

    out = ops(site, "cart-path-only", "on", "--reason", "wet course")
    assert out.returncode == 0 and "CART-PATH-ONLY" in out.stdout, out.stdout + out.stderr
    t_on = time.time()
    back = site.request("green-1", "tee-4", "cpo-1").ride_id
    wait_until(lambda: site.ended(back), 300, "the ride back to end")
    assert site.states(back)[-1] == "completed"
    after = [o for o in orders.since(t_on) if o.ride_id == back]
    assert after
    for o in after:  # the cart's centre on paved ground at every waypoint
        assert not on_turf(np.asarray(o.waypoints), 0.0).any(), f"{o.order_id} crosses the turf"
    def turf_m(t0: float, t1: float = np.inf) -> np.ndarray:
        xy = poses_since(site, "cart-01", t0)[:, :2]
        with site.probe.lock:
            ts = np.array([p.ts for p in site.probe.poses["cart-01"] if p.ts >= t0])
        xy = xy[ts <= t1]
        return off_turf_m[tuple(np.array(course.xy_to_cell(xy[:, 0], xy[:, 1])))]

    # Standing on the turf (where its pull-off after green-1 ended, most runs) it was first led onto the path by
    # the shortest way, then it took the ride (a cart led out is also tested in tests/unit/test_controls.py).
    t_ride = orders.when(back)
    if turf_m(t_on, t_ride)[0] > 0:
        assert turf_m(t_on, t_ride)[-1] == 0, "the ride's order came before the cart was on the path"
    on_ride = turf_m(t_ride)
    assert len(on_ride) > 100
    # Driving, the cart keeps to the path (within its tracking error); turning round on a path narrower than its
    # turning circle (after the pickup) it sweeps over the edge by up to a turning radius: the simulated cart has no
    # reverse gear (docs/architecture.md, operator controls).
    p = poses_since(site, "cart-01", t_ride)
    driving = p[:, 2] > 2.0
    assert driving.sum() > 100
    assert on_ride[driving].max() <= 1.0, f"driving, the cart went {on_ride[driving].max():.1f} m into the turf"
    assert on_ride.max() <= 3.5, f"the cart went {on_ride.max():.1f} m into the turf"
    assert ops(site, "cart-path-only", "off").returncode == 0
