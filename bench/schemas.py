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


def rate(fn, arg, seconds: float, rounds: int) -> tuple[float, float, list[float]]:
    """Calls per CPU second (this thread's CPU time) and per wall second, medians over ``rounds`` rounds of about
    ``seconds`` each (batch size calibrated first), and the per-round CPU rates. CPU time is what "one core"
    means, and unlike wall time it does not count the moments another process had the core."""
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
    cpu_rates, wall_rates = [], []
    gc.collect()
    for _ in range(rounds):
        c0, t0 = time.thread_time(), time.perf_counter()
        for _ in range(n):
            fn(arg)
        c1, t1 = time.thread_time(), time.perf_counter()
        cpu_rates.append(n / max(c1 - c0, 1e-9))
        wall_rates.append(n / (t1 - t0))
    return median(cpu_rates), median(wall_rates), cpu_rates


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
        r, wall = {}, {}
        for what, fn, arg in (("decode", decode, data), ("unpackb", raw_unpack, data),
                              ("encode", encode, msg), ("packb", raw_pack, wire)):
            r[what], wall[what], spread = rate(fn, arg, seconds, rounds)
            if what == "decode":
                spread_decode = spread
            print(f"  schemas: {name} {what}: {r[what]:,.0f}/CPU s, {wall[what]:,.0f}/wall s (rounds "
                  f"{min(spread):,.0f}-{max(spread):,.0f})", flush=True)
        results[name] = r
        r["best_decode"] = max(spread_decode)
        rows.append([name, len(data), r["decode"], 1e6 / r["decode"], r["unpackb"] / r["decode"], wall["decode"],
                     r["encode"], 1e6 / r["encode"], r["packb"] / r["encode"]])
    load1 = os.getloadavg()[0]
    pose_rate = results["Pose"]["decode"]
    order = results["Order (1,000 waypoints, 2 stops)"]
    s = Section("Wire codec: decode + validate, encode (one core)")
    s.add(f"One thread; median of {rounds} rounds of about {seconds:g} s each, counted per second of the thread's "
          "CPU time (what one core does; on this shared machine wall time also counts the moments another process "
          "held the core: the `wall` column, for comparison). `decode` = `schemas.decode(bytes)` "
          "(msgpack unpack, envelope and version check, every field validated, frozen dataclass built); `encode` = "
          "`schemas.encode(msg)`. The `x msgpack` columns are the time relative to the bare `msgpack.unpackb` / `packb` "
          "of the same bytes measured in the same run: the price of validation and of building dataclasses. "
          f"Load average (1 min) {load0:.2f} before, {load1:.2f} after.")
    s.add()
    s.table(["message", "bytes", "decode msg/s", "decode µs", "x msgpack", "decode msg/wall s", "encode msg/s",
             "encode µs", "x msgpack"], rows)
    wp_rate = order["decode"] * 1000
    s.add(f"- Goal: decode + validate at least {GOAL_POSES_PER_S:,} poses/s on one core: **{pose_rate:,.0f}/s, "
          f"{'met' if pose_rate >= GOAL_POSES_PER_S else 'NOT met'} in this run** ({pose_rate / GOAL_POSES_PER_S:.2f}x the goal; "
          f"fastest round {results['Pose']['best_decode']:,.0f}/s; the figure drops when other processes load the "
          "machine, see the load average above). "
          f"A dispatcher with 100 carts at 10 Hz decodes 1,000 poses/s: {100_000 / pose_rate:.1f}% of a core.")
    s.add(f"- A 1,000-waypoint order decodes in {1e3 / order['decode']:.2f} ms ({wp_rate:,.0f} waypoints/s) and encodes "
          f"in {1e3 / order['encode']:.2f} ms; a cart receives one per ride, so this is never on a hot path.")
    return [s]
