"""Dispatcher: ride latency, load with 100 carts and rerun on, and ride throughput; real processes on loopback.

(a) Latency. ``fleet-dispatcher`` (the site router, planner warmed up as deployed) and one ``fleet-cart --fleet 20``
    process on the default course. A rider client sends ride requests one at a time (``Client.request``) while a
    subscriber on ``fairway/demo/cart/*/order`` timestamps the order carrying that ride's id; each ride is then
    cancelled so 20 carts stay free. Also the planning time the dispatcher reports in FleetStatus.
(b) Load. The dispatcher with ``--rrd`` (rerun logging on) and ``fleet-cart --fleet 100`` at 10 Hz poses, rides in
    flight: the dispatcher's CPU over a window, and signs of a growing backlog sampled every second (fleet-status
    round trip, pose-to-dispatcher staleness from ``last_seen_ts``, main-loop busy share, RSS).
(c) Throughput. Ride requests from several client threads at once: on the site of (b) with free carts (each ride
    is assigned and two legs planned), and on a dispatcher with no carts (rides only journaled and queued).
Every process is ended by its Process object; the journal is SQLite on disk (synchronous=FULL) in a temp dir.
"""

from __future__ import annotations

import contextlib
import os
import random
import statistics
import threading
import time

import psutil

import schemas
from dispatcher.demo import ride_stream
from dispatcher.ride_cli import Client, Refused, Unavailable
from schemas import Location, Order

from ._sys_fleet import LAST_LOGS, SITE, CpuWindow, Site, pct, wait_until
from .report import Section

CPU_GOAL = 50.0  # % of one core for the dispatcher with 100 carts and rerun on


class OrderClock:
    """perf_counter time of the first (non-cancel) order seen for each ride."""

    def __init__(self, session, keys: schemas.Keys):
        self.cond = threading.Condition()
        self.first: dict[str, float] = {}
        self.count = 0
        self.sub = session.declare_subscriber(keys.all_orders, self._on)

    def _on(self, sample) -> None:
        t = time.perf_counter()
        try:
            order = schemas.decode(sample.payload.to_bytes(), expect=Order)
        except schemas.SchemaError:
            return
        with self.cond:
            self.count += 1
            if order.ride_id and not order.cancel and order.ride_id not in self.first:
                self.first[order.ride_id] = t
                self.cond.notify_all()

    def wait(self, ride_id: str, timeout: float) -> float | None:
        with self.cond:
            self.cond.wait_for(lambda: ride_id in self.first, timeout)
            return self.first.get(ride_id)


def check_alive(proc) -> None:
    if not proc.alive():
        raise RuntimeError(f"the dispatcher exited with status {proc.popen.returncode}")


def wait_fleet(client: Client, n: int, disp, timeout: float = 120) -> None:
    def ready():
        check_alive(disp)
        return sum(c.online and c.mode is not None for c in client.fleet().carts) >= n

    wait_until(ready, timeout, f"{n} carts online with a state at the dispatcher", interval=0.25)


def place(name: str) -> Location:
    return Location(place=name)


# --- (a) latency ---------------------------------------------------------------------------------------------
def latency(quick: bool, traffic_args: tuple[str, ...] = ()) -> dict:
    n_rides = 40 if quick else 120
    with Site("dispatcher-latency") as site:
        t0 = time.monotonic()
        disp = site.dispatcher("--settle-s", "1", *traffic_args)
        startup_s = time.monotonic() - t0
        print(f"  dispatcher: (a) dispatcher ready in {startup_s:.1f} s (planner warm-up included)", flush=True)
        fleet = site.fleet("fleet-20", 20)
        session = site.session()
        client = Client(session, SITE, timeout=10.0, sender="bench-rider")
        orders = OrderClock(session, site.keys)
        wait_fleet(client, 20, disp)
        time.sleep(1.2)  # past the dispatcher's settle time
        rng = random.Random(5)
        plan = ride_stream(rng, n_rides)
        reply_ms, order_ms, states = [], [], {}
        missing = 0
        with CpuWindow({"dispatcher": disp.pid, "fleet": fleet.pid}) as win:
            for i, (pickup, dropoff) in enumerate(plan):
                t_req = time.perf_counter()
                acc = client.request(place(pickup), place(dropoff), request_id=f"bench-lat-{i}")
                t_rep = time.perf_counter()
                reply_ms.append((t_rep - t_req) * 1e3)
                states[acc.state] = states.get(acc.state, 0) + 1
                t_ord = orders.wait(acc.ride_id, 5.0)
                if t_ord is None:
                    missing += 1
                else:
                    order_ms.append((t_ord - t_req) * 1e3)
                with contextlib.suppress(Refused):
                    client.cancel(acc.ride_id, "benchmark: keep the carts free")
                time.sleep(rng.uniform(0.05, 0.15))
                if (i + 1) % 20 == 0:
                    print(f"  dispatcher: (a) {i + 1}/{n_rides} rides, order p50 {statistics.median(order_ms):.1f} ms",
                          flush=True)
        fs = client.fleet()
        return {"rides": n_rides, "reply_ms": reply_ms, "order_ms": order_ms, "missing": missing, "states": states,
                "startup_s": startup_s, "plan_p50": fs.metric("planning_ms_p50"), "plan_p95": fs.metric("planning_ms_p95"),
                "plan_max": fs.metric("planning_ms_max"), "commit_ms": fs.metric("journal_commit_ms_mean"),
                "cpu": win.result["dispatcher"], "fleet_cpu": win.result["fleet"], "note": win.note()}


# --- (c) throughput ------------------------------------------------------------------------------------------
def parallel(items: list, threads: int, call, disp=None) -> tuple[list[tuple[float, object, float]], dict[str, int],
                                                                   float]:
    """Run ``call(client, i, item)`` for every item from ``threads`` client threads; (reply time, result, latency
    ms) of every success, refusals by code, and the wall time of the whole burst. Stops (raises) if the
    dispatcher process ``disp`` exits meanwhile."""
    lock = threading.Lock()
    nxt = iter(range(len(items)))
    done: list[tuple[float, object, float]] = []
    errors: dict[str, int] = {}

    def worker(client: Client) -> None:
        while True:
            with lock:
                i = next(nxt, None)
            if i is None or (disp is not None and not disp.alive()):
                return
            t = time.perf_counter()
            try:
                res = call(client, i, items[i])
                t1 = time.perf_counter()
                with lock:
                    done.append((t1, res, (t1 - t) * 1e3))
            except Refused as exc:
                with lock:
                    errors[exc.msg.code] = errors.get(exc.msg.code, 0) + 1
            except Unavailable:
                with lock:
                    errors["unavailable"] = errors.get("unavailable", 0) + 1

    clients = [Client(call.session, SITE, timeout=15.0, sender=f"bench-{k}") for k in range(threads)]
    workers = [threading.Thread(target=worker, args=(c,), daemon=True) for c in clients]
    t0 = time.perf_counter()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    wall = time.perf_counter() - t0
    if disp is not None:
        check_alive(disp)
    return [(t - t0, r, ms) for t, r, ms in done], errors, wall


class Requests:
    def __init__(self, session, tag: str):
        self.session = session
        self.tag = tag

    def __call__(self, client: Client, i: int, trip: tuple[str, str]):
        return client.request(place(trip[0]), place(trip[1]), request_id=f"bench-{self.tag}-{i}")


class Cancels:
    def __init__(self, session):
        self.session = session

    def __call__(self, client: Client, i: int, ride_id: str):
        return client.cancel(ride_id, "benchmark round over")


def throughput(session, rounds: int, per_round: int, tag: str, seed: int, disp, threads: int = 8,
               cancel_last: bool = True) -> dict:
    """``rounds`` bursts of ``per_round`` ride requests from ``threads`` threads; after each burst every accepted
    ride is cancelled (also from ``threads`` threads), except after the last one unless ``cancel_last``."""
    rng = random.Random(seed)
    out = {"rounds": [], "threads": threads, "per_round": per_round, "errors": {}, "states": {}, "lat": [],
           "cancel_rates": [], "cancel_refused": {}}
    for r in range(rounds):
        done, errors, wall = parallel(ride_stream(rng, per_round), threads, Requests(session, f"{tag}{r}"), disp)
        if errors.get("internal"):
            raise RuntimeError(f"the dispatcher answered {errors['internal']} requests with an internal error")
        times = sorted(t for t, _, _ in done)
        for _, acc, ms in done:
            out["states"][acc.state] = out["states"].get(acc.state, 0) + 1
            out["lat"].append(ms)
        for k, v in errors.items():
            out["errors"][k] = out["errors"].get(k, 0) + v
        third = len(times) // 3
        first = third / times[third - 1] if third >= 2 else float("nan")
        last = (third - 1) / (times[-1] - times[-third]) if third >= 2 else float("nan")
        out["rounds"].append({"accepted": len(done), "wall": wall, "rate": len(done) / wall, "first": first,
                              "last": last})
        msg = f"  dispatcher: (c) {tag} round {r + 1}/{rounds}: {len(done)} accepted in {wall:.2f} s = {len(done) / wall:.0f}/s"
        if cancel_last or r < rounds - 1:
            cdone, cerr, cwall = parallel([acc.ride_id for _, acc, _ in done], threads, Cancels(session), disp)
            out["cancel_rates"].append(len(cdone) / cwall)
            for k, v in cerr.items():
                out["cancel_refused"][k] = out["cancel_refused"].get(k, 0) + v
            msg += f"; {len(cdone)} cancelled at {len(cdone) / cwall:.0f}/s"
        print(msg, flush=True)
    acc = sum(x["accepted"] for x in out["rounds"])
    out["accepted"] = acc
    out["requests"] = rounds * per_round
    out["rate"] = acc / sum(x["wall"] for x in out["rounds"])
    return out


def fmt_states(d: dict) -> str:
    return ", ".join(f"{v} {k}" for k, v in sorted(d.items())) or "none"


# --- (b) load, with (c) on the same site first ---------------------------------------------------------------
def load(quick: bool, traffic_args: tuple[str, ...] = ()) -> tuple[dict, dict]:
    window_s = 12.0 if quick else 30.0
    rounds, per_round = (2, 60) if quick else (4, 80)
    with Site("dispatcher-load") as site:
        rrd = site.dir / "fleet.rrd"
        disp = site.dispatcher("--settle-s", "1", "--rrd", str(rrd), *traffic_args)
        fleet = site.fleet("fleet-100", 100)
        session = site.session()
        client = Client(session, SITE, timeout=10.0, sender="bench-load")
        t0 = time.monotonic()
        wait_fleet(client, 100, disp)
        print(f"  dispatcher: (b) 100 carts online at the dispatcher after {time.monotonic() - t0:.1f} s", flush=True)
        time.sleep(1.5)
        with CpuWindow({"dispatcher": disp.pid, "fleet": fleet.pid}) as bw:
            thr = throughput(session, rounds, per_round, "free", 7, disp, cancel_last=False)
        thr["cpu"] = bw.result["dispatcher"]
        thr["note"] = bw.note()
        time.sleep(1.0)
        # (b): the burst's rides are in flight; one more request every 2 s keeps rides coming.
        dproc = psutil.Process(disp.pid)
        rng = random.Random(9)
        trickle = ride_stream(rng, int(window_s))
        samples = []
        rss0 = dproc.memory_info().rss / 2**20
        rrd0 = rrd.stat().st_size if rrd.exists() else 0
        busy0 = client.fleet().metric("loop_busy_s") or 0.0
        tb0 = time.monotonic()
        k = 0
        with CpuWindow({"dispatcher": disp.pid, "fleet": fleet.pid}) as win:
            while (t := time.monotonic() - tb0) < window_s:
                c0 = dproc.cpu_times()
                ts = time.perf_counter()
                fs = client.fleet()
                now = time.time()
                rtt = (time.perf_counter() - ts) * 1e3
                stale = [now - c.last_seen_ts for c in fs.carts if c.online and c.last_seen_ts]
                samples.append({"t": t, "rtt": rtt, "stale_med": statistics.median(stale), "stale_max": max(stale),
                                "rss": dproc.memory_info().rss / 2**20, "busy": fs.metric("loop_busy_s") or 0.0,
                                "open": len(fs.rides), "waiting": fs.counter("rides_waiting")})
                if t >= 2.0 * k and k < len(trickle):
                    p, d = trickle[k]
                    k += 1
                    with contextlib.suppress(Refused):
                        client.request(place(p), place(d), request_id=f"bench-trickle-{k}")
                time.sleep(max(0.0, 1.0 - (time.perf_counter() - ts)))
                c1 = dproc.cpu_times()
                samples[-1]["cpu"] = 100.0 * ((c1.user + c1.system) - (c0.user + c0.system)) / \
                    max(time.perf_counter() - ts, 1e-3)
        fs = client.fleet()
        busy1 = fs.metric("loop_busy_s") or 0.0
        wall = win.wall_s
        rrd1 = rrd.stat().st_size if rrd.exists() else 0
        modes: dict[str, int] = {}
        for c in fs.carts:
            modes[c.mode or "?"] = modes.get(c.mode or "?", 0) + 1
        res = {"window": wall, "cpu": win.result["dispatcher"], "fleet_cpu": win.result["fleet"], "note": win.note(),
               "samples": samples, "rss0": rss0, "rss1": dproc.memory_info().rss / 2**20,
               "busy_share": 100.0 * (busy1 - busy0) / wall, "rrd_mb_min": (rrd1 - rrd0) / 2**20 / wall * 60,
               "rrd_mb": rrd1 / 2**20, "open": len(fs.rides), "modes": modes, "load": win.load0,
               "bad": fs.counter("bad_messages"), "trickle": k}
        print(f"  dispatcher: (b) {wall:.0f} s window: dispatcher {res['cpu']:.1f}% CPU, fleet {res['fleet_cpu']:.1f}%, "
              f"fleet-status rtt p50 {pct([s['rtt'] for s in samples], 50):.1f} ms, staleness max "
              f"{max(s['stale_max'] for s in samples) * 1e3:.0f} ms; {win.note()}", flush=True)
        return res, thr


def queue_only(quick: bool) -> dict:
    rounds, per_round = (2, 400) if quick else (5, 800)
    with Site("dispatcher-queue") as site:
        disp = site.dispatcher("--settle-s", "0.5", "--no-warmup")
        session = site.session()
        time.sleep(0.7)
        with CpuWindow({"dispatcher": disp.pid}) as win:
            res = throughput(session, rounds, per_round, "queue", 3, disp)
        res["cpu"] = win.result["dispatcher"]
        res["note"] = win.note()
        return res


def dispatcher_error(site_dir_logs: str) -> str:
    """The last line of the last traceback in a dispatcher log (what made it fail)."""
    lines = [ln for ln in site_dir_logs.splitlines() if ln and not ln.startswith((" ", "\t"))]
    for i in range(len(lines) - 1, -1, -1):
        if lines[i].startswith("Traceback"):
            return lines[i + 1][:300] if i + 1 < len(lines) else "?"
    return lines[-1][:300] if lines else "?"


def with_traffic_fallback(what: str, fn, quick: bool, failed_before: str | None = None):
    """Measure with the dispatcher as deployed (traffic reservations on); if that run fails, say why and measure
    again with ``--no-traffic`` so the numbers exist (directly, when an earlier part already failed that way)."""
    if failed_before:
        print(f"  dispatcher: {what}: --no-traffic, as traffic on failed before", flush=True)
        return fn(quick, ("--no-traffic",)), f"not tried with traffic on, as part (a) failed that way: {failed_before}"
    try:
        return fn(quick), None
    except Exception as exc:
        reason = f"{type(exc).__name__}: {exc}"[:300]
        log = LAST_LOGS.get("dispatcher", "")
        cause = dispatcher_error(log) if log else "?"
        print(f"  dispatcher: {what} FAILED with traffic on ({reason}; dispatcher log: {cause}); measuring again "
              "with --no-traffic", flush=True)
        return fn(quick, ("--no-traffic",)), f"{reason} (dispatcher: {cause})"


def run(quick: bool) -> list[Section]:
    lat, lat_fail = with_traffic_fallback("(a) latency", latency, quick)
    (ld, thr), load_fail = with_traffic_fallback("(b)/(c) load", load, quick, lat_fail)
    lat["traffic_failure"], ld["traffic_failure"] = lat_fail, load_fail
    q = queue_only(quick)
    return report(lat, ld, thr, q, quick)


def report(lat: dict, ld: dict, thr: dict, q: dict, quick: bool) -> list[Section]:
    out = []

    def traffic_note(sec: Section, failure: str | None) -> None:
        if failure:
            sec.add(f"- **Measured with `--no-traffic`.** With traffic reservations on (the default) this run failed: "
                    f"{failure}. The numbers above are for the dispatcher planning every cart alone.")
        else:
            sec.add("- Traffic reservations on (the dispatcher's default).")

    s = Section("Dispatcher: ride request to order latency (20 carts)")
    s.add(f"`fleet-dispatcher` (the site router; planner warmed up as deployed, ready {lat['startup_s']:.1f} s after "
          f"start) and `fleet-cart --fleet 20 --speedup 1` on the default course; {lat['rides']} rides (golfers' "
          "trips: clubhouse to tee 1, green k to tee k+1, ...) requested one at a time, each cancelled once its "
          "order is out so every cart stays free. `reply` is the client's request round trip (RideAccepted); "
          "`order` is from sending the request to a subscriber receiving that ride's Order (planned, journaled with "
          "an fsync, then published; it goes out before the reply).")
    s.add()
    s.table(["", "p50 ms", "p99 ms", "max ms", "mean ms"],
            [[k, pct(v, 50), pct(v, 99), max(v), statistics.mean(v)] for k, v in
             (("request -> reply", lat["reply_ms"]), ("request -> order published", lat["order_ms"]))])
    s.add(f"- Planning time reported by the dispatcher (FleetStatus metrics, last 200 legs planned): "
          f"p50 {lat['plan_p50']:.1f} ms, p95 {lat['plan_p95']:.1f} ms, max {lat['plan_max']:.1f} ms; journal commit "
          f"mean {lat['commit_ms'] or float('nan'):.2f} ms per batch. (The dispatcher's metric includes the one "
          "route it plans at start-up to compile the planner, which is what `max` shows when it is far above p95.)")
    s.add(f"- Replies: {fmt_states(lat['states'])}; rides with no order within 5 s: {lat['missing']}. Dispatcher CPU "
          f"during the run {lat['cpu']:.0f}% of a core, the 20-cart process {lat['fleet_cpu']:.0f}%; {lat['note']}.")
    traffic_note(s, lat["traffic_failure"])
    out.append(s)

    smp = ld["samples"]
    third = max(1, len(smp) // 3)
    first, last = smp[:third], smp[-third:]
    s = Section("Dispatcher: load with 100 carts at 10 Hz and rerun logging on")
    s.add(f"`fleet-dispatcher --rrd FILE` (the site router) and `fleet-cart --fleet 100 --speedup 1`; "
          f"the last {thr['per_round']} rides of part (c) in flight at the start, one more requested every 2 s "
          f"({ld['trickle']} in the window); at the end {ld['open']} rides open, carts: {fmt_states(ld['modes'])}. "
          f"Sampled every second over a {ld['window']:.0f} s window: a fleet-status query round trip, the staleness "
          "of the dispatcher's view of every online cart (reply time minus its `last_seen_ts`: the dispatcher "
          "updates it for every pose it takes in), the dispatcher's CPU and RSS.")
    s.add()
    verdict = "met" if ld["cpu"] <= CPU_GOAL else "NOT met"
    s.add(f"- **Dispatcher CPU over the window: {ld['cpu']:.1f}% of one core (goal <= {CPU_GOAL:.0f}%: {verdict})**; "
          f"its main loop was busy {ld['busy_share']:.1f}% of the time (the `loop_busy_s` metric). The 100-cart "
          f"process used {ld['fleet_cpu']:.0f}%. {ld['note']}.")
    s.add()

    def row(name, part):
        return [name, statistics.mean([x["cpu"] for x in part]), pct([x["rtt"] for x in part], 50),
                max(x["rtt"] for x in part), statistics.median([x["stale_med"] for x in part]) * 1e3,
                max(x["stale_max"] for x in part) * 1e3, part[-1]["rss"]]

    s.table(["part of the window", "CPU %", "fleet-status rtt p50 ms", "rtt max ms", "staleness median ms",
             "staleness max ms", "RSS MB (end)"],
            [row(f"first {third} s", first), row(f"last {third} s", last), row("whole window", smp)])
    grow = ld["rss1"] - ld["rss0"]
    bounded = max(x["stale_max"] for x in last) < 1.0 and pct([x["rtt"] for x in last], 50) < 100
    s.add(f"- Backlog: {'none seen' if bounded else 'POSSIBLE'}: staleness stays "
          f"{'bounded' if bounded else 'high'} (last third max {max(x['stale_max'] for x in last) * 1e3:.0f} ms vs "
          f"first third {max(x['stale_max'] for x in first) * 1e3:.0f} ms), fleet-status answers in "
          f"{pct([x['rtt'] for x in last], 50):.1f} ms (p50, last third). RSS {ld['rss0']:.0f} -> {ld['rss1']:.0f} MB "
          f"({grow:+.1f} MB over the window).")
    s.add(f"- Recording: {ld['rrd_mb_min']:.1f} MB per minute ({ld['rrd_mb']:.1f} MB at the end); malformed messages "
          f"counted: {ld['bad']}.")
    traffic_note(s, ld["traffic_failure"])
    out.append(s)

    s = Section("Dispatcher: ride throughput (accepted rides per second)")
    s.add("Bursts of ride requests from 8 client threads at once (8 queries in flight), each `Client.request` "
          "waiting for its RideAccepted; after each burst its rides are cancelled (from 8 threads too) so the next "
          "burst finds the same conditions, while the dispatcher's ride book keeps growing. With carts: the site of "
          "the load test (100 free carts, rerun on): every ride is matched, both legs planned, journaled and the "
          "order published. Queue only: a dispatcher with no carts (`--no-warmup`): rides are validated, journaled "
          "and queued. `first/last third`: accept rate over the first and last third of a burst's replies.")
    s.add()
    rows = []
    for name, d in (("100 free carts", thr), ("no carts (queue only)", q)):
        for i, r in enumerate(d["rounds"]):
            rows.append([name if i == 0 else "", f"{i + 1} ({i * d['per_round']} rides before)", r["accepted"],
                         r["rate"], r["first"], r["last"],
                         d["cancel_rates"][i] if i < len(d["cancel_rates"]) else float("nan")])
    s.table(["case", "burst", "accepted", "rides/s", "first third /s", "last third /s", "cancels/s"], rows)
    s.table(["case", "requests", "accepted rides/s (all bursts)", "reply p50 ms", "reply p99 ms",
             "dispatcher CPU % (whole run)", "replies", "refused"],
            [[name, d["requests"], d["rate"], pct(d["lat"], 50), pct(d["lat"], 99), d["cpu"], fmt_states(d["states"]),
              fmt_states(d["errors"])] for name, d in (("100 free carts", thr), ("no carts (queue only)", q))])
    for name, d in (("With carts", thr), ("Queue only", q)):
        r0, r1 = d["rounds"][0]["rate"], d["rounds"][-1]["rate"]
        s.add(f"- {name}: the last burst ran at {r1 / r0:.0%} of the first one's rate, with "
              f"{(len(d['rounds']) - 1) * d['per_round']} more rides in the dispatcher's book (finished rides stay in it).")
    if ld["traffic_failure"]:
        s.add("- With carts: measured with `--no-traffic` (see the load section).")
    s.add(f"- With carts: {thr['note']}. Cancels refused: {fmt_states(thr['cancel_refused'])} (a ride whose cart "
          "was already at the pickup is boarding at once, and can no longer be cancelled).")
    s.add(f"- Queue only: {q['note']}. Cancels refused: {fmt_states(q['cancel_refused'])}.")
    if quick:
        s.add("- Quick run: fewer rides and a shorter load window than the full benchmark.")
    out.append(s)
    return out


if __name__ == "__main__":  # a single part, for development: python -m bench.dispatcher [--quick]
    import sys

    for sec in run("--quick" in sys.argv):
        print(sec.markdown())
    print(f"load average now {os.getloadavg()[0]:.2f}")
