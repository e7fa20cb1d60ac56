"""The dispatcher's decisions, without any networking: events in, commands out.

:class:`Dispatcher` takes events (a ride request, a cancel, a query, a cart appearing or vanishing, a cart's
state or pose, a clock tick) and returns commands (:class:`Persist`, :class:`PublishOrder`,
:class:`PublishEvent`, :class:`Reply`). The edge must execute every Persist of a batch in one committed
transaction *before* it publishes or replies anything of that batch: a ride accepted is a ride journaled.

This module is the ride lifecycle: requests, matching rides to carts, orders, what the carts' reports mean for
their rides, lost carts, rescues, deadlines and recovery after a restart. Keeping carts apart (fitting routes
into the traffic, stopping short, making way, pull-off spots) is :class:`dispatcher.traffic.TrafficPolicy`.

The rules for lost carts (docs/protocol.md §7.4 and §8.6, docs/architecture.md) in short: a cart cut off from the
site suspends its order (brakes, finishes a stop in progress, boards nobody) until the dispatcher sends an update;
so a ride whose cart is lost before the pickup can be given to another cart at once, and a cart that comes back is
reconciled from what it reports before anything else is decided for it. With the rider aboard the ride is
``stranded`` at once (an incident), and a rescue is sent only after ``rescue_after_s``, unless the cart comes back.

Time: ``now`` is unix seconds (wall clock). Driving times, ETAs, dwell and waiting ages are simulated seconds
(wall seconds x ``speedup``; the same on a real course). Positions are course metres; cells (row, col).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import schemas
from schemas import (
    CartState,
    CartSummary,
    FleetStatus,
    FleetStatusQuery,
    FleetSummary,
    FleetSummaryQuery,
    HistoryItem,
    OpsCommand,
    Order,
    Pose,
    RideAccepted,
    RideCancel,
    RideEvent,
    RideRejected,
    RideRequest,
    RideStatus,
    RideStatusQuery,
    RideSummary,
    Stop,
)
from schemas import Incident as IncidentMsg

from .assignment import match
from .controls import RECALL, Controls
from .errors import FitError, LocationError, RouteError
from .model import (
    ABOARD,
    CANCELLABLE,
    FORWARD,
    TERMINAL,
    TRANSITIONS,
    Cart,
    Incident,
    OrderRecord,
    Ride,
    secret_hash,
)
from .routes import RoutePlanner, resolve_location
from .traffic import HOLD_S, STALL_NOTICE_S, TrafficPolicy

log = logging.getLogger(__name__)

MAX_FINISHED = 20_000  # ended rides kept in memory (all stay in the journal)
MAX_FAILED_FITS = 3  # failed fits (each may try make-way and a detour) per window before matching pauses
FAILED_FITS_WINDOW_S = 0.5  # (wall)
CHARGE_BACKOFF_S = (2.0, 60.0)  # (wall) a cart that could not be sent to charge is retried after 2, 4, ... 60 s
RETURN_NEAR_M = 6.0  # a stranded cart whose restarted agent reports within this of where it was lost has the rider
NEAR_PICKUP_M = 4.0  # a cart lost this close to its pickup may have begun boarding: the rider may be aboard
FREEZE_S = 1.0  # (wall) a main loop this late was frozen (SIGSTOP, swap): re-learn the carts before acting


FIT_RETRY_MAX_S = 30.0  # (wall) a failed fit is retried after this at the latest, whatever its cause


@dataclass
class FitBackoff:
    """Why a (ride, cart) fit failed: retry it when ``until`` (wall s) has come, or sooner once the reservation of
    ``blocker`` (the cart in the way) has changed from ``version``."""

    until: float
    blocker: str | None = None
    version: int | None = None


# --- commands ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Persist:
    """Write a record to the journal: ``table`` is ride, order, incident or meta; ``data`` its JSON form."""

    table: str
    key: str
    data: Any


@dataclass(frozen=True)
class PublishOrder:
    cart_id: str
    order: Order


@dataclass(frozen=True)
class PublishEvent:
    event: RideEvent


@dataclass(frozen=True)
class Reply:
    """Answer query ``token`` with ``message`` (``ok=False``: an error reply carrying a RideRejected)."""

    token: Any
    message: schemas.Message
    ok: bool = True


@dataclass
class Config:
    """Dispatcher settings. Durations marked (sim) are simulated seconds, (wall) wall-clock seconds."""

    site: str = "demo"
    dispatcher_id: str = "dispatcher"
    speedup: float = 1.0
    battery_reserve: float = 0.25  # below this a cart takes no ride and goes to charge
    charge_target: float = 0.95
    boarding_s: float = 20.0  # (sim) dwell at a pickup
    alighting_s: float = 15.0  # (sim) dwell at a drop-off
    loss_window_s: float = 1.0  # (wall) losses this close together may be one network event
    mass_loss_fraction: float = 0.5  # this share of the online fleet lost within the window = router gone
    grace_s: float = 10.0  # (wall) after a mass loss, wait this long before reassigning anything
    settle_s: float = 3.0  # (wall) after start, wait for carts to report before assigning
    retry_s: float = 2.0  # (wall) resend an order the cart has not reported
    rescue_after_s: float = 20.0  # (wall) a cart lost with the rider aboard has this long to come back first
    starve_after_s: float = 600.0  # (sim) a ride waiting this long is served before younger ones
    max_queue_s: float = 3600.0  # (sim) a ride waiting this long fails
    ack_timeout_s: float = 10.0  # (wall) an assigned cart that does not report its order is taken off the ride
    pickup_overdue_s: float = 300.0  # (sim) later than planned at the pickup: the ride goes to another cart
    aboard_overdue_s: float = 600.0  # (sim) boarding or on the way this much later than planned: an incident
    rescue_overdue_s: float = 900.0  # (sim) stranded this long without the rider picked up: an incident
    max_open_rides: int = 1000
    match_window: int = 24  # at most this many waiting rides are costed per matching round
    max_cancel_memory: int = 4096
    traffic: bool = True  # keep carts apart with space-time reservations (holds, detours, make-way)
    late_margin_s: float = 2.0  # (sim) a cart this far behind its schedule is replanned
    lost_skew_s: float = 0.5  # (wall) how much later than the dispatcher a cut-off cart may notice it is cut off
    work_budget_s: float = 0.04  # (wall) CPU per tick for background planning (make-way, retries, charging)


@dataclass
class Recovered:
    """What the journal held at start: rides, orders, incidents and counters."""

    rides: list[Ride] = field(default_factory=list)
    orders: list[OrderRecord] = field(default_factory=list)
    incidents: list[Incident] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


class Dispatcher:
    """The site's ride book, cart registry and assignment, as a state machine."""

    def __init__(self, config: Config, planner: RoutePlanner, recovered: Recovered | None = None, now: float = 0.0):
        self.cfg = config
        self.planner = planner
        self.course = planner.course
        self.stamp = schemas.Stamper(config.dispatcher_id)
        self.rides: dict[str, Ride] = {}
        self.open_rides: dict[str, Ride] = {}  # the rides not yet ended (what most decisions look at)
        self._finished: deque[str] = deque()  # ended rides, oldest first (kept in memory up to MAX_FINISHED)
        self.by_request: dict[str, str] = {}
        self.orders: dict[str, OrderRecord] = {}
        self.incidents: dict[str, Incident] = {}
        self.carts: dict[str, Cart] = {}
        self.meta: dict[str, Any] = {"next_ride": 1, "next_order": 1, "next_incident": 1}
        self.counters: dict[str, int] = {}
        self.metrics: dict[str, float] = {}  # set by the edge (e.g. journal commit time)
        self.started = now
        self.settle_until = now + config.settle_s
        self._settled = config.settle_s <= 0
        self.blind = False  # our own link to the site router is down: carts' comings and goings mean nothing
        self.grace_until = 0.0
        self._losses: deque[tuple[float, str]] = deque()
        self._pending_lost: dict[str, float] = {}
        self._out: list = []
        self.notices: deque[tuple[float, str, str]] = deque(maxlen=500)  # (ts, level, text) for the operator
        self.notice_count = 0
        self._route_cache: dict[tuple, Any] = {}
        self._cancel_sent: dict[str, float] = {}
        self._chargers = [p.name for p in self.course.places_of_kind("charger")]
        self.traffic = TrafficPolicy(self, now, config.lost_skew_s) if config.traffic else None
        if self.traffic is not None:
            self.traffic.table.listeners.append(self._reservation_changed)
        self._last_eta: float | None = None
        self._stall_since: dict[str, float] = {}  # ride -> when fitting it into traffic first failed
        self._stall_told: set[str] = set()
        self._fail_window: tuple[float, int] = (0.0, 0)  # (start, failed fits in it): see MAX_FAILED_FITS
        self._fit_backoff: dict[tuple[str, str], FitBackoff] = {}  # (ride, cart) -> why its fit failed
        self._match_due = True  # something that matters for matching changed since the last round
        self._match_at = math.inf  # (wall) a back-off ends then: match again
        self._cells: dict[str, tuple[float, float, tuple[int, int]]] = {}  # cart -> (x, y, its planning cell)
        self._free_seen: set[str] = set()  # the free carts of the last matching round
        self._blockers: set[str] = set()  # carts named as the cause of a failed fit (a move of one: match again)
        self._charge_backoff: dict[str, tuple[float, float]] = {}  # cart -> (next try, current back-off)
        self._confirm_sent: dict[str, float] = {}  # cart -> when a suspended order was last confirmed
        self._pull_off_sent: dict[str, float] = {}  # cart -> when its late pull-off was last planned again
        self._charger_use: dict[str, str] = {}
        self._work_until = math.inf  # perf_counter deadline of this step's background planning
        self._catching_up: list[str] = []  # carts whose newest report still waits to be acted on after settling
        self._step_fits = 0  # assignments tried in this step of the loop (the first one is always allowed)
        self.controls = Controls(self)  # the operators' standing orders (dispatcher/controls.py)
        if recovered:
            self._recover(recovered, now)

    @property
    def grid(self):
        """The planning grid in force (the course's, or with the operator's restrictions)."""
        return self.planner.grid

    @property
    def near_misses(self):
        return self.traffic.near_misses if self.traffic is not None else deque()

    # --- helpers ------------------------------------------------------------------------------------------------
    def _take(self) -> list:
        out, self._out = self._out, []
        return out

    def _count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def _notice(self, now: float, level: str, text: str) -> None:
        getattr(log, "warning" if level != "info" else "info")(text)
        self.notices.append((now, level, text))
        self.notice_count += 1

    def notice(self, now: float, level: str, text: str) -> None:
        """Tell the operator (log and rerun) of something the edge found, e.g. two carts with one id."""
        self._notice(now, level, text)

    def count(self, name: str, n: int = 1) -> None:
        """Add to a counter shown in FleetStatus (the edge counts malformed messages here)."""
        self._count(name, n)

    def _next_id(self, key: str, prefix: str, width: int = 6) -> str:
        n = int(self.meta[key])
        self.meta[key] = n + 1
        self._out.append(Persist("meta", key, n + 1))
        return f"{prefix}{n:0{width}d}"

    def sim(self, wall_seconds: float) -> float:
        return wall_seconds * self.cfg.speedup

    def _persist_ride(self, ride: Ride) -> None:
        self._out.append(Persist("ride", ride.ride_id, ride.to_json()))

    def _persist_order(self, rec: OrderRecord) -> None:
        self._out.append(Persist("order", rec.order_id, rec.to_json()))

    def _publish_order(self, rec: OrderRecord) -> None:
        self._out.append(PublishOrder(rec.cart_id, self._order_message(rec)))

    def _reply(self, token, msg, ok=True) -> None:
        if token is not None:
            self._out.append(Reply(token, self.stamp(msg), ok))

    def _reject(self, token, code: str, text: str, request_id=None, ride_id=None, suggestions=()) -> None:
        self._count(f"rejected_{code}")
        self._reply(token, RideRejected(code=code, message=text[:1000], request_id=request_id, ride_id=ride_id,
                                        suggestions=tuple(suggestions)[:20]), ok=False)

    def _cart(self, cart_id: str) -> Cart:
        cart = self.carts.get(cart_id)
        if cart is None:
            cart = self.carts[cart_id] = Cart(cart_id)
        return cart

    def _budget(self) -> bool:
        """True while this step's CPU budget for background planning lasts."""
        return time.perf_counter() < self._work_until

    def begin_work(self, budget_s: float | None = None) -> None:
        """The edge starts a batch of events: planning work that can wait (confirmations, matching, make-way)
        stops after ``budget_s`` of wall time (default ``cfg.work_budget_s``) and goes on in a later step, so that
        the loop comes back to the queries in time. Work that keeps carts apart is never put off."""
        self._work_until = time.perf_counter() + (self.cfg.work_budget_s if budget_s is None else budget_s)
        self._step_fits = 0

    def end_work(self) -> None:
        self._work_until = math.inf
        self._step_fits = 0

    def _done(self, rec: OrderRecord, st: CartState) -> int:
        """How many of the ride's two real stops (pickup, drop-off) are done, by a report of ``rec``: the stops
        done before this update plus the pickup and drop-off stops among the first ``stops_done`` of it."""
        return rec.done_before + sum(1 for s in rec.stops[: st.stops_done] if s["action"] in ("pickup", "dropoff"))

    @staticmethod
    def _boarding(st: CartState) -> bool:
        return st.mode == "dwelling" and st.last_action == "pickup"

    # --- lifecycle ------------------------------------------------------------------------------------------
    def _transition(self, ride: Ride, state: str, now: float, reason: str | None = None) -> None:
        if state not in TRANSITIONS[ride.state]:
            raise AssertionError(f"illegal transition {ride.state} -> {state} for {ride.ride_id}")
        ride.state = state
        ride.updated_ts = now
        ride.reason = reason
        ride.history.append((state, now))
        del ride.history[:-150]
        index = ride.event_index
        ride.event_index += 1
        if state == "queued" and not ride.queued_ts:
            ride.queued_ts = now  # a ride given back to the queue keeps its place (its first queued time)
        if state in ("queued", "stranded"):
            self._match_due = True
        if ride.incident_id and state in ("boarding", "to_dropoff", "completed", "cancelled"):
            # The stranding is over: the rescue has the rider, or the lost cart came back with them.
            self._resolve_incident(ride.incident_id, now, reason or f"ride {ride.ride_id} is {state}")
        if state in ("boarding", "to_dropoff", "completed") and ride.rescue:
            ride.rescue, ride.stranded_cart = False, None
        if state in TERMINAL:
            ride.eta_s = None
            self._count(f"rides_{state}")
            self.open_rides.pop(ride.ride_id, None)
            self._finished.append(ride.ride_id)
            while len(self._finished) > MAX_FINISHED:  # they stay in the journal; memory stays bounded
                self.rides.pop(self._finished.popleft(), None)
        self._persist_ride(ride)
        self._out.append(PublishEvent(self.stamp(RideEvent(ride_id=ride.ride_id, state=state, event_index=index,
                                                           cart_id=ride.cart_id, eta_s=ride.eta_s, reason=reason))))
        log.info("ride %s -> %s%s%s", ride.ride_id, state, f" (cart {ride.cart_id})" if ride.cart_id else "",
                 f": {reason}" if reason else "")

    def _advance(self, ride: Ride, target: str, now: float) -> None:
        """Move a ride forward to ``target``, emitting every state in between (a cart may report past some)."""
        if ride.state == target:
            return
        if target in TRANSITIONS[ride.state]:
            self._transition(ride, target, now)
            return
        if ride.state in FORWARD and target in FORWARD and FORWARD.index(target) > FORWARD.index(ride.state):
            for state in FORWARD[FORWARD.index(ride.state) + 1 : FORWARD.index(target) + 1]:
                self._transition(ride, state, now)

    # --- requests -------------------------------------------------------------------------------------------
    def request(self, msg: RideRequest, token, now: float) -> list:
        """A RideRequest arrived (already decoded and schema-valid)."""
        self._count("ride_requests")
        existing = self.by_request.get(msg.request_id)
        if existing is not None and existing in self.rides:
            ride = self.rides[existing]
            if (ride.pickup, ride.dropoff, ride.passengers) != (msg.pickup, msg.dropoff, msg.passengers):
                self._reject(token, "duplicate_request", f"request_id {msg.request_id!r} was already used for ride "
                             f"{ride.ride_id} with other places; use a new request_id for a new ride",
                             request_id=msg.request_id, ride_id=ride.ride_id)
            elif ride.secret_hash != secret_hash(msg.secret):
                self._reject(token, "duplicate_request", f"request_id {msg.request_id!r} was already used for ride "
                             f"{ride.ride_id} with another secret; use a new request_id for a new ride",
                             request_id=msg.request_id, ride_id=ride.ride_id)
            else:
                self._reply(token, self._accepted(ride))
            return self._take()
        if len(self.open_rides) >= self.cfg.max_open_rides:
            self._reject(token, "no_capacity", f"the site already has {self.cfg.max_open_rides} open rides; "
                         "try again in a few minutes", request_id=msg.request_id)
            return self._take()
        paused = self.controls.refusal()
        if paused is not None:
            self._count("rides_refused_paused")
            self._reject(token, "unavailable", paused, request_id=msg.request_id)
            return self._take()
        try:
            px, py, _ = resolve_location(self.course, self.planner.base, msg.pickup)
            dx, dy, _ = resolve_location(self.course, self.planner.base, msg.dropoff)
            px, py = self.controls.place_point((px, py), "pickup")
            dx, dy = self.controls.place_point((dx, dy), "drop-off")
        except LocationError as exc:
            self._reject(token, exc.code, str(exc), request_id=msg.request_id, suggestions=exc.suggestions)
            return self._take()
        pc = self.planner.cell_of_xy(px, py)
        dc = self.planner.cell_of_xy(dx, dy)
        if pc == dc:
            self._reject(token, "invalid_location", f"pickup {msg.pickup} and drop-off {msg.dropoff} are the same "
                         "place", request_id=msg.request_id)
            return self._take()
        if not self.planner.reachable(pc, dc):
            self._reject(token, "unreachable", f"no cart route joins {msg.pickup} and {msg.dropoff}",
                         request_id=msg.request_id)
            return self._take()
        ride_id = self._next_id("next_ride", "ride-")
        ride = Ride(ride_id=ride_id, request_id=msg.request_id, pickup=msg.pickup, dropoff=msg.dropoff,
                    pickup_xy=(px, py), dropoff_xy=(dx, dy), passengers=msg.passengers, rider=msg.rider,
                    created_ts=now, updated_ts=now, history=[("requested", now)], event_index=1,
                    secret_hash=secret_hash(msg.secret))
        self.rides[ride_id] = ride
        self.open_rides[ride_id] = ride
        self.by_request[msg.request_id] = ride_id
        self._persist_ride(ride)
        self._out.append(PublishEvent(self.stamp(RideEvent(ride_id=ride_id, state="requested", event_index=0))))
        self._transition(ride, "queued", now)
        self._dispatch(now)
        self._reply(token, self._accepted(ride))
        return self._take()

    def _accepted(self, ride: Ride) -> RideAccepted:
        position = None
        if ride.state == "queued":
            waiting = sorted((r for r in self.open_rides.values() if r.state == "queued"), key=lambda r: r.queued_ts)
            position = next(i for i, r in enumerate(waiting) if r.ride_id == ride.ride_id)
        return RideAccepted(request_id=ride.request_id, ride_id=ride.ride_id, state=ride.state, cart_id=ride.cart_id,
                            eta_s=ride.eta_s, queue_position=position, pickup_xy=ride.pickup_xy,
                            dropoff_xy=ride.dropoff_xy)

    def cancel(self, msg: RideCancel, token, now: float, operator: bool = False) -> list:
        """A rider cancels their ride (``msg.secret`` must be the one it was requested with), or an operator
        (``operator``: the query came on the operators' key, which the site's access control reserves) any ride."""
        ride = self.rides.get(msg.ride_id)
        if ride is None:
            self._reject(token, "unknown_ride", f"no ride {msg.ride_id!r} on site {self.cfg.site}", ride_id=msg.ride_id)
            return self._take()
        if ride.state == "cancelled" and (operator or ride.owned_by(msg.secret)):
            self._reply(token, self._status(ride))
            return self._take()
        if not operator and not ride.owned_by(msg.secret):
            self._count("cancels_refused")
            why = ("it was requested without a secret" if ride.secret_hash is None
                   else "the secret is missing or not the one it was requested with")
            self._reject(token, "not_cancellable", f"ride {ride.ride_id} can be cancelled only by its rider, with the "
                         f"secret it was requested with, or by an operator: {why}", ride_id=ride.ride_id)
            return self._take()
        if ride.state not in CANCELLABLE or (ride.rescue and not operator):
            why = ("the rider is aboard" if ride.state in (*ABOARD, "stranded") or ride.rescue
                   else f"it has {ride.state}")
            self._reject(token, "not_cancellable", f"ride {ride.ride_id} can no longer be cancelled: {why}",
                         ride_id=ride.ride_id)
            return self._take()
        if ride.cart_id is not None:
            self._stand_down(ride.cart_id, now)
        ride.cart_id = None
        self._transition(ride, "cancelled", now, reason=msg.reason or "cancelled by the rider")
        self._reply(token, self._status(ride))
        return self._take()

    def ride_status(self, msg: RideStatusQuery, token, now: float, operator: bool = False) -> list:
        """A ride's status, for its rider (a ride requested with a secret only with that secret) or, with
        ``operator`` (the operators' key), for anyone. A wrong secret is answered like an unknown ride."""
        ride = self.rides.get(msg.ride_id)
        if ride is None:
            self._reject(token, "unknown_ride", f"no ride {msg.ride_id!r} on site {self.cfg.site}", ride_id=msg.ride_id)
        elif not operator and ride.secret_hash is not None and not ride.owned_by(msg.secret):
            self._count("status_refused")
            self._reject(token, "unknown_ride", f"no ride {msg.ride_id!r} for this secret: a ride requested with a "
                         f"secret shows its status only with that secret (operators: api/ops/ride/status)",
                         ride_id=msg.ride_id)
        else:
            self._reply(token, self._status(ride))
        return self._take()

    def _status(self, ride: Ride) -> RideStatus:
        return RideStatus(ride_id=ride.ride_id, request_id=ride.request_id, state=ride.state, pickup=ride.pickup,
                          dropoff=ride.dropoff, passengers=ride.passengers, cart_id=ride.cart_id, eta_s=ride.eta_s,
                          created_ts=ride.created_ts, updated_ts=ride.updated_ts, reason=ride.reason,
                          history=tuple(HistoryItem(state=s, ts=t) for s, t in ride.history[-200:]), rider=ride.rider)

    def fleet_status(self, msg: FleetStatusQuery, token, now: float) -> list:
        self._reply(token, self.fleet_snapshot(include_finished=msg.include_finished, now=now))
        return self._take()

    def settling_s(self, now: float) -> float:
        """Wall seconds until the dispatcher acts on cart reports and assigns rides again (0: it does now; while it
        has no link to the carts, or while its planner's tables are being prepared, at least a settle time)."""
        wait = max(0.0, max(self.settle_until, self.grace_until) - now)
        return max(wait, self.cfg.settle_s) if self.blind or not self.planner.ready else wait

    def fleet_summary(self, msg: FleetSummaryQuery, token, now: float) -> list:
        """A rider's view: counts, and how soon the nearest free cart could reach ``msg.pickup``."""
        eta = None
        if msg.pickup is not None:
            try:
                x, y, _ = resolve_location(self.course, self.planner.base, msg.pickup)
            except LocationError as exc:
                self._reject(token, exc.code, str(exc), suggestions=exc.suggestions)
                return self._take()
            stranded = self._stranded_carts()
            free = [c for c in self.carts.values() if self._available(c, stranded) and c.xy is not None]
            if free:
                times = self.planner.travel_times_to(self.planner.cell_of_xy(x, y),
                                                     [self.planner.cell_of_xy(*c.xy) for c in free])
                best = float(np.min(times))
                eta = min(best, 1.0e7) if math.isfinite(best) else None
        open_rides = self.open_rides.values()
        stranded = self._stranded_carts()
        self._reply(token, FleetSummary(
            carts_online=sum(1 for c in self.carts.values() if c.online),
            carts_available=sum(1 for c in self.carts.values() if self._available(c, stranded)),
            rides_open=len(self.open_rides),
            rides_waiting=sum(1 for r in open_rides if r.state in ("queued", "stranded") and r.cart_id is None),
            pickup_eta_s=eta, settling_s=self.settling_s(now), paused=self.controls.paused,
            notice=self.controls.rider_notice()[:200]))
        return self._take()

    def fleet_snapshot(self, include_finished: bool = False, snapshot: bool = False,
                       now: float | None = None) -> FleetStatus:
        """The fleet as it stands. ``snapshot``: made to be served for a while (the edge answers plain fleet
        queries from it while its loop works): its ``metrics`` carry ``snapshot_ts``, when it was made. ``now``:
        for ``settling_s`` (0 without it)."""
        carts = []
        stranded = self._stranded_carts()
        for c in sorted(self.carts.values(), key=lambda c: c.cart_id):
            st, xy = c.state, c.xy
            near = self.course.nearest_place(*xy) if xy else None
            carts.append(CartSummary(
                cart_id=c.cart_id, online=c.online, available=self._available(c, stranded),
                mode=st.mode if st else None, battery=st.battery if st else None,
                x=xy[0] if xy else None, y=xy[1] if xy else None,
                heading=(c.pose.heading if c.pose else st.heading if st else None),
                ride_id=c.ride_id, order_id=c.order_id, last_seen_ts=c.last_seen_ts or None,
                odometer_m=st.odometer_m if st else None, place=near[0].name if near else None,
                place_m=near[1] if near else None, in_service=self.controls.in_service(c.cart_id)))
        rides = list(self.rides.values()) if include_finished else list(self.open_rides.values())
        rides.sort(key=lambda r: r.created_ts)
        if include_finished:
            rides = rides[-2000:]
        summaries = tuple(RideSummary(ride_id=r.ride_id, state=r.state, cart_id=r.cart_id, pickup=r.pickup,
                                      dropoff=r.dropoff, eta_s=r.eta_s, created_ts=r.created_ts, rider=r.rider)
                          for r in rides)
        incidents = tuple(IncidentMsg(incident_id=i.incident_id, kind=i.kind, cart_id=i.cart_id, ride_id=i.ride_id,
                                      ts=i.ts, text=i.text, resolved=i.resolved) for i in self.incidents.values())
        counters = dict(self.counters)
        counters["carts_online"] = sum(1 for c in self.carts.values() if c.online)
        counters["rides_waiting"] = sum(1 for r in self.open_rides.values() if r.state in ("queued", "stranded")
                                        and r.cart_id is None)
        metrics = dict(self.metrics)
        if snapshot:
            metrics["snapshot_ts"] = time.time()
        ms = self.planner.planning_ms
        if ms:
            metrics["planning_ms_p50"] = float(np.percentile(ms, 50))
            metrics["planning_ms_p95"] = float(np.percentile(ms, 95))
            metrics["planning_ms_max"] = float(np.max(ms))
        return FleetStatus(carts=tuple(carts), rides=summaries, incidents=incidents,
                           counters=tuple(sorted(counters.items())), metrics=tuple(sorted(metrics.items())),
                           settling_s=0.0 if now is None else min(self.settling_s(now), 1.0e7),
                           controls=self.controls.message())

    def ops_command(self, msg: OpsCommand, token, now: float) -> list:
        """An operator's command (api/ops/command, which the site's access control reserves to operators)."""
        return self.controls.command(msg, token, now)

    def bad_request(self, token, text: str, now: float, request_id: str | None = None,
                    ride_id: str | None = None) -> list:
        """A query whose payload is not a valid message of the right type (``request_id``, ``ride_id``: what
        could still be read of it, echoed in the rejection)."""
        self._count("bad_messages")
        self._reject(token, "bad_request", text, request_id=request_id, ride_id=ride_id)
        return self._take()

    # --- carts ----------------------------------------------------------------------------------------------
    def cart_online(self, cart_id: str, now: float) -> list:
        cart = self._cart(cart_id)
        if not cart.online:
            cart.online = True
            cart.online_since_ts = now
            cart.offline_since_ts = None
            self._pending_lost.pop(cart_id, None)
            self._match_due = True
            self._notice(now, "info", f"{cart_id} is online")
        return self._take()

    def cart_offline(self, cart_id: str, now: float) -> list:
        cart = self.carts.get(cart_id)
        if cart is None or not cart.online:
            return self._take()
        online_before = sum(1 for c in self.carts.values() if c.online)
        cart.online = False
        cart.offline_since_ts = now
        cart.lost_xy = cart.xy
        if self.blind:
            return self._take()  # our own link is down: its token is gone for us, that says nothing about it
        self._notice(now, "warning", f"{cart_id} went offline")
        if self.traffic is not None:
            self.traffic.lost(cart, now)  # at once: routes through where it may stand are planned again
        self._losses.append((now, cart_id))
        while self._losses and now - self._losses[0][0] > self.cfg.loss_window_s:
            self._losses.popleft()
        lost = len({c for _, c in self._losses})
        if (lost >= 2 and lost >= self.cfg.mass_loss_fraction * online_before and now >= self.grace_until
                and not self._settling(now)):  # (while settling nothing is decided anyway)
            self.grace_until = now + self.cfg.grace_s
            self._match_at = min(self._match_at, self.grace_until)
            self._count("mass_losses")
            self._notice(now, "warning", f"{lost} carts lost within {self.cfg.loss_window_s:.0f} s: the network or "
                         f"router probably went away; waiting {self.cfg.grace_s:.0f} s before reassigning anything")
        self._pending_lost[cart_id] = now
        return self._take()

    def cart_state(self, st: CartState, now: float) -> list:
        """A CartState from a cart whose token exists. What it says of its ride and order is applied at once,
        also while the dispatcher settles after a start (a report is never dropped); decisions (resends,
        cancels, replans, new jobs) wait until the settle time is over."""
        cart = self.carts.get(st.cart_id)
        if cart is None or not cart.online:
            self._count("untrusted_reports")  # only a cart whose liveliness token exists is believed
            return self._take()
        if cart.state is not None and cart.state.boot_id != st.boot_id:
            self._notice(now, "info", f"{cart.cart_id}'s agent restarted (boot {st.boot_id})")
        cart.state = st
        cart.last_seen_ts = now
        self._reconcile(cart, st, now)
        if self.traffic is not None and cart.task is None:
            self.traffic.reserve_idle(cart, now)
        if not self._settling(now) and cart.cart_id not in self._catching_up:
            self._act(cart, st, now)
        if cart.task is None and cart.cart_id not in self._free_seen and self._available(cart):
            self._match_due = True  # a cart newly free: the next tick matches
        return self._take()

    def cart_pose(self, pose: Pose, now: float) -> None:
        cart = self.carts.get(pose.cart_id)
        if cart is None or not cart.online:
            self._count("untrusted_reports")
            return
        cart.pose = pose
        cart.last_seen_ts = now

    def _settling(self, now: float) -> bool:
        return self.blind or now < self.settle_until or now < self.grace_until

    def resumed(self, now: float, gap_s: float) -> list:
        """The main loop did not run for ``gap_s`` wall seconds (the process was frozen or starved): carts came
        and went unseen meanwhile, so re-learn them (a settle time) before acting on anything."""
        self._count("loop_freezes")
        self._notice(now, "warning", f"the dispatcher did not run for {gap_s:.1f} s; re-learning the carts for "
                     f"{self.cfg.settle_s:.0f} s before acting")
        self.settle_until = max(self.settle_until, now + self.cfg.settle_s)
        self._settled = False
        return self._take()

    def set_blind(self, blind: bool, now: float) -> list:
        """Our own session lost (``blind``) or regained the site router. While blind nothing a cart's token does
        means anything; once back, the carts are re-learned for a settle time before anything is decided."""
        if blind == self.blind:
            return self._take()
        self.blind = blind
        if blind:
            self._count("router_losses")
            self._notice(now, "error", "the dispatcher lost its link to the site router: nothing is decided until "
                         "it is back")
        else:
            self._notice(now, "info", f"the dispatcher reached the site router again; re-learning the carts for "
                         f"{self.cfg.settle_s:.0f} s")
            self.settle_until = now + self.cfg.settle_s
            self._settled = False
        return self._take()

    def _reconcile(self, cart: Cart, st: CartState, now: float) -> None:
        """What a trusted report says happened: a stranded ride's cart back with its rider, ride progress, an
        order acknowledged or finished. Bookkeeping only: nothing is sent from here."""
        if self._reclaim(cart, st, now):
            return
        rec = self.orders.get(cart.order_id) if cart.order_id else None
        if rec is None or st.order_id != rec.order_id or (st.order_update_id or 0) < rec.update_id:
            return
        rec.acked = True
        if st.mode == "fault" or st.order_status == "failed":
            return  # its job is taken back by _act
        if rec.kind == "ride":
            self._ride_progress(cart, rec, st, now)
        elif rec.kind == "charge":
            if st.order_status == "completed":
                self._finish_order(cart, rec, now)
                self._notice(now, "info", f"{cart.cart_id} charged to {st.battery:.0%}")
        elif st.order_status in ("completed", "cancelled"):
            self._finish_order(cart, rec, now)

    def _act(self, cart: Cart, st: CartState, now: float) -> None:
        """What to do about a report: take back a faulted cart's job, stop an order that is no longer the cart's
        job, resend an order it has not taken, confirm a suspended order, replan a cart late on its schedule."""
        if (st.mode == "fault" or st.order_status == "failed") and cart.task is not None:
            # The cart cannot go on (flat battery, a failure it reports): its job is handled as if it were lost.
            self._notice(now, "error", f"{cart.cart_id} reports {st.mode}/{st.order_status}: taking its job back")
            self._count("carts_failed")
            self._handle_lost(cart, now, why=f"reported {st.mode if st.mode == 'fault' else 'a failed order'}",
                              faulted=True)
            return
        rec = self.orders.get(cart.order_id) if cart.order_id else None
        if st.order_id is not None and st.order_status == "active" and (rec is None or st.order_id != rec.order_id):
            other = self.orders.get(st.order_id)
            newer_pending = rec is not None and not rec.acked and now - rec.sent_ts < 2 * self.cfg.retry_s
            if other is not None and not newer_pending and (
                    other.status == "revoked" or (other.status == "done" and st.needs_update)):
                # It drives (or holds, suspended) an order that is no longer its job: stop it.
                self._cancel_cart_order(cart.cart_id, other, max(st.order_update_id or 0, other.update_id) + 1, now)
        if rec is None:
            if (self.traffic is not None and st.order_id is not None and st.order_status == "active"
                    and st.mode == "driving" and self.traffic.manager.late(st.late_s) and cart.xy is not None):
                self._pull_off_again(cart, self.orders.get(st.order_id), st, now)
            return
        if st.order_id != rec.order_id or (st.order_update_id or 0) < rec.update_id:
            if now - rec.sent_ts >= self.cfg.retry_s:
                self._resend(cart, rec, now)
            return
        if st.needs_update and st.order_status == "active":
            self._confirm(cart, rec, now)
            return
        if (self.traffic is not None and st.order_status == "active" and self.traffic.manager.late(st.late_s)
                and st.mode == "driving" and now - rec.sent_ts > 2 * self.cfg.retry_s and cart.xy is not None):
            self._count("late_replans")
            self.traffic.replan_or_hold(cart, rec, now, f"running {st.late_s:.0f} s behind its schedule")

    def _pull_off_again(self, cart: Cart, done: OrderRecord | None, st: CartState, now: float) -> None:
        """A cart whose ride is over but which still drives that order's pull-off, behind its schedule: the others
        were planned around the times it promised, so it gets a park order to the same spot, fitted from where it
        is now (held where it stands if no clear route exists yet, and retried like a stop short). At most once
        per 2 retry periods per cart."""
        if done is None or done.status != "done" or not done.waypoints or now - done.sent_ts <= 2 * self.cfg.retry_s:
            return
        if now - self._pull_off_sent.get(cart.cart_id, -1e18) < 2 * self.cfg.retry_s or not self._budget():
            return
        self._pull_off_sent[cart.cart_id] = now
        spot = self.planner.cell_of_xy(*done.waypoints[-1])
        try:
            self._send_order(cart, "park", self._cell(cart), now, target=spot, or_hold=True)
        except RouteError as exc:
            log.info("cannot plan %s's late pull-off again: %s", cart.cart_id, exc)
            return
        self._count("late_pull_offs")
        log.info("%s is %.0f s behind on its pull-off: planned again from where it is", cart.cart_id, st.late_s)

    def _confirm(self, cart: Cart, rec: OrderRecord, now: float) -> None:
        """A cart holds its order, suspended (it was cut off or frozen), and waits for the dispatcher: the order is
        still its job, so plan it afresh from where the cart stands and send that as an update (at most once a
        second per cart)."""
        if now - self._confirm_sent.get(cart.cart_id, -1e18) < 1.0 or not self._budget():
            return  # (its next report, at least once a second, tries again)
        self._confirm_sent[cart.cart_id] = now
        self._count("orders_confirmed")
        if self.traffic is not None and cart.xy is not None and cart.pose is not None and cart.pose.speed < 0.05:
            self.traffic.stand(cart.cart_id, cart.xy, now)  # it stands here, not where it was lost
        why = "confirming its order after it was cut off"
        if self.traffic is not None:
            self.traffic.replan_or_hold(cart, rec, now, why)
        else:
            self._replan(cart, rec, now, why)

    def _ride_progress(self, cart: Cart, rec: OrderRecord, st: CartState, now: float) -> None:
        ride = self.rides.get(rec.ride_id)
        if ride is None or not ride.open or ride.cart_id != cart.cart_id:
            return
        # Stops of the whole ride done (pickup, then drop-off); timed holds ("wait" stops) do not count.
        done = self._done(rec, st)
        if st.order_status == "completed" or done >= 2:
            target = "completed"
        elif done >= 1:
            target = "to_dropoff"
        elif self._boarding(st):
            target = "boarding"
        elif st.order_status == "active":
            target = "to_pickup"
        else:
            return
        if target == "to_pickup" and rec.pickup_at_ts is not None:
            ride.eta_s = max(0.0, (rec.pickup_at_ts - now) * self.cfg.speedup + max(st.late_s, 0.0))
        elif target == "to_pickup" and rec.pickup_index is not None:
            ride.eta_s = self.planner.remaining_m(rec.waypoints, st.waypoint_index, rec.pickup_index) \
                / self.planner.cruise_mps
        elif target == "to_dropoff":
            drop = next((s["index"] for s in rec.stops if s["action"] == "dropoff"), len(rec.waypoints) - 1)
            ride.eta_s = self.planner.remaining_m(rec.waypoints, st.waypoint_index, drop) / self.planner.cruise_mps
        if target == "completed":
            ride.eta_s = None
        self._advance(ride, target, now)
        if ride.state == "completed":
            self._finish_order(cart, rec, now)

    def _finish_order(self, cart: Cart, rec: OrderRecord, now: float) -> None:
        rec.status = "done"
        self._persist_order(rec)
        if rec.kind == "ride":
            self.controls.ride_ended(cart.cart_id)
        if rec.charger:
            self._charger_use.pop(rec.charger, None)
        if cart.order_id == rec.order_id:
            cart.order_id = None
            cart.ride_id = None
            cart.task = None
            self._match_due = True

    def _resend(self, cart: Cart, rec: OrderRecord, now: float) -> None:
        """The cart has not reported our order: send it again (replanned from where the cart is if stale)."""
        if not cart.online or cart.state is None:
            return
        restarted = rec.boot_id is not None and cart.state.boot_id != rec.boot_id
        stale = now - rec.sent_ts > 5 * self.cfg.retry_s
        ride = self.rides.get(rec.ride_id) if rec.ride_id else None
        # The cart lost the order (its agent restarted) or never took it: plan afresh from where it is.
        if ((restarted or stale) and cart.xy is not None and (rec.kind != "ride" or ride is not None)
                and self._replan(cart, rec, now, "the cart did not take the order")):
            return
        rec.sent_ts = now
        rec.boot_id = cart.state.boot_id
        self._count("orders_resent")
        self._publish_order(rec)

    def _reclaim(self, cart: Cart, st: CartState, now: float) -> bool:
        """A cart lost with a rider aboard is back, and no rescue has the rider yet: reconcile from what it
        reports. Still on the ride's order with the rider aboard (pickup done, or boarding): it keeps the ride
        and any rescue is called off; already at the drop-off: the ride is completed; it never reached the
        rider: it is given the ride again. A restarted agent (no order) standing where the cart was lost still
        has the rider aboard: it gets a new order to the drop-off."""
        ride = next((r for r in self.open_rides.values() if r.rescue and r.stranded_cart == cart.cart_id), None)
        if ride is None or ride.state not in ("stranded", "assigned", "to_pickup"):
            return False
        if st.mode == "fault" or st.order_status == "failed":
            return False
        old = self.orders.get(st.order_id) if st.order_id else None
        if old is not None and old.ride_id == ride.ride_id and (st.order_update_id or 0) >= old.update_id:
            done = self._done(old, st)
            outcome = ("completed" if done >= 2 or (st.order_status == "completed" and done >= 1) else
                       "aboard" if done >= 1 or self._boarding(st) else
                       "before_pickup" if st.order_status == "active" else None)
        elif st.order_status != "active" and (st.aboard == ride.ride_id or (
                st.aboard is None and ride.stranded_xy is not None and cart.xy is not None
                and math.dist(cart.xy, ride.stranded_xy) <= RETURN_NEAR_M and (old is None or old.kind != "ride"))):
            # A restarted agent with the rider aboard (its seat sensor says so, or it stands where it was lost).
            outcome, old = "restarted", None
        else:
            return False
        if outcome is None:
            return False
        if ride.cart_id is not None:  # call the rescue off
            rescuer = ride.cart_id
            self._release_cart(rescuer, now, cancel=True)
            ride.cart_id = None
            self._transition(ride, "stranded", now, reason=f"rescue by {rescuer} called off: {cart.cart_id} is back")
        ride.rescue, ride.stranded_cart, ride.rescue_xy = False, None, None
        if outcome == "completed":
            old.status = "done"
            self._persist_order(old)
            ride.cart_id, ride.order_id = cart.cart_id, old.order_id
            self._transition(ride, "completed", now, reason=f"{cart.cart_id} came back: the rider was set down")
            return True
        if outcome == "before_pickup":
            old.status = "active"
            self._persist_order(old)
            ride.cart_id, ride.order_id = cart.cart_id, old.order_id
            cart.task, cart.ride_id, cart.order_id = "ride", ride.ride_id, old.order_id
            self._transition(ride, "assigned", now, reason=f"{cart.cart_id} came back; it had not boarded the rider")
            self._count("rides_reclaimed")
            return True
        ride.cart_id = cart.cart_id
        self._transition(ride, "to_dropoff", now, reason=f"{cart.cart_id} came back with the rider")
        self._count("rides_reclaimed")
        if old is not None:
            old.status = "active"
            self._persist_order(old)
            ride.order_id = old.order_id
            cart.task, cart.ride_id, cart.order_id = "ride", ride.ride_id, old.order_id
            if self.traffic is not None and not st.needs_update:
                self.traffic.reserve_order(cart, old, now)  # it went on driving its order: that is where it is
        else:
            rec = self._send_order(cart, "ride", self.planner.cell_of_xy(*cart.xy), now, ride=ride, or_hold=True)
            ride.order_id = rec.order_id  # the ride's order now (a restart must find the cart on it)
            self._persist_ride(ride)
        return True

    def _cancel_cart_order(self, cart_id: str, rec: OrderRecord, update_id: int, now: float) -> None:
        last = self._cancel_sent.get(rec.order_id)
        if last is not None and now - last < self.cfg.retry_s:
            return
        if len(self._cancel_sent) > self.cfg.max_cancel_memory:
            self._cancel_sent = {k: v for k, v in self._cancel_sent.items() if now - v < self.cfg.retry_s}
        self._cancel_sent[rec.order_id] = now
        self._count("orders_cancelled")
        self._notice(now, "info", f"{cart_id} still runs order {rec.order_id}, which is no longer its job: "
                     "cancelling it")
        rec.update_id = max(rec.update_id, update_id)
        self._persist_order(rec)
        self._out.append(PublishOrder(cart_id, self.stamp(Order(order_id=rec.order_id, order_update_id=rec.update_id,
                                                                 cart_id=cart_id, cancel=True))))

    def _stand_down(self, cart_id: str, now: float) -> None:
        """Take a cart off a ride it was driving to: it pulls off the path to the nearest free spot beside it (a
        park order, which replaces the ride's order at once) instead of stopping where it is, in everyone's way;
        where there is no such spot, or no route to it, its order is cancelled (it brakes and stands)."""
        cart = self.carts.get(cart_id)
        spot = None
        if self.traffic is not None and cart is not None and cart.online and cart.xy is not None:
            spot = self.traffic.pull_off(self._cell(cart), cart_id)
        if spot is not None:
            try:
                self._send_order(cart, "park", self._cell(cart), now, target=spot)
                self._count("pull_offs_after_cancel")
                return
            except RouteError as exc:
                log.info("%s cannot pull off after the cancel (%s): it stops where it is", cart_id, exc)
        self._release_cart(cart_id, now, cancel=True)

    def _release_cart(self, cart_id: str, now: float, cancel: bool) -> None:
        """Take the cart off its current job (the ride is handled by the caller)."""
        cart = self.carts.get(cart_id)
        if cart is None:
            return
        rec = self.orders.get(cart.order_id) if cart.order_id else None
        if rec is not None:
            rec.status = "revoked"
            if rec.charger:
                self._charger_use.pop(rec.charger, None)
            if cancel:
                rec.update_id += 1
                self._out.append(PublishOrder(cart_id, self.stamp(Order(order_id=rec.order_id,
                                                                         order_update_id=rec.update_id,
                                                                         cart_id=cart_id, cancel=True))))
            self._persist_order(rec)
        cart.order_id = cart.ride_id = cart.task = None
        self._match_due = True
        if self.traffic is not None:
            self.traffic.released(cart_id)
            if cancel and cart.online and cart.xy is not None:
                self.traffic.stand(cart_id, cart.xy, now)  # it brakes to a stop about here

    # --- availability and assignment ---------------------------------------------------------------------------
    def _stranded_carts(self) -> set[str]:
        """Carts lost with a rider aboard that no rescue has picked up yet: they take no other job."""
        return {r.stranded_cart for r in self.open_rides.values() if r.rescue and r.stranded_cart}

    def _available(self, cart: Cart, stranded: set[str] | None = None, rescue: bool = False) -> bool:
        """Whether a cart may be given a ride (``rescue``: a rescue, which a recalled cart serves too)."""
        st = cart.state
        if not cart.online or st is None or cart.task not in (None, "park") or st.mode == "fault":
            return False
        if not (self.controls.in_service(cart.cart_id) or (rescue and self.controls.out.get(cart.cart_id) == RECALL)):
            return False
        if st.battery < self.cfg.battery_reserve:
            return False
        if cart.cart_id in (self._stranded_carts() if stranded is None else stranded):
            return False
        # A cart still running an order we do not know (after a journal loss) is busy until it ends.
        return not (st.order_status == "active" and (st.order_id not in self.orders) and cart.task is None)

    def _waiting(self, now: float) -> list[Ride]:
        """Rides waiting for a cart: queued ones, and stranded ones whose lost cart had its time to come back (the
        next matching round is due when the next one's time comes)."""
        rides = []
        for r in self.open_rides.values():
            if r.state == "queued":
                rides.append(r)
            elif r.state == "stranded" and r.cart_id is None and r.rescue:
                if r.rescue_after_ts <= now:
                    rides.append(r)
                else:
                    self._match_at = min(self._match_at, r.rescue_after_ts)
        rides.sort(key=lambda r: (not r.rescue, r.queued_ts))
        return rides

    def _pickup_xy(self, ride: Ride) -> tuple[float, float]:
        """Where the next leg picks the rider up: the pickup, or for a rescue a spot beside the stranded cart."""
        if ride.rescue and ride.stranded_xy is not None:
            if ride.rescue_xy is None:
                ride.rescue_xy = ride.stranded_xy
                if self.traffic is not None:
                    ride.rescue_xy = self.traffic.spot_beside(ride.stranded_xy, ride.stranded_cart) or ride.rescue_xy
                    # The stranded cart may stand anywhere on the stretch it is lost on: when that covers the
                    # drop-off, the rider is set down beside it instead.
                    if self.traffic.blocks(ride.stranded_cart, ride.dropoff_xy):
                        ride.dropoff_xy = (self.traffic.spot_beside(ride.dropoff_xy, ride.stranded_cart)
                                           or ride.dropoff_xy)
            return ride.rescue_xy
        return ride.pickup_xy

    def _dispatch(self, now: float) -> None:
        """Match waiting rides to free carts by travel time (one matching round) and send the orders."""
        # Rides wait (queued) while settling, catching up, or until the planner has its tables.
        if self._settling(now) or self._catching_up or not self.planner.ready:
            self._match_due = True  # once that is over
            return
        waiting = self._waiting(now)
        if self.controls.paused:
            waiting = [r for r in waiting if r.rescue]  # a stranded rider is fetched even while paused
        if not waiting:
            return
        stranded = self._stranded_carts()
        rescues_only = all(r.rescue for r in waiting)
        free = [c for c in self.carts.values() if self._available(c, stranded, rescue=rescues_only) and c.xy is not None]
        self._free_seen = {c.cart_id for c in free}
        if not free:
            return
        window = waiting[: min(self.cfg.match_window, len(free) + 4)]
        cells = [self._cell(c) for c in free]
        times = np.vstack([self.planner.travel_times_to(self.planner.cell_of_xy(*self._pickup_xy(r)), cells)
                           for r in window])
        if self._fit_backoff:  # a pair whose fit failed is not matched until its cause has changed
            rows = {r.ride_id: i for i, r in enumerate(window)}
            cols = {c.cart_id: i for i, c in enumerate(free)}
            for key in list(self._fit_backoff):
                rid, cid = key
                if rid in rows and cid in cols and self._backed_off(key, now):
                    times[rows[rid], cols[cid]] = np.inf
        ages = np.array([self.sim(now - r.queued_ts) for r in window])
        priority = np.array([r.rescue for r in window])
        if not 0.0 <= now - self._fail_window[0] < FAILED_FITS_WINDOW_S:  # (a clock stepped back resets it too)
            self._fail_window = (now, 0)
        for ri, ci in match(times, ages, self.cfg.starve_after_s, priority):
            key = (window[ri].ride_id, free[ci].cart_id)
            if not window[ri].rescue and self._step_fits and (self._fail_window[1] >= MAX_FAILED_FITS
                                                              or not self._budget()):
                self._match_due = True  # bounded work: the others are tried in the next round (a rescue always)
                continue
            self._step_fits += 1
            try:
                self._assign(window[ri], free[ci], cells[ci], now)
            except RouteError as exc:
                self._fail_window = (self._fail_window[0], self._fail_window[1] + 1)
                self._back_off(key, exc, now)
                log.info("could not route %s to %s yet: %s", free[ci].cart_id, window[ri].ride_id, exc)
                self._stalled(window[ri], str(exc), now)

    def _back_off(self, key: tuple[str, str], exc: RouteError, now: float, at_least: float = 0.5) -> None:
        """Remember why a fit failed, so that it is tried again only when that may have changed."""
        if isinstance(exc, FitError):
            until = min(max(exc.free_at, now + at_least), now + FIT_RETRY_MAX_S)
            entry = FitBackoff(until, exc.blocker, exc.blocker_version)
        else:
            entry = FitBackoff(now + max(2 * self.cfg.retry_s, at_least))
        self._fit_backoff[key] = entry
        self._match_at = min(self._match_at, entry.until)
        if entry.blocker is not None:
            self._blockers.add(entry.blocker)
        if len(self._fit_backoff) > 4096:
            self._fit_backoff = {k: v for k, v in self._fit_backoff.items() if v.until > now}
            self._blockers = {v.blocker for v in self._fit_backoff.values() if v.blocker is not None}

    def _backed_off(self, key: tuple[str, str], now: float) -> bool:
        """Whether a failed fit of this (ride, cart) would fail again now: its time has not come and the cart in
        its way has not moved (nor got a new route)."""
        entry = self._fit_backoff.get(key)
        if entry is None:
            return False
        if now >= entry.until or (entry.blocker is not None and self.traffic is not None
                                  and self.traffic.table.owner_version.get(entry.blocker) != entry.version):
            del self._fit_backoff[key]
            return False
        return True

    def _reservation_changed(self, traj) -> None:
        if traj.owner in self._blockers:
            self._match_due = True  # a cart that was in the way of a fit has a new reservation

    def _match_if_due(self, now: float) -> None:
        """One matching round, if anything that matters changed (a ride waiting, a cart freed, a back-off over,
        a cart in the way moved) since the last one."""
        if self._match_due or now >= self._match_at:
            self._match_due, self._match_at = False, math.inf
            self._dispatch(now)

    def _cell(self, cart: Cart) -> tuple[int, int]:
        """The planning cell of a cart's position (cached until it has moved more than half a cell)."""
        x, y = cart.xy
        cached = self._cells.get(cart.cart_id)
        if cached is not None and abs(cached[0] - x) + abs(cached[1] - y) < 0.5 * self.course.resolution_m:
            return cached[2]
        cell = self.planner.cell_of_xy(x, y)
        self._cells[cart.cart_id] = (x, y, cell)
        return cell

    def _stalled(self, ride: Ride, why: str, now: float) -> None:
        """A ride that no cart can be routed to clear of the traffic: tell the operator once it has lasted."""
        since = self._stall_since.setdefault(ride.ride_id, now)
        if self.sim(now - since) >= STALL_NOTICE_S and ride.ride_id not in self._stall_told:
            self._stall_told.add(ride.ride_id)
            self._count("traffic_stalls")
            self._notice(now, "warning", f"{ride.ride_id} has waited {self.sim(now - since):.0f} s for a route clear of "
                         f"the other carts ({why}); it keeps being retried until {self.cfg.max_queue_s:.0f} s")

    # --- routes and orders ---------------------------------------------------------------------------------
    def _leg(self, a, b):
        """A route between two cells; legs between named places are cached."""
        key = ("leg", a, b)
        leg = self._route_cache.get(key)
        if leg is None:
            leg = self.planner.plan(a, b)
            if len(self._route_cache) > 512:
                self._route_cache.clear()
            self._route_cache[key] = leg
        return leg

    def _leg_plan(self, kind: str, start: tuple[int, int], ride: Ride | None, target, cart_id: str | None = None
                  ) -> list[tuple]:
        """The legs of an order as (from cell, to cell, stop action, dwell s): a ride goes to the pickup then the
        drop-off (or straight to the drop-off with the rider aboard) and, with traffic on, pulls off the path
        to a spot beside the drop-off that no other cart is given; a charge or park order goes to ``target``."""
        if kind != "ride":
            action, dwell = ("charge", 60.0) if kind == "charge" else ("park", 0.0)
            return [(start, target, action, dwell)]
        dropoff = self.planner.cell_of_xy(*ride.dropoff_xy)
        if ride.state in ("boarding", "to_dropoff"):
            legs = [(start, dropoff, "dropoff", self.cfg.alighting_s)]
        else:
            pickup = self.planner.cell_of_xy(*self._pickup_xy(ride))
            legs = [(start, pickup, "pickup", self.cfg.boarding_s), (pickup, dropoff, "dropoff", self.cfg.alighting_s)]
        if self.traffic is not None:
            spot = self.traffic.pull_off(dropoff, cart_id)
            if spot is not None and spot != dropoff:
                legs.append((dropoff, spot, "park", 0.0))
        return legs

    def _build(self, kind: str, start: tuple[int, int], ride: Ride | None = None, target: tuple[int, int] | None = None,
               cart_id: str | None = None) -> dict:
        """Waypoints and stops of an order from ``start`` (see :meth:`_leg_plan`); the legs after the first are
        cached when they join named places."""
        legs = self._leg_plan(kind, start, ride, target, cart_id)
        routes = []
        for i, (a, b, action, _dwell) in enumerate(legs):
            try:
                routes.append(self.planner.plan(a, b) if i == 0 else self._leg(a, b))
            except RouteError:
                if action != "park" or i == 0:  # a make-way order's only leg is a park leg too
                    raise
                legs = legs[:i]  # no way to pull off: the ride simply ends at the drop-off
                break
        wp = routes[0].waypoints
        stops = [{"index": len(wp) - 1, "action": legs[0][2], "dwell_s": legs[0][3]}]
        ends = [len(wp) - 1]
        for (_a, _b, action, dwell), route in zip(legs[1:], routes[1:], strict=True):
            if len(route.waypoints) > 1:
                wp = np.vstack([wp, route.waypoints[1:]])
            stops.append({"index": len(wp) - 1, "action": action, "dwell_s": dwell})
            ends.append(len(wp) - 1)
        pickup_index = next((st["index"] for st in stops if st["action"] == "pickup"), None)
        done_before = 1 if kind == "ride" and pickup_index is None else 0
        return {"wp": wp, "stops": stops, "pickup_index": pickup_index, "done_before": done_before,
                "length_m": float(sum(r.length_m for r in routes)), "eta_s": routes[0].travel_s(self.planner.cruise_mps),
                "ends": ends, "schedule": (), "t0": None}

    def _route(self, cart: Cart, kind: str, start, now: float, ride: Ride | None = None, target=None) -> dict:
        """The order's route, fitted into the traffic when traffic is on (RouteError when it cannot be)."""
        if self.traffic is not None:
            return self.traffic.fit(cart, kind, start, now, ride, target)
        return self._build(kind, start, ride, target, cart_id=cart.cart_id)

    def _send_order(self, cart: Cart, kind: str, start, now: float, ride: Ride | None = None, target=None,
                    charger: str | None = None, or_hold: bool = False) -> OrderRecord:
        """Make and send a new order. With ``or_hold``, a route that cannot be fitted into the traffic yet is sent
        held at its start (a wait with no end, retried like a stop short) instead of raising RouteError."""
        try:
            built = self._route(cart, kind, start, now, ride, target)
        except RouteError:
            if not (or_hold and self.traffic is not None):
                raise
            built = self._build(kind, start, ride, target, cart_id=cart.cart_id)
            built["stops"] = sorted([*built["stops"], {"index": 0, "action": "wait", "dwell_s": 0.0}],
                                    key=lambda st: (st["index"], st["action"] == "wait"))
            built["schedule"], built["t0"] = tuple([HOLD_S] * len(built["wp"])), now
            self.traffic.held[cart.cart_id] = now
            self.traffic.stand(cart.cart_id, cart.xy, now)
        self._last_eta = built.get("eta_s")
        old = self.orders.get(cart.order_id) if cart.order_id else None
        if old is not None and old.status == "active":
            old.status = "revoked"  # replaced by the new order id (no cancel needed)
            self._persist_order(old)
        if kind == "ride":
            ride.legs += 1
            order_id = f"{ride.ride_id}.{ride.legs}"
        else:
            order_id = self._next_id("next_order", f"{kind}.{cart.cart_id}.", width=4)
        rec = OrderRecord(order_id=order_id, cart_id=cart.cart_id, kind=kind, update_id=0, waypoints=[],
                          stops=[], ride_id=ride.ride_id if ride else None, sent_ts=now, charger=charger)
        self._apply_built(rec, built, cart, now)
        if self.traffic is not None and not (built["schedule"] and built["schedule"][0] >= HOLD_S):
            self.traffic.released(cart.cart_id)  # a new order replaces a stop short
        self.orders[order_id] = rec
        cart.task, cart.order_id = kind, order_id
        cart.ride_id = ride.ride_id if ride else None
        self._persist_order(rec)
        self._publish_order(rec)
        return rec

    def _apply_built(self, rec: OrderRecord, built: dict, cart: Cart, now: float) -> None:
        rec.waypoints = [(float(x), float(y)) for x, y in built["wp"]]
        rec.stops = built["stops"]
        rec.pickup_index = built["pickup_index"]
        rec.done_before = built["done_before"]
        rec.length_m = built["length_m"]
        rec.schedule = [float(v) for v in built["schedule"]]
        rec.schedule_t0 = built["t0"]
        # When the cart is planned to reach the pickup (wall s): the fit's promise; a route sent without one (a
        # stop short, an order held at its start, no traffic) keeps the earlier promise, or is given one at an
        # unhindered 4.5 m/s, so that a ride held up before its pickup still has a deadline (_watch_rides).
        promise = built.get("pickup_at_ts")
        if promise is None and rec.pickup_index is not None and self.traffic is not None:
            promise = rec.pickup_at_ts
            if promise is None:
                promise = now + self.planner.remaining_m(rec.waypoints, 0, rec.pickup_index) / 4.5 / self.cfg.speedup
        rec.pickup_at_ts = promise if rec.pickup_index is not None else None
        rec.sent_ts = now
        rec.acked = False
        rec.boot_id = cart.state.boot_id if cart.state else None

    def _assign(self, ride: Ride, cart: Cart, start: tuple[int, int], now: float) -> None:
        if ride.rescue and self.traffic is not None and ride.stranded_xy is not None:
            rec = self._send_rescue(ride, cart, start, now)
        else:
            rec = self._send_order(cart, "ride", start, now, ride=ride)
        self._stall_since.pop(ride.ride_id, None)
        self._stall_told.discard(ride.ride_id)
        ride.cart_id, ride.order_id = cart.cart_id, rec.order_id
        ride.eta_s = self._last_eta
        self._count("assignments")
        away = self.planner.remaining_m(rec.waypoints, 0, rec.pickup_index or 0)
        self._transition(ride, "assigned", now, reason=f"{cart.cart_id}, {away:.0f} m away"
                         + (" (rescue)" if ride.rescue else ""))

    def _send_rescue(self, ride: Ride, cart: Cart, start: tuple[int, int], now: float) -> OrderRecord:
        """A rescue stops beside the stranded cart, clear of where it may stand: the places beside it are tried
        nearest first, one per direction, then as far off as a cart turning round there needs, until one can be
        reached clear of the traffic."""
        spots = self.traffic.spots_beside(ride.stranded_xy, ride.stranded_cart, n=3)
        spots += self.traffic.spots_beside(ride.stranded_xy, ride.stranded_cart, n=3, clearance_m=self.traffic.clear_m)
        spots = spots or [ride.stranded_xy]
        if ride.rescue_xy is not None and ride.rescue_xy not in spots:
            spots.insert(0, ride.rescue_xy)
        error = None
        for spot in spots:
            ride.rescue_xy = spot
            try:
                return self._send_order(cart, "ride", start, now, ride=ride)
            except RouteError as exc:
                error = exc
        raise error

    def _goal_of(self, rec: OrderRecord) -> tuple[Ride | None, tuple[int, int] | None] | None:
        """What a route planned afresh for ``rec`` leads to: (its open ride, None) for a ride order, (None, the
        cell of its last waypoint) for a park or charge order; None when there is nothing left to plan for."""
        if rec.kind == "ride":
            ride = self.rides.get(rec.ride_id) if rec.ride_id else None
            return (ride, None) if ride is not None and ride.open else None
        return (None, self.planner.cell_of_xy(*rec.waypoints[-1])) if rec.waypoints else None

    def _replan(self, cart: Cart, rec: OrderRecord, now: float, why: str) -> bool:
        """Replace the rest of an order by a route from where the cart is now (an order update)."""
        goal = self._goal_of(rec)
        if goal is None or cart.xy is None:
            return False
        ride, target = goal
        try:
            built = self._route(cart, rec.kind, self.planner.cell_of_xy(*cart.xy), now, ride, target)
        except RouteError as exc:
            log.info("cannot replan %s (%s): %s", rec.order_id, why, exc)
            return False
        self._apply_built(rec, built, cart, now)
        rec.update_id += 1
        self._persist_order(rec)
        if self.traffic is not None and self.traffic.released(cart.cart_id):
            self._notice(now, "info", f"{cart.cart_id} drives on: its way is clear again")
        self._count("orders_replanned")
        log.info("replanned %s for %s: %s", rec.order_id, cart.cart_id, why)
        self._publish_order(rec)
        return True

    def _order_message(self, rec: OrderRecord) -> Order:
        return self.stamp(Order(order_id=rec.order_id, order_update_id=rec.update_id, cart_id=rec.cart_id,
                                ride_id=rec.ride_id, waypoints=tuple(rec.waypoints),
                                stops=tuple(Stop(**s) for s in rec.stops), max_speed_mps=5.5,
                                schedule_t0=rec.schedule_t0 if rec.schedule else None,
                                schedule=tuple(rec.schedule), speed_caps=self.controls.caps_of(rec.waypoints)))

    def _send_to_charge(self, now: float) -> None:
        """Send free carts below their battery reserve to the nearest free charger. A cart that cannot be routed
        there yet is retried after a back-off (2 s, doubling up to 60 s); the work stops with the tick's budget."""
        for cart in self.carts.values():
            st = cart.state
            if not (cart.online and st is not None and cart.task in (None, "park") and cart.xy is not None):
                continue
            if st.battery >= self.cfg.battery_reserve or st.mode == "fault" or (
                    st.order_status == "active" and cart.task is None):
                continue
            nxt, _backoff = self._charge_backoff.get(cart.cart_id, (0.0, CHARGE_BACKOFF_S[0]))
            if now < nxt or not self._budget():
                continue
            self._charge_cart(cart, now, f"battery {st.battery:.0%}")

    def _charge_cart(self, cart: Cart, now: float, why: str = "an operator asked") -> str | None:
        """Send a free cart to the nearest free charger it can reach; the charger's name, or None (no charger
        free, or no route there yet: tried again after a back-off of 2 s, doubling up to 60 s)."""
        _nxt, backoff = self._charge_backoff.get(cart.cart_id, (0.0, CHARGE_BACKOFF_S[0]))
        free = [c for c in self._chargers if c not in self._charger_use]
        if not free or cart.xy is None:
            return None
        start = self.planner.cell_of_xy(*cart.xy)
        cells = [self.planner.base.cell_of(c) for c in free]
        times = [self.planner.travel_times_to(c, [start])[0] for c in cells]
        best = int(np.argmin(times))
        if not math.isfinite(times[best]):
            return None
        try:
            self._send_order(cart, "charge", start, now, target=cells[best], charger=free[best])
        except RouteError as exc:
            self._charge_backoff[cart.cart_id] = (now + backoff, min(2 * backoff, CHARGE_BACKOFF_S[1]))
            self._count("charge_retries")
            log.info("cannot send %s to a charger yet (next try in %.0f s): %s", cart.cart_id, backoff, exc)
            return None
        self._charge_backoff.pop(cart.cart_id, None)
        self._charger_use[free[best]] = cart.cart_id
        self._count("charge_orders")
        self._notice(now, "info", f"{cart.cart_id} {why}: sent to {free[best]}")
        return free[best]

    # --- losses ---------------------------------------------------------------------------------------------
    def _handle_lost(self, cart: Cart, now: float, why: str = "went offline", faulted: bool = False) -> None:
        """A cart's job is taken back: it was lost (its token is gone for a loss window) or it reports a fault.

        Before the pickup the ride goes back to the queue, keeping its place: a lost cart suspends its order and
        boards nobody until the dispatcher confirms it (docs/protocol.md §8.6), and when it comes back its order
        is cancelled. With the rider aboard (or possibly boarding: lost within a few metres of the pickup) the
        ride is ``stranded`` and an incident opened; a rescue goes only after ``rescue_after_s`` (at once for a
        faulted cart), so that a cart that comes back with the rider keeps the ride.
        """
        if self.traffic is not None and cart.xy is not None:
            if faulted:
                self.traffic.stand(cart.cart_id, cart.xy, now)  # it cannot drive: an obstacle where it stands
                self.traffic.clear_way(cart.cart_id, cart.xy, now, f"{cart.cart_id} stands in its way")
            elif not self.traffic.is_lost(cart.cart_id):
                self.traffic.lost(cart, now)
        ride = self.rides.get(cart.ride_id) if cart.ride_id else None
        if cart.task != "ride" or ride is None or not ride.open or ride.cart_id != cart.cart_id:
            self._release_cart(cart.cart_id, now, cancel=False)
            return
        near_pickup = (ride.state in ("assigned", "to_pickup") and cart.xy is not None
                       and math.dist(cart.xy, self._pickup_xy(ride)) <= NEAR_PICKUP_M)
        if ride.state in ("assigned", "to_pickup") and not near_pickup:
            self._release_cart(cart.cart_id, now, cancel=False)
            self._requeue(ride, now, f"{cart.cart_id} {why} before the pickup")
            return
        if ride.state not in (*ABOARD, "assigned", "to_pickup"):
            self._release_cart(cart.cart_id, now, cancel=False)
            return
        xy = cart.xy or self._pickup_xy(ride)
        aboard = "with the rider aboard" if not near_pickup else "at the pickup, perhaps with the rider boarding"
        iid = self._next_id("next_incident", "inc-", width=4)
        wait = 0.0 if faulted else self.cfg.rescue_after_s
        inc = Incident(incident_id=iid, kind="stranded_rider", ts=now, cart_id=cart.cart_id, ride_id=ride.ride_id,
                       text=f"{cart.cart_id} {why} {aboard} of {ride.ride_id} at ({xy[0]:.0f}, {xy[1]:.0f}) m; "
                            + (f"the nearest free cart is sent there unless it is back within {wait:.0f} s" if wait
                               else "the nearest free cart is sent there"))
        self.incidents[iid] = inc
        self._out.append(Persist("incident", iid, inc.to_json()))
        self._count("incidents")
        self._notice(now, "error", inc.text)
        self._release_cart(cart.cart_id, now, cancel=False)
        ride.cart_id = None
        ride.incident_id = iid
        ride.rescue = True
        ride.stranded_cart = cart.cart_id
        ride.stranded_xy = (float(xy[0]), float(xy[1]))
        ride.rescue_xy = None
        ride.rescue_after_ts = now + wait
        self._match_at = min(self._match_at, ride.rescue_after_ts)
        self._transition(ride, "stranded", now, reason=f"{cart.cart_id} {why} {aboard}")

    def _requeue(self, ride: Ride, now: float, reason: str) -> None:
        """A ride not yet picked up goes back to the queue, keeping its place (its cart was taken off it)."""
        ride.cart_id = None
        ride.eta_s = None
        self._count("rides_requeued")
        self._transition(ride, "queued", now, reason=reason)

    def _resolve_incident(self, iid: str, now: float, text: str) -> None:
        inc = self.incidents.get(iid)
        if inc is None or inc.resolved:
            return
        inc.resolved = True
        inc.text = f"{inc.text} -- resolved: {text}"[:1000]
        self._out.append(Persist("incident", iid, inc.to_json()))
        self._notice(now, "info", f"incident {iid} resolved: {text}")

    def _open_incident(self, kind: str, now: float, text: str, cart_id=None, ride_id=None) -> str:
        iid = self._next_id("next_incident", "inc-", width=4)
        inc = Incident(incident_id=iid, kind=kind, ts=now, cart_id=cart_id, ride_id=ride_id, text=text[:1000])
        self.incidents[iid] = inc
        self._out.append(Persist("incident", iid, inc.to_json()))
        self._count("incidents")
        self._notice(now, "error", text)
        return iid

    # --- deadlines ------------------------------------------------------------------------------------------
    def _watch_rides(self, now: float) -> None:
        """Every state of a ride has a time limit the operator sees. Waiting in the queue: the ride fails after
        ``max_queue_s``. Assigned but the cart never takes the order, or on the way to the pickup and far behind
        plan: the ride goes to another cart (keeping its place in the queue). Boarding, on the way with the
        rider, or stranded far longer than planned: an incident (``ride_overdue``), resolved when the state
        changes."""
        for ride in list(self.open_rides.values()):
            since = ride.history[-1][1] if ride.history else ride.updated_ts
            if ride.overdue_incident and ride.overdue != ride.state:
                self._resolve_incident(ride.overdue_incident, now, f"{ride.ride_id} is {ride.state}")
                ride.overdue_incident = ride.overdue = None
            if ride.state == "queued":
                if self.sim(now - ride.queued_ts) > self.cfg.max_queue_s:
                    self._transition(ride, "failed", now, reason="no cart became available in time")
                continue
            rec = self.orders.get(ride.order_id) if ride.order_id else None
            cart = self.carts.get(ride.cart_id) if ride.cart_id else None
            if ride.state in ("assigned", "to_pickup") and cart is not None and rec is not None:
                late = None
                if not rec.acked and now - rec.sent_ts > self.cfg.ack_timeout_s and now - since > self.cfg.ack_timeout_s:
                    late = f"{cart.cart_id} has not taken its order for {now - since:.0f} s"
                elif rec.pickup_at_ts is not None and self.sim(now - rec.pickup_at_ts) > self.cfg.pickup_overdue_s:
                    late = (f"{cart.cart_id} is {self.sim(now - rec.pickup_at_ts):.0f} s late at the pickup "
                            "(blocked?)")
                if late:
                    self._count("rides_overdue")
                    self._notice(now, "warning", f"{ride.ride_id}: {late}; giving the ride to another cart")
                    self._release_cart(cart.cart_id, now, cancel=cart.online)
                    self._back_off((ride.ride_id, cart.cart_id), RouteError(late), now, 10 * self.cfg.retry_s)
                    self._requeue(ride, now, late)
                continue
            if ride.overdue == ride.state:
                continue
            limit = self.cfg.rescue_overdue_s if ride.state == "stranded" else self.cfg.aboard_overdue_s
            due = since
            if ride.state in ABOARD and rec is not None and rec.schedule and rec.schedule_t0 is not None:
                drop = next((s["index"] for s in rec.stops if s["action"] == "dropoff"), len(rec.schedule) - 1)
                due = max(since, rec.schedule_t0 + rec.schedule[min(drop, len(rec.schedule) - 1)] / self.cfg.speedup)
            if ride.state in (*ABOARD, "stranded") and self.sim(now - due) > limit:
                ride.overdue = ride.state
                self._count("rides_overdue")
                ride.overdue_incident = self._open_incident(
                    "ride_overdue", now, f"{ride.ride_id} has been {ride.state} for {self.sim(now - since):.0f} s, "
                    f"over {limit:.0f} s longer than planned ({ride.cart_id or ride.stranded_cart or 'no cart'}): "
                    "look at it", cart_id=ride.cart_id or ride.stranded_cart, ride_id=ride.ride_id)

    # --- clock ----------------------------------------------------------------------------------------------
    def tick(self, now: float) -> list:
        """Time passes: catch up after settling, handle losses whose window is over, resend orders the carts have
        not taken, watch the rides' deadlines, keep traffic, send low carts to charge, assign. The wall time of
        each part is added to the metrics ``tick_<part>_s``."""
        self.begin_work()
        clock = time.perf_counter()

        def spent(part: str) -> None:
            nonlocal clock
            t = time.perf_counter()
            self.metrics[f"tick_{part}_s"] = self.metrics.get(f"tick_{part}_s", 0.0) + (t - clock)
            clock = t

        if not self._settled and not self._settling(now):
            self._settled = True
            self._catching_up = sorted(c.cart_id for c in self.carts.values() if c.online and c.state is not None)
        if self._catching_up and not self._settling(now):
            self._catch_up(now)
        if not self._settling(now):
            for cid, since in list(self._pending_lost.items()):
                if now - since < self.cfg.loss_window_s:
                    continue  # wait a little: this may be the start of a mass loss
                del self._pending_lost[cid]
                cart = self.carts.get(cid)
                if cart is not None and not cart.online:
                    self._handle_lost(cart, now)
            for cart in self.carts.values():
                rec = self.orders.get(cart.order_id) if cart.order_id else None
                if rec is not None and not rec.acked and cart.online and now - rec.sent_ts >= self.cfg.retry_s:
                    self._resend(cart, rec, now)
                if not cart.online and cart.task is not None and cart.cart_id not in self._pending_lost:
                    self._handle_lost(cart, now)  # e.g. a cart of a journaled ride that never came back
            spent("losses_resends")
            self._watch_rides(now)
            spent("deadlines")
            if self.traffic is not None:
                self.traffic.tick(now, self._budget)
                spent("traffic")
            if not self._catching_up:
                self.controls.tick(now)
                spent("controls")
                self._send_to_charge(now)
                spent("charging")
                self._match_if_due(now)
                spent("matching")
        self.end_work()
        return self._take()

    def _catch_up(self, now: float) -> None:
        """The settle time is over: act on every cart's newest report (resends, cancels, confirmations, replans),
        all of them before any new job is given; spread over ticks by the work budget (at least one cart a tick),
        matching waits until the last one is done."""
        first = True
        while self._catching_up and (first or self._budget()):
            cart = self.carts.get(self._catching_up.pop(0))
            first = False
            if cart is not None and cart.online and cart.state is not None:
                self._act(cart, cart.state, now)
        self._match_due = True

    # --- recovery -------------------------------------------------------------------------------------------
    def _recover(self, rec: Recovered, now: float) -> None:
        self.meta.update(rec.meta)
        self.controls.load(self.meta.get("controls"), now)  # (restrictions in force before any route is planned)
        for ride in sorted(rec.rides, key=lambda r: r.created_ts):
            self.rides[ride.ride_id] = ride
            self.by_request[ride.request_id] = ride.ride_id
            if ride.open:
                self.open_rides[ride.ride_id] = ride
            else:
                self._finished.append(ride.ride_id)
        while len(self._finished) > MAX_FINISHED:
            self.rides.pop(self._finished.popleft(), None)
        for order in rec.orders:
            self.orders[order.order_id] = order
        for inc in rec.incidents:
            self.incidents[inc.incident_id] = inc
        for order in self.orders.values():
            if order.status != "active":
                continue
            ride = self.rides.get(order.ride_id) if order.ride_id else None
            if (order.kind == "ride" and ride is not None and ride.open and ride.order_id != order.order_id
                    and ride.cart_id == order.cart_id):
                ride.order_id = order.order_id  # a journal from before the ride kept its newest order's id
            if order.kind == "ride" and (ride is None or not ride.open or ride.order_id != order.order_id):
                continue
            cart = self._cart(order.cart_id)
            cart.task = order.kind
            cart.order_id = order.order_id
            cart.ride_id = order.ride_id
            order.acked = False
            order.sent_ts = now  # give the cart time to report before resending
            if order.charger:
                self._charger_use[order.charger] = order.cart_id
            if self.traffic is not None:
                # The traffic picture comes back before any cart is given a new route: recovered orders hold
                # their reservations (stopped-short ones their whole way), refined as the carts report.
                self.traffic.reserve_order(cart, order, now)
                if order.schedule and max(order.schedule) >= HOLD_S:
                    self.traffic.held[order.cart_id] = now
        for ride in list(self.open_rides.values()):
            if ride.state == "requested":
                self._transition(ride, "queued", now, reason="recovered after a dispatcher restart")
        open_rides = len(self.open_rides)
        self._notice(now, "info", f"recovered {open_rides} open rides and {len(self.carts)} busy carts from the journal")
