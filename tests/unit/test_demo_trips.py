"""The demo's rides are made from the places a course has (tee-1..tee-9 and a halfway hut are not assumed)."""

from __future__ import annotations

import random

from dispatcher.demo import DEFAULT_PLACES, course_trips, ride_stream, start_places
from planner import load_course


def test_the_default_course_keeps_its_stream():
    trips, weights = course_trips(load_course("default").places)
    assert set(DEFAULT_PLACES) == set(load_course("default").places)
    assert trips[:6] == [("clubhouse", "tee-1"), ("parking", "clubhouse"), ("green-4", "halfway-hut"),
                         ("halfway-hut", "tee-5"), ("green-9", "clubhouse"), ("clubhouse", "halfway-hut")]
    assert [(f"green-{k}", f"tee-{k + 1}") for k in range(1, 9)] == trips[6:14]
    assert trips[14:] == [("tee-3", "green-3"), ("tee-6", "green-6"), ("tee-8", "green-8")]
    assert weights == [4, 1, 2, 2, 3, 1] + [3] * 8 + [1, 1, 1]


def test_a_real_course_gets_trips_between_the_places_it_has():
    course = load_course("crescent-hill")
    trips, _ = course_trips(course.places)
    used = {p for t in trips for p in t}
    assert used <= set(course.places)
    assert ("clubhouse", "tee-1") in trips and ("green-9", "clubhouse") in trips
    assert ("green-1", "tee-2") in trips and ("green-5", "tee-6") not in trips  # no tee-6 on this course
    assert ("tee-5", "green-5") in trips  # hole 5 is cut off from the green-to-tee chain, so it is played alone
    rides = ride_stream(random.Random(3), 50, course.places)
    assert len(rides) == 50 and all(a != b for a, b in rides)
    starts = start_places(course.places)
    assert starts[0] == "clubhouse" and "halfway-hut" not in starts and len(starts) == len(course.places)


def test_a_course_without_holes_rides_between_its_places():
    trips, weights = course_trips(["a", "b", "c"])
    assert trips == [("a", "b"), ("b", "c"), ("c", "a")] and weights == [1, 1, 1]
