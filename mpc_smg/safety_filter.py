"""The backup safety filter: a one-step CBF-QP over ``u = (omega, a)``.

Used when an expert's NLP fails. It keeps every HOCBF row of :mod:`mpc_smg.barriers` (static
capsules and the other robots at constant velocity), the actuator box and the one-step speed
bounds ``0 <= v + dt a <= v_max``, and stays as close as possible to a nominal input:

    min ||u - u_nom||^2   s.t.   G u <= h,   lb <= u <= ub.
"""

from __future__ import annotations

import warnings

import numpy as np
import qpsolvers

from mpc_smg.barriers import hocbf_rows, obstacle_barrier_terms
from mpc_smg.geometry import Capsules
from mpc_smg.scenario import Limits

__all__ = ["FILTER_QP_SOLVER", "control_bounds", "safety_filter"]

FILTER_QP_SOLVER = "daqp"
"""Exact dual active-set solver; fastest and most accurate on this 2-variable QP."""


def control_bounds(v: float, dt: float, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    """Box on ``(omega, a)`` that also keeps the next speed within ``[0, v_max]``."""
    a_lo = max(-limits.a_max, -v / dt)
    a_hi = min(limits.a_max, (limits.v_max - v) / dt)
    a_hi = max(a_hi, a_lo)
    return (np.array([-limits.omega_max, a_lo]), np.array([limits.omega_max, a_hi]))


def safety_filter(state: np.ndarray, radius: float, caps: Capsules, others: np.ndarray,
                  u_nominal: np.ndarray, limits: Limits, dt: float, p1: float, p2: float,
                  solver: str = FILTER_QP_SOLVER) -> np.ndarray | None:
    """The safe input closest to ``u_nominal``, or ``None`` if the QP has no solution."""
    terms = obstacle_barrier_terms(state, radius, caps, others)
    G, h = hocbf_rows(terms, p1, p2)
    lb, ub = control_bounds(float(state[3]), dt, limits)
    u_nom = np.clip(np.nan_to_num(np.asarray(u_nominal, float)), lb, ub)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        u = qpsolvers.solve_qp(np.eye(2), -u_nom, G if len(h) else None,
                               h if len(h) else None, lb=lb, ub=ub, solver=solver)
    if u is None or not np.all(np.isfinite(u)):
        return None
    if len(h) and np.max(G @ u - h) > 1e-6 * (1.0 + np.max(np.abs(h))):
        return None
    return np.clip(u, lb, ub)
