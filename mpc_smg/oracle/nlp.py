r"""One joint trajectory optimisation over all robots, built once per (scenario, steps, objective).

Variables: every robot's states ``x_0..x_N`` and controls ``u_0..u_{N-1}`` (multiple shooting,
the simulator's exact forward-Euler step as equality rows), ``N = T + H``. Rows:

- limits as variable bounds: ``0 <= v <= v_max``, ``|a| <= a_max``, ``|omega| <= omega_max``
  (so the simulator's clipping never changes a planned control);
- clearance at every step ``k >= 1``: ``|p_i - p_j|^2 >= (r_i + r_j + m + g)^2`` and the squared
  capsule barrier ``b(p_i) >= 0`` at ``r_i + r_o + m + g`` (``m`` the requested margin, ``g`` a
  numerical guard of :data:`CLEARANCE_GUARD` so that solver tolerances cannot turn a contact
  into a metrics collision);
- goal: ``|p_k - goal| <= tol_p - eps`` for ``k = T..N``, ``v_k <= tol_v - eps`` for ``k >= T``
  and ``v_N = 0``. The ``H`` hold steps are the braking time from ``tol_v``: every robot can
  stay at its goal for ever after ``N``, not merely pass through the tolerance disc.

Rows that no admissible trajectory can violate are left out (a robot at step ``k`` lies within
``dt * sum_{j<k} min(v_max, v_0 + j a_max dt)`` of its start and within
``(T - k) dt v_max + tol`` of its goal), which keeps the problem exact and small.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from mpc_smg.model.barriers import capsule_barrier, casadi_ops, disc_barrier
from mpc_smg.model.dynamics import euler_step_casadi
from mpc_smg.model.geometry import Capsules, point_distances
from mpc_smg.oracle.plan import Plan
from mpc_smg.scenario import Scenario

__all__ = [
    "CLEARANCE_GUARD",
    "GOAL_EPS",
    "JointProblem",
    "Objective",
    "SolveOutcome",
    "hold_steps",
]

CLEARANCE_GUARD = 1e-5
"""m; added to every clearance row so IPOPT's ~1e-8 tolerances leave a contact a contact."""
GOAL_EPS = 1e-3
"""m and m/s; the plan ends this far inside the metrics' strict goal tolerance."""

Objective = Literal["time", "smooth"]
"""``time``: feasibility at a fixed T with a small control regulariser; ``smooth``: minimise the
total speed change ``sum |v_k - v_{k-1}|`` (exact L1 through slack variables)."""

_REGULARISER = 1e-3
"""Weight of ``sum (a^2 + omega^2)`` in the ``time`` objective (and, times 1e-3, of
``sum omega^2`` in ``smooth``): a tie-breaker, too small to trade against clearance or goal."""


def hold_steps(scenario: Scenario) -> int:
    """Steps to brake from the goal speed tolerance to rest."""
    lim, tol = scenario.limits, scenario.goal_tolerance
    return max(1, math.ceil((tol.speed - GOAL_EPS) / (lim.a_max * scenario.dt) - 1e-9))


@dataclass(frozen=True)
class SolveOutcome:
    """One IPOPT run from one initial guess."""

    plan: Plan
    """The solver's last iterate (a valid plan only when ``success``)."""
    success: bool
    status: str
    iterations: int
    wall_time_s: float
    cost: float


class JointProblem:
    """The NLP for ``n_reach`` steps to the goals (plus the hold), ready to solve many guesses."""

    def __init__(self, scenario: Scenario, n_reach: int, margin: float = 0.0,
                 objective: Objective = "time", max_iter: int = 1000) -> None:
        self.scenario = scenario
        self.n_reach = n_reach
        self.n_hold = hold_steps(scenario)
        self.objective = objective
        self._build(margin, max_iter)

    @property
    def n_steps(self) -> int:
        return self.n_reach + self.n_hold

    def _build(self, margin: float, max_iter: int) -> None:
        sc, T, N = self.scenario, self.n_reach, self.n_steps
        n, dt, lim, tol = sc.n_agents, sc.dt, sc.limits, sc.goal_tolerance
        x0s, goals, radii = sc.initial_states(), sc.goals(), sc.radii()
        caps = sc.capsules()
        X = [ca.SX.sym(f"x{i}", 4, N + 1) for i in range(n)]
        U = [ca.SX.sym(f"u{i}", 2, N) for i in range(n)]
        S = [ca.SX.sym(f"s{i}", N) for i in range(n)] if self.objective == "smooth" else []
        reach_goal = tol.position - GOAL_EPS
        reach = _reach_radii(x0s, T, N, dt, lim.v_max, lim.a_max, reach_goal)
        rows = _Rows()
        ops = casadi_ops()
        cost = ca.SX(0)
        for i in range(n):
            for k in range(N):
                rows.equal(X[i][:, k + 1] - euler_step_casadi(X[i][:, k], U[i][:, k], dt))
            inflate = radii[i] + margin + CLEARANCE_GUARD
            for k in range(1, N + 1):
                for m in _needed_capsules(caps, x0s[i, :2], goals[i], reach[i, k], inflate):
                    rows.at_least(capsule_barrier(
                        X[i][:2, k], caps.start[m].tolist(), caps.end[m].tolist(),
                        inflate + float(caps.radius[m]), ops))
            for k in range(T, N + 1):
                rows.at_most(ca.sumsqr(X[i][:2, k] - ca.DM(goals[i])), reach_goal**2)
            if self.objective == "time":
                cost += _REGULARISER * (ca.sumsqr(U[i][1, :]) + ca.sumsqr(U[i][0, :]))
            else:
                dv = dt * U[i][1, :].T
                rows.at_least(S[i] - dv)
                rows.at_least(S[i] + dv)
                cost += ca.sum1(S[i]) + _REGULARISER * 1e-3 * ca.sumsqr(U[i][0, :])
        for i in range(n):
            for j in range(i + 1, n):
                rsum = radii[i] + radii[j] + margin + CLEARANCE_GUARD
                for k in range(1, N + 1):
                    if _balls_may_meet(x0s, goals, reach, i, j, k, rsum):
                        rows.at_least(disc_barrier(X[i][:2, k], X[j][:2, k], rsum))
        self._lbx, self._ubx = self._variable_bounds(len(S))
        self._lbg, self._ubg = np.array(rows.lb), np.array(rows.ub)
        w = ca.vertcat(*[ca.vec(x) for x in X], *[ca.vec(u) for u in U], *S)
        opts: dict[str, Any] = {
            "expand": True, "print_time": False, "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": max_iter,
                      "honor_original_bounds": "yes", "mu_strategy": "adaptive"}}
        self._solver = ca.nlpsol("oracle", "ipopt",
                                 {"x": w, "f": cost, "g": ca.vertcat(*rows.exprs)}, opts)

    def _variable_bounds(self, n_slack_sets: int) -> tuple[np.ndarray, np.ndarray]:
        """Start state fixed, speed limits, goal speed from the reach step, rest at the end."""
        sc, T, N = self.scenario, self.n_reach, self.n_steps
        n, lim = sc.n_agents, sc.limits
        lo, hi = np.full((n, 4, N + 1), -np.inf), np.full((n, 4, N + 1), np.inf)
        lo[:, 3, :], hi[:, 3, :] = 0.0, lim.v_max
        lo[:, :, 0] = hi[:, :, 0] = sc.initial_states()
        hi[:, 3, T:] = np.minimum(hi[:, 3, T:], sc.goal_tolerance.speed - GOAL_EPS)
        hi[:, 3, N] = 0.0
        ulim = np.tile([lim.omega_max, lim.a_max], N)
        lbx = np.concatenate([*[lo[i].ravel(order="F") for i in range(n)], *[-ulim] * n,
                              np.zeros(n_slack_sets * N)])
        ubx = np.concatenate([*[hi[i].ravel(order="F") for i in range(n)], *[ulim] * n,
                              np.full(n_slack_sets * N, np.inf)])
        return lbx, ubx

    def initial_vector(self, guess: Plan) -> np.ndarray:
        """Pack a guess (any plan with ``n_steps`` steps) into the variable vector."""
        n = self.scenario.n_agents
        xs = np.array(guess.states, dtype=float).copy()
        xs[0] = self.scenario.initial_states()
        us = np.array(guess.controls, dtype=float)
        parts = [xs[:, i, :].T.ravel(order="F") for i in range(n)]
        parts += [us[:, i, :].T.ravel(order="F") for i in range(n)]
        if self.objective == "smooth":
            parts += [np.abs(self.scenario.dt * us[:, i, 1]) for i in range(n)]
        w0 = np.concatenate(parts)
        return np.clip(w0, self._lbx, self._ubx)

    def solve(self, guess: Plan) -> SolveOutcome:
        """Run IPOPT from ``guess``; the outcome carries the final iterate whatever happened."""
        if guess.controls.shape[0] != self.n_steps:
            raise ValueError(f"guess: expected {self.n_steps} steps, got "
                             f"{guess.controls.shape[0]}")
        t0 = time.perf_counter()
        sol = self._solver(x0=self.initial_vector(guess), lbx=self._lbx, ubx=self._ubx,
                           lbg=self._lbg, ubg=self._ubg)
        wall = time.perf_counter() - t0
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).ravel()
        status = str(stats.get("return_status", "unknown"))
        success = status == "Solve_Succeeded" and bool(np.all(np.isfinite(w)))
        return SolveOutcome(plan=self._unpack(w), success=success, status=status,
                            iterations=int(stats.get("iter_count", 0)), wall_time_s=wall,
                            cost=float(sol["f"]))

    def _unpack(self, w: np.ndarray) -> Plan:
        n, N = self.scenario.n_agents, self.n_steps
        nxs = 4 * (N + 1)
        states = np.stack([w[i * nxs:(i + 1) * nxs].reshape(N + 1, 4) for i in range(n)],
                          axis=1)
        off = n * nxs
        controls = np.stack([w[off + i * 2 * N: off + (i + 1) * 2 * N].reshape(N, 2)
                             for i in range(n)], axis=1)
        return Plan(states=states, controls=controls, reach_step=self.n_reach)


class _Rows:
    """Constraint rows with their bounds, collected in order."""

    def __init__(self) -> None:
        self.exprs: list[ca.SX] = []
        self.lb: list[float] = []
        self.ub: list[float] = []

    def _add(self, expr: ca.SX, lb: float, ub: float) -> None:
        self.exprs.append(expr)
        self.lb += [lb] * expr.numel()
        self.ub += [ub] * expr.numel()

    def equal(self, expr: ca.SX) -> None:
        self._add(expr, 0.0, 0.0)

    def at_least(self, expr: ca.SX) -> None:
        self._add(expr, 0.0, np.inf)

    def at_most(self, expr: ca.SX, ub: float) -> None:
        self._add(expr, -np.inf, ub)


def _reach_radii(x0s: np.ndarray, T: int, N: int, dt: float, v_max: float, a_max: float,
                 reach_goal: float) -> np.ndarray:
    """(n, N+1, 2): how far robot i can be from its start and from its goal at step k."""
    n = x0s.shape[0]
    k = np.arange(N + 1)
    out = np.zeros((n, N + 1, 2))
    for i in range(n):
        speeds = np.minimum(v_max, x0s[i, 3] + np.arange(N + 1) * a_max * dt)
        out[i, :, 0] = dt * np.concatenate([[0.0], np.cumsum(speeds)[:-1]])
        out[i, :, 1] = np.maximum(T - k, 0) * dt * v_max + reach_goal
    return out


def _needed_capsules(caps: Capsules, start: np.ndarray, goal: np.ndarray, reach: np.ndarray,
                     inflate: float) -> list[int]:
    """Capsules that a robot within ``reach`` of both its start and goal might touch."""
    if not len(caps):
        return []
    near_start = point_distances(start, caps) < reach[0] + inflate
    near_goal = point_distances(goal, caps) < reach[1] + inflate
    return [int(m) for m in np.flatnonzero(near_start & near_goal)]


def _balls_may_meet(x0s: np.ndarray, goals: np.ndarray, reach: np.ndarray, i: int, j: int,
                    k: int, rsum: float) -> bool:
    """False when robots i and j cannot be within ``rsum`` of each other at step k."""
    for ai, ci in ((0, x0s[i, :2]), (1, goals[i])):
        for aj, cj in ((0, x0s[j, :2]), (1, goals[j])):
            if float(np.linalg.norm(ci - cj)) >= reach[i, k, ai] + reach[j, k, aj] + rsum:
                return False
    return True
