"""``fleet-demo``: a live local fleet on a course, from one command.

    fleet-demo --carts 6 --rides 30 --speedup 10 --rrd demo.rrd [--seed S] [--course default|crescent-hill|FILE]
               [--rerun-grpc PORT]

It starts the site router (``fleet-router``, on a free loopback port: a dispatcher restart does not cut the carts
off), a dispatcher connected to it and one ``fleet-cart`` process per cart, sends a stream of realistic ride
requests made from the places the course has (clubhouse to the first tee, green k to tee k+1, to and from the
halfway hut and the parking where there are some; see course_trips), some cancelled, from named riders, prints a
line per ride event that matters (who, from where to where, which cart, how long the rider waited) and the fleet
every 5 s, waits until every ride has ended, prints a summary and stops every process. Every time it prints is in
simulated seconds (wall seconds x ``--speedup``), each line starting with the simulated time since the demo began.
Exit status 0 only when every ride that was not cancelled was completed. Logs and the journal go to ``--workdir``.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import random
import re
import shutil
import signal
import statistics
import sys
import threading
import time
from pathlib import Path

import zenoh

import schemas
from cart_agent.zenoh_session import open_session
from planner import CourseError, load_course
from schemas import Location, RideEvent
from schemas.transport import session_settings

from .launch import Process, free_port, port_free, wait_until
from .ride_cli import Client, Refused, Unavailable
from .words import mode_text, ride_event_text, ride_head

log = logging.getLogger("fleet-demo")

RIDERS = ("Alvarez", "Brown", "Chen", "Dubois", "Eriksen", "Fischer", "Garcia", "Haddad", "Ito", "Jensen",
          "Kowalski", "Larsen", "Moreau", "Nakamura", "Okafor", "Patel", "Quinn", "Rossi", "Schmidt", "Tanaka")
START_PLACES = ("clubhouse", "parking", "halfway-hut", "charger-1", "tee-5", "green-3", "tee-8", "green-6",
                "charger-2", "tee-2", "green-7", "tee-4")
DEFAULT_PLACES = (*START_PLACES, "charger-3", "charger-4", *(f"{k}-{n}" for k in ("tee", "green") for n in range(1, 10)))


def _holes(names) -> list[int]:
    return sorted({int(m.group(2)) for n in names if (m := re.fullmatch(r"(tee|green)-(\d+)", n))})


def start_places(names) -> list[str]:
    """Where the demo's carts start, in order: the usual spots the course has, then its other places."""
    names = set(names)
    first = [p for p in START_PLACES if p in names]
    return first + sorted(names - set(first))


def course_trips(names) -> tuple[list[tuple[str, str]], list[int]]:
    """Golfers' trips on a course with these place names, and their weights: to the first tee, from each green to
    the next hole's tee, tee to green on a few holes, the halfway hut and parking when the course has them, home
    from the last green. Holes a course does not name (a tee without ref) are left out."""
    names = set(names)
    home = "clubhouse" if "clubhouse" in names else min(names)
    holes = _holes(names)
    tees = [k for k in holes if f"tee-{k}" in names]
    greens = [k for k in holes if f"green-{k}" in names]
    hut = "halfway-hut" if "halfway-hut" in names else None
    mid = holes[len(holes) // 2 - 1] if len(holes) >= 2 else None
    trips: list[tuple[tuple[str, str], int]] = []
    if tees:
        trips.append(((home, f"tee-{tees[0]}"), 4))
    if "parking" in names:
        trips.append((("parking", home), 1))
    if hut and mid is not None and mid in greens:
        trips.append(((f"green-{mid}", hut), 2))
    if hut and mid is not None and mid + 1 in tees:
        trips.append(((hut, f"tee-{mid + 1}"), 2))
    if greens:
        trips.append(((f"green-{greens[-1]}", home), 3))
    if hut:
        trips.append(((home, hut), 1))
    trips += [((f"green-{k}", f"tee-{k + 1}"), 3) for k in greens if k + 1 in tees]
    spread = sorted({holes[i] for i in (2, 5, len(holes) - 2) if 0 <= i < len(holes)})
    # Holes the green-to-next-tee chain misses (a neighbour's tee or green is not named) are played on their own.
    broken = [k for k in holes[1:-1] if k - 1 not in greens or k + 1 not in tees]
    trips += [((f"tee-{k}", f"green-{k}"), 1) for k in sorted(set(spread) | set(broken)) if k in tees and k in greens]
    trips = [(t, w) for t, w in trips if t[0] != t[1]]
    if not trips:  # a course without holes: between any two places
        ordered = sorted(names)
        trips = [((a, b), 1) for a, b in zip(ordered, ordered[1:] + ordered[:1], strict=True) if a != b]
    return [t for t, _ in trips], [w for _, w in trips]


def ride_stream(rng: random.Random, n: int, names=DEFAULT_PLACES) -> list[tuple[str, str]]:
    """``n`` golfers' rides on a course with these place names (default: the built-in course's), see course_trips."""
    trips, weights = course_trips(names)
    if not trips:
        raise ValueError("the course has fewer than two places: no rides to make")
    return [rng.choices(trips, weights)[0] for _ in range(n)]


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    k = min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))
    return s[k]


class EventLog:
    """Every ride event seen, with the wall time it arrived."""

    def __init__(self):
        self.lock = threading.Lock()
        self.events: dict[str, list[tuple[float, RideEvent]]] = {}
        self.fresh: queue.Queue = queue.Queue()  # (arrival, event) not yet printed, first arrival of each only
        self._seen: set[tuple[str, int]] = set()

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            ev = schemas.decode(sample.payload.to_bytes(), expect=RideEvent)
        except schemas.SchemaError:
            return
        now = time.time()
        with self.lock:
            self.events.setdefault(ev.ride_id, []).append((now, ev))
            if (ev.ride_id, ev.event_index) not in self._seen:
                self._seen.add((ev.ride_id, ev.event_index))
                self.fresh.put((now, ev))

    def states(self, ride_id: str) -> list[str]:
        with self.lock:
            evs = sorted(self.events.get(ride_id, []), key=lambda e: e[1].event_index)
        seen, out = set(), []
        for _, e in evs:
            if e.event_index not in seen:
                seen.add(e.event_index)
                out.append(e.state)
        return out

    def first(self, ride_id: str, state: str) -> float | None:
        with self.lock:
            return next((t for t, e in self.events.get(ride_id, []) if e.state == state), None)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-demo", description="Run a live local fleet on a course (built-in or a "
                                "course TOML): a router, a dispatcher, one agent per simulated cart and rides "
                                "between the places the course has. Times are simulated seconds (wall seconds x "
                                "--speedup).")
    p.add_argument("--carts", type=int, default=6, help="simulated carts, 1-100 (default 6)")
    p.add_argument("--rides", type=int, default=30, help="rides to request, 1-10000 (default 30)")
    p.add_argument("--speedup", type=float, default=10.0, help="simulated seconds per wall second, 0.1-100 "
                   "(default 10)")
    p.add_argument("--rrd", default="demo.rrd", help="rerun recording to write, with its layout (default demo.rrd; "
                   "'' for none); watch it with fleet-view FILE")
    p.add_argument("--rerun-grpc", metavar="[HOST:]PORT", help="also serve the live view on 127.0.0.1:PORT; watch "
                   "it with fleet-view 127.0.0.1:PORT")
    p.add_argument("--seed", type=int, default=7, help="seed of the ride stream (default 7): same seed, same rides")
    p.add_argument("--course", default="default", help="built-in course (default, crescent-hill) or a course TOML")
    p.add_argument("--cancel-fraction", type=float, default=0.1, help="share of rides the rider cancels soon "
                   "after asking, 0-1 (default 0.1)")
    p.add_argument("--mean-gap-s", type=float, default=40.0, help="mean simulated seconds between requests "
                   "(default 40)")
    p.add_argument("--workdir", default=".demo", help="logs and the ride journal go here (recreated; default .demo)")
    p.add_argument("--timeout-s", type=float, default=1200.0, help="give up after this many wall seconds "
                   "(default 1200)")
    p.add_argument("--planner", default="guided", choices=("guided", "exact", "line"), help="route planner of the "
                   "dispatcher (default guided segmented A*)")
    p.add_argument("--web-port", type=int, default=8080, help="the rider page's port on 127.0.0.1 (a free one if "
                   "taken; 0: no page, riders use Zenoh directly and their names reach the dispatcher)")
    return p


class SimClock(logging.Filter):
    """Prefixes every line with the simulated seconds since the demo began (wall seconds x speed-up)."""

    def __init__(self, t0: float, speedup: float):
        super().__init__()
        self.t0 = t0
        self.speedup = speedup

    def filter(self, record: logging.LogRecord) -> bool:
        record.sim = f"{(record.created - self.t0) * self.speedup:7.0f} s"
        return True


def event_line(ev: RideEvent, arrival: float, ride: dict, speedup: float) -> str | None:
    """The line for a ride event that matters to the operator (None for the others): who, from where to where,
    which cart, and how long the rider has waited, in simulated seconds (see :mod:`dispatcher.words`)."""
    if ev.state == "boarding":
        ride.setdefault("boarded_at", arrival)
    picked = ride.get("boarded_at")
    waited = ((picked if picked is not None else arrival) - ride["requested_at"]) * speedup
    rode = (arrival - picked) * speedup if picked is not None else None
    text = ride_event_text(ev.state, ev.cart_id, ev.eta_s, ev.reason, waited, rode, bool(ride.get("assigned")))
    if text is None or (ev.state == "queued" and not ride.get("assigned")):
        return None  # the request line already said it waits
    return f"{ride_head(ev.ride_id, ride['rider'], ride['pickup'], ride['dropoff'], ride['passengers'])}: {text}"


def _stop_on_sigterm(signum, _frame):
    raise KeyboardInterrupt  # the same clean stop as Ctrl-C: every process the demo started is ended


def live_address(text: str) -> str:
    """``--rerun-grpc PORT`` or ``HOST:PORT`` as HOST:PORT (loopback by default)."""
    return text if ":" in text else f"127.0.0.1:{text}"


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _stop_on_sigterm)
    logging.basicConfig(level=logging.INFO, stream=sys.stdout, format="[%(sim)s] %(message)s")
    for handler in logging.getLogger().handlers:
        handler.addFilter(SimClock(time.time(), args.speedup))
    if not (1 <= args.carts <= 100 and 1 <= args.rides <= 10000 and 0.1 <= args.speedup <= 100):
        print("fleet-demo: use 1-100 carts, 1-10000 rides and a speed-up of 0.1-100", file=sys.stderr)
        return 2
    if not (0.0 <= args.cancel_fraction <= 1.0 and args.mean_gap_s > 0 and args.timeout_s > 0):
        print("fleet-demo: --cancel-fraction must be 0-1, --mean-gap-s and --timeout-s above 0", file=sys.stderr)
        return 2
    if args.rerun_grpc:
        from .viz import check_grpc_address

        try:
            check_grpc_address(live_address(args.rerun_grpc))
        except ValueError as exc:
            print(f"fleet-demo: {exc}", file=sys.stderr)
            return 2
    log.info("fleet-demo: %d carts, %d rides, speed-up %g: every time below is simulated seconds", args.carts,
             args.rides, args.speedup)
    try:
        course = load_course(args.course)
    except CourseError as exc:
        print(f"fleet-demo: {exc}", file=sys.stderr)
        return 2
    names = sorted(course.places)
    starts = start_places(names)
    if len(names) < 2:
        print(f"fleet-demo: course {course.name} has fewer than two places: nowhere to ride", file=sys.stderr)
        return 2
    work = Path(args.workdir)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    speed = str(args.speedup)
    procs: list[Process] = []
    rng = random.Random(args.seed)
    t_start = time.time()
    try:
        router = Process("router", ["fleet-router", "--listen", endpoint], work / "router.log")
        procs.append(router)
        router.wait_log("READY", 30)
        disp_args = ["fleet-dispatcher", "--site", "demo", "--course", args.course, "--connect", endpoint,
                     "--db", str(work / "rides.sqlite"), "--speedup", speed, "--planner", args.planner]
        if args.rrd:
            disp_args += ["--rrd", args.rrd]
        if args.rerun_grpc:
            disp_args += ["--rerun-grpc", live_address(args.rerun_grpc)]
        dispatcher = Process("dispatcher", disp_args, work / "dispatcher.log")
        procs.append(dispatcher)
        log.info("site router on %s; starting the dispatcher (log: %s)", endpoint, dispatcher.log_path)
        dispatcher.wait_log("READY", 120)
        if args.rerun_grpc:
            log.info("live view: fleet-view %s", live_address(args.rerun_grpc))
        for i in range(args.carts):
            cid = f"cart-{i + 1:02d}"
            battery = "0.22" if i == 2 else f"{rng.uniform(0.6, 1.0):.2f}"  # one cart starts low: it charges first
            cart = Process(cid, ["fleet-cart", "--id", cid, "--site", "demo", "--connect", endpoint, "--course",
                                 args.course, "--start", starts[i % len(starts)], "--speedup", speed,
                                 "--battery", battery, "--wait"], work / f"{cid}.log")
            procs.append(cart)
        riders = start_web(args, endpoint, work, procs, starts[0]) if args.web_port else None
        session = open_session(session_settings("client", connect=[endpoint], lease_ms=None, wait=True))
        try:
            return run_rides(args, session, procs, rng, t_start, names, riders)
        finally:
            session.close()
    except (TimeoutError, RuntimeError) as exc:
        print(f"fleet-demo: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("fleet-demo: interrupted", file=sys.stderr)
        return 130
    finally:
        # The dispatcher, stopped last, flushes the rerun recording the run is watched in: on a loaded machine that
        # and closing Zenoh took up to 5 s (SIGKILL would cut the recording short), so it is given longer.
        codes = {p.name: p.stop(timeout=20.0 if p.name == "dispatcher" else 5.0) for p in reversed(procs)}
        bad = {n: c for n, c in codes.items() if c not in (0, None)}
        if bad:
            print(f"fleet-demo: processes that did not stop cleanly: {bad}", file=sys.stderr)
        else:
            log.info("all %d processes stopped cleanly", len(procs))


def start_web(args, endpoint: str, work: Path, procs: list[Process], kiosk: str):
    """fleet-web on 127.0.0.1; the demo's riders ask through it, so a browser given their link sees them."""
    from .web.rider import WebRider

    port = args.web_port if port_free(args.web_port) else free_port()
    web = Process("fleet-web", ["fleet-web", "--site", "demo", "--course", args.course, "--connect", endpoint,
                                "--http", f"127.0.0.1:{port}", "--speedup", str(args.speedup), "--max-rides", "1000"],
                  work / "fleet-web.log")
    procs.append(web)
    web.wait_log("READY", 60)
    riders = WebRider(f"http://127.0.0.1:{port}")
    log.info("rider page: http://127.0.0.1:%d/  (a kiosk: http://127.0.0.1:%d/?kiosk=%s)", port, port, kiosk)
    log.info("watch the demo's riders there (link valid once, for 10 min): %s", riders.join_link())
    return riders


def run_rides(args, session, procs: list[Process], rng: random.Random, t_start: float, names, riders=None) -> int:
    client = Client(session, "demo", timeout=10.0, sender="fleet-demo")
    riders = riders or client  # the page's riders (fleet-web) or plain Zenoh riders
    events = EventLog()
    _sub = session.declare_subscriber(client.keys.all_ride_events, events)
    wait_until(lambda: sum(c.online for c in client.fleet().carts) >= args.carts, 120,
               f"{args.carts} carts to come online")
    log.info("%d carts online; sending %d rides (one every %.0f simulated s on average, %d%% cancelled)",
             args.carts, args.rides, args.mean_gap_s, round(100 * args.cancel_fraction))
    plan = ride_stream(rng, args.rides, names)
    to_cancel = set(rng.sample(range(len(plan)), round(args.cancel_fraction * len(plan))))
    rides: dict[str, tuple[str, str]] = {}
    info: dict[str, dict] = {}  # per ride: rider, passengers, places, times (for the event lines)
    requested_at: dict[str, float] = {}
    cancel_at: dict[str, float] = {}
    cancelled: set[str] = set()
    next_request = time.time()
    last_progress = 0.0
    deadline = time.time() + args.timeout_s
    i = 0
    while True:
        now = time.time()
        if now > deadline:
            log.error("giving up after %.0f s: rides still open", args.timeout_s)
            break
        if i < len(plan) and now >= next_request:
            pickup, dropoff = plan[i]
            rider, party = rng.choice(RIDERS), rng.choice((1, 1, 2, 2, 3, 4))
            try:
                acc = riders.request(Location(place=pickup), Location(place=dropoff), passengers=party,
                                     request_id=f"demo-{args.seed}-{i}", rider=rider)
            except (Refused, Unavailable) as exc:
                log.error("request %d (%s -> %s) failed: %s", i, pickup, dropoff, exc)
                return 1
            rides[acc.ride_id] = (pickup, dropoff)
            requested_at[acc.ride_id] = now
            info[acc.ride_id] = {"rider": rider, "passengers": party, "pickup": pickup, "dropoff": dropoff,
                                 "requested_at": now}
            log.info("%s: requested%s", ride_head(acc.ride_id, rider, pickup, dropoff, party),
                     "" if acc.cart_id else f", waiting for a cart ({acc.queue_position} ahead)")
            if i in to_cancel:  # the rider changes plans a little while after asking
                cancel_at[acc.ride_id] = now + rng.uniform(2.0, 15.0) / args.speedup
            i += 1
            next_request = now + rng.expovariate(1.0 / args.mean_gap_s) / args.speedup
        for ride_id, when in list(cancel_at.items()):
            if now >= when:
                del cancel_at[ride_id]
                try:
                    riders.cancel(ride_id, "changed plans")
                    cancelled.add(ride_id)
                except Refused as exc:
                    log.info("cancel of %s refused (%s): the rider kept the ride", ride_id, exc.msg.code)
        while True:
            try:
                arrival, ev = events.fresh.get_nowait()
            except queue.Empty:
                break
            ride = info.get(ev.ride_id)
            if ride is not None:
                line = event_line(ev, arrival, ride, args.speedup)
                ride["assigned"] = ride.get("assigned") or ev.state == "assigned"
                if line:
                    log.info("%s", line)
        done = [r for r in rides if (s := events.states(r)) and s[-1] in schemas.TERMINAL_RIDE_STATES]
        if now - last_progress >= 5.0:
            last_progress = now
            fs = client.fleet()
            modes: dict[str, int] = {}
            for c in fs.carts:
                mode = mode_text(c.mode, c.online)
                modes[mode] = modes.get(mode, 0) + 1
            log.info("fleet: rides %d/%d requested, %d ended, %d waiting | carts: %s", i, len(plan),
                     len(done), fs.counter("rides_waiting"), ", ".join(f"{n} {m}" for m, n in sorted(modes.items())))
            dead = [p.name for p in procs if not p.alive()]
            if dead:
                log.error("processes died: %s; see their logs in %s", ", ".join(dead), args.workdir)
                return 1
        if i == len(plan) and len(done) == len(rides) and not cancel_at:
            break
        time.sleep(0.05)
    return summary(args, client, events, rides, requested_at, t_start, info)


def summary(args, client: Client, events: EventLog, rides, requested_at, t_start: float, info: dict) -> int:
    final = {r: (events.states(r) or ["?"])[-1] for r in rides}
    completed = [r for r, s in final.items() if s == "completed"]
    cancelled = [r for r, s in final.items() if s == "cancelled"]
    failed = [r for r, s in final.items() if s not in ("completed", "cancelled")]
    k = args.speedup
    waits = [(events.first(r, "boarding") - requested_at[r]) * k for r in completed if events.first(r, "boarding")]
    trips = [(events.first(r, "completed") - events.first(r, "boarding")) * k for r in completed
             if events.first(r, "boarding") and events.first(r, "completed")]
    fs = client.fleet(include_finished=True)
    print()
    print("=" * 72)
    wall = time.time() - t_start
    print(f"fleet-demo summary: {len(rides)} rides, {args.carts} carts, {wall * k:.0f} simulated s "
          f"({wall:.0f} wall s at speed-up {k:g}); all times below are simulated seconds")
    print(f"  rides: {len(completed)} completed, {len(cancelled)} cancelled, {len(failed)} failed or unfinished")
    if waits:
        print(f"  wait (request to boarding): mean {statistics.mean(waits):.0f} s, p95 {pct(waits, 95):.0f} s")
    if trips:
        print(f"  ride (boarding to drop-off): mean {statistics.mean(trips):.0f} s, p95 {pct(trips, 95):.0f} s")
    p50, p95 = fs.metric("planning_ms_p50"), fs.metric("planning_ms_p95")
    if p50 is not None:
        print(f"  route planning per leg (computer time, not simulated): p50 {p50:.1f} ms, p95 {p95:.1f} ms, max "
              f"{fs.metric('planning_ms_max'):.1f} ms")
    dist = ", ".join(f"{c.cart_id} {c.odometer_m / 1000:.2f} km" for c in fs.carts if c.odometer_m is not None)
    print(f"  distance per cart: {dist}")
    print(f"  charging orders: {fs.counter('charge_orders')}, incidents: {len(fs.incidents)}, "
          f"malformed messages: {fs.counter('bad_messages')}")
    for r in failed:
        print(f"  NOT COMPLETED: {ride_head(r, info[r]['rider'], *rides[r])}: {events.states(r)}")
    print("=" * 72)
    (Path(args.workdir) / "summary.json").write_text(json.dumps({
        "completed": len(completed), "cancelled": len(cancelled), "failed": len(failed),
        "wait_s": waits, "trip_s": trips, "states": {r: events.states(r) for r in rides}}, indent=1))
    if args.rrd:
        print(f"Recording: {args.rrd}  (watch it with: fleet-view {args.rrd})")
    return 0 if not failed else 1


if __name__ == "__main__":
    raise SystemExit(main())
