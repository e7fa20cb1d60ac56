"""fleet-course check's findings on small courses built here, and on the built-in ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import Course, GeoReference, Place, Terrain, load_course
from planner.check import check_course

INF = math.inf
TERRAINS = (Terrain(0, "rough", (100, 140, 40), 3.0), Terrain(1, "cart_path", (160, 160, 160), 1.0),
            Terrain(2, "building", (170, 40, 40), INF), Terrain(3, "trees", (20, 80, 20), INF))


def course(grid, places) -> Course:
    return Course(name="t", resolution_m=1.0, terrain=grid, terrains=TERRAINS, georef=GeoReference(46.5, 6.6),
                  places={n: Place(n, cell, kind) for n, (cell, kind) in places.items()}, source="test")


def base(rows=40, cols=100):
    g = np.zeros((rows, cols), dtype=np.uint8)
    g[19:22, 5:95] = 1  # a 3 m path
    return g


PLACES = {"clubhouse": ((20, 10), "clubhouse"), "tee-1": ((20, 85), "tee"), "charger-1": ((20, 15), "charger")}


def test_a_sound_course_has_no_problems():
    rep = check_course(course(base(), PLACES))
    assert not rep.problems and not rep.unreachable and not rep.narrow, rep.text()
    assert rep.chargers == ["charger-1"] and rep.components == 1
    assert rep.network_m2 == 270.0 and rep.drivable_m2 > 0
    assert "no problems" in rep.text()


def test_a_place_behind_a_wall_is_unreachable_and_the_gap_is_named():
    g = base()
    g[:, 50:52] = 2  # a building wall across the whole course
    rep = check_course(course(g, PLACES))
    assert set(rep.unreachable) == {"tee-1"}
    gap = rep.unreachable["tee-1"]
    assert gap.blocked_by[0] == "building" and 2.0 <= gap.width_m <= 5.0
    assert 49 <= gap.near[0] <= 55 and 45 <= gap.far[0] <= 50  # either side of the wall (x = 50-52 m)
    assert gap.snapped_m > 20  # the dispatcher would have stopped on the near side of the wall
    assert any(f.level == "problem" and "tee-1" in f.text for f in rep.findings)


def test_a_path_squeezed_between_obstacles_is_a_narrow_passage():
    g = np.full((40, 100), 3, dtype=np.uint8)  # woods everywhere
    g[18:23, 5:95] = 1  # a 5 m path through them
    g[18:20, 48:53] = 3  # trees close it to 3 cells...
    g[21:23, 48:53] = 3  # ...then 1
    g[20, 48:53] = 1
    rep = check_course(course(g, PLACES))
    assert len(rep.narrow) == 1, rep.text()
    nar = rep.narrow[0]
    assert 47 <= nar.xy[0] <= 54 and nar.free_width_m < nar.need_m and not nar.passable_around
    assert "tee-1" in rep.unreachable and rep.problems


def test_a_narrow_stretch_with_rough_beside_it_can_be_driven_round():
    g = base()
    g[17:19, 48:53] = 3  # trees on one side of the path only...
    g[19:21, 50] = 2  # ...and a post in it
    rep = check_course(course(g, PLACES))
    assert not rep.unreachable
    assert all(n.passable_around for n in rep.narrow)


def test_no_charger_and_no_clubhouse_are_reported():
    rep = check_course(course(base(), {"tee-1": ((20, 85), "tee"), "tee-2": ((20, 20), "tee")}))
    topics = {(f.level, f.topic) for f in rep.findings}
    assert ("problem", "chargers") in topics and ("warning", "places") in topics
    assert rep.reference == "the largest drivable area"


@pytest.mark.parametrize("name", ["default", "crescent-hill"])
def test_the_builtin_cart_courses_pass(name):
    rep = check_course(load_course(name))
    assert not rep.problems, rep.text()
    assert len(rep.chargers) == 4
