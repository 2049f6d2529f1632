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

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpc_smg.geometry import Capsules, Segment, segment_contacts

__all__ = [
    "BarrierTerms",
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


Pair = tuple[float, float]


class _Rows:
    """Barrier rows of one robot, accumulated block by block in plain floats (a handful of rows
    per call: numpy's per-call overhead would cost more than the arithmetic)."""

    def __init__(self, state: np.ndarray) -> None:
        self.px, self.py, theta, self.v = np.asarray(state, dtype=float).tolist()
        self.heading = (math.cos(theta), math.sin(theta))
        hx, hy = self.heading
        self._normal_arr, self._heading_arr = np.array([-hy, hx]), np.array([hx, hy])
        self.b: list[float] = []
        self.lf: list[float] = []
        self.lf2: list[float] = []
        self.lglf: list[Pair] = []

    def add(self, points: list[Pair], velocities: list[Pair], radius_sum: list[float],
            tangents: list[Pair] | None = None) -> None:
        """Rows against ``points`` moving at ``velocities`` (see the module docstring); no
        ``tangents``: all 0 (circles and robots).

        The two ``L_g L_f b`` columns stay matrix-vector products over the block: BLAS rounds
        them differently from plain arithmetic, and recorded data depend on the last bit."""
        px, py, v = self.px, self.py, self.v
        hx, hy = self.heading
        vhx, vhy, two_v = v * hx, v * hy, 2.0 * v
        d = [(px - x, py - y) for x, y in points]
        d_arr = np.array(d).reshape(-1, 2)
        d_normal = (d_arr @ self._normal_arr).tolist()
        d_heading = (d_arr @ self._heading_arr).tolist()
        for (dx, dy), (wx, wy), r, (tx, ty), dn, dh in zip(
                d, velocities, radius_sum, tangents or [(0.0, 0.0)] * len(d), d_normal,
                d_heading, strict=True):
            rx, ry = vhx - wx, vhy - wy
            along = tx * rx + ty * ry
            self.b.append(dx * dx + dy * dy - r * r)
            self.lf.append(2.0 * (dx * rx + dy * ry))
            self.lf2.append(2.0 * (rx * rx + ry * ry) - 2.0 * (along * along))
            self.lglf.append((two_v * dn, 2.0 * dh))

    def terms(self) -> BarrierTerms:
        return BarrierTerms(b=np.array(self.b), lf=np.array(self.lf), lf2=np.array(self.lf2),
                            lglf=np.array(self.lglf).reshape(-1, 2))


def _wall_tangent(dot: float, seg: Segment) -> Pair:
    """Unit tangent of the capsule's core segment if the closest point lies strictly inside
    it (it then slides along the wall), else 0 (circles, segment ends)."""
    if seg.length > 0.0 and 0.0 < dot / (seg.length * seg.length) < 1.0:
        return seg.gx / seg.length, seg.gy / seg.length
    return 0.0, 0.0


def obstacle_barrier_terms(state: np.ndarray, radius: float, caps: Capsules,
                           others: np.ndarray | None = None) -> BarrierTerms:
    """Terms against every static capsule and every other robot.

    ``others``: (k, 5) rows ``(x, y, theta, v, r)`` as observed; they are predicted at constant
    velocity. Rows are ordered capsules first, then robots.
    """
    rows = _Rows(state)
    if len(caps):
        segs = caps.segments
        contacts = segment_contacts(rows.px, rows.py, segs)
        rows.add([(cx, cy) for _, cx, cy in contacts], [(0.0, 0.0)] * len(segs),
                 [radius + seg.radius for seg in segs],
                 [_wall_tangent(dot, seg) for (dot, _, _), seg in zip(contacts, segs,
                                                                        strict=True)])
    if others is not None and len(others):
        o = np.asarray(others, dtype=float).reshape(-1, 5).tolist()
        rows.add([(x, y) for x, y, _, _, _ in o],
                 [(v * math.cos(th), v * math.sin(th)) for _, _, th, v, _ in o],
                 [radius + r for *_, r in o])
    return rows.terms()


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
