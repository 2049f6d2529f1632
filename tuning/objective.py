r"""The tuner's objective: the paper's minimal invasiveness, under hard requirements.

**Score.** Minimise ``delta_path`` first, then ``delta_v``. The tie-break is realised by one
scalar,

.. math:: s = \delta_{path} + \varepsilon\,\delta_v, \qquad
          \varepsilon = \frac{\tau}{a_{max}\,dt}, \quad \tau = 10^{-5}\,\mathrm{m},

and it is lexicographic to a resolution of ``tau``: the speed changes by at most
``a_max dt`` per step, so ``0 <= eps * delta_v <= tau``. Two trials whose ``delta_path`` differ
by more than 10 um are ranked by ``delta_path`` alone; closer ones by ``delta_v``.

**Requirements.** Every robot reaches its goal, no collision, no deadlock, no fallback step.
Each is an Optuna constraint (:meth:`optuna.trial.Trial.set_constraint`, which Optuna >= 5
prefers to a sampler's ``constraints_func``; the TPE sampler and ``Study.best_trial`` read it):
the number of robots that did not arrive, collided or deadlocked, and the number of fallback
steps (:data:`HARD_CONSTRAINTS`). A trial is feasible when all four are 0. An infeasible trial
keeps its measured values (so the figures show what happened) but is ranked below every feasible
one by the sampler, never becomes a best trial and is never written as a result.

**No worse than the baseline.** Where the baseline (trial 0) is feasible, the tuner may only
write parameters that are no worse on ``delta_path`` and on ``delta_v`` (:func:`choose`). In
single-objective mode these are two more constraints, ``delta_path - delta_path_0`` and
``delta_v - delta_v_0`` (:data:`BASELINE_CONSTRAINTS`), so the sampler searches where a result
can be written instead of trading one figure for the other. They are in metres and m/s, far
below 1, so any hard violation (a count) still weighs more in the sampler's ranking.

Every trial records its outcome and figures as user attributes (:meth:`Evaluation.attrs`);
:mod:`tuning.runner` adds the ``worker`` (host:pid) that ran it.

**Multi-objective mode** minimises ``(delta_path, delta_v, makespan)``; an episode without a
makespan (not every robot arrived, so it is infeasible anyway) counts the scenario's duration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna
from optuna.trial import FrozenTrial, TrialState
from pydantic import BaseModel

from mpc_smg.control.controllers import make_controller
from mpc_smg.metrics import EpisodeMetrics, compute_metrics
from mpc_smg.scenario import Scenario
from mpc_smg.sim import simulate
from tuning.space import SearchSpace

__all__ = [
    "BASELINE_ATTR",
    "BASELINE_CONSTRAINTS",
    "HARD_CONSTRAINTS",
    "MULTI_OBJECTIVES",
    "TIE_TOLERANCE",
    "Choice",
    "Evaluation",
    "Objective",
    "choose",
    "evaluate",
    "tie_weight",
]

TIE_TOLERANCE = 1.0e-5
"""m; ``delta_path`` differences below this are ties, decided by ``delta_v``."""
MULTI_OBJECTIVES = ("delta_path", "delta_v", "makespan")
BASELINE_ATTR = "baseline"
"""User attribute (True) of the trial that runs the baseline parameters."""
HARD_CONSTRAINTS = ("unreached", "collided", "deadlocked", "fallback")
BASELINE_CONSTRAINTS = ("delta_path_vs_baseline", "delta_v_vs_baseline")


def tie_weight(scenario: Scenario) -> float:
    """``eps`` of the score: the largest possible ``delta_v`` (``a_max dt``) is worth ``tau``."""
    return TIE_TOLERANCE / (scenario.limits.a_max * scenario.dt)


def _outcome(m: EpisodeMetrics) -> str:
    """The metrics' outcome, with a success that needed a fallback step told apart."""
    return "fallback" if m.success and m.fallback_steps else m.outcome


@dataclass(frozen=True)
class Evaluation:
    """What one episode says about one parameter set (one trial)."""

    outcome: str
    """``success``, ``fallback`` (arrived, but with fallback steps), ``collision``,
    ``deadlock`` or ``timeout``."""
    violations: dict[str, float]
    """The :data:`HARD_CONSTRAINTS`: robots ``unreached``, ``collided``, ``deadlocked``;
    ``fallback`` steps. Feasible when all are 0."""
    delta_path: float
    """m"""
    delta_v: float
    """m/s"""
    makespan: float | None
    """s; None unless every robot arrived without collision."""
    score: float
    """m; ``delta_path + eps * delta_v``, the single-objective value."""

    @property
    def feasible(self) -> bool:
        return not any(v > 0 for v in self.violations.values())

    def attrs(self) -> dict[str, Any]:
        """The user attributes of a trial (plain JSON)."""
        return {"outcome": self.outcome, "feasible": self.feasible,
                "delta_path": self.delta_path, "delta_v": self.delta_v,
                "makespan": self.makespan, "score": self.score}

    @classmethod
    def from_trial(cls, trial: FrozenTrial) -> Evaluation:
        a = trial.user_attrs
        violations = {k: v for k, v in trial.constraints.items() if k in HARD_CONSTRAINTS}
        return cls(outcome=a["outcome"], violations=violations,
                   delta_path=a["delta_path"], delta_v=a["delta_v"], makespan=a["makespan"],
                   score=a["score"])


def evaluate(scenario: Scenario, controller: str, params: BaseModel,
             desired_paths: list[np.ndarray]) -> Evaluation:
    """Run one episode with ``params`` on every robot and judge it."""
    rollout = simulate(scenario, [make_controller(controller, params)
                                  for _ in range(scenario.n_agents)])
    m = compute_metrics(rollout, desired_paths)
    # defined: the desired paths are given and every episode has at least one step
    delta_path, delta_v = float(m.delta_path or 0.0), float(m.delta_v or 0.0)
    agents = m.per_agent
    return Evaluation(
        outcome=_outcome(m),
        violations=dict(zip(HARD_CONSTRAINTS, (
            float(sum(a.reached_time is None for a in agents)),
            float(sum(a.collided for a in agents)),
            float(sum(a.deadlocked for a in agents)),
            float(m.fallback_steps)), strict=True)),
        delta_path=delta_path, delta_v=delta_v, makespan=m.makespan,
        score=delta_path + tie_weight(scenario) * delta_v)


class Objective:
    """The callable a study optimises: suggest, simulate, record constraints and attributes.

    ``baseline``: the baseline trial's evaluation, if it is complete; when it is feasible (and
    the mode is single-objective) the :data:`BASELINE_CONSTRAINTS` are added.
    """

    def __init__(self, space: SearchSpace, scenario: Scenario, desired_paths: list[np.ndarray],
                 multi: bool, baseline: Evaluation | None = None) -> None:
        self.space, self.scenario, self.desired_paths, self.multi = (
            space, scenario, desired_paths, multi)
        self.baseline = baseline if baseline is not None and baseline.feasible else None

    def __call__(self, trial: optuna.Trial) -> float | tuple[float, float, float]:
        ev = evaluate(self.scenario, self.space.controller, self.space.suggest(trial),
                      self.desired_paths)
        constraints = dict(ev.violations)
        if self.baseline is not None and not self.multi:
            constraints.update(zip(BASELINE_CONSTRAINTS, (
                ev.delta_path - self.baseline.delta_path, ev.delta_v - self.baseline.delta_v),
                strict=True))
        for name, value in constraints.items():
            trial.set_constraint(name, value)
        for key, value in ev.attrs().items():
            trial.set_user_attr(key, value)
        if not self.multi:
            return ev.score
        makespan = ev.makespan if ev.makespan is not None else self.scenario.duration
        return ev.delta_path, ev.delta_v, makespan


@dataclass(frozen=True)
class Choice:
    """The trial whose parameters are written, and why."""

    trial: FrozenTrial
    evaluation: Evaluation
    tuned: bool
    """False: the baseline itself (nothing feasible beat it on both figures)."""


def choose(trials: Sequence[FrozenTrial]) -> Choice | None:
    """The result of a study, never worse than the baseline where the baseline is feasible.

    Candidates are the feasible complete trials; when the baseline trial is feasible, only those
    no worse on both ``delta_path`` and ``delta_v``. The lowest score wins, the baseline on a
    tie. With no feasible trial, the baseline is returned (still infeasible); None only if even
    the baseline never completed.
    """
    done = [(t, Evaluation.from_trial(t)) for t in trials if t.state == TrialState.COMPLETE]
    baseline = next(((t, e) for t, e in done if t.user_attrs.get(BASELINE_ATTR)), None)
    candidates = [(t, e) for t, e in done if e.feasible]
    if baseline is not None and baseline[1].feasible:
        b = baseline[1]
        candidates = [(t, e) for t, e in candidates
                      if e.delta_path <= b.delta_path and e.delta_v <= b.delta_v]
    if not candidates:
        return None if baseline is None else Choice(baseline[0], baseline[1], tuned=False)
    trial, ev = min(candidates, key=lambda c: (c[1].score, not c[0].user_attrs.get(
        BASELINE_ATTR), c[0].number))
    return Choice(trial, ev, tuned=not trial.user_attrs.get(BASELINE_ATTR))
