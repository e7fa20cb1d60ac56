"""Cart agent CPU: simulated carts at 10 Hz poses, driving real orders, over a real router on loopback.

For each fleet size N one ``fleet-cart --id cart --fleet N --speedup 1`` process connects to a ``fleet-router``;
every cart gets an Order (a planner route from where it stands to a far place), and once all of them drive, the
process's CPU (psutil, all threads) is read over a steady window while a subscriber counts every pose on
``fairway/demo/cart/*/pose``. A liveliness token on ``dispatcher/alive`` stands in for the dispatcher, so the
carts behave as on a live site. Then one plain ``fleet-cart`` (one cart, the normal deployment) idle and driving.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import zenoh

import schemas
from cart_agent.cli import start_poses
from dispatcher.routes import RoutePlanner
from planner import load_course
from schemas import CartState, Order, Stop

from ._sys_fleet import CpuWindow, KeyCounter, LastMessage, Site, wait_until
from .report import Section

START = "clubhouse"
POSE_HZ = 10.0


class Routes:
    """Planner routes from each cart's start position to a far named place (long enough to drive all window)."""

    def __init__(self):
        self.course = load_course("default")
        self.planner = RoutePlanner(self.course, method="guided")
        grid = self.planner.grid
        here = np.array(self.course.cell_to_xy(*grid.cell_of(START)))
        far = sorted(self.course.places, key=lambda p: -np.hypot(*(np.array(self.course.cell_to_xy(
            *grid.cell_of(p))) - here)))
        self.goals = [grid.cell_of(p) for p in far[:6]]
        self._cache: dict[tuple, tuple] = {}

    def for_fleet(self, n: int) -> list[tuple[float, float]]:
        return start_poses(self.course, START, n)

    def order(self, stamp: schemas.Stamper, cart_id: str, xy: tuple[float, float], k: int) -> Order:
        start = self.planner.cell_of_xy(*xy)
        key = (start, k % len(self.goals))
        wp = self._cache.get(key)
        if wp is None:
            route = self.planner.plan(start, self.goals[k % len(self.goals)])
            wp = self._cache[key] = tuple((float(x), float(y)) for x, y in route.waypoints)
        return stamp(Order(order_id=f"bench.{cart_id}", order_update_id=0, cart_id=cart_id, waypoints=wp,
                           stops=(Stop(index=len(wp) - 1, action="park", dwell_s=0.0),)))


def measure_fleet(site: Site, session: zenoh.Session, routes: Routes, n: int, window_s: float,
                  poses: KeyCounter, states: LastMessage, router_pid: int, solo: bool = False) -> dict:
    """Start a fleet process of ``n`` carts (``solo``: one plain cart), drive them, measure; stop it."""
    stamp = schemas.Stamper("bench-cart")
    name = "solo" if solo else f"fleet-{n}"
    ids = ["solo"] if solo else [f"cart-{i:03d}" for i in range(1, n + 1)]
    starts = routes.for_fleet(1 if solo else n)
    proc = site.fleet(name, 0 if solo else n, prefix="solo" if solo else "cart", start=START)
    t0 = time.monotonic()
    pose_keys = {site.keys.pose(c) for c in ids}
    try:
        wait_until(lambda: pose_keys <= poses.snapshot().keys(), 120, f"poses of all {n} carts")
        online_s = time.monotonic() - t0
        out = {"n": n, "online_s": online_s}
        win = CpuWindow({"cart": proc.pid, "router": router_pid})
        if solo:
            time.sleep(1.0)
            with win:
                time.sleep(window_s / 2)
            out["idle_cpu"] = win.result["cart"]
            out["idle_rss"] = win.rss_mb("cart")
            win = CpuWindow({"cart": proc.pid, "router": router_pid})
        for k, (cid, xy) in enumerate(zip(ids, starts, strict=True)):
            session.put(site.keys.order(cid), schemas.encode(routes.order(stamp, cid, xy, k)), encoding="application/msgpack",
                        congestion_control=zenoh.CongestionControl.BLOCK)
        state_keys = {site.keys.state(c) for c in ids}

        def driving() -> int:
            with states.lock:
                return sum(1 for k in state_keys if (st := states.last.get(k)) is not None
                           and st.order_id == f"bench.{st.cart_id}" and st.mode == "driving")

        wait_until(lambda: driving() == len(ids), 60, f"all {n} carts driving their orders")
        time.sleep(1.5)  # past the start-up of every cart (acceleration, first route projection)
        before = poses.snapshot()
        with win:
            time.sleep(window_s)
        after = poses.snapshot()
        got = [after.get(k, 0) - before.get(k, 0) for k in sorted(pose_keys)]
        hz = sorted(g / win.wall_s for g in got)
        out.update(cpu=win.result["cart"], router=win.result["router"], bench=win.result["bench"],
                   rss=win.rss_mb("cart"), hz_median=float(np.median(hz)), hz_min=hz[0],
                   hz_total_ratio=sum(got) / (len(ids) * POSE_HZ * win.wall_s), still_driving=driving(),
                   note=win.note(), load=win.load0)
        print(f"  cart: {name}: {out['cpu']:.1f}% CPU ({out['cpu'] / max(len(ids), 1):.2f}%/cart), RSS {out['rss']:.0f} "
              f"MB, poses {out['hz_median']:.2f} Hz median (min {out['hz_min']:.2f}), {out['still_driving']}/"
              f"{len(ids)} still driving; router {out['router']:.1f}%; {win.note()}", flush=True)
        return out
    finally:
        site.stop(proc)


IMPORT_PROBE = """
import json, sys, time
t = time.perf_counter()
for m in sys.argv[1:]:
    __import__(m)
rss = next(int(x.split()[1]) for x in open("/proc/self/status") if x.startswith("VmRSS:")) / 1024
print(json.dumps({"s": time.perf_counter() - t, "rss_mb": rss,
                  "heavy": [m for m in ("numba", "llvmlite", "scipy", "PIL", "rerun") if m in sys.modules]}))
"""


def import_cost(*modules: str) -> dict:
    """Peak RSS and time of a fresh interpreter importing ``modules`` (what an agent pays before doing anything)."""
    out = subprocess.run([sys.executable, "-c", IMPORT_PROBE, *modules], capture_output=True, text=True, timeout=120,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(quick: bool) -> list[Section]:
    sizes = (1, 30) if quick else (1, 10, 50, 100, 200)
    window_s = 4.0 if quick else 10.0
    print(f"  cart: fleets of {', '.join(map(str, sizes))} carts, {window_s:.0f} s windows", flush=True)
    routes = Routes()
    results = []
    with Site("cart") as site:
        router = site.router()
        session = site.session()
        token = session.liveliness().declare_token(site.keys.dispatcher_alive)
        poses = KeyCounter(session, site.keys.all_poses)
        states = LastMessage(session, site.keys.all_states, CartState)
        for n in sizes:
            results.append(measure_fleet(site, session, routes, n, window_s, poses, states, router.pid))
        solo = measure_fleet(site, session, routes, 1, window_s, poses, states, router.pid, solo=True)
        token.undeclare()
    solo["imports"] = [("`cart_agent.cli` (what `fleet-cart` imports)", import_cost("cart_agent.cli")),
                       ("`zenoh`, `numpy`, `msgpack`, `schemas` only", import_cost("zenoh", "numpy", "msgpack", "schemas"))]
    return report(results, solo, window_s, quick)


def report(results: list[dict], solo: dict, window_s: float, quick: bool) -> list[Section]:
    n = np.array([r["n"] for r in results], dtype=float)
    cpu = np.array([r["cpu"] for r in results])
    slope, intercept = np.polyfit(n, cpu, 1) if len(n) >= 2 else (cpu[0], 0.0)
    per_core = (100.0 - intercept) / slope if slope > 0 else float("inf")
    s = Section("Cart agent: CPU per simulated cart (10 Hz poses, driving)")
    s.add(f"One `fleet-cart --fleet N --speedup 1` process per row, connected to a `fleet-router` on loopback; every "
          f"cart drives a planner route (orders published by the benchmark) during a {window_s:.0f} s window. "
          "CPU is the process's user + system time over the window (all threads, Zenoh's included) in % of one "
          "core; `poses Hz` counts the poses a subscriber received per cart (expected 10). `online s`: from "
          "process start to the first pose of every cart.")
    s.add()
    s.table(["carts", "CPU %", "CPU %/cart", "RSS MB", "poses Hz median", "poses Hz min", "poses recv/expected",
             "router CPU %", "online s", "load 1 min"],
            [[r["n"], r["cpu"], r["cpu"] / r["n"], r["rss"], r["hz_median"], r["hz_min"], r["hz_total_ratio"],
              r["router"], r["online_s"], r["load"]] for r in results])
    big = next((r for r in results if r["n"] == 100), results[-1])
    one = results[0]
    ok = big["hz_median"] >= 9.5 and big["hz_total_ratio"] >= 0.95
    same = big["hz_median"] >= 0.97 * one["hz_median"]
    s.add(f"- Linear fit: CPU % = {intercept:.2f} + {slope:.3f} x carts, i.e. **{slope:.2f}% of a core per cart**; "
          f"**one core runs about {per_core:,.0f} carts** (extrapolated; the agent's loop is one Python thread, so "
          "this is also the ceiling of one process).")
    s.add(f"- Check at {big['n']} carts: {big['cpu']:.0f}% CPU; poses arrived at {big['hz_median']:.2f} Hz per cart "
          f"(median; slowest cart {big['hz_min']:.2f} Hz; {big['hz_total_ratio']:.1%} of 10 Hz x carts): "
          f"{'10 Hz held' if ok else '10 Hz NOT held'}; {'the same rate as' if same else 'lower than'} one cart alone "
          f"({one['hz_median']:.2f} Hz), so {'load is not what limits it' if same else 'the process falls behind'}. "
          f"{big['still_driving']} of {big['n']} carts were still driving at the end of the window.")
    if one["hz_median"] < 9.5:
        s.add(f"- Even one cart on a quiet machine sends only {one['hz_median']:.1f} poses/s, not 10: the agent ticks at "
              "20 Hz and a pose is due when 0.1 s of simulated time have passed since the last one "
              "(`cart_agent/core.py`, `CartCore.tick`); with any scheduling jitter the tick 0.1 s later comes a "
              "little early, the pose waits one more tick (0.15 s), and the rate settles near 7.7 Hz.")
    for r in results:
        s.add(f"- {r['n']} carts: {r['note']}.")
    if quick:
        s.add("- Quick run: fewer and smaller fleets and shorter windows than the full benchmark.")
    t = Section("Cart agent: one plain `fleet-cart` (the normal deployment, one cart)")
    t.add("`fleet-cart --id solo --speedup 1` without `--fleet`: idle (no order) and then driving an order.")
    t.add()
    t.table(["state", "CPU % of a core", "RSS MB", "poses Hz"],
            [["idle", solo["idle_cpu"], solo["idle_rss"], "-"],
             ["driving", solo["cpu"], solo["rss"], solo["hz_median"]]])
    t.add(f"- {solo['note']}.")
    t.add()
    t.add("Where the memory goes: a fresh interpreter importing")
    t.add()
    t.table(["modules", "import s", "RSS MB", "heavy modules loaded"],
            [[name, d["s"], d["rss_mb"], ", ".join(d["heavy"]) or "-"] for name, d in solo["imports"]])
    return [s, t]
