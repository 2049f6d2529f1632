"""``smg tune``: one Optuna study per configuration of a scenario or a suite.

Mounted by :mod:`mpc_smg.cli` through :func:`register` (the ``tune`` entry point of the
``mpc_smg.commands`` group); this module imports only typer, rich and the shared helpers of
:mod:`mpc_smg.cli_support`, the command's body the rest. Every input is checked (trial and
worker counts, scenario or suite, controller, ``--base``, ``--space``, ``--storage``) before
anything is written: bad input prints one line and exits with status 2. Ctrl-C exits with status
130; the same command then resumes.
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.progress import Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from mpc_smg.cli_support import console, default_out, err_console, progress_bar, user_errors
from tuning.errors import TuningError

if TYPE_CHECKING:
    from tuning.study import Configuration, StudyResult

__all__ = ["register", "tune_cmd"]


def register(app: typer.Typer) -> None:
    """Add the ``tune`` command to ``app``."""
    app.command("tune")(tune_cmd)


def _label(name: str) -> str:
    """A scenario name as a study label and file name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def _configurations(scenario: str | None, suite: str | None) -> tuple[str, list[Configuration]]:
    from mpc_smg.scenarios import get_scenario, get_suite
    from tuning.study import Configuration

    if (scenario is None) == (suite is None):
        raise TuningError("give either a SCENARIO or --suite NAME (exactly one)")
    if suite is not None:
        return suite, [Configuration(_label(label), s) for label, s in get_suite(suite)]
    scen = get_scenario(str(scenario))
    return _label(scen.name), [Configuration(_label(scen.name), scen)]


def _progress() -> Progress:
    return progress_bar(TextColumn("{task.fields[best]}"), TimeElapsedColumn(), transient=False)


def _results_table(results: list[StudyResult], title: str) -> Table:
    def fig(ev: Any, key: str, scale: float) -> str:
        value = None if ev is None else getattr(ev, key)
        return "n/a" if value is None else f"{value * scale:.3g}"

    table = Table("config", "default", "tuned", "delta_path mm", "delta_v mm/s", "makespan s",
                  "written", title=title)
    for r in results:
        d, t = r.baseline, r.choice.evaluation if r.choice else None
        table.add_row(r.label, d.outcome if d else "n/a", t.outcome if t else "n/a",
                      f"{fig(d, 'delta_path', 1e3)} -> {fig(t, 'delta_path', 1e3)}",
                      f"{fig(d, 'delta_v', 1e3)} -> {fig(t, 'delta_v', 1e3)}",
                      f"{fig(d, 'makespan', 1)} -> {fig(t, 'makespan', 1)}",
                      "n/a" if r.choice is None else
                      f"trial {r.choice.trial.number}" if r.choice.tuned else "default")
    return table


@user_errors
def tune_cmd(
    scenario: Annotated[str | None, typer.Argument(
        help="Built-in scenario name or YAML file (or use --suite).")] = None,
    suite: Annotated[str | None, typer.Option(
        help="Perturbation suite: one study per configuration (see `smg scenarios`).")] = None,
    controller: Annotated[str, typer.Option(help="Expert to tune.")] = "smg-cbf",
    trials: Annotated[int, typer.Option(
        help="COMPLETE trials per configuration, the baseline (trial 0) included.")] = 40,
    storage: Annotated[str | None, typer.Option(
        help="Optuna storage URL (default sqlite:///OUT/studies.db); PostgreSQL/MySQL to share "
             "studies between machines.")] = None,
    study: Annotated[str | None, typer.Option(
        help="Study-name prefix (default CONTROLLER-TARGET); studies are PREFIX/CONFIG.")] = None,
    workers: Annotated[int, typer.Option(help="Local worker processes.")] = 1,
    out: Annotated[Path | None, typer.Option(
        help="Output folder (default runs/tune-TARGET-CONTROLLER); reused to resume.")] = None,
    space: Annotated[str | None, typer.Option(
        help="YAML file narrowing ({low, high}) or fixing ({value}) parameters, or a preset: "
             "interaction (only what acts near another robot).")] = None,
    base: Annotated[Path | None, typer.Option(
        help="Parameter file of the baseline (default: the controller's defaults).")] = None,
    multi: Annotated[bool, typer.Option(
        "--multi", help="Multi-objective: Pareto front of delta_path, delta_v, makespan.")] = False,
    force: Annotated[bool, typer.Option(
        "--force", help="Tune finished configurations again, from scratch.")] = False,
    seed: Annotated[int | None, typer.Option(
        help="Sampler seed (omit when several machines share a study).")] = None,
) -> None:
    """Tune an expert per configuration: minimal invasiveness under safety and liveness."""
    if trials < 1:
        raise TuningError(f"--trials: must be at least 1, got {trials}")
    if workers < 1:
        raise TuningError(f"--workers: must be at least 1, got {workers}")
    import optuna

    from mpc_smg.control.controllers import read_params_for
    from mpc_smg.runio import check_folder, make_folder
    from tuning.report import write_figures, write_summary
    from tuning.space import load_space
    from tuning.study import TuneSettings, open_storage, safe_url, tune_configuration

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    target, configs = _configurations(scenario, suite)
    base_params = read_params_for(controller, base) if base is not None else None
    search = load_space(controller, space, base_params)
    folder = out if out is not None else default_out("tune", target, controller, stamped=False)
    check_folder(folder)
    settings = TuneSettings(out=folder, study=study or f"{controller}-{target}"
                            + ("-multi" if multi else ""), trials=trials, storage=storage,
                            workers=workers, multi=multi, force=force, seed=seed)
    if storage is not None:
        db = open_storage(storage)  # a bad URL fails before anything is written
        make_folder(folder)
    else:
        make_folder(folder)
        db = open_storage(settings.storage_url)
    meta = {"target": target, "controller": controller, "study": settings.study,
            "storage": safe_url(settings.storage_url), "trials": trials, "multi": multi,
            "workers": workers, "seed": seed, "space": search.describe()}
    results: list[StudyResult] = []
    t0 = time.perf_counter()
    try:
        with _progress() as bar:
            for i, config in enumerate(configs, 1):
                task = bar.add_task(f"[{i}/{len(configs)}] {config.label}", total=trials,
                                    best="")

                def update(done: int, best: float | None, task: Any = task) -> None:
                    bar.update(task, completed=done,
                               best="no feasible trial" if best is None
                               else f"best score {best * 1e3:.4g} mm")

                result = tune_configuration(config, search, settings, db, on_trial=update)
                if result.skipped:
                    bar.update(task, description=f"[{i}/{len(configs)}] {config.label} "
                               f"(finished earlier)")
                write_figures(result, folder / "figures")
                results.append(result)
                write_summary(results, folder, {**meta, "elapsed_s": time.perf_counter() - t0})
    except KeyboardInterrupt:
        err_console.print(f"interrupted: finished trials are kept in "
                          f"{safe_url(settings.storage_url)}; run the same command to resume",
                          markup=False, highlight=False, soft_wrap=True)
        raise  # the exit status (130, 143) is the signal's: mpc_smg.cli_support.SmgGroup
    console.print(_results_table(results, f"{target} / {controller}"))
    console.print(f"summary: {folder / 'summary.md'} ({time.perf_counter() - t0:.0f} s); "
                  f"parameters: {folder / 'params'}")
