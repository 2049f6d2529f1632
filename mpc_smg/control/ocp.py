r"""The receding-horizon optimal control problem, written once in CasADi, stage by stage.

Stage ``k`` has the augmented state ``x_k = (px, py, theta, v, omega_prev, a_prev, sigma)``
(the previous input is a state so that the input-rate cost stays stage-wise, as FATROP's
structure detection and do-mpc's stage functions both need; ``sigma`` is the distance driven
since the plan's start, so speed-only rows such as liveness never involve the heading) and
the stage input ``u_k = (omega, a, s_obs, s_rob, ...extra slacks)``. Every cost term and
constraint row of stage ``k`` is a function of ``(x_k, u_k)`` and the stage parameters
``theta_k`` only, with the next state written as ``F(x_k, u_k)``:

.. math::

    \ell_k = (q_p + q_T^{(k)}) |p_{k+1} - r_{k+1}|^2 + q_v (v_{k+1} - \bar v_{k+1})^2
           + q_\theta |h(\theta_{k+1}) - t_{k+1}|^2
           + r_\omega \omega_k^2 + r_a a_k^2 + \bar r_\omega (\omega_k - \omega_{k-1})^2
           + \bar r_a (a_k - a_{k-1})^2 + \rho_1 \textstyle\sum s + \rho_2 \sum s^2

    b_j(F(x_k, u_k)) - (1 - \gamma) b_j(x_k) + s_k \ge 0 \quad\text{(decay, every obstacle/robot)}

    b_j(F(x_k, u_k)) \ge 0 \quad\text{(hard clearance, at the stages where it is switched on)}

    b_o(p_{k+1} + \lambda\, s_{brake}(v_{k+1})\, h_{k+1}) \ge 0,\ \lambda \in \{\tfrac12, 1\}
    \quad\text{(every stage: the braking line of every planned state is clear of walls,}

    \qquad\text{and of the path of every leader, where it is switched on)}

with ``h(theta) = (cos theta, sin theta)`` and ``t_{k+1}`` the unit direction from the robot's
position to the reference point (zero where the reference has reached the goal). Without the
heading term a robot at rest is a stationary point of the cost whenever moving along its
heading is blocked: ``dp_{k+1}/dtheta_k = v_k dt (-sin, cos)`` is zero at ``v = 0``, so no
first-order change of the inputs lowers the cost (a robot pushed beside a wall, its heading 24
degrees into it, stayed there for good in ``intersection4``). The heading term gives the turn a
gradient at rest; the controller switches it on only then
(:data:`mpc_smg.control.controllers.mpc_cbf.AT_REST_SPEED`).

Under forward Euler ``p_{k+1}`` depends on ``x_k`` only, so the state after the first step is
fixed by the current one: its clearance cannot be a row (it would make a step infeasible that
no input can change), and hard rows start at plan step 2 (stage ``k >= 1``). The decay condition
is slacked with an exact L1 penalty so that a robot predicted to run into us at constant
velocity makes the decay row expensive, never the problem infeasible; the clearance rows stay
hard, so slack cannot buy overlap.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from mpc_smg.control.safety.invariant import BRAKING_LINE_FRACTIONS
from mpc_smg.control.safety.tolerances import HARD_MARGIN
from mpc_smg.model.barriers import capsule_barrier, casadi_ops, disc_barrier
from mpc_smg.model.dynamics import braking_distance, euler_step_casadi
from mpc_smg.scenario import Limits

__all__ = [
    "NX_AUG",
    "OTHER_FIELDS",
    "WEIGHTS",
    "ExtraRows",
    "StageLayout",
    "StageOcp",
    "build_stage_ocp",
]

NX_AUG = 7
"""Augmented state size: (px, py, theta, v, omega_prev, a_prev, sigma)."""

OTHER_FIELDS = ("x", "y", "x_next", "y_next", "radius", "decay_on", "hard_on",
                "path_sx", "path_sy", "path_ex", "path_ey", "path_radius", "path_on")
"""Per other-robot slot and stage: its predicted centre at this and the next plan step, its
radius, and whether this stage's decay row and hard clearance row are switched on; then, where
it is a leader, the capsule of its path for this stage's braking line
(:meth:`mpc_smg.control.safety.BrakingInvariant.planned_leader_paths`) and whether that row is
on."""

WEIGHTS = ("q_position", "q_speed", "q_heading", "r_omega", "r_accel", "rd_omega", "rd_accel",
           "gamma_obstacle", "gamma_robot", "slack_l1", "slack_l2", "obstacle_buffer",
           "robot_buffer")
"""Parameter names passed to the NLP as values, so retuning them never rebuilds it."""


@dataclass(frozen=True)
class StageLayout:
    """Named slices of the stage parameter vector ``theta_k``."""

    n_others: int
    n_obstacles: int
    extra: tuple[tuple[str, int], ...] = ()
    slices: dict[str, slice] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        sizes = [("ref", 5), ("others", len(OTHER_FIELDS) * self.n_others),
                 ("obstacles", 5 * self.n_obstacles), ("weights", len(WEIGHTS)),
                 ("q_terminal", 1), ("hard_obstacle", 1), ("radius", 1), *self.extra]
        out, start = {}, 0
        for name, size in sizes:
            out[name] = slice(start, start + size)
            start += size
        object.__setattr__(self, "slices", out)

    @property
    def size(self) -> int:
        return max(s.stop for s in self.slices.values())


ExtraRows = Callable[[ca.SX, ca.SX, ca.SX, ca.SX, StageLayout],
                     tuple[list[ca.SX], list[float], list[float], ca.SX]]
"""Hook for a controller that adds rows: ``(x, u, x_next, theta, layout) -> (rows, lb, ub,
cost)``. It may use the stage inputs beyond index ``4 + n_base_slacks`` as its own slacks."""


@dataclass(frozen=True)
class StageOcp:
    """One stage of the OCP as CasADi functions, plus bounds: everything a back-end needs."""

    horizon: int
    nx: int
    nu: int
    layout: StageLayout
    dynamics: ca.Function
    """(x, u) -> x_next."""
    cost: ca.Function
    """(x, u, theta) -> stage cost."""
    rows: ca.Function
    """(x, u, theta) -> constraint rows g with lbg <= g <= ubg."""
    lbg: np.ndarray
    ubg: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbu: np.ndarray
    ubu: np.ndarray


def _switch(flag: Any, row: Any) -> Any:
    """``row`` where ``flag = 1``; a constant 1 (strictly satisfied) where ``flag = 0``.

    An inactive row must not read ``0 >= 0``: a constraint that is identically at its bound has
    no strict interior, and interior-point solvers then need many more iterations.
    """
    return flag * row + (1 - flag)


def build_stage_ocp(horizon: int, dt: float, limits: Limits, layout: StageLayout,
                    n_extra_slacks: int = 0, extra_rows: ExtraRows | None = None) -> StageOcp:
    """Assemble the stage functions of the MPC-CBF OCP (plus optional extra rows)."""
    nu = 4 + n_extra_slacks
    x = ca.SX.sym("x", NX_AUG)
    u = ca.SX.sym("u", nu)
    theta = ca.SX.sym("theta", layout.size)
    sl = layout.slices

    pose_next = euler_step_casadi(x[:4], u[:2], dt)
    x_next = ca.vertcat(pose_next, u[0], u[1], x[6] + dt * x[3])

    w = {name: theta[sl["weights"].start + i] for i, name in enumerate(WEIGHTS)}
    ref = theta[sl["ref"]]
    p_next = pose_next[:2]
    track = ca.sumsqr(p_next - ref[:2])
    s_obs, s_rob = u[2], u[3]
    slacks = u[2:4]
    cost = (w["q_position"] * track + theta[sl["q_terminal"]][0] * track
            + w["q_speed"] * (pose_next[3] - ref[2]) ** 2
            + w["q_heading"] * ca.sumsqr(ca.vertcat(ca.cos(pose_next[2]), ca.sin(pose_next[2]))
                                         - ref[3:5])
            + w["r_omega"] * u[0] ** 2 + w["r_accel"] * u[1] ** 2
            + w["rd_omega"] * (u[0] - x[4]) ** 2 + w["rd_accel"] * (u[1] - x[5]) ** 2
            + w["slack_l1"] * ca.sum1(slacks) + w["slack_l2"] * ca.sumsqr(slacks))

    radius = theta[sl["radius"]][0]
    hard_obs = theta[sl["hard_obstacle"]][0]
    rows: list[ca.SX] = []
    lbg: list[float] = []
    ubg: list[float] = []
    obs = ca.reshape(theta[sl["obstacles"]], 5, layout.n_obstacles)
    # The braking invariant (mpc_smg.control.safety.invariant) against walls and leaders' paths
    # (clauses 1 and 3), in the NLP's smooth encoding: points of the braking line of every
    # planned state, from the first (x_1's line depends on u_0), must be clear. The applied
    # control is then checked exactly.
    ops = casadi_ops()
    stop = braking_distance(pose_next[3], dt, limits.a_max) * ca.vertcat(
        ca.cos(pose_next[2]), ca.sin(pose_next[2]))
    stops = [p_next + f * stop for f in BRAKING_LINE_FRACTIONS]
    for m in range(layout.n_obstacles):
        a, b, r = obs[0:2, m], obs[2:4, m], obs[4, m]
        reach = radius + r + w["obstacle_buffer"]
        b_now = capsule_barrier(x[:2], a, b, reach, ops)
        b_next = capsule_barrier(p_next, a, b, reach, ops)
        contact = radius + r + HARD_MARGIN
        rows += [b_next - (1 - w["gamma_obstacle"]) * b_now + s_obs,
                 _switch(hard_obs, capsule_barrier(p_next, a, b, contact, ops))]
        rows += [capsule_barrier(q, a, b, contact, ops) for q in stops]
        lbg += [0.0] * (2 + len(stops))
        ubg += [ca.inf] * (2 + len(stops))
    oth = ca.reshape(theta[sl["others"]], len(OTHER_FIELDS), layout.n_others)
    for j in range(layout.n_others):
        q_now, q_next, r = oth[0:2, j], oth[2:4, j], oth[4, j]
        decay_on, hard_on = oth[5, j], oth[6, j]
        reach = radius + r + w["robot_buffer"]
        b_now = disc_barrier(x[:2], q_now, reach)
        b_next = disc_barrier(p_next, q_next, reach)
        rows += [_switch(decay_on, b_next - (1 - w["gamma_robot"]) * b_now + s_rob),
                 _switch(hard_on, disc_barrier(p_next, q_next, radius + r + HARD_MARGIN))]
        # clause 3 of the braking invariant: the braking line clear of a leader's path
        a, b, contact = oth[7:9, j], oth[9:11, j], radius + oth[11, j] + HARD_MARGIN
        rows += [_switch(oth[12, j], capsule_barrier(q, a, b, contact, ops)) for q in stops]
        lbg += [0.0] * (2 + len(stops))
        ubg += [ca.inf] * (2 + len(stops))
    if extra_rows is not None:
        e_rows, e_lb, e_ub, e_cost = extra_rows(x, u, x_next, theta, layout)
        rows += e_rows
        lbg += e_lb
        ubg += e_ub
        cost = cost + e_cost

    big = 1e20
    lbx = np.array([-big, -big, -big, 0.0, -limits.omega_max, -limits.a_max, -big])
    ubx = np.array([big, big, big, limits.v_max, limits.omega_max, limits.a_max, big])
    lbu = np.concatenate([[-limits.omega_max, -limits.a_max], np.zeros(nu - 2)])
    ubu = np.concatenate([[limits.omega_max, limits.a_max], np.full(nu - 2, big)])
    g = ca.vertcat(*rows) if rows else ca.SX(0, 1)
    return StageOcp(
        horizon=horizon, nx=NX_AUG, nu=nu, layout=layout,
        dynamics=ca.Function("F", [x, u], [x_next]),
        cost=ca.Function("l", [x, u, theta], [cost]),
        rows=ca.Function("g", [x, u, theta], [g]),
        lbg=np.array(lbg, dtype=float), ubg=np.array(ubg, dtype=float),
            lbx=lbx, ubx=ubx, lbu=lbu, ubu=ubu,
    )
