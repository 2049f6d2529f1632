"""The searches: minimum makespan over the number of steps, and the least speed change.

The minimum makespan is searched upwards, one step at a time, from a start that no plan can
beat; at each step count every guess of :func:`~mpc_smg.oracle.guesses.order_guesses` is tried
until one converges *and* its re-simulation succeeds. Failing every guess is no proof that the
step count is infeasible (IPOPT is local); only the 1-D bound of :mod:`~mpc_smg.oracle.bounds`
proves a lower bound, so a result above it is reported as an upper bound.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from mpc_smg.metrics import compute_metrics
from mpc_smg.oracle.bounds import min_steps_1d
from mpc_smg.oracle.guesses import Guess, order_guesses, stretch
from mpc_smg.oracle.nlp import CLEARANCE_GUARD, GOAL_EPS, JointProblem, Objective
from mpc_smg.oracle.plan import Plan, resimulate, step_clearances
from mpc_smg.scenario import Scenario
from mpc_smg.sim import Rollout

__all__ = [
    "Attempt",
    "Found",
    "OracleSettings",
    "first_step_conflict",
    "least_speed_change",
    "min_time",
    "straight_line_bounds",
]


@dataclass(frozen=True)
class OracleSettings:
    """How hard the searches try; part of the cache key, since it can change a result."""

    gaps_s: tuple[float, ...] = (1.0, 2.0)
    """Time shifts (s) between consecutive robots in the order guesses."""
    n_random: int = 2
    """Random guesses per step count (random delays and lateral bulges)."""
    max_orders: int = 6
    """At most this many passing orders (all of them up to three robots)."""
    max_iter: int = 1000
    """IPOPT iterations per solve."""
    smooth_extra_s: float = 1.0
    """The least-speed-change plan reaches the goals this long after T*."""
    seed: int = 0

    def to_json_dict(self) -> dict[str, object]:
        data = asdict(self)
        data["gaps_s"] = list(self.gaps_s)
        return data


@dataclass(frozen=True)
class Attempt:
    """One IPOPT run: at which step count, from which guess, how it ended."""

    n_reach: int
    objective: str
    label: str
    status: str
    iterations: int
    wall_time_s: float
    accepted: bool
    """Converged and its re-simulation reached every goal without losing clearance."""


@dataclass(frozen=True)
class Found:
    """An accepted plan with its re-simulation."""

    n_reach: int
    plan: Plan
    rollout: Rollout
    label: str
    cost: float


Log = Callable[[Attempt], None]


def straight_line_bounds(scenario: Scenario, max_steps: int) -> list[int | None]:
    """Each robot's 1-D step bound along its straight line (None: not within ``max_steps``)."""
    lim, tol, dt = scenario.limits, scenario.goal_tolerance, scenario.dt
    x0s, goals = scenario.initial_states(), scenario.goals()
    return [min_steps_1d(float(np.linalg.norm(goals[i] - x0s[i, :2])), float(x0s[i, 3]), dt,
                         lim.v_max, lim.a_max, tol.speed - GOAL_EPS, tol.position - GOAL_EPS,
                         max_steps)
            for i in range(scenario.n_agents)]


def first_step_conflict(scenario: Scenario, margin: float) -> str | None:
    """Why the first step alone breaks the clearance, if it does.

    Under forward Euler the position after one step depends on the start state only, so a
    start that drives into an obstacle within one step makes every plan infeasible.
    """
    x0s = scenario.initial_states()
    p1 = x0s.copy()
    p1[:, :2] += scenario.dt * x0s[:, 3:4] * np.column_stack([np.cos(x0s[:, 2]),
                                                              np.sin(x0s[:, 2])])
    gap = float(step_clearances(p1[None], scenario)[0])
    if gap < margin + CLEARANCE_GUARD:
        return (f"after the first step (fixed by the start states) the clearance is "
                f"{gap:.4f} m, below the margin {margin:g} m")
    return None


def _accept(scenario: Scenario, plan: Plan, margin: float) -> Rollout | None:
    """The plan's re-simulation, if it reaches every goal by the reach step with clearance."""
    rollout = resimulate(scenario, plan)
    metrics = compute_metrics(rollout, None)
    if not metrics.success or metrics.makespan is None:
        return None
    if metrics.makespan > plan.reach_step * scenario.dt + 1e-9:
        return None
    if float(step_clearances(rollout.states[1:], scenario).min()) < margin - 1e-6:
        return None
    return rollout


def _try(problem: JointProblem, guesses: list[Guess], margin: float, log: Log,
         stop_at_first: bool) -> Found | None:
    best: Found | None = None
    for guess in guesses:
        out = problem.solve(guess.plan)
        rollout = _accept(problem.scenario, out.plan, margin) if out.success else None
        log(Attempt(problem.n_reach, problem.objective, guess.label, out.status,
                    out.iterations, out.wall_time_s, rollout is not None))
        if rollout is not None and (best is None or out.cost < best.cost):
            best = Found(problem.n_reach, out.plan, rollout, guess.label, out.cost)
            if stop_at_first:
                return best
    return best


def _guesses(scenario: Scenario, paths: list[np.ndarray], n_reach: int, n_steps: int,
             settings: OracleSettings) -> list[Guess]:
    return order_guesses(scenario, paths, n_reach, n_steps, settings.gaps_s, settings.n_random,
                         settings.max_orders, settings.seed)


def min_time(scenario: Scenario, margin: float, paths: list[np.ndarray], start: int, cap: int,
             settings: OracleSettings, log: Log) -> Found | None:
    """The first step count from ``start`` up to ``cap`` at which some guess is accepted."""
    for n_reach in range(start, cap + 1):
        problem = _problem(scenario, n_reach, margin, "time", settings)
        found = _try(problem, _guesses(scenario, paths, n_reach, problem.n_steps, settings),
                     margin, log, stop_at_first=True)
        if found is not None:
            return found
    return None


def least_speed_change(scenario: Scenario, margin: float, paths: list[np.ndarray],
                       fastest: Found, settings: OracleSettings, log: Log) -> Found | None:
    """The plan with the least total speed change that reaches the goals ``smooth_extra_s``
    after T*; the best over the stretched T* plan and every guess."""
    n_reach = fastest.n_reach + round(settings.smooth_extra_s / scenario.dt)
    problem = _problem(scenario, n_reach, margin, "smooth", settings)
    guesses = [Guess(f"stretched T* plan ({fastest.label})",
                     stretch(fastest.plan, n_reach, scenario))]
    guesses += _guesses(scenario, paths, n_reach, problem.n_steps, settings)
    return _try(problem, guesses, margin, log, stop_at_first=False)


def _problem(scenario: Scenario, n_reach: int, margin: float, objective: Objective,
             settings: OracleSettings) -> JointProblem:
    return JointProblem(scenario, n_reach, margin=margin, objective=objective,
                        max_iter=settings.max_iter)
