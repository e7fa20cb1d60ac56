"""Every Zenoh key expression of the protocol, built in one place from validated ids.

Layout under ``fairway/{site}`` (``docs/protocol.md`` has who writes and reads each):

    api/ride/request  api/ride/cancel  api/ride/status  api/fleet/summary   riders' queryables (the dispatcher's)
    api/fleet/status  api/ops/ride/cancel  api/ops/ride/status  api/ops/command  (api/ops/**)  operators' queryables
    ride/{ride_id}/event                                                    ride events
    ride/{ride_id}/event/@adv/**                                            their history and heartbeats
    cart/{cart_id}/order  cart/{cart_id}/pose  cart/{cart_id}/state          per-cart traffic
    cart/{cart_id}/alive  dispatcher/alive                                  liveliness tokens
    dispatcher/clash                                                        the dispatcher's report to the router
"""

from __future__ import annotations

from .errors import SchemaError
from .fields import check_id

ROOT = "fairway"
ADVANCED = "@adv"  # Zenoh's advanced pub/sub keep history, tokens and heartbeats under KEY/@adv/...


class Keys:
    """Key expressions for one site. Every id is validated, so a key can never gain a wildcard or a level."""

    def __init__(self, site: str):
        self.site = check_id(site, "site")
        self.prefix = f"{ROOT}/{self.site}"
        p = self.prefix
        self.ride_request = f"{p}/api/ride/request"
        self.ride_cancel = f"{p}/api/ride/cancel"
        self.ride_status = f"{p}/api/ride/status"
        self.fleet_status = f"{p}/api/fleet/status"  # operators only (the site's access control): every cart
        self.fleet_summary = f"{p}/api/fleet/summary"  # riders: counts and an ETA
        self.ops = f"{p}/api/ops/**"  # every operators' key
        self.ops_ride_cancel = f"{p}/api/ops/ride/cancel"  # operators: cancel any ride (no secret needed)
        self.ops_ride_status = f"{p}/api/ops/ride/status"  # operators: any ride's status (no secret needed)
        self.ops_command = f"{p}/api/ops/command"  # 1.3 operators: out of service, recall, pause, areas, ...
        self.all_ride_events = f"{p}/ride/*/event"
        self.all_ride_events_advanced = f"{p}/ride/*/event/{ADVANCED}/**"
        self.dispatcher_clash = f"{p}/dispatcher/clash"
        self.all_orders = f"{p}/cart/*/order"
        self.all_poses = f"{p}/cart/*/pose"
        self.all_states = f"{p}/cart/*/state"
        self.all_carts_alive = f"{p}/cart/*/alive"
        self.dispatcher_alive = f"{p}/dispatcher/alive"
        self.everything = f"{p}/**"

    def ride_event(self, ride_id: str) -> str:
        return f"{self.prefix}/ride/{check_id(ride_id, 'ride_id')}/event"

    def order(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{check_id(cart_id, 'cart_id')}/order"

    def pose(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{check_id(cart_id, 'cart_id')}/pose"

    def state(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{check_id(cart_id, 'cart_id')}/state"

    def cart_alive(self, cart_id: str) -> str:
        return f"{self.prefix}/cart/{check_id(cart_id, 'cart_id')}/alive"

    def cart_of(self, key: str) -> str:
        """The cart id in a concrete ``fairway/{site}/cart/{cart_id}/...`` key (validated)."""
        return self._chunk(key, "cart")

    def ride_of(self, key: str) -> str:
        """The ride id in a concrete ``fairway/{site}/ride/{ride_id}/event`` key (validated)."""
        return self._chunk(key, "ride")

    def _chunk(self, key: str, kind: str) -> str:
        key = str(key)
        head = f"{self.prefix}/{kind}/"
        if not key.startswith(head):
            raise SchemaError(f"key {key[:120]!r} is not under {head}", "key")
        return check_id(key[len(head):].split("/", 1)[0], f"{kind}_id")
