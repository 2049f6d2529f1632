r"""The distilled controller's per-step QP, recorded from closed-loop states and timed per solver.

Recording (:func:`closed_loop_qps`): at every step and robot of an expert's rollout, the QP a
distilled controller would solve there, built by :func:`mpc_smg.control.safety.step_qp` from the
same barrier and liveness rows the toolbox uses everywhere, with ``u_ref`` the expert's applied
input and, in a second set, that input perturbed (so that rows are active more often). The bench
(:func:`bench_qps`) takes any list of ``qpsolvers.Problem``: LiveNet's own QPs can be fed to it.

Reference: the exact solver of :mod:`mpc_smg.control.safety.qp`
(:func:`mpc_smg.control.safety.solve_exact`).
"""

from __future__ import annotations

import gc
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import qpsolvers

from mpc_smg.control.safety import (
    StepQp,
    control_bounds,
    hocbf_rows,
    liveness_rows,
    solve_exact,
    step_qp,
)
from mpc_smg.model.barriers import obstacle_barrier_terms
from mpc_smg.model.geometry import merge_circle_chains
from mpc_smg.model.liveness import decide_order, liveness_terms
from mpc_smg.reports.qp_native import NATIVE
from mpc_smg.sim import Rollout

__all__ = [
    "CHUNK",
    "TOLERANCE_LADDER",
    "WRONG_ANSWER",
    "QpBench",
    "QpRun",
    "bench_qps",
    "closed_loop_qps",
    "exact_qp_2d",
]

CHUNK = 16
"""Problems a solver runs back to back in the timing pass. Interleaving solvers call by call
instead measures them with cold caches, 2-3x slower on this QP; a chunk keeps what a control
loop that calls one solver keeps warm, and still spreads the machine's load over all solvers."""

WRONG_ANSWER = 1e-4
"""Largest acceptable |u - u_exact| (rad/s, m/s^2): 0.1 % of the doorway's a_max of 0.1 m/s^2."""

TOLERANCE_LADDER: dict[str, list[dict[str, Any]]] = {
    "proxqp": [{"eps_abs": 1e-6, "eps_rel": 0.0}, {"eps_abs": 1e-9, "eps_rel": 0.0}],
    "osqp": [{"eps_abs": 1e-6, "eps_rel": 0.0}, {"eps_abs": 1e-9, "eps_rel": 0.0,
                                                 "polishing": True}],
    "piqp": [{"eps_abs": 1e-9, "eps_rel": 0.0}],
    "clarabel": [{"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}],
    "daqp": [{"primal_tol": 1e-9}],
}
"""Settings tried in order, under each solver's own names, when its defaults give wrong answers."""


def exact_qp_2d(problem: qpsolvers.Problem) -> np.ndarray | None:
    """The exact solution of a two-variable QP (``P = I``, a box, no equality rows), or ``None``
    if it is infeasible: :func:`mpc_smg.control.safety.solve_exact`."""
    return solve_exact(StepQp.from_problem(problem))


def closed_loop_qps(rollout: Rollout, v_floor: float, p1: float = 1.0, p2: float = 1.0,
                    p_live: float = 1.0, perturbation: float = 0.5, seed: int = 0
                    ) -> list[qpsolvers.Problem]:
    """The distilled controller's QP at every step and robot of ``rollout``.

    Ordered robot by robot, step by step (the order one robot's controller meets them, so warm
    starts carry over as in deployment): first with ``u_ref`` the applied input, then again with
    ``u_ref`` perturbed by ``perturbation`` times the actuator limits (Gaussian, seeded).
    """
    scen = rollout.scenario
    lim, dt = scen.limits, scen.dt
    caps = merge_circle_chains(scen.capsules())
    radii = scen.radii()
    rng = np.random.default_rng(seed)
    scale = perturbation * np.array([lim.omega_max, lim.a_max])
    applied: list[qpsolvers.Problem] = []
    perturbed: list[qpsolvers.Problem] = []
    for i in range(scen.n_agents):
        for t in range(rollout.n_steps):
            full = np.column_stack([rollout.states[t], radii])
            ego, others = full[i], np.delete(full, i, axis=0)
            terms = obstacle_barrier_terms(ego[:4], float(radii[i]), caps, others)
            conflicts = [c for c in (decide_order(ego, o, v_floor) for o in others)
                         if c is not None]
            lts = [liveness_terms(c, float(ego[3]), v_floor) for c in conflicts]
            G, h = hocbf_rows(terms.b, terms.lf, terms.lf2, terms.lglf, p1, p2)
            if lts:
                G_l, h_l = liveness_rows(np.array([x.b for x in lts]),
                                         np.array([x.lf for x in lts]),
                                         np.array([x.lg for x in lts]),
                                         np.array([x.delta for x in lts]), p_live, p_live, 0.0)
                G, h = np.concatenate([G, G_l]), np.concatenate([h, h_l])
            lb, ub = control_bounds(float(ego[3]), dt, lim)
            u = rollout.controls[t, i]
            applied.append(step_qp(u, G, h, lb, ub).problem())
            perturbed.append(step_qp(u + scale * rng.standard_normal(2), G, h, lb,
                                     ub).problem())
    return applied + perturbed


@dataclass
class QpRun:
    """One solver, one option set, one path (``qpsolvers`` or ``native``), over every problem."""

    solver: str
    options: dict[str, Any]
    path: str
    reuse: str
    times_ms: np.ndarray
    """(n,) wall time of each call, ms."""
    errors: np.ndarray
    """(n,) max |u - u_exact| where both have a solution, NaN elsewhere."""
    no_answer: int
    """Problems with a solution that the solver returned none for."""
    false_answer: int
    """Infeasible problems the solver returned a solution for."""

    @property
    def max_error(self) -> float | None:
        finite = self.errors[np.isfinite(self.errors)]
        return float(finite.max()) if finite.size else None

    @property
    def correct(self) -> bool:
        """No failure, and every answer within :data:`WRONG_ANSWER`."""
        worst = self.max_error
        return (self.no_answer == 0 and self.false_answer == 0
                and (worst is None or worst <= WRONG_ANSWER))

    @property
    def label(self) -> str:
        opts = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                         for k, v in self.options.items())
        return f"{self.solver} ({opts})" if opts else self.solver


@dataclass
class QpBench:
    """Every run of :func:`bench_qps`, and which solvers' defaults were wrong and what fixed it."""

    n_problems: int
    n_infeasible: int
    runs: list[QpRun]
    fixes: dict[str, dict[str, Any] | None] = field(default_factory=dict)
    """Solver whose defaults gave wrong answers -> the first ladder setting that was right
    (``None``: none was)."""
    default_errors: dict[str, float | None] = field(default_factory=dict)
    """Max error of every solver at its defaults (the accuracy pass)."""
    no_native: list[str] = field(default_factory=list)
    """Installed ``qpsolvers`` back-ends this report has no native adapter for."""


Solve = Callable[[qpsolvers.Problem], np.ndarray | None]


def _through_qpsolvers(solver: str, options: dict[str, Any]) -> Solve:
    def solve(problem: qpsolvers.Problem) -> np.ndarray | None:
        sol = qpsolvers.solve_problem(problem, solver=solver, **options)
        return sol.x if sol.found and sol.x is not None else None

    return solve


def _score(answers: Sequence[np.ndarray | None], exact: Sequence[np.ndarray | None]
           ) -> tuple[np.ndarray, int, int]:
    errors = np.full(len(exact), np.nan)
    no_answer = false_answer = 0
    for k, (x, ref) in enumerate(zip(answers, exact, strict=True)):
        if x is not None and not np.all(np.isfinite(x)):
            x = None
        if ref is None:
            false_answer += x is not None
        elif x is None:
            no_answer += 1
        else:
            errors[k] = float(np.max(np.abs(x - ref)))
    return errors, no_answer, false_answer


def _accuracy(solver: str, options: dict[str, Any], problems: Sequence[qpsolvers.Problem],
              exact: Sequence[np.ndarray | None]) -> QpRun:
    solve = _through_qpsolvers(solver, options)
    errors, no_ans, false_ans = _score([solve(p) for p in problems], exact)
    return QpRun(solver, options, "qpsolvers", "-", np.zeros(0), errors, no_ans, false_ans)


def bench_qps(problems: Sequence[qpsolvers.Problem], solvers: Sequence[str] | None = None,
              progress: Callable[[str], None] | None = None) -> QpBench:
    """Time every solver on ``problems`` through ``qpsolvers`` and natively, and score it.

    First an accuracy pass at defaults; a solver that is wrong there climbs its
    :data:`TOLERANCE_LADDER` until right. Then the timing pass: :data:`CHUNK` problems at a
    time, every configuration in turn over the chunk (the order rotated from chunk to chunk, so
    the load of a shared machine hits all alike), with the garbage collector paused so that its
    pauses land on no one solver.
    """
    for k, p in enumerate(problems):
        if p.q.shape != (2,) or p.A is not None or p.lb is None or p.ub is None:
            raise ValueError(f"problems[{k}]: expected 2 variables, a box and no equality rows "
                             "(as mpc_smg.control.safety.step_qp makes)")
    names = list(qpsolvers.available_solvers if solvers is None else solvers)
    exact = [exact_qp_2d(p) for p in problems]
    bench = QpBench(len(problems), sum(x is None for x in exact), [],
                    no_native=[s for s in names if s not in NATIVE])
    configs: list[tuple[str, dict[str, Any]]] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # qpsolvers warns on every dense -> sparse conversion
        for name in names:
            run = _accuracy(name, {}, problems, exact)
            bench.default_errors[name] = run.max_error
            configs.append((name, {}))
            if run.correct:
                continue
            bench.fixes[name] = None
            for options in TOLERANCE_LADDER.get(name, []):
                if progress is not None:
                    progress(f"qp: {name} defaults are wrong, trying {options}")
                if _accuracy(name, options, problems, exact).correct:
                    bench.fixes[name] = options
                    configs.append((name, options))
                    break
        bench.runs = _timing_pass(configs, problems, exact)
    return bench


def _timing_pass(configs: list[tuple[str, dict[str, Any]]],
                 problems: Sequence[qpsolvers.Problem],
                 exact: Sequence[np.ndarray | None]) -> list[QpRun]:
    paths: list[tuple[str, dict[str, Any], str, str, Solve]] = []
    for name, options in configs:
        paths.append((name, options, "qpsolvers", "-", _through_qpsolvers(name, options)))
        if name in NATIVE:
            native = NATIVE[name](options)
            paths.append((name, options, "native", native.reuse, native.solve))
    times = np.zeros((len(paths), len(problems)))
    answers: list[list[np.ndarray | None]] = [[] for _ in paths]
    for _, _, _, _, solve in paths:  # warm-up: imports, first allocations
        solve(problems[0])
    gc.disable()
    try:
        for chunk, start in enumerate(range(0, len(problems), CHUNK)):
            for offset in range(len(paths)):
                c = (chunk + offset) % len(paths)
                solve = paths[c][4]
                for k in range(start, min(start + CHUNK, len(problems))):
                    t0 = time.perf_counter()
                    x = solve(problems[k])
                    times[c, k] = time.perf_counter() - t0
                    answers[c].append(x)
    finally:
        gc.enable()
    runs = []
    for c, (name, options, path, reuse, _) in enumerate(paths):
        errors, no_ans, false_ans = _score(answers[c], exact)
        runs.append(QpRun(name, options, path, reuse, times[c] * 1e3, errors, no_ans,
                          false_ans))
    return runs
