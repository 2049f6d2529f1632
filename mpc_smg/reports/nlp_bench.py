"""The experts' NLP back-ends, measured on the toolbox's own closed loop and on replayed problems.

Closed loop (:func:`run_closed_loop`): one episode per back-end in which every robot's expert
uses it. Only ``backend.solve`` is timed (a thin wrapper put around the controller's back-end
after its set-up), so building the stage parameters and the fallback QP, which cost the same
for every back-end, stay out of the figure. A step's NLP time is the sum of its solves (a
controller re-solves a relaxed problem when the first fails); a step counts as *failed* when
its first solve, the problem as posed, did not end in success. The wrapper also records each
solve's inputs: the initial state, the stage parameters and the warm start the controller gave.

Replay (:func:`replay`): the first problem of every step of the IPOPT episode, solved again by
every back-end from the same warm start, one problem at a time with every back-end in turn (so
that the load of a shared machine hits all of them alike). Its times compare back-ends on identical
problems, and its costs give the objective gap to IPOPT's solution on the same states.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_smg.control.controllers import (
    Observation,
    RobotSetup,
    StepInfo,
    make_controller,
    params_type,
)
from mpc_smg.control.controllers.mpc_cbf import MpcCbfController
from mpc_smg.control.nlp import NlpBackend, NlpResult
from mpc_smg.errors import SmgError
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import Scenario
from mpc_smg.sim import Rollout, simulate

__all__ = ["COST_FLOOR_SHARE", "EPISODE_BUDGET_S", "OUTCOMES", "ClosedLoopRun", "NlpCall", "Replay",
           "replay", "run_closed_loop"]

OUTCOMES = ("success", "collision", "deadlock", "timeout")
"""An episode's exactly-one outcome, as :func:`mpc_smg.metrics.compute_metrics` defines it."""

EPISODE_BUDGET_S = 300.0
"""s of wall time after which an episode is stopped: a back-end that needs more to drive one
episode (sqp-qrqp at long horizons, failing step after step at 100 iterations each) is too slow
to use, and must not hold the report for hours. Its solves so far stay in the figures."""

COST_FLOOR_SHARE = 0.01
"""The relative gap divides by at least this share of the replay's median |IPOPT cost|. A robot
at rest near its goal has a cost of ~1e-5, of either sign (interior-point solvers end with slacks
just below their zero bound, which the 1e3 L1 weight turns into negative cost): relative to such
a cost, a difference of 1e-5 would read as a gap of 100 %."""


@dataclass(frozen=True)
class NlpCall:
    """One NLP solve as a controller posed it, and how long it took."""

    robot: int
    first: bool
    """The step's first solve (the problem as posed), not a re-solve."""
    x0: np.ndarray
    thetas: np.ndarray
    x_guess: np.ndarray
    u_guess: np.ndarray
    seconds: float
    result: NlpResult


class _TimedBackend:
    """Times and records every ``solve`` of the back-end it wraps."""

    def __init__(self, inner: NlpBackend, robot: int, calls: list[NlpCall]) -> None:
        self.name = inner.name
        self.inner, self._robot, self._calls = inner, robot, calls
        self.first = True

    def solve(self, x0: np.ndarray, thetas: np.ndarray, x_guess: np.ndarray,
              u_guess: np.ndarray) -> NlpResult:
        t0 = time.perf_counter()
        result = self.inner.solve(x0, thetas, x_guess, u_guess)
        seconds = time.perf_counter() - t0
        self._calls.append(NlpCall(self._robot, self.first, x0.copy(), thetas.copy(),
                                   x_guess.copy(), u_guess.copy(), seconds, result))
        self.first = False
        return result


class _Recorded:
    """A controller whose back-end is wrapped in :class:`_TimedBackend` once it is set up."""

    def __init__(self, inner: MpcCbfController, robot: int, calls: list[NlpCall]) -> None:
        self.name = inner.name
        self.inner, self._robot, self._calls = inner, robot, calls
        self.backend: NlpBackend | None = None
        self._timed: _TimedBackend | None = None

    def reset(self, setup: RobotSetup) -> None:
        self.inner.reset(setup)
        self.backend = self.inner.backend
        self._timed = _TimedBackend(self.inner.backend, self._robot, self._calls)
        self.inner.backend = self._timed

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        assert self._timed is not None  # simulate() resets before it acts
        self._timed.first = True
        return self.inner.act(obs)


@dataclass
class ClosedLoopRun:
    """One episode of ``controller`` with every robot on ``backend`` (or why it did not run)."""

    controller: str
    backend: str
    horizon: int
    reason: str | None = None
    """Why the episode has no outcome (the back-end failed to load or to build, or it was
    stopped for exceeding the time budget), else ``None``."""
    calls: list[NlpCall] = field(default_factory=list)
    rollout: Rollout | None = None
    metrics: dict[str, Any] | None = None
    """:meth:`~mpc_smg.metrics.EpisodeMetrics.to_json_dict` of the episode."""
    backends: list[NlpBackend] = field(default_factory=list)
    """Each robot's built back-end, kept for :func:`replay`."""

    @property
    def solve_ms(self) -> np.ndarray:
        """(steps,) NLP time of each robot-step (all its solves), ms."""
        starts = [k for k, c in enumerate(self.calls) if c.first]
        seconds = np.array([c.seconds for c in self.calls])
        return np.add.reduceat(seconds, starts) * 1e3 if starts else np.zeros(0)

    @property
    def first_calls(self) -> list[NlpCall]:
        return [c for c in self.calls if c.first]

    @property
    def failed_share(self) -> float | None:
        """Share of robot-steps whose problem as posed was not solved to success."""
        first = self.first_calls
        return float(np.mean([not c.result.success for c in first])) if first else None

    @property
    def outcome(self) -> str | None:
        if self.metrics is None:
            return None
        return next(name for name in OUTCOMES if self.metrics[name])

    @property
    def setup_s(self) -> float | None:
        return None if self.rollout is None else float(np.max(self.rollout.setup_times))


class _OverBudget(Exception):
    """Raised from the simulator's progress hook to stop an episode."""


def run_closed_loop(scenario: Scenario, controller: str, backend: str, horizon: int,
                    budget_s: float = EPISODE_BUDGET_S) -> ClosedLoopRun:
    """Run one episode; a back-end that fails to load or build, or that needs more than
    ``budget_s`` of wall time, is returned with the reason (and, if stopped, its solves)."""
    run = ClosedLoopRun(controller, backend, horizon)
    params = params_type(controller)(horizon=horizon)
    recorded = []
    for i in range(scenario.n_agents):
        ctrl = make_controller(controller, params, backend=backend)
        if not isinstance(ctrl, MpcCbfController):
            raise SmgError(f"controller {controller!r} has no NLP back-end to measure")
        recorded.append(_Recorded(ctrl, i, run.calls))
    start = time.perf_counter()

    def check_budget(step: int, total: int) -> None:
        elapsed = time.perf_counter() - start
        if elapsed > budget_s:
            raise _OverBudget(f"stopped after {elapsed:.0f} s at step {step} of {total} "
                              f"(budget {budget_s:.0f} s): too slow")

    try:
        run.rollout = simulate(scenario, recorded, progress=check_budget)
    except _OverBudget as exc:
        run.reason = str(exc)
        return run
    except (SmgError, RuntimeError) as exc:  # CasADi reports a plugin that fails as RuntimeError
        run.reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        run.calls.clear()
        return run
    run.metrics = compute_metrics(run.rollout, None).to_json_dict()
    run.backends = [r.backend for r in recorded if r.backend is not None]
    return run


@dataclass
class Replay:
    """The reference episode's problems solved again by one back-end."""

    backend: str
    horizon: int
    solve_ms: np.ndarray
    success: np.ndarray
    cost: np.ndarray
    rel_gap: np.ndarray
    """(cost - cost_IPOPT) / max(|cost_IPOPT|, COST_FLOOR_SHARE median |cost_IPOPT|) where
    both succeeded, else NaN."""

    @property
    def failed_share(self) -> float:
        return float(np.mean(~self.success)) if self.success.size else 0.0


def replay(reference: ClosedLoopRun, runs: list[ClosedLoopRun]) -> list[Replay]:
    """Solve ``reference``'s problems as posed with every run's back-ends, interleaved.

    Robot ``i``'s problems go to robot ``i``'s back-end of each run, built for its own OCP.
    ``reference`` must be an IPOPT run, whose back-end is among ``runs``; its re-solve gives the
    costs the gaps are measured against.
    """
    usable = [r for r in runs if r.backends]
    calls = reference.first_calls
    ms = np.zeros((len(usable), len(calls)))
    ok = np.zeros((len(usable), len(calls)), dtype=bool)
    cost = np.full((len(usable), len(calls)), np.nan)
    for k, call in enumerate(calls):
        for offset in range(len(usable)):
            b = (k + offset) % len(usable)
            backend = usable[b].backends[call.robot]
            t0 = time.perf_counter()
            result = backend.solve(call.x0, call.thetas, call.x_guess, call.u_guess)
            ms[b, k] = (time.perf_counter() - t0) * 1e3
            ok[b, k] = result.success
            cost[b, k] = result.cost
    ref = next(b for b, r in enumerate(usable) if r.backend == reference.backend)
    scale = np.abs(cost[ref][ok[ref]])
    floor = COST_FLOOR_SHARE * float(np.median(scale)) if scale.size else 1.0
    denom = np.maximum(np.abs(cost[ref]), max(floor, 1e-12))
    out = []
    for b, run in enumerate(usable):
        both = ok[b] & ok[ref]
        gap = np.where(both, (cost[b] - cost[ref]) / denom, np.nan)
        out.append(Replay(run.backend, reference.horizon, ms[b], ok[b], cost[b], gap))
    return out
