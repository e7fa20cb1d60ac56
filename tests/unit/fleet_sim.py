"""An in-process fleet for dispatcher tests: the real dispatcher core and real cart cores, no network.

Commands the dispatcher returns are carried out at once (orders to the carts' executors via their encoded
payloads, so the wire format is exercised too); cart states flow back as decoded messages. A fake clock keeps
everything deterministic.
"""

from __future__ import annotations

import math

import numpy as np

import schemas
from cart_agent.core import CartCore
from cart_agent.vehicle import SimulatedVehicle
from dispatcher.core import Config, Dispatcher, Persist, PublishEvent, PublishOrder, Recovered, Reply
from dispatcher.routes import RoutePlanner
from planner import Course, GeoReference, Place, Terrain

INF = math.inf
TERRAINS = (Terrain(0, "rough", (100, 140, 40), 3.0), Terrain(1, "cart_path", (160, 160, 160), 1.0),
            Terrain(2, "water", (40, 100, 220), INF), Terrain(3, "trees", (20, 80, 20), INF))


def small_course() -> Course:
    """A 120 x 200 m course: a path loop around a pond, a spur, places on the paths, two chargers."""
    rows, cols = 120, 200
    g = np.zeros((rows, cols), dtype=np.uint8)
    g[18:21, 10:190] = 1  # north path (rows 18-20)
    g[98:101, 10:190] = 1  # south path
    g[18:101, 10:13] = 1  # west path
    g[18:101, 187:190] = 1  # east path
    g[40:80, 40:160] = 2  # the pond in the middle
    g[55:64, 96:105] = 0  # an island in it: dry ground no cart can reach
    g[0:2, :] = 3
    places = {
        "a": Place("a", (99, 20), "tee"), "b": Place("b", (99, 180), "tee"), "c": Place("c", (19, 20), "green"),
        "d": Place("d", (19, 180), "green"), "e": Place("e", (60, 11), "green"), "f": Place("f", (60, 188), "tee"),
        "clubhouse": Place("clubhouse", (99, 100), "clubhouse"),
        "charger-1": Place("charger-1", (104, 100), "charger"), "charger-2": Place("charger-2", (104, 110), "charger"),
    }
    g[101:106, 95:115] = 1
    return Course(name="small", resolution_m=1.0, terrain=g, terrains=TERRAINS,
                  georef=GeoReference(46.5, 6.6, 0.0), places=places, source="tests:small")


_COURSE = None


def course() -> Course:
    global _COURSE
    if _COURSE is None:
        _COURSE = small_course()
    return _COURSE


class Fleet:
    """Dispatcher + carts in one process. ``t`` is the fake wall clock (unix seconds)."""

    def __init__(self, carts: dict[str, str | tuple[float, float]], speedup: float = 10.0, recovered=None,
                 journal=None, cfg: Config | None = None, battery: dict[str, float] | None = None, t0: float = 1.0e9,
                 start_online: bool = True, on_course=None, headings: dict[str, float] | None = None):
        self.course = on_course or course()
        self.t = t0
        self.speedup = speedup
        self.keys = schemas.Keys("test")
        # The simulated network is instant: a cart cut off knows it at once (no detection skew).
        self.cfg = cfg or Config(site="test", speedup=speedup, settle_s=0.0, boarding_s=10.0, alighting_s=5.0,
                                 lost_skew_s=0.0)
        self.planner = RoutePlanner(self.course)
        self.journal = journal
        self.core = Dispatcher(self.cfg, self.planner, recovered, now=self.t)
        self.carts: dict[str, CartCore] = {}
        self.online: set[str] = set()
        self.events: dict[str, list[schemas.RideEvent]] = {}
        self.replies: list[Reply] = []
        self.secrets: dict[str, str] = {}  # ride id -> the secret it was requested with
        self.frozen: set[str] = set()  # carts whose agents are stopped (SIGSTOP)
        self.boarded: dict[str, set[str]] = {}  # ride -> carts that really stood at its pickup with doors open
        self.batches: list[list] = []
        self.orders_sent: list[tuple[str, schemas.Order]] = []
        self.tracks: dict[str, list[tuple[float, float, float]]] = {}  # cart -> (sim time, x, y) every step
        self.record = False
        grid = self.planner.grid
        for cid, where in carts.items():
            cell = grid.cell_of(where) if isinstance(where, str) else grid.snap_xy(*where)
            x, y = self.course.cell_to_xy(*cell)
            vehicle = SimulatedVehicle(x, y, (headings or {}).get(cid, 0.0), battery=(battery or {}).get(cid, 1.0))
            self.carts[cid] = CartCore(cid, self.keys, vehicle, speedup=speedup, mono=self.t)
            if start_online:
                self.bring_online(cid)

    # --- plumbing -------------------------------------------------------------------------------------------
    def apply(self, commands: list) -> list:
        self.batches.append(commands)
        persists = [c for c in commands if isinstance(c, Persist)]
        if self.journal is not None:
            self.journal.apply(persists)
        for c in commands:
            if isinstance(c, PublishOrder):
                self.orders_sent.append((c.cart_id, c.order))
                cart = self.carts.get(c.cart_id)
                if cart is not None and c.cart_id in self.online:
                    cart.on_order(schemas.encode(c.order), self.t, self.t)
            elif isinstance(c, PublishEvent):
                self.events.setdefault(c.event.ride_id, []).append(c.event)
            elif isinstance(c, Reply):
                self.replies.append(c)
        return commands

    def bring_online(self, cid: str) -> None:
        self.online.add(cid)
        self.carts[cid].set_connected(True, self.t)
        self.apply(self.core.cart_online(cid, self.t))
        self._report(cid)

    def take_offline(self, cid: str, cut_off: bool = True) -> None:
        """The cart's token disappears. ``cut_off``: its link to the site is gone too (it notices and suspends
        its order, as a real agent does); otherwise only the dispatcher lost sight of it."""
        self.online.discard(cid)
        if cut_off:
            self.carts[cid].set_connected(False, self.t)
        self.apply(self.core.cart_offline(cid, self.t))

    def freeze(self, cid: str) -> None:
        """SIGSTOP the cart's agent: nothing of it runs until :meth:`thaw` (its token goes after a lease: call
        ``take_offline(cid, cut_off=False)`` for that)."""
        self.frozen.add(cid)

    def thaw(self, cid: str) -> None:
        """SIGCONT: the agent runs again (it notices the gap and suspends its order) and its token is back."""
        self.frozen.discard(cid)
        self.bring_online(cid)

    def restart_agent(self, cid: str) -> None:
        """kill -9 and restart of the cart's agent where the cart stands: a new boot id, no order."""
        old = self.carts[cid]
        if cid in self.online:
            self.take_offline(cid, cut_off=False)
        v = old.vehicle
        vehicle = SimulatedVehicle(v.x, v.y, v.heading, battery=v.battery)
        self.carts[cid] = CartCore(cid, self.keys, vehicle, speedup=self.speedup, mono=self.t)
        self.frozen.discard(cid)
        self.bring_online(cid)

    def _report(self, cid: str) -> None:
        core = self.carts[cid]
        st = core.state_message(self.t)
        self.apply(self.core.cart_state(schemas.decode(schemas.encode(st)), self.t))

    def step(self, dt: float = 0.1) -> None:
        """Advance the clock by ``dt`` wall seconds (in steps of at most 0.1 s): carts move and report, the
        dispatcher ticks."""
        while dt > 0.1 + 1e-9:
            self._step(0.1)
            dt -= 0.1
        self._step(dt)

    def _step(self, dt: float) -> None:
        self.t += dt
        for cid, core in self.carts.items():  # what the carts really do, whatever anyone was told
            ex = core.executor
            if ex.order is not None and ex.order.ride_id and ex.mode == "dwelling" and ex.last_action == "pickup":
                self.boarded.setdefault(ex.order.ride_id, set()).add(cid)
        if self.record:
            for cid, core in self.carts.items():
                v = core.vehicle
                self.tracks.setdefault(cid, []).append(((self.t - 1.0e9) * self.speedup, v.x, v.y))
        for cid, core in self.carts.items():
            if cid in self.frozen:
                continue  # a frozen agent (SIGSTOP): its cart does nothing, its clock does not advance
            if cid not in self.online:
                core.vehicle.step(dt * self.speedup)  # an offline cart still drives (network outage)
                core._last_mono = self.t
                core.executor.step(core.sim_time(self.t))
                continue
            for out in core.tick(self.t, self.t):
                msg = schemas.decode(out.payload)
                if out.reliable:
                    self.apply(self.core.cart_state(msg, self.t))
                else:
                    self.core.cart_pose(msg, self.t)
        self.apply(self.core.tick(self.t))

    def track_arrays(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The recorded tracks (``record = True``) as cart -> (sim times s, (N, 2) positions in course metres), the
        form ``planner.traffic.min_separation`` takes."""
        return {cid: (np.array([p[0] for p in pts]), np.array([(p[1], p[2]) for p in pts]))
                for cid, pts in self.tracks.items()}

    def run_until(self, predicate, max_s: float = 600.0, dt: float = 0.1) -> bool:
        end = self.t + max_s
        while self.t < end:
            if predicate():
                return True
            self.step(dt)
        return bool(predicate())

    # --- rider side ------------------------------------------------------------------------------------------
    def request(self, pickup, dropoff, request_id: str, passengers: int = 1, secret: str | None = None
                ) -> schemas.Message:
        """Ask for a ride as a rider; the secret (default: one made from the request id) is remembered for
        :meth:`cancel`."""
        loc = lambda v: schemas.Location(place=v) if isinstance(v, str) else schemas.Location(x=v[0], y=v[1])  # noqa: E731
        secret = secret or f"secret-of-{request_id}".ljust(16, "x")
        msg = schemas.RideRequest(request_id=request_id, pickup=loc(pickup), dropoff=loc(dropoff),
                                  passengers=passengers, secret=secret)
        token = object()
        cmds = self.apply(self.core.request(msg, token, self.t))
        reply = next(c.message for c in cmds if isinstance(c, Reply) and c.token is token)
        if isinstance(reply, schemas.RideAccepted):
            self.secrets[reply.ride_id] = secret
        return reply

    def cancel(self, ride_id: str, secret: str | None = None, operator: bool = False) -> Reply:
        """Cancel as the ride's rider (with the remembered secret unless one is given) or as an operator."""
        token = object()
        secret = secret or self.secrets.get(ride_id)
        cmds = self.apply(self.core.cancel(schemas.RideCancel(ride_id=ride_id, secret=secret), token, self.t,
                                           operator=operator))
        return next(c for c in cmds if isinstance(c, Reply) and c.token is token)

    def ops(self, command: str, **fields) -> schemas.Message:
        """An operator's command (api/ops/command): the OpsResult, or the RideRejected that refused it."""
        token = object()
        msg = schemas.decode(schemas.encode(schemas.OpsCommand(command=command, **fields)))
        cmds = self.apply(self.core.ops_command(msg, token, self.t))
        return next(c.message for c in cmds if isinstance(c, Reply) and c.token is token)

    def states(self, ride_id: str) -> list[str]:
        return [e.state for e in self.events.get(ride_id, [])]

    def ride(self, ride_id: str):
        return self.core.rides[ride_id]

    def done(self, *ride_ids: str) -> bool:
        return all(not self.core.rides[r].open for r in ride_ids)


def recovered_from(journal) -> Recovered:
    return journal.load()
