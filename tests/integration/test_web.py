"""The rider page in a real browser (Debian's chromium, Playwright) against a real site: fleet-dispatcher (the
router), two fleet-cart processes and fleet-web, all real processes on loopback.

Tests run in file order on one site: the last one stops and restarts the dispatcher and fleet-web.
"""

from __future__ import annotations

import json
import math
import re
import time

import pytest

from dispatcher.web.rider import WebRider
from planner import load_course
from schemas import Location

from .browser import A11Y, CHROMIUM_ARGS, KIOSK, PHONE, RECORDER, need_browser, screenshot
from .harness import Probe, Processes, Site, free_port, wait_until

SPEEDUP = 10.0


class WebSite:
    """The site of these tests: dispatcher, carts, fleet-web; and a browser."""

    def __init__(self, tmp, procs: Processes, site: Site, browser):
        self.tmp = tmp
        self.procs = procs
        self.site = site
        self.browser = browser
        self.http_port = free_port()
        self.base = f"http://127.0.0.1:{self.http_port}"
        self.state = tmp / "web-sessions.json"
        self.web = None

    def start_web(self):
        self.web = self.procs.start("fleet-web", "fleet-web", "--site", "demo", "--connect", self.site.endpoint,
                                    "--http", f"127.0.0.1:{self.http_port}", "--speedup", str(SPEEDUP),
                                    "--state", str(self.state), "--pose-hz", "5")
        self.web.wait_log("READY", 60)

    def page(self, viewport=PHONE, path="/", **context):
        ctx = self.browser.new_context(viewport=viewport, **context)
        ctx.add_init_script(RECORDER)
        page = ctx.new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.errors = errors
        page.goto(self.base + path)
        page.wait_for_selector("#map[data-ready]", timeout=20_000)
        page.wait_for_selector("#site-status.pill-up", timeout=60_000)
        return page


@pytest.fixture(scope="module")
def web(tmp_path_factory):
    sync_api, chromium = need_browser()
    tmp = tmp_path_factory.mktemp("web")
    procs = Processes(tmp)
    probes = []

    def probe_factory(p):
        probes.append(Probe(p))
        return probes[-1]

    site = Site(procs, free_port(), tmp, probe_factory, speedup=SPEEDUP)
    pw = sync_api.sync_playwright().start()
    browser = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS, headless=True)
    ws = WebSite(tmp, procs, site, browser)
    try:
        site.dispatcher()
        site.cart("cart-01", "halfway-hut")
        site.cart("cart-02", "green-5")
        site.wait_online(2)
        ws.start_web()
        yield ws
    except Exception:
        print(procs.dump())
        raise
    finally:
        browser.close()
        pw.stop()
        procs.stop_all()
        for p in probes:
            p.close()


@pytest.fixture
def dump_on_failure(request, web):
    yield
    rep = getattr(request.node, "rep_call", None)
    if rep is not None and rep.failed:
        print(web.procs.dump())


def choose(page, field: str, typed: str, option: str) -> None:
    """Type into a place field and pick an option from its list with the mouse."""
    page.get_by_label(field, exact=True).fill(typed)
    page.get_by_role("option", name=option, exact=True).click()


def ride_card(page):
    card = page.locator("#ride-list .ride").first
    card.wait_for(timeout=20_000)
    return card, card.get_attribute("data-ride")


def card_state(page, ride_id: str) -> str | None:
    return page.evaluate("(id) => { const c = document.querySelector(`#ride-list [data-ride='${id}']`); "
                         "return c ? c.dataset.state : null; }", ride_id)


def seen(page, what: str, ride_id: str) -> list:
    return page.evaluate(f"(id) => window.__seen.{what}[id] || []", ride_id)


def tab_to(page, element_id: str, limit: int = 60) -> None:
    """Press Tab until the element with this id has the focus (at most ``limit`` times)."""
    for _ in range(limit):
        if page.evaluate("document.activeElement.id") == element_id:
            return
        page.keyboard.press("Tab")
    raise AssertionError(f"#{element_id} never got the focus with Tab")


def in_order(sequence: list, wanted: list) -> bool:
    it = iter(sequence)
    return all(any(x == w for x in it) for w in wanted)


def test_a_ride_through_the_page_from_request_to_arrival(web, tmp_path, dump_on_failure):
    page = web.page()
    assert page.get_by_role("button", name="Call a cart").is_enabled()
    choose(page, "Pickup", "club", "Clubhouse")
    drop = page.get_by_label("Drop-off", exact=True)  # by keyboard: type, arrow down to the first match, Enter
    drop.fill("tee 3")
    drop.press("ArrowDown")
    drop.press("Enter")
    assert drop.input_value() == "Tee 3"
    page.get_by_role("button", name="Call a cart").click()
    card, ride_id = ride_card(page)
    pickup = load_course("default").places["clubhouse"].cell
    pickup_xy = load_course("default").cell_to_xy(*pickup)
    shot = False
    deadline = time.monotonic() + 180
    while card_state(page, ride_id) != "completed":
        assert time.monotonic() < deadline, (seen(page, "states", ride_id), web.site.states(ride_id))
        if not shot and card_state(page, ride_id) == "to_pickup" and len(seen(page, "carts", ride_id)) >= 3:
            screenshot(page, tmp_path, "web-phone.png")
            shot = True
        time.sleep(0.1)
    states = seen(page, "states", ride_id)
    assert in_order(states, ["to_pickup", "boarding", "to_dropoff", "completed"]), states
    heads = seen(page, "headlines", ride_id)
    assert any(re.fullmatch(r"Cart \d+ is (on its way|arriving)", h) for h in heads), heads
    assert in_order(heads, ["Boarding", "To Tee 3", "Arrived at Tee 3"]), heads
    assert card.locator(".headline").inner_text() == "Arrived at Tee 3"
    assert not card.get_by_role("button", name="Cancel ride").is_visible()
    # the cart's marker moved on the map, toward the pickup while it came
    track = seen(page, "carts", ride_id)
    assert len(track) >= 5, track
    moved = max(math.dist(track[0], p) for p in track)
    assert moved > 30.0, track
    dists = [math.dist(p, pickup_xy) for p in track]
    assert min(dists) < 25.0 and min(dists) < dists[0] - 20.0, (dists, track, states, heads)
    etas = page.evaluate("window.__seen.etas")
    assert any(re.match(r"At Clubhouse in \d", e) for e in etas), etas[:10]
    assert web.site.states(ride_id)[-1] == "completed"
    assert shot and not page.errors, page.errors
    page.context.close()


def test_cancel_a_ride_that_another_browser_cannot_cancel(web, dump_on_failure):
    alice = web.page()
    choose(alice, "Pickup", "tee 7", "Tee 7")
    choose(alice, "Drop-off", "green 7", "Green 7")
    alice.get_by_role("button", name="Call a cart").click()
    card, ride_id = ride_card(alice)
    # another browser: sees nothing of it and cannot cancel it, even knowing its id
    bob = web.page()
    assert bob.locator("#ride-list .ride").count() == 0
    refused = bob.evaluate("(id) => fetch(`/api/rides/${id}/cancel`, {method: 'POST'})"
                           ".then(async r => [r.status, (await r.json()).error.code])", ride_id)
    assert refused == [404, "not_your_ride"]
    assert web.site.client.status(ride_id, operator=True).state not in ("cancelled",)  # judged on the ops key
    assert bob.locator("#ride-list .ride").count() == 0
    card.get_by_role("button", name="Cancel ride").click()
    wait_until(lambda: card_state(alice, ride_id) == "cancelled", 30, "the page to show the ride cancelled")
    assert card.locator(".headline").inner_text() == "Cancelled"
    assert web.site.client.status(ride_id, operator=True).state == "cancelled"
    # alice's secret never reached a browser
    assert "secret" not in json.dumps(alice.evaluate("fetch('/api/rides').then(r => r.json())"))
    alice.context.close()
    bob.context.close()


def test_a_mistyped_place_gets_the_dispatchers_suggestion(web, dump_on_failure):
    page = web.page(path="/?pickup=parking")  # a QR code on a sign fills in the pickup
    assert page.get_by_label("Pickup", exact=True).input_value() == "Parking"
    page.get_by_label("Pickup", exact=True).fill("clubhous")
    page.keyboard.press("Escape")
    choose(page, "Drop-off", "tee 2", "Tee 2")
    page.get_by_role("button", name="Call a cart").click()
    err = page.locator("#form-error")
    err.wait_for(state="visible", timeout=20_000)
    assert "That place is not on this course." in err.inner_text()
    assert "No place 'clubhous'" in err.inner_text()
    assert page.get_by_label("Pickup", exact=True).get_attribute("aria-invalid") == "true"
    err.get_by_role("button", name="Clubhouse").click()
    assert page.get_by_label("Pickup", exact=True).input_value() == "Clubhouse"
    assert err.is_hidden()
    assert page.locator("#ride-list .ride").count() == 0
    # (the dispatcher answers fleet status from a snapshot that may be a moment old)
    wait_until(lambda: web.site.client.fleet().counter("rejected_invalid_location") >= 1, 10,
               "the dispatcher to count the refusal")
    page.context.close()


def test_where_i_am_from_the_phones_position(web, dump_on_failure):
    course = load_course("default")
    row, col = course.places["tee-4"].cell
    lat, lon = course.cell_to_latlon(row, col)
    page = web.page(geolocation={"latitude": float(lat), "longitude": float(lon), "accuracy": 6},
                    permissions=["geolocation"])
    page.get_by_role("button", name="Where I am").click()
    pickup = page.get_by_label("Pickup", exact=True)
    wait_until(lambda: pickup.input_value().startswith("Where I am"), 20, "the pickup to be the phone's position")
    assert pickup.input_value() == "Where I am (near Tee 4)"
    choose(page, "Drop-off", "green 4", "Green 4")
    page.get_by_role("button", name="Call a cart").click()
    card, ride_id = ride_card(page)
    assert card.locator(".from").inner_text() == "your location"
    card.get_by_role("button", name="Cancel ride").click()
    wait_until(lambda: card_state(page, ride_id) == "cancelled", 30, "the geo ride to be cancelled")
    page.context.close()
    lat, lon = course.xy_to_latlon(-3000.0, 100.0)
    away = web.page(geolocation={"latitude": float(lat), "longitude": float(lon)}, permissions=["geolocation"])
    away.get_by_role("button", name="Where I am").click()
    hint = away.locator("#pickup-hint")
    wait_until(lambda: "outside the course" in hint.inner_text(), 20, "the outside-the-course message")
    assert away.get_by_label("Pickup", exact=True).input_value() == ""
    away.context.close()


def test_kiosk_mode_large_targets_own_place_and_reset_after_the_ride(web, tmp_path, dump_on_failure):
    page = web.page(viewport=KIOSK, path="/?kiosk=clubhouse&reset_s=2")
    assert page.get_by_label("Pickup", exact=True).input_value() == "Clubhouse"
    assert page.get_by_role("button", name="Where I am").is_hidden()
    tee1 = page.locator("#quick-list").get_by_role("button", name="Tee 1", exact=True)
    assert tee1.bounding_box()["height"] >= 60
    assert page.get_by_role("button", name="Call a cart").bounding_box()["height"] >= 60
    tee1.click()
    assert page.get_by_label("Drop-off", exact=True).input_value() == "Tee 1"
    screenshot(page, tmp_path, "web-kiosk.png")
    page.get_by_role("button", name="Call a cart").click()
    _card, ride_id = ride_card(page)
    wait_until(lambda: card_state(page, ride_id) not in ("requested", "queued"), 60, "a cart for the kiosk")
    page.locator("#carts-layer .cart").wait_for(timeout=20_000)  # its marker on the map
    screenshot(page, tmp_path, "web-kiosk-ride.png")
    wait_until(lambda: card_state(page, ride_id) in ("boarding", "to_dropoff", "completed"), 120,
               "the kiosk's rider to board")
    page.locator("#kiosk-reset").wait_for(state="visible", timeout=10_000)
    assert "starts over" in page.locator("#kiosk-reset").inner_text()
    page.locator("#ask").wait_for(state="visible", timeout=20_000)
    assert page.locator("#ride-list .ride").count() == 0
    assert page.get_by_label("Pickup", exact=True).input_value() == "Clubhouse"
    assert page.get_by_label("Drop-off", exact=True).input_value() == ""
    assert page.evaluate("fetch('/api/rides').then(r => r.json()).then(d => d.rides.length)") == 0
    wait_until(lambda: web.site.ended(ride_id), 120, "the kiosk's ride to end")
    assert web.site.states(ride_id)[-1] == "completed"  # the ride went on after the kiosk started over
    page.context.close()


def test_the_demos_riders_show_up_through_a_join_link(web, dump_on_failure):
    rider = WebRider(web.base)
    acc = rider.request(Location(place="tee-6"), Location(place="green-6"), request_id="demo-rider-1",
                        rider="Ito")
    # the demo's rider is named at the dispatcher (its Rides log and Carts table show the name)
    assert web.site.client.status(acc.ride_id, operator=True).rider == "Ito"
    page = web.page(path=rider.join_link().removeprefix(web.base))
    card, ride_id = ride_card(page)
    assert ride_id == acc.ride_id and card.locator(".from").inner_text() == "Tee 6"
    # the joined browser controls the ride too (if a cart was already at the pickup, the rider is boarding)
    if card_state(page, ride_id) in ("queued", "assigned", "to_pickup"):
        card.get_by_role("button", name="Cancel ride").click()
        wait_until(lambda: card_state(page, ride_id) == "cancelled", 30, "the joined ride to be cancelled")
    else:
        assert card_state(page, ride_id) in ("boarding", "to_dropoff", "completed")
    assert WebRider(web.base).rides() == []  # a browser without the link sees nothing of it
    page.context.close()


@pytest.mark.parametrize("viewport,path", [(PHONE, "/"), (KIOSK, "/?kiosk=clubhouse")], ids=["phone", "kiosk"])
def test_the_page_is_accessible_labels_contrast_keyboard(web, viewport, path, dump_on_failure):
    page = web.page(viewport=viewport, path=path)
    assert page.evaluate(A11Y) == []
    # by keyboard alone: Tab to the pickup, type, pick with the arrows, on to the drop-off, and ask
    page.keyboard.press("Tab")  # the skip link
    page.keyboard.press("Tab")
    focused = page.evaluate("document.activeElement.id")
    assert focused == "pickup", focused
    outline = page.evaluate("getComputedStyle(document.activeElement).outlineStyle")
    assert outline != "none", "the focused field shows no outline"
    page.keyboard.type("green 1")
    page.keyboard.press("ArrowDown")
    page.keyboard.press("Enter")
    assert page.get_by_label("Pickup", exact=True).input_value() == "Green 1"
    tab_to(page, "dropoff")
    page.keyboard.type("tee 2")
    page.keyboard.press("ArrowDown")
    page.keyboard.press("Enter")
    tab_to(page, "ask-button")
    page.keyboard.press("Enter")
    card, ride_id = ride_card(page)
    assert page.evaluate(A11Y) == []  # the ride's card too
    card.get_by_role("button", name="Cancel ride").focus()
    page.keyboard.press("Enter")
    wait_until(lambda: card_state(page, ride_id) == "cancelled", 30, "the ride cancelled by keyboard")
    page.context.close()


def test_site_unreachable_then_back_and_the_ride_goes_on(web, dump_on_failure):
    page = web.page()
    choose(page, "Pickup", "green 8", "Green 8")
    choose(page, "Drop-off", "tee 9", "Tee 9")
    page.get_by_role("button", name="Call a cart").click()
    _card, ride_id = ride_card(page)
    disp = next(p for p in web.procs.procs if p.name == "dispatcher" and p.alive())
    assert disp.stop() == 0
    banner = page.locator("#banner")
    banner.wait_for(state="visible", timeout=20_000)
    assert "cannot be reached" in banner.inner_text()
    assert page.locator("#site-status").inner_text() == "Cart system unreachable"
    assert page.evaluate("document.querySelector('#ask-button').disabled")  # no asking while the site is away
    web.site.dispatcher("dispatcher-2")  # the same journal and port
    page.locator("#site-status.pill-up").wait_for(timeout=60_000)
    assert banner.is_hidden()
    wait_until(lambda: card_state(page, ride_id) == "completed", 180, "the ride to complete after the restart")
    assert web.site.states(ride_id)[-1] == "completed"
    # fleet-web itself restarts: the page says it is offline, then comes back with the ride still its own
    assert web.web.stop() == 0
    page.locator("#site-status.pill-down").wait_for(timeout=20_000)
    assert page.locator("#site-status").inner_text() == "Offline"
    web.start_web()
    page.locator("#site-status.pill-up").wait_for(timeout=60_000)
    assert card_state(page, ride_id) == "completed"
    assert page.evaluate("fetch('/api/rides').then(r => r.json()).then(d => d.rides.map(r => r.ride_id))") == [ride_id]
    assert not page.errors, page.errors
    page.context.close()
