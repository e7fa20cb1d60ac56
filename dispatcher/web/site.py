"""fleet-web's Zenoh edge: one client session to the site, opened in the background and kept for the process.

What it uses of the protocol (docs/protocol.md; the web role of deploy/ allows exactly this):
- queries through :class:`dispatcher.ride_cli.Client`: ``api/ride/request``, ``api/ride/cancel`` (with the ride's
  secret), ``api/ride/status``, ``api/fleet/status`` (queue positions of waiting rides);
- a subscriber on ``ride/*/event`` (only events of followed rides are decoded);
- a liveliness subscriber on ``dispatcher/alive`` (with history): the site is *up* while that token exists;
- one subscriber on ``cart/{cart_id}/pose`` per cart some page follows (declared and undeclared as rides come and go).

Zenoh runs its callbacks on its own threads: ride events and liveliness changes are handed to the asyncio loop with
``call_soon_threadsafe``; poses only replace the newest pose per cart under a lock, and the server takes them at its
own rate (:meth:`SiteLink.take_poses`). Every payload is validated; a malformed one is dropped, logged and counted.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

import schemas
from cart_agent.zenoh_session import SessionError, open_session
from schemas import Pose, RideEvent

from ..ride_cli import Client
from .rides import Pose as PagePose

log = logging.getLogger(__name__)


class SiteLink:
    """The site as fleet-web sees it: a Zenoh client session, the dispatcher's presence, events and poses."""

    def __init__(self, settings: list[tuple[str, Any]], config_file: str | Path | None, site: str,
                 loop: asyncio.AbstractEventLoop, on_event: Callable[[RideEvent], None],
                 on_presence: Callable[[bool], None], timeout: float = 5.0, sender: str = "fleet-web"):
        self.settings = settings
        self.config_file = config_file
        self.keys = schemas.Keys(site)
        self.loop = loop
        self.on_event = on_event
        self.on_presence = on_presence
        self.timeout = timeout
        self.sender = sender
        self.session: zenoh.Session | None = None
        self.client: Client | None = None
        self.error: str | None = None  # why the session could not be opened (bad config), for the log and /healthz
        self.counters = {"bad_messages": 0, "events": 0, "poses": 0}
        self._lock = threading.Lock()
        self._poses: dict[str, PagePose] = {}
        self._pose_subs: dict[str, Any] = {}
        self._wanted: set[str] = set()
        self._entities: list[Any] = []
        self._closed = False
        self._thread = threading.Thread(target=self._open, name="zenoh-open", daemon=True)

    @property
    def ready(self) -> bool:
        return self.client is not None

    def start(self) -> None:
        self._thread.start()

    def _open(self) -> None:
        """Open the session (waiting for the router as long as it takes), then declare the subscribers."""
        try:
            session = open_session(self.settings, self.config_file, what="the site router")
        except SessionError as exc:
            self.error = str(exc)
            log.error("fleet-web cannot open its Zenoh session: %s", exc)
            return
        with self._lock:
            if self._closed:
                session.close()
                return
            self.session = session
            self._entities = [
                session.declare_subscriber(self.keys.all_ride_events, self._on_ride_event),
                session.liveliness().declare_subscriber(self.keys.dispatcher_alive, self._on_alive, history=True),
            ]
            self.client = Client(session, self.keys.site, timeout=self.timeout, sender=self.sender)
            for cart in self._wanted:
                self._declare_pose(cart)
        log.info("connected to the site %s", self.keys.site)

    # --- callbacks (Zenoh threads) ----------------------------------------------------------------------------
    def _on_ride_event(self, sample: zenoh.Sample) -> None:
        try:
            ride_id = self.keys.ride_of(str(sample.key_expr))
            ev = schemas.decode(sample.payload.to_bytes(), expect=RideEvent)
            if ev.ride_id != ride_id:
                raise schemas.SchemaError(f"ride_id {ev.ride_id!r} does not match its key", "ride_id")
        except schemas.SchemaError as exc:
            self.counters["bad_messages"] += 1
            log.warning("dropped a malformed ride event on %s: %s", sample.key_expr, exc)
            return
        self.counters["events"] += 1
        self.loop.call_soon_threadsafe(self.on_event, ev)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        up = sample.kind != zenoh.SampleKind.DELETE
        self.loop.call_soon_threadsafe(self.on_presence, up)

    def _on_pose(self, cart_id: str):
        def cb(sample: zenoh.Sample) -> None:
            try:
                pose = schemas.decode(sample.payload.to_bytes(), expect=Pose)
                if pose.cart_id != cart_id:
                    raise schemas.SchemaError(f"cart_id {pose.cart_id!r} does not match its key", "cart_id")
            except schemas.SchemaError as exc:
                self.counters["bad_messages"] += 1
                log.warning("dropped a malformed pose on %s: %s", sample.key_expr, exc)
                return
            self.counters["poses"] += 1
            with self._lock:
                self._poses[cart_id] = PagePose(pose.x, pose.y, pose.heading, pose.speed, pose.ts)

        return cb

    # --- poses ------------------------------------------------------------------------------------------------
    def want_carts(self, carts: set[str]) -> None:
        """Follow the poses of exactly these carts (subscribe to the new ones, drop the others)."""
        with self._lock:
            self._wanted = set(carts)
            if self.session is None:
                return
            for cart in [c for c in self._pose_subs if c not in carts]:
                sub = self._pose_subs.pop(cart)
                with contextlib.suppress(Exception):
                    sub.undeclare()
                self._poses.pop(cart, None)
            for cart in carts:
                if cart not in self._pose_subs:
                    self._declare_pose(cart)

    def _declare_pose(self, cart: str) -> None:
        self._pose_subs[cart] = self.session.declare_subscriber(self.keys.pose(cart), self._on_pose(cart))

    def take_poses(self) -> dict[str, PagePose]:
        """The poses that arrived since the last call (the newest per cart)."""
        with self._lock:
            poses, self._poses = self._poses, {}
        return poses

    def followed_carts(self) -> int:
        return len(self._pose_subs)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            session, self.session, self.client = self.session, None, None
            self._pose_subs.clear()
        if session is not None:
            session.close()
