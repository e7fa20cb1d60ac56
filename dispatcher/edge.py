"""The dispatcher's Zenoh edge: queryables, presence, telemetry in; journal, orders, events, replies out.

All decisions are the core's (:mod:`dispatcher.core`); this module only moves bytes. Zenoh callbacks run on
their own threads and only enqueue; one main loop decodes, calls the core, writes the journal (committed before
anything else of the batch leaves), then publishes orders and ride events (BLOCK) and replies. Poses are taken
in by their own callback (only the newest matters, and it decides nothing by itself). A malformed or hostile
payload is rejected, logged and counted; nothing a client sends can raise out of the loop or stall it (the event
queue is bounded; when it is full, queries are answered "unavailable" at once).

Two roles, on one session or two (:mod:`dispatcher.sessions`): the *fleet* role talks to the carts (orders,
states, poses, liveliness), the *rider* role answers the queryables and publishes ride events. A session that
is locked out (no router for a while although the router is up: its id is held by someone else) is replaced by a
new one with a fresh id; its entities are declared again on it and the router is told (``dispatcher/clash``).

Ride events go out through one Zenoh *advanced publisher* per ride (``zenoh.ext``): it keeps the ride's last
events for late subscribers (history), numbers them and sends a heartbeat so that an advanced subscriber notices
and recovers what it missed. To plain subscribers they are ordinary puts on ``ride/{ride_id}/event``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable

import zenoh
import zenoh.ext as zext

import schemas
from cart_agent.zenoh_session import zenoh_reason
from schemas import (
    CartState,
    FleetStatusQuery,
    FleetSummaryQuery,
    OpsCommand,
    Pose,
    RideCancel,
    RideRejected,
    RideRequest,
    RideStatusQuery,
    SessionClash,
)

from .core import FREEZE_S, Dispatcher, Persist, PublishEvent, PublishOrder, Reply
from .errors import JournalError
from .journal import Journal
from .sessions import Link

log = logging.getLogger(__name__)

ENCODING = "application/msgpack"
MAX_QUEUE = 5000
SNAPSHOT_S = 0.5  # (wall) how often the fleet status that plain fleet queries are answered from is refreshed
SNAPSHOT_MAX_AGE_S = 5.0  # (wall) an older snapshot is not served: the query waits for the loop
BUSY_S = 0.2  # (wall) a loop step longer than this so far: plain fleet queries are answered from the snapshot
# query kind -> (key attribute of schemas.Keys, message type expected)
QUERIES = {"request": ("ride_request", RideRequest), "cancel": ("ride_cancel", RideCancel),
           "status": ("ride_status", RideStatusQuery), "fleet": ("fleet_status", FleetStatusQuery),
           "summary": ("fleet_summary", FleetSummaryQuery), "ops_cancel": ("ops_ride_cancel", RideCancel),
           "ops_status": ("ops_ride_status", RideStatusQuery), "ops_command": ("ops_command", OpsCommand)}
NO_PAYLOAD_OK = {"fleet": FleetStatusQuery, "summary": FleetSummaryQuery}  # an empty query means the defaults
EVENT_CACHE = 64  # events an advanced ride publisher keeps for late or cut-off subscribers (a ride has ~7)
EVENT_HEARTBEAT_S = 1.0  # how often it tells subscribers its last event number (they notice what they missed)
EVENT_LINGER_S = 300.0  # a ride's publisher (and its history) stays this long after the ride ended
MAX_EVENT_PUBLISHERS = 3000
WATCH_S = 0.5  # how often the sessions are checked for a lock-out
TWIN_WINDOW_S = 10.0


class TwinWatch:
    """Spots two agent processes running as one cart id: their CartStates interleave two boot ids.

    A cart agent refuses to start when its id is already online (``fleet-cart`` exit 4), but two started at the
    same moment both get through. A new boot id alone is a restart (the old agent stopped); a boot id reporting
    again after another took over means two agents at once. Then the one heard first is believed, the other's
    states are refused for as long as it keeps reporting, and :meth:`check` says so once per pair.
    """

    def __init__(self, window_s: float = TWIN_WINDOW_S):
        self.window_s = window_s
        self.trusted: dict[str, str] = {}  # cart -> the boot id whose states are used
        self.seen: dict[str, dict[str, list[float]]] = {}  # cart -> boot id -> [first seen, last seen]
        self.told: set[tuple[str, str, str]] = set()

    def check(self, cart_id: str, boot_id: str, now: float) -> tuple[bool, str | None]:
        """(use this report?, the trusted boot id when a twin was found for the first time, else None)."""
        seen = self.seen.setdefault(cart_id, {})
        for b in [b for b, (_, last) in seen.items() if now - last > self.window_s]:
            del seen[b]
        times = seen.setdefault(boot_id, [now, now])
        times[1] = now
        trusted = self.trusted.get(cart_id)
        if trusted is None or trusted not in seen or trusted == boot_id:
            self.trusted[cart_id] = boot_id
            return True, None
        if times[0] == now and len(seen) == 2:  # a new boot id: the agent restarted (for now)
            self.trusted[cart_id] = boot_id
            return True, None
        first = min(seen, key=lambda b: seen[b][0])  # two agents: believe the one heard first
        self.trusted[cart_id] = first
        key = (cart_id, *sorted(seen))
        news = key not in self.told
        self.told.add(key)
        return boot_id == first, first if news else None


class DispatcherNode:
    """Runs the core over open sessions until ``stop`` is set. ``viz`` (optional) gets a snapshot per tick.

    ``session`` is the fleet session; ``rider`` (default: the same) the riders' one. Each may be a
    :class:`~dispatcher.sessions.Link` (re-opened with a fresh id when locked out) or a bare session. ``client``:
    a client of the site router (not the router itself): the fleet session's link to it is watched."""

    def __init__(self, session: zenoh.Session | Link, keys: schemas.Keys, core: Dispatcher, journal: Journal,
                 viz=None, tick_s: float = 0.1, on_tick: Callable[[float], None] | None = None,
                 rider: zenoh.Session | Link | None = None, client: bool = False,
                 on_serving: Callable[[], None] | None = None):
        self.fleet = session if isinstance(session, Link) else Link("fleet", session)
        if rider is None:
            self.rider = self.fleet
        else:
            self.rider = rider if isinstance(rider, Link) else Link("rider", rider)
        self.keys = keys
        self.core = core
        self.journal = journal
        self.viz = viz
        self.tick_s = tick_s
        self.on_tick = on_tick
        self.on_serving = on_serving  # called once every key is declared, before the first event is handled
        self.events: queue.Queue = queue.Queue(MAX_QUEUE)
        self.stamp = core.stamp  # one sender, one sequence
        self.rejected = 0
        self.twins = TwinWatch()
        self.fatal: str | None = None
        self.loop_busy_s = 0.0
        self.client = client
        # A plain fleet-status query is answered from the latest snapshot (taken after the journal commit of the
        # loop step it describes), in the Zenoh callback, so it is answered at once even while the loop works.
        self._snapshot: tuple[float, bytes | None] = (-1e18, None)
        self._busy_since: float | None = None  # monotonic start of the loop step under way (None: waiting)
        self._entities: dict[str, list] = {"fleet": [], "rider": []}
        self._event_pubs: dict[str, object] = {}  # ride id -> its advanced publisher (insertion order = age)
        self._event_ended: dict[str, float] = {}  # ride id -> monotonic time its last (terminal) event went out

    @property
    def session(self) -> zenoh.Session:
        """The fleet session (orders, carts)."""
        return self.fleet.session

    def _links(self) -> list[tuple[Link, tuple[str, ...]]]:
        if self.rider is self.fleet:
            return [(self.fleet, ("fleet", "rider"))]
        return [(self.fleet, ("fleet",)), (self.rider, ("rider",))]

    # --- callbacks (zenoh threads): enqueue only ------------------------------------------------------------
    def _enqueue(self, item) -> bool:
        try:
            self.events.put_nowait(item)
            return True
        except queue.Full:
            return False

    def _take_snapshot(self) -> None:
        try:
            payload = schemas.encode(self.stamp(self.core.fleet_snapshot(snapshot=True, now=time.time())))
        except Exception:  # never let the snapshot stop the loop; queries then go through the loop
            log.exception("could not take the fleet snapshot")
            payload = None
        self._snapshot = (time.monotonic(), payload)

    def _fast_fleet(self, query: zenoh.Query) -> bool:
        """While the loop is busy with a long step, answer a fleet-status query for open rides from the snapshot,
        if it is fresh enough; False otherwise (then the loop answers it, exactly, as soon as it gets to it)."""
        busy = self._busy_since
        if busy is None or time.monotonic() - busy < BUSY_S:
            return False
        taken, payload = self._snapshot
        if payload is None or time.monotonic() - taken > SNAPSHOT_MAX_AGE_S:
            return False
        if any(not k.startswith("_") for k in dict(query.parameters)):
            return False  # the loop refuses it (bad_request)
        data = query.payload
        if data is not None and len(data) > 0:
            try:
                msg = schemas.decode(data.to_bytes(), expect=FleetStatusQuery) if len(data) <= schemas.MAX_PAYLOAD \
                    else None
            except schemas.SchemaError:
                return False  # the loop answers it (bad_request, counted)
            if msg is None or msg.include_finished:
                return False
        try:
            with query:
                query.reply(query.key_expr, payload, encoding=ENCODING)
        except zenoh.ZError as exc:
            log.debug("fleet reply failed (the querier may have gone): %s", exc)
        return True

    def _on_query(self, kind: str):
        def cb(query: zenoh.Query):
            if kind == "fleet" and self._fast_fleet(query):
                return
            if not self._enqueue(("query", kind, query)):
                msg = self.stamp(RideRejected(code="unavailable", message="the dispatcher is overloaded; retry in a "
                                              "few seconds"))
                with query:
                    query.reply_err(schemas.encode(msg), encoding=ENCODING)

        return cb

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._enqueue(("alive", str(sample.key_expr), sample.kind != zenoh.SampleKind.DELETE))

    def _on_state(self, sample: zenoh.Sample) -> None:
        size = len(sample.payload)
        payload = sample.payload.to_bytes() if size <= schemas.MAX_PAYLOAD else None
        self._enqueue(("state", str(sample.key_expr), payload, size))

    # --- declarations -------------------------------------------------------------------------------------
    def _declare(self, role: str, s: zenoh.Session) -> None:
        """Declare a role's entities on session ``s`` (again after it was re-opened)."""
        entities = self._entities[role] = []
        if role == "fleet":
            entities.append(s.liveliness().declare_token(self.keys.dispatcher_alive))
            entities.append(s.liveliness().declare_subscriber(self.keys.all_carts_alive, self._on_alive, history=True))
            entities.append(s.declare_subscriber(self.keys.all_states, self._on_state))
            entities.append(s.declare_subscriber(self.keys.all_poses, self._on_pose))
        else:
            for kind, (attr, _) in QUERIES.items():
                entities.append(s.declare_queryable(getattr(self.keys, attr), self._on_query(kind)))
            self._event_pubs.clear()  # they belonged to the old session (closing it undeclares them)
            self._event_ended.clear()

    def _undeclare(self, role: str) -> None:
        for e in reversed(self._entities[role]):
            with contextlib.suppress(zenoh.ZError):
                e.undeclare()
        self._entities[role] = []
        if role == "rider":
            for pub in self._event_pubs.values():
                with contextlib.suppress(zenoh.ZError):
                    pub.undeclare()
            self._event_pubs.clear()

    def _watch_links(self) -> None:
        """Replace a locked-out session by a fresh one (its entities declared again) and tell the router."""
        for link, roles in self._links():
            new = link.watch()
            if new is None:
                continue
            for role in roles:
                self._undeclare(role)
            try:
                for role in roles:
                    self._declare(role, new)
            except zenoh.ZError as exc:
                log.warning("%s session: declaring on the new session failed (%s); keeping the old one", link.name, exc)
                for role in roles:
                    self._undeclare(role)
                with contextlib.suppress(zenoh.ZError):
                    new.close()
                for role in roles:
                    self._declare(role, link.session)
                continue
            old_id, new_id, down = link.adopt(new)
            self.core.count("sessions_reopened")
            log.warning("%s session %s had no router for %.1f s while the router took a new session at once: its id "
                        "is probably held by another client (the router's log names it); now serving as %s",
                        link.name, old_id, down, new_id)
            report = self.stamp(SessionClash(session=link.name, old_id=old_id, new_id=new_id,
                                             locked_out_s=min(down, 1.0e7)))
            self._put(self.keys.dispatcher_clash, schemas.encode(report))

    # --- main loop ----------------------------------------------------------------------------------------
    def _check_frozen(self, last_wall: float, last_cpu: float) -> tuple[float, float]:
        """Tell the core it was frozen when more wall time than CPU time (of the whole process) went by since
        (``last_wall``, ``last_cpu``), beyond a queue wait; returns the new reference (monotonic s, CPU s)."""
        wall, cpu = time.monotonic(), time.process_time()
        gap = (wall - last_wall) - (cpu - last_cpu)
        if gap > FREEZE_S + 0.2:
            self._execute(self.core.resumed(time.time(), gap))
        return wall, cpu

    def run(self, stop: threading.Event) -> None:
        try:
            for link, roles in self._links():
                for role in roles:
                    self._declare(role, link.session)
            log.info("dispatcher %s serving site %s (fleet session %s%s)", self.core.cfg.dispatcher_id, self.keys.site,
                     self.fleet.session.info.zid(),
                     "" if self.rider is self.fleet else f", rider session {self.rider.session.info.zid()}")
            print("READY", flush=True)
            if self.on_serving is not None:
                self.on_serving()
            next_tick = time.monotonic()
            next_watch = next_tick + WATCH_S
            last_wall, last_cpu = time.monotonic(), time.process_time()
            while not stop.is_set() and self.fatal is None:
                # Not running although not waiting either (wall time passed, no CPU time, beyond the queue wait):
                # frozen (SIGSTOP) or starved; what came and went meanwhile needs re-learning. The whole process's
                # CPU time: a loop that waits for the planner's warm-up thread (an import it is running, the GIL)
                # is not frozen, the process works meanwhile.
                last_wall, last_cpu = self._check_frozen(last_wall, last_cpu)
                if self.client:  # our own (fleet) session's link to the router: blind while it is down
                    self._execute(self.core.set_blind(not self.fleet.connected(), time.time()))
                timeout = max(0.0, next_tick - time.monotonic())
                batch = []
                try:
                    batch.append(self.events.get(timeout=min(timeout, 0.2)))
                    while len(batch) < 256:
                        batch.append(self.events.get_nowait())
                except queue.Empty:
                    pass
                # Again before the batch is handled: a process stopped while it waited must not act (match, route)
                # on what it knew before the stop while it works off what came meanwhile (chaos run: a ride assigned
                # through a cart lost during a 6 s SIGSTOP, 2 s before the check at the top of the next step).
                last_wall, last_cpu = self._check_frozen(last_wall, last_cpu)
                t0 = time.perf_counter()
                self._busy_since = time.monotonic()
                now = time.time()
                commands = []
                self.core.begin_work()
                for item in batch:
                    t = time.perf_counter()
                    commands += self._handle(item, now)
                    self._spent(f"loop_{item[0]}_s", t)
                self.core.end_work()
                if time.monotonic() >= next_tick:
                    next_tick += self.tick_s
                    if time.monotonic() - next_tick > 1.0:
                        next_tick = time.monotonic()  # fell far behind: do not try to catch up
                    t = time.perf_counter()
                    commands += self._guarded("tick", self.core.tick, now)
                    self._spent("loop_tick_s", t)
                    if self.journal.writes:
                        self.core.metrics["journal_commit_ms_mean"] = self.journal.commit_ms / max(self.journal.batches, 1)
                    self.core.metrics["loop_busy_s"] = self.loop_busy_s
                    if self.viz is not None:
                        t = time.perf_counter()
                        self._guarded("rerun logging", self.viz.log_tick, self.core, now)
                        self._spent("loop_rerun_s", t)
                    if self.on_tick is not None:
                        self.on_tick(now)
                t = time.perf_counter()
                self._execute(commands)
                self._spent("loop_journal_publish_s", t)
                if time.monotonic() - self._snapshot[0] >= SNAPSHOT_S:
                    t = time.perf_counter()
                    self._take_snapshot()
                    self._spent("loop_snapshot_s", t)
                if time.monotonic() >= next_watch:
                    next_watch = time.monotonic() + WATCH_S
                    self._guarded("session watch", self._watch_links)
                    self._expire_event_publishers()
                self._busy_since = None
                self.loop_busy_s += time.perf_counter() - t0
        finally:
            self._undeclare("rider")
            self._undeclare("fleet")
            self._drain_unanswered()

    def _spent(self, metric: str, since: float) -> None:
        """Add the wall time since ``since`` (perf_counter) to a metric of the main loop's parts (FleetStatus)."""
        m = self.core.metrics
        m[metric] = m.get(metric, 0.0) + (time.perf_counter() - since)

    def _guarded(self, what: str, fn, *args):
        """Run a periodic step; a bug in it is logged and counted, and the site keeps running."""
        try:
            return fn(*args) or []
        except JournalError:
            raise
        except Exception:
            log.exception("internal error in %s", what)
            self.core.count("internal_errors")
            return []

    def _on_pose(self, sample: zenoh.Sample) -> None:
        """A pose is validated and taken in right here, in its Zenoh callback, not queued for the main loop: only
        the newest pose matters and it decides nothing by itself (the core reads it when it plans), so the
        dispatcher's view of a cart stays fresh even while its loop is busy planning (a pose replaces a cart's
        immutable Pose object and a float: safe against the loop, which only reads them)."""
        t = time.perf_counter()
        try:
            size = len(sample.payload)
            if size > schemas.MAX_PAYLOAD:
                raise schemas.SchemaError(f"{size} bytes is over the {schemas.MAX_PAYLOAD} byte limit")
            pose = schemas.decode(sample.payload.to_bytes(), expect=Pose)
            if pose.cart_id != self.keys.cart_of(str(sample.key_expr)):
                raise schemas.SchemaError("cart_id does not match the key it was published on", "cart_id")
        except schemas.SchemaError as exc:
            self._count_bad("pose", exc)
            return
        try:
            self.core.cart_pose(pose, time.time())
        except Exception:  # a bug must not silence the poses: log it, count it, go on
            log.exception("internal error taking in a pose")
            self.core.count("internal_errors")
        self._spent("loop_poses_s", t)

    def _count_bad(self, what: str, exc, count: bool = True) -> None:
        self.rejected += 1
        if count:
            self.core.count("bad_messages")
        if self.rejected <= 20 or self.rejected % 1000 == 0:
            log.warning("rejected a malformed %s (%d so far): %s", what, self.rejected, exc)

    def _handle(self, item, now: float) -> list:
        kind = item[0]
        try:
            if kind == "query":
                return self._handle_query(item[1], item[2], now)
            if kind == "alive":
                try:
                    cart = self.keys.cart_of(item[1])
                except schemas.SchemaError as exc:
                    self._count_bad("liveliness token", exc)
                    return []
                return self.core.cart_online(cart, now) if item[2] else self.core.cart_offline(cart, now)
            if kind == "state":
                _, key, payload, size = item
                if payload is None:
                    self._count_bad("cart state", f"{size} bytes is over the {schemas.MAX_PAYLOAD} byte limit")
                    return []
                try:
                    st = schemas.decode(payload, expect=CartState)
                    if st.cart_id != self.keys.cart_of(key):
                        raise schemas.SchemaError("cart_id does not match the key it was published on", "cart_id")
                except schemas.SchemaError as exc:
                    self._count_bad("cart state", exc)
                    return []
                use, trusted = self.twins.check(st.cart_id, st.boot_id, now)
                if trusted is not None:
                    other = st.boot_id if st.boot_id != trusted else "another"
                    text = (f"two agents report as {st.cart_id} (boot ids {trusted} and {other}): the reports of "
                            f"{trusted}, heard first, are used and the other's are refused; stop one of them (they "
                            "both take this cart's orders)")
                    log.error("%s", text)
                    self.core.count("duplicate_carts")
                    self.core.notice(now, "error", text)
                if not use:
                    self.core.count("duplicate_reports")
                    return []
                return self.core.cart_state(st, now)
        except JournalError:
            raise
        except Exception:  # a bug must not take the site down: log it, keep serving
            log.exception("internal error handling %s", kind)
            self.core.count("internal_errors")
            if kind == "query":
                self._reply(item[2], self.stamp(RideRejected(code="internal", message="internal dispatcher error; "
                                                             "the operator has been told")), ok=False)
        return []

    def _handle_query(self, kind: str, query: zenoh.Query, now: float) -> list:
        payload = query.payload
        expected = QUERIES[kind][1]
        if payload is not None and len(payload) == 0:
            payload = None  # an empty payload (some clients send one with an encoding) is no payload
        raw = payload.to_bytes() if payload is not None and len(payload) <= schemas.MAX_PAYLOAD else None
        ids = schemas.readable_ids(raw) if raw is not None else {}
        unused = sorted(k for k in dict(query.parameters) if not k.startswith("_"))  # _x: Zenoh's own
        if unused:
            self._count_bad("query", f"selector parameters {unused}", count=False)
            return self.core.bad_request(query, f"selector parameters are not used ({', '.join(unused)[:200]}): query "
                                         f"the plain key and put every field in the {expected.TYPE} payload", now,
                                         **ids)
        if payload is None:
            if kind in NO_PAYLOAD_OK:
                return self._dispatch_query(kind, NO_PAYLOAD_OK[kind](), query, now)
            self._count_bad("query", "empty payload", count=False)  # core.bad_request counts it
            return self.core.bad_request(query, f"empty query: send a msgpack {expected.TYPE} message", now)
        if raw is None:
            size = len(payload)
            self._count_bad("query", f"{size} bytes", count=False)
            return self.core.bad_request(query, f"payload of {size} bytes is over the {schemas.MAX_PAYLOAD} limit", now)
        try:
            msg = schemas.decode(raw, expect=expected)
        except schemas.SchemaError as exc:
            self._count_bad("query", exc, count=False)
            return self.core.bad_request(query, f"not a valid {expected.TYPE} message: {exc}", now, **ids)
        return self._dispatch_query(kind, msg, query, now)

    def _dispatch_query(self, kind: str, msg, query, now: float) -> list:
        # api/ops/** is reserved to operators by the site's access control (deploy/): no secret is checked there
        if kind == "ops_cancel":
            return self.core.cancel(msg, query, now, operator=True)
        if kind == "ops_status":
            return self.core.ride_status(msg, query, now, operator=True)
        handler = {"request": self.core.request, "cancel": self.core.cancel, "status": self.core.ride_status,
                   "fleet": self.core.fleet_status, "summary": self.core.fleet_summary,
                   "ops_command": self.core.ops_command}[kind]
        return handler(msg, query, now)

    # --- output -------------------------------------------------------------------------------------------
    def _execute(self, commands: list) -> None:
        persists = [c for c in commands if isinstance(c, Persist)]
        try:
            self.journal.apply(persists)
        except JournalError as exc:
            log.critical("%s; refusing to go on without a journal (restart on a writable --db)", exc)
            self.fatal = str(exc)
            for c in commands:
                if isinstance(c, Reply):
                    self._reply(c.token, self.stamp(RideRejected(code="internal", message="the ride journal cannot "
                                                                 "be written; nothing was accepted")), ok=False)
            return
        for c in commands:
            if isinstance(c, PublishOrder):
                self._put(self.keys.order(c.cart_id), schemas.encode(c.order))
            elif isinstance(c, PublishEvent):
                self._publish_event(c.event)
                if self.viz is not None:
                    self.viz.event(c.event, time.time(), self.core.rides.get(c.event.ride_id))
            elif isinstance(c, Reply):
                self._reply(c.token, c.message, c.ok)

    def _put(self, key: str, payload: bytes, session: zenoh.Session | None = None) -> None:
        try:
            (session or self.session).put(key, payload, encoding=ENCODING,
                                          congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as exc:
            log.warning("could not publish on %s: %s", key, zenoh_reason(exc))

    # --- ride events ----------------------------------------------------------------------------------------
    def _event_publisher(self, ride_id: str):
        pub = self._event_pubs.get(ride_id)
        if pub is None:
            block = zenoh.CongestionControl.BLOCK
            try:
                pub = zext.declare_advanced_publisher(
                    self.rider.session, self.keys.ride_event(ride_id), encoding=ENCODING, congestion_control=block,
                    cache=zext.CacheConfig(EVENT_CACHE, replies_config=zext.RepliesConfig(congestion_control=block)),
                    sample_miss_detection=zext.MissDetectionConfig(heartbeat=EVENT_HEARTBEAT_S,
                                                                   sporadic_heartbeat=None))
            except zenoh.ZError as exc:
                log.warning("could not declare the event publisher of %s (%s): plain puts instead", ride_id,
                            zenoh_reason(exc))
                return None
            self._event_pubs[ride_id] = pub
            while len(self._event_pubs) > MAX_EVENT_PUBLISHERS:
                self._drop_event_publisher(next(iter(self._event_ended), None) or next(iter(self._event_pubs)))
        return pub

    def _publish_event(self, event: schemas.RideEvent) -> None:
        payload = schemas.encode(event)
        pub = self._event_publisher(event.ride_id)
        if pub is None:
            self._put(self.keys.ride_event(event.ride_id), payload, self.rider.session)
        else:
            try:
                pub.put(payload, encoding=ENCODING)
            except zenoh.ZError as exc:
                log.warning("could not publish the %s event of %s: %s", event.state, event.ride_id, zenoh_reason(exc))
        if event.state in schemas.TERMINAL_RIDE_STATES:
            self._event_ended.pop(event.ride_id, None)
            self._event_ended[event.ride_id] = time.monotonic()
        else:
            self._event_ended.pop(event.ride_id, None)

    def _drop_event_publisher(self, ride_id: str) -> None:
        self._event_ended.pop(ride_id, None)
        pub = self._event_pubs.pop(ride_id, None)
        if pub is not None:
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()

    def _expire_event_publishers(self) -> None:
        """A ride's publisher (and the history it keeps) goes EVENT_LINGER_S after the ride ended."""
        limit = time.monotonic() - EVENT_LINGER_S
        for ride_id, ended in list(self._event_ended.items()):
            if ended > limit:
                break  # in the order the rides ended
            self._drop_event_publisher(ride_id)

    def _reply(self, query: zenoh.Query, msg: schemas.Message, ok: bool) -> None:
        try:
            with query:
                if ok:
                    query.reply(query.key_expr, schemas.encode(msg), encoding=ENCODING)
                else:
                    query.reply_err(schemas.encode(msg), encoding=ENCODING)
        except zenoh.ZError as exc:
            log.debug("reply failed (the querier may have gone): %s", exc)

    def _drain_unanswered(self) -> None:
        """Answer queries still waiting at shutdown, so no client waits for its timeout."""
        while True:
            try:
                item = self.events.get_nowait()
            except queue.Empty:
                return
            if item[0] == "query":
                self._reply(item[2], self.stamp(RideRejected(code="unavailable", message="the dispatcher is "
                                                             "shutting down; retry in a moment")), ok=False)
