"""A ride's state in plain words for the rider page, and how each refusal of the dispatcher reads there.

Ride states are those of protocol §7.1. ``phase`` refines ``to_pickup`` into "on its way" and "arriving" (the cart
is less than :data:`ARRIVING_S` simulated seconds or :data:`ARRIVING_M` metres from the pickup).
"""

from __future__ import annotations

CANCELLABLE = ("requested", "queued", "assigned", "to_pickup")  # protocol §7.3: until the rider boards
ARRIVING_S = 30.0
ARRIVING_M = 40.0


def phase(state: str, eta_s: float | None, distance_m: float | None) -> str:
    """The ride's state, with ``to_pickup`` (and ``assigned``) split into ``on_its_way`` and ``arriving``."""
    if state in ("assigned", "to_pickup"):
        near = (eta_s is not None and eta_s <= ARRIVING_S) or (distance_m is not None and distance_m <= ARRIVING_M)
        return "arriving" if near and state == "to_pickup" else "on_its_way"
    return state


def headline(state: str, phase_name: str, cart: str | None, pickup: str, dropoff: str,
             queue_position: int | None = None, reason: str | None = None) -> tuple[str, str]:
    """(headline, detail) for a ride: what a rider reads at a glance, and one sentence more."""
    cart = cart or "A cart"
    if state in ("requested", "queued"):
        if queue_position:
            return ("Waiting for a free cart", f"{queue_position} {'ride is' if queue_position == 1 else 'rides are'} "
                    f"ahead of yours. A cart will come to {pickup}.")
        detail = "A cart will be sent to " + pickup + " as soon as one is free."
        if reason:
            detail = f"{_sentence(reason)} {detail}"
        return ("Waiting for a free cart", detail)
    if phase_name == "arriving":
        return (f"{cart} is arriving", f"Please be ready at {pickup}.")
    if state in ("assigned", "to_pickup"):
        return (f"{cart} is on its way", f"It is coming to {pickup}.")
    if state == "boarding":
        return ("Boarding", f"{cart} is waiting for you at {pickup}. Get in; it leaves for {dropoff} shortly.")
    if state == "to_dropoff":
        return (f"To {dropoff}", f"You are on {cart}. Enjoy the ride.")
    if state == "completed":
        return (f"Arrived at {dropoff}", "Thank you for riding.")
    if state == "cancelled":
        return ("Cancelled", _sentence(reason or "The ride was cancelled."))
    if state == "failed":
        return ("Sorry, this ride could not be served", _sentence(reason or "Please ask again or call the pro shop."))
    if state == "stranded":
        return ("Your cart has stopped", "A rescue cart is being sent to you. Stay with the cart; the pro shop knows.")
    return (state.replace("_", " ").capitalize(), "")


REFUSALS = {
    "invalid_location": "That place is not on this course.",
    "unreachable": "No cart can get there.",
    "no_capacity": "Every cart is booked right now. Please try again in a few minutes.",
    "duplicate_request": "This request was already used for another ride.",
    "unavailable": "The cart system is busy. Please try again in a few seconds.",
    "internal": "The cart system had a problem. Please try again, or call the pro shop.",
    "bad_request": "The request could not be read.",
    "not_cancellable": "This ride can no longer be cancelled.",
    "unknown_ride": "The cart system does not know this ride.",
}


def refusal_title(code: str) -> str:
    """A short title for a dispatcher's refusal code (protocol §6); the dispatcher's own message follows it."""
    return REFUSALS.get(code, "The cart system refused the request.")


def dispatcher_message(message: str) -> str:
    """The dispatcher's explanation as shown to a rider: its own words, without the list of every place that an
    ``invalid_location`` message ends with (the page shows the places itself)."""
    cut = message.find(" (places:")
    return _sentence(message[:cut] if cut > 0 else message)


def _sentence(text: str) -> str:
    text = text.strip()
    if not text:
        return text
    text = text[0].upper() + text[1:]
    return text if text[-1] in ".!?" else text + "."
