"""Dispatcher start-up: time to the first answered query and to the first planned route, warm and cold table cache.

Part ``startup`` of ``python -m bench.run``. The scene of a dispatcher restart: one ``fleet-cart`` already runs
(waiting for its router), then ``fleet-dispatcher --listen`` (the site router, default course, full warm-up:
landmarks, block graph, travel times to every place) is started. From the moment the process is spawned a client
asks for the fleet status every 0.2 s (each query with a 1 s deadline) until one is answered; it then asks for a
ride (clubhouse to tee-3) and waits for the order that carries the ride to the cart: the first planned route.
The dispatcher runs with ``--settle-s 0`` so that what is measured is the planner, not the settle time after a
restart (3 s by default: add it to the planning time for a default start). "Cold": an empty table cache
(``--cache-dir`` a new directory); "warm": the same directory again; "off": ``--no-cache``. The numba kernels
are compiled into their cache by ``make`` before (as after any ``make``). Times are wall seconds from the spawn.

The breakdown: the same steps, in the dispatcher's order, one after the other in a fresh interpreter each time
(:data:`STEPS_SCRIPT`), with the wall and CPU seconds of each, warm and cold cache.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import psutil

import schemas
from dispatcher.launch import child_env, free_port
from dispatcher.ride_cli import Client, Unavailable
from schemas import Location

from ._sys_fleet import Site, wait_until
from .dispatcher import OrderClock
from .report import Section, median

ANSWER_GOAL_S = 1.0
PLAN_GOAL_S = 2.0
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The start-up of fleet-dispatcher step by step, in its order (dispatcher/cli.py, RoutePlanner.prepare), each step
# timed alone: argv = cache directory, a free port. Prints [[step, wall s, CPU s], ...] as JSON. The first ride's
# steps stand for what the core does when it assigns it (a travel-time field, the exact routes, the traffic fit).
STEPS_SCRIPT = r"""
import json, sys, time
out, t = [], [time.perf_counter(), time.process_time()]
def step(name):
    now = [time.perf_counter(), time.process_time()]
    out.append([name, now[0] - t[0], now[1] - t[1]])
    t[:] = now
import dispatcher.cli as cli
step("imports before the Zenoh session (schemas, zenoh, the CLI)")
from schemas.transport import session_settings
links = cli.open_links(session_settings("router", listen=[f"tcp/127.0.0.1:{sys.argv[2]}"], lease_ms=2000), None,
                       False, 3.0)
step("Zenoh session open: the router listens")
from planner import load_course
from dispatcher import edge, journal, routes
step("imports after the session (numpy's users: planner, core, traffic, edge)")
args = cli.parser().parse_args(["--cache-dir", sys.argv[1]])
cache = cli.table_cache(args)
course = load_course("default", cache=cache)
step("course read (TOML; the terrain from the cache; cold: the PNG decoded)")
book = journal.Journal(sys.argv[1] + "/rides.sqlite")
core = cli.build_core(args, course, time.time(), book, cache)
step("planning grid (cache: read; cold: built, scipy.ndimage imported) and the core")
node = edge.DispatcherNode(links[0], __import__("schemas").Keys("demo"), core, book)
node._declare("fleet", links[0].session)
node._declare("rider", links[0].session)
step("queryables declared: the dispatcher answers from here")
planner = core.planner
import numba
step("warm-up thread: numba imported")
from planner import astar
a, b = planner.grid.cell_of("clubhouse"), planner.grid.cell_of("tee-3")
astar(planner.grid, a, b, heuristic="octile")
step("first kernel: numba's target context (its BLAS check imports scipy.linalg), the search kernel's code")
planner.load_kernels()
step("the other kernels' code (smoothing, traffic, fields)")
planner.travel_times_to(a, [b])
step("first ride: travel-time field to its pickup (one reverse Dijkstra)")
route = planner._plan(a, b, None, "exact")
from dispatcher.traffic import TrafficManager
TrafficManager(1.0, 0.0).plan("c", route.waypoints, [], 0.0)
step("first ride: its exact route and traffic fit")
for m in routes.SCIPY_MODULES:
    __import__(m)
step("scipy modules (matching several rides, detours, traffic)")
grid = planner.grid.grid
grid.prepare_landmarks(8, cache=planner.cache)
step("landmark heuristic (cache: read 46 MB; cold: built)")
from planner.segmented import default_block_size
grid.block_graph(default_block_size(grid), cache=planner.cache)
step("block graph (cache: read; cold: built)")
planner._trial_route(a, b)
step("guided trial route (the block graph's kernels)")
for link in links:
    link.close()
print(json.dumps(out))
"""
FIRST_ANSWER_STEP = "queryables declared: the dispatcher answers from here"
FIRST_ROUTE_STEP = "first ride: its exact route and traffic fit"


def one_start(cache_args: list[str], timeout: float = 240.0) -> dict[str, float]:
    """Spawn a dispatcher with ``cache_args`` next to a waiting cart; return the times (s from the spawn)."""
    with Site("startup") as site:
        site.fleet("cart", 0, prefix="cart-01", start="clubhouse")
        t0, w0 = time.perf_counter(), time.time()
        disp = site.start("dispatcher", "fleet-dispatcher", "--site", "demo", "--listen", site.endpoint, "--db",
                          str(site.dir / "rides.sqlite"), "--settle-s", "0", *cache_args)
        proc = psutil.Process(disp.pid)

        def cpu() -> tuple[float, float]:  # the dispatcher's CPU seconds so far: all its threads, its main thread
            t = proc.cpu_times()
            main = next((th for th in proc.threads() if th.id == proc.pid), None)
            return t.user + t.system, (main.user_time + main.system_time) if main else float("nan")
        session = site.session()
        client = Client(session, "demo", timeout=1.0, sender="bench-startup")
        clock = OrderClock(session, schemas.Keys("demo"))
        answered = None
        while answered is None and time.perf_counter() - t0 < timeout:
            with contextlib.suppress(Unavailable):
                client.fleet()
                answered = time.perf_counter() - t0
                answered_cpu = cpu()
            if answered is None:
                time.sleep(0.2)
        if answered is None:
            raise RuntimeError(f"no answer from the dispatcher within {timeout:.0f} s")
        client.timeout = 5.0
        ride = client.request(Location(place="clubhouse"), Location(place="tee-3"), request_id="startup-1")
        accepted = time.perf_counter() - t0
        got = clock.wait(ride.ride_id, timeout)
        if got is None:
            raise RuntimeError("the ride was never ordered")
        planned = got - t0
        planned_cpu = cpu()
        with contextlib.suppress(TimeoutError):  # the tables may come after the first route
            wait_until(lambda: "planner ready" in disp.log_text(), timeout, "the planner's tables")
        log = disp.log_text()
        m = re.search(r"planner ready in ([0-9.]+) s", log)
        ready_in = float(m.group(1)) if m else float("nan")
        m = re.search(r"planning from ([0-9.]+) s on", log)
        plans_in = float(m.group(1)) if m else float("nan")
        m = re.search(r"^(\S+ \S+) INFO dispatcher.edge: dispatcher \S+ serving", log, re.MULTILINE)
        serving = (datetime.datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp() - w0) if m \
            else float("nan")
        return {"answered": answered, "accepted": accepted, "planned": planned, "ready_in": ready_in,
                "plans_in": plans_in, "serving": serving,
                "state": ride.state, "answered_cpu": answered_cpu[0], "planned_cpu": planned_cpu[0],
                "planned_main_cpu": planned_cpu[1], "load": os.getloadavg()[0]}


def steps(cache: str) -> list[tuple[str, float, float]]:
    """One run of :data:`STEPS_SCRIPT` in a fresh interpreter: (step, wall s, CPU s), the interpreter's own start
    first."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True, cwd=ROOT)
    start = time.perf_counter() - t0
    out = subprocess.run([sys.executable, "-c", STEPS_SCRIPT, cache, str(free_port())], capture_output=True,
                         text=True, timeout=300, cwd=ROOT, env=child_env())
    if out.returncode != 0:
        raise RuntimeError(f"the start-up steps failed:\n{out.stderr[-3000:]}")
    return [("Python starts (the interpreter, site-packages)", start, float("nan")),
            *[tuple(row) for row in json.loads(out.stdout.strip().splitlines()[-1])]]


def breakdown(runs: int) -> Section:
    """The start-up's steps, warm and cold cache, median over ``runs`` fresh interpreters each."""
    warm: list[list] = []
    cold: list[list] = []
    cache = tempfile.mkdtemp(prefix="fairway-bench-steps-")
    try:
        for _ in range(runs):
            empty = tempfile.mkdtemp(prefix="fairway-bench-steps-cold-")
            try:
                cold.append(steps(empty))
            finally:
                shutil.rmtree(empty, ignore_errors=True)
        steps(cache)  # fills the warm cache
        warm = [steps(cache) for _ in range(runs)]
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    names = [row[0] for row in warm[0]]

    def med(rs, i, k):
        return median([r[i][k] for r in rs])

    answer_i, route_i = names.index(FIRST_ANSWER_STEP), names.index(FIRST_ROUTE_STEP)
    to_route = {key: sum(med(rs, i, 1) for i in range(route_i + 1)) for key, rs in (("warm", warm), ("cold", cold))}
    rows = []
    for i, name in enumerate(names):
        w, c = med(warm, i, 1), med(cold, i, 1)
        rows.append([name, f"{w:.3f}", "" if i == 0 else f"{med(warm, i, 2):.3f}",
                     f"{100 * w / to_route['warm']:.0f}%" if i <= route_i else "after",
                     f"{c:.3f}", "" if i == 0 else f"{med(cold, i, 2):.3f}",
                     f"{100 * c / to_route['cold']:.0f}%" if i <= route_i else "after"])
        if i in (answer_i, route_i):
            what = "first answer" if i == answer_i else "first route"
            rows.append([f"**= {what}** (sum of the steps above)",
                         f"**{sum(med(warm, j, 1) for j in range(i + 1)):.2f}**", "", "",
                         f"**{sum(med(cold, j, 1) for j in range(i + 1)):.2f}**", "", ""])
    sec = Section("Start-up breakdown: what costs what")
    sec.add(f"Each step of the start-up alone, in the dispatcher's order, in a fresh interpreter ({runs} runs each "
            "warm and cold, median wall seconds and CPU seconds of the process, zenoh's threads included; "
            "`bench/startup.py`, STEPS_SCRIPT). In the dispatcher the "
            "steps from numba's import on run on the warm-up thread while the main thread serves, and the first "
            "ride's steps on the main thread once the kernels are loaded; the share is of the sum up to the first "
            "route. The client's wait is not in it: a client retrying its router every 250 ms (then 500 ms, 1 s) "
            f"gets in at its next retry. Load average {os.getloadavg()[0]:.1f}.")
    sec.add("")
    sec.table(["step", "warm: wall s", "CPU s", "share", "cold: wall s", "CPU s", "share"], rows)
    return sec


def run(quick: bool) -> list[Section]:
    runs = 1 if quick else 5
    results: dict[str, list[dict]] = {"cold": [], "warm": [], "off": []}
    for i in range(runs):
        cache = tempfile.mkdtemp(prefix="fairway-bench-cache-")
        try:
            results["cold"].append(one_start(["--cache-dir", cache]))
            results["warm"].append(one_start(["--cache-dir", cache]))
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        results["off"].append(one_start(["--no-cache"]))
        print(f"  startup round {i + 1}/{runs}: " + ", ".join(
            f"{k} answered {v[-1]['answered']:.2f} s planned {v[-1]['planned']:.2f} s" for k, v in results.items()),
            flush=True)
    sec = Section("Dispatcher start-up: first answer and first planned route")
    sec.add(__doc__.split("\n\n", 1)[1].replace("\n", " ").strip())
    sec.add("")
    rows = []
    for label, key in (("warm cache", "warm"), ("cold cache (empty directory)", "cold"), ("no cache", "off")):
        rs = results[key]

        def m(k, rs=rs):
            return f"{median([r[k] for r in rs]):.2f}"

        rows.append([label, len(rs), m("serving"), m("answered"), f"{max(r['answered'] for r in rs):.2f}",
                     m("answered_cpu"), m("accepted"), m("plans_in"), m("planned"),
                     f"{max(r['planned'] for r in rs):.2f}", f"{m('planned_cpu')} ({m('planned_main_cpu')})",
                     m("ready_in"), f"{min(r['load'] for r in rs):.1f}-{max(r['load'] for r in rs):.1f}"])
    sec.table(["table cache", "starts", "serving s (log, median)", "first answer s (median)",
               "first answer s (worst)", "dispatcher CPU s by the first answer", "ride accepted s (median)",
               "planning from, s after serving (log)", "first planned route s (median)",
               "first planned route s (worst)", "dispatcher CPU s by the first route (main thread)",
               "tables ready, s after serving (log: planner ready)", "load average"], rows)
    sec.add("On a shared machine the wall times grow with the load (last column: 1-minute load average of a "
            "2-core machine, over the starts). The dispatcher's own CPU seconds up to each moment show what it "
            "needs: in all its threads, and (in brackets) in its main thread, which answers and plans the ride "
            "while the warm-up thread (kernels, scipy, tables, then the travel times to every place) runs beside "
            "it; add the waits (the cart's and the client's reconnection: a client retries its router after "
            "0.25, 0.75, 1.75 s, ...).")
    sec.add("")
    warm = results["warm"]
    cold = results["cold"]
    verdict = {True: "met", False: "not met"}
    wa, wp, ca = (median([r[k] for r in rs]) for rs, k in ((warm, "answered"), (warm, "planned"), (cold, "answered")))
    wa_w, wp_w, ca_w = (max(r[k] for r in rs) for rs, k in ((warm, "answered"), (warm, "planned"),
                                                              (cold, "answered")))
    wac, wpc, cac = (median([r[k] for r in rs]) for rs, k in ((warm, "answered_cpu"), (warm, "planned_cpu"),
                                                                (cold, "answered_cpu")))
    sec.add(f"**Goals** (median of {len(warm)} starts; worst in brackets): warm cache, answering within "
            f"{ANSWER_GOAL_S:.0f} s of the start: {wa:.2f} s ({wa_w:.2f}) (**{verdict[wa <= ANSWER_GOAL_S]}**), "
            f"planning within {PLAN_GOAL_S:.0f} s: {wp:.2f} s ({wp_w:.2f}) (**{verdict[wp <= PLAN_GOAL_S]}**); cold "
            f"cache, answering within {ANSWER_GOAL_S:.0f} s: {ca:.2f} s ({ca_w:.2f}) "
            f"(**{verdict[ca <= ANSWER_GOAL_S]}**), planning once the kernels are loaded, by exact A* until the "
            "tables are built (the log shows each table's progress). In CPU seconds of the dispatcher: "
            f"{wac:.2f} s to the first answer and {wpc:.2f} s to the first route with a warm cache, {cac:.2f} s to "
            "the first answer with a cold one. A ride asked for before the planner can plan is accepted and "
            f"journaled at once (state `{cold[0]['state']}`), and assigned when it can.")
    return [sec, breakdown(1 if quick else 5)]
