"""``fleet-cart``: the agent that runs on one golf cart.

    fleet-cart --id cart-01 --site demo --connect tcp/127.0.0.1:7447 --course default --start clubhouse \
               [--speedup K] [--wait] [--config cart.toml] [--zenoh-config deploy/cart.json5] [--fleet N]

Settings come from ``--config`` (a TOML file with a ``[cart]`` table using the same names, underscores for
dashes) and then from the command line, which wins. Exit status: 0 after a clean stop (SIGINT/SIGTERM),
2 for bad settings, 3 when the router cannot be reached, 4 when another process already runs as this cart id
(it holds the cart's liveliness token: two agents would both take the cart's orders).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

import schemas
from planner import CourseError, UnknownPlaceError, load_course
from planner.pulloffs import PullOffs
from schemas.transport import DEFAULT_LEASE_MS, TransportConfigError, session_settings

from .core import CartCore
from .errors import ConfigError
from .node import CartNode, ids_already_online
from .vehicle import SimulatedVehicle
from .zenoh_session import SessionError, open_session

log = logging.getLogger("cart_agent")

DEFAULTS = {
    "site": "demo",
    "connect": None,  # default tcp/127.0.0.1:7447, unless --zenoh-config names the routers
    "course": "default",
    "start": "clubhouse",
    "speedup": 1.0,
    "battery": 1.0,
    "heading_deg": 90.0,
    "lease_ms": DEFAULT_LEASE_MS,
    "wait": False,
    "fleet": 0,
    "log_level": "info",
    "rider_aboard": None,
    "spread": False,
    "zenoh_config": None,
}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-cart", description="Run the agent of one golf cart (simulated vehicle).")
    p.add_argument("--id", help="cart id, e.g. cart-01 (letters, digits and . _ : ~ + = , - only)")
    p.add_argument("--site", help="site name used in every key (default demo)")
    p.add_argument("--connect", action="append", help="router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--course", help="built-in course name or path to a course TOML (default: default)")
    p.add_argument("--start", help="where the cart starts: a place name, x,y in course metres or geo:LAT,LON")
    p.add_argument("--heading-deg", type=float, help="initial heading, degrees counter-clockwise from east")
    p.add_argument("--speedup", type=float, help="simulated seconds per wall second (default 1)")
    p.add_argument("--battery", type=float, help="initial state of charge 0..1 (default 1)")
    p.add_argument("--wait", action="store_true", default=None, help="wait for the router instead of failing")
    p.add_argument("--lease-ms", type=int, help="Zenoh lease in ms: how fast a hung cart is noticed (default 2000)")
    p.add_argument("--zenoh-config", help="a Zenoh JSON5 config (TLS, credentials); endpoints given here win")
    p.add_argument("--config", help="a TOML file with a [cart] table of these settings")
    p.add_argument("--fleet", type=int, help="run N simulated carts in this one process (load tests): ids ID-001..")
    p.add_argument("--spread", action="store_true", default=None, help="with --fleet: park the carts at every named "
                   "place of the course in turn (as on a golf day), not all around --start")
    p.add_argument("--log-level", help="debug, info, warning or error (default info)")
    p.add_argument("--rider-aboard", metavar="RIDE", help="simulation only: the cart starts with the rider of this "
                   "ride in it (an agent restarted where it stood, with its rider still sitting there)")
    return p


def load_settings(argv: list[str] | None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    args = parser().parse_args(schemas.location_argv(list(argv), ("--start",)))
    settings = dict(DEFAULTS)
    if args.config:
        path = Path(args.config)
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8")).get("cart", {})
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read the cart config: {exc}") from None
        unknown = set(table) - set(DEFAULTS) - {"id"}
        if unknown:
            raise ConfigError(f"{path}: unknown settings {', '.join(sorted(unknown))}; known: "
                              f"{', '.join(sorted(set(DEFAULTS) | {'id'}))}")
        settings.update(table)
        if isinstance(settings.get("connect"), str):
            settings["connect"] = [settings["connect"]]
    for key, value in vars(args).items():
        if key != "config" and value is not None:
            settings[key] = value
    if not settings.get("id"):
        raise ConfigError("no cart id: pass --id cart-01 (or set id in the [cart] table of --config)")
    try:
        schemas.check_id(settings["id"], "cart id")
        schemas.check_id(settings["site"], "site")
        if settings.get("rider_aboard"):
            schemas.check_id(settings["rider_aboard"], "--rider-aboard ride id")
    except schemas.SchemaError as exc:
        raise ConfigError(str(exc)) from None
    if not (math.isfinite(float(settings["speedup"])) and 0.01 <= float(settings["speedup"]) <= 1000):
        raise ConfigError(f"--speedup must be between 0.01 and 1000, got {settings['speedup']}")
    if not 0.0 <= float(settings["battery"]) <= 1.0:
        raise ConfigError(f"--battery must be between 0 and 1, got {settings['battery']}")
    if int(settings["fleet"]) < 0 or int(settings["fleet"]) > 2000:
        raise ConfigError("--fleet must be between 0 and 2000")
    return settings


FLEET_SPACING_M = 10.0  # between the start positions of a --fleet's carts: a cart drives out between two parked
# ones keeping 5 m from each, more than the 4.68 m (separation + 1 m) the reservations keep from a standing cart


PULL_OFF_CLEARANCE_M = 9.98  # as the dispatcher's pull-off spots: the separation + 1.5 m + two turning radii


def spread_poses(course, count: int) -> list[tuple[float, float]]:
    """Course-metre start positions for a fleet spread over the course as on a golf day: carts waiting off the path
    (on the spots the dispatcher pulls carts off to after a drop-off) beside every named place in turn (chargers
    excepted), ``FLEET_SPACING_M`` apart."""
    grid = course.planning_grid()
    spots = PullOffs(course, grid, PULL_OFF_CLEARANCE_M)
    places = sorted(p.name for p in course.places.values() if p.kind != "charger")
    taken: list[tuple[float, float]] = []
    full: set[str] = set()
    while len(taken) < count and len(full) < len(places):
        for name in places:
            if name in full or len(taken) == count:
                continue
            cell = spots.near(grid.cell_of(name), np.asarray(taken).reshape(-1, 2), FLEET_SPACING_M)
            if cell is None:
                full.add(name)
                continue
            taken.append(course.cell_to_xy(*cell))
    if len(taken) < count:
        raise ConfigError(f"--fleet {count} --spread: only {len(taken)} spots off the paths, {FLEET_SPACING_M:.0f} m "
                          "apart, near the course's places; use fewer carts")
    return taken


def start_poses(course, start: str, count: int) -> list[tuple[float, float]]:
    """Course-metre start positions: the start place (or x,y), and for a fleet reachable cells near it, at least
    ``FLEET_SPACING_M`` apart (parking bays: carts parked closer than the dispatcher's separation could not all
    pull out)."""
    grid = course.planning_grid()
    try:
        loc = schemas.parse_location(start)
    except schemas.SchemaError as exc:
        raise ConfigError(f"--start: {exc}") from None
    if loc.place is not None:
        try:
            cell = grid.cell_of(loc.place)
        except UnknownPlaceError as exc:
            raise ConfigError(f"--start: {exc}") from None
    else:
        x, y = (loc.x, loc.y) if loc.x is not None else course.latlon_to_xy(loc.lat, loc.lon)
        if not course.contains_xy(x, y):
            raise ConfigError(f"--start {start!r} is outside the course: course metres run from (0, 0) at its "
                              f"bottom-left corner to ({course.width_m:.0f}, {course.height_m:.0f})")
        cell = grid.snap_xy(x, y)
    if count <= 1:
        return [course.cell_to_xy(*cell)]
    free = np.argwhere(grid.grid.components == grid.main_component)
    d = np.hypot(free[:, 0] - cell[0], free[:, 1] - cell[1])
    spacing = FLEET_SPACING_M / course.resolution_m
    k = int(math.ceil(spacing))
    taken = np.zeros(grid.grid.components.shape, dtype=bool)  # cells closer than the spacing to a pick
    rr, cc = np.ogrid[-k : k + 1, -k : k + 1]
    disc = rr * rr + cc * cc < spacing * spacing
    rows, cols = taken.shape
    picks: list[tuple[int, int]] = []
    for r, c in free[np.argsort(d, kind="stable")].tolist():
        if taken[r, c]:
            continue
        picks.append((r, c))
        if len(picks) == count:
            break
        r0, r1, c0, c1 = max(r - k, 0), min(r + k + 1, rows), max(c - k, 0), min(c + k + 1, cols)
        taken[r0:r1, c0:c1] |= disc[r0 - r + k : r1 - r + k, c0 - c + k : c1 - c + k]
    if len(picks) < count:
        raise ConfigError(f"--fleet {count}: only {len(picks)} start positions {FLEET_SPACING_M:.0f} m apart fit on "
                          f"the course; use fewer carts")
    return [course.cell_to_xy(r, c) for r, c in picks]


def main(argv: list[str] | None = None) -> int:
    try:
        settings = load_settings(argv)
    except ConfigError as exc:
        print(f"fleet-cart: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=str(settings["log_level"]).upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        course = load_course(settings["course"])
        count = int(settings["fleet"])
        poses = (spread_poses(course, count) if settings["spread"] and count > 1
                 else start_poses(course, str(settings["start"]), count))
        keys = schemas.Keys(settings["site"])
        ids = [settings["id"]] if count == 0 else [f"{settings['id']}-{i:03d}" for i in range(1, count + 1)]
        for cid in ids:
            schemas.check_id(cid, "cart id")
        if not settings["connect"]:
            settings["connect"] = [] if settings["zenoh_config"] else ["tcp/127.0.0.1:7447"]
        zsettings = session_settings("client", connect=list(settings["connect"]), lease_ms=int(settings["lease_ms"]),
                                     wait=bool(settings["wait"]), from_file=bool(settings["zenoh_config"]))
    except (CourseError, ConfigError, TransportConfigError, schemas.SchemaError) as exc:
        print(f"fleet-cart: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    if settings["wait"]:
        log.info("waiting for the router at %s", ", ".join(settings["connect"]) or f"the endpoints of "
                 f"{settings['zenoh_config']}")
    try:
        session = open_session(zsettings, settings["zenoh_config"], what="the site router")
    except SessionError as exc:
        print(f"fleet-cart: {exc}", file=sys.stderr)
        return 3
    try:
        taken = ids_already_online(session, keys, ids, wait_s=max(3.0, 1.5 * int(settings["lease_ms"]) / 1000.0))
        if taken:
            shown = ", ".join(taken[:5]) + (f" and {len(taken) - 5} more" if len(taken) > 5 else "")
            log.error("refusing to start: %s already online on site %s", shown, keys.site)
            print(f"fleet-cart: {shown} {'is' if len(taken) == 1 else 'are'} already online on site {keys.site}: "
                  "another fleet-cart process holds the cart's liveliness token, and two agents would both take "
                  "its orders. Stop the other one first, or give this cart another --id", file=sys.stderr)
            return 4

        def on_signal(signum, _frame):
            log.info("received %s: stopping", signal.Signals(signum).name)
            stop.set()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        mono = time.monotonic()
        heading = math.radians(float(settings["heading_deg"]))
        cores = [CartCore(cid, keys, SimulatedVehicle(x, y, heading, battery=float(settings["battery"])),
                          speedup=float(settings["speedup"]), mono=mono)
                 for cid, (x, y) in zip(ids, poses, strict=True)]
        if settings.get("rider_aboard"):
            for core in cores:
                core.executor.aboard = settings["rider_aboard"]
        CartNode(session, keys, cores).run(stop)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
