"""The dispatcher's cost with a big fleet in flight, traffic on against `--no-traffic`, in one run (issue 11).

For 100 and 200 carts: `fleet-dispatcher --rrd FILE` (rerun logging on; the site router, planner warmed up as
deployed) and `fleet-cart --fleet N --spread --speedup 1` (the carts parked off the paths beside every place, as
on a golf day). Rides for 80% of the carts are requested from every place to another, and one more every
2 s; over a window while they run: the dispatcher's CPU (psutil, its own counters), the staleness of its view
of every online cart (a fleet-status reply's time minus each cart's `last_seen_ts`), and where its main loop
spent that time (its own per-part timers, the `loop_*_s` and `tick_*_s` metrics), as shares of one core.
"""

from __future__ import annotations

import collections
import contextlib
import random
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import psutil

from dispatcher.ride_cli import Client, Refused, Unavailable
from schemas import Location

from ._sys_fleet import SITE, CpuWindow, Site, pct, wait_until
from .report import Section

GOALS = {100: 30.0, 200: 60.0}  # % of one core, traffic on (issue 11)
STALE_GOAL_MS = 300.0
PLACES = ["clubhouse", "parking", "halfway-hut"] + [f"tee-{k}" for k in range(1, 10)] + [f"green-{k}" for k in range(1, 10)]


def one(n: int, traffic: bool, window_s: float) -> dict:
    extra = () if traffic else ("--no-traffic",)
    with Site(f"fleetload-{n}-{'traffic' if traffic else 'none'}") as site:
        rrd = site.dir / "fleet.rrd"
        disp = site.dispatcher("--settle-s", "1", "--rrd", str(rrd), *extra, timeout=300)
        fleet = site.start(f"fleet-{n}", "fleet-cart", "--id", "cart", "--site", SITE, "--connect", site.endpoint,
                           "--fleet", str(n), "--spread", "--speedup", "1", "--wait")
        session = site.session()
        client = Client(session, SITE, timeout=10.0, sender="bench-fleetload")

        def online() -> bool:
            with contextlib.suppress(Refused, Unavailable):
                return sum(c.online and c.mode is not None for c in client.fleet().carts) >= n
            return False

        wait_until(online, 300, f"{n} carts online")
        rng = random.Random(n)
        want = int(0.8 * n)
        k = 0
        for _ in range(want):
            a, b = rng.sample(PLACES, 2)
            k += 1
            client.request(Location(place=a), Location(place=b), request_id=f"load-{k}")

        def on_rides() -> int:
            fs = client.fleet()
            return sum(1 for c in fs.carts if c.ride_id)

        t_ramp = time.monotonic()
        with contextlib.suppress(TimeoutError, AssertionError):
            wait_until(lambda: on_rides() >= 0.7 * n, 120, "rides under way", interval=1.0)
        ramp_s = time.monotonic() - t_ramp
        m0 = dict(client.fleet().metrics)
        dproc = psutil.Process(disp.pid)
        samples = []
        spy = _sampler(disp.pid, window_s, site.dir / "dispatcher.spy") if traffic else None
        with CpuWindow({"dispatcher": disp.pid, "fleet": fleet.pid}) as win:
            t0 = time.monotonic()
            next_ride = t0
            while time.monotonic() - t0 < window_s:
                ts = time.perf_counter()
                fs = client.fleet()
                now = time.time()
                stale = [now - c.last_seen_ts for c in fs.carts if c.online and c.last_seen_ts]
                samples.append({"stale_max": max(stale), "stale_med": statistics.median(stale),
                                "rtt": (time.perf_counter() - ts) * 1e3,
                                "riding": sum(1 for c in fs.carts if c.ride_id)})
                if time.monotonic() >= next_ride:
                    next_ride += 2.0
                    a, b = rng.sample(PLACES, 2)
                    k += 1
                    with contextlib.suppress(Refused):
                        client.request(Location(place=a), Location(place=b), request_id=f"load-{k}")
                time.sleep(max(0.0, 1.0 - (time.perf_counter() - ts)))
        profile = _profile(spy)
        fs = client.fleet()
        m1 = dict(fs.metrics)
        wall = win.wall_s
        parts = {key: 100.0 * (m1.get(key, 0.0) - m0.get(key, 0.0)) / wall
                 for key in set(m1) | set(m0) if key.startswith(("loop_", "tick_")) and key.endswith("_s")
                 and key != "loop_busy_s"}
        return {"n": n, "traffic": traffic, "cpu": win.result["dispatcher"], "fleet_cpu": win.result["fleet"],
                "note": win.note(), "window": wall, "ramp_s": ramp_s, "samples": samples, "parts": parts,
                "rss": dproc.memory_info().rss / 2**20, "counters": dict(fs.counters),
                "near_misses": fs.counter("near_misses"), "profile": profile}


# Frames that only carry the others (the loop, the thread's entry): left out of the breakdown.
_CARRIERS = {"<module>", "run", "main", "_guarded", "_bootstrap", "_bootstrap_inner", "wrapper", "<listcomp>",
             "<genexpr>", "_wrapfunc", "__init__"}


def _sampler(pid: int, window_s: float, out: Path):
    """py-spy sampling the dispatcher at 50 Hz over the window (None, and the breakdown left out, without it)."""
    exe = shutil.which("py-spy", path=str(Path(sys.executable).parent)) or shutil.which("py-spy")
    if exe is None:
        return None
    proc = subprocess.Popen([exe, "record", "-p", str(pid), "-d", f"{window_s:.0f}", "-r", "50", "-f", "raw",
                             "-o", str(out), "--nonblocking"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return proc, out


def _profile(spy) -> dict | None:
    """Inclusive share of the dispatcher's busy samples per function (``file:function``), from py-spy's raw
    output (one line per stack: frames separated by ';', then the count)."""
    if spy is None:
        return None
    proc, out = spy
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return None
    if proc.returncode != 0 or not out.exists():
        return None
    total, incl = 0, collections.Counter()
    for line in out.read_text(encoding="utf-8").splitlines():
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        total += int(n)
        seen = set()
        for frame in stack.split(";"):
            name, _, where = frame.partition(" (")
            if name in _CARRIERS:
                continue
            key = f"{where.split(':')[0]}:{name}"
            if key not in seen:
                seen.add(key)
                incl[key] += int(n)
    return {"samples": total, "shares": {k: v / total for k, v in incl.most_common(16)}} if total else None


def run(quick: bool) -> list[Section]:
    window = 15.0 if quick else 30.0
    sizes = (100,) if quick else (100, 200)
    results = [one(n, traffic, window) for n in sizes for traffic in (True, False)]
    s = Section("Dispatcher CPU with a big fleet in flight: traffic on and off, side by side")
    s.add(__doc__.split("\n\n", 1)[1].strip())
    s.add()
    rows = []
    for r in results:
        smp = r["samples"]
        goal = GOALS.get(r["n"]) if r["traffic"] else None
        rows.append([r["n"], "on" if r["traffic"] else "off (`--no-traffic`)", r["cpu"],
                     f"<= {goal:.0f}%: {'met' if r['cpu'] <= goal else 'NOT met'}" if goal else "",
                     statistics.mean(x["riding"] for x in smp), max(x["stale_max"] for x in smp) * 1e3,
                     statistics.median(x["stale_med"] for x in smp) * 1e3, pct([x["rtt"] for x in smp], 50),
                     r["rss"], r["near_misses"]])
    s.table(["carts", "traffic", "dispatcher CPU % of a core", "goal", "carts on rides (mean)", "staleness max ms",
             "staleness median ms", "fleet-status rtt p50 ms", "RSS MB", "near misses"], rows)
    for n in sizes:
        on = next(r for r in results if r["n"] == n and r["traffic"])
        off = next(r for r in results if r["n"] == n and not r["traffic"])
        s.add(f"- {n} carts: traffic costs {on['cpu'] - off['cpu']:+.1f} points of a core over `--no-traffic` "
              f"({on['cpu'] / max(off['cpu'], 0.1):.1f}x); staleness max {max(x['stale_max'] for x in on['samples']) * 1e3:.0f} ms "
              f"(goal <= {STALE_GOAL_MS:.0f} ms). Machine: {on['note']}.")
    s.add()
    s.add("Where the dispatcher's main loop spent its time (share of one core over the window; `loop_state` is "
          "handling cart states, `loop_poses` taking in poses, `loop_tick` the 10 Hz tick, whose parts are the "
          "`tick_*` rows; `loop_rerun` the rerun logging; `loop_journal_publish` committing the journal and "
          "publishing orders and events):")
    s.add()
    keys = sorted({k for r in results for k in r["parts"]}, key=lambda k: (not k.startswith("loop_"), k))
    s.table(["part", *[f"{r['n']} carts, traffic {'on' if r['traffic'] else 'off'}" for r in results]],
            [[k.removesuffix("_s"), *[r["parts"].get(k, 0.0) for r in results]] for k in keys])
    for r in results:
        prof = r.get("profile")
        if not prof:
            continue
        s.add()
        s.add(f"Sampled with py-spy, {r['n']} carts, traffic on ({prof['samples']} samples of the dispatcher at 50 Hz "
              "while it was busy): the functions that took the most, each with everything it calls, as a share of "
              "the samples and of one core (functions nest: the shares overlap).")
        s.add()
        s.table(["function (file:name)", "share of the samples %", "% of a core"],
                [[f"`{k}`", 100.0 * v, v * r["cpu"]] for k, v in prof["shares"].items()])
    return [s]


if __name__ == "__main__":
    import sys

    for sec in run("--quick" in sys.argv):
        print(sec.markdown())
