"""The backup safety filter of the experts: the per-step QP with the HOCBF rows of every static
capsule and every other robot (constant-velocity prediction), no liveness row, and the braking
invariant's box, as close as possible to a nominal input (the rest of the last accepted plan,
or braking). The expert's shield (:mod:`mpc_smg.control.controllers.mpc_cbf`) accepts its answer
only if the braking invariant holds after it."""

from __future__ import annotations

import numpy as np

from mpc_smg.control.safety.qp import StepQp, step_qp
from mpc_smg.control.safety.rows import hocbf_rows
from mpc_smg.model.barriers import obstacle_barrier_terms
from mpc_smg.model.geometry import Capsules

__all__ = ["filter_qp"]


def filter_qp(state: np.ndarray, radius: float, caps: Capsules, others: np.ndarray,
              u_nominal: np.ndarray, p1: float, p2: float,
              bounds: tuple[np.ndarray, np.ndarray]) -> StepQp:
    """The filter's QP for one robot and step (``others``: rows ``(x, y, theta, v, r)``)."""
    t = obstacle_barrier_terms(state, radius, caps, others)
    G, h = hocbf_rows(t.b, t.lf, t.lf2, t.lglf, p1, p2)
    return step_qp(u_nominal, G, h, *bounds)
