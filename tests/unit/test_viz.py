"""The operator's view (dispatcher.viz): what a recording holds, read back with rerun's own reader.

No network: the real dispatcher core and cart cores (tests/unit/fleet_sim.py) drive a FleetViz that writes an
.rrd file, which is read back with ``rerun.chunk.RrdReader`` (the blueprint store and the recording).
"""

from __future__ import annotations

import re
import socket

import pyarrow as pa
import pytest

from dispatcher import viz
from dispatcher.core import PublishEvent
from dispatcher.edge import TwinWatch

from .fleet_sim import Fleet

rr_chunk = pytest.importorskip("rerun.chunk")


def run_fleet(tmp_path, steps: int = 300, rides=(("a", "d"), ("c", "b"))):
    """Three carts, two rides, the viz ticking with the core; returns (fleet, viz, path of the recording)."""
    f = Fleet({"cart-01": "a", "cart-02": "clubhouse", "cart-03": "d"}, speedup=20.0)
    path = tmp_path / "fleet.rrd"
    v = viz.FleetViz(f.course, rrd_path=str(path), speedup=f.speedup)
    for i, (a, b) in enumerate(rides):
        acc = f.request(a, b, f"r{i}")
        f.core.rides[acc.ride_id].rider = f"Rider {i}"
    done = 0
    for _ in range(steps):
        f.step(0.1)
        for batch in f.batches[done:]:  # what the edge does with the core's ride events
            for c in batch:
                if isinstance(c, PublishEvent):
                    v.event(c.event, f.t, f.core.rides.get(c.event.ride_id))
        done = len(f.batches)
        v.log_tick(f.core, f.t)
    return f, v, path


def columns(chunk) -> dict:
    """A chunk's columns by name, timestamps as int64 nanoseconds."""
    batch = chunk.to_record_batch()
    cols = {n: batch.column(n) for n in batch.schema.names}
    return {n: c.cast(pa.int64()) if pa.types.is_timestamp(c.type) else c for n, c in cols.items()}


def rows(path, entity: str) -> list[dict]:
    """Every row logged to ``entity``, as dicts of column -> value, oldest first."""
    out = []
    for chunk in rr_chunk.RrdReader(str(path)).stream().filter(content=entity):
        if chunk.entity_path != entity:
            continue
        cols = columns(chunk)
        for i in range(chunk.to_record_batch().num_rows):
            out.append({n: c[i].as_py() for n, c in cols.items()})
    return sorted(out, key=lambda r: r.get("wall") or 0)


def blueprint_rows(path) -> list[tuple[str, dict]]:
    reader = rr_chunk.RrdReader(str(path))
    stores = reader.blueprints()
    assert len(stores) == 1, "the recording must carry its layout"
    out = []
    for chunk in reader.stream(store=stores[0]):
        cols = columns(chunk)
        for i in range(chunk.to_record_batch().num_rows):
            out.append((chunk.entity_path, {n: c[i].as_py() for n, c in cols.items()}))
    return out


def matches(expr: str, path: str) -> bool:
    """A rerun view-contents expression (``/a/**`` or an exact path) matches the entity path."""
    expr = expr.strip().lstrip("+ ").strip()
    if expr.endswith("/**"):
        base = expr[:-3]
        return path == base or path.startswith(base + "/")
    return path == expr


def course_view(path) -> list[str]:
    """The content expressions of the view called Course in the recording's blueprint."""
    bp = blueprint_rows(path)
    names = {e: r for e, r in bp if any(k.endswith(":display_name") for k in r)}
    course = [e for e, r in names.items() if any(v == ["Course"] for k, v in r.items() if k.endswith(":display_name"))]
    assert course, f"no view called Course in the blueprint: {sorted(names)}"
    view_id = course[0].rsplit("/", 1)[-1]
    exprs = []
    for entity, r in bp:
        if entity == f"/view/{view_id}/ViewContents":
            for k, v in r.items():
                if k.endswith(":query") and v:
                    exprs += v
    assert exprs, "the Course view has no contents"
    return exprs


def test_a_recording_opens_with_the_course_view_holding_map_carts_routes_and_rides(tmp_path):
    _f, v, path = run_fleet(tmp_path)
    v.close()
    exprs = course_view(path)
    for entity in ("/map", "/places", "/places/names", "/fleet/carts", "/fleet/routes", "/rides/pickups", "/rides/dropoffs",
                   "/traffic/reservations", "/traffic/holds", "/incidents"):
        assert any(matches(e, entity) for e in exprs), (entity, exprs)
    carts = rows(path, "/fleet/carts")
    labels = {name for r in carts for text in (r.get("Points2D:labels") or []) for name in re.findall(r"cart-\d+", text)}
    assert labels == {"cart-01", "cart-02", "cart-03"}
    # every cart is drawn as one row: rim (with the label), marker, heading and true outline together
    last = carts[-1]
    assert len(last["Points2D:positions"]) == 6 and len(last["Arrows2D:vectors"]) == 3
    assert len(last["LineStrips2D:strips"]) == 3
    assert all(r < 0 for r in last["Points2D:radii"]), "markers must have a fixed size on screen (UI points)"
    assert rows(path, "/fleet/routes"), "routes of the rides"
    texts = [r["TextLog:text"] for r in rows(path, "/log/rides")]
    texts = [t[0] for t in texts]
    assert any("Rider 0" in t and "a → d" in t and "cart-" in t for t in texts), texts[:5]


def test_the_legend_and_place_names_are_in_the_recording(tmp_path):
    f, v, path = run_fleet(tmp_path, steps=5, rides=())
    v.close()
    labels = [label for label in rows(path, "/places")[-1]["Points2D:labels"] if label]
    assert "b" in labels and "c" in labels
    assert "charger-1, charger-2" in labels  # side by side: one label for both
    # every place's own name on hover, over the dots (those left out of the labels too)
    assert rows(path, "/places/names")[-1]["Points2D:labels"] == [p.name for p in f.course.places.values()]
    carts = [label for label in rows(path, "/fleet/carts")[-1]["Points2D:labels"] if label]
    # a place where carts stand is named in their label, not twice
    assert any(label.endswith(" · at a") and "\n" not in label for label in carts) and "a" not in labels
    img = viz.legend_image(f.course)
    assert img.shape[1] > 3 * img.shape[0], "a wide legend under the course view"


def test_idle_carts_are_not_logged_again_every_tick(tmp_path):
    f = Fleet({"cart-01": "a", "cart-02": "b"}, speedup=20.0)
    path = tmp_path / "idle.rrd"
    v = viz.FleetViz(f.course, rrd_path=str(path))
    t0 = f.t
    for _ in range(60):  # 6 s: nothing moves, no keyframe is due (KEYFRAME_S = 10)
        f.step(0.1)
        v.log_tick(f.core, f.t)
    v.close()
    assert f.t - t0 < viz.KEYFRAME_S
    assert len(rows(path, "/fleet/carts")) == 1
    assert len(rows(path, "/fleet/routes")) == 1
    assert len(rows(path, "/metrics/rides_waiting")) <= 6 / viz.METRICS_S + 1


class NoWalk(dict):
    """A dict that fails the test when walked: the viz must not look at every ride the core remembers."""

    def _fail(self, *args):
        raise AssertionError("log_tick walked core.rides (finished rides included)")

    values = items = keys = __iter__ = _fail


def test_a_tick_walks_the_open_rides_not_the_finished_ones(tmp_path):
    f = Fleet({"cart-01": "a"}, speedup=20.0)
    v = viz.FleetViz(f.course, rrd_path=str(tmp_path / "walk.rrd"))
    f.request("a", "d", "r1")
    f.core.rides = NoWalk(f.core.rides)
    for _ in range(30):
        f.step(0.1)
        v.log_tick(f.core, f.t)
    v.close()


def test_carts_parked_together_share_one_label_naming_their_place(tmp_path):
    f = Fleet({"cart-01": "a"}, speedup=20.0)
    v = viz.FleetViz(f.course, rrd_path=str(tmp_path / "labels.rrd"))
    xy = viz.np.array([[20.5, 20.5], [26.5, 20.5], [150.0, 100.0]])
    labels, places = v._cart_labels(xy, ["cart-01 idle", "cart-02 idle", "cart-03 driving"])
    # one line each (the viewer cuts a label's later lines): the carts first, then the place
    assert labels[1] == "" and labels[0] == "cart-01 idle, cart-02 idle · at a"
    assert labels[2].startswith("cart-03 driving")
    names = [p.name for p in f.course.places.values()]
    assert places[names.index("a")] == "" and places[names.index("b")] == "b"  # named once, in the carts' label
    many = viz.np.array([[100.0 + 5 * i, 60.0] for i in range(5)])
    labels, _ = v._cart_labels(many, [f"cart-0{i} idle" for i in range(5)])
    assert labels[2].startswith("cart-00 idle, cart-01 idle, 3 more") and "\n" not in labels[2], labels
    assert sum(1 for label in labels if label) == 1  # on the cart in the middle of the group
    v.close()


def named_carts(labels: list[str]) -> int:
    """How many carts the labels name, counting "N more"."""
    return sum(len(re.findall(r"cart-\d+", t)) + sum(int(n) for n in re.findall(r"(\d+) more", t)) for t in labels)


def test_labels_near_the_clubhouse_neither_overlap_nor_hide_a_cart_or_a_place_name():
    """A busy clubhouse on the default course (the labelling rule of dispatcher.viz, at the scale the course view
    opens with): carts charging side by side, parked, one driving past, one at the clubhouse, one far off."""
    from planner.course import load_course

    course = load_course("default")
    places = list(course.places.values())
    place_xy = viz.np.array([course.cell_to_xy(*p.cell) for p in places])
    at = {p.name: course.cell_to_xy(*p.cell) for p in places}
    xy = viz.np.array([at["charger-1"], at["charger-2"], at["charger-4"], at["parking"], (at["parking"][0] + 4, 62.0),
                       at["clubhouse"], (650.0, 70.0), (610.0, 150.0), at["tee-3"]])
    texts = [f"cart-{i + 1:02d} {m}" for i, m in enumerate(
        ["charging", "charging", "charging", "idle", "idle", "dwelling", "driving", "driving", "dwelling"])]
    scale = viz.label_scale(course)
    assert 1.2 < scale < 1.6, scale  # metres per UI point: the 1000 m course in a 1280 px wide viewer
    labels, named = viz.cart_labels(xy, texts, scale, place_xy, [p.name for p in places])
    assert named_carts(labels) == len(texts)  # every cart is in one label
    shown = [i for i, t in enumerate(labels) if t]
    boxes = viz.label_boxes(xy, labels, scale)
    # the model of the viewer's label: centred under its point, about 6 points a character, 20 points high
    width = boxes[:, 2] - boxes[:, 0]
    assert viz.np.allclose(width, [(viz.LABEL_CHAR_PT * len(labels[i]) + viz.LABEL_PAD_PT) * scale for i in shown])
    assert viz.np.all(boxes[:, 3] < xy[shown, 1]) and viz.np.allclose((boxes[:, 0] + boxes[:, 2]) / 2, xy[shown, 0])
    overlap = viz._overlap(boxes, boxes)
    viz.np.fill_diagonal(overlap, False)
    assert not overlap.any(), [labels[i] for i in shown]
    # no label lies over the marker of a cart it does not name
    markers = viz.marker_boxes(xy, scale)
    for box, i in zip(boxes, shown, strict=True):
        for j in viz.np.nonzero(viz._overlap(box[None], markers)[0])[0]:
            assert f"cart-{j + 1:02d}" in labels[i] or "more" in labels[i], (labels[i], j)
    assert labels[-1] == "cart-09 dwelling · at tee-3"  # far from the rest: a label of its own
    # the places' names: never under a cart's label or marker, never on top of each other; one named by a label of
    # the carts is not named twice; a place with no cart near it keeps its name
    rank = [viz.PLACE_ORDER.index(p.kind) if p.kind in viz.PLACE_ORDER else len(viz.PLACE_ORDER) for p in places]
    names = [p.name if p.name not in named else "" for p in places]
    plabels = viz.place_labels(place_xy, names, rank, scale, viz.np.vstack([boxes, markers]))
    pboxes = viz.label_boxes(place_xy, plabels, scale)
    assert not viz._overlap(pboxes, viz.np.vstack([boxes, markers])).any()
    p_overlap = viz._overlap(pboxes, pboxes)
    viz.np.fill_diagonal(p_overlap, False)
    assert not p_overlap.any(), [t for t in plabels if t]
    assert all(plabels[i] == "" for i, p in enumerate(places) if p.name in named)
    assert plabels[[p.name for p in places].index("green-5")] == "green-5"
    assert "tee-3" in named and "tee-3" not in plabels


def test_ride_lines_say_who_from_where_to_where_which_cart_and_the_wait():
    f = Fleet({"cart-01": "b"}, speedup=10.0)
    acc = f.request("a", "d", "r1", passengers=2)
    ride = f.core.rides[acc.ride_id]
    ride.rider = "Ito"
    f.run_until(lambda: ride.state == "completed", 600)
    lines = {}
    for e in f.events[ride.ride_id]:
        at = next(t for s, t in ride.history if s == e.state)
        lines[e.state] = viz.ride_line(ride, e, 10.0, at)
    head = f"{ride.ride_id} Ito (2) a → d: "
    assert lines["requested"] is None and lines["to_pickup"] is None  # steps that follow another at once
    assert lines["assigned"].startswith(head + "cart-01 assigned, pickup in ")
    picked, done = (next(t for s, t in ride.history if s == k) for k in ("boarding", "completed"))
    waited = round((picked - ride.created_ts) * 10.0)
    assert lines["boarding"] == head + f"picked up by cart-01 after waiting {waited} s"
    assert lines["completed"] == head + f"dropped off by cart-01: waited {waited} s, rode {round((done - picked) * 10.0)} s"


def test_fleet_ride_lines_name_the_rider_and_what_the_eta_is_counted_to():
    """eta_s counts to the drop-off while to_dropoff, else to the pickup (protocol §5.2): the line says which."""
    from dispatcher.ride_cli import ride_text
    from schemas import Location, RideStatus

    def status(state, eta, rider):
        return RideStatus(ride_id="ride-000007", request_id="r1", state=state, cart_id="cart-01",
                          pickup=Location(place="a"), dropoff=Location(x=3.0, y=4.5), eta_s=eta, rider=rider)

    assert ride_text(status("to_dropoff", 29.4, "Ito")) == "ride-000007 Ito a → (3.0, 4.5): to_dropoff, cart " \
        "cart-01, drop-off in 29 s"
    assert ride_text(status("assigned", 12.6, None)) == "ride-000007 a → (3.0, 4.5): assigned, cart cart-01, " \
        "pickup in 13 s"
    assert ride_text(status("completed", None, "Ito")) == "ride-000007 Ito a → (3.0, 4.5): completed, cart cart-01"


def test_the_live_view_binds_only_loopback_and_refuses_a_port_in_use():
    with pytest.raises(ValueError, match="binds only to this machine"):
        viz.check_grpc_address("[::]:9876")  # every interface
    with pytest.raises(ValueError, match="binds only to this machine"):
        viz.check_grpc_address("192.168.1.5:9876")
    with pytest.raises(ValueError, match="HOST:PORT"):
        viz.check_grpc_address("127.0.0.1:abc")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ValueError, match="already in use"):
            viz.check_grpc_address(f"127.0.0.1:{port}")
    assert viz.check_grpc_address(f"localhost:{port}") == ("127.0.0.1", port)


def test_two_agents_with_one_cart_id_are_told_apart_from_a_restart():
    w = TwinWatch(window_s=10.0)
    assert w.check("cart-01", "aaa", 0.0) == (True, None)
    assert w.check("cart-01", "aaa", 1.0) == (True, None)
    assert w.check("cart-01", "bbb", 2.0) == (True, None)  # a restart, as far as anyone can tell yet
    assert w.check("cart-01", "bbb", 3.0) == (True, None)
    assert w.check("cart-01", "aaa", 3.5) == (True, "aaa")  # the old one still reports: two agents
    assert w.check("cart-01", "bbb", 4.0) == (False, None)  # the newcomer is refused, told once
    assert w.check("cart-01", "aaa", 4.5) == (True, None)
    assert w.check("cart-01", "bbb", 30.0) == (True, None)  # the first one has gone quiet: the other is the cart
    assert w.check("cart-02", "ccc", 30.0) == (True, None)


def test_every_fleet_status_counter_is_explained_in_the_protocol():
    """docs/protocol.md says what each counter of FleetStatus counts: every name the dispatcher counts under."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    code = "\n".join(p.read_text() for p in (root / "dispatcher").glob("*.py"))
    names = set(re.findall(r"\bcount\(\"([a-z_]+)\"", code)) | set(re.findall(r"_count\(\"([a-z_]+)\"", code))
    names |= {"carts_online", "rides_waiting", "rides_completed", "rides_cancelled", "rides_failed"}
    assert len(names) > 20, names
    doc = (root / "docs" / "protocol.md").read_text()
    table = doc[doc.index("| counter | counts |"):]
    table = table[:table.index("\n\n")]
    documented = set(re.findall(r"`([a-z_]+)`", table))
    assert names - documented == set(), f"counters without a definition in docs/protocol.md: {names - documented}"
    assert "rejected_<code>" in table


def test_the_operators_areas_and_carts_out_of_service_are_in_the_view(tmp_path):
    f = Fleet({"cart-01": "a", "cart-02": "clubhouse"}, speedup=20.0)
    path = tmp_path / "controls.rrd"
    v = viz.FleetViz(f.course, rrd_path=str(path), speedup=f.speedup)
    f.ops("close_area", polygon=((60.0, 90.0), (140.0, 90.0), (140.0, 112.0), (60.0, 112.0)), name="path works")
    f.ops("slow_zone", polygon=((60.0, 10.0), (140.0, 10.0), (140.0, 30.0), (60.0, 30.0)), max_mps=2.5)
    f.ops("out_of_service", cart_id="cart-02", reason="flat tyre")
    for _ in range(20):
        f.step(0.1)
        v.log_tick(f.core, f.t)
    v.close()
    assert any(matches(e, "/controls/areas") for e in course_view(path))
    last = rows(path, "/controls/areas")[-1]
    assert last["LineStrips2D:labels"] == ["area-1 closed: path works", "area-2 ≤ 2.5 m/s"]
    assert rows(path, "/controls/labels")[-1]["Points2D:labels"] == last["LineStrips2D:labels"]  # shown above them
    assert len(last["LineStrips2D:strips"]) == 2 and len(last["LineStrips2D:strips"][0]) == 5  # closed outlines
    labels = " ".join(label for label in rows(path, "/fleet/carts")[-1]["Points2D:labels"] if label)
    assert "cart-02" in labels and "(out of service)" in labels
    panel = rows(path, "/panel/carts")[-1]["TextDocument:text"][0]
    assert "**Standing orders**" in panel and "out of service: cart-02" in panel and "slow area area-2" in panel


def test_an_incident_is_named_in_the_carts_own_label_not_in_a_second_one_on_top(tmp_path):
    """The viewer draws a point's label under the point: an incident's ring at the cart would put its text right on
    the cart's label. The cart's label says it; the ring's text is on hover."""
    f = Fleet({"cart-01": "clubhouse", "cart-02": "c"}, speedup=20.0)
    path = tmp_path / "incident.rrd"
    v = viz.FleetViz(f.course, rrd_path=str(path), speedup=f.speedup)
    ride = f.request("clubhouse", "d", "r1").ride_id
    assert f.run_until(lambda: f.ride(ride).state == "to_dropoff")
    f.take_offline("cart-01")  # lost with the rider aboard
    for _ in range(30):
        f.step(0.1)
        v.log_tick(f.core, f.t)
    v.close()
    assert any(not i.resolved for i in f.core.incidents.values())
    incidents = rows(path, "/incidents")[-1]
    assert incidents["Points2D:labels"] and incidents["Points2D:show_labels"] == [False]
    labels = [label for label in rows(path, "/fleet/carts")[-1]["Points2D:labels"] if "cart-01" in label]
    assert labels and "INCIDENT: stranded rider" in labels[0], labels
