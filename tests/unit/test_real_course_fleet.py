"""The dispatcher's rules on the real course (crescent-hill, imported from OpenStreetMap), in one process: head-on
meetings on its single cart path, pull-offs after a drop-off, and charging at the chargers the importer placed."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from dispatcher.core import Config
from planner import load_course
from planner.traffic import min_separation, separation_m, violations

from .fleet_sim import Fleet

# Carts meeting head-on on the cart path: each pair drives the same stretch in opposite directions at once.
MEETINGS = [("c1", "green-1", "tee-2"), ("c2", "tee-2", "green-1"), ("c3", "green-8", "tee-9"),
            ("c4", "tee-9", "green-8"), ("c5", "clubhouse", "tee-3"), ("c6", "tee-3", "clubhouse")]


@pytest.fixture(scope="module")
def course():
    return load_course("crescent-hill")


@pytest.fixture(scope="module")
def meeting_run(course):
    cfg = Config(site="test", speedup=2.0, settle_s=0.0, boarding_s=10.0, alighting_s=5.0)
    fleet = Fleet({cid: start for cid, start, _ in MEETINGS}, speedup=2.0, on_course=course, cfg=cfg)
    fleet.record = True
    rides = [fleet.request(a, b, f"m-{cid}").ride_id for cid, a, b in MEETINGS]
    assert fleet.run_until(lambda: fleet.done(*rides), max_s=900, dt=0.05)
    # A ride ends at the drop-off; the pull-off after it is the rest of the same order.
    assert fleet.run_until(lambda: all(c.executor.mode == "idle" for c in fleet.carts.values()), max_s=300, dt=0.05)
    return fleet, rides


def test_carts_meeting_on_the_single_path_complete_and_keep_apart(meeting_run):
    fleet, rides = meeting_run
    assert all(fleet.states(r)[-1] == "completed" for r in rides), {r: fleet.states(r) for r in rides}
    tracks = fleet.track_arrays()
    bad = violations(tracks, separation_m(), dt=0.1)
    assert not bad, f"closest {min(d for d, _ in min_separation(tracks).values()):.2f} m: {bad}"
    c = fleet.core.counters
    assert c.get("traffic_holds", 0) + c.get("traffic_detours", 0) + c.get("traffic_make_way", 0) >= 1


def test_after_a_drop_off_carts_pull_off_the_path(meeting_run, course):
    fleet, _rides = meeting_run
    cheap = course.cost <= 1.25
    off_path = ndimage.distance_transform_edt(~cheap, sampling=course.resolution_m)
    parked = []
    for cid, _a, _b in MEETINGS:
        order = next(o for c, o in reversed(fleet.orders_sent) if c == cid)
        assert order.stops[-1].action == "park", (cid, [s.action for s in order.stops])
        v = fleet.carts[cid].vehicle
        r, c = course.xy_to_cell(v.x, v.y)
        parked.append(off_path[r, c])
    assert min(parked) >= separation_m(), parked  # out of the way of carts on the path


def test_a_low_cart_charges_at_a_charger_the_importer_placed(course):
    chargers = {p.name: p for p in course.places_of_kind("charger")}
    assert len(chargers) == 4 and all("placed by the importer" in p.note for p in chargers.values())
    fleet = Fleet({"low": "tee-4", "ok": "clubhouse"}, on_course=course, battery={"low": 0.15})
    fleet.step(0.2)
    order = next(o for c, o in fleet.orders_sent if c == "low")
    assert order.stops[-1].action == "charge"
    assert fleet.run_until(lambda: fleet.carts["low"].executor.mode == "charging", max_s=300)
    v = fleet.carts["low"].vehicle
    here = np.array([v.x, v.y])
    nearest = min(np.hypot(*(here - np.array(course.cell_to_xy(*p.cell)))) for p in chargers.values())
    assert nearest < 3.0
