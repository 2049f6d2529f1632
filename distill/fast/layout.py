"""The flat arrays the compiled kernels read: one robot's constants, the map, its path.

Every number comes from the reference objects (:class:`mpc_smg.control.safety.BrakingInvariant`,
:class:`distill.features.FeatureSpec`, :class:`distill.qp_spec.QpSpec`, the tolerances and the
liveness constants), read here at set-up, so the compiled code holds no constant of its own and
numba's disk cache can never keep a stale one.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from distill.features import GOAL_CAP_REACH, FeatureSpec
from distill.qp_spec import QpSpec
from mpc_smg.control.controllers.base import RobotSetup
from mpc_smg.control.safety import (
    FEASIBILITY_TOL,
    HARD_MARGIN,
    SAME_QP_TOL,
    SafetySpec,
    tolerances,
)
from mpc_smg.model.geometry import Capsules, merge_circle_chains
from mpc_smg.model.liveness import PARALLEL_TOLERANCE, QUEUE_COS, TIE_TOLERANCE
from mpc_smg.model.paths import Polyline

__all__ = ["CAP_COLUMNS", "PathArrays", "cap_array", "merged_map", "robot_params"]

# indices of the parameter vector (robot_params)
RADIUS, REACH, GOAL_REACH, DT, A_MAX, OMEGA_MAX, V_MAX = 0, 1, 2, 3, 4, 5, 6
STOPPED, FOLLOW_COS, SPEED_TOL, LENGTH_TOL = 7, 8, 9, 10
V_FLOOR, TIME_CAP, N_CAPSULES, N_ROBOTS = 11, 12, 13, 14
PARALLEL_TOL, TIE_TOL, FEAS_TOL, MARGIN, LIVENESS = 15, 16, 17, 18, 19
QUEUE, SAME_TOL, HARD = 20, 21, 22
GOAL_TOL, GOAL_SPEED = 23, 24
SIZE = 25
CAP_COLUMNS = 9
"""Columns of a capsule row (:func:`cap_array`)."""


def robot_params(setup: RobotSetup, features: FeatureSpec, qp: QpSpec, safety: SafetySpec
                 ) -> np.ndarray:
    """One robot's constants as the kernels index them."""
    prm = np.zeros(SIZE)
    lim = setup.limits
    prm[[RADIUS, REACH, GOAL_REACH, DT, A_MAX, OMEGA_MAX, V_MAX]] = (
        setup.radius, setup.radius + HARD_MARGIN, GOAL_CAP_REACH * setup.goal_tolerance.position,
        setup.dt, lim.a_max, lim.omega_max, lim.v_max)
    prm[[STOPPED, FOLLOW_COS, SPEED_TOL, LENGTH_TOL]] = (
        safety.stopped_speed, safety.follow_cos, tolerances.SPEED_TOL, tolerances.LENGTH_TOL)
    prm[[V_FLOOR, TIME_CAP, N_CAPSULES, N_ROBOTS]] = (
        features.v_floor, features.time_cap, features.n_capsules, features.n_robots)
    prm[[PARALLEL_TOL, TIE_TOL, FEAS_TOL, MARGIN, LIVENESS]] = (
        PARALLEL_TOLERANCE, TIE_TOLERANCE, FEASIBILITY_TOL, qp.liveness_margin,
        1.0 if qp.liveness else 0.0)
    prm[QUEUE], prm[SAME_TOL], prm[HARD] = QUEUE_COS, SAME_QP_TOL, HARD_MARGIN
    prm[GOAL_TOL], prm[GOAL_SPEED] = setup.goal_tolerance.position, setup.goal_tolerance.speed
    return prm


def cap_array(caps: Capsules) -> np.ndarray:
    """Rows ``(sx, sy, gx, gy, len2, length, r, ex, ey)``: :attr:`Capsules.segments` and the
    end points, as the kernels read a map."""
    out = np.zeros((len(caps), CAP_COLUMNS))
    for k, seg in enumerate(caps.segments):
        out[k, :7] = seg
    out[:, 7:9] = caps.end
    return out


@lru_cache(maxsize=32)
def _merged(start: bytes, end: bytes, radius: bytes) -> tuple[Capsules, np.ndarray]:
    caps = Capsules(np.frombuffer(start).reshape(-1, 2), np.frombuffer(end).reshape(-1, 2),
                    np.frombuffer(radius))
    merged = merge_circle_chains(caps)
    arr = cap_array(merged)
    arr.setflags(write=False)
    return merged, arr


def merged_map(caps: Capsules) -> tuple[Capsules, np.ndarray]:
    """The map after :func:`mpc_smg.model.geometry.merge_circle_chains` and its kernel array,
    computed once per map and process (a sweep runs the same map many times)."""
    return _merged(np.ascontiguousarray(caps.start, float).tobytes(),
                   np.ascontiguousarray(caps.end, float).tobytes(),
                   np.ascontiguousarray(caps.radius, float).tobytes())


class PathArrays:
    """A preferred path as the kernels read it: :class:`mpc_smg.model.paths.Polyline`'s own
    arrays (vertices, segments, their lengths, the arc-length table)."""

    def __init__(self, path: np.ndarray) -> None:
        line = Polyline(path)
        self.points = np.ascontiguousarray(line.path)
        self.seg = np.ascontiguousarray(line._seg)
        self.seg_len = np.ascontiguousarray(line._seg_len)
        self.cum = np.ascontiguousarray(line.cum)
        self.length = line.length
        if not math.isfinite(self.length):
            raise ValueError("preferred path: not finite")
