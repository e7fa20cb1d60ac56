"""The cart agent's Zenoh edge: one session running one cart (or, for load tests, many carts).

Per cart: a liveliness token ``cart/{id}/alive`` for as long as the agent runs, a subscriber on its own order
key (a FIFO channel drained every tick, so it never fills), and ``session.put`` of Pose (congestion control
DROP: only the latest matters) and CartState (BLOCK: every change must arrive). A watcher on
``dispatcher/alive`` tells the cart when no dispatcher is online (it then finishes its order and waits).
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

import schemas

from .core import CartCore

log = logging.getLogger(__name__)

ENCODING = "application/msgpack"
ORDER_CHANNEL = 64
DISPATCHER_GRACE_S = 2.0


def ids_already_online(session: zenoh.Session, keys: schemas.Keys, ids: list[str], wait_s: float = 3.0) -> list[str]:
    """The ids of ``ids`` whose liveliness token another process already holds: another agent runs as that cart.

    A token still held is re-checked for up to ``wait_s`` seconds (a previous agent of this cart may be shutting
    down). One cart asks for its own token only (all an access-controlled cart may ask for); a ``--fleet`` asks once
    for every cart's.
    """
    wanted = set(ids)
    selector = keys.cart_alive(ids[0]) if len(ids) == 1 else keys.all_carts_alive
    deadline = time.monotonic() + wait_s
    while True:
        held = set()
        try:
            for reply in session.liveliness().get(selector, timeout=1.0):
                if reply.ok is not None:
                    try:
                        held.add(keys.cart_of(str(reply.ok.key_expr)))
                    except schemas.SchemaError:
                        continue
        except zenoh.ZError as exc:  # e.g. not allowed by the site's access control: nothing to go on
            log.debug("liveliness query on %s failed: %s", selector, exc)
        taken = sorted(wanted & held)
        if not taken or time.monotonic() >= deadline:
            return taken
        time.sleep(0.25)


class CartNode:
    """Runs :class:`CartCore` instances over one open Zenoh session until ``stop`` is set."""

    def __init__(self, session: zenoh.Session, keys: schemas.Keys, cores: list[CartCore]):
        self.session = session
        self.keys = keys
        self.cores = cores
        self._dispatchers: set[str] = set()
        self._dlock = threading.Lock()
        speedup = max(c.speedup for c in cores)
        self.period = min(0.05, max(0.005, 0.1 / speedup))

    def _on_dispatcher(self, sample: zenoh.Sample) -> None:
        with self._dlock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._dispatchers.discard(str(sample.key_expr))
            else:
                self._dispatchers.add(str(sample.key_expr))

    def _put(self, key: str, payload: bytes, reliable: bool) -> None:
        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        try:
            self.session.put(key, payload, encoding=ENCODING, congestion_control=cc)
        except zenoh.ZError as exc:  # e.g. while the session is closing
            log.debug("put on %s failed: %s", key, exc)

    def _connected(self) -> bool:
        """Whether the session has a router (about a microsecond per call). A link that stops carrying data is
        dropped after the router's lease (2 s), the same time after which the dispatcher sees the cart lost."""
        try:
            return bool(self.session.info.routers_zid())
        except zenoh.ZError:
            return False

    def run(self, stop: threading.Event) -> None:
        tokens, subs = [], []
        start = time.monotonic()
        try:
            watcher = self.session.liveliness().declare_subscriber(self.keys.dispatcher_alive, self._on_dispatcher,
                                                                   history=True)
            for core in self.cores:
                tokens.append(self.session.liveliness().declare_token(self.keys.cart_alive(core.cart_id)))
                subs.append(self.session.declare_subscriber(core.order_key, zenoh.handlers.FifoChannel(ORDER_CHANNEL)))
            log.info("%d cart(s) online on site %s: %s", len(self.cores), self.keys.site,
                     ", ".join(c.cart_id for c in self.cores[:5]) + (" ..." if len(self.cores) > 5 else ""))
            next_tick = time.monotonic()
            while not stop.is_set():
                mono = time.monotonic()
                wall = time.time()
                with self._dlock:
                    online = bool(self._dispatchers)
                connected = self._connected()
                for core, sub in zip(self.cores, subs, strict=True):
                    core.set_connected(connected, mono)
                    self._drain(core, sub, mono)
                    if online or mono - start > DISPATCHER_GRACE_S:
                        core.set_dispatcher_online(online, mono)
                    for out in core.tick(mono, wall):
                        self._put(out.key, out.payload, out.reliable)
                next_tick += self.period
                delay = next_tick - time.monotonic()
                if delay < -1.0:  # fell far behind (machine overloaded): do not try to catch up
                    next_tick = time.monotonic()
                stop.wait(max(delay, 0.0))
        finally:
            mono, wall = time.monotonic(), time.time()
            for core in self.cores:
                core.stop()
                self._put(core.state_key, schemas.encode(core.state_message(wall)), True)
            for token in tokens:
                token.undeclare()
            for sub in subs:
                sub.undeclare()
            if "watcher" in locals():
                watcher.undeclare()
            log.info("cart agent stopped after %.1f s", mono - start)

    @staticmethod
    def _drain(core: CartCore, sub, mono: float) -> None:
        """Take every order waiting in the channel (at most the channel's size per tick)."""
        for _ in range(ORDER_CHANNEL):
            sample = sub.try_recv()
            if sample is None:
                return
            size = len(sample.payload)
            if size > schemas.MAX_PAYLOAD:
                core.on_oversized(size, mono)
                continue
            result = core.on_order(sample.payload.to_bytes(), mono)
            log.debug("%s: order payload -> %s", core.cart_id, result)
