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

The HOCBF row of relative degree two with class-K gains ``p1, p2`` reads
``-L_g L_f b . u <= L_f^2 b + (p1 + p2) L_f b + p1 p2 b``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpc_smg.geometry import Capsules, closest_points

__all__ = [
    "BarrierTerms",
    "barrier_terms",
    "capsule_barrier_casadi",
    "hocbf_rows",
    "obstacle_barrier_terms",
    "robot_barrier_casadi",
]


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

    @staticmethod
    def concat(parts: list[BarrierTerms]) -> BarrierTerms:
        return BarrierTerms(
            b=np.concatenate([p.b for p in parts]),
            lf=np.concatenate([p.lf for p in parts]),
            lf2=np.concatenate([p.lf2 for p in parts]),
            lglf=np.concatenate([p.lglf for p in parts]).reshape(-1, 2),
        )


def barrier_terms(state: np.ndarray, points: np.ndarray, velocities: np.ndarray,
                  radius_sum: np.ndarray, tangents: np.ndarray | None = None) -> BarrierTerms:
    """Terms for one robot ``state`` (4,) against ``m`` points (m, 2) moving at (m, 2)."""
    px, py, theta, v = (float(s) for s in state)
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    velocities = np.asarray(velocities, dtype=float).reshape(-1, 2)
    heading = np.array([np.cos(theta), np.sin(theta)])
    normal = np.array([-heading[1], heading[0]])
    d = np.array([px, py]) - points
    rel_vel = v * heading - velocities
    b = np.einsum("ij,ij->i", d, d) - np.asarray(radius_sum, dtype=float) ** 2
    lf = 2.0 * np.einsum("ij,ij->i", d, rel_vel)
    lf2 = 2.0 * np.einsum("ij,ij->i", rel_vel, rel_vel)
    if tangents is not None:
        lf2 = lf2 - 2.0 * np.einsum("ij,ij->i", tangents, rel_vel) ** 2
    lglf = np.stack([2.0 * v * (d @ normal), 2.0 * (d @ heading)], axis=1)
    return BarrierTerms(b=b, lf=lf, lf2=lf2, lglf=lglf)


def obstacle_barrier_terms(state: np.ndarray, radius: float, caps: Capsules,
                           others: np.ndarray | None = None) -> BarrierTerms:
    """Terms against every static capsule and every other robot.

    ``others``: (k, 5) rows ``(x, y, theta, v, r)`` as observed; they are predicted at constant
    velocity. Rows are ordered capsules first, then robots.
    """
    p = np.asarray(state[:2], dtype=float)
    parts: list[BarrierTerms] = []
    if len(caps):
        closest = closest_points(p, caps)
        seg = caps.end - caps.start
        seg_len = np.linalg.norm(seg, axis=1)
        rel = p - caps.start
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(seg_len > 0, np.einsum("ij,ij->i", rel, seg) / seg_len**2, 0.0)
            unit = np.where(seg_len[:, None] > 0, seg / np.maximum(seg_len, 1e-300)[:, None], 0.0)
        interior = (t > 0.0) & (t < 1.0)
        tangents = np.where(interior[:, None], unit, 0.0)
        parts.append(barrier_terms(state, closest, np.zeros_like(closest),
                                   radius + caps.radius, tangents))
    if others is not None and len(others):
        others = np.asarray(others, dtype=float).reshape(-1, 5)
        vel = others[:, 3:4] * np.stack([np.cos(others[:, 2]), np.sin(others[:, 2])], axis=1)
        parts.append(barrier_terms(state, others[:, :2], vel, radius + others[:, 4]))
    if not parts:
        return BarrierTerms(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 2)))
    return BarrierTerms.concat(parts)


def hocbf_rows(terms: BarrierTerms, p1: Any, p2: Any) -> tuple[Any, Any]:
    """``(G, h)`` with ``G u <= h`` for the relative-degree-two HOCBF of every barrier.

    Written with plain arithmetic only, so the same function builds the rows from numpy arrays
    at run time and from differentiable tensors (terms and penalties) in training.
    """
    G = -terms.lglf
    h = terms.lf2 + (p1 + p2) * terms.lf + p1 * p2 * terms.b
    return G, h


def capsule_barrier_casadi(p: Any, start: Any, end: Any, radius_sum: Any) -> Any:
    """``b = |p - c(p)|^2 - R^2`` with ``c`` the closest point of segment [start, end].

    A circle is the case ``start == end``; the guard keeps the expression finite there.
    """
    seg = end - start
    len2 = ca.dot(seg, seg)
    t = ca.dot(p - start, seg) / ca.fmax(len2, 1e-12)
    t = ca.fmin(ca.fmax(t, 0.0), 1.0)
    d = p - (start + t * seg)
    return ca.dot(d, d) - radius_sum**2


def robot_barrier_casadi(p: Any, q: Any, radius_sum: Any) -> Any:
    """``b = |p - q|^2 - R^2`` for two robot centres."""
    d = p - q
    return ca.dot(d, d) - radius_sum**2
