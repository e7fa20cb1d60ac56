"""The dispatcher's records: rides, the orders it has given, carts as it knows them, incidents.

Frames and units: positions in course metres, cells (row, col) of the course grid; ``*_ts`` are unix seconds
(wall clock); ``eta_s`` and durations of driving are seconds of simulated time (equal to wall time on a real
course). Rides, orders and incidents are what the journal stores (as JSON, see :mod:`dispatcher.journal`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import itertools
from dataclasses import dataclass, field
from typing import Any

from schemas import CartState, Location, Pose

# Lifecycle: allowed transitions (a dispatcher never emits any other).
TRANSITIONS: dict[str, tuple[str, ...]] = {
    "requested": ("queued", "cancelled", "failed"),
    "queued": ("assigned", "cancelled", "failed"),
    # -> stranded from assigned/to_pickup: a rescue called off because the stranded cart came back with the rider.
    "assigned": ("to_pickup", "queued", "cancelled", "failed", "stranded"),
    "to_pickup": ("boarding", "queued", "cancelled", "failed", "stranded"),
    "boarding": ("to_dropoff", "stranded", "failed"),
    "to_dropoff": ("completed", "stranded", "failed"),
    "stranded": ("assigned", "to_dropoff", "completed", "failed"),
    "completed": (),
    "cancelled": (),
    "failed": (),
}
# The forward path of a ride; intermediate states are emitted when a cart's report skips some.
FORWARD = ("assigned", "to_pickup", "boarding", "to_dropoff", "completed")
CANCELLABLE = ("requested", "queued", "assigned", "to_pickup")


def lifecycle_errors(states: list[str]) -> list[str]:
    """What is wrong with a ride's sequence of states (empty when it follows TRANSITIONS from 'requested')."""
    problems = []
    if not states or states[0] != "requested":
        problems.append(f"does not start with 'requested': {states[:3]}")
    for a, b in itertools.pairwise(states):
        if b not in TRANSITIONS.get(a, ()):
            problems.append(f"illegal transition {a} -> {b}")
    return problems
ABOARD = ("boarding", "to_dropoff")
TERMINAL = ("completed", "cancelled", "failed")


@dataclass
class Ride:
    """One ride, from request to its end. ``pickup_xy``/``dropoff_xy`` are resolved course metres."""

    ride_id: str
    request_id: str
    pickup: Location
    dropoff: Location
    pickup_xy: tuple[float, float]
    dropoff_xy: tuple[float, float]
    passengers: int = 1
    rider: str | None = None
    state: str = "requested"
    cart_id: str | None = None
    order_id: str | None = None
    legs: int = 0  # orders made for this ride so far (reassignment or rescue adds one)
    created_ts: float = 0.0
    updated_ts: float = 0.0
    queued_ts: float = 0.0  # when it (re)entered the queue, for fairness
    eta_s: float | None = None
    reason: str | None = None
    history: list[tuple[str, float]] = field(default_factory=list)
    event_index: int = 0  # index the next RideEvent will carry
    incident_id: str | None = None
    rescue: bool = False  # the next leg picks the rider up from a stranded cart
    stranded_cart: str | None = None
    stranded_xy: tuple[float, float] | None = None  # where the stranded cart was last seen (course metres)
    rescue_after_ts: float = 0.0  # no rescue is sent before this (wall): the lost cart may come back with the rider
    rescue_xy: tuple[float, float] | None = None  # where the rescue picks the rider up: beside the stranded cart
    overdue_incident: str | None = None  # an open ride_overdue incident
    overdue: str | None = None  # the state in which the operator was last told the ride is overdue
    secret_hash: str | None = None  # sha256 (hex) of the rider's secret: whoever shows the secret owns the ride

    @property
    def open(self) -> bool:
        return self.state not in TERMINAL

    def owned_by(self, secret: str | None) -> bool:
        """True when ``secret`` is the one the ride was requested with (a ride requested without one has no
        owner: only an operator can change it)."""
        return (self.secret_hash is not None and secret is not None
                and hmac.compare_digest(self.secret_hash, secret_hash(secret)))

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["pickup"] = self.pickup.to_wire()
        d["dropoff"] = self.dropoff.to_wire()
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Ride:
        d = dict(d)
        d["pickup"] = _location(d["pickup"])
        d["dropoff"] = _location(d["dropoff"])
        d["pickup_xy"] = tuple(d["pickup_xy"])
        d["dropoff_xy"] = tuple(d["dropoff_xy"])
        d["history"] = [tuple(h) for h in d.get("history", [])]
        for key in ("stranded_xy", "rescue_xy"):
            if d.get(key) is not None:
                d[key] = tuple(d[key])
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def secret_hash(secret: str | None) -> str | None:
    """What the journal keeps of a rider's secret (never the secret itself)."""
    return None if secret is None else hashlib.sha256(secret.encode()).hexdigest()


def _location(v) -> Location:
    if isinstance(v, str):
        return Location(place=v)
    if "x" in v:
        return Location(x=v["x"], y=v["y"])
    return Location(lat=v["lat"], lon=v["lon"])


@dataclass
class OrderRecord:
    """An order the dispatcher gave a cart. ``kind``: ride, charge or park. A ride order's stops are the pickup then
    the drop-off; the cart's ``stops_done`` (per order update) plus ``done_before`` tells how far the ride got."""

    order_id: str
    cart_id: str
    kind: str
    update_id: int
    waypoints: list[tuple[float, float]]
    stops: list[dict]
    ride_id: str | None = None
    status: str = "active"  # active, done, revoked (replaced or cancelled by the dispatcher)
    sent_ts: float = 0.0
    length_m: float = 0.0
    pickup_index: int | None = None  # waypoint index of the pickup stop
    charger: str | None = None
    acked: bool = False  # the cart has reported this order (at this or a later update)
    done_before: int = 0  # stops of the ride completed before this update's first stop
    boot_id: str | None = None  # the cart agent's boot id when the order was sent
    schedule_t0: float | None = None  # wall unix seconds of schedule time 0
    schedule: list[float] = field(default_factory=list)  # earliest pass time per waypoint (simulated s after t0)
    pickup_at_ts: float | None = None  # planned arrival at the pickup, wall unix seconds (for the rider's ETA)

    def to_json(self) -> dict[str, Any]:
        # Copies of the lists, not dataclasses.asdict: a deep copy of a thousand waypoints costs milliseconds.
        d = {name: getattr(self, name) for name in _ORDER_FIELDS}
        d["waypoints"] = [[float(x), float(y)] for x, y in self.waypoints]
        d["stops"] = [dict(s) for s in self.stops]
        d["schedule"] = [float(v) for v in self.schedule]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> OrderRecord:
        d = dict(d)
        d["waypoints"] = [tuple(p) for p in d["waypoints"]]
        if d.get("status") != "active":
            d["schedule"] = []  # dropped with the waypoints once an order has ended
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class Incident:
    """Something an operator must see, e.g. a cart lost with a rider aboard."""

    incident_id: str
    kind: str
    ts: float
    text: str
    cart_id: str | None = None
    ride_id: str | None = None
    resolved: bool = False

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Incident:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class Cart:
    """A cart as the dispatcher knows it. Its reports are trusted only while ``online`` (token present)."""

    cart_id: str
    online: bool = False
    state: CartState | None = None
    pose: Pose | None = None
    last_seen_ts: float = 0.0
    online_since_ts: float = 0.0
    offline_since_ts: float | None = None
    order_id: str | None = None  # the dispatcher's current order for this cart
    ride_id: str | None = None
    task: str | None = None  # ride, charge or None (free)
    lost_xy: tuple[float, float] | None = None  # where it was last seen when it went offline (course metres)

    @property
    def xy(self) -> tuple[float, float] | None:
        if self.pose is not None:
            return self.pose.x, self.pose.y
        if self.state is not None:
            return self.state.x, self.state.y
        return None

    @property
    def battery(self) -> float | None:
        return None if self.state is None else self.state.battery


_ORDER_FIELDS = tuple(f.name for f in dataclasses.fields(OrderRecord))
