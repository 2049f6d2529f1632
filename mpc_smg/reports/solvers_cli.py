"""``smg report solvers``: the solver comparison report of one scenario, as a folder.

Mounted by :mod:`mpc_smg.cli` through :func:`register` (the ``report-solvers`` entry point of
``mpc_smg.commands``), under a ``report`` group shared with
any other report command. Bad input prints one line and exits with status 2 before anything
is written; the folder appears only once the whole report is written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from mpc_smg.cli_support import default_out, subgroup, user_errors
from mpc_smg.errors import SmgError

__all__ = ["QUICK_HORIZONS", "QUICK_STEPS", "register", "solvers_cmd"]

QUICK_HORIZONS = "6"
"""``--quick``'s horizon: one short one, so that every back-end builds and solves fast."""
QUICK_STEPS = 12
"""``--quick``'s episode length: enough steps for the robots to interact (conflict rows in the
QPs), few enough to check the report's structure in the default test run."""

_console = Console()
_err = Console(stderr=True)


class _UsageError(SmgError, ValueError):
    """An invalid command-line value."""


def register(app: typer.Typer) -> None:
    """Add ``report solvers`` to ``app``, creating the ``report`` group if it is not there."""
    subgroup(app, "report").command("solvers")(solvers_cmd)


def _horizons(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise _UsageError(f"--horizons: expected comma-separated integers, got {text!r}") from None
    if not values or any(not 2 <= v <= 60 for v in values):
        raise _UsageError(f"--horizons: every horizon must be in 2..60, got {text!r}")
    return sorted(set(values))


@user_errors
def solvers_cmd(
    scenario: Annotated[str, typer.Option(help="Built-in name or YAML file.")] = "doorway",
    horizons: Annotated[str | None, typer.Option(
        help="Comma-separated plan horizons (default 6,10,20; --quick: 6).")] = None,
    steps: Annotated[int | None, typer.Option(
        min=1, help="At most this many control steps per episode (default: the whole "
        f"episode; --quick: {QUICK_STEPS}).")] = None,
    controllers: Annotated[str | None, typer.Option(
        help="Comma-separated experts; the first is replayed and gives the QPs "
        "(default smg-cbf,mpc-cbf; --quick: smg-cbf).")] = None,
    budget: Annotated[float | None, typer.Option(
        min=1.0, help="Wall time per episode after which it is stopped as too slow, s "
        "(default 300).")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Report folder (default runs/solvers-NAME-TIME).")] = None,
    quick: Annotated[bool, typer.Option(help="Short horizon, few steps, one controller.")] = False,
) -> None:
    """Which NLP and QP back-ends to use on this scenario, measured side by side."""
    _run(scenario, horizons, steps, controllers, budget, out, quick)


def _run(name: str, horizons: str | None, steps: int | None, controllers: str | None,
         budget: float | None, out: Path | None, quick: bool) -> None:
    from mpc_smg.control.controllers import CONTROLLERS
    from mpc_smg.reports.report_md import write_solver_report
    from mpc_smg.reports.solvers import build_solver_report
    from mpc_smg.runio import staged_folder
    from mpc_smg.scenarios import get_scenario

    chosen = _horizons(horizons or (QUICK_HORIZONS if quick else "6,10,20"))
    ctrls = (controllers or ("smg-cbf" if quick else "smg-cbf,mpc-cbf")).split(",")
    for ctrl in ctrls:
        if ctrl not in CONTROLLERS:
            raise _UsageError(f"--controllers: unknown controller {ctrl!r}; "
                              f"choose from {', '.join(CONTROLLERS)}")
    scen = get_scenario(name)
    target = out or default_out("solvers", scen.name)
    command = (f"smg report solvers --scenario {name} --horizons {','.join(map(str, chosen))}"
               f" --controllers {','.join(ctrls)}"
               + (f" --steps {steps or QUICK_STEPS}" if steps or quick else "")
               + (f" --budget {budget:g}" if budget is not None else ""))
    with staged_folder(target) as folder:
        limits = {} if budget is None else {"budget_s": budget}
        report = build_solver_report(
            scen, chosen, ctrls, steps or (QUICK_STEPS if quick else None), **limits,
            progress=lambda text: _err.print(text, markup=False, highlight=False))
        write_solver_report(report, folder, command)
    rec = report.recommendation
    _console.print(f"NLP back-end: {rec['nlp']['backend']} ({rec['nlp']['reason']})",
                   markup=False, highlight=False, soft_wrap=True)
    qp = rec["qp"]["qpsolvers"]
    _console.print(f"QP solver (qpsolvers): {qp['solver'] if qp else None}", markup=False,
                   highlight=False)
    _console.print(f"report: {target / 'report.md'}", markup=False, highlight=False)
