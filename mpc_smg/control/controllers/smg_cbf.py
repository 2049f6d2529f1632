r"""SMG-CBF: MPC-CBF plus a liveness constraint, so that robots yield by changing speed only.

Two strategies (``SmgCbfParams.strategy``):

``time_to_conflict`` (default; the paper's Section 4.2 barrier, errata applied). The robot that
arrives later at the heading rays' conflict point keeps ``t_i - t_j >= tau`` (``tau``: a time
margin). Multiplying by ``v_i > 0`` removes the ``v -> 0`` singularity and turns the barrier into
a speed cap that needs neither heading nor position:

.. math::

    h_k = (d_i - \sigma_k) - v_k\,T_k \ge 0, \qquad T_k = \max(0,\; t_j - k\,dt + \tau),

with ``d_i`` the current distance of the critical point to the conflict point, ``sigma_k`` the
distance driven by plan step ``k`` and ``t_j - k dt`` the other robot's remaining time at
constant velocity. The row is imposed as the discrete CBF ``h_{k+1} >= (1 - gamma_l) h_k``
with a penalised slack (liveness is not safety: an unreachable cap must never make the step
infeasible; the clearance rows stay hard). The robot that goes first gets no liveness row and
checks the yielding robot only over its first ``leader_check_steps`` plan steps, so it does not
swerve away from the yielder's constant-velocity projection.

``threshold`` (Chandra et al. 2024, the paper's SMG-CBF baseline). With the liveness value
``l = pi - arccos(dp . dv / (|dp| |dv|))`` below ``liveness_threshold`` and intersecting rays,
the slower robot is held to ``v <= v_j / zeta``; the faster one is kept moving by the leader's
rule above (it checks the slower robot only over its first ``leader_check_steps``), not by a
speed floor: a floor fights the clearance rows when the way ahead is blocked by a third robot
(it rear-ended a stopped robot in ``intersection-4``).

Roles are decided from the observed pair by :func:`mpc_smg.model.liveness.decide_order` and kept
while the conflict lasts (a role flip mid-approach deadlocks the pair); every robot keeps the
orders of all the pairs it sees, and a new pair takes the order a chain of kept ones implies, so
that orders kept from different steps never close a cycle
(:class:`mpc_smg.model.liveness.RoleBook`).

A robot parked at its goal on the way of a robot that waits behind it makes way: it tracks a
point beside that robot's way instead of its goal until the way is clear, then returns
(:mod:`mpc_smg.control.make_way`; speed alone cannot free that pair). A robot at rest whose
target (the detour's end, or its goal once the path's reference has arrived) lies well off its
heading turns on the spot first (:mod:`mpc_smg.control.turn_first`).
"""

from __future__ import annotations

from typing import Any, Literal

import casadi as ca
import numpy as np
from pydantic import Field

from mpc_smg.control.controllers.base import Fallback, Observation, RobotSetup, StepInfo
from mpc_smg.control.controllers.mpc_cbf import MpcCbfController, PathReference
from mpc_smg.control.controllers.params import MpcCbfParams
from mpc_smg.control.make_way import MakeWay
from mpc_smg.control.ocp import ExtraRows, StageLayout
from mpc_smg.control.turn_first import TURN_STATUS
from mpc_smg.model.liveness import (
    TIME_MARGIN,
    V_FLOOR,
    Conflict,
    RoleBook,
    Row,
    ahead_of,
    by_arrival,
    kept_conflicts,
    liveness_value,
)

__all__ = ["SmgCbfController", "SmgCbfParams", "speed_rows"]

EGO = -1
"""This robot's label in its :class:`RoleBook` (the others' are their rows, from 0)."""
INACTIVE_ROW = (1.0, 0.0, 0.0)
"""``h = c0 + c_sigma sigma + c_v v`` with ``c0 = 1``: strictly satisfied, never binding."""


class SmgCbfParams(MpcCbfParams):
    """MPC-CBF parameters plus the liveness constraint's."""

    kind: Literal["smg-cbf"] = "smg-cbf"  # type: ignore[assignment]
    strategy: Literal["time_to_conflict", "threshold"] = "time_to_conflict"
    time_margin: float = Field(TIME_MARGIN, ge=0, le=10, allow_inf_nan=False)
    """s between the leader's and the yielder's arrival at the conflict point."""
    gamma_liveness: float = Field(0.5, gt=0, le=1, allow_inf_nan=False)
    """Discrete CBF decay rate of the liveness row."""
    slack_liveness: float = Field(100.0, gt=0, allow_inf_nan=False)
    """Penalty on the liveness slack: ``w s + 10 w s^2`` (the obstacle and robot slacks have
    their own weights, ``slack_l1`` and ``slack_l2``)."""
    leader_check_steps: int = Field(5, ge=1, le=60)
    """Plan steps over which the robot that goes first keeps robot rows for the yielder."""
    v_floor: float = Field(V_FLOOR, gt=0, le=1, allow_inf_nan=False)
    """m/s; speeds below it count as this when arrival times are compared (v -> 0 guard)."""
    liveness_threshold: float = Field(0.3, gt=0, le=np.pi, allow_inf_nan=False)
    """rad; ``threshold`` strategy: the liveness value below which the rule applies."""
    zeta: float = Field(2.0, ge=1, le=100, allow_inf_nan=False)
    """``threshold`` strategy: speed ratio imposed between the slower and the faster robot."""


def speed_rows(x: Any, u: Any, x_next: Any, theta: Any,
               layout: StageLayout) -> tuple[list[Any], list[float], list[float], Any]:
    """The liveness rows of every other-robot slot, as an :data:`ExtraRows` hook."""
    sl = layout.slices
    coef = ca.reshape(theta[sl["liveness"]], 6, layout.n_others)
    gamma, weight = theta[sl["liveness_weights"]][0], theta[sl["liveness_weights"]][1]
    slack = u[4]
    rows = []
    for j in range(layout.n_others):
        h_now = coef[0, j] + coef[1, j] * x[6] + coef[2, j] * x[3]
        h_next = coef[3, j] + coef[4, j] * x_next[6] + coef[5, j] * x_next[3]
        rows.append(h_next - (1 - gamma) * h_now + slack)
    n = layout.n_others
    return rows, [0.0] * n, [ca.inf] * n, weight * slack + 10.0 * weight * slack**2


_SPEED_ROWS: ExtraRows = speed_rows


class SmgCbfController(MpcCbfController):
    """One robot's SMG-CBF expert (see the module docstring)."""

    name = "smg-cbf"
    params: SmgCbfParams

    def __init__(self, params: SmgCbfParams | None = None, backend: str | None = None,
                 max_iter: int = 100) -> None:
        kwargs: dict[str, Any] = {"max_iter": max_iter}
        if backend is not None:
            kwargs["backend"] = backend
        super().__init__(params if params is not None else SmgCbfParams(), **kwargs)

    def reset(self, setup: RobotSetup) -> None:
        self.roles: dict[int, bool] = {}
        """Row of the observation -> whether this robot goes first (its pairs of :attr:`book`)."""
        self.book = RoleBook()
        self.behind: frozenset[int] = frozenset()
        """Observed robots behind this one (their row index), updated every step."""
        super().reset(setup)
        self.make_way = MakeWay.for_robot(setup.goal, setup.radius, setup.goal_tolerance,
                                          self.caps, setup.sensing_margin, setup.dt)
        self._detour: PathReference | None = None
        self._step = 0

    def _extra_layout(self) -> tuple[tuple[str, int], ...]:
        return (("liveness", 6 * (self.setup.n_robots - 1)), ("liveness_weights", 2))

    def _extra_rows(self) -> tuple[int, ExtraRows | None]:
        return 1, _SPEED_ROWS

    # Making way -----------------------------------------------------------------------------
    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        """Step the making-way rule, then turn on the spot towards the target of the moment
        (:mod:`mpc_smg.control.turn_first`) if the braking invariant allows, else solve as
        MPC-CBF does along the path of the moment."""
        seen = self._perceived(obs)
        state = np.asarray(seen.state, float)
        detour = self.make_way.update(state, seen.others, self._step)
        self._step += 1
        if detour is not None:
            self._detour = PathReference(detour)
        checked = self._checked_view(state, seen)
        turn = self.make_way.turn(
            state, checked, self.reference.arrived, self.setup.limits,
            lambda u: self.invariant.holds_after(state, u, checked, self._roles()))
        if turn is not None:
            self.u_prev, self.plan_x, self.plan_u = turn, None, None
            return turn, StepInfo(Fallback.NONE, TURN_STATUS, 0,
                                  {"making_way": float(self.make_way.aside is not None)})
        return super().act(obs)

    @property
    def detour(self) -> np.ndarray | None:
        """The path of the detour being driven (to the aside point, then back to the goal), or
        ``None`` on the preferred path: what the distilled features follow instead."""
        return None if self._detour is None else self._detour.path

    def _path_reference(self, state: np.ndarray, obs: Observation) -> PathReference:
        """The preferred path, or the straight way to the aside point and back to the goal."""
        return self._detour if self._detour is not None else self.reference

    # Roles ---------------------------------------------------------------------------------
    def _update_roles(self, state: np.ndarray, others: np.ndarray) -> dict[int, Any]:
        """Conflicts with each observed robot, their roles from the :class:`RoleBook` of every
        observed pair (fixed at first sight, kept while they last, no cycle), and which robots
        are behind this one (:attr:`behind`)."""
        p = self.params
        ego = tuple(np.append(state, self.setup.radius).tolist())
        rows: dict[int, Row] = {EGO: ego}
        rows.update((int(r[5]), tuple(r[:5].tolist())) for r in others if r[5] >= 0)
        order = self._slower_yields if p.strategy == "threshold" else by_arrival
        conflicts = kept_conflicts(self.book, rows, EGO, p.v_floor, order,
                                   settle=not self.setup.exact_observations)
        self.roles = {index: bool(self.book.goes_first(EGO, index)) for index in conflicts}
        self.behind = frozenset(index for index, row in rows.items()
                                if index != EGO and ahead_of(ego, row))
        return conflicts

    def _slower_yields(self, a: Row, b: Row, conflict: Conflict) -> bool | None:
        """The threshold strategy's order: a role only while the liveness value is below the
        threshold, and then the slower robot (by ``v``, then ``y``, then ``x``) yields."""
        if liveness_value(a, b) >= self.params.liveness_threshold:
            return None
        return not (a[3], a[1], a[0]) < (b[3], b[1], b[0])

    def _roles(self) -> dict[int, bool]:
        return dict(self.roles)

    def _robot_row_steps(self, others: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A leader checks its yielder over ``leader_check_steps`` only, and a robot behind this
        one (:func:`~mpc_smg.model.liveness.ahead_of`) not at all: the one behind keeps this one
        clear (its own robot rows, and the braking invariant's clauses for a robot ahead), and
        the check face holds this robot only to the braking of a robot behind it (clause 4),
        not to rows that assume it drives on. A robot that kept rows for a follower at
        constant velocity was pushed on past its goal, from where it cannot back up (issue 14)."""
        decay, hard = super()._robot_row_steps(others)
        lead = self.params.leader_check_steps
        for slot, row in enumerate(others):
            index = int(row[5])
            if index in self.behind:
                decay[slot] = hard[slot] = 0
            elif self.roles.get(index):
                decay[slot] = min(decay[slot], lead)
                hard[slot] = min(hard[slot], lead)
        return decay, hard

    def _extra_stage_values(self, obs: Observation, others: np.ndarray,
                            info: dict[str, float]) -> dict[str, np.ndarray | float]:
        p, dt, N = self.params, self.setup.dt, self.params.horizon
        conflicts = self._update_roles(np.asarray(obs.state, float), others)
        # coefficients (c0, c_sigma, c_v) of h for plan steps 0..N, per slot
        coef = np.tile(INACTIVE_ROW, (N + 1, len(others), 1))
        yielding = 0
        for slot, row in enumerate(others):
            index = int(row[5])
            if index not in conflicts:
                continue
            conflict, leads = conflicts[index], self.roles[index]
            if p.strategy == "time_to_conflict":
                if leads:
                    continue
                yielding += 1
                remaining = conflict.t_other - dt * np.arange(N + 1) + p.time_margin
                active = remaining > 0
                coef[active, slot] = np.column_stack([
                    np.full(active.sum(), conflict.d_ego), np.full(active.sum(), -1.0),
                    -remaining[active]])
            elif not leads:
                yielding += 1
                coef[:, slot] = (row[3] / p.zeta, 0.0, -1.0)
        info["making_way"] = float(self.make_way.aside is not None)
        info["yielding_to"] = float(yielding)
        info["leading"] = float(sum(1 for i in conflicts if self.roles.get(i)))
        stage = np.concatenate([coef[:-1], coef[1:]], axis=2)  # (N, slots, 6)
        return {"liveness": stage.reshape(N, -1),
                "liveness_weights": np.tile([p.gamma_liveness, p.slack_liveness], (N, 1))}
