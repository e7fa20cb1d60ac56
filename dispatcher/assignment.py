"""Which cart takes which ride: minimum total travel time over all waiting rides at once.

Rides waiting together are matched to free carts by ``scipy.optimize.linear_sum_assignment`` on a matrix of
travel times (seconds, from one distance field per pickup), not greedily one by one. Two adjustments keep it
fair: a tiny bias makes the older ride win between equal costs, and a ride that has waited longer than
``starve_after_s`` is served before any younger ride (its cost drops by a large constant).
"""

from __future__ import annotations

import numpy as np

UNREACHABLE = 1.0e9
PRIORITY_BONUS = 1.0e6


def match(times: np.ndarray, ages_s: np.ndarray, starve_after_s: float = 600.0,
          priority: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Optimal (ride index, cart index) pairs for a (rides x carts) matrix of travel times in seconds.

    ``ages_s`` is how long each ride has waited; ``priority`` marks rides served first (a rescue). Rides a cart
    cannot reach (inf) are never matched to it. Returns pairs sorted by ride index.
    """
    times = np.asarray(times, dtype=float)
    if times.size == 0:
        return []
    _n_rides, _n_carts = times.shape
    ages = np.asarray(ages_s, dtype=float)
    cost = np.where(np.isfinite(times), times, UNREACHABLE)
    # Equal costs: the older ride first. The bias is far below a second, so it never outweighs real time.
    rank = np.argsort(np.argsort(-ages, kind="stable"), kind="stable")  # 0 = oldest
    cost = cost + 1e-6 * rank[:, None]
    starving = ages > starve_after_s
    if priority is not None:
        starving = starving | np.asarray(priority, dtype=bool)
    cost = cost - PRIORITY_BONUS * starving[:, None] * np.isfinite(times)
    if min(cost.shape) == 1:  # one ride (the usual round: a request just came) or one cart: the cheapest pair,
        # the first of equals, as linear_sum_assignment picks it, without scipy's import (0.2 s at start-up)
        best = int(np.argmin(cost))
        rows, cols = np.array([best // cost.shape[1]]), np.array([best % cost.shape[1]])
    else:
        from scipy.optimize import linear_sum_assignment  # (imported on first use: it costs a start-up 0.2 s)

        rows, cols = linear_sum_assignment(cost)
    return sorted((int(r), int(c)) for r, c in zip(rows, cols, strict=True) if np.isfinite(times[r, c]))
