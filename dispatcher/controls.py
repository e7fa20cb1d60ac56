"""The operators' standing orders: carts out of service, recall, pause, cart-path-only, closed areas, slow zones.

An operator's OpsCommand (``api/ops/command``, docs/protocol.md §6.1) changes them; :class:`Controls` checks the
command against the rides and carts as they stand, applies it or refuses it with the reason, journals the result
(the journal's ``meta`` table, key ``controls``: a restarted dispatcher applies them again before it plans a
route) and then carries it out tick by tick:

- a cart **out of service** takes no ride: a ride it was driving to is handed back (it keeps its place in the
  queue), a rider aboard is delivered first; then the cart parks clear of the paths near where it is;
- **recall** pauses dispatch and takes every cart out of service to the barn (the chargers; a cart finishes a ride
  it has already started or is on its way to, then drives there); ``resume`` ends both;
- **pause** refuses new rides with the operator's reason (waiting rides keep their place and are served after
  ``resume``); rides under way go on;
- **cart-path-only** keeps every cart's centre off fairways and rough, **closed areas** keep every part of a cart
  out of a polygon: routes are planned on the restricted grid (planner.restrictions), every order whose way ahead
  crosses newly closed ground is planned again, a cart standing there is led out by the shortest way, and pickups
  and drop-offs move to the nearest ground carts may use (at most MAX_MOVE_M away). A restriction that would leave
  an open ride's pickup or drop-off further away than that, or unreachable, is refused, naming the rides;
- **slow zones** cap the speed of every order's waypoints inside a polygon (Order.speed_caps when the carts
  support it; the planner's timing uses the same caps).

Frames: polygons in course metres (``polygon_geo`` corners are converted through the course's georeference);
speeds m/s; times wall seconds (``now``), shown to people in simulated seconds.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from planner import CourseError
from planner.restrictions import restrictions
from planner.zones import check_polygon, covers, speed_caps
from schemas import Area, OpsCommand, OpsResult
from schemas import Controls as ControlsMsg

from .errors import LocationError, RouteError

if TYPE_CHECKING:
    from .core import Dispatcher

log = logging.getLogger(__name__)

MAX_MOVE_M = 30.0  # a pickup or drop-off moved further than this by a restriction makes it refused
ABOARD = ("boarding", "to_dropoff", "stranded")
RECALL = "recalled to the barn"
PARK_RETRY_S = 5.0  # (wall) a cart that could not be sent to park is tried again after this long
MAX_AREAS = 100
SLOW_MARGIN_M = 3.0  # a slow zone's limit applies this far round its polygon too


class Controls:
    """The operators' standing orders, applied to one :class:`dispatcher.core.Dispatcher`."""

    def __init__(self, core: Dispatcher):
        self.core = core
        self.paused = False
        self.pause_reason = ""
        self.recalled = False
        self.cart_path_only = False
        self.areas: dict[str, Area] = {}
        self.out: dict[str, str] = {}  # cart -> why it is out of service
        self.charge_wanted: set[str] = set()  # carts to send to a charger once free
        self._next_area = 1
        self._park_tried: dict[str, float] = {}  # cart -> when it was last sent (or tried) to park
        self._replan: set[str] = set()  # carts whose way ahead crosses newly closed ground
        if core.traffic is not None:
            core.traffic.manager.caps_of = self.caps_of  # routes are timed with the slow zones' limits

    # --- state ------------------------------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {"paused": self.paused, "pause_reason": self.pause_reason, "recalled": self.recalled,
                "cart_path_only": self.cart_path_only, "out": dict(self.out), "charge": sorted(self.charge_wanted),
                "next_area": self._next_area, "areas": [a.to_wire() for a in self.areas.values()]}

    def load(self, data: dict | None, now: float) -> None:
        """The standing orders a restarted dispatcher found in its journal: applied before any route is planned."""
        if not data:
            return
        from schemas.messages import from_map

        self.paused = bool(data.get("paused", False))
        self.pause_reason = str(data.get("pause_reason", ""))
        self.recalled = bool(data.get("recalled", False))
        self.cart_path_only = bool(data.get("cart_path_only", False))
        self.out = {str(k): str(v) for k, v in dict(data.get("out", {})).items()}
        self.charge_wanted = {str(c) for c in data.get("charge", [])}
        self._next_area = int(data.get("next_area", 1))
        self.areas = {}
        for raw in data.get("areas", []):
            area = from_map(Area, raw, "controls.areas")
            self.areas[area.area_id] = area
        if self.cart_path_only or self._closed():
            self.core.planner.use_grid(self._grid(self.cart_path_only, self._closed()))
            self._grid_changed()
        if self.areas or self.cart_path_only or self.out or self.paused:
            self.core.notice(now, "info", "operator controls restored from the journal: " + self.summary())

    def message(self) -> ControlsMsg:
        return ControlsMsg(paused=self.paused, pause_reason=self.pause_reason, recalled=self.recalled,
                           cart_path_only=self.cart_path_only, areas=tuple(self.areas.values()),
                           out_of_service=tuple(sorted(self.out)))

    def summary(self) -> str:
        parts = []
        if self.paused:
            parts.append("dispatch paused" + (f" ({self.pause_reason})" if self.pause_reason else ""))
        if self.recalled:
            parts.append("fleet recalled to the barn")
        if self.cart_path_only:
            parts.append("cart-path-only")
        for a in self.areas.values():
            parts.append(f"{a.kind} area {a.area_id}" + (f" '{a.name}'" if a.name else "")
                         + (f" at most {a.max_mps:g} m/s" if a.kind == "slow" else ""))
        if self.out:
            parts.append("out of service: " + ", ".join(sorted(self.out)))
        return "; ".join(parts) or "none"

    def _closed(self, without: str | None = None) -> tuple:
        """The closed areas' polygons (course metres), but the one called ``without``."""
        return tuple(np.asarray(a.polygon, dtype=float) for a in self.areas.values()
                     if a.kind == "closed" and a.area_id != without)

    def slow_zones(self) -> list[tuple[np.ndarray, float]]:
        """(polygon in course metres, max m/s) of every slow zone."""
        return [(np.asarray(a.polygon, dtype=float), float(a.max_mps)) for a in self.areas.values()
                if a.kind == "slow"]

    def caps_of(self, waypoints) -> tuple[tuple[int, int, float], ...]:
        """The slow zones' speed caps over a route ((K, 2) course metres): Order.speed_caps runs (first, last,
        max m/s), the zone dilated by 3 m so that a cart is slow before its body crosses the edge."""
        zones = self.slow_zones()
        if not zones or len(waypoints) == 0:
            return ()
        return speed_caps(np.asarray(waypoints, dtype=float).reshape(-1, 2), zones, margin_m=SLOW_MARGIN_M)

    def in_service(self, cart_id: str) -> bool:
        return cart_id not in self.out

    def refusal(self) -> str | None:
        """Why new rides are refused now (None: they are taken)."""
        if not self.paused:
            return None
        why = f": {self.pause_reason}" if self.pause_reason else ""
        return f"the course has paused rides{why}; ask again later (waiting rides keep their place)"

    def rider_notice(self) -> str:
        if self.paused:
            return self.refusal() or ""
        if self.cart_path_only:
            return "cart path only today: carts stop on the cart path nearest to where you ask"
        return ""

    def place_point(self, xy: tuple[float, float], what: str) -> tuple[float, float]:
        """Where a new ride's pickup or drop-off at ``xy`` (course metres, on ground a cart can reach) is served
        under the restrictions: the nearest ground carts may use, at most MAX_MOVE_M away, else LocationError."""
        if not self.core.planner.restricted:
            return xy
        planner = self.core.planner
        cell = planner.cell_of_xy(*xy)
        near, dist = planner.allowed_near(cell)
        if dist > MAX_MOVE_M or not planner.reachable(near, near):
            raise LocationError(f"the {what} ({xy[0]:.0f}, {xy[1]:.0f}) m is {dist:.0f} m from any ground carts may "
                                f"use while {self._why_closed(xy)}; choose a place nearer the cart paths",
                                code="unreachable")
        return self.core.course.cell_to_xy(*near) if dist > 0 else xy

    def _why_closed(self, xy) -> str:
        for a in self.areas.values():
            if a.kind == "closed" and covers([xy], np.asarray(a.polygon, dtype=float), 3.0)[0]:
                return f"area {a.area_id}{' (' + a.name + ')' if a.name else ''} is closed"
        return "the course is cart-path-only" if self.cart_path_only else "areas are closed"

    # --- commands ----------------------------------------------------------------------------------------------
    def command(self, msg: OpsCommand, token, now: float) -> list:
        """Apply an operator's command; the reply is an OpsResult, or a RideRejected (``unknown_cart``,
        ``refused``, ``bad_request``) that says why nothing was changed."""
        core = self.core
        core.count("ops_commands")
        who = msg.operator or "an operator"
        try:
            text, area_id = getattr(self, f"_{msg.command}")(msg, now)
        except Refusal as exc:
            core.count("ops_refused")
            log.info("operator command %s refused: %s", msg.command, exc)
            core._reject(token, exc.code, str(exc))
            return core._take()
        self._persist()
        core.notice(now, "info", f"{who}: {msg.command.replace('_', ' ')}"
                    + (f" ({msg.reason})" if msg.reason else "") + f": {text}")
        core._reply(token, OpsResult(command=msg.command, text=text[:2000], area_id=area_id,
                                     controls=self.message()))
        core._match_due = True
        return core._take()

    def _persist(self) -> None:
        from .core import Persist

        self.core.meta["controls"] = self.to_json()
        self.core._out.append(Persist("meta", "controls", self.to_json()))

    def _controls(self, msg, now):
        return f"standing orders: {self.summary()}", None

    def _cart(self, cart_id: str):
        cart = self.core.carts.get(cart_id)
        if cart is None:
            known = ", ".join(sorted(self.core.carts)) or "none yet"
            raise Refusal(f"no cart {cart_id!r} on site {self.core.cfg.site} (carts: {known})", "unknown_cart")
        return cart

    def _out_of_service(self, msg, now):
        cart = self._cart(msg.cart_id)
        if cart.cart_id in self.out:
            return f"{cart.cart_id} was already out of service ({self.out[cart.cart_id]})", None
        self.out[cart.cart_id] = msg.reason or "out of service"
        return f"{cart.cart_id} is out of service: " + self._take_out(cart, now, to_barn=False)[0], None

    def _take_out(self, cart, now: float, to_barn: bool) -> tuple[str, bool]:
        """Start taking one cart out of service: what happens, in words, and whether it finishes a ride first."""
        core = self.core
        ride = core.rides.get(cart.ride_id) if cart.task == "ride" and cart.ride_id else None
        where = "drives to the barn" if to_barn else "parks clear of the paths"
        if ride is not None and ride.open:
            if ride.state in ABOARD:
                return f"it delivers {ride.ride_id} (rider aboard) first, then {where}", True
            if to_barn:
                return f"it picks up and delivers {ride.ride_id} first, then {where}", True
            core._stand_down(cart.cart_id, now)
            core._requeue(ride, now, f"{cart.cart_id} was taken out of service before the pickup")
            return f"{ride.ride_id} goes to another cart (it keeps its place in the queue); it {where}", False
        if cart.task == "charge":
            return "it finishes charging and stays at its charger", False
        if not cart.online:
            return f"it is offline; once back it {where}", False
        self._park_tried.pop(cart.cart_id, None)
        return f"it {where} now", False

    def _in_service(self, msg, now):
        cart = self._cart(msg.cart_id)
        if cart.cart_id not in self.out:
            return f"{cart.cart_id} was already in service", None
        del self.out[cart.cart_id]
        return f"{cart.cart_id} is back in service" + (" (the fleet is still recalled)" if self.recalled else ""), None

    def _recall(self, msg, now):
        self.paused, self.recalled = True, True
        self.pause_reason = msg.reason or RECALL
        now_going, finishing = [], []
        for cart in sorted(self.core.carts.values(), key=lambda c: c.cart_id):
            if cart.cart_id in self.out:
                continue
            self.out[cart.cart_id] = RECALL
            _what, first = self._take_out(cart, now, to_barn=True)
            (finishing if first else now_going).append(cart.cart_id)
        waiting = sum(1 for r in self.core.open_rides.values() if r.state == "queued")
        return (f"dispatch paused; {len(now_going)} carts drive to the barn now"
                + (f", {len(finishing)} after the ride they are on ({', '.join(finishing)})" if finishing else "")
                + (f"; {waiting} waiting rides keep their place until resume (or cancel them)" if waiting else "")), None

    def _pause(self, msg, now):
        self.paused = True
        self.pause_reason = msg.reason or self.pause_reason
        waiting = sum(1 for r in self.core.open_rides.values() if r.state == "queued")
        return (f"new rides are refused; {waiting} waiting rides keep their place; rides under way go on"), None

    def _resume(self, msg, now):
        if not self.paused and not self.recalled:
            return "dispatch was not paused", None
        back = sorted(c for c, why in self.out.items() if why == RECALL) if self.recalled else []
        for c in back:
            del self.out[c]
        self.paused = self.recalled = False
        self.pause_reason = ""
        return "rides are taken again" + (f"; {len(back)} recalled carts are back in service" if back else ""), None

    def _charge(self, msg, now):
        core = self.core
        cart = self._cart(msg.cart_id)
        if not cart.online:
            raise Refusal(f"{cart.cart_id} is offline: it cannot be sent to charge", "refused")
        if cart.task == "charge":
            return f"{cart.cart_id} is already on its way to a charger or charging", None
        if cart.task in (None, "park"):
            charger = core._charge_cart(cart, now)
            if charger is None:
                raise Refusal(f"no charger is free for {cart.cart_id} now ({', '.join(core._chargers)} in use or no "
                              "route there): try again later", "refused")
            return f"{cart.cart_id} drives to {charger}", None
        self.charge_wanted.add(cart.cart_id)
        return f"{cart.cart_id} goes to charge after its current job ({cart.task} {cart.ride_id or ''})".strip(), None

    def _cart_path_only(self, msg, now):
        if bool(msg.on) == self.cart_path_only:
            return f"cart-path-only was already {'on' if msg.on else 'off'}", None
        self._restrict(bool(msg.on), self._closed(), now, "cart-path-only" if msg.on else "")
        self.cart_path_only = bool(msg.on)
        if msg.on:
            return "carts keep to the cart paths: " + self._restricted_text(), None
        return "carts may cross fairways and rough again (routes planned from now on use them)", None

    def _polygon(self, msg) -> np.ndarray:
        course = self.core.course
        pts = msg.polygon
        if msg.polygon_geo:
            pts = [course.latlon_to_xy(lat, lon) for lat, lon in msg.polygon_geo]
        try:
            return check_polygon(pts, course)
        except CourseError as exc:
            raise Refusal(str(exc), "bad_request") from None

    def _new_area(self, kind: str, msg, poly: np.ndarray, now: float) -> Area:
        if len(self.areas) >= MAX_AREAS:
            raise Refusal(f"there are already {MAX_AREAS} areas: lift some first", "refused")
        area_id = f"area-{self._next_area}"
        return Area(area_id=area_id, kind=kind, polygon=tuple((float(x), float(y)) for x, y in poly),
                    max_mps=msg.max_mps if kind == "slow" else None, name=msg.name, reason=msg.reason,
                    since_ts=now)

    def _close_area(self, msg, now):
        poly = self._polygon(msg)
        area = self._new_area("closed", msg, poly, now)
        self._restrict(self.cart_path_only, (*self._closed(), poly), now, f"area {area.area_id}")
        self._next_area += 1
        self.areas[area.area_id] = area
        return f"{area.area_id} is closed: " + self._restricted_text(), area.area_id

    def _slow_zone(self, msg, now):
        poly = self._polygon(msg)
        area = self._new_area("slow", msg, poly, now)
        self._next_area += 1
        self.areas[area.area_id] = area
        n = self._mark_orders(lambda wp: covers(wp, poly, SLOW_MARGIN_M))
        return (f"{area.area_id}: at most {area.max_mps:g} m/s inside; {n} orders passing it are planned again"), \
            area.area_id

    def _lift_area(self, msg, now):
        area = self.areas.get(msg.area_id)
        if area is None:
            raise Refusal(f"no area {msg.area_id!r} (areas: {', '.join(self.areas) or 'none'})", "refused")
        if area.kind == "closed":
            self._restrict(self.cart_path_only, self._closed(without=area.area_id), now, "")
        del self.areas[area.area_id]
        return f"{area.area_id} lifted" + (" (carts already under way keep their slower timing)"
                                           if area.kind == "slow" else ""), None

    # --- restrictions ------------------------------------------------------------------------------------------
    def _grid(self, cart_path_only: bool, closed: tuple):
        cost, block = restrictions(self.core.course, cart_path_only, closed)
        return self.core.planner.restricted_grid(cost, block)

    def _restrict(self, cart_path_only: bool, closed: tuple, now: float, what: str) -> None:
        """Check a new set of restrictions against the open rides and apply it, or raise Refusal naming the rides
        it would leave without a pickup or drop-off a cart may reach."""
        core, planner = self.core, self.core.planner
        grid = self._grid(cart_path_only, closed)
        moves, problems = [], []
        for ride in sorted(core.open_rides.values(), key=lambda r: r.created_ts):
            points = [("drop-off", "dropoff_xy")]
            if ride.state not in ABOARD and not ride.rescue:
                points.insert(0, ("pickup", "pickup_xy"))
            for what_pt, attr in points:
                xy = getattr(ride, attr)
                near, dist = planner.allowed_near(planner.cell_of_xy(*xy), grid)
                if dist > MAX_MOVE_M:
                    aboard = f" (rider aboard {ride.cart_id or ride.stranded_cart})" if ride.state in ABOARD else ""
                    problems.append(f"{ride.ride_id}{aboard}: its {what_pt} {_place(ride, attr)} would be "
                                    f"{dist:.0f} m from any ground carts may use")
                elif dist > 2.0:
                    moves.append((ride, attr, near, dist))
        if problems:
            hint = ("wait until those rides have ended, cancel the ones not yet picked up (fleet-ride cancel RIDE "
                    "--operator), or draw the area smaller")
            raise Refusal("refused, nothing was changed: " + "; ".join(problems[:8])
                          + (f" and {len(problems) - 8} more" if len(problems) > 8 else "") + f"; {hint}", "refused")
        planner.use_grid(grid)
        self._grid_changed()
        for ride, attr, near, dist in moves:
            setattr(ride, attr, core.course.cell_to_xy(*near))
            core._persist_ride(ride)
            core.notice(now, "info", f"{ride.ride_id}'s {'pickup' if attr == 'pickup_xy' else 'drop-off'} moved "
                        f"{dist:.0f} m onto ground carts may use ({what or 'restrictions lifted'})")
        if grid is not planner.base:
            self._mark_orders(lambda wp: ~planner.allowed_points(wp), standing=True)

    def _grid_changed(self) -> None:
        core = self.core
        core._route_cache.clear()
        if core.traffic is not None:
            core.traffic.grid_changed()

    def _mark_orders(self, hits, standing: bool = False) -> int:
        """Mark for replanning every cart whose active order's way ahead has a waypoint where ``hits`` (a
        function of an (N, 2) array of course metres -> mask) is true; with ``standing`` also carts standing
        where it is true (led out, or parked elsewhere if idle). Returns how many were marked."""
        n = 0
        for cart in self.core.carts.values():
            rec = self.core.orders.get(cart.order_id) if cart.order_id else None
            ahead = 0
            if cart.state is not None and rec is not None and cart.state.order_id == rec.order_id:
                ahead = min(cart.state.waypoint_index, max(len(rec.waypoints) - 1, 0))
            wp = np.asarray(rec.waypoints[ahead:] if rec is not None and rec.status == "active" else [],
                            dtype=float).reshape(-1, 2)
            here = np.asarray([cart.xy], dtype=float) if standing and cart.xy is not None else np.zeros((0, 2))
            if (len(wp) and hits(wp).any()) or (len(here) and hits(here).any()):
                self._replan.add(cart.cart_id)
                n += 1
        return n

    def _restricted_text(self) -> str:
        n = len(self._replan)
        return f"{n} carts are planned again (their way ahead crossed closed ground or they stand on it)"

    # --- every tick -----------------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Carry out the standing orders: replan carts whose way crosses closed ground (or lead them out), send
        out-of-service and recalled carts to park or to the barn once free, charge carts asked for."""
        core = self.core
        for cart_id in sorted(self._replan):
            if not core._budget():
                return
            cart = core.carts.get(cart_id)
            if cart is None or not cart.online or cart.xy is None:
                self._replan.discard(cart_id)
                continue
            rec = core.orders.get(cart.order_id) if cart.order_id else None
            if rec is not None and rec.status == "active":
                why = "its way ahead crosses ground the operator closed"
                done = (core.traffic.replan_or_hold(cart, rec, now, why) if core.traffic is not None
                        else core._replan(cart, rec, now, why))
                if done:
                    self._replan.discard(cart_id)
                continue
            self._replan.discard(cart_id)
            if not core.planner.allowed(core._cell(cart)):
                self._park(cart, now, "it stands on ground the operator closed")
        for cart_id in sorted(self.out):
            cart = core.carts.get(cart_id)
            if cart is None or not cart.online or cart.xy is None or cart.task is not None or cart.state is None:
                continue
            if cart.state.order_status == "active" or not core._budget():
                continue
            last = self._park_tried.get(cart_id)
            if last is not None and now - last < PARK_RETRY_S:
                continue  # sent (inf), or tried a moment ago
            if self.out[cart_id] == RECALL:
                if core._charge_cart(cart, now) is not None:
                    self._park_tried[cart_id] = math.inf
                else:
                    self._park(cart, now, "recalled to the barn", near=self._barn_cell())
            else:
                self._park(cart, now, "out of service")
        for cart_id in sorted(self.charge_wanted):
            cart = core.carts.get(cart_id)
            if cart is None or not cart.online:
                continue
            if cart.task in (None, "park") and core._budget() and core._charge_cart(cart, now) is not None:
                self.charge_wanted.discard(cart_id)
                self._persist()

    def _barn_cell(self) -> tuple[int, int]:
        """Where recalled carts park when every charger is taken: the course's car park, else the clubhouse,
        else the first charger, else the middle of the course."""
        core = self.core
        for name in ("parking", "clubhouse", *core._chargers):
            if name in core.course.places:
                return core.planner.base.cell_of(name)
        return core.planner.cell_of_xy(core.course.width_m / 2, core.course.height_m / 2)

    def _park(self, cart, now: float, why: str, near: tuple[int, int] | None = None) -> None:
        """Send a cart to park clear of the paths near ``near`` (default where it is, on ground it may use)."""
        core = self.core
        self._park_tried[cart.cart_id] = now
        start = core._cell(cart)
        target, _ = core.planner.allowed_near(near if near is not None else start)
        spot = core.traffic.pull_off(target, cart.cart_id) if core.traffic is not None else None
        try:
            core._send_order(cart, "park", start, now, target=spot or target)
        except RouteError as exc:
            log.info("cannot park %s yet (%s): %s", cart.cart_id, why, exc)
            return
        self._park_tried[cart.cart_id] = math.inf
        core._count("ops_parks")
        core.notice(now, "info", f"{cart.cart_id} parks ({why})")

    def ride_ended(self, cart_id: str) -> None:
        """A cart's ride order ended: if it is out of service it is sent to park (or to the barn) next tick."""
        self._park_tried.pop(cart_id, None)


class Refusal(Exception):
    """A command that cannot apply now; ``code`` is the RideRejected code to answer with."""

    def __init__(self, text: str, code: str = "refused"):
        self.code = code
        super().__init__(text)


def _place(ride, attr: str) -> str:
    loc = ride.pickup if attr == "pickup_xy" else ride.dropoff
    return str(loc)
