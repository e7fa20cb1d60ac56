"""fairway planner: course maps and path search (pure library: numpy in, paths out; no zenoh, no rerun)."""
from .course import Course, Place, Terrain, load_course, save_course
from .errors import (
    CostGridError,
    CourseError,
    ImpassableError,
    NoPathError,
    OutsideGridError,
    PlannerError,
    PlanningError,
    UnknownPlaceError,
)
from .footprint import PlanningGrid, inflate
from .geo import GeoReference
from .grid import CostGrid
from .search import Path, astar, costs_to, distance_field, path_cost
from .segmented import segmented_astar
from .smoothing import shortcut, to_waypoints

__all__ = [
    "CostGrid",
    "CostGridError",
    "Course",
    "CourseError",
    "GeoReference",
    "ImpassableError",
    "NoPathError",
    "OutsideGridError",
    "Path",
    "Place",
    "PlannerError",
    "PlanningError",
    "PlanningGrid",
    "Terrain",
    "UnknownPlaceError",
    "astar",
    "costs_to",
    "distance_field",
    "inflate",
    "load_course",
    "path_cost",
    "save_course",
    "segmented_astar",
    "shortcut",
    "to_waypoints",
]
