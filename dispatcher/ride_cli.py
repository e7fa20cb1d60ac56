"""``fleet-ride``: ask for, follow, cancel and inspect rides from a terminal (what a kiosk does).

    fleet-ride request --from clubhouse --to tee-7 [--passengers 2] [--rider NAME] [--wait]
    fleet-ride follow RIDE
    fleet-ride cancel RIDE [--secret S] [--operator]
    fleet-ride status [RIDE] [--operator]
    fleet-ride fleet [--at PLACE] [--operator]

Locations are place names (any case: "Tee 7" is tee-7), ``x,y`` in course metres (``--from -10,5`` works too), or
``geo:LAT,LON``. Times printed are seconds of the site's (simulated) time. Exit status: 0 done, 1 the dispatcher
refused (the reason is printed) or the ride did not complete, 2 bad usage, 3 no dispatcher answered.

Every ride is requested with a fresh random secret (protocol 1.1): only whoever shows it may cancel the ride.
``fleet-ride`` keeps the secrets of the rides it asked for in a small JSON file (``--secrets``, default
``$XDG_STATE_HOME/fairway/ride-secrets.json``, i.e. ``~/.local/state/fairway/ride-secrets.json``), so that a later
``fleet-ride cancel RIDE`` (and ``status RIDE``: a ride's details are shown only with its secret) finds it.
``--operator`` uses the operators' keys instead (the site's access control lets only operator credentials use
them): cancel or show any ride, and the full fleet table; without it ``fleet`` shows the riders' summary (counts
and how soon a cart could be at ``--at PLACE``).

Events are followed with a Zenoh advanced subscriber (protocol 1.2, §7.2): the events published before it
subscribed come from the dispatcher's history, and events missed while cut off are recovered; what Zenoh reports
as lost is filled in from the ride's status.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import secrets
import sys
import threading
import time
import uuid
from pathlib import Path

import zenoh
import zenoh.ext as zext

import schemas
from cart_agent.zenoh_session import SessionError, open_session
from schemas import (
    FleetStatus,
    FleetStatusQuery,
    FleetSummary,
    FleetSummaryQuery,
    Location,
    RideAccepted,
    RideCancel,
    RideEvent,
    RideRejected,
    RideRequest,
    RideStatus,
    RideStatusQuery,
)
from schemas.transport import TransportConfigError, session_settings

from .words import controls_text, mode_text, ride_head, where_text

ENCODING = "application/msgpack"
HISTORY = 64  # events asked of a ride's history (the dispatcher keeps 64 per ride)


class Unavailable(Exception):
    """No dispatcher answered."""


class Refused(Exception):
    """The dispatcher answered with a RideRejected."""

    def __init__(self, msg: RideRejected):
        self.msg = msg
        super().__init__(f"{msg.code}: {msg.message}")


RETRY = "Start fleet-dispatcher (or the site's fleet-router) first, or point --connect at the site's router"
SNAP_NOTE_M = 2.0  # a pickup or drop-off moved further than this (onto ground a cart can reach) is pointed out


def seconds(text: str) -> float:
    """An argparse type: a number of seconds above 0, at most a day."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and 0 < value <= 86400):
        raise argparse.ArgumentTypeError(f"must be a number of seconds above 0 (at most a day), e.g. 5 (got {text})")
    return value


def passengers(text: str) -> int:
    """An argparse type: 1-8 passengers."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= value <= 8:
        raise argparse.ArgumentTypeError(f"a cart seats 1 to 8 passengers (got {value})")
    return value


def new_secret() -> str:
    """A ride secret: 128 random bits as 22 characters of base64url."""
    return secrets.token_urlsafe(16)


def default_secrets_path() -> Path:
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "fairway" / "ride-secrets.json"


class SecretStore:
    """The secrets of rides this client asked for: a JSON map ride id -> secret, readable only by its owner.
    At most ``keep`` rides are remembered (the oldest are forgotten)."""

    def __init__(self, path: Path, keep: int = 500):
        self.path = Path(path)
        self.keep = keep

    def _load(self) -> dict[str, str]:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}

    def get(self, ride_id: str) -> str | None:
        return self._load().get(ride_id)

    def rides(self) -> list[str]:
        """The rides this client asked for, oldest first."""
        return [k for k in self._load() if not k.startswith("request:")]

    def put(self, ride_id: str, secret: str) -> None:
        data = self._load()
        data.pop(ride_id, None)
        data[ride_id] = secret
        data = dict(list(data.items())[-self.keep:])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
        os.replace(tmp, self.path)


class Client:
    """A rider client over one Zenoh session (also used by fleet-demo and the benchmarks)."""

    def __init__(self, session: zenoh.Session, site: str, timeout: float = 5.0, sender: str | None = None):
        self.session = session
        self.keys = schemas.Keys(site)
        self.timeout = timeout
        self.stamp = schemas.Stamper(sender or f"rider-{uuid.uuid4().hex[:8]}")
        self.secrets: dict[str, str] = {}  # ride id or "request:ID" -> the secret it was requested with
        self._lock = threading.Lock()  # a request sent twice at once (from two threads) carries one secret

    def call(self, key: str, msg: schemas.Message, expect) -> schemas.Message:
        """Send one query; return the reply message, raise Refused or Unavailable."""
        replies = self.session.get(key, payload=schemas.encode(self.stamp(msg)), encoding=ENCODING,
                                   timeout=self.timeout)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return schemas.decode(reply.ok.payload.to_bytes(), expect=expect)
                except schemas.SchemaError as exc:
                    raise Unavailable(f"the dispatcher sent a reply this client cannot read: {exc}") from None
            data = reply.err.payload.to_bytes()
            if data == b"Timeout":
                break
            try:
                raise Refused(schemas.decode(data, expect=RideRejected))
            except schemas.SchemaError:
                raise Unavailable(f"error reply: {data[:200]!r}") from None
        raise Unavailable(f"no dispatcher answered on {key} within {self.timeout:.0f} s: is fleet-dispatcher running "
                          f"for site {self.keys.site!r}? (A site's access control drops a query this credential may "
                          f"not make without a word, which looks the same: only operators may ask for the full fleet "
                          f"status or use the operators' keys.)")

    def request(self, pickup: Location, dropoff: Location, passengers: int = 1, request_id: str | None = None,
                rider: str | None = None, secret: str | None = None) -> RideAccepted:
        """Ask for a ride owned by ``secret`` (default: a new one, or the one this client used before for the same
        ``request_id``); the client remembers it for :meth:`cancel`."""
        request_id = request_id or f"r-{uuid.uuid4().hex[:16]}"
        with self._lock:
            secret = secret or self.secrets.get(f"request:{request_id}") or new_secret()
            if len(self.secrets) > 20_000:
                self.secrets.clear()
            self.secrets[f"request:{request_id}"] = secret  # kept before asking: a retry after a lost reply reuses it
        msg = RideRequest(request_id=request_id, pickup=pickup, dropoff=dropoff, passengers=passengers, rider=rider,
                          secret=secret)
        accepted = self.call(self.keys.ride_request, msg, RideAccepted)
        self.secrets[accepted.ride_id] = secret
        return accepted

    def cancel(self, ride_id: str, reason: str | None = None, secret: str | None = None,
               operator: bool = False) -> RideStatus:
        """Cancel a ride: as its rider (with its ``secret``) or, with ``operator``, on the operators' key."""
        key = self.keys.ops_ride_cancel if operator else self.keys.ride_cancel
        secret = secret or (None if operator else self.secrets.get(ride_id))
        return self.call(key, RideCancel(ride_id=ride_id, reason=reason, secret=secret), RideStatus)

    def status(self, ride_id: str, secret: str | None = None, operator: bool = False) -> RideStatus:
        """A ride's status: as its rider (a ride requested with a secret shows itself only with it) or, with
        ``operator``, any ride on the operators' key."""
        if operator:
            return self.call(self.keys.ops_ride_status, RideStatusQuery(ride_id=ride_id), RideStatus)
        secret = secret or self.secrets.get(ride_id)
        return self.call(self.keys.ride_status, RideStatusQuery(ride_id=ride_id, secret=secret), RideStatus)

    def fleet(self, include_finished: bool = False) -> FleetStatus:
        """The full fleet status (every cart's position: operators only where the site has access control)."""
        return self.call(self.keys.fleet_status, FleetStatusQuery(include_finished=include_finished), FleetStatus)

    def summary(self, pickup: Location | None = None) -> FleetSummary:
        """The riders' view of the fleet: counts, and how soon a free cart could be at ``pickup``."""
        return self.call(self.keys.fleet_summary, FleetSummaryQuery(pickup=pickup), FleetSummary)

    def follow(self, ride_id: str, on_event, on_miss=None):
        """Follow one ride's events: ``on_event(RideEvent)`` for each (from the dispatcher's history first, so
        subscribing after the request misses nothing; duplicates are possible, de-duplicate by ``event_index``),
        ``on_miss(n)`` when Zenoh reports ``n`` events it could not recover (ask :meth:`status` then). Returns the
        advanced subscriber: keep it referenced, ``undeclare()`` it when done. Callbacks run on Zenoh threads."""
        key = self.keys.ride_event(ride_id)

        def sample(s: zenoh.Sample) -> None:
            try:
                ev = schemas.decode(s.payload.to_bytes(), expect=RideEvent)
            except schemas.SchemaError:
                return
            if ev.ride_id == ride_id:
                on_event(ev)

        # No late-publisher detection: with it, zenoh 1.10 drops the history when a live event overtakes it
        # (measured: 13 of 60 fresh subscriptions lost their first events; 0 of 60 without it).
        sub = zext.declare_advanced_subscriber(
            self.session, key, sample, history=zext.HistoryConfig(detect_late_publishers=False, max_samples=HISTORY),
            recovery=zext.RecoveryConfig(periodic_queries=None, heartbeat=True))
        listener = sub.sample_miss_listener(lambda miss: on_miss(miss.nb)) if on_miss is not None else None
        return RideFollower(sub, listener)


class RideFollower:
    """What :meth:`Client.follow` declared; ``undeclare()`` ends it."""

    def __init__(self, subscriber, miss_listener=None):
        self.subscriber = subscriber
        self.miss_listener = miss_listener

    def undeclare(self) -> None:
        for entity in (self.miss_listener, self.subscriber):
            if entity is not None:
                with contextlib.suppress(zenoh.ZError):
                    entity.undeclare()


def _fmt_eta(eta, state: str | None = None):
    """``eta_s`` as words: until the drop-off while ``to_dropoff``, else until the pickup (§5.2)."""
    if eta is None:
        return ""
    return f", {'drop-off' if state == 'to_dropoff' else 'pickup'} in {eta:.0f} s"


def _who(rider: str | None) -> str:
    return f" ({rider})" if rider else ""


def snapped_note(what: str, asked, stop_xy) -> str | None:
    """A line for a pickup or drop-off point that was moved onto ground a cart can reach, else None."""
    if stop_xy is None or (asked.x is None and asked.lat is None):
        return None
    if asked.x is None:
        return f"  {what} {asked}: the cart stops at ({stop_xy[0]:.1f}, {stop_xy[1]:.1f}) m"
    dist = math.hypot(stop_xy[0] - asked.x, stop_xy[1] - asked.y)
    if dist <= SNAP_NOTE_M:
        return None
    return (f"  {what} {asked} m is not on ground a cart can reach: the cart stops at "
            f"({stop_xy[0]:.1f}, {stop_xy[1]:.1f}) m, {dist:.0f} m away")


def ride_text(ride) -> str:
    """One ride (RideSummary or RideStatus) as a line: id, rider, from -> to, state, cart, ETA."""
    return (f"{ride_head(ride.ride_id, ride.rider, ride.pickup, ride.dropoff)}: {ride.state}"
            f"{', cart ' + ride.cart_id if ride.cart_id else ''}{_fmt_eta(ride.eta_s, ride.state)}")


def print_fleet(fs: FleetStatus) -> None:
    riders = {r.ride_id: r.rider for r in fs.rides}
    print(f"{'cart':<14} {'online':<6} {'mode':<9} {'battery':>7}  {'ride':<24} where")
    for c in fs.carts:
        bat = f"{c.battery:.0%}" if c.battery is not None else "-"
        ride = f"{c.ride_id}{_who(riders.get(c.ride_id))}" if c.ride_id else "-"
        xy = (c.x, c.y) if c.x is not None else None
        print(f"{c.cart_id:<14} {'yes' if c.online else 'NO':<6} {mode_text(c.mode, c.online):<9} {bat:>7}  "
              f"{ride:<24} {where_text(c.place, c.place_m, xy)}" + ("" if c.in_service else "  (out of service)"))
    print(f"\n{len(fs.rides)} open rides; counters (docs/protocol.md, FleetStatus): "
          + ", ".join(f"{k}={v}" for k, v in fs.counters))
    for inc in fs.incidents:
        if not inc.resolved:
            print(f"INCIDENT {inc.incident_id}: {inc.text}")
    c = fs.controls
    if c.paused or c.recalled or c.cart_path_only or c.areas:
        print("standing orders (fleet-ops status):\n  " + controls_text(c).replace("\n", "\n  "))


def print_summary(fs: FleetSummary, at: str | None = None) -> None:
    print(f"carts online {fs.carts_online}, free {fs.carts_available}; rides open {fs.rides_open}, waiting for a "
          f"cart {fs.rides_waiting}")
    if at:
        print(f"a free cart could be at {at} in about {fs.pickup_eta_s:.0f} s" if fs.pickup_eta_s is not None
              else f"no free cart for {at} right now: a ride would wait in the queue")
    if fs.settling_s > 0:
        print(f"the dispatcher assigns rides again in {fs.settling_s:.0f} s (it has just started or lost many carts)")
    if fs.notice:
        print(fs.notice)


def follow(client: Client, ride_id: str, quiet_s: float = 30.0, grace_s: float = 0.5, rider: str | None = None) -> int:
    """Print every event of ``ride_id`` (with its ``rider``'s name), in order, until it ends; return the exit status
    (0 completed, 1 not).

    Events come from :meth:`Client.follow` (history, then live, recovered after a cut). An event that comes
    before the one it follows waits up to ``grace_s`` for it; what is still missing then, what Zenoh reports as
    lost, and ``quiet_s`` without any event are filled in from the ride's status history."""
    events: queue.Queue = queue.Queue()
    follower = client.follow(ride_id, events.put, events.put)  # a RideEvent, or the number of events lost
    pending: dict[int, RideEvent] = {}
    n = 0  # events 0 .. n-1 are printed
    gap_since: float | None = None
    who = _who(rider)

    def show(index: int, state: str, text: str) -> int | None:
        print(f"{time.strftime('%H:%M:%S')} {ride_id}{who} {state}{text}", flush=True)
        if state in schemas.TERMINAL_RIDE_STATES:
            return 0 if state == "completed" else 1
        return None

    def show_event(ev: RideEvent) -> int | None:
        extra = f", cart {ev.cart_id}" if ev.cart_id else ""
        return show(ev.event_index, ev.state, f"{extra}{_fmt_eta(ev.eta_s, ev.state)}{' - ' + ev.reason if ev.reason else ''}")

    try:
        while True:
            while n in pending:
                done = show_event(pending.pop(n))
                n += 1
                if done is not None:
                    return done
            gap_since = (gap_since or time.monotonic()) if pending else None
            wait = quiet_s if gap_since is None else max(0.0, gap_since + grace_s - time.monotonic())
            try:
                item = events.get(timeout=wait)
            except queue.Empty:
                item = None
            if isinstance(item, RideEvent):
                if item.event_index >= n:
                    pending[item.event_index] = item
                continue
            why = (f"{item} event(s) lost" if isinstance(item, int) else "events missed" if pending
                   else f"no event for {quiet_s:.0f} s")
            st = client.status(ride_id)
            if len(st.history) <= n and not pending:
                print(f"{time.strftime('%H:%M:%S')} {ride_id}{who} {st.state} ({why}){_fmt_eta(st.eta_s, st.state)}", flush=True)
            for i in range(n, len(st.history)):
                ev = pending.pop(i, None)
                done = show_event(ev) if ev else show(i, st.history[i].state, f" ({why}: from the ride's history)")
                n = i + 1
                if done is not None:
                    return done
            pending = {i: ev for i, ev in pending.items() if i >= n}
            gap_since = None
    finally:
        follower.undeclare()


def add_site_options(p: argparse.ArgumentParser) -> None:
    """The options every site client takes (fleet-ride, fleet-ops): which site, how to reach it, how long to wait."""
    p.add_argument("--site", default="demo", help="site name used in every key (default demo)")
    p.add_argument("--connect", action="append", help="router endpoint (default tcp/127.0.0.1:7447, or the "
                   "endpoints of --zenoh-config)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 client config (TLS, credentials)")
    p.add_argument("--timeout", type=seconds, default=5.0, help="seconds to wait for the dispatcher (default 5)")
    p.add_argument("--json", action="store_true", help="print replies as JSON")


def site_settings(args) -> list:
    """The Zenoh client settings for the options of :func:`add_site_options` (raises SchemaError for a bad site id,
    TransportConfigError for bad endpoints)."""
    schemas.check_id(args.site, "site")
    connect = args.connect or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
    return session_settings("client", connect=connect, lease_ms=None, from_file=bool(args.zenoh_config))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-ride", description="Request, follow and cancel golf-cart rides.",
                                epilog=f"Locations: {schemas.LOCATION_FORMS}.")
    add_site_options(p)
    p.add_argument("--secrets", type=Path, default=None, help="where the secrets of your rides are kept (default "
                   "$XDG_STATE_HOME/fairway/ride-secrets.json)")
    ops = argparse.ArgumentParser(add_help=False)
    ops.add_argument("--operator", action="store_true", help="use the operators' keys (needs operator credentials)")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="{request,follow,cancel,status,fleet}")
    r = sub.add_parser("request", help="ask for a ride", epilog=f"Locations: {schemas.LOCATION_FORMS}.")
    r.add_argument("--from", dest="pickup", required=True, help="where to be picked up: a place name, x,y "
                   "(course metres) or geo:LAT,LON")
    r.add_argument("--to", dest="dropoff", required=True, help="where to go (same forms as --from)")
    r.add_argument("--passengers", type=passengers, default=1, help="1-8 (default 1)")
    r.add_argument("--request-id", help="idempotency key (default: a new one)")
    r.add_argument("--rider", help="a name to show the operator and on every line about this ride")
    r.add_argument("--wait", action="store_true", help="print each ride event until the ride ends")
    f = sub.add_parser("follow", help="print a ride's events (from its start) until it ends")
    f.add_argument("ride", help="the ride id, e.g. ride-000012")
    c = sub.add_parser("cancel", help="cancel a ride (before boarding)", parents=[ops])
    c.add_argument("ride", help="the ride id, e.g. ride-000012")
    c.add_argument("--reason", help="why (shown to the operator)")
    c.add_argument("--secret", help="the ride's secret (default: the one kept when this client asked for it)")
    s = sub.add_parser("status", help="a ride's state, or your rides (with --operator: every open ride)",
                       parents=[ops])
    s.add_argument("ride", nargs="?", help="the ride id (default: list your rides)")
    s.add_argument("--secret", help="the ride's secret (default: the one kept when this client asked for it)")
    fl = sub.add_parser("fleet", help="carts online and free, rides waiting (with --operator: a table of carts: "
                        "mode, battery, ride and rider, where)", parents=[ops])
    fl.add_argument("--at", help="a pickup: how soon a free cart could be there")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser().parse_args(schemas.location_argv(argv, ("--from", "--to", "--at")))
    pickup = dropoff = at = None
    try:
        settings = site_settings(args)
        if args.cmd == "request":
            pickup, dropoff = typed_location(args.pickup, "--from"), typed_location(args.dropoff, "--to")
        if args.cmd == "fleet" and args.at:
            at = typed_location(args.at, "--at")
        if args.cmd in ("follow", "cancel") or (args.cmd == "status" and args.ride):
            schemas.check_id(args.ride, "ride")
    except (TransportConfigError, schemas.SchemaError) as exc:
        print(f"fleet-ride: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_session(settings, args.zenoh_config, what="the site router", retry=RETRY)
    except SessionError as exc:
        print(f"fleet-ride: {exc}", file=sys.stderr)
        return 3
    try:
        client = Client(session, args.site, timeout=args.timeout)
        store = SecretStore(args.secrets or default_secrets_path())
        try:
            return run_command(args, client, store, pickup, dropoff, at)
        except Refused as exc:
            print(f"fleet-ride: refused ({exc.msg.code}): {exc.msg.message}", file=sys.stderr)
            return 1
        except Unavailable as exc:
            print(f"fleet-ride: {exc}", file=sys.stderr)
            return 3
        except KeyboardInterrupt:
            return 130
    finally:
        session.close()


def typed_location(text: str, option: str) -> Location:
    """``schemas.parse_location`` with the option named in its error."""
    try:
        return schemas.parse_location(text)
    except schemas.SchemaError as exc:
        raise schemas.SchemaError(f"{option} {exc}") from None


def run_command(args, client: Client, store: SecretStore, pickup, dropoff, at) -> int:
    if args.cmd == "request":
        # A retry with the same --request-id must show the same secret (else it is another ride).
        again = store.get(f"request:{args.request_id}") if args.request_id else None
        secret = again or new_secret()
        acc = client.request(pickup, dropoff, args.passengers, args.request_id, args.rider, secret)
        store.put(acc.ride_id, secret)
        if args.request_id:
            store.put(f"request:{args.request_id}", secret)
        if args.json:
            print(json.dumps(acc.to_wire()))
        else:
            where = f"cart {acc.cart_id}" if acc.cart_id else f"waiting for a cart ({acc.queue_position} ahead)"
            print(f"{ride_head(acc.ride_id, args.rider, pickup, dropoff, args.passengers)}: accepted, "
                  f"{where}{_fmt_eta(acc.eta_s)}", flush=True)
            for note in (snapped_note("pickup", pickup, acc.pickup_xy), snapped_note("drop-off", dropoff, acc.dropoff_xy)):
                if note:
                    print(note, flush=True)
        return follow(client, acc.ride_id, rider=args.rider) if args.wait else 0
    if args.cmd == "follow":
        secret = store.get(args.ride)
        if secret:
            client.secrets[args.ride] = secret  # for the status queries that fill gaps
        return follow(client, args.ride)
    if args.cmd == "cancel":
        secret = args.secret or (None if args.operator else store.get(args.ride))
        st = client.cancel(args.ride, args.reason, secret=secret, operator=args.operator)
        print(json.dumps(st.to_wire()) if args.json else ride_text(st))
        return 0
    if args.cmd == "status":
        if args.ride:
            st = client.status(args.ride, secret=args.secret or store.get(args.ride), operator=args.operator)
            if args.json:
                print(json.dumps(st.to_wire()))
            else:
                print(ride_text(st))
                for h in st.history:
                    print(f"  {time.strftime('%H:%M:%S', time.localtime(h.ts))} {h.state}")
            return 0
        if args.operator:
            fs = client.fleet()
            if args.json:
                print(json.dumps(fs.to_wire()["rides"]))
            for ride in [] if args.json else fs.rides:
                print(ride_text(ride))
            if not fs.rides and not args.json:
                print("no open rides")
            return 0
        mine = store.rides()[-20:]
        if not mine:
            print("no rides asked for from here (the secrets are kept in "
                  f"{store.path}); an operator sees every ride with --operator")
        for ride_id in mine:
            try:
                st = client.status(ride_id, secret=store.get(ride_id))
            except Refused:
                continue  # forgotten by the dispatcher (ended long ago)
            print(json.dumps(st.to_wire()) if args.json else ride_text(st))
        return 0
    if args.operator:
        fs = client.fleet()
        if args.json:
            print(json.dumps(fs.to_wire()))
        else:
            print_fleet(fs)
        return 0
    summary = client.summary(at)
    if args.json:
        print(json.dumps(summary.to_wire()))
    else:
        print_summary(summary, args.at)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
