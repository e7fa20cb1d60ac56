"""Recovery times after faults, in real processes over loopback (issue 17).

For a cart on its way to a pickup: kill -9, SIGSTOP and a network partition (its TCP bytes frozen both ways by a
loopback proxy), each timed from the fault to the ride's reassignment to another cart. For the dispatcher: a kill
-9 and restart on the same journal, timed from the new process's start to its first answered query, to its first
decision (a ride assigned), and to every cart being back in contact; with the site router as its own process
(`fleet-router`, what deploy/ installs and the demo runs) and with the dispatcher as the router (`--listen`).
Wall seconds; lease 2 s, loss window 1 s, settle 3 s (the defaults).
"""

from __future__ import annotations

import signal
import statistics
import threading
import time

import schemas
from dispatcher.ride_cli import Client, Refused, Unavailable
from tests.integration.netproxy import FreezableProxy

from ._sys_fleet import Site, wait_until
from .report import Section

SPEEDUP = 1.0  # a real course: the network timings (lease 2 s) are what they are on one
STARTS = ["clubhouse", "parking", "halfway-hut"]


class Watch:
    """Ride events and cart states, with the monotonic time each arrived."""

    def __init__(self, session, keys: schemas.Keys):
        self.lock = threading.Lock()
        self.events: list[tuple[float, schemas.RideEvent]] = []
        self.states: dict[str, tuple[float, schemas.CartState]] = {}
        self._subs = [session.declare_subscriber(keys.all_ride_events, self._on_event),
                      session.declare_subscriber(keys.all_states, self._on_state)]

    def _on_event(self, sample) -> None:
        try:
            ev = schemas.decode(sample.payload.to_bytes(), expect=schemas.RideEvent)
        except schemas.SchemaError:
            return
        with self.lock:
            self.events.append((time.monotonic(), ev))

    def _on_state(self, sample) -> None:
        try:
            st = schemas.decode(sample.payload.to_bytes(), expect=schemas.CartState)
        except schemas.SchemaError:
            return
        with self.lock:
            self.states[st.cart_id] = (time.monotonic(), st)

    def first(self, ride_id: str, state: str, after: float, cart_not: str | None = None) -> float | None:
        with self.lock:
            return next((t for t, e in self.events if e.ride_id == ride_id and e.state == state and t >= after
                         and (cart_not is None or e.cart_id != cart_not)), None)


def _site(name: str, router: bool):
    site = Site(name)
    if router:
        site.router()
    disp = site.dispatcher("--speedup", f"{SPEEDUP:g}", "--course", "default", connect=router)
    proxies = {}
    carts = {}
    for i, where in enumerate(STARTS):
        cid = f"cart-{i + 1:02d}"
        proxies[cid] = FreezableProxy(site.port)
        carts[cid] = site.start(cid, "fleet-cart", "--id", cid, "--site", "demo", "--connect", proxies[cid].endpoint,
                                "--speedup", f"{SPEEDUP:g}", "--start", where, "--wait")
    session = site.session()
    client = Client(session, "demo", timeout=2.0, sender="bench-recovery")
    watch = Watch(session, site.keys)
    wait_until(lambda: _online(client) >= len(STARTS), 120, "carts online")
    return site, disp, carts, proxies, client, watch


def _online(client: Client) -> int:
    try:
        return sum(c.online and c.mode is not None for c in client.fleet().carts)
    except (Refused, Unavailable):
        return 0


def _cart_fault(kind: str) -> float:
    """Seconds from the fault of the cart driving to a pickup to the ride's assignment to another cart."""
    site, _disp, carts, proxies, client, watch = _site(f"recovery-{kind}", router=True)
    try:
        acc = client.request(schemas.Location(place="tee-9"), schemas.Location(place="green-9"),
                             request_id="bench-" + kind.replace(" ", "").replace("-", ""))
        wait_until(lambda: watch.first(acc.ride_id, "to_pickup", 0.0), 30, "the cart on its way")
        cart = client.status(acc.ride_id).cart_id
        t0 = time.monotonic()
        if kind == "kill -9":
            carts[cart].signal(signal.SIGKILL)
        elif kind == "SIGSTOP":
            carts[cart].signal(signal.SIGSTOP)
        else:
            proxies[cart].freeze()
        t = wait_until(lambda: watch.first(acc.ride_id, "assigned", t0, cart_not=cart), 60, "the reassignment")
        if kind == "SIGSTOP":
            carts[cart].signal(signal.SIGCONT)
        proxies[cart].thaw()
        return t - t0
    finally:
        for p in proxies.values():
            p.close()
        site.close()


def _dispatcher_restart(router: bool) -> dict[str, float]:
    """Seconds from the new dispatcher process's start to its first answer, its first assignment, and every cart
    being in contact again (reporting, not suspended)."""
    site, disp, _carts, proxies, client, watch = _site("recovery-restart" + ("-router" if router else ""), router)
    try:
        disp.signal(signal.SIGKILL)
        disp.popen.wait(5)
        site.procs.remove(disp)
        t0 = time.monotonic()
        site.start("dispatcher-2", "fleet-dispatcher", "--site", "demo",
                   *(["--connect", site.endpoint] if router else ["--listen", site.endpoint]),
                   "--db", str(site.dir / "rides.sqlite"), "--speedup", f"{SPEEDUP:g}", "--course", "default")
        t_answer = wait_until(lambda: _online_or_none(client), 180, "the first answer", interval=0.02)
        acc = None
        while acc is None:
            try:
                acc = client.request(schemas.Location(place="tee-1"), schemas.Location(place="green-1"),
                                     request_id="bench-after-restart")
            except Unavailable:
                time.sleep(0.05)
        t_act = wait_until(lambda: watch.first(acc.ride_id, "assigned", t0), 60, "the first assignment")

        def all_in_contact():
            with watch.lock:
                fresh = [st for t, st in watch.states.values() if t > t_answer - 0.1 and not st.needs_update]
            return len(fresh) >= len(STARTS) and time.monotonic()
        t_carts = wait_until(all_in_contact, 60, "every cart in contact")
        return {"answer": t_answer - t0, "act": t_act - t0, "carts": t_carts - t0}
    finally:
        for p in proxies.values():
            p.close()
        site.close()


def _online_or_none(client: Client) -> float | None:
    try:
        client.fleet()
        return time.monotonic()
    except (Refused, Unavailable):
        return None


def run(quick: bool) -> list[Section]:
    reps = 1 if quick else 3
    s = Section("Recovery after faults (issue 17)")
    s.add(__doc__.split("\n\n", 1)[1].strip())
    s.add()
    rows = []
    for kind in ("kill -9", "SIGSTOP", "partition"):
        times = [_cart_fault(kind) for _ in range(reps)]
        rows.append([f"cart {kind} on its way to a pickup → ride reassigned", statistics.median(times), max(times),
                     reps])
    s.table(["fault → recovered", "median s", "max s", "runs"], rows)
    rows = []
    for router in (True, False):
        runs = [_dispatcher_restart(router) for _ in range(reps)]
        label = "separate fleet-router" if router else "dispatcher is the router (--listen)"
        for key, what in (("answer", "first query answered"), ("act", "first ride assigned"),
                          ("carts", "every cart reporting, none suspended")):
            vals = [r[key] for r in runs]
            rows.append([f"dispatcher kill -9 + restart, {label}: {what}", statistics.median(vals), max(vals), reps])
    s.table(["restart (from the new process's start)", "median s", "max s", "runs"], rows)
    return [s]
