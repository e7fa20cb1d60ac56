"""``fleet-ops``: the course manager's controls (api/ops/command, protocol 1.3 §6.1; operator credentials only).

    fleet-ops status                                  the standing orders in force
    fleet-ops out-of-service CART [--reason TEXT]     it hands back or finishes its ride, then parks
    fleet-ops in-service CART
    fleet-ops recall [--reason TEXT]                  pause and send every cart to the barn
    fleet-ops pause [--reason TEXT] | resume          refuse new rides (waiting ones keep their place) | again
    fleet-ops charge CART                             to a charger now (or after its ride)
    fleet-ops cart-path-only on|off [--reason TEXT]   keep carts off fairways and rough
    fleet-ops close-area X,Y X,Y X,Y ... [--name N]   a keep-out polygon in course metres
    fleet-ops close-area geo:LAT,LON geo:LAT,LON ...  the same in WGS84 degrees
    fleet-ops slow-zone X,Y X,Y X,Y ... --max-speed 2.5   a speed limit inside (m/s; or 9km/h, 6mph)
    fleet-ops lift AREA                               end a closed area or slow zone (ids: fleet-ops status)

Exit status: 0 done, 1 the dispatcher refused (the reason is printed; nothing was changed), 2 bad usage,
3 no dispatcher answered.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

import schemas
from cart_agent.zenoh_session import SessionError, open_session
from schemas import OpsCommand, OpsResult
from schemas.transport import TransportConfigError

from .ride_cli import RETRY, Client, Refused, Unavailable, add_site_options, site_settings
from .words import controls_text

SPEED_UNITS = {"m/s": 1.0, "mps": 1.0, "km/h": 1 / 3.6, "kmh": 1 / 3.6, "kph": 1 / 3.6, "mph": 0.44704}
_CORNER = re.compile(r"-?[0-9.]+\s*,\s*-?[0-9.]+")
COMMANDS = {"status": "controls", "out-of-service": "out_of_service", "in-service": "in_service", "recall": "recall",
            "pause": "pause", "resume": "resume", "charge": "charge", "cart-path-only": "cart_path_only",
            "close-area": "close_area", "slow-zone": "slow_zone", "lift": "lift_area"}


class Usage(Exception):
    """Something typed wrong: the message says how to write it."""


def speed(text: str) -> float:
    """A speed limit as typed (``2.5``, ``2.5m/s``, ``9km/h``, ``6 mph``) -> m/s, within what a cart drives."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z/]*)\s*", text)
    if m is None:
        raise Usage(f"--max-speed {text!r}: write a number with an optional unit, e.g. 2.5 (m/s), 9km/h or 6mph")
    value, unit = float(m.group(1)), (m.group(2) or "m/s").lower()
    if unit not in SPEED_UNITS:
        raise Usage(f"--max-speed {text!r}: unknown unit {m.group(2)!r}; use m/s (the default), km/h or mph")
    mps = value * SPEED_UNITS[unit]
    if not 0.5 <= mps <= 15.0:
        hint = f" (did you mean {value:g}km/h?)" if unit == "m/s" and 0.5 <= value / 3.6 <= 15.0 else ""
        raise Usage(f"--max-speed {text}: a cart's speed limit is 0.5 to 15 m/s (1.8 to 54 km/h), got {mps:.2f} m/s"
                    + hint)
    return mps


def corners(typed: list[str]) -> tuple[str, tuple[tuple[float, float], ...]]:
    """Polygon corners as typed -> ("polygon", course metres) or ("polygon_geo", (lat, lon) degrees)."""
    if len(typed) < 3:
        raise Usage(f"an area needs at least 3 corners (X,Y in course metres or geo:LAT,LON), got {len(typed)}")
    geo = [t.lower().startswith("geo:") for t in typed]
    if any(geo) and not all(geo):
        raise Usage("give every corner in one form: all X,Y (course metres) or all geo:LAT,LON")
    pts = []
    for t in typed:
        try:
            loc = schemas.parse_location(t)
        except schemas.SchemaError as exc:
            raise Usage(f"corner {exc}") from None
        if loc.place is not None:
            raise Usage(f"corner {t!r} is not X,Y in course metres or geo:LAT,LON (a place name is not a corner)")
        pts.append((loc.lat, loc.lon) if all(geo) else (loc.x, loc.y))
    return ("polygon_geo" if all(geo) else "polygon"), tuple(pts)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-ops", description="The course manager's controls: carts out of service, "
                                "recall, pause, cart-path-only, closed areas, slow zones (operator credentials).",
                                epilog="Every command is journaled by the dispatcher and stays in force across its "
                                "restarts until undone. Corners: X,Y in course metres (x east, y north from the "
                                "map's bottom-left corner) or geo:LAT,LON in degrees.")
    add_site_options(p)
    p.add_argument("--as", dest="operator", help="your name, journaled with the command")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    reason = argparse.ArgumentParser(add_help=False)
    reason.add_argument("--reason", default="", help="why (shown to operators; for pause and recall also to riders)")
    sub.add_parser("status", help="the standing orders in force")
    for name, what in (("out-of-service", "take a cart out of service: it hands back a ride it has not picked up, "
                        "delivers a rider aboard, then parks"), ("in-service", "put a cart back in service"),
                       ("charge", "send a cart to a charger now (or after its current job)")):
        s = sub.add_parser(name, help=what, parents=[reason])
        s.add_argument("cart", help="the cart's id, e.g. cart-03")
    sub.add_parser("recall", help="pause dispatch and send every cart to the barn (rides under way are finished)",
                   parents=[reason])
    sub.add_parser("pause", help="refuse new rides (waiting rides keep their place; rides under way go on)",
                   parents=[reason])
    sub.add_parser("resume", help="take rides again (and end a recall)")
    c = sub.add_parser("cart-path-only", help="keep every cart on the cart paths (off fairways and rough)",
                       parents=[reason])
    c.add_argument("state", choices=("on", "off"))
    for name, what in (("close-area", "close a polygon to carts (a cart inside is led out)"),
                       ("slow-zone", "limit carts' speed inside a polygon")):
        a = sub.add_parser(name, help=what, parents=[reason])
        a.add_argument("corners", nargs="+", metavar="CORNER", help="X,Y (course metres) or geo:LAT,LON, 3 or more")
        a.add_argument("--name", help="a short name to show, e.g. 'green 4 repair'")
        if name == "slow-zone":
            a.add_argument("--max-speed", required=True, help="the limit: m/s, or with a unit (9km/h, 6mph)")
    lift = sub.add_parser("lift", help="end a closed area or slow zone")
    lift.add_argument("area", help="its id, e.g. area-2 (fleet-ops status lists them)")
    return p


def build(args) -> OpsCommand:
    """The OpsCommand for parsed arguments (raises Usage or SchemaError)."""
    fields = {"command": COMMANDS[args.cmd], "reason": getattr(args, "reason", "") or "", "operator": args.operator}
    if getattr(args, "cart", None) is not None:
        fields["cart_id"] = schemas.check_id(args.cart, "cart")
    if args.cmd == "cart-path-only":
        fields["on"] = args.state == "on"
    if args.cmd in ("close-area", "slow-zone"):
        kind, pts = corners(args.corners)
        fields[kind] = pts
        fields["name"] = args.name
    if args.cmd == "slow-zone":
        fields["max_mps"] = speed(args.max_speed)
    if args.cmd == "lift":
        fields["area_id"] = schemas.check_id(args.area, "area")
    msg = OpsCommand(**fields)
    return schemas.decode(schemas.encode(msg))  # validated as the dispatcher will


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # A corner like -10,5 would be taken for an option: the corners go after a "--", the options before it.
    for i, arg in enumerate(argv):
        if arg in ("close-area", "slow-zone") and "--" not in argv:
            rest = argv[i + 1:]
            pos = [a for a in rest if _CORNER.fullmatch(a) or a.lower().startswith("geo:")]
            opts = [a for a in rest if a not in pos]
            argv = argv[: i + 1] + opts + ["--"] + pos
            break
    args = parser().parse_args(argv)
    try:
        settings = site_settings(args)
        msg = build(args)
    except (Usage, TransportConfigError, schemas.SchemaError) as exc:
        print(f"fleet-ops: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_session(settings, args.zenoh_config, what="the site router", retry=RETRY)
    except SessionError as exc:
        print(f"fleet-ops: {exc}", file=sys.stderr)
        return 3
    try:
        client = Client(session, args.site, timeout=args.timeout, sender="fleet-ops")
        try:
            res = client.call(client.keys.ops_command, msg, OpsResult)
        except Refused as exc:
            code = "" if exc.msg.code == "refused" else f" ({exc.msg.code})"
            print(f"fleet-ops: refused{code}: {exc.msg.message}", file=sys.stderr)
            return 1
        except Unavailable as exc:
            print(f"fleet-ops: {exc}", file=sys.stderr)
            return 3
        if args.json:
            print(json.dumps(res.to_wire()))
        else:
            if res.command != "controls":
                print(res.text)
            print(controls_text(res.controls))
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        session.close()


if __name__ == "__main__":
    raise SystemExit(main())
