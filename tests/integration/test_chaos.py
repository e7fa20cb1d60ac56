"""Faults on top of faults, in real processes (issue 17): a seeded chaos run and the checks a course needs.

One site on loopback: the router (``fleet-router``), a dispatcher connected to it, carts (``fleet-cart``), each
behind its own freezable proxy (a partition that closes nothing), a probe recording poses, states, liveliness and
ride events, and riders asking for rides (some twice at once, some in bursts) and cancelling some. While rides
run, the schedule piles up faults: the dispatcher killed (-9) and restarted on its journal and SIGSTOPped, carts
killed and restarted where they stood (with their rider, if one was aboard), SIGSTOPped, and partitioned.
Afterwards every ride must end, and:

- every accepted ride has one terminal state, its states follow the lifecycle, the journal says what riders saw;
- the same request_id always gave the same ride, and no request was left without an answer;
- no rider was left in a cart whose ride ended, and no ride had two carts with its rider (a rescue taking the
  rider from a stranded cart is the one allowed hand-over);
- no two carts came closer than the separation (from their poses); no incident is left open;
- every fleet-status query sent while a dispatcher was running (not killed, not stopped) was answered within 1 s.

Seeds: ``FAIRWAY_CHAOS_SEEDS`` (comma separated; default one seed). Time: about 2-3 minutes per seed.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import random
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pytest

import schemas
from dispatcher.demo import ride_stream
from dispatcher.journal import Journal
from dispatcher.model import lifecycle_errors
from dispatcher.ride_cli import Client, Refused, Unavailable
from planner.traffic import separation_m, violations

from .harness import Probe, Processes, free_port, wait_until
from .netproxy import FreezableProxy

pytestmark = pytest.mark.integration

SEEDS = [int(s) for s in os.environ.get("FAIRWAY_CHAOS_SEEDS", "11").split(",") if s.strip()]
# Simulated time runs SPEEDUP times faster than the network's: a lease of LEASE_MS wall ms is SPEEDUP times longer
# in simulated seconds, during which a frozen cart is an obstacle nobody has been told of. 500 ms at 4x is 2 s of
# simulated time: what the 2 s lease of a real course (speed-up 1) gives.
SPEEDUP = 4.0
LEASE_MS = 500
CARTS = 6
STARTS = ["clubhouse", "parking", "halfway-hut", "tee-5", "green-3", "tee-8", "green-6", "tee-2"]
QUERY_LIMIT_S = 1.0


@dataclass
class Outage:
    """A time span (monotonic s) when no dispatcher could answer: killed and restarting, or stopped."""

    start: float
    end: float = float("inf")


@dataclass
class RequestLog:
    request_id: str
    trip: tuple[str, str]
    replies: list[tuple[float, str, str]] = field(default_factory=list)  # (t, "ok" ride_id | code, detail)


class Chaos:
    def __init__(self, procs: Processes, tmp_path, seed: int):
        self.procs = procs
        self.tmp = tmp_path
        self.rng = random.Random(seed)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.db = tmp_path / "rides.sqlite"
        self.proxies: dict[str, FreezableProxy] = {}
        self.carts: dict[str, object] = {}
        self.outages: list[Outage] = []
        self.queries: list[tuple[float, float | None]] = []  # (sent, latency s or None)
        self.requests: dict[str, RequestLog] = {}
        self.faults: list[str] = []
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.pool = ThreadPoolExecutor(max_workers=12)

    # --- the site -------------------------------------------------------------------------------------------
    def start(self) -> None:
        router = self.procs.start("router", "fleet-router", "--listen", self.endpoint, "--lease-ms", str(LEASE_MS))
        router.wait_log("READY", 20)
        self.dispatcher = self._start_dispatcher()
        for i in range(CARTS):
            cid = f"cart-{i + 1:02d}"
            self.proxies[cid] = FreezableProxy(self.port)
            self._start_cart(cid, ["--start", STARTS[i]])
        self.probe = Probe(self.port)
        self.rider = Client(self.probe.session, "demo", timeout=3.0, sender="chaos-rider")
        self.monitor_session = Probe(self.port)
        wait_until(lambda: sum(c.online and c.mode is not None for c in self.rider.fleet().carts) >= CARTS, 90,
                   f"{CARTS} carts online")
        threading.Thread(target=self._watch_queries, daemon=True).start()

    def _start_dispatcher(self):
        self.starts = getattr(self, "starts", 0) + 1  # a log file per start: READY is looked for in its own log
        proc = self.procs.start(f"dispatcher-{self.starts}", "fleet-dispatcher", "--site", "demo", "--connect", self.endpoint,
                                "--db", str(self.db), "--speedup", str(SPEEDUP), "--settle-s", "2", "--lease-ms", str(LEASE_MS),
                                "--boarding-s", "10", "--alighting-s", "5", "--rescue-after-s", "15")
        proc.wait_log("READY", 90)
        return proc

    def _start_cart(self, cid: str, where: list[str], aboard: str | None = None):
        extra = ["--rider-aboard", aboard] if aboard else []
        self.restarts = getattr(self, "restarts", 0) + 1
        self.carts[cid] = self.procs.start(f"{cid}-{self.restarts}", "fleet-cart", "--id", cid, "--site", "demo", "--connect",
                                           self.proxies[cid].endpoint, "--speedup", str(SPEEDUP), "--wait",
                                           "--lease-ms", str(LEASE_MS),
                                           *where, *extra)

    def close(self) -> None:
        self.stop.set()
        self.pool.shutdown(wait=True, cancel_futures=True)
        for p in self.proxies.values():
            p.close()
        for probe in (getattr(self, "probe", None), getattr(self, "monitor_session", None)):
            if probe is not None:
                probe.close()

    # --- riders ---------------------------------------------------------------------------------------------
    def ask(self, request_id: str, trip: tuple[str, str], deadline_s: float = 120.0) -> None:
        """A rider asks for a ride and retries (same request id, same secret) until the dispatcher answers."""
        with self.lock:
            log = self.requests.setdefault(request_id, RequestLog(request_id, trip))
        end = time.monotonic() + deadline_s
        while time.monotonic() < end and not self.stop.is_set():
            try:
                acc = self.rider.request(schemas.Location(place=trip[0]), schemas.Location(place=trip[1]),
                                         request_id=request_id)
                with self.lock:
                    log.replies.append((time.monotonic(), "ok", acc.ride_id))
                return
            except Refused as exc:
                with self.lock:
                    log.replies.append((time.monotonic(), exc.msg.code, exc.msg.message))
                if exc.msg.code != "unavailable":
                    return
            except Unavailable:
                pass
            self.stop.wait(0.5)

    def cancel_one(self) -> None:
        with self.lock:
            rides = [r[2] for log in self.requests.values() for r in log.replies if r[1] == "ok"]
        if rides:
            ride = self.rng.choice(rides)
            with contextlib.suppress(Refused, Unavailable):
                self.rider.cancel(ride, "chaos: changed plans")

    def _watch_queries(self) -> None:
        """A fleet-status query every half second: how long each took to be answered (None: not answered)."""
        client = Client(self.monitor_session.session, "demo", timeout=3.0, sender="chaos-monitor")
        while not self.stop.is_set():
            t0 = time.monotonic()
            try:
                client.fleet()
                latency = time.monotonic() - t0
            except (Refused, Unavailable):
                latency = None
            with self.lock:
                self.queries.append((t0, latency))
            self.stop.wait(max(0.0, 0.5 - (time.monotonic() - t0)))

    # --- faults ---------------------------------------------------------------------------------------------
    def kill_dispatcher(self) -> None:
        self.faults.append(f"dispatcher kill -9 at {self._clock()}")
        out = Outage(time.monotonic())
        self.outages.append(out)
        self.dispatcher.kill()
        self.stop.wait(self.rng.uniform(0.5, 2.0))
        self.dispatcher = self._start_dispatcher()
        out.end = time.monotonic() + 0.5

    def _clock(self) -> str:
        return f"{time.time():.1f}"

    def stop_dispatcher(self, seconds: float) -> None:
        self.faults.append(f"dispatcher SIGSTOP {seconds:.0f} s at {self._clock()}")
        out = Outage(time.monotonic())
        self.outages.append(out)
        self.dispatcher.signal(signal.SIGSTOP)
        self.stop.wait(seconds)
        self.dispatcher.signal(signal.SIGCONT)
        out.end = time.monotonic() + 1.0  # the queue of what arrived meanwhile is worked off

    def kill_cart(self, cid: str) -> None:
        """kill -9 and restart where it stood, with its rider if one was aboard (the rider does not vanish)."""
        pose, st = self.probe.last_pose(cid), self.probe.last_state(cid)
        self.carts[cid].kill()
        self.faults.append(f"{cid} kill -9 at {self._clock()}" + (f" with the rider of {st.aboard}"
                                                                  if st and st.aboard else ""))
        self.stop.wait(self.rng.uniform(0.5, 2.0))
        where = ["--start", f"{pose.x:.2f},{pose.y:.2f}", "--heading-deg", f"{np.degrees(pose.heading):.1f}"] \
            if pose else ["--start", "clubhouse"]
        self._start_cart(cid, where, aboard=st.aboard if st else None)

    def stop_cart(self, cid: str, seconds: float) -> None:
        self.faults.append(f"{cid} SIGSTOP {seconds:.0f} s at {self._clock()}")
        self.carts[cid].signal(signal.SIGSTOP)
        self.stop.wait(seconds)
        self.carts[cid].signal(signal.SIGCONT)

    def partition(self, cid: str, seconds: float) -> None:
        self.faults.append(f"{cid} partitioned {seconds:.0f} s at {self._clock()}")
        self.proxies[cid].freeze()
        self.stop.wait(seconds)
        self.proxies[cid].thaw()

    def run(self, seconds: float) -> None:
        """Rides all along; faults in a seeded order, one at a time, with a few seconds between them."""
        trips = ride_stream(self.rng, 400)
        n = 0

        def send(count: int, twice: float = 0.15):
            nonlocal n
            for _ in range(count):
                n += 1
                rid, trip = f"chaos-{n:04d}", trips[n % len(trips)]
                self.pool.submit(self.ask, rid, trip)
                if self.rng.random() < twice:
                    self.pool.submit(self.ask, rid, trip)  # the same request twice at once

        cart_ids = sorted(self.carts)
        faults = ([lambda: self.kill_dispatcher()] * 2 + [lambda: self.stop_dispatcher(self.rng.uniform(4, 8))]
                  + [lambda: self.kill_cart(self.rng.choice(cart_ids)) for _ in range(3)]
                  + [lambda: self.stop_cart(self.rng.choice(cart_ids), self.rng.uniform(5, 10)) for _ in range(3)]
                  + [lambda: self.partition(self.rng.choice(cart_ids), self.rng.uniform(5, 10)) for _ in range(3)]
                  + [lambda: send(20, twice=0.0)])
        self.rng.shuffle(faults)
        end = time.monotonic() + seconds
        send(6)
        for fault in faults:
            if time.monotonic() > end:
                break
            send(self.rng.randint(1, 3))
            if self.rng.random() < 0.5:
                self.pool.submit(self.cancel_one)
            fault()
            self.stop.wait(self.rng.uniform(1.0, 4.0))

    def settle(self, timeout: float) -> None:
        """Wait until every request was answered and every accepted ride has ended."""
        def ended():
            with self.lock:
                pending = [log for log in self.requests.values() if not log.replies
                           or log.replies[-1][1] == "unavailable"]
                rides = {r[2] for log in self.requests.values() for r in log.replies if r[1] == "ok"}
            if pending:
                return False
            try:
                return all(self.rider.status(r).state in schemas.TERMINAL_RIDE_STATES for r in rides)
            except (Refused, Unavailable):
                return False
        try:
            wait_until(ended, timeout, "every request answered and every ride ended", interval=1.0)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{self.describe()}") from None

    def describe(self) -> str:
        """What is still open, for a failure message: rides, carts, notices."""
        lines = [f"faults: {', '.join(self.faults)}"]
        with self.lock:
            pending = [log.request_id for log in self.requests.values() if not log.replies
                       or log.replies[-1][1] == "unavailable"]
        lines.append(f"unanswered requests: {pending}")
        try:
            fleet = self.rider.fleet()
        except (Refused, Unavailable) as exc:
            return "\n".join([*lines, f"no fleet status: {exc}"])
        for r in fleet.rides:
            try:
                st = self.rider.status(r.ride_id)
                hist = " ".join(h.state for h in st.history)
                lines.append(f"open {r.ride_id} {r.state} cart={r.cart_id} reason={st.reason!r} [{hist}]")
            except (Refused, Unavailable):
                lines.append(f"open {r.ride_id} {r.state} cart={r.cart_id}")
        for c in fleet.carts:
            st = self.probe.last_state(c.cart_id)
            lines.append(f"cart {c.cart_id} online={c.online} available={c.available} mode={c.mode} ride={c.ride_id} "
                         f"order={c.order_id} reports={st.order_id if st else None}/{st.order_update_id if st else None}"
                         f" {st.order_status if st else None} needs_update={st.needs_update if st else None} "
                         f"aboard={st.aboard if st else None} at=({c.x:.0f},{c.y:.0f})")
        counters = dict(fleet.counters)
        lines.append(f"counters: {counters}")
        return "\n".join(lines)

    # --- checks ---------------------------------------------------------------------------------------------
    def check(self) -> list[str]:
        problems: list[str] = []
        with self.lock:
            requests = {k: RequestLog(v.request_id, v.trip, list(v.replies)) for k, v in self.requests.items()}
            queries = list(self.queries)
        accepted: dict[str, str] = {}
        for log in requests.values():
            rides = {r[2] for r in log.replies if r[1] == "ok"}
            if len(rides) > 1:
                problems.append(f"request {log.request_id} got several rides: {sorted(rides)}")
            if not log.replies:
                problems.append(f"request {log.request_id} was never answered")
            if rides:
                accepted[log.request_id] = rides.pop()
            bad = [r for r in log.replies if r[1] not in ("ok", "unavailable")]
            if bad:
                problems.append(f"request {log.request_id} refused: {bad[:2]}")
        statuses = {}
        for rid in accepted.values():
            st = self.rider.status(rid)
            statuses[rid] = st
            states = [h.state for h in st.history]
            errs = lifecycle_errors(states)
            if errs:
                problems.append(f"{rid}: {errs}")
            if sum(s in schemas.TERMINAL_RIDE_STATES for s in states) != 1 or states[-1] not in \
                    schemas.TERMINAL_RIDE_STATES:
                problems.append(f"{rid} does not end exactly once: {states}")
        fleet = self.rider.fleet(include_finished=True)
        open_incidents = [i for i in fleet.incidents if not i.resolved]
        if open_incidents:
            problems.append(f"incidents left open: {[(i.incident_id, i.text[:120]) for i in open_incidents]}")
        problems += self._check_journal(statuses)
        problems += self._check_riders(statuses)
        problems += self._check_separation()
        t0 = queries[0][0] if queries else 0.0
        for sent, latency in queries:
            if any(o.start - 0.5 <= sent <= o.end for o in self.outages):
                continue
            if latency is None or latency > QUERY_LIMIT_S:
                problems.append(f"a fleet-status query at +{sent - t0:.1f} s took "
                                f"{'no answer' if latency is None else f'{latency:.2f} s'} (outages: "
                                + ", ".join(f"{o.start - t0:.1f}-{o.end - t0:.1f}" for o in self.outages) + ")")
        return problems

    def _check_journal(self, statuses) -> list[str]:
        """What the riders saw (events, de-duplicated by index) is what the journal holds."""
        problems = []
        self.dispatcher.stop()
        journaled = {r.ride_id: r for r in Journal(self.db).load().rides}
        with self.probe.lock:
            events = {k: list(v) for k, v in self.probe.events.items()}
        for rid in statuses:
            ride = journaled.get(rid)
            if ride is None:
                problems.append(f"{rid} is not in the journal")
                continue
            history = [s for s, _t in ride.history]
            for ev in events.get(rid, []):
                if ev.event_index >= len(history) or history[ev.event_index] != ev.state:
                    problems.append(f"{rid}: event {ev.event_index} {ev.state} is not what the journal holds "
                                    f"({history})")
                    break
            if history != [h.state for h in statuses[rid].history]:
                problems.append(f"{rid}: journal {history} != status {[h.state for h in statuses[rid].history]}")
        return problems

    def _check_riders(self, statuses) -> list[str]:
        """From what the carts said of themselves (``aboard``): each ride's rider was in at most one cart in
        contact, and in none once the ride had ended (a rescue taking the rider from a cart that is offline is
        the one hand-over allowed: that cart's later reports of the rider are stale)."""
        problems = []
        with self.probe.lock:
            states = {c: list(v) for c, v in self.probe.states.items()}
            alive_log = list(self.probe.alive_log)
        ended_at = {rid: st.updated_ts for rid, st in statuses.items()}
        first_aboard: dict[str, list[tuple[float, str]]] = {}
        for cid, sts in states.items():
            prev = None
            for st in sts:
                if st.aboard and st.aboard != prev:
                    first_aboard.setdefault(st.aboard, []).append((st.ts, cid))
                prev = st.aboard

        def offline_at(cid: str, t_wall: float) -> bool:
            # the probe's liveliness log is in monotonic time; convert with the offset of now
            t = t_wall - time.time() + time.monotonic()
            up = True
            for tt, c, u in alive_log:
                if c == cid and tt <= t:
                    up = u
            return not up

        for rid, boards in first_aboard.items():
            boards.sort()
            carts = [c for _t, c in boards]
            for (_t1, c1), (t2, c2) in itertools.pairwise(boards):
                if c1 != c2 and not offline_at(c1, t2):
                    problems.append(f"{rid}: the rider in {c1} and {c2} at once (t={t2:.1f})")
            last_cart = carts[-1]
            end = ended_at.get(rid)
            if end is None:
                continue
            for cid, sts in states.items():
                later = [st for st in sts if st.ts > end + 3.0]
                if later and later[-1].aboard == rid and cid == last_cart:
                    problems.append(f"{rid} ended ({statuses[rid].state}) with its rider still in {cid}")
        return problems

    def _check_separation(self) -> list[str]:
        with self.probe.lock:
            poses = {c: list(v) for c, v in self.probe.poses.items()}
        tracks = {}
        for cid, ps in poses.items():
            ps.sort(key=lambda p: p.ts)
            t = np.array([p.ts for p in ps])
            keep = np.r_[True, np.diff(t) > 0]
            tracks[cid] = (t[keep], np.array([(p.x, p.y) for p in ps])[keep])
        bad = violations(tracks, separation_m() - 0.05)
        return [f"{a} and {b} came {d:.2f} m close (limit {separation_m():.2f} m) at {t:.1f}"
                for (a, b), (d, t) in sorted(bad.items())]


@pytest.mark.timeout(900)
@pytest.mark.parametrize("seed", SEEDS)
def test_chaos_run_keeps_every_rider_and_every_promise(procs, tmp_path, seed):
    chaos = Chaos(procs, tmp_path, seed)
    try:
        chaos.start()
        chaos.run(seconds=80.0)
        chaos.settle(timeout=300.0)
        problems = chaos.check()
    finally:
        chaos.close()
    assert not problems, "\n".join([f"faults: {', '.join(chaos.faults)}", *problems[:40]])
