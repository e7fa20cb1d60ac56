"""The dispatcher's decisions, without any networking: events in, commands out.

:class:`Dispatcher` takes events (a ride request, a cancel, a query, a cart appearing or vanishing, a cart's
state or pose, a clock tick) and returns commands (:class:`Persist`, :class:`PublishOrder`,
:class:`PublishEvent`, :class:`Reply`). The edge must execute every Persist of a batch in one committed
transaction *before* it publishes or replies anything of that batch: a ride accepted is a ride journaled.

Time: ``now`` is unix seconds (wall clock). Driving times, ETAs, dwell and waiting ages are simulated seconds
(wall seconds x ``speedup``; the same on a real course). Positions are course metres; cells (row, col).
"""

from __future__ import annotations

import logging
import math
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
    HistoryItem,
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
from .errors import LocationError, RouteError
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
from .traffic import TURN_RADIUS_M, PullOffs, TrafficManager, blocked_grid, make_way_spots

log = logging.getLogger(__name__)

MAX_FINISHED = 20_000  # ended rides kept in memory (all stay in the journal)
MAX_FAILED_FITS = 3  # failed fits (each may try make-way and a detour) per window before matching pauses
FAILED_FITS_WINDOW_S = 0.5  # (wall)
MAX_MOVERS = 8  # idle carts asked to make way for one route before it is detoured instead
MAKE_WAY_PER_TICK = 2  # idle carts sent out of the way unprompted per tick (each may try 8 spots); the rest wait
HOLD_S = 1.0e6  # (sim) schedule time of a stop-short wait: it ends only when a replan releases the cart
STALL_NOTICE_S = 120.0  # (sim) a ride waiting this long for a clear route is reported to the operator
TURN_S_PER_RAD = 12.0 / math.pi  # half a circle of 2.4 m radius at 0.8 m/s (9.4 s), plus slowing and pulling away


def _turn_angle(heading: float, here, there) -> float | None:
    """How far (radians, 0..pi) a cart heading ``heading`` at ``here`` must turn to drive toward ``there``."""
    signed = _signed_turn(heading, here, there)
    return None if signed is None else abs(signed)


def _signed_turn(heading: float, here, there) -> float | None:
    """The turn (radians, -pi..pi, positive to the left) from ``heading`` toward ``there``; None if too close."""
    dx, dy = there[0] - here[0], there[1] - here[1]
    if math.hypot(dx, dy) < 0.5:
        return None
    return (math.atan2(dy, dx) - heading + math.pi) % (2 * math.pi) - math.pi


def _turn_centres(heading: float, here, turn: float) -> list[tuple[float, float]]:
    """Centres (course metres) of the circle a cart at ``here`` sweeps turning round at full lock: to the side it
    turns to, one turning radius off its heading; both sides when the target is nearly straight behind."""
    sides = [1.0, -1.0] if abs(turn) > math.radians(160) else [math.copysign(1.0, turn)]
    return [(float(here[0]) + TURN_RADIUS_M * math.cos(heading + side * math.pi / 2),
             float(here[1]) + TURN_RADIUS_M * math.sin(heading + side * math.pi / 2)) for side in sides]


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
    starve_after_s: float = 600.0  # (sim) a ride waiting this long is served before younger ones
    max_queue_s: float = 3600.0  # (sim) a ride waiting this long fails
    max_open_rides: int = 1000
    match_window: int = 24  # at most this many waiting rides are costed per matching round
    max_cancel_memory: int = 4096
    traffic: bool = True  # keep carts apart with space-time reservations (holds, detours, make-way)
    late_margin_s: float = 2.0  # (sim) a cart this far behind its schedule is replanned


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
        self.grid = planner.grid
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
        self.grace_until = 0.0
        self._losses: deque[tuple[float, str]] = deque()
        self._pending_lost: dict[str, float] = {}
        self._out: list = []
        self.notices: deque[tuple[float, str, str]] = deque(maxlen=500)  # (ts, level, text) for the operator
        self.notice_count = 0
        self._route_cache: dict[tuple, Any] = {}
        self._cancel_sent: dict[str, float] = {}
        self._chargers = [p.name for p in self.course.places_of_kind("charger")]
        self.traffic = TrafficManager(config.speedup, now, late_margin_s=config.late_margin_s) if config.traffic else None
        # Far enough off the paths that a cart turning round on a path (a sweep of 2 turning radii) passes clear.
        self._clear_m = self.traffic.separation + 1.5 + 2 * TURN_RADIUS_M if self.traffic else 0.0
        self._pull_offs = PullOffs(planner, self._clear_m) if self.traffic else None
        self.near_misses: deque[tuple[float, str, str, float, float, float]] = deque(maxlen=200)
        self._close_pairs: set[tuple[str, str]] = set()
        self._make_way_sent: dict[str, float] = {}
        self._moving: set[str] = set()
        self._held: dict[str, float] = {}  # cart -> when it was last told to stop short (or retried)
        self._held_since: dict[str, float] = {}  # cart -> when it was first stopped short (for the stall notice)
        self._last_eta: float | None = None
        self._stall_since: dict[str, float] = {}  # ride -> when fitting it into traffic first failed
        self._stall_told: set[str] = set()  # carts whose route is being fitted (never asked to make way meanwhile)
        self._fail_window: tuple[float, int] = (0.0, 0)  # (start, failed fits in it): see MAX_FAILED_FITS
        self._fit_backoff: dict[tuple[str, str], float] = {}  # (ride, cart) -> when a failed fit may be retried
        self._charger_use: dict[str, str] = {}
        if recovered:
            self._recover(recovered, now)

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
        if state == "queued":
            ride.queued_ts = now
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
        try:
            px, py, _ = resolve_location(self.course, self.grid, msg.pickup)
            dx, dy, _ = resolve_location(self.course, self.grid, msg.dropoff)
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
                            eta_s=ride.eta_s, queue_position=position)

    def cancel(self, msg: RideCancel, token, now: float, operator: bool = False) -> list:
        """A rider cancels their ride (``msg.secret`` must be the one it was requested with), or an operator
        (``operator``: the query came on the operators' key, which the site's access control reserves) any ride."""
        ride = self.rides.get(msg.ride_id)
        if ride is None:
            self._reject(token, "unknown_ride", f"no ride {msg.ride_id!r} on site {self.cfg.site}", ride_id=msg.ride_id)
            return self._take()
        if not operator and not ride.owned_by(msg.secret):
            self._count("cancels_refused")
            why = ("it was requested without a secret" if ride.secret_hash is None
                   else "the secret is missing or not the one it was requested with")
            self._reject(token, "not_cancellable", f"ride {ride.ride_id} can be cancelled only by its rider, with the "
                         f"secret it was requested with, or by an operator: {why}", ride_id=ride.ride_id)
            return self._take()
        if ride.state == "cancelled":
            self._reply(token, self._status(ride))
            return self._take()
        if ride.state not in CANCELLABLE:
            why = "the rider is aboard" if ride.state in (*ABOARD, "stranded") else f"it has {ride.state}"
            self._reject(token, "not_cancellable", f"ride {ride.ride_id} can no longer be cancelled: {why}",
                         ride_id=ride.ride_id)
            return self._take()
        if ride.cart_id is not None:
            self._release_cart(ride.cart_id, now, cancel=True)
        ride.cart_id = None
        self._transition(ride, "cancelled", now, reason=msg.reason or "cancelled by the rider")
        self._dispatch(now)
        self._reply(token, self._status(ride))
        return self._take()

    def ride_status(self, msg: RideStatusQuery, token, now: float) -> list:
        ride = self.rides.get(msg.ride_id)
        if ride is None:
            self._reject(token, "unknown_ride", f"no ride {msg.ride_id!r} on site {self.cfg.site}", ride_id=msg.ride_id)
        else:
            self._reply(token, self._status(ride))
        return self._take()

    def _status(self, ride: Ride) -> RideStatus:
        return RideStatus(ride_id=ride.ride_id, request_id=ride.request_id, state=ride.state, pickup=ride.pickup,
                          dropoff=ride.dropoff, passengers=ride.passengers, cart_id=ride.cart_id, eta_s=ride.eta_s,
                          created_ts=ride.created_ts, updated_ts=ride.updated_ts, reason=ride.reason,
                          history=tuple(HistoryItem(state=s, ts=t) for s, t in ride.history[-200:]))

    def fleet_status(self, msg: FleetStatusQuery, token, now: float) -> list:
        self._reply(token, self.fleet_snapshot(include_finished=msg.include_finished))
        return self._take()

    def fleet_snapshot(self, include_finished: bool = False) -> FleetStatus:
        carts = []
        for c in sorted(self.carts.values(), key=lambda c: c.cart_id):
            st, xy = c.state, c.xy
            carts.append(CartSummary(
                cart_id=c.cart_id, online=c.online, available=self._available(c),
                mode=st.mode if st else None, battery=st.battery if st else None,
                x=xy[0] if xy else None, y=xy[1] if xy else None,
                heading=(c.pose.heading if c.pose else st.heading if st else None),
                ride_id=c.ride_id, order_id=c.order_id, last_seen_ts=c.last_seen_ts or None,
                odometer_m=st.odometer_m if st else None))
        rides = list(self.rides.values()) if include_finished else list(self.open_rides.values())
        rides.sort(key=lambda r: r.created_ts)
        if include_finished:
            rides = rides[-2000:]
        summaries = tuple(RideSummary(ride_id=r.ride_id, state=r.state, cart_id=r.cart_id, pickup=r.pickup,
                                      dropoff=r.dropoff, eta_s=r.eta_s, created_ts=r.created_ts) for r in rides)
        incidents = tuple(IncidentMsg(incident_id=i.incident_id, kind=i.kind, cart_id=i.cart_id, ride_id=i.ride_id,
                                      ts=i.ts, text=i.text, resolved=i.resolved) for i in self.incidents.values())
        counters = dict(self.counters)
        counters["carts_online"] = sum(1 for c in self.carts.values() if c.online)
        counters["rides_waiting"] = sum(1 for r in self.open_rides.values() if r.state in ("queued", "stranded")
                                        and r.cart_id is None)
        metrics = dict(self.metrics)
        ms = self.planner.planning_ms
        if ms:
            metrics["planning_ms_p50"] = float(np.percentile(ms, 50))
            metrics["planning_ms_p95"] = float(np.percentile(ms, 95))
            metrics["planning_ms_max"] = float(np.max(ms))
        return FleetStatus(carts=tuple(carts), rides=summaries, incidents=incidents,
                           counters=tuple(sorted(counters.items())), metrics=tuple(sorted(metrics.items())))

    def bad_request(self, token, text: str, now: float) -> list:
        """A query whose payload is not a valid message of the right type."""
        self._count("bad_messages")
        self._reject(token, "bad_request", text)
        return self._take()

    # --- carts ----------------------------------------------------------------------------------------------
    def cart_online(self, cart_id: str, now: float) -> list:
        cart = self._cart(cart_id)
        if not cart.online:
            cart.online = True
            cart.online_since_ts = now
            cart.offline_since_ts = None
            self._pending_lost.pop(cart_id, None)
            self._notice(now, "info", f"{cart_id} is online")
        return self._take()

    def cart_offline(self, cart_id: str, now: float) -> list:
        cart = self.carts.get(cart_id)
        if cart is None or not cart.online:
            return self._take()
        online_before = sum(1 for c in self.carts.values() if c.online)
        cart.online = False
        cart.offline_since_ts = now
        self._notice(now, "warning", f"{cart_id} went offline")
        self._losses.append((now, cart_id))
        while self._losses and now - self._losses[0][0] > self.cfg.loss_window_s:
            self._losses.popleft()
        lost = len({c for _, c in self._losses})
        if lost >= 2 and lost >= self.cfg.mass_loss_fraction * online_before and now >= self.grace_until:
            self.grace_until = now + self.cfg.grace_s
            self._count("mass_losses")
            self._notice(now, "warning", f"{lost} carts lost within {self.cfg.loss_window_s:.0f} s: the network or "
                         f"router probably went away; waiting {self.cfg.grace_s:.0f} s before reassigning anything")
        self._pending_lost[cart_id] = now
        return self._take()

    def cart_state(self, st: CartState, now: float) -> list:
        cart = self.carts.get(st.cart_id)
        if cart is None or not cart.online:
            self._count("untrusted_reports")  # only a cart whose liveliness token exists is believed
            return self._take()
        cart.state = st
        cart.last_seen_ts = now
        if now < self.settle_until:
            # Just started: learn where every cart is, act once the settle time is over (riders' clients that
            # lost their router with the old dispatcher are back by then and see the events).
            return self._take()
        if (st.mode == "fault" or st.order_status == "failed") and cart.task is not None:
            # The cart cannot go on (flat battery, a failure it reports): its job is handled as if it were lost.
            self._notice(now, "error", f"{cart.cart_id} reports {st.mode}/{st.order_status}: taking its job back")
            self._count("carts_failed")
            self._handle_lost(cart, now, why=f"reported {st.mode if st.mode == 'fault' else 'a failed order'}")
            return self._take()
        self._track(cart, st, now)
        if self.traffic is not None and cart.task is None:
            self._reserve_idle(cart, now)
        if not self._settling(now):
            self._dispatch(now)
        return self._take()

    def cart_pose(self, pose: Pose, now: float) -> None:
        cart = self.carts.get(pose.cart_id)
        if cart is None or not cart.online:
            self._count("untrusted_reports")
            return
        cart.pose = pose
        cart.last_seen_ts = now

    def _settling(self, now: float) -> bool:
        return now < self.settle_until or now < self.grace_until

    def _track(self, cart: Cart, st: CartState, now: float) -> None:
        """Follow a cart's report: ride progress, order acknowledgement, stray orders."""
        rec = self.orders.get(cart.order_id) if cart.order_id else None
        if st.order_id is not None and (rec is None or st.order_id != rec.order_id):
            other = self.orders.get(st.order_id)
            if other is not None and self._resume_stranded(cart, other, st, now):
                return
            newer_pending = rec is not None and not rec.acked and now - rec.sent_ts < 2 * self.cfg.retry_s
            if st.order_status == "active" and other is not None and other.status == "revoked" and not newer_pending:
                # The cart drives an order that is no longer its job (revoked while it was away): stop it.
                self._cancel_cart_order(cart.cart_id, other, max(st.order_update_id or 0, other.update_id) + 1, now)
        if rec is None:
            return
        if st.order_id != rec.order_id or (st.order_update_id or 0) < rec.update_id:
            if now - rec.sent_ts >= self.cfg.retry_s:
                self._resend(cart, rec, now)
            return
        rec.acked = True
        if (self.traffic is not None and st.order_status == "active" and self.traffic.late(st.late_s)
                and st.mode == "driving" and now - rec.sent_ts > 2 * self.cfg.retry_s and cart.xy is not None):
            self._count("late_replans")
            self._replan_or_hold(cart, rec, now, f"running {st.late_s:.0f} s behind its schedule")
            return
        if rec.kind == "ride":
            self._ride_progress(cart, rec, st, now)
        elif rec.kind == "charge":
            if st.order_status == "completed":
                self._finish_order(cart, rec, now)
                self._notice(now, "info", f"{cart.cart_id} charged to {st.battery:.0%}")
        elif st.order_status in ("completed", "cancelled"):
            self._finish_order(cart, rec, now)

    def _ride_progress(self, cart: Cart, rec: OrderRecord, st: CartState, now: float) -> None:
        ride = self.rides.get(rec.ride_id)
        if ride is None or not ride.open:
            return
        # Stops of the whole ride done (pickup, then drop-off); timed holds ("wait" stops) do not count.
        done = rec.done_before + sum(1 for s in rec.stops[: st.stops_done] if s["action"] in ("pickup", "dropoff"))
        if st.order_status == "completed" or done >= 2:
            target = "completed"
        elif done >= 1:
            target = "to_dropoff"
        elif st.mode == "dwelling" and st.last_action == "pickup":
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
        was = ride.state
        self._advance(ride, target, now)
        if ride.state == "boarding" and was != "boarding" and ride.incident_id:
            self._resolve_incident(ride.incident_id, now, f"rider picked up by {cart.cart_id}")
        if ride.state == "completed":
            self._finish_order(cart, rec, now)

    def _finish_order(self, cart: Cart, rec: OrderRecord, now: float) -> None:
        rec.status = "done"
        self._persist_order(rec)
        if rec.charger:
            self._charger_use.pop(rec.charger, None)
        if cart.order_id == rec.order_id:
            cart.order_id = None
            cart.ride_id = None
            cart.task = None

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
        self._out.append(PublishOrder(cart.cart_id, self._order_message(rec)))

    def _resume_stranded(self, cart: Cart, other: OrderRecord, st: CartState, now: float) -> bool:
        """A cart that was lost with a rider aboard is back: if it still carries the rider, it finishes the ride."""
        ride = self.rides.get(other.ride_id) if other.ride_id else None
        if (ride is None or ride.state != "stranded" or ride.stranded_cart != cart.cart_id or cart.task is not None
                or st.mode == "fault" or st.order_update_id != other.update_id):
            return False
        done = other.done_before + sum(1 for s in other.stops[: st.stops_done] if s["action"] in ("pickup", "dropoff"))
        if done >= 2:
            outcome = "completed"
        elif st.order_status == "active" and done >= 1:
            outcome = "to_dropoff"
        else:
            return False
        if ride.cart_id is not None:
            self._release_cart(ride.cart_id, now, cancel=True)  # call the rescue off
        other.status = "active" if outcome == "to_dropoff" else "done"
        self._persist_order(other)
        ride.cart_id, ride.order_id = cart.cart_id, other.order_id
        ride.rescue, ride.stranded_cart = False, None
        if outcome == "to_dropoff":
            cart.task, cart.ride_id, cart.order_id = "ride", ride.ride_id, other.order_id
        self._transition(ride, outcome, now, reason=f"{cart.cart_id} came back with the rider")
        if ride.incident_id:
            self._resolve_incident(ride.incident_id, now, f"{cart.cart_id} came back online with the rider")
        return True

    def _cancel_cart_order(self, cart_id: str, rec: OrderRecord, update_id: int, now: float) -> None:
        last = self._cancel_sent.get(rec.order_id)
        if last is not None and now - last < self.cfg.retry_s:
            return
        self._cancel_sent[rec.order_id] = now
        self._count("orders_cancelled")
        self._notice(now, "info", f"{cart_id} still runs order {rec.order_id}, which is no longer its job: "
                     "cancelling it")
        rec.update_id = max(rec.update_id, update_id)
        self._persist_order(rec)
        self._out.append(PublishOrder(cart_id, self.stamp(Order(order_id=rec.order_id, order_update_id=rec.update_id,
                                                                 cart_id=cart_id, cancel=True))))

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
        self._held.pop(cart_id, None)
        if cancel and self.traffic is not None and cart.xy is not None:
            self.traffic.stand(cart_id, cart.xy, now)  # it brakes to a stop about here

    # --- availability and assignment ---------------------------------------------------------------------------
    def _available(self, cart: Cart) -> bool:
        st = cart.state
        if not cart.online or st is None or cart.task not in (None, "park") or st.mode == "fault":
            return False
        if st.battery < self.cfg.battery_reserve:
            return False
        # A cart still running an order we do not know (after a journal loss) is busy until it ends.
        return not (st.order_status == "active" and (st.order_id not in self.orders) and cart.task is None)

    def _waiting(self) -> list[Ride]:
        rides = [r for r in self.open_rides.values()
                 if (r.state == "queued" or (r.state == "stranded" and r.cart_id is None))]
        rides.sort(key=lambda r: (not r.rescue, r.queued_ts))
        return rides

    def _dispatch(self, now: float) -> None:
        if self._settling(now):
            return
        waiting = self._waiting()
        free = [c for c in self.carts.values() if self._available(c) and c.xy is not None]
        if waiting and free:
            window = waiting[: min(self.cfg.match_window, len(free) + 4)]
            cells = [self.planner.cell_of_xy(*c.xy) for c in free]
            times = np.vstack([self.planner.travel_times_to(self.planner.cell_of_xy(*r.pickup_xy), cells)
                               for r in window])
            ages = np.array([self.sim(now - r.queued_ts) for r in window])
            priority = np.array([r.rescue for r in window])
            if not 0.0 <= now - self._fail_window[0] < FAILED_FITS_WINDOW_S:  # (a clock stepped back resets it too)
                self._fail_window = (now, 0)
            for ri, ci in match(times, ages, self.cfg.starve_after_s, priority):
                key = (window[ri].ride_id, free[ci].cart_id)
                if self._fit_backoff.get(key, 0.0) > now:
                    continue
                if self._fail_window[1] >= MAX_FAILED_FITS and not window[ri].rescue:
                    continue  # bounded work: the others are tried once the window is over (a rescue always)
                try:
                    self._assign(window[ri], free[ci], cells[ci], now)
                except RouteError as exc:
                    self._fail_window = (self._fail_window[0], self._fail_window[1] + 1)
                    self._fit_backoff[key] = now + 2 * self.cfg.retry_s
                    if len(self._fit_backoff) > 4096:
                        self._fit_backoff = {k: v for k, v in self._fit_backoff.items() if v > now}
                    log.info("could not route %s to %s yet: %s", free[ci].cart_id, window[ri].ride_id, exc)
                    self._stalled(window[ri], str(exc), now)
        self._send_to_charge(now)

    def _stalled(self, ride: Ride, why: str, now: float) -> None:
        """A ride that no cart can be routed to clear of the traffic: tell the operator once it has lasted."""
        since = self._stall_since.setdefault(ride.ride_id, now)
        if self.sim(now - since) >= STALL_NOTICE_S and ride.ride_id not in self._stall_told:
            self._stall_told.add(ride.ride_id)
            self._count("traffic_stalls")
            self._notice(now, "warning", f"{ride.ride_id} has waited {self.sim(now - since):.0f} s for a route clear of "
                         f"the other carts ({why}); it keeps being retried until {self.cfg.max_queue_s:.0f} s")

    # --- routes and orders ---------------------------------------------------------------------------------
    def _leg(self, a, b, grid=None):
        """A route between two cells; legs between named places are cached (not on a modified grid)."""
        if grid is not None:
            return self.planner.plan(a, b, grid=grid)
        key = ("leg", a, b)
        leg = self._route_cache.get(key)
        if leg is None:
            leg = self.planner.plan(a, b)
            if len(self._route_cache) > 512:
                self._route_cache.clear()
            self._route_cache[key] = leg
        return leg

    def _leg_plan(self, kind: str, start: tuple[int, int], ride: Ride | None, target) -> list[tuple]:
        """The legs of an order as (from cell, to cell, stop action, dwell s): a ride goes to the pickup then the
        drop-off (or straight to the drop-off with the rider aboard) and, with traffic on, pulls off the path
        beside the drop-off; a charge or park order goes to ``target``."""
        if kind != "ride":
            action, dwell = ("charge", 60.0) if kind == "charge" else ("park", 0.0)
            return [(start, target, action, dwell)]
        dropoff = self.planner.cell_of_xy(*ride.dropoff_xy)
        if ride.state in ("boarding", "to_dropoff"):
            legs = [(start, dropoff, "dropoff", self.cfg.alighting_s)]
        else:
            pickup = self.planner.cell_of_xy(*ride.pickup_xy)
            legs = [(start, pickup, "pickup", self.cfg.boarding_s), (pickup, dropoff, "dropoff", self.cfg.alighting_s)]
        if self._pull_offs is not None:
            spot = self._pull_offs.near(dropoff)
            if spot is not None and spot != dropoff:
                legs.append((dropoff, spot, "park", 0.0))
        return legs

    def _build(self, kind: str, start: tuple[int, int], ride: Ride | None = None, target: tuple[int, int] | None = None,
               grid=None, redo: int | None = None, previous: dict | None = None) -> dict:
        """Waypoints and stops of an order from ``start`` (see :meth:`_leg_plan`). With ``previous`` and ``redo``
        only that leg is planned again (on ``grid``), the others are reused."""
        legs = self._leg_plan(kind, start, ride, target)
        routes = []
        for i, (a, b, action, _dwell) in enumerate(legs):
            if previous is not None and redo is not None and i != redo and i < len(previous["routes"]):
                routes.append(previous["routes"][i])
                continue
            try:
                routes.append(self.planner.plan(a, b, grid=grid) if (i == 0 or grid is not None) else self._leg(a, b))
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
                "routes": routes, "ends": ends}

    def _fit(self, cart: Cart, kind: str, start, now: float, ride: Ride | None = None, target=None) -> dict:
        """Build the order's route and fit it into the traffic (holds, or a detour, or idle carts made to move).
        Raises RouteError when no conflict-free route exists right now."""
        built = self._build(kind, start, ride, target)
        built["schedule"], built["t0"] = (), None
        if self.traffic is None:
            return built
        ignore = (ride.stranded_cart,) if ride is not None and ride.rescue and ride.stranded_cart else ()
        built["stops"] = self._with_turn(cart, built["wp"], built["stops"])
        plan = self.traffic.plan(cart.cart_id, built["wp"], built["stops"], now, ignore=ignore)
        if not plan.ok and kind != "park":  # a cart making way never asks others to make way (no ping-pong)
            movers = [m for m in self.traffic.standing_near_route(built["wp"], {cart.cart_id, *ignore})
                      if self._can_make_way(m) and m not in self._moving][:MAX_MOVERS]
            self._moving.add(cart.cart_id)
            try:
                for m in movers:
                    self._make_way(self.carts[m], built["wp"], now)
            finally:
                self._moving.discard(cart.cart_id)
            if movers:
                plan = self.traffic.plan(cart.cart_id, built["wp"], built["stops"], now, ignore=ignore)
        if not plan.ok and kind != "park":  # a cart making way tries another spot instead
            # Detour the leg where the conflict is: around carts standing for good, and off the route of the cart
            # in the way where there is room (alongside a path, on the rough).
            ends = [start] + ([target] if target else []) + (
                [self.planner.cell_of_xy(*ride.pickup_xy), self.planner.cell_of_xy(*ride.dropoff_xy)] if ride else [])
            blocker = self.traffic.table.get(plan.blocker) if plan.blocker else None
            corridors = [blocker.xy] if blocker is not None and len(blocker.xy) > 1 else []
            standing = self.traffic.standing_points(exclude={cart.cart_id, *ignore})
            j = plan.conflict_index if plan.conflict_index is not None else 0
            leg = next((i for i, e in enumerate(built["ends"]) if j <= e), len(built["ends"]) - 1)
            try:
                grid = blocked_grid(self.planner, standing, self.traffic.separation + 2.0, ends, corridors)
                built = self._build(kind, start, ride, target, grid=grid, redo=leg, previous=built)
                built["schedule"], built["t0"] = (), None
                built["stops"] = self._with_turn(cart, built["wp"], built["stops"])
                plan = self.traffic.plan(cart.cart_id, built["wp"], built["stops"], now, ignore=ignore)
                if plan.ok:
                    self._count("traffic_detours")
            except RouteError:
                pass
        if not plan.ok:
            self._count("traffic_unresolved")
            raise RouteError(f"no route for {cart.cart_id} clear of the other carts right now"
                             + (f" ({plan.blocker} is in the way)" if plan.blocker else ""))
        if plan.holds:
            self._count("traffic_holds", plan.holds)
        built["stops"], built["schedule"], built["t0"] = plan.stops, plan.schedule, plan.t0_wall
        built["delay_s"] = plan.delay_s
        if built.get("pickup_index") is not None:
            built["eta_s"] = plan.arrival[built["pickup_index"]] + (plan.t0_wall - now) * self.cfg.speedup
            built["pickup_at_ts"] = plan.t0_wall + plan.arrival[built["pickup_index"]] / self.cfg.speedup
        return built

    def _with_turn(self, cart: Cart, wp: np.ndarray, stops: list[dict]) -> list[dict]:
        """Allow in the timing for turning round: at the start when the cart faces away from its route, and at a
        stop where the route doubles back. At full lock and a crawl a U-turn takes about 10 simulated seconds.
        Modelled as "turn" dwells, which shape the schedule but are not sent to the cart as stops."""
        extra = []
        heading = cart.pose.heading if cart.pose else (cart.state.heading if cart.state else None)
        pts = np.asarray(wp, dtype=float)
        if heading is not None and len(pts) >= 2:
            turn = _signed_turn(heading, pts[0], pts[min(3, len(pts) - 1)])
            if turn is not None and abs(turn) > math.radians(45):
                extra.append({"index": 0, "action": "turn", "dwell_s": TURN_S_PER_RAD * abs(turn),
                              "centres": _turn_centres(heading, pts[0], turn)})
        for s in stops:
            i = int(s["index"])
            if 0 < i < len(pts) - 1:
                back, ahead = pts[max(i - 3, 0)], pts[min(i + 3, len(pts) - 1)]
                inbound = math.atan2(pts[i][1] - back[1], pts[i][0] - back[0])
                turn = _signed_turn(inbound, pts[i], ahead)
                if turn is not None and abs(turn) > math.radians(45):
                    extra.append({"index": i, "action": "turn", "dwell_s": TURN_S_PER_RAD * abs(turn),
                                  "centres": _turn_centres(inbound, pts[i], turn)})
        return [*extra, *stops] if extra else stops

    def _can_make_way(self, cart_id: str) -> bool:
        cart = self.carts.get(cart_id)
        st = cart.state if cart else None
        return bool(cart and cart.online and st and cart.task in (None, "park") and st.mode in ("idle", "charging")
                    and cart.xy is not None)

    def _make_way(self, cart: Cart, route: np.ndarray, now: float) -> bool:
        """Send an idle cart standing in the way of ``route`` to a nearby spot off it; False if it cannot go.
        Several spots are tried (those it can drive to without turning round first)."""
        avoid = self.traffic.standing_points(exclude=cart.cart_id)
        heading = cart.pose.heading if cart.pose else (cart.state.heading if cart.state else None)
        spots = make_way_spots(self.planner, cart.xy, route, avoid, self._clear_m, heading)
        self._moving.add(cart.cart_id)
        try:
            for spot in spots:
                try:
                    self._send_order(cart, "park", self.planner.cell_of_xy(*cart.xy), now, target=spot)
                    break
                except RouteError as exc:
                    log.info("%s cannot make way to cell %s: %s", cart.cart_id, spot, exc)
            else:
                return False
        finally:
            self._moving.discard(cart.cart_id)
        self._count("traffic_make_way")
        self._notice(now, "info", f"{cart.cart_id} moves out of the way of another cart's route")
        return True

    def _send_order(self, cart: Cart, kind: str, start, now: float, ride: Ride | None = None, target=None,
                    charger: str | None = None) -> OrderRecord:
        built = self._fit(cart, kind, start, now, ride, target)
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
        self._held.pop(cart.cart_id, None)  # a new order replaces a stop short
        self.orders[order_id] = rec
        cart.task, cart.order_id = kind, order_id
        cart.ride_id = ride.ride_id if ride else None
        self._persist_order(rec)
        self._out.append(PublishOrder(cart.cart_id, self._order_message(rec)))
        return rec

    def _apply_built(self, rec: OrderRecord, built: dict, cart: Cart, now: float) -> None:
        rec.waypoints = [(float(x), float(y)) for x, y in built["wp"]]
        rec.stops = built["stops"]
        rec.pickup_index = built["pickup_index"]
        rec.done_before = built["done_before"]
        rec.length_m = built["length_m"]
        rec.schedule = [float(v) for v in built["schedule"]]
        rec.schedule_t0 = built["t0"]
        rec.pickup_at_ts = built.get("pickup_at_ts")
        rec.sent_ts = now
        rec.acked = False
        rec.boot_id = cart.state.boot_id if cart.state else None

    def _assign(self, ride: Ride, cart: Cart, start: tuple[int, int], now: float) -> None:
        rec = self._send_order(cart, "ride", start, now, ride=ride)
        self._stall_since.pop(ride.ride_id, None)
        self._stall_told.discard(ride.ride_id)
        ride.cart_id, ride.order_id = cart.cart_id, rec.order_id
        ride.eta_s = self._last_eta
        self._count("assignments")
        self._transition(ride, "assigned", now, reason=f"{cart.cart_id}, {self.planner.remaining_m(rec.waypoints, 0, rec.pickup_index or 0):.0f} m away"
                         + (" (rescue)" if ride.rescue else ""))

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
        if goal is None:
            return False
        ride, target = goal
        try:
            built = self._fit(cart, rec.kind, self.planner.cell_of_xy(*cart.xy), now, ride, target)
        except RouteError as exc:
            log.info("cannot replan %s (%s): %s", rec.order_id, why, exc)
            return False
        self._apply_built(rec, built, cart, now)
        rec.update_id += 1
        self._persist_order(rec)
        if self._held.pop(cart.cart_id, None) is not None:
            self._notice(now, "info", f"{cart.cart_id} drives on: its way is clear again")
        self._count("orders_replanned")
        log.info("replanned %s for %s: %s", rec.order_id, cart.cart_id, why)
        self._out.append(PublishOrder(cart.cart_id, self._order_message(rec)))
        return True

    def _replan_or_hold(self, cart: Cart, rec: OrderRecord, now: float, why: str) -> bool:
        """Replan a cart whose way is no longer clear; if no clear route exists, stop it short (see :meth:`_hold`).
        False only if neither could be sent."""
        return self._replan(cart, rec, now, why) or self._hold(cart, rec, now, why)

    def _hold(self, cart: Cart, rec: OrderRecord, now: float, why: str) -> bool:
        """The last resort when no route clear of the other carts exists: an order update that keeps the route but
        stops the cart short, just past its braking distance, with a wait that has no end (the schedule releases
        it only in ~11 days). The whole way to the stopping point is reserved; the traffic tick tries to replan
        it every few seconds and the replan releases it. Carts whose routes pass the stopping point are replanned
        (or held) in turn. A cart never drives on into a cart that could not make way."""
        goal = self._goal_of(rec)
        if not (cart.online and cart.xy is not None and rec.status == "active") or goal is None:
            return False
        ride, target = goal
        try:
            built = self._build(rec.kind, self.planner.cell_of_xy(*cart.xy), ride, target)
        except RouteError as exc:
            log.info("cannot hold %s (%s): %s", rec.order_id, why, exc)
            return False
        wp = np.asarray(built["wp"], dtype=float)
        k = self._stop_short_index(cart, rec, wp, now)
        first_stop = min((int(st["index"]) for st in built["stops"]), default=len(wp))
        if first_stop <= k:  # a stop comes first: the cart stops there anyway, and waits just after it
            k = first_stop + 1
        if k >= len(wp) - 1:
            log.info("no stop short for %s (%s): its route ends within its braking distance", rec.order_id, why)
            return False
        stops = [*built["stops"], {"index": k, "action": "wait", "dwell_s": 0.0}]
        stops.sort(key=lambda st: (st["index"], st["action"] == "wait"))
        built["stops"] = stops
        built["schedule"] = tuple([0.0] * k + [HOLD_S] * (len(wp) - k))
        built["t0"] = now
        self._apply_built(rec, built, cart, now)
        rec.update_id += 1
        self._persist_order(rec)
        self.traffic.hold(cart.cart_id, wp[: k + 1], now)
        self._held[cart.cart_id] = now
        self._held_since.setdefault(cart.cart_id, now)
        self._count("traffic_hold_short")
        self._notice(now, "warning", f"{cart.cart_id} stops short and waits: no route clear of the other carts "
                     f"({why}); retried every {3 * self.cfg.retry_s:.0f} s")
        self._out.append(PublishOrder(cart.cart_id, self._order_message(rec)))
        self._clear_way(cart.cart_id, np.vstack([[cart.xy], wp[: k + 1]]), now, f"{cart.cart_id} waits in its way")
        return True

    def _stop_short_index(self, cart: Cart, rec: OrderRecord, wp: np.ndarray, now: float) -> int:
        """The waypoint of ``wp`` (a route from where the cart is) where a cart told to stop short can stop: past
        its braking distance and the way it covers before the update reaches it (the age of its pose, the
        delivery lead), but not past a timed wait its current order has ahead (a planned passing place)."""
        speed = cart.pose.speed if cart.pose else 0.0
        if speed <= 0.3 or len(wp) < 2:
            return 0  # standing: it waits where it is
        delay_s = self.sim(max(0.0, now - cart.last_seen_ts)) + self.traffic.start_lead_s * self.cfg.speedup
        ahead_m = speed * speed / (2.0 * self.traffic.limits.max_decel_mps2) + speed * delay_s + 1.0
        st = cart.state
        if st is not None and st.order_id == rec.order_id and rec.waypoints:
            here = min(st.waypoint_index, len(rec.waypoints) - 1)
            waits = [int(s["index"]) for s in rec.stops if s["action"] == "wait" and int(s["index"]) >= here]
            if waits:
                to_wait = math.dist(cart.xy, rec.waypoints[here]) + self.planner.remaining_m(rec.waypoints, here,
                                                                                              min(waits))
                ahead_m = min(ahead_m, to_wait)
        along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(wp, axis=0).T))]
        return int(min(max(np.searchsorted(along, ahead_m), 1), len(wp) - 1))

    def _clear_way(self, cart_id: str, xy, now: float, why: str) -> None:
        """Replan (or hold) the carts whose reserved routes pass the point(s) ``xy`` (course metres) where
        ``cart_id`` now stands or is held."""
        pts = np.asarray(xy, dtype=float).reshape(-1, 2)
        owners: list[str] = []
        for p in pts[::2] if len(pts) > 2 else pts:
            owners += [o for o in self.traffic.owners_near(p, now, exclude=cart_id) if o not in owners]
        for owner in owners:
            other = self.carts.get(owner)
            rec = self.orders.get(other.order_id) if other and other.order_id else None
            if (other is not None and other.online and other.xy is not None and rec is not None
                    and rec.status == "active" and owner not in self._held):
                self._replan_or_hold(other, rec, now, why)

    def _order_message(self, rec: OrderRecord) -> Order:
        return self.stamp(Order(order_id=rec.order_id, order_update_id=rec.update_id, cart_id=rec.cart_id,
                                ride_id=rec.ride_id, waypoints=tuple(rec.waypoints),
                                stops=tuple(Stop(**s) for s in rec.stops), max_speed_mps=5.5,
                                schedule_t0=rec.schedule_t0 if rec.schedule else None,
                                schedule=tuple(rec.schedule)))

    def _send_to_charge(self, now: float) -> None:
        for cart in self.carts.values():
            st = cart.state
            if not (cart.online and st is not None and cart.task in (None, "park") and cart.xy is not None):
                continue
            if st.battery >= self.cfg.battery_reserve or st.mode == "fault" or (
                    st.order_status == "active" and cart.task is None):
                continue
            free = [c for c in self._chargers if c not in self._charger_use]
            if not free:
                continue
            start = self.planner.cell_of_xy(*cart.xy)
            cells = [self.grid.cell_of(c) for c in free]
            times = [self.planner.travel_times_to(c, [start])[0] for c in cells]
            best = int(np.argmin(times))
            if not math.isfinite(times[best]):
                continue
            try:
                self._send_order(cart, "charge", start, now, target=cells[best], charger=free[best])
            except RouteError as exc:
                log.info("cannot send %s to a charger yet: %s", cart.cart_id, exc)
                continue
            self._charger_use[free[best]] = cart.cart_id
            self._count("charge_orders")
            self._notice(now, "info", f"{cart.cart_id} battery {st.battery:.0%}: sent to {free[best]}")

    # --- losses ---------------------------------------------------------------------------------------------
    def _handle_lost(self, cart: Cart, now: float, why: str = "went offline") -> None:
        if self.traffic is not None and cart.xy is not None:
            # A vanished cart is an obstacle where it was last seen; routes passing it are planned around it.
            self.traffic.stand(cart.cart_id, cart.xy, now)
            self._clear_way(cart.cart_id, cart.xy, now, f"{cart.cart_id} stands in its way")
        ride = self.rides.get(cart.ride_id) if cart.ride_id else None
        if cart.task == "charge":
            self._release_cart(cart.cart_id, now, cancel=False)
            return
        if ride is None or not ride.open:
            self._release_cart(cart.cart_id, now, cancel=False)
            return
        if ride.state in ("assigned", "to_pickup"):
            self._release_cart(cart.cart_id, now, cancel=False)
            ride.cart_id = None
            ride.eta_s = None
            self._count("rides_requeued")
            self._transition(ride, "queued", now, reason=f"{cart.cart_id} {why} before the pickup")
        elif ride.state in ABOARD:
            xy = cart.xy or ride.pickup_xy
            iid = self._next_id("next_incident", "inc-", width=4)
            inc = Incident(incident_id=iid, kind="stranded_rider", ts=now, cart_id=cart.cart_id, ride_id=ride.ride_id,
                           text=f"{cart.cart_id} {why} with the rider of {ride.ride_id} aboard at "
                                f"({xy[0]:.0f}, {xy[1]:.0f}) m; the nearest free cart is sent there")
            self.incidents[iid] = inc
            self._out.append(Persist("incident", iid, inc.to_json()))
            self._count("incidents")
            self._notice(now, "error", inc.text)
            self._release_cart(cart.cart_id, now, cancel=False)
            ride.cart_id = None
            ride.incident_id = iid
            ride.rescue = True
            ride.stranded_cart = cart.cart_id
            ride.pickup_xy = (float(xy[0]), float(xy[1]))  # the rescue picks the rider up there
            ride.queued_ts = now
            self._transition(ride, "stranded", now, reason=f"{cart.cart_id} {why} with the rider aboard")
        else:
            self._release_cart(cart.cart_id, now, cancel=False)

    def _resolve_incident(self, iid: str, now: float, text: str) -> None:
        inc = self.incidents.get(iid)
        if inc is None or inc.resolved:
            return
        inc.resolved = True
        inc.text = f"{inc.text} -- resolved: {text}"[:1000]
        self._out.append(Persist("incident", iid, inc.to_json()))
        self._notice(now, "info", f"incident {iid} resolved: {text}")

    # --- clock ----------------------------------------------------------------------------------------------
    def tick(self, now: float) -> list:
        """Time passes: handle losses whose grace is over, resend unacknowledged orders, fail stale rides, assign."""
        if not self._settled and now >= self.settle_until:
            self._settled = True
            for cart in self.carts.values():  # catch up with what the carts reported while settling
                if cart.online and cart.state is not None:
                    produced = self.cart_state(cart.state, now)  # takes (and returns) what was pending too
                    self._out.extend(produced)
        if now >= self.grace_until:
            for cid, since in list(self._pending_lost.items()):
                if now - since < self.cfg.loss_window_s:
                    continue  # wait a little: this may be the start of a mass loss
                del self._pending_lost[cid]
                cart = self.carts.get(cid)
                if cart is not None and not cart.online:
                    self._handle_lost(cart, now)
        if not self._settling(now):
            for cart in self.carts.values():
                rec = self.orders.get(cart.order_id) if cart.order_id else None
                if rec is not None and not rec.acked and cart.online and now - rec.sent_ts >= self.cfg.retry_s:
                    self._resend(cart, rec, now)
                if not cart.online and cart.task is not None and cart.cart_id not in self._pending_lost:
                    self._handle_lost(cart, now)  # e.g. a cart of a journaled ride that never came back
            for ride in list(self.open_rides.values()):
                if ride.state == "queued" and self.sim(now - ride.queued_ts) > self.cfg.max_queue_s:
                    self._transition(ride, "failed", now, reason="no cart became available in time")
        if self.traffic is not None:
            self._traffic_tick(now)
        self._dispatch(now)
        return self._take()

    def _reserve_idle(self, cart: Cart, now: float) -> None:
        """An idle cart holds the spot it stands on (refreshed when it has moved). A cart still finishing an order
        (pulling off after a drop-off) keeps the reservation of that order's route."""
        if cart.xy is None or (cart.state is not None and cart.state.order_status == "active"):
            return
        traj = self.traffic.table.get(cart.cart_id)
        x, y = cart.xy
        if traj is None or len(traj.xy) != 1 or math.hypot(traj.xy[0, 0] - x, traj.xy[0, 1] - y) > 0.5:
            self.traffic.stand(cart.cart_id, cart.xy, now)

    def _traffic_tick(self, now: float) -> None:
        """Keep the reservations of idle carts where they stand, and watch for carts coming too close."""
        online = [c for c in self.carts.values() if c.online and c.xy is not None]
        budget = MAKE_WAY_PER_TICK
        for cart in online:
            if cart.task is None:
                self._reserve_idle(cart, now)
                last = self._make_way_sent.get(cart.cart_id, -1e18)
                if (now - last > 3 * self.cfg.retry_s and self._can_make_way(cart.cart_id)
                        and budget > 0  # the rest wait for the next tick
                        and self.traffic.needed_elsewhere(cart.cart_id, cart.xy, now)):
                    budget -= 1
                    self._make_way_sent[cart.cart_id] = now
                    needers = self.traffic.owners_near(cart.xy, now, exclude=cart.cart_id)
                    route = np.vstack([self.traffic.table.get(o).xy for o in needers])
                    if not self._make_way(cart, route, now):
                        # It cannot move: the carts that need its spot plan around it instead.
                        for owner in needers:
                            other = self.carts.get(owner)
                            rec = self.orders.get(other.order_id) if other and other.order_id else None
                            if (other and other.online and other.xy and rec is not None and rec.status == "active"
                                    and owner not in self._held):
                                self._replan_or_hold(other, rec, now, f"{cart.cart_id} cannot leave its spot")
        for cid, since in list(self._held.items()):
            cart = self.carts.get(cid)
            rec = self.orders.get(cart.order_id) if cart and cart.order_id else None
            if cart is None or rec is None or rec.status != "active":
                self._held.pop(cid, None)
                continue
            traj = self.traffic.table.get(cid)
            if (cart.online and cart.pose is not None and cart.pose.speed < 0.05 and traj is not None
                    and len(traj.xy) > 0 and math.dist(traj.xy[-1], cart.xy) > 0.3
                    and cart.state is not None and cart.state.mode == "waiting"):
                # It has stopped at its wait (not at a pickup on the way): reserve where it really stands.
                self.traffic.hold(cid, np.array([cart.xy]), now)
            if cart.online and cart.xy is not None and now - since >= 3 * self.cfg.retry_s:
                self._held[cid] = now
                if (not self._replan(cart, rec, now, "retrying after a stop short") and cid in self._held_since
                        and self.sim(now - self._held_since[cid]) > STALL_NOTICE_S):
                    del self._held_since[cid]  # told once per stop short
                    self._count("traffic_stalls")
                    self._notice(now, "error", f"{cid} has waited stopped short for over {STALL_NOTICE_S:.0f} s: "
                                 "its way is blocked (a cart that cannot move, or a lane with no way round); "
                                 "clear the way or drive it out by hand")
        for cid in [c for c in self._held_since if c not in self._held]:
            del self._held_since[cid]
        if len(online) < 2:
            return
        xy = np.array([c.xy for c in online])
        d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
        limit = self.traffic.separation - 1.0  # centre distance at which two cart bodies are 1 m apart... minus slack
        close = set()
        for i, j in zip(*np.nonzero(np.triu(d < limit, 1)), strict=True):
            pair = (online[i].cart_id, online[j].cart_id)
            close.add(pair)
            if pair not in self._close_pairs:
                self._count("near_misses")
                mx, my = (xy[i] + xy[j]) / 2
                self.near_misses.append((now, pair[0], pair[1], float(d[i, j]), float(mx), float(my)))
                self._notice(now, "warning", f"near miss: {pair[0]} and {pair[1]} {d[i, j]:.1f} m apart "
                             f"at ({mx:.0f}, {my:.0f}) m")
        self._close_pairs = close

    # --- recovery -------------------------------------------------------------------------------------------
    def _recover(self, rec: Recovered, now: float) -> None:
        self.meta.update(rec.meta)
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
            if order.schedule and max(order.schedule) >= HOLD_S:  # stopped short when the journal was written
                self._held[order.cart_id] = now
                self._held_since[order.cart_id] = now
        for ride in list(self.open_rides.values()):
            if ride.state == "requested":
                self._transition(ride, "queued", now, reason="recovered after a dispatcher restart")
        open_rides = len(self.open_rides)
        self._notice(now, "info", f"recovered {open_rides} open rides and {len(self.carts)} busy carts from the journal")
