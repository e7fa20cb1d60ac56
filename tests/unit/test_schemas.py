"""The wire protocol: round trips, strict validation, forward compatibility, and keys."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

import schemas
from schemas import (
    MAX_PAYLOAD,
    REGISTRY,
    Area,
    CartState,
    CartSummary,
    Controls,
    ErrorItem,
    FleetStatus,
    FleetStatusQuery,
    FleetSummary,
    FleetSummaryQuery,
    HistoryItem,
    Incident,
    InvalidIdError,
    Keys,
    Location,
    NotMsgpackError,
    OpsCommand,
    OpsResult,
    Order,
    PayloadTooLargeError,
    Pose,
    RideAccepted,
    RideCancel,
    RideEvent,
    RideRejected,
    RideRequest,
    RideStatus,
    RideStatusQuery,
    RideSummary,
    SchemaError,
    SessionClash,
    Stamper,
    Stop,
    UnknownTypeError,
    VersionError,
    decode,
    encode,
)

ENV = dict(ts=1_797_000_000.25, seq=7, sender="dispatcher-1")
WAYPOINTS = tuple((float(i), 0.5 * i) for i in range(50))

EXAMPLES = [
    RideRequest(request_id="kiosk-3:0001", pickup=Location(place="clubhouse"), dropoff=Location(place="tee-7"), **ENV),
    RideRequest(request_id="r1", pickup=Location(x=10.5, y=-3.0), dropoff=Location(lat=46.51, lon=6.63),
                passengers=8, rider="Ada", **ENV),
    RideAccepted(request_id="r1", ride_id="ride-000001", state="queued", queue_position=0, **ENV),
    RideAccepted(request_id="r1", ride_id="ride-000001", state="assigned", cart_id="cart-01", eta_s=92.5, **ENV),
    RideRejected(code="invalid_location", message="no place 'tee-77'; did you mean tee-7?", request_id="r1",
                 suggestions=("tee-7", "tee-1"), **ENV),
    RideRejected(code="bad_request", message="not msgpack", **ENV),
    RideCancel(ride_id="ride-000001", reason="changed my mind", **ENV),
    RideCancel(ride_id="ride-000001", **ENV),
    RideStatusQuery(ride_id="ride-000001", **ENV),
    RideStatusQuery(ride_id="ride-000001", secret="Vq3-8zT_k1Lm0pQrStUvWx", **ENV),
    RideStatus(ride_id="ride-000001", request_id="r1", state="to_pickup", pickup=Location(place="green-3"),
               dropoff=Location(x=1.0, y=2.0), cart_id="cart-02", eta_s=0.0, created_ts=1.0, updated_ts=2.0,
               history=(HistoryItem(state="requested", ts=1.0), HistoryItem(state="assigned", ts=1.5)), **ENV),
    RideEvent(ride_id="ride-000001", state="boarding", event_index=4, cart_id="cart-02", **ENV),
    RideEvent(ride_id="ride-000001", state="failed", event_index=9, reason="cart lost", **ENV),
    Order(order_id="ride-000001.1", order_update_id=0, cart_id="cart-01", ride_id="ride-000001",
          waypoints=WAYPOINTS, stops=(Stop(index=10, action="pickup", dwell_s=30.0),
                                      Stop(index=49, action="dropoff", dwell_s=20.0)), max_speed_mps=5.5, **ENV),
    Order(order_id="o-2", order_update_id=3, cart_id="cart-01", cancel=True, **ENV),
    Order(order_id="o-3", order_update_id=1, cart_id="cart-01", waypoints=WAYPOINTS[:3], schedule_t0=1.0e9,
          schedule=(0.0, 2.5, 7.25), **ENV),
    Order(order_id="o-4", order_update_id=0, cart_id="cart-01", waypoints=WAYPOINTS,
          speed_caps=((3, 12, 2.5), (13, 13, 2.0), (40, 49, 0.1)), **ENV),
    CartState(cart_id="cart-01", boot_id="b-1f2e", mode="driving", battery=0.75, x=1.0, y=2.0, heading=-3.1,
              speed=5.5, order_id="o-1", order_update_id=2, order_status="active", ride_id="ride-000001",
              waypoint_index=12, stops_done=1, last_action="pickup",
              errors=(ErrorItem(code="stale_order_update", level="warning", text="update 1 < 2"),), **ENV),
    CartState(cart_id="cart-09", boot_id="b", mode="idle", battery=0.0, x=0.0, y=0.0, heading=0.0, **ENV),
    Pose(cart_id="cart-01", x=512.25, y=33.5, heading=math.pi, speed=0.0, **ENV),
    FleetStatusQuery(include_finished=True, **ENV),
    FleetStatus(carts=(CartSummary(cart_id="cart-01", online=True, available=True, mode="idle", battery=0.9, x=1.0,
                                   y=2.0, heading=0.0, last_seen_ts=5.0),
                       CartSummary(cart_id="cart-02", online=False)),
                rides=(RideSummary(ride_id="ride-1", state="queued", pickup=Location(place="a"),
                                   dropoff=Location(x=3.0, y=4.0)),),
                incidents=(Incident(incident_id="inc-1", kind="stranded_rider", cart_id="cart-02", ride_id="ride-1",
                                    ts=3.0, text="cart-02 lost with a rider aboard"),),
                counters=(("rejected_messages", 3), ("rides_completed", 10)),
                metrics=(("planning_ms_p50", 4.25),), settling_s=1.5, **ENV),
    FleetSummaryQuery(**ENV),
    FleetSummaryQuery(pickup=Location(place="tee-3"), **ENV),
    FleetSummary(carts_online=4, carts_available=2, rides_open=3, rides_waiting=1, pickup_eta_s=84.5, **ENV),
    FleetSummary(carts_online=0, carts_available=0, rides_open=0, rides_waiting=0, settling_s=2.5, **ENV),
    SessionClash(session="rider", old_id="c500e860442d5c3d9b2c900c122775ff", new_id="9f3", locked_out_s=3.2, **ENV),
    FleetSummary(carts_online=2, carts_available=0, rides_open=1, rides_waiting=1, paused=True,
                 notice="the course has paused rides: lightning", **ENV),
    OpsCommand(command="out_of_service", cart_id="cart-03", reason="flat tyre", operator="sam", **ENV),
    OpsCommand(command="close_area", polygon=((10.0, 20.0), (40.0, 20.0), (40.0, 50.0)), name="green 4", **ENV),
    OpsCommand(command="slow_zone", polygon_geo=((46.5, 6.6), (46.501, 6.6), (46.501, 6.601)), max_mps=2.5, **ENV),
    OpsResult(command="close_area", text="area-1 is closed", area_id="area-1",
              controls=Controls(paused=True, pause_reason="frost", cart_path_only=True, out_of_service=("cart-02",),
                                areas=(Area(area_id="area-1", kind="closed", polygon=((10.0, 20.0), (40.0, 20.0),
                                                                                      (40.0, 50.0)), since_ts=5.0),
                                       Area(area_id="area-2", kind="slow", polygon=((1.0, 2.0), (4.0, 2.0), (4.0, 5.0)),
                                            max_mps=2.5, name="clubhouse"))), **ENV),
]


@pytest.mark.parametrize(("fields", "field"), [
    ({"command": "out_of_service"}, "cart_id"),
    ({"command": "close_area"}, "polygon"),
    ({"command": "close_area", "polygon": ((1.0, 2.0), (3.0, 4.0))}, "polygon"),
    ({"command": "close_area", "polygon": ((1.0, 2.0), (3.0, 4.0), (5.0, 1.0)),
      "polygon_geo": ((46.5, 6.6), (46.501, 6.6), (46.501, 6.601))}, "polygon"),
    ({"command": "slow_zone", "polygon": ((1.0, 2.0), (3.0, 4.0), (5.0, 1.0))}, "max_mps"),
    ({"command": "slow_zone", "polygon": ((1.0, 2.0), (3.0, 4.0), (5.0, 1.0)), "max_mps": 40.0}, "max_mps"),
    ({"command": "lift_area"}, "area_id"),
    ({"command": "close_area", "polygon_geo": ((95.0, 6.6), (46.501, 6.6), (46.501, 6.601))}, "polygon_geo[0]"),
    ({"command": "explode"}, "command"),
])
def test_a_bad_ops_command_is_refused_naming_the_field(fields, field):
    raw = {"v": "1.3", "type": "ops_command", "ts": 1.0, "seq": 1, "sender": "ops",
           **{k: [list(p) for p in v] if isinstance(v, tuple) else v for k, v in fields.items()}}
    with pytest.raises(SchemaError) as exc:
        decode(msgpack.packb(raw))
    assert field in str(exc.value), exc.value


def test_every_message_type_has_an_example():
    assert {type(m).TYPE for m in EXAMPLES} == set(REGISTRY)


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.TYPE)
def test_round_trip(msg):
    data = encode(msg)
    assert isinstance(data, bytes)
    back = decode(data)
    assert back == msg
    assert type(back) is type(msg)
    assert decode(data, expect=type(msg)) == msg


def test_envelope_on_the_wire():
    raw = msgpack.unpackb(encode(POSE))
    assert raw["type"] == "pose" and raw["v"] == schemas.PROTOCOL_VERSION and raw["seq"] == 7 and raw["sender"] == "dispatcher-1"
    assert raw["ts"] == ENV["ts"]


def test_location_wire_forms():
    raw = msgpack.unpackb(encode(EXAMPLES[1]))
    assert raw["pickup"] == {"x": 10.5, "y": -3.0}
    assert raw["dropoff"] == {"lat": 46.51, "lon": 6.63}
    assert msgpack.unpackb(encode(EXAMPLES[0]))["pickup"] == "clubhouse"


def test_integers_are_accepted_for_float_fields():
    raw = {"v": "1.0", "type": "pose", "ts": 5, "seq": 1, "sender": "c", "cart_id": "c", "x": 1, "y": 2,
           "heading": 0, "speed": 3}
    pose = decode(msgpack.packb(raw))
    assert pose.x == 1.0 and type(pose.x) is float


def _raw(msg, **changes):
    raw = msgpack.unpackb(encode(msg))
    raw.update(changes)
    return raw


def _pack(raw):
    return msgpack.packb(raw, use_bin_type=True)


POSE = next(m for m in EXAMPLES if isinstance(m, Pose))
ORDER = next(m for m in EXAMPLES if isinstance(m, Order) and m.stops)
FLEET = next(m for m in EXAMPLES if isinstance(m, FleetStatus))


@pytest.mark.parametrize(
    ("raw", "field"),
    [
        (_raw(POSE, x=float("nan")), "x"),
        (_raw(POSE, y=float("inf")), "y"),
        (_raw(POSE, heading=True), "heading"),
        (_raw(POSE, speed=-1.0), "speed"),
        (_raw(POSE, cart_id="cart/01"), "cart_id"),
        (_raw(POSE, cart_id="cart*"), "cart_id"),
        (_raw(POSE, cart_id="a$b"), "cart_id"),
        (_raw(POSE, cart_id="a?b"), "cart_id"),
        (_raw(POSE, cart_id="a#b"), "cart_id"),
        (_raw(POSE, cart_id=""), "cart_id"),
        (_raw(POSE, cart_id="c" * 65), "cart_id"),
        (_raw(POSE, cart_id=5), "cart_id"),
        (_raw(POSE, seq=-1), "seq"),
        (_raw(POSE, ts="now"), "ts"),
        (_raw(ORDER, order_update_id=-2), "order_update_id"),
        (_raw(ORDER, waypoints=[[0.0, float("nan")]]), "waypoints[0]"),
        (_raw(ORDER, waypoints=[[0.0, 1.0, 2.0]]), "waypoints[0]"),
        (_raw(ORDER, waypoints=[[0.0, 0.0]] * 10_001), "waypoints"),
        (_raw(ORDER, waypoints=[]), "waypoints"),
        (_raw(ORDER, stops=[{"index": 99, "action": "pickup"}]), "stops[0].index"),
        (_raw(ORDER, stops=[{"index": 1, "action": "fly"}]), "stops[0].action"),
        (_raw(ORDER, stops=[{"index": 1, "action": "pickup", "dwell_s": -3.0}]), "stops[0].dwell_s"),
        (_raw(ORDER, schedule=[1.0, 2.0]), "schedule"),
        (_raw(EXAMPLES[0], passengers=0), "passengers"),
        (_raw(EXAMPLES[0], pickup=7), "pickup"),
        (_raw(EXAMPLES[0], pickup={"x": 1.0}), "pickup.y"),
        (_raw(EXAMPLES[0], dropoff={"lat": 91.0, "lon": 0.0}), "dropoff.lat"),
        (_raw(EXAMPLES[4], code="oops"), "code"),
        (_raw(FLEET, counters={"a": -1}), "counters.a"),
    ],
)
def test_invalid_fields_are_rejected_with_their_path(raw, field):
    with pytest.raises(SchemaError) as info:
        decode(_pack(raw))
    assert info.value.field == field, str(info.value)


def test_missing_required_field():
    raw = _raw(POSE)
    del raw["x"]
    with pytest.raises(SchemaError, match="x: is required"):
        decode(_pack(raw))


def test_structural_errors():
    with pytest.raises(NotMsgpackError):
        decode(b"\xc1")
    with pytest.raises(NotMsgpackError, match="map"):
        decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(NotMsgpackError, match="bytes"):
        decode("a string")
    with pytest.raises(NotMsgpackError):
        decode(msgpack.packb(msgpack.ExtType(5, b"xx")))
    with pytest.raises(UnknownTypeError):
        decode(_pack(_raw(POSE, type="teleport")))
    with pytest.raises(UnknownTypeError, match="expected order"):
        decode(encode(POSE), expect=Order)
    with pytest.raises(PayloadTooLargeError):
        decode(b"\x00" * (MAX_PAYLOAD + 1))
    with pytest.raises(NotMsgpackError):
        decode(msgpack.packb({1: 2}))  # non-string keys
    with pytest.raises(NotMsgpackError):
        decode(encode(POSE) + b"\x00")  # trailing bytes


def test_versions():
    assert decode(_pack(_raw(POSE, v="1.7"))).v == "1.7"
    assert decode(_pack(_raw(POSE, v="1.12"))).v == "1.12"
    for bad in ("01.0", "1.01", "\u0661.\u0660", "1.\uff10", "1.0 ", "+1.0", "1.", ".1", "1.2.3", "1" * 9 + ".0" * 4):
        with pytest.raises(VersionError, match="v:"):
            decode(_pack(_raw(POSE, v=bad)))
    with pytest.raises(VersionError):
        decode(_pack(_raw(POSE, v="2.0")))
    with pytest.raises(VersionError):
        decode(_pack(_raw(POSE, v="one")))
    with pytest.raises(VersionError):
        decode(_pack(_raw(POSE, v=1)))
    raw = _raw(POSE)
    del raw["v"]
    with pytest.raises(VersionError):
        decode(_pack(raw))


def test_a_key_twice_in_a_map_is_refused():
    head = msgpack.packb({"v": "1.0", "type": "pose", "cart_id": "cart-01", "x": 1.0, "y": 2.0, "heading": 0.0})
    twice = bytes([head[0] + 1]) + head[1:] + msgpack.packb("x") + msgpack.packb(99.0)  # one more pair: x again
    assert msgpack.unpackb(twice)["x"] == 99.0  # plain msgpack keeps the last one silently
    with pytest.raises(NotMsgpackError, match="'x' more than once"):
        decode(twice)
    nested = msgpack.packb({"v": "1.0", "type": "fleet_summary_query", "pickup": {"x": 1.0, "y": 2.0}})
    at = nested.index(msgpack.packb("pickup")) + len(msgpack.packb("pickup"))
    dup = nested[:at] + bytes([nested[at] + 1]) + nested[at + 1:] + msgpack.packb("y") + msgpack.packb(5.0)
    with pytest.raises(NotMsgpackError, match="'y' more than once"):
        decode(dup)


def test_readable_ids_of_a_refused_payload():
    raw = {"v": "1.0", "type": "ride_request", "request_id": "kiosk-7-0002", "pickup": "tee-1"}  # no dropoff
    with pytest.raises(SchemaError):
        decode(_pack(raw))
    assert schemas.readable_ids(_pack(raw)) == {"request_id": "kiosk-7-0002"}
    assert schemas.readable_ids(_pack({"ride_id": "ride-1", "request_id": "a/b"})) == {"ride_id": "ride-1"}
    for junk in (b"", b"\xc1", msgpack.packb([1]), msgpack.packb({"request_id": 5}), "text", None):
        assert schemas.readable_ids(junk) == {}


def test_extra_fields_are_ignored():
    raw = _raw(ORDER, future_field={"nested": [1, 2]}, priority=3)
    raw["stops"][0]["new_thing"] = "x"
    assert decode(_pack(raw)) == ORDER


def test_encode_refuses_what_is_not_a_message_or_too_big():
    with pytest.raises(SchemaError):
        encode({"type": "pose"})
    huge = Order(order_id="o", order_update_id=0, cart_id="c",
                 waypoints=tuple((1.0e6 + i, 2.0e6 + i) for i in range(10_000)) * 1, **ENV)
    assert len(encode(huge)) < MAX_PAYLOAD  # 10,000 waypoints fit in the 1 MiB limit
    assert decode(encode(huge)) == huge


@given(st.binary(max_size=2048))
def test_arbitrary_bytes_only_ever_raise_schema_error(data):
    try:
        msg = decode(data)
    except SchemaError:
        return
    assert decode(encode(msg)) == msg  # the rare valid payload must round-trip


FIELD_NAMES = sorted({name for cls in REGISTRY.values() for name, _c, _d in cls._spec} | {"type", "v"})
LEAVES = st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=70) \
    | st.binary(max_size=20) | st.sampled_from(sorted(REGISTRY)) | st.sampled_from(["1.0", "1.9", "2.0", "0.1"])
VALUES = st.recursive(LEAVES, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.sampled_from(FIELD_NAMES) | st.text(max_size=5), inner, max_size=4),
                      max_leaves=12)


@given(st.dictionaries(st.sampled_from(FIELD_NAMES), VALUES, max_size=14), st.sampled_from(sorted(REGISTRY)))
def test_arbitrary_plausible_maps_only_ever_raise_schema_error(raw, type_name):
    raw.setdefault("type", type_name)
    raw.setdefault("v", "1.0")
    try:
        data = msgpack.packb(raw, use_bin_type=True)
    except (OverflowError, ValueError):
        return
    try:
        msg = decode(data)
    except SchemaError:
        return
    assert decode(encode(msg)) == msg  # whatever is accepted round-trips


@given(st.sampled_from(EXAMPLES), st.dictionaries(st.text(min_size=1, max_size=10), LEAVES, max_size=5),
       st.integers(0, 99))
def test_valid_messages_with_extra_fields_and_newer_minor_decode(msg, extra, minor):
    raw = msgpack.unpackb(encode(msg))
    for k, v in extra.items():
        raw.setdefault(k, v)
    raw["v"] = f"1.{minor}"
    back = decode(msgpack.packb(raw, use_bin_type=True))
    assert type(back) is type(msg)
    assert back.to_wire() | {"v": msg.v} == msg.to_wire()


def test_keys_are_built_from_valid_ids():
    k = Keys("demo")
    assert k.pose("cart-01") == "fairway/demo/cart/cart-01/pose"
    assert k.order("cart-01") == "fairway/demo/cart/cart-01/order"
    assert k.state("cart-01") == "fairway/demo/cart/cart-01/state"
    assert k.cart_alive("cart-01") == "fairway/demo/cart/cart-01/alive"
    assert k.ride_event("ride-9") == "fairway/demo/ride/ride-9/event"
    assert k.all_poses == "fairway/demo/cart/*/pose"
    assert k.all_carts_alive == "fairway/demo/cart/*/alive"
    assert k.ride_request == "fairway/demo/api/ride/request"
    assert k.fleet_summary == "fairway/demo/api/fleet/summary" and k.ops == "fairway/demo/api/ops/**"
    assert k.ops_ride_status == "fairway/demo/api/ops/ride/status"
    assert k.all_ride_events_advanced == "fairway/demo/ride/*/event/@adv/**"
    assert k.cart_of("fairway/demo/cart/cart-07/pose") == "cart-07"
    assert k.ride_of("fairway/demo/ride/ride-3/event") == "ride-3"
    for bad in ("a/b", "*", "$*", "x?", "#", "", "c" * 65):
        with pytest.raises(InvalidIdError):
            k.pose(bad)
    with pytest.raises(InvalidIdError):
        Keys("de/mo")
    with pytest.raises(SchemaError):
        k.cart_of("fairway/other/cart/c/pose")


def test_stamper_fills_the_envelope():
    clock = iter([10.0, 11.0])
    stamp = Stamper("cart-01", clock=lambda: next(clock))
    a = stamp(POSE)
    b = stamp(POSE)
    assert (a.sender, a.ts, a.seq) == ("cart-01", 10.0, 0)
    assert (b.ts, b.seq) == (11.0, 1)


def test_public_names():
    assert schemas.encode is encode and schemas.decode is decode and issubclass(schemas.SchemaError, ValueError)


def test_speed_caps_go_on_the_wire_as_arrays_of_first_last_and_mps():
    capped = next(m for m in EXAMPLES if isinstance(m, Order) and m.speed_caps)
    raw = msgpack.unpackb(encode(capped))
    assert raw["speed_caps"] == [[3, 12, 2.5], [13, 13, 2.0], [40, 49, 0.1]]
    assert msgpack.unpackb(encode(ORDER))["speed_caps"] == []  # default: none
    back = decode(_pack(_raw(capped, speed_caps=[[0, 49, 15]])))
    assert back.speed_caps == ((0, 49, 15.0),) and type(back.speed_caps[0][2]) is float
    old = _raw(ORDER)
    del old["speed_caps"]  # a 1.2 order has no speed caps
    assert decode(_pack(old)).speed_caps == ()


@pytest.mark.parametrize(("caps", "field", "message"), [
    ("slow", "speed_caps", "must be an array"),
    ([[0, 1, 2.0]] * 101, "speed_caps", "101 items; the limit is 100"),
    ([[0, 1]], "speed_caps[0]", "must be \\[first, last, max_mps\\]"),
    ([[0, 1, 2.0, 3.0]], "speed_caps[0]", "must be \\[first, last, max_mps\\]"),
    ([{"first": 0, "last": 1, "max_mps": 2.0}], "speed_caps[0]", "must be \\[first, last, max_mps\\]"),
    ([[0.0, 1, 2.0]], "speed_caps[0][0]", "must be an integer, got float"),
    ([[True, 1, 2.0]], "speed_caps[0][0]", "must be an integer, got bool"),
    ([[-1, 1, 2.0]], "speed_caps[0][0]", "outside"),
    ([[0, "9", 2.0]], "speed_caps[0][1]", "must be an integer"),
    ([[0, 1, 0.05]], "speed_caps[0][2]", "0.05 is outside \\[0.1, 15.0\\]"),
    ([[0, 1, 16]], "speed_caps[0][2]", "outside"),
    ([[0, 1, float("nan")]], "speed_caps[0][2]", "finite"),
    ([[0, 1, "2.5"]], "speed_caps[0][2]", "must be a speed in m/s"),
    ([[5, 4, 2.0]], "speed_caps[0]", "first waypoint 5 is after last waypoint 4"),
    ([[10, 50, 2.0]], "speed_caps[0]", "last waypoint 50 is past the last waypoint of the order \\(49\\)"),
    ([[0, 10, 2.0], [10, 20, 3.0]], "speed_caps[1]", "not after the previous run's last waypoint 10"),
    ([[20, 30, 2.0], [0, 10, 3.0]], "speed_caps[1]", "increasing waypoint order"),
])
def test_bad_speed_caps_are_rejected_saying_what_is_wrong(caps, field, message):
    with pytest.raises(SchemaError, match=message) as info:
        decode(_pack(_raw(ORDER, speed_caps=caps)))
    assert info.value.field == field, str(info.value)


def test_a_cancel_carries_no_speed_caps():
    cancel = next(m for m in EXAMPLES if isinstance(m, Order) and m.cancel)
    assert decode(_pack(_raw(cancel, speed_caps=[]))) == cancel
    with pytest.raises(SchemaError, match="an order without waypoints has no speed caps") as info:
        decode(_pack(_raw(cancel, speed_caps=[[0, 0, 2.0]])))
    assert info.value.field == "speed_caps[0]"
