"""``smg oracle SCENARIO``: the centralized optimum of one scenario, as a table and a run folder.

Mounted by :mod:`mpc_smg.cli` through :func:`register` (the ``oracle`` entry point of
``mpc_smg.commands``). Bad input (unknown scenario, invalid
file, negative margin, a non-empty ``--out``) prints one line and exits with status 2 before
anything is written.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from mpc_smg.cli_support import console, default_out, err_console, user_errors
from mpc_smg.errors import SmgError

if TYPE_CHECKING:
    from mpc_smg.oracle import OracleResult
    from mpc_smg.scenario import Scenario

__all__ = ["oracle_table", "register"]


def register(app: typer.Typer) -> None:
    """Add the ``oracle`` command to ``app``."""
    app.command("oracle")(oracle_cmd)


@user_errors
def oracle_cmd(
    scenario: Annotated[str, typer.Argument(help="Built-in name or YAML file.")],
    margin: Annotated[float, typer.Option(help="Extra clearance beyond touching, m.")] = 0.0,
    out: Annotated[Path | None, typer.Option(
        help="Run folder (default runs/NAME-oracle-TIME).")] = None,
) -> None:
    """Minimum makespan T*, solo times and the least-speed-change plan of one scenario."""
    _run(scenario, margin, out)


def _run(name: str, margin: float, out: Path | None) -> None:
    from mpc_smg.oracle import oracle_row
    from mpc_smg.runio import staged_folder, write_json
    from mpc_smg.scenarios import get_scenario

    if not math.isfinite(margin) or margin < 0:
        raise _UsageError(f"--margin: must be a finite number >= 0, got {margin}")
    scen = get_scenario(name)
    target = out or default_out(scen.name, "oracle")
    with staged_folder(target) as folder:
        result = oracle_row(scen, margin, on_attempt=lambda a: err_console.print(
            f"  {a.objective} {a.n_reach * scen.dt:5.1f} s  {a.label:<32} {a.status} "
            f"({a.iterations} it, {a.wall_time_s:.2f} s)", markup=False, highlight=False,
            soft_wrap=True))
        write_json(folder / "oracle.json", result.figures())
        if result.status == "solved":
            _write_plans(folder, scen, result)
    console.print(oracle_table(result.figures()))
    console.print(f"run folder: {target}")


class _UsageError(SmgError, ValueError):
    """An invalid command-line value."""


def _write_plans(folder: Path, scen: Scenario, result: OracleResult) -> None:
    """Plan trajectories (npz) and a trajectory figure of each plan, re-simulated."""
    import numpy as np

    from mpc_smg.oracle import Plan, resimulate
    from mpc_smg.reference import desired_paths
    from mpc_smg.reports.plots import plot_trajectories

    arrays = {k: v for k, v in (("time_states", result.time_states),
                                ("time_controls", result.time_controls),
                                ("smooth_states", result.smooth_states),
                                ("smooth_controls", result.smooth_controls)) if v is not None}
    arrays["dt"] = np.array(scen.dt)
    np.savez_compressed(folder / "plans.npz", allow_pickle=False, **arrays)
    refs = desired_paths(scen)
    for label, controls, title in (
            ("trajectories", result.time_controls,
             f"{scen.name}: oracle, minimum makespan T* = {result.T_star_s:.1f} s"),
            ("trajectories_smooth", result.smooth_controls,
             f"{scen.name}: oracle, least speed change, reach by "
             f"{result.smooth_reach_s or 0:.1f} s")):
        if controls is None:
            continue
        plan = Plan(states=np.zeros((controls.shape[0] + 1, scen.n_agents, 4)),
                    controls=controls, reach_step=controls.shape[0])
        plot_trajectories(resimulate(scen, plan), folder / f"{label}.png", desired_paths=refs,
                          title=title)


def oracle_table(fig: dict[str, Any]) -> Table:
    """The figures of :meth:`~mpc_smg.oracle.OracleResult.figures` as a small table."""

    def sec(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.1f} s"

    def num(x: float | None, unit: str) -> str:
        return "n/a" if x is None else f"{x:.4g} {unit}"

    table = Table("figure", "value", title=f"oracle: {fig['scenario']} (margin "
                  f"{fig['margin']:g} m)")
    table.add_row("status", fig["status"] + (f": {fig['reason']}" if fig["reason"] else ""))
    if fig["T_star_s"] is not None:
        kind = "upper bound" if fig["T_star_is_upper_bound"] else "proven minimum"
        table.add_row("T* (minimum makespan)", f"{sec(fig['T_star_s'])} ({kind})")
    table.add_row("lower bound (solo 1-D)", sec(fig["lower_bound_s"]))
    solo = [f"{sec(t)}{' (upper bound)' if up else ''}"
            for t, up in zip(fig["solo_times_s"], fig["solo_is_upper_bound"], strict=True)]
    table.add_row("solo times", ", ".join(solo))
    table.add_row("interaction cost T* - max solo", sec(fig["interaction_cost_s"]))
    table.add_row("least speed change: reach by", sec(fig["smooth_reach_s"]))
    table.add_row("  delta_v", num(fig["delta_v"], "m/s"))
    table.add_row("  delta_path", num(fig["delta_path"], "m"))
    table.add_row("  makespan", sec(fig["makespan_s"]))
    table.add_row("min clearance (T* plan)", num(fig["min_clearance_m"], "m"))
    table.add_row("found by", fig["winner"] or "n/a")
    table.add_row("solves / wall time", f"{fig['n_solves']} / {fig['wall_time_s']:.1f} s")
    return table
