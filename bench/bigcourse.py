"""A generated 4000 x 4000 course for the planner benchmark (deterministic, built in memory, never saved).

The built-in 9-hole course (1000 x 720 cells at 1 m) is mirror-tiled: its 4-cell out-of-bounds strip is cut
off, the inside is reflected across each edge until the grid is ``size`` x ``size`` cells (about 4 x 5.6 copies
of the course; every seam is a mirror line, so cart paths, fairways and rough run on across it), and a new
4-cell out-of-bounds strip is drawn around the whole. The terrain is therefore as realistic as the default
course's (same classes, same costs, the same cart-path network, lakes and woods), just 22 times larger.
"""

from __future__ import annotations

import numpy as np

from planner import Course, load_course
from planner.generator import DEFAULT_TERRAINS, T

BORDER = 4


def make_big(size: int = 4000) -> Course:
    """The ``size`` x ``size`` mirror-tiled default course (see the module doc); about 0.1 s to build."""
    base = load_course("default")
    inner = base.terrain[BORDER:-BORDER, BORDER:-BORDER]
    rows, cols = inner.shape
    terrain = np.pad(inner, ((0, max(size - rows, 0)), (0, max(size - cols, 0))), mode="symmetric")[:size, :size]
    terrain = np.ascontiguousarray(terrain)
    terrain[:BORDER, :] = T["out_of_bounds"]
    terrain[-BORDER:, :] = T["out_of_bounds"]
    terrain[:, :BORDER] = T["out_of_bounds"]
    terrain[:, -BORDER:] = T["out_of_bounds"]
    return Course(
        name=f"generated-{size}x{size}",
        description=f"the default course mirror-tiled to {size} x {size} cells (bench/bigcourse.py; 1 cell = 1 m)",
        resolution_m=1.0,
        terrain=terrain,
        terrains=DEFAULT_TERRAINS,
        georef=base.georef,
        places={},
        source=f"bench.bigcourse:{size}",
    )
