"""``smg report solvers``: which NLP and QP back-ends to use, measured on the user's scenario.

:func:`build_solver_report` runs everything and returns a :class:`SolverReport`; the files are
written by :mod:`mpc_smg.reports.report_md`. Per horizon, every registered NLP back-end runs the
closed loop with each expert controller, then the first controller's IPOPT episode is replayed on
every back-end (:mod:`mpc_smg.reports.nlp_bench`). The QPs of the distilled controller are
recorded from the first horizon's IPOPT episode of that controller and solved by every installed
``qpsolvers`` back-end (:mod:`mpc_smg.reports.qp_bench`). The recommendation is computed from
these figures by :func:`recommend`.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import qpsolvers

from mpc_smg.control.controllers import SmgCbfParams
from mpc_smg.control.nlp import BACKENDS, DEFAULT_BACKEND, backend_availability
from mpc_smg.control.safety import DEFAULT_QP_SOLVER
from mpc_smg.reports.nlp_bench import (
    EPISODE_BUDGET_S,
    ClosedLoopRun,
    Replay,
    replay,
    run_closed_loop,
)
from mpc_smg.reports.qp_bench import QpBench, QpRun, bench_qps, closed_loop_qps
from mpc_smg.scenario import Scenario

__all__ = ["QP_DISTRIBUTIONS", "REFERENCE_BACKEND", "SolverReport", "build_solver_report",
           "machine_info", "package_versions", "recommend"]

REFERENCE_BACKEND = "ipopt"
"""The back-end whose episode is replayed and whose costs the objective gaps refer to."""

QP_DISTRIBUTIONS = {"proxqp": "proxsuite", "highs": "highspy", "qpalm": "qpalm",
                    "qpoases": "qpoases", "scs": "scs", "ecos": "ecos", "cvxopt": "cvxopt",
                    "hpipm": "hpipm_python", "mosek": "mosek", "gurobi": "gurobipy"}
"""``qpsolvers`` solver name -> its Python distribution, where the two differ."""


def machine_info() -> dict[str, Any]:
    """What the timings were taken on."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f
                        if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"platform": platform.platform(), "machine": platform.machine(), "cpu": cpu,
            "cpu_count": os.cpu_count(),
            "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else os.cpu_count(),
            "python": platform.python_version(),
            "python_implementation": platform.python_implementation()}


def _version(distribution: str) -> str:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def package_versions() -> dict[str, str]:
    """Versions of the NLP stack and of every installed ``qpsolvers`` back-end."""
    names = ["casadi", "do-mpc", "qpsolvers", "numpy", "scipy"]
    names += [QP_DISTRIBUTIONS.get(s, s) for s in qpsolvers.available_solvers]
    return {name: _version(name) for name in dict.fromkeys(names)}


@dataclass
class SolverReport:
    """Everything the report shows, as measured."""

    scenario: str
    horizons: list[int]
    controllers: list[str]
    steps: int | None
    machine: dict[str, Any]
    packages: dict[str, str]
    availability: dict[str, str | None]
    runs: list[ClosedLoopRun] = field(default_factory=list)
    replays: list[Replay] = field(default_factory=list)
    replay_notes: dict[int, str] = field(default_factory=dict)
    """Horizon -> why its replay is missing."""
    qp: QpBench | None = None
    qp_note: str = ""
    recommendation: dict[str, Any] = field(default_factory=dict)


def build_solver_report(scenario: Scenario, horizons: Sequence[int] = (6, 10, 20),
                        controllers: Sequence[str] = ("smg-cbf", "mpc-cbf"),
                        steps: int | None = None, budget_s: float = EPISODE_BUDGET_S,
                        progress: Callable[[str], None] | None = None) -> SolverReport:
    """Measure every back-end on ``scenario`` (at most ``steps`` control steps and ``budget_s``
    of wall time per episode)."""
    def say(text: str) -> None:
        if progress is not None:
            progress(text)

    if steps is not None:
        scenario = scenario.with_overrides(duration=steps * scenario.dt)
    report = SolverReport(scenario.name, list(horizons), list(controllers), steps,
                          machine_info(), package_versions(), backend_availability())
    qp_source = None
    for horizon in horizons:
        for controller in controllers:
            for name in BACKENDS:
                reason = report.availability[name]
                if reason is not None:
                    report.runs.append(ClosedLoopRun(controller, name, horizon, reason=reason))
                    continue
                say(f"nlp: {controller} / {name} / horizon {horizon}")
                report.runs.append(run_closed_loop(scenario, controller, name, horizon,
                                                   budget_s))
        primary = [r for r in report.runs if r.horizon == horizon
                   and r.controller == controllers[0]]
        reference = next((r for r in primary if r.backend == REFERENCE_BACKEND
                          and r.rollout is not None), None)
        stopped = [r.backend for r in primary if r.calls and r.rollout is None]
        if reference is None:
            report.replay_notes[horizon] = f"no complete {REFERENCE_BACKEND} episode to replay"
        else:
            if stopped:
                report.replay_notes[horizon] = (f"not replayed (episode stopped, too slow): "
                                                f"{', '.join(stopped)}")
            say(f"nlp: replaying {len(reference.first_calls)} problems, horizon {horizon}")
            report.replays += replay(reference, primary)
            qp_source = qp_source or reference.rollout
        for run in report.runs:
            run.backends = []  # release the solvers (do-mpc's are large)
    if qp_source is None:
        report.qp_note = f"no {REFERENCE_BACKEND} episode to record QPs from"
    else:
        problems = closed_loop_qps(qp_source, SmgCbfParams().v_floor)
        say(f"qp: {len(problems)} problems")
        report.qp = bench_qps(problems, progress=say)
    report.recommendation = recommend(report)
    return report


def _geomean(values: list[float]) -> float:
    return float(np.exp(np.mean(np.log(np.maximum(values, 1e-12)))))


def _recommend_nlp(report: SolverReport) -> dict[str, Any]:
    """Fastest back-end among those with the most successful and collision-free episodes.

    Speed is the geometric mean over horizons of the replay median (identical problems,
    interleaved), or of the closed-loop median where a horizon has no replay.
    """
    ran = [r for r in report.runs if r.metrics is not None]
    scores: dict[str, dict[str, Any]] = {}
    for name in dict.fromkeys(r.backend for r in ran):
        mine = [r for r in ran if r.backend == name]
        medians = []
        for horizon in report.horizons:
            rep = [p for p in report.replays if p.backend == name and p.horizon == horizon]
            closed = [r for r in mine if r.horizon == horizon
                      and r.controller == report.controllers[0] and r.calls]
            if rep:
                medians.append(float(np.median(rep[0].solve_ms)))
            elif closed:
                medians.append(float(np.median(closed[0].solve_ms)))
        scores[name] = {"successes": sum(r.outcome == "success" for r in mine),
                        "collision_free": sum(r.outcome != "collision" for r in mine),
                        "episodes": len(mine),
                        "speed_ms": _geomean(medians) if medians else None}
    if not scores:
        return {"backend": None, "reason": "no back-end ran", "scores": scores,
                "default": DEFAULT_BACKEND, "agrees_with_default": False}
    best = max((s["successes"], s["collision_free"]) for s in scores.values())
    candidates = [n for n, s in scores.items()
                  if (s["successes"], s["collision_free"]) == best and s["speed_ms"] is not None]
    choice = min(candidates, key=lambda n: scores[n]["speed_ms"]) if candidates else None
    lost = sorted(n for n in scores if n not in candidates)
    reason = (f"fastest of {', '.join(sorted(candidates))} ({best[0]} successful and {best[1]} "
              f"collision-free episodes each); fewer for: {', '.join(lost) or 'none'}")
    return {"backend": choice, "reason": reason, "scores": scores, "default": DEFAULT_BACKEND,
            "agrees_with_default": choice == DEFAULT_BACKEND}


def _fastest(runs: list[QpRun]) -> QpRun | None:
    correct = [r for r in runs if r.correct]
    return min(correct, key=lambda r: float(np.median(r.times_ms)), default=None)


def _recommend_qp(bench: QpBench | None) -> dict[str, Any]:
    """Fastest correct solver through ``qpsolvers`` at its defaults (a back-end for the distilled
    runtime, whose default is :data:`mpc_smg.control.safety.DEFAULT_QP_SOLVER`; the verdict and the
    experts' safety filter are the exact solver's), and fastest correct native configuration."""
    if bench is None:
        return {"qpsolvers": None, "native": None, "default": DEFAULT_QP_SOLVER,
                "agrees_with_default": False}
    via = _fastest([r for r in bench.runs if r.path == "qpsolvers" and not r.options])
    native = _fastest([r for r in bench.runs if r.path == "native"])
    return {
        "qpsolvers": None if via is None else {"solver": via.solver,
                                               "median_us": float(np.median(via.times_ms)) * 1e3},
        "native": None if native is None else {
            "solver": native.solver, "options": native.options,
            "median_us": float(np.median(native.times_ms)) * 1e3},
        "default": DEFAULT_QP_SOLVER,
        "agrees_with_default": via is not None and via.solver == DEFAULT_QP_SOLVER,
    }


def recommend(report: SolverReport) -> dict[str, Any]:
    """The recommendation, computed from the report's own figures."""
    return {"nlp": _recommend_nlp(report), "qp": _recommend_qp(report.qp)}
