"""The backup safety filter: the one-step CBF-QP of :mod:`mpc_smg.cbf_qp` with no liveness row.

Used when an expert's NLP fails. It keeps every HOCBF row (static capsules and the other robots at
constant velocity), the actuator box and the one-step speed bounds, and stays as close as
possible to a nominal input (the shifted previous plan, or braking).
"""

from __future__ import annotations

import numpy as np

from mpc_smg.barriers import obstacle_barrier_terms
from mpc_smg.cbf_qp import build_cbf_qp, control_bounds, solve_cbf_qp
from mpc_smg.geometry import Capsules
from mpc_smg.scenario import Limits

__all__ = ["FILTER_QP_SOLVER", "safety_filter"]

FILTER_QP_SOLVER = "daqp"
"""Exact dual active-set solver; fastest and most accurate on this 2-variable QP."""


def safety_filter(state: np.ndarray, radius: float, caps: Capsules, others: np.ndarray,
                  u_nominal: np.ndarray, limits: Limits, dt: float, p1: float, p2: float,
                  solver: str = FILTER_QP_SOLVER) -> np.ndarray | None:
    """The safe input closest to ``u_nominal``, or ``None`` if the QP has no solution."""
    terms = obstacle_barrier_terms(state, radius, caps, others)
    problem = build_cbf_qp(u_nominal, terms, p1, p2, control_bounds(float(state[3]), dt, limits))
    return solve_cbf_qp(problem, solver)
