"""What the operator reads: cart modes, where a cart is, one line per ride event (shared by the demo, the viewer
and fleet-ride, so that all three say the same thing the same way).

Times in these lines are seconds of the site's simulated time (wall seconds x speed-up; the same on a real
course). Modes are the protocol's names (docs/protocol.md §5.3), as the README lists them.
"""

from __future__ import annotations

# Cart modes: (mode, what it means, colour in the viewer). Light colours, so that label text drawn in the
# marker's colour reads on the viewer's grey label boxes.
MODES = (
    ("driving", "driving", (90, 165, 255)),
    ("dwelling", "dwelling: at a pickup or drop-off", (255, 160, 40)),
    ("waiting", "waiting: timed hold for traffic", (205, 120, 255)),
    ("charging", "charging", (255, 230, 40)),
    ("idle", "idle", (240, 240, 240)),
    ("fault", "fault", (255, 70, 70)),
)
OFFLINE = "offline"
AT_PLACE_M = 15.0  # a cart this close to a named place is "at" it


def mode_text(mode: str | None, online: bool = True) -> str:
    """A cart's mode as the operator reads it: the protocol's name, ``offline`` or ``no report yet``."""
    if not online:
        return OFFLINE
    return mode or "no report yet"


def where_text(place: str | None, place_m: float | None, xy: tuple[float, float] | None = None) -> str:
    """``at tee-7``, ``85 m from tee-7`` (the nearest named place), with ``(x, y) m`` when ``xy`` is given."""
    pos = f" ({xy[0]:.0f}, {xy[1]:.0f}) m" if xy is not None else ""
    if place is None or place_m is None:
        return pos.strip() or "-"
    return (f"at {place}" if place_m <= AT_PLACE_M else f"{place_m:.0f} m from {place}") + pos


def ride_event_text(state: str, cart_id: str | None = None, eta_s: float | None = None, reason: str | None = None,
                    waited_s: float | None = None, rode_s: float | None = None, had_cart: bool = False) -> str | None:
    """What happened to a ride, for the operator (None for the steps that follow another at once: requested,
    to_pickup, to_dropoff). ``waited_s``: since the request (until boarding once boarded); ``rode_s``: boarding
    to drop-off; simulated seconds."""
    why = f": {reason}" if reason else ""
    if state == "queued":
        if had_cart:
            return f"back in the queue after {waited_s or 0:.0f} s{why}"
        return "waiting for a cart"
    if state == "assigned":
        return f"{cart_id} assigned" + (f", pickup in {eta_s:.0f} s" if eta_s is not None else "")
    if state == "boarding":
        return f"picked up by {cart_id} after waiting {waited_s or 0:.0f} s"
    if state == "completed":
        return f"dropped off by {cart_id}: waited {waited_s or 0:.0f} s, rode {rode_s or 0:.0f} s"
    if state in ("cancelled", "failed", "stranded"):
        return f"{state} after {waited_s or 0:.0f} s{why}"
    return None


def ride_head(ride_id: str, rider: str | None, pickup, dropoff, passengers: int | None = None) -> str:
    """``ride-000012 Ito (2) clubhouse → tee-1``: which ride, who, from where to where."""
    who = f" {rider}" if rider else ""
    party = f" ({passengers})" if passengers and passengers > 1 else ""
    return f"{ride_id}{who}{party} {pickup} → {dropoff}"


def controls_text(c) -> str:
    """The operators' standing orders (a schemas.Controls) as lines an operator reads."""
    lines = []
    if c.paused:
        lines.append("dispatch PAUSED" + (f": {c.pause_reason}" if c.pause_reason else "") + " (new rides refused)")
    if c.recalled:
        lines.append("the fleet is RECALLED to the barn (fleet-ops resume ends it)")
    if c.cart_path_only:
        lines.append("CART-PATH-ONLY: carts keep off fairways and rough")
    for a in c.areas:
        what = "closed" if a.kind == "closed" else f"slow zone, at most {a.max_mps:g} m/s ({a.max_mps * 3.6:.0f} km/h)"
        xs = [p[0] for p in a.polygon]
        ys = [p[1] for p in a.polygon]
        lines.append(f"{a.area_id}: {what}{' ' + repr(a.name) if a.name else ''}, {len(a.polygon)} corners within "
                     f"x {min(xs):.0f}..{max(xs):.0f}, y {min(ys):.0f}..{max(ys):.0f} m"
                     + (f" ({a.reason})" if a.reason else ""))
    if c.out_of_service:
        lines.append("out of service: " + ", ".join(c.out_of_service))
    return "\n".join(lines) or "no standing orders: every cart in service, rides taken, no areas"
