"""A perturbation suite (e.g. the paper's 28 doorways): one row per configuration."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mpc_smg.oracle import oracle_row
from mpc_smg.reports.episodes import params_for, run_episode
from mpc_smg.scenarios import get_suite

__all__ = ["SuiteRow", "suite_markdown", "suite_rows"]


@dataclass(frozen=True)
class SuiteRow:
    label: str
    outcome: str
    makespan: float | None
    delta_v: float | None
    delta_path: float | None
    min_clearance: float | None
    fallback_steps: int
    tuned: bool
    oracle_T_star: float | None = None

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def suite_rows(suite: str, controller: str, params: Path | None, backend: str,
               with_oracle: bool, progress: Callable[[str], None] | None = None,
               model: Path | None = None, runtime: str | None = None) -> list[SuiteRow]:
    configs = get_suite(suite)
    lookup = params_for(controller, params, [label for label, _ in configs])
    rows = []
    for label, scenario in configs:
        chosen = lookup(label)
        m = run_episode(label, scenario, controller, chosen, backend, model, runtime).metrics
        clear = [a.min_clearance for a in m.per_agent if a.min_clearance is not None]
        t_star = oracle_row(scenario).T_star_s if with_oracle else None
        rows.append(SuiteRow(label, m.outcome, m.makespan, m.delta_v, m.delta_path,
                             min(clear) if clear else None, m.fallback_steps,
                             chosen is not None, t_star))
        if progress is not None:
            progress(label)
    return rows


def suite_markdown(suite: str, controller: str, rows: list[SuiteRow]) -> str:
    def f(x: float | None, d: int) -> str:
        return "N/A" if x is None else f"{x:.{d}f}"

    passed = sum(r.outcome == "success" for r in rows)
    lines = [f"# {suite}, {controller}: {passed}/{len(rows)} solved, "
             f"{sum(r.outcome == 'collision' for r in rows)} with a collision\n\n",
             "| configuration | outcome | makespan (s) | T* (s) | ΔV (m/s) | ΔPath (m) | "
             "min clearance (m) | fallback steps | tuned |\n"
             "|---|---|---|---|---|---|---|---|---|\n"]
    for r in rows:
        lines.append(f"| {r.label} | {r.outcome} | {f(r.makespan, 1)} | {f(r.oracle_T_star, 1)} "
                     f"| {f(r.delta_v, 4)} | {f(r.delta_path, 3)} | {f(r.min_clearance, 3)} | "
                     f"{r.fallback_steps} | {'yes' if r.tuned else 'no'} |\n")
    return "".join(lines)
