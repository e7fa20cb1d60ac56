"""Every fairway wire message, as a frozen dataclass.

Units and frames (also in ``docs/protocol.md``):
- positions are **course metres** (x east, y north, origin at the bottom-left corner of the course grid);
- headings are **radians**, counter-clockwise from +x (east);
- speeds are **m/s**; durations and ETAs are **seconds** of simulated time (equal to wall seconds on a real cart);
- timestamps (``ts``, ``*_ts``) are **unix seconds** (wall clock, float).

Every message carries the envelope ``v`` (protocol version "MAJOR.MINOR"), ``type``, ``ts``, ``seq`` (per-sender
counter) and ``sender`` (the sending process's id). Fields are validated by the checks in their metadata; see
:mod:`schemas.codec` for the decoding rules.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar

from .errors import SchemaError
from .fields import (
    ID_MAX,
    array,
    boolean,
    check_id,
    choice,
    floats,
    integer,
    opt,
    point2,
    points2,
    real,
    secret,
    str_map,
    text,
    zenoh_id,
)

PROTOCOL_VERSION = "1.3"
PROTOCOL_MAJOR = 1
MAX_WAYPOINTS = 10_000
MAX_STOPS = 100
MAX_SPEED_CAPS = 100
CAP_MPS = (0.1, 15.0)  # the range of a speed cap (and of max_speed_mps), m/s

RIDE_STATES = ("requested", "queued", "assigned", "to_pickup", "boarding", "to_dropoff", "completed",
               "cancelled", "failed", "stranded")
TERMINAL_RIDE_STATES = ("completed", "cancelled", "failed")
CART_MODES = ("idle", "driving", "waiting", "dwelling", "charging", "fault")
ORDER_STATUSES = ("none", "active", "completed", "cancelled", "failed")
STOP_ACTIONS = ("pickup", "dropoff", "park", "charge", "wait")
ERROR_LEVELS = ("warning", "urgent", "critical", "fatal")
SESSIONS = ("fleet", "rider")  # the dispatcher's two Zenoh sessions (docs/protocol.md §1)
REJECT_CODES = ("bad_request", "invalid_location", "unreachable", "no_capacity", "unknown_ride",
                "not_cancellable", "duplicate_request", "unavailable", "internal", "unknown_cart", "refused")
# 1.3: the operators' commands on api/ops/command (docs/protocol.md §6.1)
OPS_COMMANDS = ("out_of_service", "in_service", "recall", "charge", "pause", "resume", "cart_path_only",
                "close_area", "slow_zone", "lift_area", "controls")
AREA_KINDS = ("closed", "slow")
MAX_CORNERS = 200

TS = real(0.0, 1.0e11, "a unix timestamp in seconds")
SECONDS = real(0.0, 1.0e7, "a duration in seconds")
METRES = real(-1.0e7, 1.0e7, "a coordinate in course metres")
HEADING = real(-100.0, 100.0, "a heading in radians")


def spec(check, default: Any = MISSING, **kw):
    """A dataclass field whose wire value is validated by ``check``; without a default it is required."""
    if default is MISSING:
        return field(metadata={"check": check}, **kw)
    return field(default=default, metadata={"check": check}, **kw)


class Struct:
    """Base of every wire structure: a frozen dataclass with validated fields (see :func:`struct_check`)."""

    __slots__ = ()
    _spec: ClassVar[tuple] = ()
    _setters: ClassVar[tuple] = ()

    def validate(self) -> None:
        """Cross-field rules; override where a structure has them. Raise SchemaError."""

    def to_wire(self) -> dict:
        out = {}
        for name, _check, _default in self._spec:
            out[name] = _to_wire(getattr(self, name))
        return out


def _to_wire(value):
    if isinstance(value, Struct):
        return value.to_wire()
    if type(value) is tuple and value and isinstance(value[0], Struct):
        return [v.to_wire() for v in value]
    return value  # scalars, None, and tuples of numbers or pairs (msgpack writes tuples as arrays)


def _build_spec(cls) -> tuple:
    out = []
    for f in fields(cls):
        check = f.metadata.get("check")
        if check is None:
            continue
        default = f.default if f.default is not MISSING else (
            f.default_factory() if f.default_factory is not MISSING else MISSING)
        out.append((f.name, check, default))
    return tuple(out)


def _build_setters(cls) -> tuple:
    """(name, check, default, slot setter) per field: building through the slot descriptors skips the frozen
    ``__setattr__`` guard, which is most of the cost of making a small message."""
    return tuple((name, check, default, getattr(cls, name).__set__) for name, check, default in cls._spec)


_new = object.__new__


def from_map(cls, data: Any, path: str):
    """Validate a decoded map against ``cls``'s field checks and build the dataclass (unknown keys ignored)."""
    if type(data) is not dict:
        raise SchemaError(f"must be a map, got {type(data).__name__}", path or None)
    obj = _new(cls)
    if path:
        prefix = path + "."
        for name, check, default, setter in cls._setters:
            if name in data:
                setter(obj, check(data[name], prefix + name))
            elif default is MISSING:
                raise SchemaError("is required", prefix + name)
            else:
                setter(obj, default)
    else:
        for name, check, default, setter in cls._setters:
            if name in data:
                setter(obj, check(data[name], name))
            elif default is MISSING:
                raise SchemaError("is required", name)
            else:
                setter(obj, default)
    obj.validate()
    return obj


def struct_check(cls):
    def c(value, path):
        return from_map(cls, value, path)

    return c


def structure(cls):
    """Class decorator: finish a nested wire structure (frozen, keyword-only, slotted dataclass)."""
    cls = dataclass(frozen=True, kw_only=True, slots=True)(cls)
    cls._spec = _build_spec(cls)
    cls._setters = _build_setters(cls)
    return cls


REGISTRY: dict[str, type[Message]] = {}


def message(type_name: str):
    """Class decorator: a top-level message with envelope, registered under ``type_name``."""

    def wrap(cls):
        cls.TYPE = type_name
        cls = structure(cls)
        REGISTRY[type_name] = cls
        return cls

    return wrap


# --- nested structures --------------------------------------------------------------------------------------
@structure
class Location(Struct):
    """Where a rider is picked up or set down: a place name of the course, or a point.

    On the wire a Location is either a string (the place name, e.g. ``"tee-7"``), or a map with ``x`` and ``y``
    (course metres), or a map with ``lat`` and ``lon`` (WGS84 degrees). Exactly one form is set here.
    """

    place: str | None = None
    x: float | None = None
    y: float | None = None
    lat: float | None = None
    lon: float | None = None

    def to_wire(self):
        if self.place is not None:
            return self.place
        if self.x is not None:
            return {"x": self.x, "y": self.y}
        return {"lat": self.lat, "lon": self.lon}

    def __str__(self) -> str:
        if self.place is not None:
            return self.place
        if self.x is not None:
            return f"({self.x:.1f}, {self.y:.1f})"
        return f"({self.lat:.6f}, {self.lon:.6f})"


_X = METRES
_LAT = real(-90.0, 90.0, "a latitude in degrees")
_LON = real(-180.0, 180.0, "a longitude in degrees")


def check_location(value: Any, path: str) -> Location:
    if type(value) is str:
        if not value or len(value) > ID_MAX:
            raise SchemaError(f"place name must be 1-{ID_MAX} characters", path)
        return Location(place=value)
    if type(value) is dict:
        if "x" in value or "y" in value:
            return Location(x=_X(value.get("x"), f"{path}.x"), y=_X(value.get("y"), f"{path}.y"))
        if "lat" in value or "lon" in value:
            return Location(lat=_LAT(value.get("lat"), f"{path}.lat"), lon=_LON(value.get("lon"), f"{path}.lon"))
    raise SchemaError("must be a place name, {x, y} in course metres, or {lat, lon} in WGS84 degrees", path)


@structure
class Stop(Struct):
    """A stop of an order at waypoint ``index``: the cart stops there and performs ``action`` for ``dwell_s`` s."""

    index: int = spec(integer(0, MAX_WAYPOINTS - 1))
    action: str = spec(choice(*STOP_ACTIONS))
    dwell_s: float = spec(SECONDS, 0.0)


@structure
class ErrorItem(Struct):
    """A problem a cart reports (VDA 5050 style). ``level``: warning, urgent, critical or fatal."""

    code: str = spec(text(64))
    level: str = spec(choice(*ERROR_LEVELS))
    text: str = spec(text(500), "")


@structure
class HistoryItem(Struct):
    """One ride transition: the state entered and when (unix seconds)."""

    state: str = spec(choice(*RIDE_STATES))
    ts: float = spec(TS)


@structure
class CartSummary(Struct):
    """One cart in a FleetStatus. Position in course metres; battery 0..1; None where unknown. ``place`` is the
    course's named place nearest to the cart and ``place_m`` its distance in metres."""

    cart_id: str = spec(check_id)
    online: bool = spec(boolean)
    available: bool = spec(boolean, False)
    mode: str | None = spec(opt(choice(*CART_MODES)), None)
    battery: float | None = spec(opt(real(0.0, 1.0)), None)
    x: float | None = spec(opt(METRES), None)
    y: float | None = spec(opt(METRES), None)
    heading: float | None = spec(opt(HEADING), None)
    ride_id: str | None = spec(opt(check_id), None)
    order_id: str | None = spec(opt(check_id), None)
    last_seen_ts: float | None = spec(opt(TS), None)
    odometer_m: float | None = spec(opt(real(0.0, 1.0e9)), None)
    place: str | None = spec(opt(text(64)), None)
    place_m: float | None = spec(opt(real(0.0, 1.0e7)), None)
    in_service: bool = spec(boolean, True)  # 1.3: False once an operator took it out of service (or recalled it)


@structure
class RideSummary(Struct):
    """One ride in a FleetStatus. ``rider``: the name the rider gave, if any."""

    ride_id: str = spec(check_id)
    state: str = spec(choice(*RIDE_STATES))
    cart_id: str | None = spec(opt(check_id), None)
    pickup: Location = spec(check_location)
    dropoff: Location = spec(check_location)
    eta_s: float | None = spec(opt(SECONDS), None)
    created_ts: float = spec(TS, 0.0)
    rider: str | None = spec(opt(text(64)), None)


@structure
class Incident(Struct):
    """Something an operator must look at, e.g. a cart lost with a rider aboard."""

    incident_id: str = spec(check_id)
    kind: str = spec(text(64))
    cart_id: str | None = spec(opt(check_id), None)
    ride_id: str | None = spec(opt(check_id), None)
    ts: float = spec(TS)
    text: str = spec(text(1000), "")
    resolved: bool = spec(boolean, False)


@structure
class Area(Struct):
    """(1.3) An area the operator drew: ``closed`` (no cart may enter it) or ``slow`` (a speed limit of
    ``max_mps`` m/s inside). ``polygon``: its corners in course metres (3-200, in order round the area)."""

    area_id: str = spec(check_id)
    kind: str = spec(choice(*AREA_KINDS))
    polygon: tuple[tuple[float, float], ...] = spec(points2(MAX_CORNERS))
    max_mps: float | None = spec(opt(real(0.5, 15.0)), None)
    name: str | None = spec(opt(text(64)), None)
    reason: str = spec(text(200), "")
    since_ts: float = spec(TS, 0.0)


@structure
class Controls(Struct):
    """(1.3) The operators' standing orders, as the dispatcher applies them: dispatch paused (new rides refused,
    waiting ones kept), the fleet recalled to the barn, cart-path-only (carts keep off fairways and rough), the
    closed areas and slow zones, and the carts taken out of service."""

    paused: bool = spec(boolean, False)
    pause_reason: str = spec(text(200), "")
    recalled: bool = spec(boolean, False)
    cart_path_only: bool = spec(boolean, False)
    areas: tuple[Area, ...] = spec(array(struct_check(Area), 100), ())
    out_of_service: tuple[str, ...] = spec(array(check_id, 10_000), ())


# --- messages ------------------------------------------------------------------------------------------------
def _version_check(value, path):
    if type(value) is not str:
        raise SchemaError("must be a version string like \"1.0\"", path)
    return value


@dataclass(frozen=True, kw_only=True, slots=True)
class Message(Struct):
    """The envelope shared by every message; concrete messages are made with :func:`message`.

    ``v``: protocol version "MAJOR.MINOR"; ``ts``: unix seconds when sent; ``seq``: the sender's message counter;
    ``sender``: the sending process's id. ``type`` is not a field: it is the class's ``TYPE``.
    """

    TYPE: ClassVar[str] = ""
    v: str = spec(_version_check, PROTOCOL_VERSION)
    ts: float = spec(TS, 0.0)
    seq: int = spec(integer(), 0)
    sender: str = spec(check_id, "anonymous")

    def to_wire(self) -> dict:
        out = Struct.to_wire(self)
        out["type"] = self.TYPE
        return out


@message("ride_request")
class RideRequest(Message):
    """A rider asks for a ride. ``request_id`` is the client's idempotency key: asking again with the same id
    returns the same ride. ``passengers``: 1-8."""

    request_id: str = spec(check_id)
    pickup: Location = spec(check_location)
    dropoff: Location = spec(check_location)
    passengers: int = spec(integer(1, 8), 1)
    rider: str | None = spec(opt(text(64)), None)
    secret: str | None = spec(opt(secret), None)  # 1.1: the rider's proof of ownership (cancel needs it)


@message("ride_accepted")
class RideAccepted(Message):
    """The ride is accepted (and journaled). ``cart_id`` is None while queued; ``eta_s`` is the expected wait
    until pickup in seconds; ``queue_position`` counts rides ahead (0 = next) while queued. ``pickup_xy`` and
    ``dropoff_xy`` are where the cart will stop, course metres: a point asked for on ground a cart cannot stand
    on (a green, beside a tree) is moved to the nearest ground it can reach."""

    request_id: str = spec(check_id)
    ride_id: str = spec(check_id)
    state: str = spec(choice(*RIDE_STATES))
    cart_id: str | None = spec(opt(check_id), None)
    eta_s: float | None = spec(opt(SECONDS), None)
    queue_position: int | None = spec(opt(integer(0, 1_000_000)), None)
    pickup_xy: tuple[float, float] | None = spec(opt(point2), None)
    dropoff_xy: tuple[float, float] | None = spec(opt(point2), None)


@message("ride_rejected")
class RideRejected(Message):
    """A request, cancel or query that was refused. ``code`` is machine-readable (see REJECT_CODES),
    ``message`` says what to do next. ``request_id``/``ride_id`` echo the request when they could be read.
    ``suggestions``: for an unknown place, the valid place names closest to it (a kiosk can offer them)."""

    code: str = spec(choice(*REJECT_CODES))
    message: str = spec(text(1000))
    request_id: str | None = spec(opt(check_id), None)
    ride_id: str | None = spec(opt(check_id), None)
    suggestions: tuple[str, ...] = spec(array(text(64), 20), ())


@message("ride_cancel")
class RideCancel(Message):
    """Cancel a ride (allowed until the rider has boarded)."""

    ride_id: str = spec(check_id)
    reason: str | None = spec(opt(text(200)), None)
    secret: str | None = spec(opt(secret), None)  # 1.1: the secret the ride was requested with


@message("ride_status_query")
class RideStatusQuery(Message):
    """Ask for one ride's state. A ride requested with a secret is shown only to whoever shows that secret
    (or to an operator, on ``api/ops/ride/status``)."""

    ride_id: str = spec(check_id)
    secret: str | None = spec(opt(secret), None)  # 1.2: the secret the ride was requested with


@message("ride_status")
class RideStatus(Message):
    """A ride's current state and its history of transitions. ``rider``: the name the rider gave, if any."""

    ride_id: str = spec(check_id)
    request_id: str = spec(check_id)
    state: str = spec(choice(*RIDE_STATES))
    pickup: Location = spec(check_location)
    dropoff: Location = spec(check_location)
    passengers: int = spec(integer(1, 8), 1)
    cart_id: str | None = spec(opt(check_id), None)
    eta_s: float | None = spec(opt(SECONDS), None)
    created_ts: float = spec(TS, 0.0)
    updated_ts: float = spec(TS, 0.0)
    reason: str | None = spec(opt(text(500)), None)
    history: tuple[HistoryItem, ...] = spec(array(struct_check(HistoryItem), 200), ())
    rider: str | None = spec(opt(text(64)), None)


@message("ride_event")
class RideEvent(Message):
    """Published on ``ride/{ride_id}/event`` at every lifecycle transition. ``event_index`` counts the ride's
    events from 0 (it survives dispatcher restarts), so a client can order and de-duplicate them."""

    ride_id: str = spec(check_id)
    state: str = spec(choice(*RIDE_STATES))
    event_index: int = spec(integer(0, 1_000_000))
    cart_id: str | None = spec(opt(check_id), None)
    eta_s: float | None = spec(opt(SECONDS), None)
    reason: str | None = spec(opt(text(500)), None)


_CAP_INDEX = integer(0, MAX_WAYPOINTS - 1)
_CAP_MPS = real(*CAP_MPS, "a speed in m/s")


def check_speed_cap(value: Any, path: str) -> tuple[int, int, float]:
    """One speed-cap run ``[first, last, max_mps]``: waypoint indices (integers, inclusive) and a speed in m/s."""
    if (type(value) is not list and type(value) is not tuple) or len(value) != 3:
        raise SchemaError(f"must be [first, last, max_mps] (two waypoint indices and m/s), got {value!r}"[:200], path)
    return (_CAP_INDEX(value[0], f"{path}[0]"), _CAP_INDEX(value[1], f"{path}[1]"), _CAP_MPS(value[2], f"{path}[2]"))


@message("order")
class Order(Message):
    """The route and stops for one cart (VDA 5050 in spirit).

    A new ``order_id`` replaces the cart's current order. The same ``order_id`` with a higher
    ``order_update_id`` replaces the rest of the route (waypoints and stops as given, the cart continuing from the
    point of the new route nearest to it); an older or repeated update is ignored and reported. ``cancel=true``
    (with a higher update id) brings the cart to a stop and ends the order. ``waypoints`` are [x, y] in course
    metres (at least one unless cancelling); ``stops`` refer to waypoint indices in increasing order.
    ``schedule``, when not empty, gives for each waypoint the earliest time (seconds after ``schedule_t0``,
    unix seconds) the cart may pass it: a timed hold used to keep carts apart.
    ``speed_caps`` (1.3): runs ``(first, last, max_mps)`` of waypoints (indices, inclusive; increasing, never
    overlapping) the cart must drive at no more than ``max_mps`` m/s: it reaches ``first`` at or under the cap
    (braking before it) and keeps under it until it passes ``last`` (a slow zone).
    """

    order_id: str = spec(check_id)
    order_update_id: int = spec(integer(0, 2**31 - 1))
    cart_id: str = spec(check_id)
    ride_id: str | None = spec(opt(check_id), None)
    waypoints: tuple[tuple[float, float], ...] = spec(points2(MAX_WAYPOINTS), ())
    stops: tuple[Stop, ...] = spec(array(struct_check(Stop), MAX_STOPS), ())
    max_speed_mps: float = spec(real(0.1, 15.0), 5.5)
    cancel: bool = spec(boolean, False)
    schedule_t0: float | None = spec(opt(TS), None)
    schedule: tuple[float, ...] = spec(floats(MAX_WAYPOINTS, 0.0, 1.0e7), ())
    speed_caps: tuple[tuple[int, int, float], ...] = spec(array(check_speed_cap, MAX_SPEED_CAPS), ())

    def validate(self) -> None:
        n = len(self.waypoints)
        if not self.cancel and n == 0:
            raise SchemaError("an order that does not cancel needs at least one waypoint", "waypoints")
        last = -1
        for i, s in enumerate(self.stops):
            if s.index >= n:
                raise SchemaError(f"stop index {s.index} is past the last waypoint ({n - 1})", f"stops[{i}].index")
            if s.index < last:
                raise SchemaError("stops must be in increasing waypoint order", f"stops[{i}].index")
            last = s.index
        if self.schedule and len(self.schedule) != n:
            raise SchemaError(f"has {len(self.schedule)} entries for {n} waypoints", "schedule")
        if self.schedule and self.schedule_t0 is None:
            raise SchemaError("is required when schedule is given", "schedule_t0")
        after = -1
        for i, (first, last, _mps) in enumerate(self.speed_caps):
            if first > last:
                raise SchemaError(f"first waypoint {first} is after last waypoint {last}", f"speed_caps[{i}]")
            if last >= n:
                raise SchemaError(f"last waypoint {last} is past the last waypoint of the order ({n - 1})" if n else
                                  "an order without waypoints has no speed caps", f"speed_caps[{i}]")
            if first <= after:
                raise SchemaError(f"starts at waypoint {first}, not after the previous run's last waypoint {after}: "
                                  "runs must be in increasing waypoint order and must not overlap", f"speed_caps[{i}]")
            after = last


@message("cart_state")
class CartState(Message):
    """A cart's state, published on every change and at least once a second.

    ``waypoint_index`` is the index of the next waypoint of the current order; ``stops_done`` how many of its
    stops are completed; ``battery`` the state of charge 0..1; position in course metres, heading in radians,
    speed in m/s. ``errors`` lists current problems (e.g. a stale order update). ``boot_id`` changes every time
    the agent process starts. ``rejected_messages`` counts malformed payloads received since start.
    ``late_s``: how far behind its order's schedule the cart runs (0 without a schedule). ``needs_update`` (1.1):
    the cart holds its order at a standstill until the dispatcher sends an update of it (it was cut off from the
    site router, or its agent was frozen longer than a lease). ``aboard`` (1.1): the ride whose rider is in the
    cart (a seat sensor on a real cart; the reference cart: from the end of a pickup stop to the end of that
    ride's drop-off stop), None when empty.
    """

    cart_id: str = spec(check_id)
    boot_id: str = spec(check_id)
    mode: str = spec(choice(*CART_MODES))
    battery: float = spec(real(0.0, 1.0))
    x: float = spec(METRES)
    y: float = spec(METRES)
    heading: float = spec(HEADING)
    speed: float = spec(real(0.0, 50.0), 0.0)
    charging: bool = spec(boolean, False)
    order_id: str | None = spec(opt(check_id), None)
    order_update_id: int | None = spec(opt(integer(0, 2**31 - 1)), None)
    order_status: str = spec(choice(*ORDER_STATUSES), "none")
    ride_id: str | None = spec(opt(check_id), None)
    waypoint_index: int = spec(integer(0, MAX_WAYPOINTS), 0)
    stops_done: int = spec(integer(0, MAX_STOPS), 0)
    last_action: str | None = spec(opt(choice(*STOP_ACTIONS)), None)
    late_s: float = spec(real(-1.0e7, 1.0e7), 0.0)
    errors: tuple[ErrorItem, ...] = spec(array(struct_check(ErrorItem), 50), ())
    rejected_messages: int = spec(integer(), 0)
    odometer_m: float = spec(real(0.0, 1.0e9), 0.0)
    needs_update: bool = spec(boolean, False)
    aboard: str | None = spec(opt(check_id), None)


@message("pose")
class Pose(Message):
    """A cart's pose at 10 Hz: (x, y) course metres, heading radians CCW from east, speed m/s."""

    cart_id: str = spec(check_id)
    x: float = spec(METRES)
    y: float = spec(METRES)
    heading: float = spec(HEADING)
    speed: float = spec(real(0.0, 50.0), 0.0)


@message("fleet_status_query")
class FleetStatusQuery(Message):
    """Ask for a snapshot of the fleet. ``include_finished``: also list rides that have ended."""

    include_finished: bool = spec(boolean, False)


@message("fleet_status")
class FleetStatus(Message):
    """A snapshot: every known cart, the open rides (and finished ones if asked), incidents, counters (events
    since start) and metrics (e.g. ``planning_ms_p50``, ``planning_ms_p95``, ``journal_commit_ms_mean``)."""

    carts: tuple[CartSummary, ...] = spec(array(struct_check(CartSummary), 10_000), ())
    rides: tuple[RideSummary, ...] = spec(array(struct_check(RideSummary), 100_000), ())
    incidents: tuple[Incident, ...] = spec(array(struct_check(Incident), 10_000), ())
    counters: tuple[tuple[str, int], ...] = spec(str_map(integer(), 200), ())
    metrics: tuple[tuple[str, float], ...] = spec(str_map(real(-1.0e12, 1.0e12), 200), ())
    settling_s: float = spec(SECONDS, 0.0)  # 1.2: wall seconds until the dispatcher assigns rides again (0: it does)
    controls: Controls = spec(struct_check(Controls), Controls())  # 1.3: the operators' standing orders

    def to_wire(self) -> dict:
        out = Message.to_wire(self)
        out["counters"] = dict(self.counters)
        out["metrics"] = dict(self.metrics)
        return out

    def counter(self, name: str, default: int = 0) -> int:
        return dict(self.counters).get(name, default)

    def metric(self, name: str, default: float | None = None) -> float | None:
        return dict(self.metrics).get(name, default)



@message("fleet_summary_query")
class FleetSummaryQuery(Message):
    """(1.2) A rider's view of the fleet. ``pickup``: where the rider would be picked up (for ``pickup_eta_s``)."""

    pickup: Location | None = spec(opt(check_location), None)


@message("fleet_summary")
class FleetSummary(Message):
    """(1.2) What a rider needs to know of the fleet: counts and an ETA, no cart positions or ids.

    ``pickup_eta_s``: simulated seconds the nearest free cart would need to reach the query's pickup (route
    length at 4.5 m/s), None without a pickup or with no free cart. ``settling_s``: wall seconds until the
    dispatcher assigns rides again after a start or a mass loss of carts (0: it assigns now)."""

    carts_online: int = spec(integer(0, 1_000_000))
    carts_available: int = spec(integer(0, 1_000_000))
    rides_open: int = spec(integer(0, 1_000_000))
    rides_waiting: int = spec(integer(0, 1_000_000))
    pickup_eta_s: float | None = spec(opt(SECONDS), None)
    settling_s: float = spec(SECONDS, 0.0)
    paused: bool = spec(boolean, False)  # 1.3: the course has paused rides (new ones are refused): see ``notice``
    notice: str = spec(text(200), "")  # 1.3: what riders are told while paused, or of cart-path-only


@message("session_clash")
class SessionClash(Message):
    """(1.2) The dispatcher tells the router (``dispatcher/clash``) that one of its sessions had no router for
    ``locked_out_s`` wall seconds although the router took a new session at once: the session id ``old_id`` is
    probably held by someone else (a client that copied it). The dispatcher now uses ``new_id``."""

    session: str = spec(choice(*SESSIONS))
    old_id: str = spec(zenoh_id)
    new_id: str = spec(zenoh_id)
    locked_out_s: float = spec(SECONDS, 0.0)


@message("ops_command")
class OpsCommand(Message):
    """(1.3) An operator's command on ``api/ops/command`` (docs/protocol.md §6.1). ``command`` names it;
    ``cart_id`` for out_of_service, in_service, charge; ``on`` for cart_path_only (True: on, False: lifted);
    ``polygon`` (course metres) or ``polygon_geo`` ([lat, lon] WGS84 degrees) for close_area and slow_zone, with
    ``max_mps`` (m/s) for slow_zone and an optional ``name``; ``area_id`` for lift_area; ``reason`` is shown to
    the operators (and, for pause, to riders); ``operator`` names who gave it (journaled)."""

    command: str = spec(choice(*OPS_COMMANDS))
    cart_id: str | None = spec(opt(check_id), None)
    on: bool = spec(boolean, True)
    polygon: tuple[tuple[float, float], ...] = spec(points2(MAX_CORNERS), ())
    polygon_geo: tuple[tuple[float, float], ...] = spec(points2(MAX_CORNERS), ())
    max_mps: float | None = spec(opt(real(0.5, 15.0)), None)
    area_id: str | None = spec(opt(check_id), None)
    name: str | None = spec(opt(text(64)), None)
    reason: str = spec(text(200), "")
    operator: str | None = spec(opt(text(64)), None)

    def validate(self) -> None:
        need_cart = ("out_of_service", "in_service", "charge")
        if self.command in need_cart and self.cart_id is None:
            raise SchemaError(f"{self.command} needs the cart's id", "cart_id")
        if self.command in ("close_area", "slow_zone"):
            if bool(self.polygon) == bool(self.polygon_geo):
                raise SchemaError(f"{self.command} needs exactly one of polygon (course metres) and polygon_geo "
                                  "([lat, lon] degrees)", "polygon")
            if len(self.polygon or self.polygon_geo) < 3:
                raise SchemaError("a polygon needs at least 3 corners", "polygon")
        if self.command == "slow_zone" and self.max_mps is None:
            raise SchemaError("slow_zone needs max_mps, the speed limit in m/s", "max_mps")
        if self.command == "lift_area" and self.area_id is None:
            raise SchemaError("lift_area needs the area's id (see the controls command)", "area_id")
        for i, (lat, lon) in enumerate(self.polygon_geo):
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                raise SchemaError("corners are [lat, lon] in degrees", f"polygon_geo[{i}]")


@message("ops_result")
class OpsResult(Message):
    """(1.3) The reply to an OpsCommand that was applied: ``text`` says what was done (and what is still under
    way, e.g. a cart finishing its ride before it parks); ``area_id`` names the new area of close_area and
    slow_zone; ``controls`` are the standing orders now in force."""

    command: str = spec(choice(*OPS_COMMANDS))
    text: str = spec(text(2000), "")
    area_id: str | None = spec(opt(check_id), None)
    controls: Controls = spec(struct_check(Controls), Controls())
