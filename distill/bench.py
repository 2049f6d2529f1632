"""``smg bench distilled``: the expert, the distilled controller's reference path and its fast
path, per robot-step, side by side in one process, and the fast path's batched throughput.

Per scene (the doorway and the intersection by default), timed as the simulator times every
controller call (one robot, one step, wall clock, set-up apart), over ``repeats`` episodes each:

* the expert (SMG-CBF) with each requested NLP back-end; the fastest is the ratios' baseline;
* the reference path (:mod:`distill.runtime`: the Python extractor, the network, the shield's
  QPs through qpsolvers with the model's back-end, PIQP by default);
* the fast path (:mod:`distill.fast`: compiled features, shield and invariant);
* batched rollouts (:func:`distill.fast.batch.simulate_batch`) of ``K`` copies of the scene in
  lockstep: robot-steps per second of the stepping loop (set-up and the rollouts' assembly
  apart);
* where the reference's time goes: the median of its stages, replayed on the episode's
  observations with a clock between them (features and QP terms, forward pass, the first
  stage's QP build, its solve, the invariant's check of its answer, the whole shield), and the
  solve again with PIQP's native API on a preallocated solver (the same problem, padded to a
  fixed row count: what qpsolvers' per-call set-up costs).

On a machine shared with other jobs the wall times include waiting for a core: the command
prints the load average (``os.getloadavg``) before and after, and figures are worth comparing
only at a low load.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from distill.export import ModelFile
from distill.fast.batch import simulate_batch
from distill.runtime import (
    KINDS,
    BarrierNetController,
    LiveNetController,
    Policy,
    make_distilled,
)
from mpc_smg.control.controllers import make_controller
from mpc_smg.control.controllers.base import Observation, RobotSetup, StepInfo
from mpc_smg.control.nlp import backend_availability
from mpc_smg.control.safety import DEFAULT_QP_SOLVER, QP_SOLVER_OPTIONS, solve
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import Scenario
from mpc_smg.sim import simulate

__all__ = ["BATCH_SIZES", "NativePiqp", "SceneBench", "Timing", "bench_distilled"]

BATCH_SIZES = (1, 8, 64)
"""Episodes stepped in lockstep for the batched throughput."""


@dataclass(frozen=True)
class Timing:
    """Wall time of one controller call (one robot, one step), ms, over ``steps`` calls."""

    median_ms: float
    p95_ms: float
    steps: int

    @classmethod
    def of(cls, seconds: np.ndarray) -> Timing:
        ms = np.asarray(seconds, float).ravel() * 1e3
        return cls(float(np.median(ms)), float(np.percentile(ms, 95)), int(ms.size))


@dataclass
class SceneBench:
    """One scene's figures (:meth:`to_json`: what ``--json`` writes per scenario name)."""

    scenario: str
    expert: dict[str, Timing | str]
    """Per NLP back-end: its timing, or why it is not available."""
    reference: Timing
    fast: Timing
    batched_steps_per_s: dict[int, float]
    breakdown_us: dict[str, float] = field(default_factory=dict)
    outcomes: dict[str, str] = field(default_factory=dict)
    """The episode's outcome on each path (the same scene, the same outcome)."""

    @property
    def fastest_expert(self) -> tuple[str, Timing] | None:
        timed = [(k, v) for k, v in self.expert.items() if isinstance(v, Timing)]
        return min(timed, key=lambda kv: kv[1].median_ms) if timed else None

    def ratio(self, path: Timing) -> float | None:
        """The fastest expert's median over ``path``'s."""
        best = self.fastest_expert
        return None if best is None else best[1].median_ms / path.median_ms

    def to_json(self) -> dict[str, Any]:
        best = self.fastest_expert
        return {
            "expert_ms": None if best is None else best[1].median_ms,
            "expert_p95_ms": None if best is None else best[1].p95_ms,
            "expert_backend": None if best is None else best[0],
            "reference_ms": self.reference.median_ms, "reference_p95_ms": self.reference.p95_ms,
            "fast_ms": self.fast.median_ms, "fast_p95_ms": self.fast.p95_ms,
            "ratio_fast": self.ratio(self.fast), "ratio_reference": self.ratio(self.reference),
            "batched_steps_per_s": {str(k): v for k, v in self.batched_steps_per_s.items()},
            "reference_breakdown_us": self.breakdown_us, "outcomes": self.outcomes,
        }


class NativePiqp:
    """PIQP's dense solver, set up once and updated per step with a step's ``qpsolvers.Problem``.

    The problem's rows are padded to ``n_rows`` with inactive rows (``0 u <= 1``) so that the
    solver's dimensions never change.
    """

    def __init__(self, n_rows: int, options: dict[str, float]) -> None:
        import piqp

        self.n = n_rows
        self.G = np.zeros((n_rows, 2), order="F")
        self.h = np.ones(n_rows)
        self.solver = piqp.DenseSolver()
        self.solver.settings.verbose = False
        for k, v in options.items():
            setattr(self.solver.settings, k, v)
        self.solver.setup(np.eye(2, order="F"), np.zeros(2), None, None, self.G, None, self.h,
                          -np.ones(2), np.ones(2))
        self._ok = piqp.PIQP_SOLVED

    def solve(self, problem: object) -> np.ndarray | None:
        G, h = problem.G, problem.h  # type: ignore[attr-defined]
        m = 0 if G is None else len(h)
        if m > self.n:
            return None
        self.G[:] = 0.0
        self.h[:] = 1.0
        if m:
            self.G[:m] = G
            self.h[:m] = h
        self.solver.update(c=problem.q, G=self.G, h_u=self.h,  # type: ignore[attr-defined]
                           x_l=problem.lb, x_u=problem.ub)  # type: ignore[attr-defined]
        status = self.solver.solve()
        if status != self._ok:
            return None
        return np.clip(self.solver.result.x, problem.lb, problem.ub)  # type: ignore[attr-defined]


class _Recorder:
    """Wraps a controller: keeps its observations (for the replays)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = inner.name
        self.observations: list[Observation] = []

    def reset(self, setup: RobotSetup) -> None:
        self.setup = setup
        self.inner.reset(setup)

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        self.observations.append(obs)
        return self.inner.act(obs)


def _replay(policy: Policy, setup: RobotSetup, observations: list[Observation],
            native: NativePiqp | None) -> dict[str, list[float]]:
    """Time the parts of every step of one robot's episode (µs): features and QP terms, forward
    pass, the first stage's QP build and solve (``native``: on PIQP's own API), the invariant's
    check of that stage's answer, and the whole shield (every stage it runs, each solved and
    checked against the invariant)."""
    runtime = LiveNetController(model=policy.model) if policy.model.kind == "livenet" else (
        BarrierNetController(model=policy.model))
    runtime.reset(setup)  # the runtime's own set-up: map, invariant, extractor
    ext = runtime.extractor
    assert ext is not None
    first = policy.stages[0]
    u_prev = np.zeros(2)
    clock = time.perf_counter
    out: dict[str, list[float]] = {"features": [], "forward": [], "build": [], "solve": [],
                                   "check": [], "shield": []}
    roles: dict[int, bool] = {}
    for obs in observations:
        t0 = clock()
        z, terms = ext(obs, u_prev)
        t1 = clock()
        u_ref, p = policy.outputs(z)
        t2 = clock()
        qp = policy.stage_qp(first, u_ref, p, terms)
        t3 = clock()
        answer = None
        if native is not None:
            native.solve(qp.problem())
        else:
            answer = solve(qp, policy.qp_solver).u
        t4 = clock()
        if policy.qp.liveness:
            roles = dict(ext.memory.roles)  # as the controller passes them
        if native is None and answer is not None:
            t = clock()
            runtime.invariant.holds_after(obs.state, answer, obs.others, roles)
            out["check"].append((clock() - t) * 1e6)
        t5 = clock()
        u_prev = policy.shield(u_ref, p, terms, lambda u, o=obs, d=roles: runtime.invariant
                               .holds_after(o.state, u, o.others, d)).u
        t6 = clock()
        for k, dt in (("features", t1 - t0), ("forward", t2 - t1), ("build", t3 - t2),
                      ("solve", t4 - t3), ("shield", t6 - t5)):
            out[k].append(dt * 1e6)
    return out



def _episodes(scenario: Scenario, make: Callable[[], Any], repeats: int
              ) -> tuple[Timing, list[_Recorder], str]:
    """``repeats`` closed-loop episodes: the pooled per-call times, the last episode's
    recorders and its outcome."""
    times: list[np.ndarray] = []
    for _ in range(repeats):
        recs = [_Recorder(make()) for _ in scenario.agents]
        rollout = simulate(scenario, recs)
        times.append(rollout.solve_times.ravel())
    return Timing.of(np.concatenate(times)), recs, compute_metrics(rollout, None).outcome


def _batched(scenario: Scenario, model: ModelFile, k: int) -> float:
    """Robot-steps per second of the lockstep loop over ``k`` copies of ``scenario``."""
    simulate_batch([scenario] * k, model)  # the set-up of this size, out of the clock
    rollouts = simulate_batch([scenario] * k, model)
    steps = sum(r.solve_times.size for r in rollouts)
    return steps / float(sum(r.solve_times.sum() for r in rollouts))


def bench_distilled(scenario: Scenario, kind: str = "livenet", model: Path | None = None,
                    backends: list[str] | None = None, qp_solver: str = DEFAULT_QP_SOLVER,
                    repeats: int = 3, batch_sizes: tuple[int, ...] = BATCH_SIZES) -> SceneBench:
    """The expert's back-ends, the reference path and the fast path on ``scenario``."""
    available = backend_availability()
    expert: dict[str, Timing | str] = {}
    outcomes: dict[str, str] = {}
    for name in backends or ["fatrop"]:
        reason = available.get(name, f"unknown back-end {name!r}")
        if reason is not None:
            expert[name] = reason
            continue
        expert[name], _, outcomes[f"smg-cbf {name}"] = _episodes(
            scenario, lambda b=name: make_controller("smg-cbf", None, backend=b), repeats)
    params = KINDS[kind][1](model=None if model is None else str(model), qp_solver=qp_solver)
    reference, recs, outcomes[f"{kind} reference"] = _episodes(
        scenario, lambda: make_distilled(kind, params), repeats)
    fast, _, outcomes[f"{kind} fast"] = _episodes(
        scenario, lambda: make_distilled(kind, params, runtime="fast"), repeats)
    policy = recs[0].inner.policy
    breakdown: dict[str, list[float]] = {}
    n_rows = policy.model.features.n_obstacle_rows + policy.model.features.n_robots
    native = NativePiqp(n_rows, QP_SOLVER_OPTIONS["piqp"])
    for label, solver in (("", None), (" (PIQP native API)", native)):
        for _ in range(repeats):
            for rec in recs:
                for k, v in _replay(policy, rec.setup, rec.observations, solver).items():
                    if solver is None or k == "solve":
                        breakdown.setdefault(k + label, []).extend(v)
    batched = {k: _batched(scenario, policy.model, k) for k in batch_sizes}
    return SceneBench(scenario.name, expert, reference, fast, batched,
                      {k: float(np.median(v)) for k, v in breakdown.items()}, outcomes)
