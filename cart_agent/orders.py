"""Order handling on the cart: which order to drive, how far it has got, and what to report.

The rules follow VDA 5050 in spirit (``docs/protocol.md`` has them in full):
- a new ``order_id`` replaces the current order (whatever its state);
- the same ``order_id`` with a higher ``order_update_id`` replaces the rest of the route: the cart drives the new
  waypoints from the point nearest to it, and the new stops; ``stops_done`` then counts the stops of the new
  update (from 0). An update that arrives while the cart dwells at a stop takes effect when that stop ends;
- an update whose id is lower than the current one is *stale*, one equal to it is a *repeat*: both are ignored
  and reported as warnings in the cart's errors (a repeat of the current order is normal after a dispatcher
  restart and is reported at level warning with code ``repeated_order_update``);
- ``cancel=true`` with a higher update id stops the cart (within its braking limit) and ends the order as
  cancelled; a cancel for an order the cart does not run is reported and ignored;
- an order for another cart is rejected.
A cart *suspends* its order (:meth:`OrderExecutor.suspend`) when it is cut off from the site (no router) or its agent
was frozen longer than a lease: it brakes, finishes a stop already in progress, starts nothing new, and waits
until an update of the order, a new order or a cancel arrives (an update is the dispatcher's confirmation that
the order is still the cart's job: a cart never boards a rider, or drives on, on an order the dispatcher may have
given to another cart while it could not hear it).
An order is driven as legs: from the start to the first stop, from stop to stop, and on to the last waypoint.
Each leg is handed to the vehicle with the order's ``speed_caps`` that touch it, re-indexed to the leg's points
(an update's legs start at the waypoint nearest the cart, so its caps shift with them); the vehicle combines them
with the schedule's speed limit (the lower holds). At a stop the cart dwells ``dwell_s`` seconds (a ``charge`` stop charges until the battery reaches
``charge_target``, at least ``dwell_s``). With no order the cart stands still: it never drives without one.

Time here is simulated seconds (``now`` arguments); the agent converts wall time with its speed-up.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from schemas import ErrorItem, Order

from .vehicle import Vehicle

log = logging.getLogger(__name__)

ERROR_TTL_S = 60.0
FINISHED_MEMORY = 512
HOLD_HERE_S = 3600.0  # (sim) a waypoint due later than this (and without a stop) means: stop before it and wait
BRAKE_MPS2 = 1.5  # braking used to stop before such a waypoint (the reference cart's limit)


@dataclass(frozen=True)
class Leg:
    """Drive waypoints[start..end] (inclusive, indices into the order's waypoints); then do ``stop`` if any."""

    start: int
    end: int
    stop: int | None  # index into the order's stops


def leg_caps(caps, start: int, end: int) -> tuple[tuple[int, int, float], ...]:
    """An order's speed caps ``(first, last, max_mps)`` (order waypoint indices) that touch the leg over
    waypoints ``start..end``, cut to it and counted from ``start`` (indices into the points the vehicle follows)."""
    return tuple((max(first, start) - start, min(last, end) - start, mps)
                 for first, last, mps in caps if last >= start and first <= end)


class OrderExecutor:
    """The cart's order state machine. Drive it with :meth:`receive` (an Order arrived) and :meth:`step`."""

    def __init__(self, cart_id: str, vehicle: Vehicle, charge_target: float = 0.95):
        self.cart_id = cart_id
        self.vehicle = vehicle
        self.charge_target = charge_target
        self.order: Order | None = None  # the route being (or last) driven
        self.update_id: int | None = None  # the highest update id applied to it (a cancel included)
        self.status = "none"
        self.stops_done = 0
        self.last_action: str | None = None
        self.legs: list[Leg] = []
        self.leg_index = 0
        self.dwell_until: float | None = None
        self.dwell_started: float | None = None
        self.pending: Order | None = None  # an update that arrived during a stop, applied when the stop ends
        self.pending_origin: float | None = None
        self.sched_origin: float | None = None  # executor time of the current order's schedule time 0
        self.late_s = 0.0  # how far behind its schedule the cart passed its last waypoint (s; < 0 = early)
        self._passed = -1
        self.suspended: str | None = None  # why the order is held until the dispatcher sends an update
        self.aboard: str | None = None  # the ride whose rider is in the cart (boarded at a pickup, until set down)
        self._finished: OrderedDict[str, int] = OrderedDict()  # order_id -> last update id, for ended orders
        self._errors: dict[str, tuple[ErrorItem, float]] = {}
        self._dirty = True

    # --- inputs ---------------------------------------------------------------------------------------------
    def receive(self, order: Order, now: float, sched_origin: float | None = None) -> str:
        """Apply an order; returns what happened: new, update, cancelled, stale, repeat, wrong_cart, unknown_cancel.

        ``sched_origin`` is the executor time (simulated seconds) of the order's schedule time 0, when it has a
        schedule: waypoint i must not be passed before ``sched_origin + order.schedule[i]``.
        """
        if order.cart_id != self.cart_id:
            self._error("wrong_cart", "warning", f"order {order.order_id} is for {order.cart_id}, not {self.cart_id}", now)
            return "wrong_cart"
        current = self.order
        if current is not None and order.order_id == current.order_id:
            last = self.pending.order_update_id if self.pending is not None else self.update_id
        else:
            last = self._finished.get(order.order_id)
        if last is not None:
            if order.order_update_id < last:
                self._error("stale_order_update", "warning",
                            f"order {order.order_id} update {order.order_update_id} is older than {last}; ignored", now)
                return "stale"
            if order.order_update_id == last:
                self._error("repeated_order_update", "warning",
                            f"order {order.order_id} update {order.order_update_id} already received; ignored", now)
                return "repeat"
        if order.cancel:
            if current is None or order.order_id != current.order_id:
                self._error("unknown_order_cancel", "warning", f"cancel for order {order.order_id}, which this cart "
                            "is not running; ignored", now)
                self._remember(order.order_id, order.order_update_id)
                return "unknown_cancel"
            self.update_id = order.order_update_id
            if self.status != "active":  # already ended: nothing to stop
                self._remember(order.order_id, order.order_update_id)
                self._dirty = True
                return "cancelled"
            self.vehicle.hold()
            self.vehicle.set_charging(False)
            self.dwell_until = None
            self.pending = None
            self._end("cancelled")
            log.info("order %s cancelled (update %d)", order.order_id, order.order_update_id)
            return "cancelled"
        is_update = (current is not None and order.order_id == current.order_id) or order.order_id in self._finished
        self._finished.pop(order.order_id, None)
        if not is_update:
            self._errors.pop("stale_order_update", None)
            self._errors.pop("repeated_order_update", None)
        if is_update and self.status == "active" and self.dwell_until is not None and not self._at_wait():
            # Finish the stop in progress (riders are boarding); the update takes effect when the dwell ends
            # (a wait is no such stop: the update replaces it at once, which is how a held cart is released).
            # Until then the cart keeps reporting the update it is executing (and its stops_done).
            self.pending = order
            self.pending_origin = sched_origin
            self._dirty = True
            log.info("order %s update %d: applied after the current stop", order.order_id, order.order_update_id)
            return "update"
        self._apply(order, is_update, sched_origin)
        return "update" if is_update else "new"

    def suspend(self, why: str, text: str, now: float) -> None:
        """Hold the active order at a standstill until the dispatcher sends an update, a new order or a cancel:
        brake now, finish a stop in progress (a rider boarding gets in), start no leg and no stop. ``why`` is
        ``cut_off`` or ``frozen``; ``text`` goes into the ``suspended`` error the cart reports."""
        if self.status != "active" or self.suspended is not None:
            return
        self.suspended = why
        if self.dwell_until is None:
            self.vehicle.hold()
        self._error("suspended", "urgent", text, now, ttl=1.0e9)
        log.warning("order %s suspended (%s): waiting for the dispatcher", self.order.order_id, why)

    def _at_wait(self) -> bool:
        leg = self.legs[self.leg_index] if self.order is not None and self.leg_index < len(self.legs) else None
        return leg is not None and leg.stop is not None and self.order.stops[leg.stop].action == "wait"

    def _apply(self, order: Order, is_update: bool, sched_origin: float | None = None) -> None:
        """Start driving ``order``: from its first waypoint if new, from the point nearest the cart if an update.
        ``stops_done`` counts the stops of this order update, so it restarts at 0."""
        old = self.order
        if old is not None and old.order_id != order.order_id and self.update_id is not None:
            self._remember(old.order_id, self.update_id)  # replaced: a late copy of it must not start again
        self.order = order
        self.update_id = order.order_update_id
        self.status = "active"
        self.stops_done = 0
        self.pending = None
        if self.suspended is not None:
            self.suspended = None
            self._errors.pop("suspended", None)
        self.sched_origin = sched_origin if order.schedule else None
        self.late_s = 0.0
        self._passed = -1
        if not is_update:
            self.last_action = None
        self.dwell_until = None
        self.legs = self._plan_legs(order, start=self._nearest_index(order) if is_update else 0)
        self.leg_index = 0
        self._start_leg()
        self._dirty = True
        log.info("order %s update %d %s: %d waypoints, %d stops", order.order_id, order.order_update_id,
                 "applied as update" if is_update else "accepted", len(order.waypoints), len(order.stops))

    def _nearest_index(self, order: Order) -> int:
        """The waypoint where the cart joins an update: the one nearest to it, up to the update's first pickup or
        drop-off. A route that doubles back (to a pickup and back along the same path) passes the cart twice, and
        the way back may be nearer: joining there would skip the pickup and leave the rider behind."""
        pts = np.asarray(order.waypoints)
        first = next((st.index for st in order.stops if st.action in ("pickup", "dropoff")), len(pts) - 1)
        pts = pts[: first + 1]
        p = self.vehicle.pose()
        return int(np.argmin(np.hypot(pts[:, 0] - p.x, pts[:, 1] - p.y)))

    @staticmethod
    def _plan_legs(order: Order, start: int = 0) -> list[Leg]:
        legs = []
        cur = start
        last = len(order.waypoints) - 1
        for i, stop in enumerate(order.stops):
            if stop.index < start:
                continue  # behind the point the cart joins the route at
            legs.append(Leg(cur, stop.index, i))
            cur = stop.index
        if cur < last or not legs:
            legs.append(Leg(cur, last, None))
        return legs

    def _start_leg(self) -> None:
        leg = self.legs[self.leg_index]
        pts = np.asarray(self.order.waypoints[leg.start : leg.end + 1], dtype=float)
        self.vehicle.follow(pts, self.order.max_speed_mps, leg_caps(self.order.speed_caps, leg.start, leg.end))

    # --- time -----------------------------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """Advance the order by what the vehicle has done; call after every vehicle update."""
        for code in [c for c, (_e, until) in self._errors.items() if until < now]:
            del self._errors[code]
            self._dirty = True
        if self.status != "active":
            return
        order = self.order
        if self.dwell_until is not None:
            stop = order.stops[self.legs[self.leg_index].stop] if self.legs[self.leg_index].stop is not None else None
            charging_more = stop is not None and stop.action == "charge" and self.vehicle.battery < self.charge_target
            if now < self.dwell_until or charging_more:
                return
            self.dwell_until = None
            self.vehicle.set_charging(False)
            done = self.order.stops[self.legs[self.leg_index].stop]
            self._note_passed(done.index, now)  # lateness on leaving
            if done.action == "dropoff" and self.aboard == self.order.ride_id:
                self.aboard = None  # set down
            self.stops_done += 1
            self._dirty = True
            if self.pending is not None:
                self._apply(self.pending, True, self.pending_origin)
            elif self.suspended is None:
                self._next_leg()
            else:
                self.vehicle.hold()  # the stop is done; the cart stays until the dispatcher confirms its order
            return
        if self.suspended is not None:
            return  # held: no motion and no new stop until an update comes
        if not self.vehicle.arrived:
            self._keep_schedule(now)
            return
        self.vehicle.set_speed_limit(None)
        leg = self.legs[self.leg_index]
        if leg.stop is None:
            self._next_leg()
            return
        stop = order.stops[leg.stop]
        if stop.action != "wait":
            self.last_action = stop.action
        if stop.action == "pickup" and order.ride_id:
            self.aboard = order.ride_id  # the rider gets in during the dwell
        self.dwell_started = now
        self.dwell_until = now + stop.dwell_s
        if self.sched_origin is not None and stop.index < len(order.schedule):
            # A timed hold (or any stop) lasts at least until the schedule lets the cart pass this waypoint.
            self.dwell_until = max(self.dwell_until, self.sched_origin + order.schedule[stop.index])
        if stop.action == "charge":
            self.vehicle.set_charging(True)
        self._dirty = True
        log.info("order %s: at %s stop (waypoint %d), dwelling %.0f s", order.order_id, stop.action, stop.index,
                 stop.dwell_s)

    def _note_passed(self, index: int, now: float) -> None:
        if self.sched_origin is not None and index > self._passed and index < len(self.order.schedule):
            self._passed = index
            self.late_s = now - (self.sched_origin + self.order.schedule[index])

    def _keep_schedule(self, now: float) -> None:
        """Not ahead of schedule: cap the speed so the next waypoint is not reached before its time."""
        order = self.order
        if self.sched_origin is None:
            return
        j = self.waypoint_index
        if 0 < j <= len(order.waypoints):
            self._note_passed(j - 1, now)
        if j >= len(order.waypoints):
            self.vehicle.set_speed_limit(None)
            return
        due = self.sched_origin + order.schedule[j]
        p = self.vehicle.pose()
        dist = float(np.hypot(order.waypoints[j][0] - p.x, order.waypoints[j][1] - p.y))
        spare = due - now
        hold_m = self._distance_to_hold(j, p, now)
        if hold_m is not None:
            # A waypoint ahead that is not due for hours and has no stop: the dispatcher holds the cart there
            # (a stop short, whose wait the cart may already have passed when the update came). Brake so as to
            # stop a metre before it rather than creep on.
            self.vehicle.set_speed_limit(float(np.sqrt(2.0 * BRAKE_MPS2 * max(hold_m - 1.0, 0.0))))
        elif spare > 0.2 and dist / max(p.speed, 0.1) < spare:
            self.vehicle.set_speed_limit(max(0.5, dist / spare))
        else:
            self.vehicle.set_speed_limit(None)

    def _distance_to_hold(self, j: int, p, now: float) -> float | None:
        """Metres to the first waypoint from ``j`` on, within braking distance (plus 5 m), due more than
        HOLD_HERE_S from now and not the end of the current leg's stop; None if there is none."""
        order = self.order
        leg = self.legs[self.leg_index]
        reach = p.speed * p.speed / (2.0 * BRAKE_MPS2) + 5.0
        d = 0.0
        prev = (p.x, p.y)
        for m in range(j, len(order.waypoints)):
            w = order.waypoints[m]
            d += float(np.hypot(w[0] - prev[0], w[1] - prev[1]))
            prev = w
            if d > reach:
                return None
            if leg.stop is not None and m >= leg.end:
                return None  # the leg ends at a stop: the cart stops there (a wait lasts until its time)
            if self.sched_origin + order.schedule[m] - now > HOLD_HERE_S:
                return d
        return None

    def _next_leg(self) -> None:
        self.leg_index += 1
        if self.leg_index >= len(self.legs):
            self._end("completed")
            log.info("order %s completed", self.order.order_id)
            return
        self._start_leg()

    def _end(self, status: str) -> None:
        self.status = status
        if self.suspended is not None:
            self.suspended = None
            self._errors.pop("suspended", None)
        self._remember(self.order.order_id, self.update_id)
        self._dirty = True

    def _remember(self, order_id: str, update_id: int) -> None:
        self._finished[order_id] = update_id
        self._finished.move_to_end(order_id)
        while len(self._finished) > FINISHED_MEMORY:
            self._finished.popitem(last=False)

    def _error(self, code: str, level: str, text: str, now: float, ttl: float = ERROR_TTL_S) -> None:
        log.warning("%s: %s", code, text)
        self._errors[code] = (ErrorItem(code=code, level=level, text=text[:500]), now + ttl)
        self._dirty = True

    def report_error(self, code: str, level: str, text: str, now: float) -> None:
        """Record a problem found outside the order logic (e.g. a malformed payload) for the next CartState."""
        self._error(code, level, text, now)

    # --- outputs --------------------------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        v = self.vehicle
        if v.battery <= 0.0:
            return "fault"
        if self.status == "active":
            if self.dwell_until is not None:
                leg = self.legs[self.leg_index]
                if leg.stop is not None and self.order.stops[leg.stop].action == "wait":
                    return "waiting"
                return "charging" if v.charging else "dwelling"
            if self.suspended is not None and v.pose().speed <= 1e-3:
                return "waiting"
            return "driving"
        if v.pose().speed > 1e-3:
            return "driving"  # braking after a cancel
        return "charging" if v.charging else "idle"

    @property
    def waypoint_index(self) -> int:
        """Index (into the current order's waypoints) of the next waypoint not yet reached."""
        if self.order is None or not self.legs:
            return 0
        if self.status == "completed":
            return len(self.order.waypoints)
        leg = self.legs[min(self.leg_index, len(self.legs) - 1)]
        if self.dwell_until is not None:
            return min(leg.end + 1, len(self.order.waypoints))
        return min(leg.start + self.vehicle.progress, len(self.order.waypoints))

    @property
    def errors(self) -> tuple[ErrorItem, ...]:
        return tuple(e for e, _ in self._errors.values())

    def take_dirty(self) -> bool:
        """True once after anything reportable changed (the agent then publishes a CartState)."""
        dirty, self._dirty = self._dirty, False
        return dirty
