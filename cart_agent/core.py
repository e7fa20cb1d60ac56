"""One cart's logic without any networking: simulated time, the vehicle, its orders, and what to publish when.

The Zenoh edge (:mod:`cart_agent.node`) feeds order payloads in and sends out what :meth:`CartCore.tick`
returns. Time: ``mono`` arguments are ``time.monotonic()`` seconds (wall), ``wall`` arguments unix seconds for
message timestamps; simulated time runs ``speedup`` times faster than wall time and drives the vehicle, dwell
times and report rates.
"""

from __future__ import annotations

import logging
import secrets
import time
from dataclasses import dataclass

import schemas
from schemas import CartState, Order, Pose, SchemaError, Stamper

from .orders import OrderExecutor
from .vehicle import Vehicle

log = logging.getLogger(__name__)

POSE_PERIOD_SIM_S = 0.1  # 10 Hz of simulated time
POSE_MIN_WALL_S = 0.02  # but never more than 50 poses per wall second
STATE_PERIOD_SIM_S = 1.0  # a CartState at least once a simulated second
STATE_MIN_WALL_S = 0.1  # and at most 10 periodic states per wall second
MAX_TICK_WALL_S = 0.25  # longest wall-time step simulated in one tick
FROZEN_WALL_S = 1.0  # a tick later than this (wall) means the agent was frozen: half a lease, the dispatcher
# may already treat the cart as lost, so its order is suspended until the dispatcher confirms it


@dataclass(frozen=True)
class Outgoing:
    """A message to publish: ``reliable`` ones (states) use congestion control BLOCK, poses DROP."""

    key: str
    payload: bytes
    reliable: bool


class CartCore:
    """A cart agent's state machine; drive it with :meth:`on_order` and :meth:`tick`."""

    def __init__(self, cart_id: str, keys: schemas.Keys, vehicle: Vehicle, speedup: float = 1.0,
                 mono: float = 0.0):
        if not speedup > 0:
            raise ValueError("speedup must be > 0")
        self.cart_id = schemas.check_id(cart_id, "cart id")
        self.keys = keys
        self.vehicle = vehicle
        self.speedup = float(speedup)
        self.boot_id = secrets.token_hex(6)
        self.executor = OrderExecutor(self.cart_id, vehicle)
        self.stamp = Stamper(self.cart_id)
        self.rejected_messages = 0
        self.dispatcher_online: bool | None = None
        self.connected = True  # to the site's router (the edge tells us)
        self._mono0 = mono
        self._last_mono = mono
        self._next_pose_sim = 0.0
        self._last_pose_mono = -1e9
        self._last_state_sim = -1e9
        self._last_state_mono = -1e9
        self._last_mode = None
        self.pose_key = keys.pose(self.cart_id)
        self.state_key = keys.state(self.cart_id)
        self.order_key = keys.order(self.cart_id)

    def sim_time(self, mono: float) -> float:
        """Simulated seconds since the agent started."""
        return (mono - self._mono0) * self.speedup

    # --- inputs ---------------------------------------------------------------------------------------------
    def on_order(self, payload: bytes, mono: float, wall: float | None = None) -> str:
        """Decode and apply an order payload; a malformed one is counted, logged and reported, never raised.
        ``wall`` (unix seconds, default now) places the order's schedule on the cart's clock."""
        now = self.sim_time(mono)
        try:
            order = schemas.decode(payload, expect=Order)
        except SchemaError as exc:
            self.rejected_messages += 1
            log.warning("rejected malformed order payload (%d bytes): %s", len(payload), exc)
            self.executor.report_error("malformed_order", "warning", f"rejected a malformed order: {exc}"[:500], now)
            return "malformed"
        origin = None
        if order.schedule and order.schedule_t0 is not None:
            # Schedule time 0 is wall time schedule_t0; schedule entries are simulated seconds after it.
            origin = now - ((time.time() if wall is None else wall) - order.schedule_t0) * self.speedup
        return self.executor.receive(order, now, origin)

    def on_oversized(self, size: int, mono: float) -> None:
        """An order payload too large to even read (over the protocol's 1 MiB)."""
        self.rejected_messages += 1
        log.warning("rejected an order payload of %d bytes (limit %d)", size, schemas.MAX_PAYLOAD)
        self.executor.report_error("malformed_order", "warning",
                                   f"rejected an order payload of {size} bytes (limit {schemas.MAX_PAYLOAD})",
                                   self.sim_time(mono))

    def set_dispatcher_online(self, online: bool, mono: float) -> None:
        if online == self.dispatcher_online:
            return
        self.dispatcher_online = online
        if online:
            log.info("dispatcher is online")
        else:
            log.warning("dispatcher is offline: finishing the current order, then waiting")
            self.executor.report_error("dispatcher_lost", "warning", "no dispatcher online; finishing the current "
                                       "order and waiting at its last stop", self.sim_time(mono))

    def set_connected(self, connected: bool, mono: float) -> None:
        """The edge's view of the link to the site router. Losing it suspends the order: the dispatcher may give
        the cart's job to another cart meanwhile, so the cart drives on (or boards anyone) only once the
        dispatcher has sent it an update (docs/protocol.md §8.6)."""
        if connected == self.connected:
            return
        self.connected = connected
        if connected:
            log.info("connected to the site router again")
            return
        log.warning("cut off from the site router: braking and holding the order until the dispatcher confirms it")
        self.executor.suspend("cut_off", "cut off from the site router: holding the order until the dispatcher "
                              "sends an update", self.sim_time(mono))

    # --- time -----------------------------------------------------------------------------------------------
    def tick(self, mono: float, wall: float) -> list[Outgoing]:
        """Advance the simulation to ``mono`` and return the messages due.

        A jump of the wall clock (the process was frozen, or starved of CPU) is not turned into a jump of the
        cart: at most ``MAX_TICK_WALL_S`` of wall time is simulated per tick, the rest is skipped.
        """
        gap = max(0.0, mono - self._last_mono)
        if gap > MAX_TICK_WALL_S:
            self._mono0 += gap - MAX_TICK_WALL_S  # simulated time does not pass while frozen
            if gap > FROZEN_WALL_S:
                log.warning("the agent was not scheduled for %.1f s (frozen?); the cart did not move meanwhile", gap)
                self.executor.suspend("frozen", f"the agent was frozen for {gap:.1f} s: holding the order until the "
                                      "dispatcher sends an update", self.sim_time(mono))
            gap = MAX_TICK_WALL_S
        dt = gap * self.speedup
        self._last_mono = mono
        self.vehicle.step(dt)
        now = self.sim_time(mono)
        self.executor.step(now)
        out: list[Outgoing] = []
        if now >= self._next_pose_sim and mono - self._last_pose_mono >= POSE_MIN_WALL_S - 1e-3:
            # Due times stay on a fixed grid, so scheduling jitter of the tick does not lower the rate.
            self._next_pose_sim = max(self._next_pose_sim + POSE_PERIOD_SIM_S, now - 0.5 * POSE_PERIOD_SIM_S)
            self._last_pose_mono = mono
            out.append(Outgoing(self.pose_key, schemas.encode(self.pose_message(wall)), False))
        mode = self.executor.mode
        changed = self.executor.take_dirty() or mode != self._last_mode
        due = now - self._last_state_sim >= STATE_PERIOD_SIM_S and mono - self._last_state_mono >= STATE_MIN_WALL_S
        if changed or due:
            self._last_mode = mode
            self._last_state_sim, self._last_state_mono = now, mono
            out.append(Outgoing(self.state_key, schemas.encode(self.state_message(wall)), True))
        return out

    # --- messages -------------------------------------------------------------------------------------------
    def pose_message(self, wall: float) -> Pose:
        p = self.vehicle.pose()
        msg = Pose(cart_id=self.cart_id, x=p.x, y=p.y, heading=p.heading, speed=p.speed)
        return self._stamp(msg, wall)

    def state_message(self, wall: float) -> CartState:
        ex = self.executor
        p = self.vehicle.pose()
        order = ex.order
        msg = CartState(
            cart_id=self.cart_id, boot_id=self.boot_id, mode=ex.mode, battery=self.vehicle.battery,
            x=p.x, y=p.y, heading=p.heading, speed=p.speed, charging=self.vehicle.charging,
            order_id=order.order_id if order else None, order_update_id=ex.update_id,
            order_status=ex.status, ride_id=order.ride_id if order else None, waypoint_index=ex.waypoint_index,
            stops_done=ex.stops_done, last_action=ex.last_action, errors=ex.errors,
            rejected_messages=self.rejected_messages, odometer_m=getattr(self.vehicle, "odometer_m", 0.0),
            late_s=ex.late_s, needs_update=ex.suspended is not None, aboard=ex.aboard,
        )
        return self._stamp(msg, wall)

    def _stamp(self, msg, wall):
        return self.stamp(msg, ts=wall)

    def stop(self) -> None:
        """Bring the vehicle to a stop (shutdown)."""
        self.vehicle.hold()
