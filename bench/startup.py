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
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import time

import psutil

import schemas
from dispatcher.ride_cli import Client, Unavailable
from schemas import Location

from ._sys_fleet import Site
from .dispatcher import OrderClock
from .report import Section, median

ANSWER_GOAL_S = 1.0
PLAN_GOAL_S = 2.0


def one_start(cache_args: list[str], timeout: float = 240.0) -> dict[str, float]:
    """Spawn a dispatcher with ``cache_args`` next to a waiting cart; return the times (s from the spawn)."""
    with Site("startup") as site:
        site.fleet("cart", 0, prefix="cart-01", start="clubhouse")
        t0 = time.perf_counter()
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
        log = disp.log_text()
        m = re.search(r"planner ready in ([0-9.]+) s", log)
        ready_in = float(m.group(1)) if m else float("nan")
        return {"answered": answered, "accepted": accepted, "planned": planned, "ready_in": ready_in,
                "state": ride.state, "answered_cpu": answered_cpu[0], "planned_cpu": planned_cpu[0],
                "planned_main_cpu": planned_cpu[1], "load": os.getloadavg()[0]}


def run(quick: bool) -> list[Section]:
    runs = 1 if quick else 3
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
        rows.append([label, len(rs), f"{median([r['answered'] for r in rs]):.2f}",
                     f"{max(r['answered'] for r in rs):.2f}", f"{median([r['answered_cpu'] for r in rs]):.2f}",
                     f"{median([r['accepted'] for r in rs]):.2f}", f"{median([r['planned'] for r in rs]):.2f}",
                     f"{max(r['planned'] for r in rs):.2f}", f"{median([r['planned_cpu'] for r in rs]):.2f} "
                     f"({median([r['planned_main_cpu'] for r in rs]):.2f})",
                     f"{median([r['ready_in'] for r in rs]):.2f}", f"{median([r['load'] for r in rs]):.1f}"])
    sec.table(["table cache", "starts", "first answer s (median)", "first answer s (worst)",
               "dispatcher CPU s by the first answer", "ride accepted s (median)", "first planned route s (median)",
               "first planned route s (worst)", "dispatcher CPU s by the first route (main thread)",
               "planner ready after the core (log), s", "load average"], rows)
    sec.add("On a shared machine the wall times grow with the load (last column: 1-minute load average of a "
            "2-core machine). The dispatcher's own CPU seconds up to each moment show what it needs: in all its "
            "threads, and (in brackets) in its main thread, which answers and plans the ride while the warm-up "
            "thread (tables, kernels, then the travel times to every place) runs beside it, on the other core of "
            "a quiet machine; add the waits (the cart's and client's reconnection, at most 1 s each).")
    sec.add("")
    warm = results["warm"]
    cold = results["cold"]
    wa, wp = max(r["answered"] for r in warm), max(r["planned"] for r in warm)
    ca = max(r["answered"] for r in cold)
    wac, wpc, cac = (median([r[k] for r in rs]) for rs, k in ((warm, "answered_cpu"), (warm, "planned_cpu"),
                                                                (cold, "answered_cpu")))
    sec.add(f"**Goals**: warm cache, answering within {ANSWER_GOAL_S:.0f} s of the start: worst {wa:.2f} s "
            f"(**{'met' if wa <= ANSWER_GOAL_S else 'not met'}**), planning within {PLAN_GOAL_S:.0f} s: worst "
            f"{wp:.2f} s (**{'met' if wp <= PLAN_GOAL_S else 'not met'}**); cold cache, answering within "
            f"{ANSWER_GOAL_S:.0f} s: worst {ca:.2f} s (**{'met' if ca <= ANSWER_GOAL_S else 'not met'}**), planning "
            "once the tables are built (the log shows each table's progress). In CPU seconds of the dispatcher: "
            f"{wac:.2f} s to the first answer and {wpc:.2f} s to the first route with a warm cache, {cac:.2f} s to "
            "the first answer with a cold one. A ride asked for before the planner is ready is accepted and "
            f"journaled at once (state `{cold[0]['state']}`), and assigned when it is.")
    return [sec]
