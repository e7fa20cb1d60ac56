"""Browser sessions and the rides they own: pure bookkeeping (no network, no asyncio), driven by the server.

A browser is known by a random cookie value; several cookies may share one :class:`Session` (a join link, used by
``fleet-demo`` to show its generated riders, hands a session to another browser). A session owns the rides it
asked for together with their secrets (protocol 1.1): only it can cancel them, and only it is sent their state and
their cart's position. The book follows each ride from the dispatcher's ride events (ordered and de-duplicated by
``event_index``) and status replies (``history``), as protocol §7.2 asks of a client.

Times: ``clock`` gives unix seconds (wall). ETAs are simulated seconds; ``speedup`` simulated seconds pass per wall
second (1 on a real course), so an ETA counts down ``speedup`` times faster than the wall clock.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import schemas
from schemas import Location, RideAccepted, RideEvent, RideStatus

from . import words
from .course_map import CourseMap, cart_label
from .errors import BadInput

CLIENT_REQUEST_ID = re.compile(r"[A-Za-z0-9_-]{1,32}\Z")
PENDING_EVENTS = 512  # events of rides not (yet) tracked, kept for a ride whose reply is still on its way
PENDING_EVENT_S = 30.0


def new_secret() -> str:
    """A ride secret: 128 random bits as 22 characters of base64url (protocol §5.2)."""
    return secrets.token_urlsafe(16)


@dataclass
class Pose:
    """The newest pose of a cart: course metres, heading radians CCW from east, ``ts`` the cart's unix time."""

    x: float
    y: float
    heading: float
    speed: float
    ts: float

    def to_json(self, cart_id: str) -> dict:
        return {"cart_id": cart_id, "x": round(self.x, 2), "y": round(self.y, 2),
                "heading": round(self.heading, 3), "speed": round(self.speed, 2), "ts": self.ts}


@dataclass(eq=False)
class Ride:
    """One ride a session asked for, as the page sees it."""

    ride_id: str
    request_id: str
    pickup: Location
    dropoff: Location
    passengers: int
    secret: str
    owner: Session
    state: str = "requested"
    event_index: int = -1
    cart_id: str | None = None
    eta_s: float | None = None  # simulated seconds, as of eta_at
    eta_at: float = 0.0  # unix seconds when eta_s was given
    reason: str | None = None
    queue_position: int | None = None
    created_ts: float = 0.0
    updated_ts: float = 0.0
    ended_at: float | None = None
    needs_status: bool = False  # an event was missed (gap) or the site came back: ask api/ride/status
    via: str = "accepted"  # what told us the current state: accepted (the reply), event, status
    event_ts: float | None = None  # the dispatcher's unix time of the last ride event applied

    @property
    def ended(self) -> bool:
        return self.state in schemas.TERMINAL_RIDE_STATES

    @property
    def cancellable(self) -> bool:
        return self.state in words.CANCELLABLE


@dataclass(eq=False)
class Session:
    """What one browser (or several sharing a join link) asked for."""

    key: str  # internal id (never sent to a browser; part of the request ids sent to the dispatcher)
    created: float
    seen: float
    rides: dict[str, Ride] = field(default_factory=dict)
    request_secrets: dict[str, str] = field(default_factory=dict)  # dispatcher request id -> secret

    def open_rides(self) -> list[Ride]:
        return [r for r in self.rides.values() if not r.ended]


class Book:
    """Every session and every ride the page follows."""

    def __init__(self, course_map: CourseMap, speedup: float = 1.0, clock: Callable[[], float] = time.time,
                 max_open_per_session: int = 20, ended_keep_s: float = 1800.0, idle_session_s: float = 86400.0,
                 max_sessions: int = 100_000, link_s: float = 600.0):
        self.map = course_map
        self.speedup = float(speedup)
        self.clock = clock
        self.max_open_per_session = max_open_per_session
        self.ended_keep_s = ended_keep_s
        self.idle_session_s = idle_session_s
        self.max_sessions = max_sessions
        self.link_s = link_s
        self.by_cookie: dict[str, Session] = {}
        self.rides: dict[str, Ride] = {}
        self.poses: dict[str, Pose] = {}
        self._links: dict[str, tuple[Session, float]] = {}
        self._pending: deque[tuple[float, RideEvent]] = deque(maxlen=PENDING_EVENTS)
        self.dirty = False  # something to save (see save())

    # --- sessions ---------------------------------------------------------------------------------------------
    def new_session(self) -> tuple[str, Session]:
        now = self.clock()
        if len(self.by_cookie) >= self.max_sessions:
            self._evict(now)
        session = Session(key=secrets.token_hex(6), created=now, seen=now)
        cookie = secrets.token_urlsafe(24)
        self.by_cookie[cookie] = session
        self.dirty = True
        return cookie, session

    def session(self, cookie: str | None) -> Session | None:
        session = self.by_cookie.get(cookie) if cookie else None
        if session is not None:
            session.seen = self.clock()
        return session

    def forget_cookie(self, cookie: str) -> None:
        """A kiosk starts over: its cookie no longer opens the old session (whose rides go on without it)."""
        if self.by_cookie.pop(cookie, None) is not None:
            self.dirty = True

    def make_link(self, session: Session) -> str:
        """A one-time token that lets another browser join ``session`` within ``link_s`` seconds."""
        now = self.clock()
        self._links = {t: v for t, v in self._links.items() if v[1] > now}
        token = secrets.token_urlsafe(18)
        self._links[token] = (session, now + self.link_s)
        return token

    def join(self, token: str) -> tuple[str, Session] | None:
        """Use a join token (once): a new cookie for the token's session, or None if unknown or expired."""
        entry = self._links.pop(token, None)
        if entry is None or entry[1] <= self.clock():
            return None
        cookie = secrets.token_urlsafe(24)
        self.by_cookie[cookie] = entry[0]
        self.dirty = True
        return cookie, entry[0]

    def _evict(self, now: float) -> None:
        idle = sorted((s.seen, c) for c, s in self.by_cookie.items() if not s.open_rides())
        for _, cookie in idle[: max(1, len(self.by_cookie) // 10)]:
            del self.by_cookie[cookie]

    # --- asking for a ride ------------------------------------------------------------------------------------
    def dispatcher_request_id(self, session: Session, client_request_id: str | None) -> str:
        """The request id sent to the dispatcher: unique per session, so two browsers never share one."""
        if client_request_id is None:
            client_request_id = secrets.token_hex(8)
        if not isinstance(client_request_id, str) or not CLIENT_REQUEST_ID.match(client_request_id):
            raise BadInput("request_id must be 1-32 letters, digits, '-' or '_'", "request_id")
        return f"web-{session.key}-{client_request_id}"

    def secret_for(self, session: Session, request_id: str) -> str:
        """The secret of this request (the same one again when the browser retries the same request)."""
        secret = session.request_secrets.get(request_id)
        if secret is None:
            secret = session.request_secrets[request_id] = new_secret()
            if len(session.request_secrets) > 200:
                session.request_secrets.pop(next(iter(session.request_secrets)))
        return secret

    def check_room(self, session: Session) -> None:
        if len(session.open_rides()) >= self.max_open_per_session:
            raise BadInput(f"this browser already has {self.max_open_per_session} open rides; wait until one "
                           f"ends or cancel one", "too_many_rides")

    def add_ride(self, session: Session, accepted: RideAccepted, pickup: Location, dropoff: Location,
                 passengers: int, secret: str) -> Ride:
        """Follow a ride the dispatcher accepted for ``session`` (its events so far are applied at once)."""
        now = self.clock()
        ride = self.rides.get(accepted.ride_id)
        if ride is None or ride.owner is not session:
            ride = Ride(ride_id=accepted.ride_id, request_id=accepted.request_id, pickup=pickup, dropoff=dropoff,
                        passengers=passengers, secret=secret, owner=session, created_ts=now)
            self.rides[ride.ride_id] = ride
            session.rides[ride.ride_id] = ride
        if ride.event_index < 0:
            ride.state = accepted.state
            ride.cart_id = accepted.cart_id
            self._set_eta(ride, accepted.eta_s, now)
            ride.queue_position = accepted.queue_position
            ride.updated_ts = now
            ride.needs_status = accepted.state in schemas.TERMINAL_RIDE_STATES  # a repeated request of an old ride
        for _, ev in [p for p in self._pending if p[1].ride_id == ride.ride_id]:
            self.on_event(ev)
        self.dirty = True
        return ride

    # --- what the dispatcher says -----------------------------------------------------------------------------
    def on_event(self, ev: RideEvent) -> Ride | None:
        """Apply a ride event; return the ride if it changed (None for rides not followed or old events)."""
        now = self.clock()
        ride = self.rides.get(ev.ride_id)
        if ride is None:
            while self._pending and self._pending[0][0] < now - PENDING_EVENT_S:
                self._pending.popleft()
            self._pending.append((now, ev))
            return None
        if ev.event_index <= ride.event_index:
            return None
        if ride.event_index >= 0 and ev.event_index > ride.event_index + 1:
            ride.needs_status = True  # missed one: the history will say what
        self._transition(ride, ev.state, ev.event_index, ev.cart_id, ev.reason, now)
        self._set_eta(ride, ev.eta_s, now)
        ride.via, ride.event_ts = "event", ev.ts
        return ride

    def on_status(self, st: RideStatus) -> Ride | None:
        """Apply a status reply (the ride's current state and full history); return the ride if followed."""
        ride = self.rides.get(st.ride_id)
        if ride is None:
            return None
        now = self.clock()
        index = len(st.history) - 1 if st.history else ride.event_index
        ride.needs_status = False
        if index >= ride.event_index:
            if index > ride.event_index:
                ride.via = "status"
            self._transition(ride, st.state, index, st.cart_id, st.reason, now)
            self._set_eta(ride, st.eta_s, now)
        return ride

    def forget_ride(self, ride_id: str, reason: str) -> Ride | None:
        """The dispatcher no longer knows the ride (``unknown_ride``): end it on the page, with the reason."""
        ride = self.rides.get(ride_id)
        if ride is None or ride.ended:
            return None
        self._transition(ride, "failed", ride.event_index + 1, None, reason, self.clock())
        return ride

    def set_queue_positions(self, waiting: list[str]) -> list[Ride]:
        """``waiting``: the site's waiting rides, oldest first. Returns the followed rides whose position changed."""
        changed = []
        position = {rid: i for i, rid in enumerate(waiting)}
        for ride in self.rides.values():
            if ride.state in ("requested", "queued"):
                new = position.get(ride.ride_id)
                if new != ride.queue_position:
                    ride.queue_position = new
                    changed.append(ride)
        return changed

    def _transition(self, ride: Ride, state: str, index: int, cart_id: str | None, reason: str | None,
                    now: float) -> None:
        if state != ride.state:
            ride.queue_position = None if state not in ("requested", "queued") else ride.queue_position
        ride.state = state
        ride.event_index = index
        ride.cart_id = cart_id
        ride.reason = reason
        ride.updated_ts = now
        if ride.ended and ride.ended_at is None:
            ride.ended_at = now
            self.dirty = True

    def _set_eta(self, ride: Ride, eta_s: float | None, now: float) -> None:
        ride.eta_s = eta_s
        ride.eta_at = now

    def set_pose(self, cart_id: str, pose: Pose) -> None:
        self.poses[cart_id] = pose

    # --- what the page is shown -------------------------------------------------------------------------------
    def eta_now(self, ride: Ride) -> float | None:
        """Simulated seconds until the cart reaches the pickup (or the drop-off, on board), counted down."""
        if ride.eta_s is None or ride.ended:
            return None
        return max(0.0, ride.eta_s - (self.clock() - ride.eta_at) * self.speedup)

    def distance_to_pickup(self, ride: Ride) -> float | None:
        pose = self.poses.get(ride.cart_id) if ride.cart_id else None
        target = self.map.point(ride.pickup)
        if pose is None or target is None:
            return None
        return math.hypot(pose.x - target[0], pose.y - target[1])

    def phase(self, ride: Ride) -> str:
        return words.phase(ride.state, self.eta_now(ride), self.distance_to_pickup(ride))

    def view(self, ride: Ride) -> dict:
        """The ride as the page shows it (JSON)."""
        ph = self.phase(ride)
        cart = cart_label(ride.cart_id)
        head, detail = words.headline(ride.state, ph, cart, self.map.label(ride.pickup), self.map.label(ride.dropoff),
                                      ride.queue_position, ride.reason)
        eta = self.eta_now(ride)
        pose = self.poses.get(ride.cart_id) if ride.cart_id and self.shows_cart(ride) else None
        return {"ride_id": ride.ride_id, "state": ride.state, "phase": ph, "headline": head, "detail": detail,
                "cart_id": ride.cart_id, "cart_label": cart, "eta_s": None if eta is None else round(eta, 1),
                "eta_rate": self.speedup, "pickup": self.map.location_json(ride.pickup),
                "dropoff": self.map.location_json(ride.dropoff), "passengers": ride.passengers,
                "cancellable": ride.cancellable, "ended": ride.ended, "reason": ride.reason,
                "queue_position": ride.queue_position, "updated_ts": ride.updated_ts, "created_ts": ride.created_ts,
                "event_index": ride.event_index, "via": ride.via, "event_ts": ride.event_ts,
                "pose": pose.to_json(ride.cart_id) if pose else None}

    @staticmethod
    def shows_cart(ride: Ride) -> bool:
        """The cart is shown from assignment until the rider is set down (not before, not after)."""
        return ride.cart_id is not None and ride.state in ("assigned", "to_pickup", "boarding", "to_dropoff",
                                                           "stranded")

    def session_rides(self, session: Session) -> list[Ride]:
        return sorted(session.rides.values(), key=lambda r: r.created_ts)

    def carts_wanted(self) -> set[str]:
        """Carts whose pose some page needs now."""
        return {r.cart_id for r in self.rides.values() if self.shows_cart(r)}

    def rides_of_cart(self, cart_id: str) -> list[Ride]:
        return [r for r in self.rides.values() if r.cart_id == cart_id and self.shows_cart(r)]

    def open_rides(self) -> list[Ride]:
        return [r for r in self.rides.values() if not r.ended]

    # --- housekeeping -----------------------------------------------------------------------------------------
    def expire(self) -> None:
        """Stop following rides that ended long ago; forget idle sessions that own nothing open."""
        now = self.clock()
        for ride in [r for r in self.rides.values() if r.ended_at is not None and now - r.ended_at > self.ended_keep_s]:
            del self.rides[ride.ride_id]
            ride.owner.rides.pop(ride.ride_id, None)
            self.dirty = True
        for cookie, session in list(self.by_cookie.items()):
            if now - session.seen > self.idle_session_s and not session.open_rides():
                del self.by_cookie[cookie]
                self.dirty = True
        wanted = self.carts_wanted()
        for cart in [c for c in self.poses if c not in wanted]:
            del self.poses[cart]

    def save(self, path: Path) -> None:
        """Write sessions and their rides (with secrets) to ``path``, readable by its owner only."""
        sessions: dict[str, dict] = {}
        for cookie, s in self.by_cookie.items():
            entry = sessions.setdefault(s.key, {"created": s.created, "seen": s.seen, "cookies": [], "rides": [],
                                                "request_secrets": dict(s.request_secrets)})
            entry["cookies"].append(cookie)
        for r in self.rides.values():
            if r.owner.key in sessions:
                sessions[r.owner.key]["rides"].append({
                    "ride_id": r.ride_id, "request_id": r.request_id, "pickup": r.pickup.to_wire(),
                    "dropoff": r.dropoff.to_wire(), "passengers": r.passengers, "secret": r.secret,
                    "state": r.state, "created_ts": r.created_ts, "ended_at": r.ended_at})
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump({"version": 1, "sessions": sessions}, f)
        os.replace(tmp, path)
        self.dirty = False

    def load(self, path: Path) -> int:
        """Read what :meth:`save` wrote; the rides come back with ``needs_status``. Returns the rides loaded."""
        data = json.loads(Path(path).read_text())
        n = 0
        for key, entry in data.get("sessions", {}).items():
            session = Session(key=str(key), created=float(entry["created"]), seen=float(entry["seen"]),
                              request_secrets={str(k): str(v) for k, v in entry.get("request_secrets", {}).items()})
            for cookie in entry.get("cookies", []):
                self.by_cookie[str(cookie)] = session
            for r in entry.get("rides", []):
                ride = Ride(ride_id=schemas.check_id(r["ride_id"], "ride_id"), request_id=r["request_id"],
                            pickup=schemas.messages.check_location(r["pickup"], "pickup"),
                            dropoff=schemas.messages.check_location(r["dropoff"], "dropoff"),
                            passengers=int(r["passengers"]), secret=str(r["secret"]), owner=session,
                            state=str(r["state"]), created_ts=float(r["created_ts"]), ended_at=r.get("ended_at"),
                            needs_status=r.get("ended_at") is None)
                self.rides[ride.ride_id] = ride
                session.rides[ride.ride_id] = ride
                n += 1
        self.dirty = False
        return n
