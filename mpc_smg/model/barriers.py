r"""Collision barrier terms: one source of truth for the MPC rows, the safety filter and LiveNet.

For robot ``i`` with state ``(px, py, theta, v)`` and an obstacle point ``c`` moving with
constant velocity ``w`` (``w = v_j h_j`` for another robot, 0 for a static obstacle) at combined
radius ``R``:

.. math::

    b = |d|^2 - R^2,\quad d = p_i - c,\quad h = (\cos\theta, \sin\theta),\quad
    h' = (-\sin\theta, \cos\theta)

    L_f b = 2\, d \cdot (v h - w)

    L_f^2 b = 2\,(|v h - w|^2 - (t \cdot (v h - w))^2)

    L_g L_f b = [\,2 v\, d \cdot h',\; 2\, d \cdot h\,]

``t`` is the unit tangent of a wall segment when the closest point lies inside the segment (the
closest point slides along the wall, ``dc/dt = t t^T dp/dt``) and ``0`` for circles, robots and
segment ends. The drift ``f`` keeps ``theta`` and ``v`` constant, so ``L_f^2 b`` has no
``d``-term. This corrects the paper's ``cos(theta_i + theta_j)``:
``|v_i h_i - v_j h_j|^2 = v_i^2 + v_j^2 - 2 v_i v_j cos(theta_i - theta_j)``.

The barrier value is written once (:func:`disc_barrier`, :func:`capsule_barrier`) for floats,
numpy arrays and CasADi expressions; the closest point is
:func:`mpc_smg.model.geometry.segment_parameter`. The QP rows built from these terms are
:func:`mpc_smg.control.safety.rows.hocbf_rows`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_smg.model.geometry import FLOAT_OPS, Capsules, Ops, segment_contacts, segment_parameter

__all__ = [
    "BarrierTerms",
    "capsule_barrier",
    "casadi_ops",
    "disc_barrier",
    "obstacle_barrier_terms",
]


def casadi_ops() -> Ops:
    """:class:`mpc_smg.model.geometry.Ops` for CasADi expressions (CasADi is imported here only)."""
    import casadi as ca

    return Ops(lambda t: ca.fmin(ca.fmax(t, 0.0), 1.0), lambda x: ca.fmax(x, 1e-12))


def disc_barrier(p: Any, q: Any, radius_sum: Any) -> Any:
    """``b = |p - q|^2 - R^2`` (two centres, or a centre and a closest point)."""
    dx, dy = p[0] - q[0], p[1] - q[1]
    return dx * dx + dy * dy - radius_sum * radius_sum


def capsule_barrier(p: Any, start: Any, end: Any, radius_sum: Any, ops: Ops = FLOAT_OPS) -> Any:
    """``b = |p - c(p)|^2 - R^2`` with ``c`` the closest point of the core segment
    ``[start, end]`` (a circle: ``start == end``); ``ops``: the number system's
    :class:`~mpc_smg.model.geometry.Ops` (floats by default, :func:`casadi_ops` for the NLP)."""
    gx, gy = end[0] - start[0], end[1] - start[1]
    t = segment_parameter(p[0], p[1], start[0], start[1], gx, gy, gx * gx + gy * gy, ops)
    return disc_barrier(p, (start[0] + t * gx, start[1] + t * gy), radius_sum)


@dataclass(frozen=True)
class BarrierTerms:
    """Barrier value and Lie derivatives for ``m`` obstacles of one robot.

    ``b``, ``lf``, ``lf2``: (m,); ``lglf``: (m, 2) against ``u = (omega, a)``.
    """

    b: np.ndarray
    lf: np.ndarray
    lf2: np.ndarray
    lglf: np.ndarray

    def __len__(self) -> int:
        return int(self.b.shape[0])


Pair = tuple[float, float]


def _terms(state: list[float], points: list[Pair], velocities: list[Pair],
           radius_sum: list[float], tangents: list[Pair]
           ) -> list[tuple[float, float, float, float, float]]:
    """``(b, lf, lf2, lglf_omega, lglf_a)`` per point (the module docstring), in plain floats:
    a handful of rows per call, on which numpy's per-call overhead would cost more than the
    arithmetic."""
    px, py, theta, v = state
    hx, hy = math.cos(theta), math.sin(theta)
    out = []
    for (cx, cy), (wx, wy), r, (tx, ty) in zip(points, velocities, radius_sum, tangents,
                                               strict=True):
        dx, dy = px - cx, py - cy
        rx, ry = v * hx - wx, v * hy - wy
        along = tx * rx + ty * ry
        out.append((disc_barrier((px, py), (cx, cy), r), 2.0 * (dx * rx + dy * ry),
                    2.0 * (rx * rx + ry * ry) - 2.0 * along * along,
                    2.0 * v * (dy * hx - dx * hy), 2.0 * (dx * hx + dy * hy)))
    return out


def obstacle_barrier_terms(state: np.ndarray, radius: float, caps: Capsules,
                           others: np.ndarray | None = None) -> BarrierTerms:
    """Terms against every static capsule and every other robot.

    ``others``: (k, 5) rows ``(x, y, theta, v, r)`` as observed; they are predicted at constant
    velocity. Rows are ordered capsules first, then robots.
    """
    s = np.asarray(state, dtype=float).tolist()
    points: list[Pair] = []
    velocities: list[Pair] = []
    reach: list[float] = []
    tangents: list[Pair] = []
    for (t, cx, cy), seg in zip(segment_contacts(s[0], s[1], caps.segments), caps.segments,
                                strict=True):
        points.append((cx, cy))
        velocities.append((0.0, 0.0))
        reach.append(radius + seg.radius)
        inside = seg.length > 0.0 and 0.0 < t < 1.0  # the closest point slides along the wall
        tangents.append((seg.gx / seg.length, seg.gy / seg.length) if inside else (0.0, 0.0))
    if others is not None:
        for x, y, th, v, r in np.asarray(others, dtype=float).reshape(-1, 5).tolist():
            points.append((x, y))
            velocities.append((v * math.cos(th), v * math.sin(th)))
            reach.append(radius + r)
            tangents.append((0.0, 0.0))
    rows = _terms(s, points, velocities, reach, tangents)
    arr = np.array(rows, dtype=float).reshape(-1, 5)
    return BarrierTerms(b=arr[:, 0], lf=arr[:, 1], lf2=arr[:, 2], lglf=arr[:, 3:5].copy())
