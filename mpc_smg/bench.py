"""Benchmarks: figures and ratios printed side by side from one run (never a timed test)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_smg.control.controllers import make_controller
from mpc_smg.control.nlp import backend_availability
from mpc_smg.errors import SolverUnavailable
from mpc_smg.scenario import Scenario
from mpc_smg.sim import simulate

__all__ = ["BackendTiming", "bench_expert"]


@dataclass(frozen=True)
class BackendTiming:
    """Per-step solve times (ms) of one back-end over one closed-loop episode."""

    controller: str
    backend: str
    median_ms: float | None
    p95_ms: float | None
    setup_s: float | None
    steps: int
    failed_share: float | None
    note: str = ""


def bench_expert(scenario: Scenario, controller: str, backends: list[str],
                 params: object | None = None) -> list[BackendTiming]:
    """Run ``scenario`` once per back-end; unavailable back-ends are listed with the reason."""
    available = backend_availability()
    out = []
    for name in backends:
        reason = available.get(name, f"unknown back-end {name!r}")
        if reason is not None:
            out.append(BackendTiming(controller, name, None, None, None, 0, None, reason))
            continue
        try:
            ctrls = [make_controller(controller, params, backend=name)  # type: ignore[arg-type]
                     for _ in range(scenario.n_agents)]
            rollout = simulate(scenario, ctrls)
        except SolverUnavailable as exc:
            out.append(BackendTiming(controller, name, None, None, None, 0, None, str(exc)))
            continue
        ms = rollout.solve_times.ravel() * 1e3
        out.append(BackendTiming(
            controller, name, float(np.median(ms)), float(np.percentile(ms, 95)),
            float(np.max(rollout.setup_times)), int(ms.size),
            float(np.mean(rollout.fallback.ravel() != 0))))
    return out
