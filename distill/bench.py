"""``smg bench distilled``: the distilled controller's per-step time beside the expert's.

Both are timed in the same process on the same scenario, as the simulator times every
controller call (one robot, one step, wall clock, set-up excluded):

* the expert (SMG-CBF) once per requested NLP back-end;
* LiveNet / BarrierNet through qpsolvers (``piqp``, ``clarabel``): the whole ``act`` call;
* a breakdown of LiveNet's median step: features and QP terms, forward pass, the first shield
  stage's QP build (:meth:`distill.runtime.Policy.stage_qp`), its solve
  (:func:`mpc_smg.control.safety.solve`: the exact verdict, then the back-end); measured by
  replaying the episode's observations through the same code with a clock between the stages (the
  invariant check and later stages are left out of the breakdown);
* the same replay with PIQP's native API on a preallocated solver (the same
  ``qpsolvers.Problem``, padded to a fixed row count, ``update`` + ``solve``): the "native"
  row. qpsolvers already hands the dense ``P`` to PIQP's dense solver; what the native row skips
  is the solver object, its ``setup`` and qpsolvers' bookkeeping, which every qpsolvers call
  repeats. (With the padding rows its solutions differ from the runtime's by up to ~1e-6: a
  timing row, not a runtime path.)

The ratio columns are the fastest expert back-end's figure over this row's: median wall time,
and median CPU time per call. On a machine shared with other jobs the wall times include waiting
for a core; the CPU times do not, so they are the fairer comparison there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from distill.runtime import (
    BarrierNetController,
    BarrierNetParams,
    LiveNetController,
    LiveNetParams,
    Policy,
)
from mpc_smg.control.controllers import make_controller
from mpc_smg.control.controllers.base import Observation, RobotSetup, StepInfo
from mpc_smg.control.nlp import backend_availability
from mpc_smg.control.safety import QP_SOLVER_OPTIONS, solve
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import Scenario
from mpc_smg.sim import simulate

__all__ = ["BenchReport", "BenchRow", "NativePiqp", "bench_distilled"]


@dataclass(frozen=True)
class BenchRow:
    """One timed configuration. ``median_us``/``p95_us``: wall time of one controller call (one
    robot, one step); ``cpu_us``: process CPU time per call, averaged over the episode (on a
    machine shared with other jobs, wall time includes waiting for a core and CPU time does
    not); ``ratio``: the fastest expert's over this row's (median wall, and CPU)."""

    controller: str
    path: str
    median_us: float | None
    p95_us: float | None
    steps: int
    ratio: float | None = None
    note: str = ""
    cpu_us: float | None = None
    cpu_ratio: float | None = None


@dataclass
class BenchReport:
    rows: list[BenchRow]
    breakdown: dict[str, float] = field(default_factory=dict)
    outcome: str = ""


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
    """Wraps a controller: keeps its observations (for the replays) and the process CPU time
    of every ``act`` call."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = inner.name
        self.observations: list[Observation] = []
        self.cpu_us: list[float] = []

    def reset(self, setup: RobotSetup) -> None:
        self.setup = setup
        self.inner.reset(setup)

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        self.observations.append(obs)
        c0 = time.process_time()
        out = self.inner.act(obs)
        self.cpu_us.append((time.process_time() - c0) * 1e6)
        return out


def _stats(us: np.ndarray) -> tuple[float | None, float | None]:
    if not us.size:
        return None, None
    return float(np.median(us)), float(np.percentile(us, 95))


def _replay(policy: Policy, setup: RobotSetup, observations: list[Observation],
            native: NativePiqp | None) -> dict[str, list[float]]:
    """Time the stages of every step of one robot's episode."""
    runtime = LiveNetController(model=policy.model) if policy.model.kind == "livenet" else (
        BarrierNetController(model=policy.model))
    runtime.reset(setup)  # the runtime's own set-up: map, invariant, extractor
    ext = runtime.extractor
    assert ext is not None
    first = policy.stages[0]
    u_prev = np.zeros(2)
    clock = time.perf_counter
    out: dict[str, list[float]] = {"features": [], "forward": [], "build": [], "solve": [],
                                   "total": [], "cpu": []}
    for obs in observations:
        c0 = time.process_time()
        t0 = clock()
        z, terms = ext(obs, u_prev)
        t1 = clock()
        u_ref, p = policy.outputs(z)
        t2 = clock()
        qp = policy.stage_qp(first, u_ref, p, terms)
        t3 = clock()
        u = native.solve(qp.problem()) if native is not None else solve(qp, policy.qp_solver).u
        t4 = clock()
        out["cpu"].append((time.process_time() - c0) * 1e6)
        if u is None:  # the later stages are not part of the timed breakdown
            u = policy.shield(u_ref, p, terms, lambda _: True).u
        u_prev = u
        for k, dt in (("features", t1 - t0), ("forward", t2 - t1), ("build", t3 - t2),
                      ("solve", t4 - t3), ("total", t4 - t0)):
            out[k].append(dt * 1e6)
    return out


def bench_distilled(scenario: Scenario, kind: str = "livenet", model: Path | None = None,
                    backends: list[str] | None = None, qp_solvers: list[str] | None = None,
                    repeats: int = 3) -> BenchReport:
    """Expert back-ends and the distilled controller on ``scenario``, side by side."""
    rows: list[BenchRow] = []
    available = backend_availability()
    for name in backends or ["fatrop"]:
        reason = available.get(name, f"unknown back-end {name!r}")
        if reason is not None:
            rows.append(BenchRow("smg-cbf", name, None, None, 0, note=reason))
            continue
        ctrls = [_Recorder(make_controller("smg-cbf", None, backend=name))
                 for _ in scenario.agents]
        rollout = simulate(scenario, ctrls)
        med, p95 = _stats(rollout.solve_times.ravel() * 1e6)
        cpu = float(np.median(np.concatenate([c.cpu_us for c in ctrls])))
        rows.append(BenchRow("smg-cbf", name, med, p95, rollout.solve_times.size,
                             note="set-up excluded", cpu_us=cpu))
    expert = [r.median_us for r in rows if r.median_us is not None]
    fastest = min(expert) if expert else None
    expert_cpu = [r.cpu_us for r in rows if r.cpu_us is not None]
    fastest_cpu = min(expert_cpu) if expert_cpu else None

    def ratios(med: float | None, cpu: float | None) -> tuple[float | None, float | None]:
        return (None if fastest is None or not med else fastest / med,
                None if fastest_cpu is None or not cpu else fastest_cpu / cpu)
    params_type = LiveNetParams if kind == "livenet" else BarrierNetParams
    ctrl_type = LiveNetController if kind == "livenet" else BarrierNetController
    report = BenchReport(rows)
    first: list[_Recorder] | None = None
    for solver in qp_solvers or ["piqp"]:
        params = params_type(model=None if model is None else str(model),
                             qp_solver=solver)
        recs = [_Recorder(ctrl_type(params)) for _ in scenario.agents]
        times, cpus = [], []
        for _ in range(repeats):
            recs = [_Recorder(ctrl_type(params)) for _ in scenario.agents]
            rollout = simulate(scenario, recs)
            times.append(rollout.solve_times.ravel() * 1e6)
            cpus += [np.array(r.cpu_us) for r in recs]
        if first is None:
            first = recs
            m = compute_metrics(rollout, None)
            report.outcome = next(k for k in ("success", "collision", "deadlock", "timeout")
                                  if getattr(m, k))
        med, p95 = _stats(np.concatenate(times))
        cpu = float(np.median(np.concatenate(cpus)))
        r, rc = ratios(med, cpu)
        rows.append(BenchRow(kind, f"act, {solver} via qpsolvers", med, p95,
                             int(sum(t.size for t in times)), r, "", cpu, rc))
    assert first is not None
    policy = first[0].inner.policy
    n_rows = policy.model.features.n_obstacle_rows + policy.model.features.n_robots
    for label, native in (("replay, piqp via qpsolvers", None),
                          ("replay, piqp native API",
                           NativePiqp(n_rows, QP_SOLVER_OPTIONS["piqp"]))):
        stages: dict[str, list[float]] = {}
        for _ in range(repeats):
            for rec in first:
                for k, v in _replay(policy, rec.setup, rec.observations, native).items():
                    stages.setdefault(k, []).extend(v)
        cpu = float(np.median(stages.pop("cpu")))
        med, p95 = _stats(np.array(stages["total"]))
        r, rc = ratios(med, cpu)
        rows.append(BenchRow(kind, label, med, p95, len(stages["total"]), r,
                             "features + forward + build + solve", cpu, rc))
        if native is None:
            report.breakdown = {k: float(np.median(v)) for k, v in stages.items()}
        else:
            report.breakdown["solve (native)"] = float(np.median(stages["solve"]))
    return report
