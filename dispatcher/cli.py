"""``fleet-dispatcher``: the site's dispatcher (and, by default, its Zenoh router).

    fleet-dispatcher --site demo --course default --listen tcp/127.0.0.1:7447 --db rides.sqlite \
                     [--rrd fleet.rrd] [--rerun-grpc 127.0.0.1:9876] [--connect tcp/HOST:PORT] [--speedup K] \
                     [--cache-dir DIR | --no-cache]

With ``--listen`` (the default) the dispatcher is the site's router; with ``--connect`` it is a client of
existing routers (``fleet-router``), over two sessions (one for the carts, one for riders), each with a fresh random
id and opened again with a new one when it is locked out (:mod:`dispatcher.sessions`). Start-up: the Zenoh sessions
are opened first (carts reconnect at once), the planning grid is read from the table cache (or built), and the
dispatcher answers queries while a warm-up thread loads the planner's kernels and scipy (numba's on-disk cache,
which ``make`` fills) and then reads or builds its tables (landmarks, block graph); rides are accepted and
journaled meanwhile, assigned once the code is loaded (routes by exact A* until the tables are ready). Exit status:
0 after a clean stop, 2 bad settings, 3 Zenoh endpoint unusable, 4 the ride journal cannot be used.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time

import schemas
from cart_agent.zenoh_session import SessionError, open_session
from schemas.transport import DEFAULT_LEASE_MS, TransportConfigError, session_settings

from .errors import ConfigError, JournalError, RouteError
from .sessions import DEFAULT_LOCKOUT_S, Link, fresh_zid

# The planner, the core and numpy's users are imported in main() once the Zenoh sessions are open (a third of a
# second of imports: carts and riders reconnect meanwhile, a client retrying every 250 ms gets in a retry earlier).
log = logging.getLogger("dispatcher")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-dispatcher", description="Run the ride dispatcher of a fairway site.")
    p.add_argument("--site", default="demo", help="site name used in every key (default demo)")
    p.add_argument("--course", default="default", help="built-in course name or path to a course TOML")
    p.add_argument("--listen", action="append", help="be the site router on this endpoint (default "
                   "tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", help="be a client of this router instead (repeatable)")
    p.add_argument("--db", default="rides.sqlite", help="the ride journal (SQLite file; created if missing)")
    p.add_argument("--rrd", help="record the fleet to this rerun file")
    p.add_argument("--rerun-grpc", help="serve a live rerun stream on HOST:PORT (use 127.0.0.1:PORT)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second (as the carts)")
    p.add_argument("--planner", default="guided", help="route planner: guided (the default: guided segmented A*), "
                   "exact (plain A*) or line (the paper's straight-line split points)")
    p.add_argument("--segments", type=int, default=6, help="segments for segmented A* (default 6)")
    p.add_argument("--id", default="dispatcher", help="this dispatcher's id (sender of its messages)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config (TLS, credentials, access control)")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, help="Zenoh lease in ms (default 2000)")
    p.add_argument("--lockout-s", type=float, default=DEFAULT_LOCKOUT_S, help="with --connect: a session that has "
                   "had no router this long is opened again with a fresh id (its id may be held by another client; "
                   "default 3 wall seconds)")
    p.add_argument("--grace-s", type=float, default=10.0, help="after a mass loss of carts wait this long before "
                   "reassigning (wall seconds)")
    p.add_argument("--settle-s", type=float, default=3.0, help="after start, wait this long for carts to report")
    p.add_argument("--boarding-s", type=float, default=20.0, help="dwell at a pickup (simulated seconds)")
    p.add_argument("--alighting-s", type=float, default=15.0, help="dwell at a drop-off (simulated seconds)")
    p.add_argument("--battery-reserve", type=float, default=0.25, help="below this charge a cart goes to charge")
    p.add_argument("--rescue-after-s", type=float, default=20.0, help="a cart lost with its rider aboard has this "
                   "long to come back before a rescue is sent (wall seconds)")
    p.add_argument("--no-warmup", action="store_true", help="skip preparing the landmark heuristic and the travel "
                   "times to named places (the block graph of the guided planner is still prepared)")
    p.add_argument("--cache-dir", help="where the planner's precomputed tables are kept (default $FAIRWAY_CACHE, "
                   "else ~/.cache/fairway)")
    p.add_argument("--no-cache", action="store_true", help="build the planner's tables in memory only")
    p.add_argument("--no-traffic", action="store_true", help="plan every cart alone (no space-time reservations: "
                   "carts may meet head-on; for comparison only)")
    p.add_argument("--log-level", default="info", help="debug, info, warning or error (default info)")
    return p


def table_cache(args):
    """The planner's table cache of ``--cache-dir`` (None with ``--no-cache``)."""
    from planner.tables import TableCache

    return None if args.no_cache else TableCache(args.cache_dir)


def build_core(args, course, now: float, journal, cache=None):
    """The dispatcher core over ``journal`` (a dispatcher.journal.Journal) with its planner on ``course``, its
    tables in ``cache`` (a planner.tables.TableCache, or None)."""
    from .core import Config, Dispatcher
    from .routes import RoutePlanner

    cfg = Config(site=args.site, dispatcher_id=args.id, speedup=args.speedup, battery_reserve=args.battery_reserve,
                 boarding_s=args.boarding_s, alighting_s=args.alighting_s, grace_s=args.grace_s,
                 settle_s=args.settle_s, traffic=not args.no_traffic, rescue_after_s=args.rescue_after_s)
    planner = RoutePlanner(course, method=args.planner, segments=args.segments, cache=cache)
    return Dispatcher(cfg, planner, journal.load(), now=now)


def open_links(settings: list, config_file: str | None, client: bool, lockout_s: float) -> list[Link]:
    """The dispatcher's sessions, each with a fresh random id: as a client of a router, a fleet and a rider
    session that are opened again (with new ids) when locked out; as the router, its one router session."""

    def opener(what: str, first: bool):
        def open_one():
            extra = [("id", fresh_zid())]
            if not first:
                extra.append(("connect/timeout_ms", 2000))  # a re-open must not wait for a router that is down
            return open_session(settings + extra, config_file, what=what)
        return open_one

    if not client:
        return [Link("fleet", opener("the Zenoh endpoint", True)())]
    links: list[Link] = []
    try:
        for name in ("fleet", "rider"):
            session = opener("the Zenoh endpoint", True)()
            links.append(Link(name, session, opener(f"the Zenoh endpoint ({name} session)", False), lockout_s))
    except SessionError:
        for link in links:
            link.close()
        raise
    return links


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    os.environ.pop("FORCE_RERUN_ANALYTICS", None)  # rerun's analytics stay off in this process (see viewer.py)
    os.environ.setdefault("CI", "1")
    try:
        schemas.check_id(args.site, "site")
        schemas.check_id(args.id, "dispatcher id")
        if args.connect and args.listen:
            raise ConfigError("use --listen (be the router) or --connect (use a router), not both")
        if not (0.01 <= args.speedup <= 1000):
            raise ConfigError(f"--speedup must be between 0.01 and 1000, got {args.speedup}")
        grpc = None
        if args.rerun_grpc:
            from .viz import check_grpc_address

            try:
                grpc = check_grpc_address(args.rerun_grpc)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        if not 0.5 <= args.lockout_s <= 3600:
            raise ConfigError(f"--lockout-s must be between 0.5 and 3600 seconds, got {args.lockout_s}")
        if args.zenoh_config and not args.connect and not args.listen:
            raise ConfigError("with --zenoh-config say how to join the site: --connect tls/ROUTER:PORT (a client of "
                              "the router, as the deploy/ files are written) or --listen ENDPOINT (be the router)")
        if args.connect:
            zsettings = session_settings("client", connect=args.connect, lease_ms=args.lease_ms, wait=True,
                                         from_file=bool(args.zenoh_config))
        else:
            listen = args.listen or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])
            zsettings = session_settings("router", listen=listen, lease_ms=args.lease_ms)
    except (ConfigError, TransportConfigError, schemas.SchemaError) as exc:
        print(f"fleet-dispatcher: {exc}", file=sys.stderr)
        return 2
    viz = None
    links: list[Link] = []
    core = None
    journal = None
    try:
        try:  # first of all, so that carts and riders are connected again while the planner gets ready
            links = open_links(zsettings, args.zenoh_config, client=bool(args.connect), lockout_s=args.lockout_s)
        except SessionError as exc:
            print(f"fleet-dispatcher: {exc}", file=sys.stderr)
            return 3
        from planner import CourseError, load_course

        from .edge import DispatcherNode
        from .journal import Journal
        from .routes import METHODS

        if args.planner not in METHODS:
            print(f"fleet-dispatcher: --planner must be one of {', '.join(METHODS)}, got {args.planner!r}",
                  file=sys.stderr)
            return 2
        cache = table_cache(args)
        try:
            course = load_course(args.course, cache=cache)  # (the terrain read from the cache, not the PNG)
        except CourseError as exc:
            print(f"fleet-dispatcher: {exc}", file=sys.stderr)
            return 2
        if not course.places_of_kind("charger"):
            log.warning("course %s has no place of kind 'charger': carts low on battery cannot be sent to charge "
                        "(see docs/courses.md, 'Chargers')", course.name)
        try:
            journal = Journal(args.db)
        except JournalError as exc:
            print(f"fleet-dispatcher: {exc}", file=sys.stderr)
            return 4
        t0 = time.perf_counter()
        try:
            core = build_core(args, course, time.time(), journal, cache)
        except JournalError as exc:
            print(f"fleet-dispatcher: {exc}", file=sys.stderr)
            return 4
        except RouteError as exc:
            print(f"fleet-dispatcher: {exc}", file=sys.stderr)
            return 2
        log.info("planning grid and ride book ready in %.2f s (table cache: %s)", time.perf_counter() - t0,
                 core.planner.cache.directory if core.planner.cache else "off")
        core.planner.ready = False  # until the warm-up below has loaded the code: rides are queued, not assigned

        def warm_up() -> None:  # once the dispatcher serves, so that it does not hold up the first answers
            log.info("preparing the planner (code, then tables) in the background")
            core.planner.prepare_in_background(landmarks=0 if args.no_warmup else 8, places=not args.no_warmup)
        if args.rrd or args.rerun_grpc:
            from .viz import FleetViz

            viz = FleetViz(course, rrd_path=args.rrd, grpc=grpc, speedup=args.speedup)
        core.settle_until = time.time() + args.settle_s  # the carts are counted from when we can hear them
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda signum, _f: (log.info("received %s: stopping", signal.Signals(signum).name),
                                                   stop.set()))
        node = DispatcherNode(links[0], schemas.Keys(args.site), core, journal, viz=viz, rider=links[-1],
                              client=bool(args.connect), on_serving=warm_up)
        node.run(stop)
        if node.fatal:
            print(f"fleet-dispatcher: {node.fatal}", file=sys.stderr)
            return 4
        return 0
    finally:
        if core is not None:  # (a table build under way is left: run() ends by os._exit, no interpreter teardown)
            core.planner.stop_preparing(timeout=1.0)
        for link in links:
            link.close()
        if viz is not None:
            viz.close()
        if journal is not None:
            journal.close()
        log.info("stopped")


def run() -> None:
    """The console script: ``main``, then leave at once. Everything that must outlive the process was written and
    closed by then (the journal committed and closed, the Zenoh session closed, the recording flushed); the
    interpreter's own teardown would only free hundreds of MB of objects one by one, which takes seconds on a busy
    machine (long enough for a supervisor to kill the process as hung)."""
    code = main()
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run()
