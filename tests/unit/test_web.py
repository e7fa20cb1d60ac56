"""fleet-web without a network: the course map, plain words, the book of sessions and rides, and the HTTP API
(Starlette's in-process TestClient) against a fake site whose dispatcher answers like the real one."""

from __future__ import annotations

import io
import json
import os
import stat
import threading

import pytest
from PIL import Image
from starlette.testclient import TestClient

from dispatcher.ride_cli import Refused, Unavailable
from dispatcher.web import words
from dispatcher.web.app import Web, WebConfig, build_app, sse
from dispatcher.web.course_map import CourseMap, cart_label, place_label
from dispatcher.web.errors import BadInput
from dispatcher.web.rides import Book
from dispatcher.web.rides import Pose as PagePose
from planner import load_course
from schemas import Location, RideAccepted, RideEvent, RideRejected, RideStatus
from schemas.messages import HistoryItem

LIFECYCLE = ("requested", "queued", "assigned", "to_pickup", "boarding", "to_dropoff", "completed")


@pytest.fixture(scope="module")
def course_map():
    return CourseMap(load_course("default"))


class Clock:
    def __init__(self, t: float = 1_800_000_000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


# --- course map and words ----------------------------------------------------------------------------------
def test_place_and_cart_labels_read_as_people_say_them():
    assert place_label("tee-7") == "Tee 7"
    assert place_label("halfway-hut") == "Halfway hut"
    assert cart_label("cart-03") == "Cart 3"
    assert cart_label("buggy-a") == "buggy-a"
    assert cart_label(None) is None


def test_course_map_lists_riders_places_in_course_metres(course_map):
    names = [p.name for p in course_map.places]
    assert names[:3] == ["clubhouse", "parking", "halfway-hut"]
    assert names[3:12] == [f"tee-{k}" for k in range(1, 10)]
    assert not any(n.startswith("charger") for n in names)  # carts' places are not offered to riders
    tee7 = course_map.by_name["tee-7"]
    row, col = course_map.course.places["tee-7"].cell
    assert (tee7.x, tee7.y) == course_map.course.cell_to_xy(row, col)
    assert course_map.point(Location(place="tee-7")) == (tee7.x, tee7.y)
    assert course_map.point(Location(place="nowhere")) is None
    assert course_map.label(Location(x=10.4, y=20.6)) == "map point (10 m, 21 m)"


def test_map_image_is_the_course_in_its_terrain_colours(course_map):
    img = Image.open(io.BytesIO(course_map.png()))
    assert img.size == course_map.image_size() == (2000, 1440)
    # a point of the water of the default course keeps the water colour (labels are drawn elsewhere)
    water = next(t for t in course_map.course.terrains if t.name == "water").color
    rows, cols = (course_map.course.terrain == 6).nonzero()
    x, y = course_map.course.cell_to_xy(rows[len(rows) // 2], cols[len(cols) // 2])
    u, v = course_map.to_px(x, y)
    assert img.convert("RGB").getpixel((int(u), int(v))) == water


def test_where_i_am_inside_outside_and_far_from_paths(course_map):
    course = course_map.course
    tee3 = course_map.by_name["tee-3"]
    lat, lon = course.xy_to_latlon(tee3.x + 5, tee3.y)
    here = course_map.locate(float(lat), float(lon), accuracy_m=8)
    assert here["inside"] and "message" not in here
    assert abs(here["x"] - (tee3.x + 5)) < 0.01 and abs(here["y"] - tee3.y) < 0.01
    assert here["nearest"]["name"] == "tee-3"
    lat, lon = course.xy_to_latlon(-2500.0, 300.0)
    away = course_map.locate(float(lat), float(lon))
    assert not away["inside"]
    assert "2.5 km outside the course" in away["message"]
    rough = course_map.locate(*(float(v) for v in course.xy_to_latlon(tee3.x, tee3.y)), accuracy_m=150)
    assert rough["inside"] and "within 150 m" in rough["message"]


def test_states_in_plain_words():
    assert words.headline("to_pickup", "on_its_way", "Cart 3", "Clubhouse", "Tee 7")[0] == "Cart 3 is on its way"
    assert words.headline("to_pickup", "arriving", "Cart 3", "Clubhouse", "Tee 7")[0] == "Cart 3 is arriving"
    assert words.headline("boarding", "boarding", "Cart 3", "Clubhouse", "Tee 7")[0] == "Boarding"
    assert words.headline("to_dropoff", "to_dropoff", "Cart 3", "Clubhouse", "Tee 7")[0] == "To Tee 7"
    assert words.headline("completed", "completed", "Cart 3", "Clubhouse", "Tee 7")[0] == "Arrived at Tee 7"
    assert "2 rides are ahead" in words.headline("queued", "queued", None, "Clubhouse", "Tee 7", 2)[1]
    assert words.phase("to_pickup", 25.0, None) == "arriving"
    assert words.phase("to_pickup", 200.0, 30.0) == "arriving"
    assert words.phase("to_pickup", 200.0, 300.0) == "on_its_way"
    assert words.phase("assigned", 5.0, 5.0) == "on_its_way"  # not moving yet
    msg = "no place 'clubhous' on course default; did you mean clubhouse? (places: clubhouse, parking)"
    assert words.dispatcher_message(msg) == "No place 'clubhous' on course default; did you mean clubhouse?"


# --- the book -------------------------------------------------------------------------------------------------
def event(ride_id: str, i: int, cart=None, eta=None) -> RideEvent:
    return RideEvent(ride_id=ride_id, state=LIFECYCLE[i], event_index=i, cart_id=cart, eta_s=eta)


def accepted(ride_id="ride-000001", state="queued", cart=None, eta=None, request_id="r-1") -> RideAccepted:
    return RideAccepted(request_id=request_id, ride_id=ride_id, state=state, cart_id=cart, eta_s=eta)


def test_events_are_ordered_and_deduplicated_and_a_gap_asks_for_the_history(course_map):
    book = Book(course_map, clock=Clock())
    _, s = book.new_session()
    ride = book.add_ride(s, accepted(), Location(place="clubhouse"), Location(place="tee-7"), 1, "x" * 22)
    assert book.on_event(event("ride-000001", 1)) is ride and ride.state == "queued"
    assert book.on_event(event("ride-000001", 1)) is None  # repeated
    assert book.on_event(event("ride-000001", 2, "cart-01", 80.0)).state == "assigned"
    assert book.on_event(event("ride-000001", 0)) is None  # older
    assert not ride.needs_status
    book.on_event(event("ride-000001", 5, "cart-01", 60.0))  # 3 and 4 missed
    assert ride.state == "to_dropoff" and ride.needs_status
    status = RideStatus(ride_id="ride-000001", request_id="r-1", state="completed", pickup=Location(place="clubhouse"),
                        dropoff=Location(place="tee-7"),
                        history=tuple(HistoryItem(state=st, ts=1.0) for st in LIFECYCLE))
    book.on_status(status)
    assert ride.state == "completed" and ride.event_index == 6 and not ride.needs_status and ride.ended
    assert book.on_event(event("ride-000001", 6)) is None


def test_events_that_come_before_the_reply_are_kept_for_the_ride(course_map):
    book = Book(course_map, clock=Clock())
    _, s = book.new_session()
    for i in range(3):  # the dispatcher publishes requested, queued, assigned before it replies
        assert book.on_event(event("ride-000009", i, "cart-02" if i == 2 else None, 90.0)) is None
    ride = book.add_ride(s, accepted("ride-000009", "assigned", "cart-02", 90.0), Location(place="parking"),
                         Location(place="tee-1"), 2, "y" * 22)
    assert ride.event_index == 2 and ride.state == "assigned" and ride.cart_id == "cart-02"


def test_eta_counts_down_at_the_site_speed_up_and_phase_turns_to_arriving(course_map):
    clock = Clock()
    book = Book(course_map, speedup=10.0, clock=clock)
    _, s = book.new_session()
    ride = book.add_ride(s, accepted(state="assigned", cart="cart-01", eta=120.0), Location(place="clubhouse"),
                         Location(place="tee-7"), 1, "z" * 22)
    book.on_event(event("ride-000001", 3, "cart-01", 120.0))
    assert book.eta_now(ride) == 120.0
    clock.t += 5.0  # 50 simulated seconds
    assert book.eta_now(ride) == pytest.approx(70.0)
    assert book.phase(ride) == "on_its_way"
    clock.t += 5.0
    assert book.phase(ride) == "arriving"
    view = book.view(ride)
    assert view["headline"] == "Cart 1 is arriving" and view["cancellable"] and view["eta_rate"] == 10.0
    assert view["pickup"]["label"] == "Clubhouse" and view["pose"] is None
    book.set_pose("cart-01", PagePose(10.0, 20.0, 0.5, 3.0, clock.t))
    assert book.view(ride)["pose"]["x"] == 10.0
    assert book.carts_wanted() == {"cart-01"}
    book.on_event(RideEvent(ride_id="ride-000001", state="boarding", event_index=4, cart_id="cart-01"))
    assert not book.view(ride)["cancellable"]


def test_sessions_never_share_request_ids_and_retries_keep_their_secret(course_map):
    book = Book(course_map, clock=Clock())
    _, a = book.new_session()
    _, b = book.new_session()
    ra, rb = book.dispatcher_request_id(a, "abc"), book.dispatcher_request_id(b, "abc")
    assert ra != rb and len(ra) <= 64
    assert book.secret_for(a, ra) == book.secret_for(a, ra) != book.secret_for(b, rb)
    assert 16 <= len(book.secret_for(a, ra)) <= 128
    with pytest.raises(BadInput):
        book.dispatcher_request_id(a, "no spaces please")


def test_join_links_work_once_and_expire(course_map):
    clock = Clock()
    book = Book(course_map, clock=clock, link_s=600)
    _, s = book.new_session()
    token = book.make_link(s)
    cookie, joined = book.join(token)
    assert joined is s and book.session(cookie) is s
    assert book.join(token) is None  # once
    late = book.make_link(s)
    clock.t += 601
    assert book.join(late) is None


def test_sessions_and_secrets_survive_a_restart_in_a_private_file(course_map, tmp_path):
    book = Book(course_map, clock=Clock())
    cookie, s = book.new_session()
    book.add_ride(s, accepted(), Location(place="clubhouse"), Location(x=400.0, y=300.0), 3, "s" * 22)
    path = tmp_path / "web" / "sessions.json"
    book.save(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    again = Book(course_map, clock=Clock())
    assert again.load(path) == 1
    s2 = again.session(cookie)
    ride = s2.rides["ride-000001"]
    assert ride.secret == "s" * 22 and ride.dropoff == Location(x=400.0, y=300.0) and ride.needs_status
    assert ride.owner is s2


# --- the HTTP API -------------------------------------------------------------------------------------------------
class FakeDispatcher:
    """Answers like fleet-dispatcher: keeps each ride's secret, refuses unknown places with suggestions."""

    def __init__(self, course_map: CourseMap):
        self.map = course_map
        self.rides: dict[str, dict] = {}
        self.by_request: dict[tuple[str, str], str] = {}
        self.cancels: list[tuple[str, str | None]] = []
        self.secrets: dict[str, str] = {}  # as ride_cli.Client
        self.down = False
        self.lock = threading.Lock()

    def request(self, pickup, dropoff, passengers=1, request_id=None, rider=None, secret=None):
        if self.down:
            raise Unavailable("no dispatcher answered")
        if dropoff.x is not None and dropoff.x > 900:
            raise Refused(RideRejected(code="unreachable", message="no cart route reaches (950.0, 50.0): it is on "
                                       "ground no cart path reaches"))
        if passengers == 7:
            raise Refused(RideRejected(code="no_capacity", message="the site already has 1000 open rides; try "
                                       "again in a few minutes"))
        for loc in (pickup, dropoff):
            if loc.place is not None and loc.place not in self.map.course.places:
                raise Refused(RideRejected(code="invalid_location", message=f"no place {loc.place!r} on course "
                                           f"default; did you mean tee-7? (places: clubhouse, tee-7)",
                                           suggestions=("tee-7",)))
        with self.lock:
            key = (request_id, secret)
            if key not in self.by_request:
                rid = f"ride-{len(self.rides) + 1:06d}"
                self.by_request[key] = rid
                self.rides[rid] = {"secret": secret, "state": "assigned", "request_id": request_id,
                                   "pickup": pickup, "dropoff": dropoff, "rider": rider}
            rid = self.by_request[key]
        return RideAccepted(request_id=request_id, ride_id=rid, state="assigned", cart_id="cart-01", eta_s=60.0)

    def cancel(self, ride_id, reason=None, secret=None, operator=False):
        self.cancels.append((ride_id, secret))
        ride = self.rides[ride_id]
        if secret != ride["secret"]:
            raise Refused(RideRejected(code="not_cancellable", message="wrong secret", ride_id=ride_id))
        ride["state"] = "cancelled"
        return self.status(ride_id)

    def status(self, ride_id):
        ride = self.rides[ride_id]
        states = ["requested", "queued", "assigned"] + (["cancelled"] if ride["state"] == "cancelled" else [])
        return RideStatus(ride_id=ride_id, request_id=ride["request_id"], state=ride["state"], pickup=ride["pickup"],
                          dropoff=ride["dropoff"], cart_id=None if ride["state"] == "cancelled" else "cart-01",
                          history=tuple(HistoryItem(state=s, ts=1.0) for s in states))

    def fleet(self, include_finished=False):
        raise Unavailable("not needed here")


class FakeSite:
    def __init__(self, dispatcher, loop, on_event, on_presence):
        self.client = dispatcher
        self.on_presence = on_presence
        self.loop = loop
        self.error = None
        self.counters = {}
        self.wanted: set[str] = set()

    ready = True

    def start(self):
        self.loop.call_soon(self.on_presence, True)

    def want_carts(self, carts):
        self.wanted = set(carts)

    def take_poses(self):
        return {}

    def followed_carts(self):
        return len(self.wanted)

    def close(self):
        pass


@pytest.fixture
def api(course_map):
    fake = FakeDispatcher(course_map)
    web = Web(WebConfig(), course_map, Book(course_map), lambda loop, ev, pr: FakeSite(fake, loop, ev, pr))
    app = build_app(web)
    with TestClient(app, base_url="http://127.0.0.1:8080") as alice, \
            TestClient(app, base_url="http://127.0.0.1:8080") as bob:
        yield alice, bob, fake, web


def test_a_ride_asked_for_in_one_browser_cannot_be_cancelled_from_another(api):
    alice, bob, fake, _ = api
    page = alice.get("/")
    assert page.status_code == 200 and "fairway_rider" in page.cookies
    assert "httponly" in page.headers["set-cookie"].lower() and "samesite=lax" in page.headers["set-cookie"].lower()
    r = alice.post("/api/rides", json={"pickup": "Clubhouse", "dropoff": "tee 7", "passengers": 2, "request_id": "a1"})
    assert r.status_code == 200, r.text
    ride = r.json()["ride"]
    assert ride["state"] == "assigned" and ride["cart_label"] == "Cart 1" and ride["cancellable"]
    assert ride["pickup"]["label"] == "Clubhouse" and ride["dropoff"]["name"] == "tee-7"
    assert "secret" not in r.text and fake.rides[ride["ride_id"]]["secret"] not in r.text
    bob.get("/")
    refused = bob.post(f"/api/rides/{ride['ride_id']}/cancel")
    assert refused.status_code == 404 and refused.json()["error"]["code"] == "not_your_ride"
    assert fake.cancels == [] and bob.get("/api/rides").json()["rides"] == []
    ok = alice.post(f"/api/rides/{ride['ride_id']}/cancel")
    assert ok.status_code == 200 and ok.json()["ride"]["state"] == "cancelled"
    assert fake.cancels == [(ride["ride_id"], fake.rides[ride["ride_id"]]["secret"])]


def test_a_retried_request_is_the_same_ride(api):
    alice, _, fake, _ = api
    body = {"pickup": "clubhouse", "dropoff": {"x": 400.0, "y": 300.0}, "request_id": "same"}
    first = alice.post("/api/rides", json=body).json()["ride"]
    again = alice.post("/api/rides", json=body).json()["ride"]
    assert first["ride_id"] == again["ride_id"] and len(fake.rides) == 1
    assert len(alice.get("/api/rides").json()["rides"]) == 1


def test_the_riders_name_reaches_the_dispatcher_and_a_bad_one_is_refused(api):
    alice, _, fake, _ = api
    ok = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7", "rider": "  Ito   Hana "})
    assert ok.status_code == 200, ok.text
    assert fake.rides[ok.json()["ride"]["ride_id"]]["rider"] == "Ito Hana"
    plain = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7", "request_id": "nameless"})
    assert fake.rides[plain.json()["ride"]["ride_id"]]["rider"] is None  # the page's own form sends no name
    for bad in (42, "x" * 65, "Ito\x07Hana"):
        r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7", "rider": bad})
        assert r.status_code == 400 and r.json()["error"]["field"] == "rider", r.text
        assert "name" in r.json()["error"]["message"]
    assert len(fake.rides) == 2  # nothing asked of the dispatcher for the refused ones


def test_refusals_as_the_dispatcher_explains_them(api):
    alice, _, fake, _ = api
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-77"})
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["code"] == "invalid_location" and err["field"] == "dropoff"
    assert err["suggestions"] == [{"name": "tee-7", "label": "Tee 7"}]
    assert err["message"].startswith("No place 'tee-77'") and "(places:" not in err["message"]
    r = alice.post("/api/rides", json={"pickup": "", "dropoff": "tee-7"})
    assert r.status_code == 400 and r.json()["error"]["field"] == "pickup"
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7", "passengers": 9})
    assert r.status_code == 400 and r.json()["error"]["field"] == "passengers"
    r = alice.post("/api/rides", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 400
    fake.down = True
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7"})
    assert r.status_code == 503 and r.json()["error"]["code"] == "site_unreachable"


def test_every_refusal_keeps_the_dispatchers_own_words(api):
    alice, _, _, _ = api
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": {"x": 950.0, "y": 50.0}})
    err = r.json()["error"]
    assert r.status_code == 422 and err["code"] == "unreachable" and err["title"] == "No cart can get there."
    assert err["message"] == "No cart route reaches (950.0, 50.0): it is on ground no cart path reaches."
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7", "passengers": 7})
    err = r.json()["error"]
    assert err["code"] == "no_capacity" and "try again in a few minutes" in err["message"]
    assert err["suggestions"] == [] and err["field"] is None


def test_posts_from_another_site_are_refused(api):
    alice, _, fake, _ = api
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7"},
                   headers={"origin": "https://evil.example"})
    assert r.status_code == 403 and fake.rides == {}
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7"},
                   headers={"origin": "http://127.0.0.1:8080"})
    assert r.status_code == 200


def test_too_many_open_rides_from_one_browser(api):
    alice, _, _, web = api
    web.book.max_open_per_session = 2
    for i in range(2):
        assert alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7", "request_id": f"n{i}"}).is_success
    r = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7", "request_id": "n3"})
    assert r.status_code == 429 and r.json()["error"]["code"] == "too_many_rides"


def test_kiosk_reset_starts_an_empty_session_and_join_links_share_one(api):
    alice, bob, _, _ = api
    alice.get("/")
    rid = alice.post("/api/rides", json={"pickup": "clubhouse", "dropoff": "tee-7"}).json()["ride"]["ride_id"]
    link = alice.post("/api/session/link").json()["path"]
    joined = bob.get(link, follow_redirects=False)
    assert joined.status_code == 303
    assert [r["ride_id"] for r in bob.get("/api/rides").json()["rides"]] == [rid]
    assert bob.get(link, follow_redirects=False).status_code == 410  # once
    assert alice.post("/api/session/reset").status_code == 200
    assert alice.get("/api/rides").json()["rides"] == []
    assert [r["ride_id"] for r in bob.get("/api/rides").json()["rides"]] == [rid]  # the ride goes on


def test_locate_and_course_endpoints(api, course_map):
    alice, _, _, _ = api
    info = alice.get("/api/course").json()
    assert info["width_m"] == 1000.0 and info["map"]["px_per_m"] == 2.0 and len(info["places"]) == 21
    png = alice.get("/course.png")
    assert png.headers["content-type"] == "image/png" and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    lat, lon = course_map.course.xy_to_latlon(500.0, 80.0)
    here = alice.post("/api/locate", json={"lat": float(lat), "lon": float(lon), "accuracy_m": 5}).json()
    assert here["inside"] and here["nearest"]["name"] == "clubhouse"
    assert alice.post("/api/locate", json={"lat": "north"}).status_code == 400
    page = alice.get("/")
    assert "default-src 'self'" in page.headers["content-security-policy"]


def test_event_stream_format():
    text = sse("ride", {"ride_id": "ride-000001", "state": "boarding"})
    assert text.startswith("event: ride\ndata: ") and text.endswith("\n\n")
    assert json.loads(text.split("data: ", 1)[1]) == {"ride_id": "ride-000001", "state": "boarding"}
