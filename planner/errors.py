"""The planner's exception tree.

Everything the planner raises on bad input derives from :class:`PlannerError`. Callers that only care about
"could not plan this" catch :class:`PlanningError`; callers loading maps catch :class:`CourseError`.
"""

from __future__ import annotations


class PlannerError(Exception):
    """Base of every error raised by the planner package."""


class CourseError(PlannerError):
    """A course file or course definition is invalid. The message names the file and what is wrong."""


class UnknownPlaceError(CourseError, KeyError):
    """A place name that the course does not define. ``suggestions`` holds the nearest valid names."""

    def __init__(self, name: str, course: str, suggestions: list[str], places: str = ""):
        self.name = name
        self.course = course
        self.suggestions = suggestions
        hint = f"; did you mean {', '.join(suggestions)}?" if suggestions else ""
        known = f" (places: {places})" if places and not suggestions else ""
        super().__init__(f"course {course!r} has no place {name!r}{hint}{known}")

    def __str__(self) -> str:  # KeyError would otherwise quote the message
        return self.args[0]


class PlanningError(PlannerError):
    """No path could be planned. Subclasses say why; messages name the cell (row, col)."""


class OutsideGridError(PlanningError):
    """A start, goal or split point lies outside the grid."""


class ImpassableError(PlanningError):
    """A start or goal lies on an impassable cell."""


class NoPathError(PlanningError):
    """Start and goal are both passable but no path joins them."""


class CostGridError(PlanningError):
    """The cost array itself is unusable (wrong shape, NaN or negative costs)."""


class OsmImportError(CourseError):
    """An OpenStreetMap extract that cannot be turned into a usable course (unreadable, no course area, nowhere
    a cart fits). Problems that leave the course usable are listed in the import report instead."""
