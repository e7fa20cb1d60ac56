"""docs/protocol.md is enough to talk to a site: a rider client and a minimal cart written only from it.

Nothing of fairway's own code is imported here (no schemas, dispatcher, cart_agent or planner): the client and
the cart use ``zenoh``, ``msgpack`` and the standard library, and follow the document's sections (cited as §N).
The real ``fleet-dispatcher`` runs as a subprocess; the cart "drives" by moving its reported position along the
waypoints in steps of a few metres. Test hooks let the cart report a fault or stand still for a while (so that it
really runs behind its schedule), to check what the document says the dispatcher then does.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import queue
import re
import secrets
import threading
import time
import uuid

import msgpack
import zenoh
import zenoh.ext as zext

from .harness import wait_until

SITE = "demo"
PREFIX = f"fairway/{SITE}"  # §2: every key is under fairway/{site}/
ENCODING = "application/msgpack"  # §1
SPEEDUP = 20.0
MAX_PAYLOAD = 1 << 20  # §3
ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:~+=,-]{0,63}\Z")  # §4
TERMINAL = ("completed", "cancelled", "failed")
TRANSITIONS = {  # §7.1
    "requested": ("queued", "cancelled", "failed"),
    "queued": ("assigned", "cancelled", "failed"),
    "assigned": ("to_pickup", "queued", "cancelled", "failed"),
    "to_pickup": ("boarding", "queued", "cancelled", "failed"),
    "boarding": ("to_dropoff", "stranded", "failed"),
    "to_dropoff": ("completed", "stranded", "failed"),
    "stranded": ("assigned", "to_dropoff", "completed", "failed"),
    "completed": (), "cancelled": (), "failed": (),
}
CLUBHOUSE = (500.5, 77.5)  # where the raw cart starts: the clubhouse of the default course (§11), course metres


# --- transport and payloads (§1, §3) ------------------------------------------------------------------------
def open_session(port: int, lease_ms: int | None = None) -> zenoh.Session:
    settings = [("mode", "client"), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False),
                ("connect/endpoints", [f"tcp/127.0.0.1:{port}"]), ("connect/exit_on_failure", False),
                ("connect/retry", {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}),
                ("connect/timeout_ms", -1)]
    if lease_ms is not None:
        settings.append(("transport/link/tx/lease", lease_ms))
    cfg = zenoh.Config()
    for path, value in settings:
        cfg.insert_json5(path, json.dumps(value))
    return zenoh.open(cfg)


class Sender:
    """Fills the envelope (§3): v, type, ts (unix s), seq (per-sender counter from 0), sender (an id)."""

    def __init__(self, sender: str):
        assert ID_RE.match(sender)
        self.sender = sender
        self._seq = 0
        self._lock = threading.Lock()

    def pack(self, type_name: str, **fields) -> bytes:
        with self._lock:
            seq, self._seq = self._seq, self._seq + 1
        msg = {"v": "1.3", "type": type_name, "ts": time.time(), "seq": seq, "sender": self.sender, **fields}
        data = msgpack.packb(msg, use_bin_type=True)
        assert len(data) <= MAX_PAYLOAD
        return data


def _no_ext(code, data):
    raise ValueError(f"msgpack extension type {code} is not allowed")


def unpack(data: bytes, expect: str | None = None) -> dict:
    """Decoding rules 1-3 of §3 (fields are checked where they are used; unknown keys are ignored)."""
    if len(data) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(data)} bytes is over 1 MiB")
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_no_ext)
    except Exception as exc:
        raise ValueError(f"not msgpack: {exc}") from None
    if type(msg) is not dict:
        raise ValueError("not a msgpack map")
    v = msg.get("v")
    if type(v) is not str or not re.fullmatch(r"\d+\.\d+", v) or len(v) > 16:
        raise ValueError(f"bad version {v!r}")
    if v.split(".")[0] != "1":
        raise ValueError(f"major version {v} is not supported")
    if expect is not None and msg.get("type") != expect:
        raise ValueError(f"expected {expect}, got {msg.get('type')!r}")
    return msg


def lifecycle_problems(states: list[str]) -> list[str]:
    problems = [] if states[:1] == ["requested"] else [f"does not start with requested: {states[:2]}"]
    problems += [f"{a} -> {b}" for a, b in itertools.pairwise(states) if b not in TRANSITIONS[a]]
    return problems


# --- the rider client (§6, §7.2, §12) -----------------------------------------------------------------------
class NoDispatcher(Exception):
    pass


class Rider:
    def __init__(self, session: zenoh.Session, name: str = "kiosk-1"):
        self.session = session
        self.out = Sender(name)
        self.secrets: dict[str, str] = {}  # ride id -> the secret it was requested with
        self.lock = threading.Lock()
        self.events: dict[str, dict[int, dict]] = {}
        self.bad_events: list[str] = []  # a callback cannot fail the test (Zenoh swallows its exceptions)
        # §7.2: subscribe to every ride's events before sending a request (the ride id is not known yet).
        self.sub = session.declare_subscriber(f"{PREFIX}/ride/*/event", self._on_event)

    def _on_event(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            ev = unpack(sample.payload.to_bytes(), "ride_event")
            if key != f"{PREFIX}/ride/{ev['ride_id']}/event" or type(ev["event_index"]) is not int:
                raise ValueError(f"{key}: ride_id {ev['ride_id']!r}, event_index {ev['event_index']!r}")
        except (ValueError, KeyError) as exc:
            with self.lock:
                self.bad_events.append(str(exc))
            return
        with self.lock:
            self.events.setdefault(ev["ride_id"], {}).setdefault(ev["event_index"], ev)  # de-duplicated

    def ride_events(self, ride_id: str) -> list[dict]:
        with self.lock:
            got = dict(self.events.get(ride_id, {}))
        return [got[i] for i in sorted(got)]

    def ended(self, ride_id: str) -> bool:
        evs = self.ride_events(ride_id)
        return bool(evs) and evs[-1]["state"] in TERMINAL

    def query(self, api: str, payload: bytes | None, expect: str, timeout: float = 5.0) -> tuple[bool, dict]:
        """(True, answer) for an ok reply, (False, RideRejected) for a refusal; NoDispatcher otherwise (§6)."""
        key = f"{PREFIX}/api/{api}"
        if payload is None:  # §6: no payload at all (only the fleet status answers such a query)
            replies = self.session.get(key, timeout=timeout)
        else:
            replies = self.session.get(key, payload=payload, encoding=ENCODING, timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return True, unpack(reply.ok.payload.to_bytes(), expect)
            try:
                return False, unpack(reply.err.payload.to_bytes(), "ride_rejected")
            except ValueError:
                raise NoDispatcher(f"error reply {reply.err.payload.to_bytes()[:80]!r}") from None
        raise NoDispatcher("no reply")

    def request(self, pickup, dropoff, request_id: str | None = None, **extra) -> tuple[bool, dict]:
        """§5.2: every ride is asked for with a fresh secret (kept for cancelling it), unless ``secret`` is given."""
        extra.setdefault("secret", secrets.token_urlsafe(16))
        payload = self.out.pack("ride_request", request_id=request_id or f"r-{uuid.uuid4().hex[:12]}",
                                pickup=pickup, dropoff=dropoff, **extra)
        ok, reply = self.query("ride/request", payload, "ride_accepted")
        if ok:
            self.secrets[reply["ride_id"]] = extra["secret"]
        return ok, reply

    def cancel(self, ride_id: str, reason: str | None = None, secret: str | None = None,
               operator: bool = False) -> tuple[bool, dict]:
        """§7.3: as the rider (with the ride's secret) on api/ride/cancel, or as an operator on api/ops/ride/cancel."""
        if operator:
            return self.query("ops/ride/cancel", self.out.pack("ride_cancel", ride_id=ride_id, reason=reason),
                              "ride_status")
        payload = self.out.pack("ride_cancel", ride_id=ride_id, reason=reason,
                                secret=secret or self.secrets.get(ride_id))
        return self.query("ride/cancel", payload, "ride_status")

    def status(self, ride_id: str, secret: str | None = None) -> tuple[bool, dict]:
        """§5.2: a ride requested with a secret shows its status only with that secret."""
        payload = self.out.pack("ride_status_query", ride_id=ride_id, secret=secret or self.secrets.get(ride_id))
        return self.query("ride/status", payload, "ride_status")

    def summary(self, pickup=None) -> tuple[bool, dict]:
        """§5.2: the riders' view of the fleet (counts, an ETA to ``pickup``, how long the dispatcher settles)."""
        return self.query("fleet/summary", self.out.pack("fleet_summary_query", pickup=pickup), "fleet_summary")

    def history(self, ride_id: str, timeout: float = 10.0) -> list[dict]:
        """§7.2: follow one ride with an advanced subscriber (history from the dispatcher's cache, recovery by
        heartbeat); returns the ride's events once its last one came, in event_index order."""
        got: dict[int, dict] = {}
        done = threading.Event()

        def on(sample: zenoh.Sample) -> None:
            with contextlib.suppress(ValueError, KeyError):
                ev = unpack(sample.payload.to_bytes(), "ride_event")
                got.setdefault(ev["event_index"], ev)
                if ev["state"] in TERMINAL:
                    done.set()

        sub = zext.declare_advanced_subscriber(
            self.session, f"{PREFIX}/ride/{ride_id}/event", on,
            history=zext.HistoryConfig(detect_late_publishers=False, max_samples=64),
            recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True))
        try:
            done.wait(timeout)
            wait_until(lambda: sorted(got) == list(range(len(got))), 2, "the history without a gap")
        finally:
            sub.undeclare()
        return [got[i] for i in sorted(got)]

    def fleet(self) -> dict:
        ok, msg = self.query("fleet/status", self.out.pack("fleet_status_query", include_finished=False),
                             "fleet_status")
        assert ok, msg
        return msg

    def close(self) -> None:
        self.sub.undeclare()


# --- a minimal cart (§5.3, §8, §9) --------------------------------------------------------------------------
STOP_ACTIONS = ("pickup", "dropoff", "park", "charge", "wait")
STEP_M = 6.0  # the cart "teleports" at most this far per tick (and at most max_speed_mps)
TICK_S = 0.05  # wall seconds
ERROR_TTL_SIM_S = 60.0


def _number(value, lo, hi, what):
    if type(value) not in (int, float) or not math.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f"{what}: {value!r} is not a number in [{lo}, {hi}]")
    return float(value)


def _integer(value, lo, hi, what):
    if type(value) is not int or not lo <= value <= hi:
        raise ValueError(f"{what}: {value!r} is not an integer in [{lo}, {hi}]")
    return value


def _id(value, what, optional=False):
    if value is None and optional:
        return None
    if type(value) is not str or not ID_RE.match(value):
        raise ValueError(f"{what}: {value!r} is not an id")
    return value


def parse_order(data: bytes) -> dict:
    """An Order validated per §3 and §5.3 (fields, limits and cross-field rules), with defaults filled in."""
    msg = unpack(data, "order")
    for name in ("order_id", "order_update_id", "cart_id"):
        if name not in msg:
            raise ValueError(f"{name} is required")
    order = {"order_id": _id(msg["order_id"], "order_id"),
             "order_update_id": _integer(msg["order_update_id"], 0, 2**31 - 1, "order_update_id"),
             "cart_id": _id(msg["cart_id"], "cart_id"), "ride_id": _id(msg.get("ride_id"), "ride_id", True)}
    wps = msg.get("waypoints", [])
    if type(wps) is not list or len(wps) > 10_000:
        raise ValueError("waypoints must be an array of at most 10,000 points")
    order["waypoints"] = []
    for p in wps:
        if type(p) is not list or len(p) != 2:
            raise ValueError(f"waypoint {p!r} is not [x, y]")
        order["waypoints"].append((_number(p[0], -1e7, 1e7, "x"), _number(p[1], -1e7, 1e7, "y")))
    stops = msg.get("stops", [])
    if type(stops) is not list or len(stops) > 100:
        raise ValueError("stops must be an array of at most 100 stops")
    order["stops"] = []
    for s in stops:
        if type(s) is not dict or "index" not in s or s.get("action") not in STOP_ACTIONS:
            raise ValueError(f"bad stop {s!r}")
        order["stops"].append({"index": _integer(s["index"], 0, 9_999, "stop index"), "action": s["action"],
                               "dwell_s": _number(s.get("dwell_s", 0.0), 0.0, 1e7, "dwell_s")})
    order["max_speed_mps"] = _number(msg.get("max_speed_mps", 5.5), 0.1, 15.0, "max_speed_mps")
    order["cancel"] = msg.get("cancel", False)
    if type(order["cancel"]) is not bool:
        raise ValueError("cancel must be true or false")
    t0 = msg.get("schedule_t0")
    order["schedule_t0"] = None if t0 is None else _number(t0, 0.0, 1e11, "schedule_t0")
    sched = msg.get("schedule", [])
    if type(sched) is not list or len(sched) > 10_000:
        raise ValueError("schedule must be an array of at most 10,000 numbers")
    order["schedule"] = [_number(t, 0.0, 1e7, "schedule") for t in sched]
    n = len(order["waypoints"])
    if n == 0 and not order["cancel"]:
        raise ValueError("an order that does not cancel needs a waypoint")
    last = -1
    for s in order["stops"]:
        if s["index"] >= n or s["index"] < last:
            raise ValueError("stop indices must be below the number of waypoints and not decreasing")
        last = s["index"]
    if order["schedule"] and (len(order["schedule"]) != n or order["schedule_t0"] is None):
        raise ValueError("schedule needs one entry per waypoint and schedule_t0")
    caps = msg.get("speed_caps", [])  # 1.3
    if type(caps) is not list or len(caps) > 100:
        raise ValueError("speed_caps must be an array of at most 100 runs")
    order["speed_caps"] = []
    after = -1
    for run in caps:
        if type(run) is not list or len(run) != 3:
            raise ValueError(f"speed cap {run!r} is not [first, last, max_mps]")
        first, last = _integer(run[0], 0, 9_999, "speed cap first"), _integer(run[1], 0, 9_999, "speed cap last")
        if not after < first <= last < n:
            raise ValueError(f"speed cap {run!r} is out of order, overlaps, or is past the last waypoint")
        order["speed_caps"].append((first, last, _number(run[2], 0.1, 15.0, "speed cap max_mps")))
        after = last
    return order


class RawCart:
    """Declares its token, publishes CartState (on change, and 10 times a wall second) and Pose (10 Hz), and
    drives its orders by moving its position along the waypoints, following the order rules of §8.3."""

    def __init__(self, session: zenoh.Session, cart_id: str, x: float, y: float, speedup: float = SPEEDUP):
        self.session = session
        self.cart_id = cart_id
        self.speedup = speedup
        self.out = Sender(cart_id)
        self.boot_id = secrets.token_hex(6)  # §5.3: fresh at every start
        self.x, self.y, self.heading, self.speed = x, y, math.pi / 2, 0.0
        self.battery = 1.0
        self.odometer = 0.0
        self.rejected = 0
        self.order: dict | None = None
        self.update_id: int | None = None
        self.status = "none"
        self.wi = 0  # waypoint_index: the next waypoint not yet reached
        self.stops: list[dict] = []  # the stops of the current update still to do, in order
        self.stops_done = 0
        self.last_action: str | None = None
        self.at_stop: dict | None = None
        self.stop_until = 0.0  # wall time when the current stop ends
        self.late = 0.0  # late_s: measured when a waypoint is passed (§9)
        self.pending: dict | None = None  # an update that arrived during a stop (applied when the stop ends)
        self.ended: dict[str, int] = {}  # order id -> last update id, for orders that ended or were replaced
        self.errors: dict[str, tuple[str, str, float]] = {}  # code -> (level, text, wall expiry)
        self.dispatchers: set[str] = set()
        self.dispatcher_lost = False
        self.inbox: queue.Queue = queue.Queue()
        self.received: list[dict] = []  # every valid order, for the test
        self.published: list[dict] = []  # every CartState sent, for the test
        self.fault = False  # test hook: the cart cannot drive and reports mode "fault" (§5.3, §7.4)
        self.halt = threading.Event()  # test hook: while set the cart stands still between waypoints (it runs late)
        self.halt_after: set[str] = set()  # test hook: set halt when a stop with one of these actions ends
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.keys = {k: f"{PREFIX}/cart/{cart_id}/{k}" for k in ("order", "state", "pose", "alive")}

    # --- presence (§8.1) ---------------------------------------------------------------------------------
    def start(self) -> None:
        self.started = time.monotonic()
        self.watcher = self.session.liveliness().declare_subscriber(f"{PREFIX}/dispatcher/alive",
                                                                    self._on_dispatcher, history=True)
        self.token = self.session.liveliness().declare_token(self.keys["alive"])
        self.sub = self.session.declare_subscriber(self.keys["order"],
                                                   lambda s: self.inbox.put(s.payload.to_bytes()))
        self.thread = threading.Thread(target=self._run, name=f"raw-{self.cart_id}", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(10)
        self.speed = 0.0
        self._put_state()  # a last CartState, then the token goes (§8.1)
        self.token.undeclare()
        self.sub.undeclare()
        self.watcher.undeclare()

    def _on_dispatcher(self, sample: zenoh.Sample) -> None:
        with self.lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.dispatchers.discard(str(sample.key_expr))
            else:
                self.dispatchers.add(str(sample.key_expr))

    # --- publishing (§8.2) -------------------------------------------------------------------------------
    def mode(self) -> str:
        if self.fault:
            return "fault"
        if self.status != "active":
            return "idle"
        if self.at_stop is not None:
            return {"charge": "charging", "wait": "waiting"}.get(self.at_stop["action"], "dwelling")
        return "driving"

    def _passed(self, i: int, now: float) -> None:
        """Waypoint i was just passed (driven through, or its stop left): note how late (§9)."""
        if self.order["schedule"]:
            self.late = (now - self._deadline(i)) * self.speedup

    def state(self, now: float) -> dict:
        order = self.order
        return {"cart_id": self.cart_id, "boot_id": self.boot_id, "mode": self.mode(), "battery": self.battery,
                "x": self.x, "y": self.y, "heading": self.heading, "speed": self.speed,
                "charging": self.mode() == "charging", "order_id": order["order_id"] if order else None,
                "order_update_id": self.update_id, "order_status": self.status,
                "ride_id": order["ride_id"] if order else None, "waypoint_index": self.wi,
                "stops_done": self.stops_done, "last_action": self.last_action, "late_s": self.late,
                "errors": [{"code": c, "level": lv, "text": t} for c, (lv, t, _) in self.errors.items()],
                "rejected_messages": self.rejected, "odometer_m": self.odometer}

    def _put_state(self) -> dict:
        st = self.state(time.time())
        self.session.put(self.keys["state"], self.out.pack("cart_state", **st), encoding=ENCODING,
                         congestion_control=zenoh.CongestionControl.BLOCK)
        with self.lock:
            self.published.append(st)
        return st

    def _put_pose(self) -> None:
        self.session.put(self.keys["pose"], self.out.pack("pose", cart_id=self.cart_id, x=self.x, y=self.y,
                                                          heading=self.heading, speed=self.speed),
                         encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP)

    def _signature(self) -> tuple:
        order_id = self.order["order_id"] if self.order else None
        return (self.mode(), order_id, self.update_id, self.status, self.stops_done, self.last_action,
                tuple(sorted(self.errors)))

    def _run(self) -> None:
        last_state = last_pose = 0.0
        sent = None
        while not self.stop_event.is_set():
            now = time.time()
            while True:
                try:
                    self.receive(self.inbox.get_nowait(), now)
                except queue.Empty:
                    break
            self._watch_dispatcher(now)
            self.step(now)
            for code in [c for c, (_, _, until) in self.errors.items() if until < now]:
                del self.errors[code]
            mono = time.monotonic()
            if mono - last_pose >= 0.1:
                last_pose = mono
                self._put_pose()
            if self._signature() != sent or mono - last_state >= 0.1:
                sent, last_state = self._signature(), mono
                self._put_state()
            self.stop_event.wait(TICK_S)

    def _error(self, code: str, text: str, now: float, level: str = "warning") -> None:
        self.errors[code] = (level, text[:500], now + ERROR_TTL_SIM_S / self.speedup)

    def _watch_dispatcher(self, now: float) -> None:  # §8.6
        with self.lock:
            online = bool(self.dispatchers)
        if not online and not self.dispatcher_lost and time.monotonic() - self.started > 2.0:
            self.dispatcher_lost = True
            self._error("dispatcher_lost", "no dispatcher online; finishing the order, then waiting", now)
        elif online:
            self.dispatcher_lost = False

    # --- order rules (§8.3) ------------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> str:
        try:
            order = parse_order(data)
        except ValueError as exc:
            self.rejected += 1
            self._error("malformed_order", f"rejected a malformed order: {exc}", now)
            return "malformed"
        if order["cart_id"] != self.cart_id:
            self._error("wrong_cart", f"order {order['order_id']} is for {order['cart_id']}", now)
            return "wrong_cart"
        with self.lock:
            self.received.append(order)
        oid, up = order["order_id"], order["order_update_id"]
        current = self.order is not None and self.order["order_id"] == oid
        if current:  # the last update received: the pending one if an update waits for the end of a stop
            last = self.pending["order_update_id"] if self.pending is not None else self.update_id
        else:  # an order that ended or was replaced is remembered with its last update id
            last = self.ended.get(oid)
        if last is not None and up < last:
            self._error("stale_order_update", f"order {oid} update {up} is older than {last}", now)
            return "stale"
        if last is not None and up == last:
            self._error("repeated_order_update", f"order {oid} update {up} already received", now)
            return "repeat"
        if order["cancel"]:
            if not current:
                self._error("unknown_order_cancel", f"cancel for order {oid}, which this cart is not running", now)
                self.ended[oid] = up
                return "unknown_cancel"
            self.update_id = up
            self.ended[oid] = up
            if self.status == "active":  # brake (at once: teleporting cart) and end the order
                self.status, self.at_stop, self.pending, self.speed = "cancelled", None, None, 0.0
            return "cancelled"
        is_update = current or oid in self.ended
        self.ended.pop(oid, None)
        if not is_update:
            self.errors.pop("stale_order_update", None)
            self.errors.pop("repeated_order_update", None)
        if is_update and self.status == "active" and self.at_stop is not None:
            self.pending = order  # takes effect when the stop ends; until then the executed update is reported
            return "update"
        self._apply(order, is_update)
        return "update" if is_update else "new"

    def _apply(self, order: dict, is_update: bool) -> None:
        old = self.order
        if old is not None and old["order_id"] != order["order_id"] and self.update_id is not None:
            self.ended[old["order_id"]] = self.update_id  # replaced: a late copy of it must not start again
        wps = order["waypoints"]
        start = 0
        if is_update:  # from the waypoint of the new route nearest to the cart
            start = min(range(len(wps)), key=lambda i: math.hypot(wps[i][0] - self.x, wps[i][1] - self.y))
        else:
            self.last_action = None
        self.order, self.update_id, self.status = order, order["order_update_id"], "active"
        self.wi, self.stops_done, self.pending, self.at_stop, self.late = start, 0, None, None, 0.0
        self.stops = [s for s in order["stops"] if s["index"] >= start]

    # --- driving (§8.3 stops, §9 schedule) ---------------------------------------------------------------
    def _deadline(self, i: int) -> float:
        """T_i: wall time before which the cart must not pass waypoint i (0 without a schedule)."""
        order = self.order
        return order["schedule_t0"] + order["schedule"][i] / self.speedup if order["schedule"] else 0.0

    def _begin_stop(self, now: float) -> None:
        stop = self.stops[0]
        self.at_stop = stop
        if stop["action"] != "wait":  # a timed hold leaves last_action as it was
            self.last_action = stop["action"]
        # Every stop lasts dwell_s, and until the schedule lets the cart pass its waypoint.
        self.stop_until = max(now + stop["dwell_s"] / self.speedup, self._deadline(stop["index"]))

    def step(self, now: float) -> None:
        if self.status != "active" or self.fault:
            self.speed = 0.0
            return
        if self.at_stop is not None:
            if now < self.stop_until or (self.at_stop["action"] == "charge" and self.battery < 0.95):
                return
            self.at_stop = None
            done = self.stops.pop(0)
            self._passed(done["index"], now)
            self.stops_done += 1
            if done["action"] in self.halt_after:
                self.halt_after.discard(done["action"])
                self.halt.set()
            if self.pending is not None:
                self._apply(self.pending, True)
                return
            if self.stops and self.stops[0]["index"] == self.wi - 1:
                self._begin_stop(now)  # another stop on the same waypoint
                return
        if self.halt.is_set():
            self.speed = 0.0
            return
        wps = self.order["waypoints"]
        budget = min(STEP_M, self.order["max_speed_mps"] * self.speedup * TICK_S)
        moved = 0.0
        while self.wi < len(wps) and budget > 1e-9:
            tx, ty = wps[self.wi]
            d = math.hypot(tx - self.x, ty - self.y)
            if d > 1e-9:
                self.heading = math.atan2(ty - self.y, tx - self.x)
            stop_here = bool(self.stops) and self.stops[0]["index"] == self.wi
            cap = next((mps for first, last, mps in self.order["speed_caps"] if first <= self.wi <= last), None)
            if cap is not None:  # heading for a capped waypoint: at most the cap over this tick (§8.3)
                budget = min(budget, max(cap * self.speedup * TICK_S - moved, 0.0))
            due = self._deadline(self.wi)
            early = not stop_here and now < due
            # Between stops the cart must not reach a waypoint before its time (§9): it covers only part of the
            # rest of the way, spread until then. A stop's waypoint may be reached early (the stop waits).
            step = min(budget, d * TICK_S / (due - now + TICK_S)) if early else min(d, budget)
            if d > 1e-9:
                self.x += (tx - self.x) * step / d
                self.y += (ty - self.y) * step / d
            moved += step
            budget -= step
            if early or step < d:
                break
            self.x, self.y = tx, ty
            self.wi += 1
            if stop_here:
                self._begin_stop(now)
                break
            self._passed(self.wi - 1, now)
        self.odometer += moved
        self.speed = min(self.order["max_speed_mps"], moved / (TICK_S * self.speedup))
        if self.at_stop is not None:
            self.speed = 0.0
        elif self.wi >= len(wps) and not self.stops:
            self.status, self.speed = "completed", 0.0

    def last_published(self) -> dict | None:
        with self.lock:
            return self.published[-1] if self.published else None


# --- the tests --------------------------------------------------------------------------------------------------
def start_dispatcher(procs, port: int, tmp_path):
    proc = procs.start("dispatcher", "fleet-dispatcher", "--site", SITE, "--listen", f"tcp/127.0.0.1:{port}",
                       "--db", str(tmp_path / "rides.sqlite"), "--no-warmup", "--settle-s", "1",
                       "--speedup", str(SPEEDUP), "--boarding-s", "5", "--alighting-s", "5")
    proc.wait_log("READY", 60)
    return proc


def test_rider_requests_are_validated_and_refused_with_codes(procs, port, tmp_path):
    start_dispatcher(procs, port, tmp_path)
    session = open_session(port)
    rider = Rider(session)
    try:
        # §6: a malformed query payload gets an error reply carrying a RideRejected with code bad_request.
        for payload in (b"\xc1", msgpack.packb([1, 2]),
                        rider.out.pack("ride_request", request_id="bad-1", pickup="clubhouse"),  # no dropoff
                        rider.out.pack("ride_request", request_id="bad/2", pickup="clubhouse", dropoff="tee-1"),
                        rider.out.pack("ride_request", request_id="bad-3", pickup="clubhouse", dropoff="tee-1",
                                       passengers=2.0),  # an integer field as a float
                        rider.out.pack("ride_status_query", ride_id="ride-000001")):  # wrong type for the key
            ok, reply = rider.query("ride/request", payload, "ride_accepted")
            assert not ok and reply["type"] == "ride_rejected" and reply["code"] == "bad_request", reply
            assert reply["message"] and reply.get("suggestions", []) == [], reply
            # §5.2: the request_id is echoed whenever it could be read (bad-1, bad-3), null otherwise
            readable = msgpack.unpackb(payload) if payload[:1] != b"\xc1" else None
            rid = readable.get("request_id") if type(readable) is dict else None
            assert reply["request_id"] == (rid if rid and ID_RE.match(rid) else None), reply
        # §3: only "MAJOR.MINOR" in ASCII digits without leading zeros; another major; a key twice in a map.
        for v in ("2.0", "01.0", "1.01", "\u0661.\u0660"):
            raw = msgpack.packb({"v": v, "type": "ride_request", "ts": time.time(), "seq": 0, "sender": "kiosk-1",
                                 "request_id": "v-odd", "pickup": "clubhouse", "dropoff": "tee-1"})
            ok, reply = rider.query("ride/request", raw, "ride_accepted")
            assert not ok and reply["code"] == "bad_request" and "v:" in reply["message"], (v, reply)
            assert reply["request_id"] == "v-odd", reply
        twice = bytearray(rider.out.pack("ride_request", request_id="twice-1", pickup="clubhouse", dropoff="tee-1"))
        twice[0] += 1  # one more pair in the map, after the others: the drop-off again
        twice += msgpack.packb("dropoff") + msgpack.packb("green-9")
        ok, reply = rider.query("ride/request", bytes(twice), "ride_accepted")
        assert not ok and reply["code"] == "bad_request" and "more than once" in reply["message"], reply
        # §2: selector parameters are refused (the payload carries every field); Zenoh's own (_...) are let be.
        for selector in ("?include_finished=true", "?secret=x;ride_id=y"):
            replies = list(session.get(f"{PREFIX}/api/fleet/summary{selector}", timeout=5.0))
            reply = unpack(replies[0].err.payload.to_bytes(), "ride_rejected")
            assert reply["code"] == "bad_request" and "selector parameters" in reply["message"], reply

        # §5.2, §6: an unknown place gets invalid_location, with the nearest valid names in suggestions (and in
        # the message); every other refusal has no suggestions.
        ok, reply = rider.request("clubhous", "tee-1", request_id="typo-1")
        assert not ok and reply["code"] == "invalid_location", reply
        assert reply["request_id"] == "typo-1"
        suggestions = reply["suggestions"]
        assert type(suggestions) is list and 1 <= len(suggestions) <= 3, reply
        assert suggestions[0] == "clubhouse" and all(type(n) is str and len(n) <= 64 for n in suggestions)
        hint = re.search(r"did you mean ([^?]+)\?", reply["message"])
        assert hint and [n.strip() for n in hint.group(1).split(",")] == suggestions, reply["message"]
        ok, reply = rider.request("tee-1", "grene-3")  # the drop-off is checked too
        assert not ok and reply["code"] == "invalid_location" and "green-3" in reply["suggestions"], reply
        ok, reply = rider.request({"x": 5000.0, "y": 5.0}, "tee-1")
        assert not ok and reply["code"] == "invalid_location" and reply.get("suggestions", []) == [], reply
        ok, reply = rider.request("tee-1", "tee-1")
        assert not ok and reply["code"] == "invalid_location" and reply.get("suggestions", []) == [], reply
        # §6: equally close names come in alphabetical order
        ok, reply = rider.request("tee-", "tee-1")
        assert not ok and reply["suggestions"] == ["tee-1", "tee-2", "tee-3"], reply

        # §6: unknown rides.
        for api, kind in (("ride/status", "ride_status_query"), ("ride/cancel", "ride_cancel")):
            ok, reply = rider.query(api, rider.out.pack(kind, ride_id="ride-999999"), "ride_status")
            assert not ok and reply["code"] == "unknown_ride" and reply["ride_id"] == "ride-999999", reply

        # §3: a higher minor version with unknown fields is accepted; §6: requests are idempotent by request_id.
        newer = msgpack.packb({"v": "1.9", "type": "ride_request", "ts": time.time(), "seq": 99,
                               "sender": "kiosk-1", "request_id": "newer-1", "pickup": "green-3",
                               "dropoff": {"x": 443.5, "y": 131.5}, "passengers": 3,
                               "secret": "newer-1-secret-0123456789", "luggage": {"bags": 2}, "priority": "high"})
        ok, acc = rider.query("ride/request", newer, "ride_accepted")
        assert ok and acc["request_id"] == "newer-1" and acc["state"] == "queued", acc  # no cart at all
        assert acc["cart_id"] is None and acc["queue_position"] == 0
        ride = acc["ride_id"]
        rider.secrets[ride] = "newer-1-secret-0123456789"
        ok, again = rider.query("ride/request", newer, "ride_accepted")
        assert ok and again["ride_id"] == ride
        ok, dup = rider.request("green-3", "tee-2", request_id="newer-1")
        assert not ok and dup["code"] == "duplicate_request" and dup["ride_id"] == ride, dup

        # §7.3: only the rider (with the ride's secret) or an operator cancels a ride.
        for wrong in ("not-the-secret-of-this-ride", None):
            payload = rider.out.pack("ride_cancel", ride_id=ride, secret=wrong)
            ok, reply = rider.query("ride/cancel", payload, "ride_status")
            assert not ok and reply["code"] == "not_cancellable" and "secret" in reply["message"], reply
        # A queued ride can be cancelled; cancelling again answers the same.
        ok, st = rider.cancel(ride, reason="changed my mind")
        assert ok and st["type"] == "ride_status" and st["state"] == "cancelled", st
        ok, st = rider.cancel(ride)
        assert ok and st["state"] == "cancelled"
        wait_until(lambda: rider.ended(ride), 10, "the cancelled event")
        events = rider.ride_events(ride)
        assert [e["event_index"] for e in events] == [0, 1, 2]
        assert [e["state"] for e in events] == ["requested", "queued", "cancelled"]
        assert events[-1]["reason"] == "changed my mind"
        ok, st = rider.status(ride)
        assert ok and [h["state"] for h in st["history"]] == ["requested", "queued", "cancelled"]
        # §5.2: without the secret (or with another) the ride is unknown: nothing of it is shown.
        for wrong in ("not-the-secret-of-this-ride", None):
            payload = rider.out.pack("ride_status_query", ride_id=ride, secret=wrong)
            ok, reply = rider.query("ride/status", payload, "ride_status")
            assert not ok and reply["code"] == "unknown_ride" and reply["ride_id"] == ride, reply
            assert "pickup" not in reply and "green-3" not in reply["message"], reply
        ok, op_st = rider.query("ops/ride/status", rider.out.pack("ride_status_query", ride_id=ride), "ride_status")
        assert ok and op_st["pickup"] == "green-3", op_st  # an operator sees any ride
        # An operator cancels any ride on api/ops/ride/cancel, no secret needed.
        ok, other = rider.request("green-3", "tee-2")
        assert ok, other
        ok, op = rider.cancel(other["ride_id"], reason="course closed", operator=True)
        assert ok and op["state"] == "cancelled" and op["reason"] == "course closed", op
        assert st["pickup"] == "green-3" and st["dropoff"] == {"x": 443.5, "y": 131.5} and st["passengers"] == 3

        # §6: a query with no payload, or a zero-length one, has no payload: the fleet status answers it with the
        # defaults, the other queries refuse it.
        for payload in (None, b""):
            ok, fleet = rider.query("fleet/status", payload, "fleet_status")
            assert ok and fleet["carts"] == [] and fleet["rides"] == [], fleet
            ok, summary = rider.query("fleet/summary", payload, "fleet_summary")
            assert ok and summary["carts_online"] == 0 and summary["pickup_eta_s"] is None, summary
            for api, kind in (("ride/status", "ride_status_query"), ("ride/cancel", "ride_cancel"),
                              ("ops/ride/status", "ride_status_query")):
                ok, reply = rider.query(api, payload, "ride_status")
                assert not ok and reply["code"] == "bad_request", reply
                assert reply["message"] == f"empty query: send a msgpack {kind} message", reply
        # §5.2: the riders' summary: counts, no carts; an unknown pickup is refused like a request's.
        ok, summary = rider.summary("clubhouse")
        assert ok and set(summary) == {"v", "type", "ts", "seq", "sender", "carts_online", "carts_available",
                                       "rides_open", "rides_waiting", "pickup_eta_s", "settling_s", "paused", "notice"}, summary
        assert summary["pickup_eta_s"] is None and summary["rides_waiting"] == 0  # no cart at all
        assert 0.0 <= summary["settling_s"] <= 1.0, summary  # §10: --settle-s 1, counted down to 0
        wait_until(lambda: rider.summary()[1]["settling_s"] == 0.0, 5, "the settle time to be over")
        ok, reply = rider.summary("clubhous")
        assert not ok and reply["code"] == "invalid_location" and reply["suggestions"][0] == "clubhouse", reply
        # §5.2: counters (rejections counted by code, bad queries in bad_messages) and metrics; a plain fleet query
        # is answered from a snapshot up to 5 s old (§10).
        fleet = wait_until(lambda: (f := rider.fleet())["counters"].get("rejected_bad_request", 0) >= 9 and f, 10,
                           "the fleet status to count the refusals")
        counters, metrics = fleet["counters"], fleet["metrics"]
        assert counters["rejected_bad_request"] >= 9 and counters["bad_messages"] >= 9, counters
        assert counters["rejected_invalid_location"] >= 4 and counters["rejected_unknown_ride"] >= 2, counters
        assert counters["carts_online"] == 0 and counters["rides_waiting"] == 0, counters
        assert all(type(v) is int and v >= 0 for v in counters.values()), counters
        assert type(metrics) is dict and all(type(v) in (int, float) for v in metrics.values()), metrics
        assert metrics["loop_busy_s"] >= 0.0, metrics
        assert not rider.bad_events, rider.bad_events
    finally:
        rider.close()
        session.close()


def test_rides_with_a_raw_cart_pull_off_late_replan_cancel_and_fault(procs, port, tmp_path):
    start_dispatcher(procs, port, tmp_path)
    cart_session = open_session(port, lease_ms=2000)
    rider_session = open_session(port)
    cart = RawCart(cart_session, "cart-01", *CLUBHOUSE)
    rider = Rider(rider_session)
    cart.start()
    try:
        def cart_summary():
            return next((c for c in rider.fleet()["carts"] if c["cart_id"] == "cart-01"), None)

        def orders_for(ride_id: str) -> dict[str, dict[int, dict]]:
            """The orders the cart received for a ride: order id -> update id -> order (copies de-duplicated)."""
            got: dict[str, dict[int, dict]] = {}
            with cart.lock:
                for o in cart.received:
                    if o["ride_id"] == ride_id and not o["cancel"]:
                        got.setdefault(o["order_id"], {}).setdefault(o["order_update_id"], o)
            return got

        def states_of(ride_id: str) -> list[str]:
            return [e["state"] for e in rider.ride_events(ride_id)]

        def check_events(ride_id: str) -> list[str]:
            events = rider.ride_events(ride_id)
            states = [e["state"] for e in events]
            assert [e["event_index"] for e in events] == list(range(len(events))), events
            assert not lifecycle_problems(states), (states, lifecycle_problems(states))
            ok, st = rider.status(ride_id)
            assert ok and [h["state"] for h in st["history"]] == states, (st, states)
            return states

        wait_until(lambda: (c := cart_summary()) and c["online"] and c["available"], 20, "the cart to be available")

        # Ride 1: requested, followed on ride/*/event until completed.
        cart.halt_after.add("dropoff")  # test hook: the cart will wait beside the drop-off once that stop is done
        ok, acc = rider.request("parking", "tee-1", passengers=2, rider="Ada")
        assert ok, acc
        ride = acc["ride_id"]
        assert acc["state"] in ("queued", "assigned"), acc  # queued while the dispatcher still settles (§10)
        first = wait_until(lambda: next(iter(orders_for(ride).values()), {}).get(0), 20, "ride 1's order")
        got_first = time.monotonic()

        # §5.3: three legs: pickup, drop-off, then (traffic on, the default) the pull-off beside the drop-off with a
        # park stop (dwell 0) at the last waypoint; a schedule with one entry per waypoint (§9).
        assert first["ride_id"] == ride and first["order_id"] == f"{ride}.1" and not first["cancel"], first
        stops = [s for s in first["stops"] if s["action"] != "wait"]
        assert [s["action"] for s in stops] == ["pickup", "dropoff", "park"], first["stops"]
        pickup, dropoff, park = stops
        assert park["index"] == len(first["waypoints"]) - 1 and park["dwell_s"] == 0.0
        assert pickup["index"] < dropoff["index"] < park["index"]
        pull_off = math.dist(first["waypoints"][dropoff["index"]], first["waypoints"][park["index"]])
        assert 8.0 <= pull_off <= 60.0, pull_off  # off the path, beside the drop-off
        assert len(first["schedule"]) == len(first["waypoints"]) and first["schedule_t0"] is not None

        # §9: a cart more than 2 s behind its schedule is replanned. The raw cart stands still on its way to the
        # drop-off until it is well behind (and the order is over 4 s old), then drives on: an order update comes.
        wait_until(lambda: "to_dropoff" in states_of(ride), 20, "ride 1 to be on its way to the drop-off")
        cart.halt.set()
        time.sleep(max(0.5, 4.5 - (time.monotonic() - got_first)))
        cart.halt.clear()
        update = wait_until(lambda: orders_for(ride)[first["order_id"]].get(1), 10, "the late replan (update 1)")
        assert update["schedule_t0"] > first["schedule_t0"] and len(update["schedule"]) == len(update["waypoints"])
        # §10: re-planned with the rider aboard: no pickup stop; the drop-off, then the pull-off.
        assert [s["action"] for s in update["stops"] if s["action"] != "wait"] == ["dropoff", "park"], update
        assert update["stops"][-1]["index"] == len(update["waypoints"]) - 1

        # §7.5: the ride is completed when the drop-off stop is done, while the order still goes on to the pull-off
        # (the cart waits beside the drop-off until the test has seen the completed event).
        wait_until(lambda: rider.ended(ride), 40, "ride 1 to end")
        held = cart.last_published()
        drop_pos = next(i for i, s in enumerate(update["stops"]) if s["action"] == "dropoff")
        assert (held["order_id"], held["order_update_id"], held["order_status"], held["mode"]) == \
            (first["order_id"], 1, "active", "driving"), held
        assert held["stops_done"] == drop_pos + 1 and held["last_action"] == "dropoff", held
        # §5.2: the dispatcher no longer counts the order as the cart's job: the cart is free for the next ride.
        wait_until(lambda: (c := cart_summary()) and c["available"] and c["ride_id"] is None and c["order_id"] is None,
                   10, "the cart to be free while it is still pulling off")
        cart.halt.clear()

        states = check_events(ride)
        assert states == ["requested", "queued", "assigned", "to_pickup", "boarding", "to_dropoff", "completed"]
        # §7.2: a subscriber that comes late gets the ride's events from the dispatcher's history
        assert rider.history(ride) == rider.ride_events(ride)
        events = rider.ride_events(ride)
        assert all(e["cart_id"] == "cart-01" for e in events[2:])
        assert events[-1]["eta_s"] is None and events[2]["eta_s"] is not None
        ok, st = rider.status(ride)
        assert ok and st["state"] == "completed" and st["cart_id"] == "cart-01" and st["passengers"] == 2
        assert st["pickup"] == "parking" and st["dropoff"] == "tee-1"

        # The cart reported its progress (§8.2, §8.3, §9): it never left a waypoint before its time.
        done = wait_until(lambda: (s := cart.last_published()) and s["order_status"] == "completed" and s, 10,
                          "the order to be completed at the pull-off")
        assert done["order_update_id"] == 1 and done["stops_done"] == len(update["stops"]), done
        assert done["mode"] == "idle" and done["last_action"] == "park"
        assert done["waypoint_index"] == len(update["waypoints"])
        assert math.hypot(done["x"] - update["waypoints"][-1][0], done["y"] - update["waypoints"][-1][1]) < 1e-6
        with cart.lock:
            mine = [s for s in cart.published if s["order_id"] == first["order_id"]]
        assert min(s["late_s"] for s in mine) >= 0.0
        assert any(s["mode"] == "dwelling" and s["last_action"] == "pickup" and s["stops_done"] == 0 for s in mine)
        assert any(s["mode"] == "dwelling" and s["last_action"] == "dropoff" for s in mine)
        assert any(s["mode"] == "dwelling" and s["last_action"] == "park" for s in mine)

        # The dispatcher follows the cart's poses (§10): its summary shows the cart where the cart says it is.
        wait_until(lambda: (c := cart_summary()) and math.hypot(c["x"] - done["x"], c["y"] - done["y"]) < 0.01, 5,
                   "the fleet status to show the cart at its pull-off")

        # Cancelling a finished ride is refused.
        ok, reply = rider.cancel(ride)
        assert not ok and reply["code"] == "not_cancellable" and reply["ride_id"] == ride, reply

        # Ride 2: cancelled before the pickup; the cart is told to stop and becomes free again.
        wait_until(lambda: (c := cart_summary()) and c["available"], 10, "the cart to be free again")
        ok, acc2 = rider.request("green-1", "tee-2")
        # §5.2, §10: assigned at once, or queued when the match waits for the dispatcher's next step (its work
        # budget was spent, or the route could not be fitted among the reservations yet and is retried); either way
        # the one free cart gets it
        assert ok and acc2["state"] in ("assigned", "queued"), acc2
        ride2 = acc2["ride_id"]
        wait_until(lambda: "assigned" in states_of(ride2), 10, "ride 2 to be assigned")
        assert rider.ride_events(ride2)[2]["cart_id"] == "cart-01"
        ok, st2 = rider.cancel(ride2, reason="found a buggy")
        assert ok and st2["state"] == "cancelled" and st2["ride_id"] == ride2, st2
        wait_until(lambda: rider.ended(ride2), 10, "ride 2 to end")
        states2 = check_events(ride2)
        assert states2[:3] == ["requested", "queued", "assigned"] and states2[-1] == "cancelled"
        assert "boarding" not in states2

        def cancels() -> list[dict]:
            with cart.lock:
                return [o for o in cart.received if o["cancel"]]

        def pull_offs() -> list[dict]:
            with cart.lock:
                after = next(i for i, o in enumerate(cart.received) if o["order_id"] == order2["order_id"])
                return [o for o in cart.received[after:] if not o["cancel"] and o["ride_id"] is None
                        and o["order_id"] != order2["order_id"]]

        # §7.3/§10: the cart is taken off the ride either by a cancel of its order (it brakes and stands), or, with
        # traffic on and a free spot beside it, by a new park order to that spot, which replaces the ride's order
        # at once (it pulls off the path instead of stopping in everyone's way).
        order2 = wait_until(lambda: orders_for(ride2).get(f"{ride2}.1", {}).get(0), 10, "ride 2's order at the cart")
        taken_off = wait_until(lambda: next((o for o in cancels() if o["order_id"] == order2["order_id"]), None)
                               or next(iter(pull_offs()), None), 10, "the cancel order or the pull-off at the cart")
        assert taken_off["cart_id"] == "cart-01", taken_off
        if taken_off["cancel"]:
            assert taken_off["order_update_id"] > order2["order_update_id"], taken_off
            wait_until(lambda: (s := cart.last_published()) and s["order_status"] == "cancelled", 10,
                       "the cart to end the cancelled order")
            last = cart.last_published()
            # A report sent before the cancel arrived may make the dispatcher cancel once more (a higher update id,
            # which the cart records, §8.3 rule 4): the cart shows the update id of one of the cancels.
            cancel_ids = {o["order_update_id"] for o in cancels() if o["order_id"] == order2["order_id"]}
            assert last["order_update_id"] in cancel_ids and last["mode"] == "idle", (last, cancel_ids)
        else:
            parks = [s for s in taken_off["stops"] if s["action"] == "park"]
            assert len(parks) == 1 and parks[0]["index"] == len(taken_off["waypoints"]) - 1, taken_off
            assert not any(s["action"] in ("pickup", "dropoff") for s in taken_off["stops"]), taken_off
            spot = taken_off["waypoints"][-1]
            last = wait_until(lambda: (s := cart.last_published()) and s["order_id"] == taken_off["order_id"]
                              and s["order_status"] == "completed" and s, 30, "the cart to end its pull-off")
            assert last["mode"] == "idle" and math.hypot(last["x"] - spot[0], last["y"] - spot[1]) < 1.0, last
        # the ride's order is never taken up again: no later update of it but a cancel (§8.3 rule 6 would revive it)
        assert list(orders_for(ride2)) == [order2["order_id"]] and list(orders_for(ride2)[order2["order_id"]]) == [0]
        wait_until(lambda: (c := cart_summary()) and c["available"] and c["ride_id"] is None, 10,
                   "the cart to be free after the cancel")
        ok, st2 = rider.status(ride2)
        assert ok and st2["state"] == "cancelled" and st2["reason"] == "found a buggy"

        # Ride 3 (§7.4): the cart reports a fault on its way to the pickup: the ride goes back to the queue, the
        # cart is told to drop the order and gets no ride while it reports fault; once it is fine again, the ride is
        # assigned anew (a new order for the ride).
        ok, acc3 = rider.request("green-1", "tee-2")
        assert ok, acc3
        ride3 = acc3["ride_id"]
        wait_until(lambda: "to_pickup" in states_of(ride3), 10, "ride 3 to be under way")
        cart.fault = True
        wait_until(lambda: states_of(ride3)[-1:] == ["queued"], 10, "ride 3 to go back to the queue")
        wait_until(lambda: any(o["order_id"] == f"{ride3}.1" for o in cancels()), 10, "the faulted cart's cancel")
        # §5.2: a plain fleet status comes from a snapshot up to 0.5 s old (metrics.snapshot_ts says when)
        c = wait_until(lambda: (c := cart_summary()) and c["mode"] == "fault" and c, 5, "the fault in the fleet status")
        assert not c["available"] and c["ride_id"] is None, c
        ok, st3 = rider.status(ride3)
        assert ok and st3["state"] == "queued" and st3["cart_id"] is None, st3
        cart.fault = False
        wait_until(lambda: rider.ended(ride3), 40, "ride 3 to end")
        states3 = check_events(ride3)
        assert states3 == ["requested", "queued", "assigned", "to_pickup", "queued", "assigned", "to_pickup",
                           "boarding", "to_dropoff", "completed"], states3
        assert sorted(orders_for(ride3)) == [f"{ride3}.1", f"{ride3}.2"], orders_for(ride3)

        # §5.2: what the fleet status counted, measured and shows of the cart.
        wait_until(lambda: (s := cart.last_published()) and s["order_status"] == "completed" and s["mode"] == "idle",
                   10, "the cart to finish ride 3's order")
        fleet = wait_until(lambda: (f := rider.fleet())["counters"].get("rides_completed", 0) >= 2 and f, 10,
                           "the fleet status to count the completed rides (a snapshot up to 5 s old, §10)")
        counters, metrics = fleet["counters"], fleet["metrics"]
        for name, least in (("assignments", 4), ("rides_completed", 2), ("rides_cancelled", 1), ("late_replans", 1),
                            ("orders_replanned", 1), ("carts_failed", 1), ("rides_requeued", 1), ("carts_online", 1)):
            assert counters.get(name, 0) >= least, (name, counters)
        assert {"planning_ms_p50", "planning_ms_p95", "planning_ms_max"} <= set(metrics), metrics
        assert 0.0 <= metrics["planning_ms_p50"] <= metrics["planning_ms_p95"] <= metrics["planning_ms_max"]
        wait_until(lambda: (c := cart_summary()) and abs(c["odometer_m"] - cart.last_published()["odometer_m"]) < 1e-6
                   and c["odometer_m"] > 100.0, 5, "the cart's odometer in the fleet status")
        assert not rider.bad_events, rider.bad_events
    finally:
        cart.stop()
        rider.close()
        rider_session.close()
        cart_session.close()


def test_the_raw_cart_applies_the_documented_order_rules():
    """§8.3, §8.4 and §9 on the raw cart alone (no network, a fake clock): payloads in, reported state out."""
    cart = RawCart(None, "cart-01", 0.0, 0.0)
    disp = Sender("dispatcher")
    clock = [1000.0]

    def order(update: int, order_id: str = "o-1", **fields) -> bytes:
        return disp.pack("order", order_id=order_id, order_update_id=update, cart_id=fields.pop("cart_id", "cart-01"),
                         **fields)

    def run(until, ticks: int = 4000) -> bool:
        for _ in range(ticks):
            clock[0] += TICK_S
            cart.step(clock[0])
            if until():
                return True
        return False

    def state() -> dict:
        return cart.state(clock[0])

    def codes() -> set[str]:
        return {e["code"] for e in state()["errors"]}

    line = [[float(x), 0.0] for x in range(0, 41, 2)]  # 21 waypoints, 2 m apart, due east
    now = clock[0]
    assert cart.receive(b"\xc1", now) == "malformed" and state()["rejected_messages"] == 1
    assert cart.receive(order(0, waypoints=[]), now) == "malformed"  # no waypoint and not cancelling
    assert cart.receive(order(0, waypoints=line, stops=[{"index": 5, "action": "pickup"},
                                                        {"index": 3, "action": "dropoff"}]), now) == "malformed"
    assert cart.receive(order(0, waypoints=line, schedule=[0.0] * 21), now) == "malformed"  # no schedule_t0
    assert cart.receive(order(0, waypoints=line, cart_id="cart-02"), now) == "wrong_cart"
    assert {"malformed_order", "wrong_cart"} <= codes() and state()["order_status"] == "none"

    stops = [{"index": 5, "action": "pickup", "dwell_s": 10.0}, {"index": 20, "action": "dropoff", "dwell_s": 4.0}]
    assert cart.receive(order(0, waypoints=line, stops=stops, ride_id="ride-1", future_field=[1]), now) == "new"
    st = state()
    assert (st["order_status"], st["mode"], st["stops_done"], st["ride_id"]) == ("active", "driving", 0, "ride-1")
    assert cart.receive(order(0, waypoints=line, stops=stops), now) == "repeat"
    assert "repeated_order_update" in codes()
    assert run(lambda: cart.mode() == "dwelling")
    st = state()
    assert (st["waypoint_index"], st["last_action"], st["stops_done"], st["x"]) == (6, "pickup", 0, 10.0)

    # An update while at a stop is pending until the stop ends: meanwhile the cart reports the update it executes;
    # a second copy of the pending update is a repeat, an older one is stale (§8.3 rules 3 and 6, §8.4).
    north = [[10.0, 0.0]] + [[10.0, 2.0 * k] for k in range(1, 6)]
    update2 = order(2, waypoints=north, stops=[{"index": 5, "action": "dropoff", "dwell_s": 2.0}])
    assert cart.receive(update2, clock[0]) == "update"
    st = state()
    assert (st["order_update_id"], st["stops_done"], st["mode"]) == (0, 0, "dwelling"), st
    assert cart.receive(update2, clock[0]) == "repeat"
    assert cart.receive(order(1, waypoints=line), clock[0]) == "stale" and "stale_order_update" in codes()
    assert state()["order_update_id"] == 0
    assert run(lambda: cart.mode() != "dwelling")
    st = state()
    assert (st["order_update_id"], st["stops_done"], st["last_action"], st["mode"]) == (2, 0, "pickup", "driving")
    assert st["late_s"] == 0.0
    assert run(lambda: cart.mode() == "dwelling") and state()["last_action"] == "dropoff"
    assert (cart.x, cart.y) == (10.0, 10.0)

    # Cancel: the order ends as cancelled; a cancel for an order not running is reported.
    assert cart.receive(order(3, cancel=True), clock[0]) == "cancelled"
    st = state()
    assert (st["order_status"], st["order_update_id"], st["mode"]) == ("cancelled", 3, "idle")
    assert cart.receive(order(0, order_id="o-9", cancel=True), clock[0]) == "unknown_cancel"
    assert "unknown_order_cancel" in codes()

    # A new order clears the stale/repeat errors; a schedule holds the cart at a wait stop; charge stops.
    t0 = clock[0]
    pts = [[10.0, 10.0 + 2.0 * k] for k in range(6)]
    schedule = [0.0, 0.0, 40.0, 40.0, 40.0, 40.0]  # may not drive on beyond waypoint 2 before 40 simulated s
    stops = [{"index": 2, "action": "wait"}, {"index": 5, "action": "charge", "dwell_s": 2.0}]
    assert cart.receive(order(0, order_id="o-2", waypoints=pts, stops=stops, schedule_t0=t0, schedule=schedule),
                        clock[0]) == "new"
    assert not codes() & {"stale_order_update", "repeated_order_update"}
    assert run(lambda: cart.mode() == "waiting")
    st = state()
    assert (st["waypoint_index"], st["last_action"], st["y"]) == (3, None, 14.0)  # a hold leaves last_action
    assert run(lambda: cart.mode() != "waiting")
    assert clock[0] >= t0 + 40.0 / SPEEDUP - 1e-9, "drove on before the schedule allowed"
    assert 0.0 <= state()["late_s"] <= TICK_S * SPEEDUP + 1e-6  # passed on time, to within one tick
    assert run(lambda: cart.mode() == "charging") and state()["charging"] and state()["stops_done"] == 1
    assert state()["last_action"] == "charge"
    assert run(lambda: cart.status == "completed")
    st = state()
    assert (st["stops_done"], st["waypoint_index"], st["mode"]) == (2, 6, "idle")

    # Between stops the cart slows down rather than pass a waypoint before its time.
    t0 = clock[0]
    pts = [[10.0, 20.0 + 2.0 * k] for k in range(11)]
    schedule = [0.0] + [4.0 * k for k in range(1, 11)]  # 2 m every 4 simulated seconds: 0.5 m/s
    assert cart.receive(order(0, order_id="o-3", waypoints=pts, stops=[{"index": 10, "action": "park"}],
                              schedule_t0=t0, schedule=schedule), clock[0]) == "new"
    seen: list[tuple[float, int]] = []

    def watch():
        seen.append((clock[0], cart.wi))
        return cart.status == "completed"

    assert run(watch)
    for i in range(1, 10):  # waypoint i is passed when waypoint_index goes beyond i
        passed_at = min(t for t, wi in seen if wi > i)
        assert passed_at >= t0 + schedule[i] / SPEEDUP - 1e-9, (i, passed_at - t0)
    assert abs(state()["late_s"]) <= TICK_S * SPEEDUP + 1e-6 and state()["last_action"] == "park"

    # A replaced order is remembered (§8.3 rules 3 and 5): a late copy of it is ignored, the new order goes on.
    far = [[10.0, 50.0 + 2.0 * k] for k in range(30)]
    assert cart.receive(order(0, order_id="o-4", waypoints=far), clock[0]) == "new"
    assert run(lambda: cart.wi >= 3, ticks=20) and cart.status == "active"
    back = [[10.0, 40.0 - 2.0 * k] for k in range(10)]
    assert cart.receive(order(0, order_id="o-5", waypoints=back), clock[0]) == "new"
    assert cart.receive(order(0, order_id="o-4", waypoints=far), clock[0]) == "repeat"
    st = state()
    assert (st["order_id"], st["order_update_id"], st["order_status"]) == ("o-5", 0, "active"), st
    assert "repeated_order_update" in codes()
