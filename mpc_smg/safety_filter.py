"""The backup safety filter: the one-step CBF-QP of :mod:`mpc_smg.cbf_qp` with no liveness row.

Used when an expert's NLP fails. It keeps every HOCBF row (static capsules and the other robots at
constant velocity), the actuator box and the one-step speed bounds, and stays as close as
possible to a nominal input (the shifted previous plan, or braking). A continuous-time CBF
applied over a 0.2 s step can still cut a corner, so its answer is accepted only if the state it
leads to keeps its braking line clear of every wall (:func:`braking_line_clear`), the invariant
that makes the last resort, braking along the heading, safe from walls.
"""

from __future__ import annotations

import numpy as np

from mpc_smg.barriers import obstacle_barrier_terms
from mpc_smg.cbf_qp import build_cbf_qp, control_bounds, solve_cbf_qp
from mpc_smg.dynamics import braking_distance, euler_step
from mpc_smg.geometry import Capsules, point_distances
from mpc_smg.scenario import Limits

__all__ = ["FILTER_QP_SOLVER", "braking_line_clear", "safety_filter"]

FILTER_QP_SOLVER = "daqp"
"""Exact dual active-set solver; fastest and most accurate on this 2-variable QP."""


def safety_filter(state: np.ndarray, radius: float, caps: Capsules, others: np.ndarray,
                  u_nominal: np.ndarray, limits: Limits, dt: float, p1: float, p2: float,
                  solver: str = FILTER_QP_SOLVER) -> np.ndarray | None:
    """The safe input closest to ``u_nominal``, or ``None`` if the QP has no solution."""
    terms = obstacle_barrier_terms(state, radius, caps, others)
    problem = build_cbf_qp(u_nominal, terms, p1, p2, control_bounds(float(state[3]), dt, limits))
    u = solve_cbf_qp(problem, solver)
    if u is None or not braking_line_clear(euler_step(state, u, dt), radius, caps, dt, limits):
        return None
    return u


def braking_line_clear(state: np.ndarray, radius: float, caps: Capsules, dt: float,
                       limits: Limits, samples: int = 8) -> bool:
    """Whether braking along the heading from ``state`` stays clear of every static capsule."""
    if not len(caps):
        return True
    reach = braking_distance(max(float(state[3]), 0.0), dt, limits.a_max)
    heading = np.array([np.cos(state[2]), np.sin(state[2])])
    line = state[:2] + np.linspace(0.0, reach, samples)[:, None] * heading
    return bool(np.all(point_distances(line, caps) >= radius))
