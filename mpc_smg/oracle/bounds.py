"""The solo 1-D time bound: no plan of any robot, alone or not, can arrive sooner.

Along the straight line to its goal a robot's progress after ``T`` steps of forward Euler is at
most ``dt * sum_{k<T} v_k``; the fastest admissible speed sequence that may still end at
``v_T <= v_stop`` is the pointwise minimum of three envelopes,

    v_k = min(v_max, v_0 + k a_max dt, v_stop + (T - k) a_max dt),

(each a valid upper bound, and their minimum changes by at most ``a_max dt`` per step, so it is
itself admissible). The bound is the smallest ``T`` whose best progress covers the distance to
the edge of the goal tolerance and for which ``v_0`` can be braked to ``v_stop`` in time. Turning
never helps: the projection of a step on the line is at most its length.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["max_progress", "min_steps_1d"]


def max_progress(n_steps: int, v0: float, dt: float, v_max: float, a_max: float,
                 v_stop: float) -> float:
    """Largest distance (m) covered in ``n_steps`` steps ending at a speed ``<= v_stop``."""
    k = np.arange(n_steps)
    dv = a_max * dt
    v = np.minimum(np.minimum(v_max, v0 + k * dv), v_stop + (n_steps - k) * dv)
    return float(dt * np.sum(np.maximum(v, 0.0)))


def min_steps_1d(distance: float, v0: float, dt: float, v_max: float, a_max: float,
                 v_stop: float, reach: float, max_steps: int) -> int | None:
    """Smallest step count to come within ``reach`` (m) of a goal ``distance`` away along a line
    at a speed ``<= v_stop``; None if more than ``max_steps`` are needed."""
    need = distance - reach
    brake = max(0, math.ceil((v0 - v_stop) / (a_max * dt) - 1e-12))
    for n in range(brake, max_steps + 1):
        if max_progress(n, v0, dt, v_max, a_max, v_stop) >= need:
            return n
    return None
