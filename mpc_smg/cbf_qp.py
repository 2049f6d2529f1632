r"""The one-step CBF-QP, built in one place for the safety filter, LiveNet and the reports.

.. math::

    u^* = \arg\min_u \tfrac12 \|u - u_{ref}\|^2 \quad\text{s.t.}\quad
    G_o u \le h_o(p_1, p_2),\;\; G_l u \le h_l(p_l),\;\; lb \le u \le ub

``G_o, h_o``: the HOCBF rows of :func:`mpc_smg.barriers.hocbf_rows` (every static capsule and
every other robot); ``G_l, h_l``: the liveness rows ``-L_g b . u <= L_f b + p_l b`` of
:mod:`mpc_smg.liveness`; ``lb, ub``: the actuator box tightened so that the next speed stays in
``[0, v_max]`` (and, with a free distance ahead, so that braking from the next speed still
stops in time: :func:`free_distance_ahead`). Building is split from solving (as in *pink*):
:func:`build_cbf_qp` returns a ``qpsolvers.Problem`` that can be inspected, logged and solved by
any back-end.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import qpsolvers

from mpc_smg.barriers import BarrierTerms, hocbf_rows
from mpc_smg.dynamics import braking_distance, braking_speed_cap
from mpc_smg.geometry import Capsules, ray_free_distance
from mpc_smg.liveness import LivenessTerms
from mpc_smg.scenario import Limits

__all__ = [
    "FOLLOW_COS",
    "braking_paths_clear",
    "build_cbf_qp",
    "control_bounds",
    "free_distance_ahead",
    "free_distance_to_goal",
    "liveness_rows",
    "solve_cbf_qp",
]


def control_bounds(v: float, dt: float, limits: Limits, free_distance: float = math.inf
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Box on ``(omega, a)`` that keeps the next speed within ``[0, v_max]`` and, given the free
    distance along the heading (:func:`free_distance_ahead`), at or below the speed from which
    braking still stops within it (:func:`mpc_smg.dynamics.braking_speed_cap`). When even full
    braking does not fit, the box leaves full braking only."""
    v = max(float(v), 0.0)
    a_lo = max(-limits.a_max, -v / dt)
    v_next = min(limits.v_max, braking_speed_cap(free_distance, v, dt, limits.a_max))
    a_hi = max(min(limits.a_max, (v_next - v) / dt), a_lo)
    return np.array([-limits.omega_max, a_lo]), np.array([limits.omega_max, a_hi])


FOLLOW_COS = 0.5
"""A moving robot counts as a leader for :func:`free_distance_ahead` when its heading is within
60 degrees of this robot's (cosine at least this)."""


def free_distance_ahead(state: np.ndarray, radius: float, caps: Capsules, others: np.ndarray,
                        v_stopped: float, brake: tuple[float, float] | None = None) -> float:
    """How far the robot can drive along its heading before it touches a static capsule, a
    stopped robot or (with ``brake = (dt, a_max)``) where a leader would stop.

    ``others``: rows ``(x, y, theta, v, r)``; those with ``v <= v_stopped`` count as discs where
    they stand (a robot parked at its goal, or waiting). With ``brake``, a moving robot that heads
    the same way (:data:`FOLLOW_COS`) and is ahead of this one counts as a disc at the nearest point
    it can stop at: full braking at ``a_max`` (the robots share their limits) covers at least ``v^2
    / (2 a_max) + v dt / 2`` under forward Euler (:func:`mpc_smg.dynamics.braking_distance` is the
    upper bound). A follower that keeps this distance free can stop behind its leader whatever the
    leader does; without it, a follower closing in on a slower leader met the robot HOCBF rows only
    when they were already infeasible (their continuous-time condition is checked every 0.2 s).
    Other moving robots (crossing, oncoming) are left to the HOCBF and liveness rows: counting them
    too made a robot keep a braking distance to robots that would be gone by the time it got there,
    and cost the doorway 2-4 s.
    """
    px, py = float(state[0]), float(state[1])
    c, s = math.cos(state[2]), math.sin(state[2])
    discs = []
    for x, y, th, v, r in np.asarray(others, dtype=float).reshape(-1, 5).tolist():
        if v <= v_stopped:
            discs.append((x, y, r))
        elif (brake is not None and (x - px) * c + (y - py) * s > 0.0
              and c * math.cos(th) + s * math.sin(th) >= FOLLOW_COS):
            dt, a_max = brake
            ahead = v * v / (2.0 * a_max) + 0.5 * v * dt
            discs.append((x + ahead * math.cos(th), y + ahead * math.sin(th), r))
    return ray_free_distance(state[:2], np.array([c, s]), radius, caps,
                             np.array(discs) if discs else None)


def braking_paths_clear(state: np.ndarray, u: np.ndarray, radius: float, others: np.ndarray,
                        dt: float, limits: Limits) -> bool:
    """Whether this robot, applying ``u`` now and braking fully from the next step, stays clear
    of every other robot ahead of it (centre in front of its heading's normal) that does the
    same after its own control this step: that control does not move it this step (forward
    Euler), and its next speed is tried at ``v - a_max dt``, ``v`` and ``v + a_max dt`` (within
    ``[0, v_max]``; samples of the range, and its turn is not modelled). Both move
    along their headings, the robots share their limits, and a robot behind is left out (for a
    leader, braking only makes a follower's task harder).

    Within a step every robot moves along a straight line at a constant speed (forward Euler),
    so a pair's closest approach in each step is exact. When every robot keeps this for its own
    control, braking from the next state is safe for those actions of the others, so a robot
    that finds no safe control can still brake: the induction the HOCBF rows, checked every
    0.2 s, do not give robots that cross at an angle (the follow cap of
    :func:`free_distance_ahead` covers only leaders).
    """
    px, py, th, v = (float(x) for x in state)
    c, s = math.cos(th), math.sin(th)
    c_next, s_next = math.cos(th + float(u[0]) * dt), math.sin(th + float(u[0]) * dt)
    v_next = min(max(v + float(u[1]) * dt, 0.0), limits.v_max)
    step = limits.a_max * dt
    for x, y, th_j, v_j, r_j in np.asarray(others, dtype=float).reshape(-1, 5).tolist():
        if (x - px) * c + (y - py) * s <= 0.0:
            continue
        reach = radius + r_j
        v_j_top = min(v_j + step, limits.v_max)
        travel = (max(v, 0.0) * dt + braking_distance(v_next, dt, limits.a_max)
                  + max(v_j, 0.0) * dt + braking_distance(v_j_top, dt, limits.a_max))
        if math.hypot(x - px, y - py) >= reach + travel:
            continue  # too far apart to meet before both have stopped
        jc, js = math.cos(th_j), math.sin(th_j)
        for vj_next in {max(v_j - step, 0.0), v_j, v_j_top}:
            ex, ey, ec, es, ev = px, py, c, s, max(v, 0.0)
            jx, jy, jv = x, y, max(v_j, 0.0)
            for k in itertools.count():  # ends: both speeds fall by a_max dt a step
                dx, dy = jx - ex, jy - ey
                wx, wy = jv * jc - ev * ec, jv * js - ev * es
                w2 = wx * wx + wy * wy
                t = min(max(-(dx * wx + dy * wy) / w2, 0.0), dt) if w2 > 0.0 else 0.0
                if (dx + wx * t) ** 2 + (dy + wy * t) ** 2 < reach * reach:
                    return False
                if k > 0 and ev <= 0.0 and jv <= 0.0:
                    break
                ex, ey = ex + ev * ec * dt, ey + ev * es * dt
                jx, jy = jx + jv * jc * dt, jy + jv * js * dt
                if k == 0:
                    ec, es, ev, jv = c_next, s_next, v_next, vj_next
                else:
                    ev, jv = max(ev - step, 0.0), max(jv - step, 0.0)
    return True


def free_distance_to_goal(state: np.ndarray, goal: np.ndarray, reach: float) -> float:
    """How far the robot can drive along its heading before it passes its goal: the goal's
    distance along the heading (0 once it is behind), when the heading's line passes within
    ``reach`` of the goal and the goal is at most ``reach`` behind; ``inf`` otherwise.

    As a free distance for :func:`control_bounds`, it makes a robot that drives past its goal
    brake in time to stop abreast of it. The robots cannot reverse: one that overshoots its
    goal must turn on the spot and drive back.
    """
    c, s = math.cos(state[2]), math.sin(state[2])
    dx, dy = float(goal[0] - state[0]), float(goal[1] - state[1])
    along, lateral = dx * c + dy * s, abs(dy * c - dx * s)
    if lateral > reach or along < -reach:
        return math.inf
    return max(along, 0.0)


def liveness_rows(terms: Sequence[LivenessTerms], p_live: np.ndarray | float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``(G, h)`` of the liveness rows ``-L_g b . u <= L_f b + p b`` (one row per conflict)."""
    if not terms:
        return np.zeros((0, 2)), np.zeros(0)
    G = -np.array([t.lg for t in terms])
    h = np.array([t.lf for t in terms]) + np.asarray(p_live) * np.array([t.b for t in terms])
    return G, h


def build_cbf_qp(u_ref: np.ndarray, terms: BarrierTerms, p1: float | np.ndarray,
                 p2: float | np.ndarray, bounds: tuple[np.ndarray, np.ndarray],
                 liveness: tuple[np.ndarray, np.ndarray] | None = None) -> qpsolvers.Problem:
    """The QP above as a ``qpsolvers.Problem`` (``P = I``, ``q = -u_ref``)."""
    G, h = hocbf_rows(terms, p1, p2)
    if liveness is not None and len(liveness[1]):
        G = np.concatenate([G, liveness[0]])
        h = np.concatenate([h, liveness[1]])
    lb, ub = bounds
    u_ref = np.asarray(u_ref, float)
    if not all(math.isfinite(x) for x in u_ref.tolist()):
        u_ref = np.nan_to_num(u_ref)
    u_ref = np.minimum(np.maximum(u_ref, lb), ub)  # np.clip, without its wrapper's overhead
    has_rows = len(h) > 0
    return qpsolvers.Problem(P=np.eye(2), q=-u_ref, G=G if has_rows else None,
                             h=h if has_rows else None, lb=lb, ub=ub)


def solve_cbf_qp(problem: qpsolvers.Problem, solver: str, **options: Any) -> np.ndarray | None:
    """The QP's solution, or ``None`` if the solver finds none or it violates a row.

    ``options`` pass through to the back-end untouched (e.g. ProxQP's tolerances).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solution = qpsolvers.solve_problem(problem, solver, **options)
    u = solution.x
    if not solution.found or u is None or not all(math.isfinite(x) for x in u.tolist()):
        return None
    G, h = problem.G, problem.h
    if G is not None and h is not None:
        h_list = h.tolist()
        worst = max(a - b for a, b in zip((G @ u).tolist(), h_list, strict=True))
        if worst > 1e-6 * (1.0 + max(abs(x) for x in h_list)):
            return None
    return np.clip(u, problem.lb, problem.ub)
