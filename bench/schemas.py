"""Wire codec throughput on one core: ``schemas.decode`` (msgpack + full validation) and ``schemas.encode``.

Messages: a Pose (sent at 10 Hz by every cart), a CartState (about 1 Hz), and an Order with 1,000 waypoints and
2 stops (a long ride). Each figure is the median of several rounds, one thread, measured side by side with the
bare ``msgpack.unpackb`` / ``packb`` of the same bytes so the cost of validation shows as a ratio.
Goal: decode + validate at least 100,000 poses per second.
"""

from __future__ import annotations

import gc
import math
import os
import time

import msgpack

import schemas
from schemas import CartState, ErrorItem, Order, Pose, Stop

from .report import Section, median

GOAL_POSES_PER_S = 100_000


def sample_messages() -> dict[str, schemas.Message]:
    stamp = schemas.Stamper("bench")
    pose = stamp(Pose(cart_id="cart-017", x=412.37851, y=233.91274, heading=1.2345678, speed=5.4321))
    state = stamp(CartState(cart_id="cart-017", boot_id="a1b2c3d4e5f6", mode="driving", battery=0.8123, x=412.37851,
                            y=233.91274, heading=1.2345678, speed=5.4321, order_id="ride-000123.1",
                            order_update_id=0, order_status="active", ride_id="ride-000123", waypoint_index=117,
                            stops_done=1, last_action="pickup", odometer_m=12345.6,
                            errors=(ErrorItem(code="dispatcher_lost", level="warning", text="no dispatcher"),)))
    # A winding 1,000-point route (2 m spacing), as a ride order carries it: floats in course metres.
    wp = tuple((100.0 + 2.0 * i * math.cos(i / 90.0), 50.0 + 1.5 * i + 3.0 * math.sin(i / 17.0)) for i in range(1000))
    order = stamp(Order(order_id="ride-000123.1", order_update_id=0, cart_id="cart-017", ride_id="ride-000123",
                        waypoints=wp, stops=(Stop(index=400, action="pickup", dwell_s=20.0),
                                             Stop(index=999, action="dropoff", dwell_s=15.0))))
    return {"Pose": pose, "CartState": state, "Order (1,000 waypoints, 2 stops)": order}


def rate(fn, arg, seconds: float, rounds: int) -> tuple[float, list[float]]:
    """Median calls per second over ``rounds`` rounds of about ``seconds`` each (batch size calibrated first)."""
    n = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(n):
            fn(arg)
        dt = time.perf_counter() - t0
        if dt > 0.02:
            break
        n *= 4
    n = max(1, int(n * seconds / dt))
    rates = []
    gc.collect()
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn(arg)
        rates.append(n / (time.perf_counter() - t0))
    return median(rates), rates


def run(quick: bool) -> list[Section]:
    seconds, rounds = (0.15, 3) if quick else (0.5, 7)
    msgs = sample_messages()
    load0 = os.getloadavg()[0]
    rows = []
    results: dict[str, dict[str, float]] = {}
    decode, encode = schemas.decode, schemas.encode
    unpack = msgpack.unpackb
    pack = msgpack.packb

    def raw_unpack(b):
        return unpack(b, raw=False, strict_map_key=True)

    def raw_pack(wire):
        return pack(wire, use_bin_type=True)

    for name, msg in msgs.items():
        data = encode(msg)
        assert decode(data) == msg, f"{name} does not round-trip"
        wire = msg.to_wire()
        r = {}
        for what, fn, arg in (("decode", decode, data), ("unpackb", raw_unpack, data),
                              ("encode", encode, msg), ("packb", raw_pack, wire)):
            r[what], spread = rate(fn, arg, seconds, rounds)
            print(f"  schemas: {name} {what}: {r[what]:,.0f}/s (rounds {min(spread):,.0f}-{max(spread):,.0f})",
                  flush=True)
        results[name] = r
        rows.append([name, len(data), r["decode"], 1e6 / r["decode"], r["unpackb"] / r["decode"],
                     r["encode"], 1e6 / r["encode"], r["packb"] / r["encode"]])
    load1 = os.getloadavg()[0]
    pose_rate = results["Pose"]["decode"]
    order = results["Order (1,000 waypoints, 2 stops)"]
    s = Section("Wire codec: decode + validate, encode (one core)")
    s.add(f"One thread; median of {rounds} rounds of about {seconds:g} s each. `decode` = `schemas.decode(bytes)` "
          "(msgpack unpack, envelope and version check, every field validated, frozen dataclass built); `encode` = "
          "`schemas.encode(msg)`. The `x msgpack` columns are the time relative to the bare `msgpack.unpackb` / `packb` "
          "of the same bytes measured in the same run: the price of validation and of building dataclasses. "
          f"Load average (1 min) {load0:.2f} before, {load1:.2f} after.")
    s.add()
    s.table(["message", "bytes", "decode msg/s", "decode µs", "x msgpack", "encode msg/s", "encode µs", "x msgpack"],
            rows)
    wp_rate = order["decode"] * 1000
    s.add(f"- Goal: decode + validate at least {GOAL_POSES_PER_S:,} poses/s on one core: **{pose_rate:,.0f}/s, "
          f"{'met' if pose_rate >= GOAL_POSES_PER_S else 'NOT met'}** ({pose_rate / GOAL_POSES_PER_S:.1f}x the goal). "
          f"A dispatcher with 100 carts at 10 Hz decodes 1,000 poses/s: {100_000 / pose_rate:.1f}% of a core.")
    s.add(f"- A 1,000-waypoint order decodes in {1e3 / order['decode']:.2f} ms ({wp_rate:,.0f} waypoints/s) and encodes "
          f"in {1e3 / order['encode']:.2f} ms; a cart receives one per ride, so this is never on a hot path.")
    return [s]
