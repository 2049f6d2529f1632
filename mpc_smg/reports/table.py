"""The paper's Table 1: collisions, deadlocks, makespan, delta V, delta path and cycle time per
controller and scenario over seeded perturbed runs, with the centralised optimum as the
physical-limit row."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_smg.oracle import OracleResult, oracle_row
from mpc_smg.reports import PAPER_ORDER
from mpc_smg.reports.episodes import Episode, perturb_starts, run_episode
from mpc_smg.scenario import Scenario

__all__ = ["PAPER_ORDER", "TableRow", "in_paper_order", "oracle_table_row", "table_markdown",
           "table_rows"]



def in_paper_order(rows: list[TableRow]) -> list[TableRow]:
    """``rows`` sorted by :data:`PAPER_ORDER` (other controllers after ORCA, as given), so a
    table reads like the paper's whatever order ``--controllers`` lists them in."""
    rank = {name: k for k, name in enumerate(PAPER_ORDER)}
    late = rank["oracle"] - 0.5
    return sorted(rows, key=lambda r: rank.get(r.controller, late))


def _mean_std(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"mean": None, "std": None}
    arr = np.asarray(values, dtype=float)
    return {"mean": float(arr.mean()), "std": float(arr.std())}


@dataclass(frozen=True)
class TableRow:
    """One controller on one scenario over ``runs`` runs (units: s, m/s, m, ms)."""

    scenario: str
    controller: str
    runs: int
    collisions: int
    deadlocks: int
    timeouts: int
    successes: int
    makespan: dict[str, float | None]
    delta_v: dict[str, float | None]
    delta_path: dict[str, float | None]
    cycle_time_ms: dict[str, float | None]
    """Mean and std over runs of each run's median per-step solve time."""
    fallback_steps: int
    gap: dict[str, float | None] = field(default_factory=dict)
    """To the oracle: ``makespan_s`` (mean makespan - T*) and ``delta_v_ratio``."""

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _summarise(scenario: str, controller: str, episodes: list[Episode],
               oracle: OracleResult | None) -> TableRow:
    ms = [e.metrics for e in episodes]
    ok = [m for m in ms if m.success]
    makespan = _mean_std([m.makespan for m in ok if m.makespan is not None])
    delta_v = _mean_std([m.delta_v for m in ms if m.delta_v is not None])
    gap: dict[str, float | None] = {}
    if oracle is not None and oracle.T_star_s is not None:
        gap["makespan_s"] = (None if makespan["mean"] is None
                             else makespan["mean"] - oracle.T_star_s)
        gap["delta_v_ratio"] = (None if delta_v["mean"] is None or not oracle.delta_v
                                else delta_v["mean"] / oracle.delta_v)
    return TableRow(
        scenario=scenario, controller=controller, runs=len(ms),
        collisions=sum(m.collision for m in ms), deadlocks=sum(m.deadlock for m in ms),
        timeouts=sum(m.timeout for m in ms), successes=len(ok), makespan=makespan,
        delta_v=delta_v,
        delta_path=_mean_std([m.delta_path for m in ms if m.delta_path is not None]),
        cycle_time_ms=_mean_std([m.cycle_time_ms["median"] for m in ms
                                 if m.cycle_time_ms["median"] is not None]),
        fallback_steps=sum(m.fallback_steps for m in ms), gap=gap)


def oracle_table_row(scenario: str, oracle: OracleResult) -> TableRow:
    """The oracle as a table row: one deterministic plan, no cycle time."""
    solved = oracle.T_star_s is not None
    def one(x):
        return ({"mean": x, "std": 0.0 if x is not None else None})
    return TableRow(scenario=scenario, controller="oracle", runs=1, collisions=0, deadlocks=0,
                    timeouts=0, successes=int(solved), makespan=one(oracle.T_star_s),
                    delta_v=one(oracle.delta_v), delta_path=one(oracle.delta_path),
                    cycle_time_ms={"mean": None, "std": None}, fallback_steps=0)


def table_rows(scenario: Scenario, controllers: list[str], runs: int, seed: int,
               backend: str, with_oracle: bool,
               progress: Callable[[str], None] | None = None,
               models: dict[str, Path] | None = None, runtime: str | None = None
               ) -> tuple[list[TableRow], dict[str, Episode]]:
    """Rows for one scenario, and each controller's unperturbed episode (for the figures).

    ``models``: model files of distilled controllers by name
    (:func:`mpc_smg.reports.episodes.model_for`); ``runtime``: of the controllers that have a
    choice (:func:`mpc_smg.control.controllers.runtime_options`)."""
    models = models or {}
    oracle = oracle_row(scenario) if with_oracle else None
    rows, first = [], {}
    for controller in controllers:
        episodes = []
        for run in range(runs):
            scen = perturb_starts(scenario, seed, run)
            episodes.append(run_episode(f"run{run}", scen, controller, backend=backend,
                                        model=models.get(controller), runtime=runtime))
            if progress is not None:
                progress(controller)
        first[controller] = episodes[0]
        rows.append(_summarise(scenario.name, controller, episodes, oracle))
    if oracle is not None:
        rows.append(oracle_table_row(scenario.name, oracle))
    return rows, first


def _fmt(stat: dict[str, float | None], digits: int) -> str:
    if stat.get("mean") is None:
        return "N/A"
    return f"{stat['mean']:.{digits}f} ± {stat['std'] or 0.0:.{digits}f}"


def table_markdown(rows: list[TableRow]) -> str:
    """Markdown in the paper's column and row order, plus the gap to the oracle."""
    head = ("| Method | # Collisions | # Deadlocks | Makespan (s) | ΔV (m/s) | ΔPath (m) | "
            "Cycle time (ms) | Gap: makespan (s) | Gap: ΔV ratio |\n"
            "|---|---|---|---|---|---|---|---|---|\n")
    out = []
    for scenario in dict.fromkeys(r.scenario for r in rows):
        out.append(f"\n**{scenario}**\n\n{head}")
        for r in in_paper_order([r for r in rows if r.scenario == scenario]):
            g_ms, g_dv = r.gap.get("makespan_s"), r.gap.get("delta_v_ratio")
            out.append(
                f"| {r.controller} | {r.collisions} | {r.deadlocks} | {_fmt(r.makespan, 1)} | "
                f"{_fmt(r.delta_v, 4)} | {_fmt(r.delta_path, 3)} | {_fmt(r.cycle_time_ms, 2)} | "
                f"{'N/A' if g_ms is None else f'{g_ms:+.1f}'} | "
                f"{'N/A' if g_dv is None else f'{g_dv:.2f}x'} |\n")
    return "".join(out)
