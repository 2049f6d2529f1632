r"""Liveness terms: who goes first at a conflict, and the barrier that keeps that order.

Geometry (the paper's Section 4.2, with DESIGN.md's errata). For robots ``i`` and ``j`` with unit
headings ``h_i, h_j`` and ``e = (p_j - p_i) / |p_j - p_i|``, the *critical points* are
``p_i* = p_i + r_i e`` and ``p_j* = p_j - r_j e``. The *conflict point* ``c`` solves
``p_i* + d_i h_i = p_j* + d_j h_j``; the heading rays conflict when ``d_i > 0`` and ``d_j > 0``.
The time to the conflict point is ``t = d / v`` (the paper prints ``v / d``).

Barrier. With ``b = delta (t_j - t_i)`` (``delta = +1`` for the robot that goes first, ``-1`` for
the one that yields) and the motion along the heading ray, ``d d_i / dt = -v_i``, so

.. math::

    \dot t_i = \frac{\dot d_i v_i - d_i a_i}{v_i^2} = -1 - \frac{d_i a_i}{v_i^2},
    \qquad \dot t_j = -1 \;\text{(constant-velocity prediction)},

    L_f b = 0, \qquad L_g b = [\,0,\; \delta\, d_i / v_i^2\,].

Only the acceleration enters: the heading is never pushed by this row. It is singular as
``v_i -> 0``; :func:`liveness_terms` floors the speed at ``v_floor`` (documented guard).

Order. Both robots must reach the same decision from what each observes, with no message. They
see the same two states, so :func:`decide_order` sorts the pair canonically and computes both
arrival times with identical floating-point operations; the earlier arrival goes first and an
exact tie (within ``TIE_TOLERANCE``) goes to the robot with the larger ``y``, then the larger
``x``.

Queues. Two robots driving the same way, one behind the other, have nearly parallel headings;
unless they are exactly parallel their rays still cross somewhere ahead, and the pair would get
a "conflict" whose order is decided by arrival times at a meaningless point. With
``skip_queues=True`` a pair is no conflict when either robot is *in the other's lane ahead*:
its centre lies within ``r_i + r_j`` of the other's heading ray, ahead of the other and before
the other's conflict point (:func:`queued`). Who is in front of whom is then settled by the
collision-avoidance rows, not by an ordering. Symmetric in the pair, so both robots still agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PARALLEL_TOLERANCE",
    "TIE_TOLERANCE",
    "Conflict",
    "LivenessTerms",
    "decide_order",
    "liveness_terms",
    "liveness_value",
    "queued",
    "ray_conflict",
]

PARALLEL_TOLERANCE = 1e-6
"""|sin| of the angle between headings below which the rays count as parallel (no conflict)."""
TIE_TOLERANCE = 1e-6
"""s; arrival times closer than this are a tie, broken by the fixed convention."""


@dataclass(frozen=True)
class Conflict:
    """A conflict between the ego robot and one other robot, from the ego's point of view."""

    point: np.ndarray
    """(2,) conflict point of the two heading rays, m."""
    d_ego: float
    """m from the ego's critical point to the conflict point along its heading."""
    d_other: float
    t_ego: float
    """s to the conflict point at the current speed (floored at ``v_floor``)."""
    t_other: float
    ego_first: bool
    """The ego arrives first (or wins the tie) and does not yield."""


def _heading(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def _geometry(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """Conflict point and ray distances of robots ``a`` and ``b`` (rows ``x, y, theta, v, r``)."""
    dp = b[:2] - a[:2]
    dist = math.hypot(dp[0], dp[1])
    if dist <= 0.0:
        return None
    e = dp / dist
    crit_a = a[:2] + a[4] * e
    crit_b = b[:2] - b[4] * e
    ha, hb = _heading(a[2]), _heading(b[2])
    det = hb[0] * ha[1] - hb[1] * ha[0]  # ha x hb, up to sign
    if abs(det) < PARALLEL_TOLERANCE:
        return None  # parallel (or anti-parallel) rays: no single conflict point
    rhs = crit_b - crit_a
    # crit_a + s ha = crit_b + u hb  ->  [ha, -hb] [s, u]^T = rhs
    s = (rhs[1] * hb[0] - rhs[0] * hb[1]) / det
    u = (ha[0] * rhs[1] - ha[1] * rhs[0]) / det
    if s <= 0.0 or u <= 0.0:
        return None
    return crit_a + s * ha, float(s), float(u)


def _canonical(a: np.ndarray, b: np.ndarray) -> bool:
    """True if ``a`` sorts before ``b`` (lexicographically on x, y, theta, v, r)."""
    return tuple(a.tolist()) <= tuple(b.tolist())


def _in_lane_ahead(a: np.ndarray, b: np.ndarray, reach: float) -> bool:
    """Whether ``b``'s centre lies in ``a``'s lane (within ``r_a + r_b`` of its heading ray),
    ahead of ``a`` and less than ``reach`` m along the ray."""
    ha = _heading(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    along = dx * ha[0] + dy * ha[1]
    return 0.0 < along < reach and abs(dy * ha[0] - dx * ha[1]) < a[4] + b[4]


def queued(a: np.ndarray, b: np.ndarray, d_a: float, d_b: float) -> bool:
    """Whether one robot of the pair drives in the other's lane ahead of it, before the
    other's conflict point (``d_a``, ``d_b``: ray distances from the critical points)."""
    return _in_lane_ahead(a, b, d_a + a[4]) or _in_lane_ahead(b, a, d_b + b[4])


def decide_order(ego: np.ndarray, other: np.ndarray, v_floor: float,
                 skip_queues: bool = False) -> Conflict | None:
    """The ego's conflict with ``other`` (both rows ``x, y, theta, v, r``), or ``None``.

    ``skip_queues``: a pair in which one robot drives in the other's lane ahead of it is no
    conflict (:func:`queued`; see the module docstring).
    """
    ego = np.asarray(ego, dtype=float)
    other = np.asarray(other, dtype=float)
    ego_is_a = _canonical(ego, other)
    a, b = (ego, other) if ego_is_a else (other, ego)
    geo = _geometry(a, b)
    if geo is None:
        return None
    point, d_a, d_b = geo
    if skip_queues and queued(a, b, d_a, d_b):
        return None
    t_a = d_a / max(float(a[3]), v_floor)
    t_b = d_b / max(float(b[3]), v_floor)
    tie = abs(t_a - t_b) <= TIE_TOLERANCE
    a_first = (a[1], a[0]) > (b[1], b[0]) if tie else t_a < t_b
    if ego_is_a:
        return Conflict(point, d_a, d_b, t_a, t_b, bool(a_first))
    return Conflict(point, d_b, d_a, t_b, t_a, not a_first)


def ray_conflict(ego: np.ndarray, other: np.ndarray) -> bool:
    """Whether the two heading rays (from the critical points) intersect ahead of both."""
    return _geometry(np.asarray(ego, float), np.asarray(other, float)) is not None


@dataclass(frozen=True)
class LivenessTerms:
    """``b = delta (t_j - t_i)`` and its Lie derivatives for the QP row
    ``-L_g b . u <= L_f b + p b`` (relative degree one in the acceleration)."""

    b: float
    lf: float
    lg: np.ndarray
    """(2,) against ``u = (omega, a)``; the omega entry is always 0."""
    delta: float


def liveness_terms(conflict: Conflict, v_ego: float, v_floor: float) -> LivenessTerms:
    """Terms of the time-to-conflict barrier, with the ``v -> 0`` singularity guarded."""
    delta = 1.0 if conflict.ego_first else -1.0
    v = max(float(v_ego), v_floor)
    b = delta * (conflict.t_other - conflict.t_ego)
    lg = np.array([0.0, delta * conflict.d_ego / v**2])
    return LivenessTerms(b=b, lf=0.0, lg=lg, delta=delta)


def liveness_value(ego: np.ndarray, other: np.ndarray) -> float:
    """Chandra et al.'s liveness ``l = pi - arccos(dp . dv / (|dp| |dv|))`` in [0, pi].

    ``dp = p_j - p_i``, ``dv = v_j h_j - v_i h_i``. Small ``l``: the robots close in head-on.
    With no relative motion (``|dv| = 0``) the pair is not closing in: ``l = pi``.
    """
    dp = np.asarray(other[:2], float) - np.asarray(ego[:2], float)
    dv = other[3] * _heading(other[2]) - ego[3] * _heading(ego[2])
    norm = float(np.linalg.norm(dp) * np.linalg.norm(dv))
    if norm <= 1e-12:
        return math.pi
    cos = float(np.clip(np.dot(dp, dv) / norm, -1.0, 1.0))
    return math.pi - math.acos(cos)
