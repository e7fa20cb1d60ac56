"""The operator's restrictions on where carts may drive: cart-path-only and closed areas.

Cart-path-only (a wet course) keeps a cart's centre off the turf a cart may otherwise cross (``TURF``: fairway
and rough): its wheels stay on the path, its body may overhang the path's edge by up to its half-width. A closed
area (a polygon in course metres, planner.zones) is made impassable ground, which the planning grid inflates by
the cart's footprint and margin like any obstacle: no part of a cart enters it.

:func:`restrictions` gives both as the ``cost`` and ``block`` arguments of
:class:`planner.footprint.PlanningGrid`. Restrictions only ever remove cells, so every distance on the
restricted grid is at least the unrestricted one: heuristics and lower bounds computed on the course's own grid
(landmarks) stay admissible.
"""

from __future__ import annotations

import numpy as np

from .zones import polygon_cells

TURF = ("fairway", "rough")  # terrain classes closed by cart-path-only


def turf_mask(course) -> np.ndarray:
    """Boolean (rows, cols) mask of the course's cells of a TURF terrain class."""
    ids = [t.id for t in course.terrains if t.name in TURF]
    return np.isin(course.terrain, ids)


def restrictions(course, cart_path_only: bool = False, closed: tuple = ()
                 ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(cost, block) for a PlanningGrid: the course's terrain costs with the closed areas impassable (None when
    there are none), and the cells closed to a cart's centre by cart-path-only (None when it is off).
    ``closed``: polygons ((M, 2) arrays, course metres) of closed areas."""
    cost = None
    if closed:
        cost = np.array(course.cost, dtype=np.float64, copy=True)
        for poly in closed:
            cost[polygon_cells(course, np.asarray(poly, dtype=float))] = np.inf
    return cost, (turf_mask(course) if cart_path_only else None)
