"""The ``smg`` command. Every user error exits with status 2 and one line on stderr.

The commands defined here are the core's; the others (``oracle``, ``report solvers``, ``tune``,
``dataset``, ``train``, ...) are found through the ``mpc_smg.commands`` entry points and added by
:func:`smg_app`. Every command imports its heavy modules in its body, so ``smg --help`` loads no
solver, torch or matplotlib.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import Progress, TimeElapsedColumn
from rich.table import Table

from mpc_smg.cli_support import (
    SmgGroup,
    console,
    default_out,
    progress_bar,
    subgroup,
    user_errors,
)
from mpc_smg.errors import SmgError
from mpc_smg.plugins import plugin_entry_points
from mpc_smg.reports import PAPER_ORDER

__all__ = ["COMMANDS_GROUP", "app", "main", "smg_app"]

COMMANDS_GROUP = "mpc_smg.commands"
"""Entry-point group of sub-commands: each names a ``register(app: typer.Typer)``."""

app = typer.Typer(cls=SmgGroup, add_completion=False, no_args_is_help=True,
                  help="Safe and live multi-robot navigation in constrained spaces.")
bench_app = subgroup(app, "bench")


def _progress() -> Progress:
    return progress_bar(TimeElapsedColumn())


@app.command("scenarios")
@user_errors
def scenarios_cmd() -> None:
    """List the built-in scenarios and perturbation suites."""
    from mpc_smg.scenarios import list_scenarios, list_suites

    table = Table("name", "description", title="scenarios")
    for name, desc in list_scenarios():
        table.add_row(name, desc)
    console.print(table)
    suites = Table("suite", "configurations", title="suites")
    for name, count in list_suites():
        suites.add_row(name, str(count))
    console.print(suites)


@app.command("run")
@user_errors
def run_cmd(
    scenario: Annotated[str, typer.Argument(help="Built-in name or YAML file.")] = "doorway",
    controller: Annotated[str, typer.Option(help="Controller name.")] = "mpc-cbf",
    params: Annotated[Path | None, typer.Option(help="Parameter file (YAML/JSON).")] = None,
    backend: Annotated[str | None, typer.Option(help="NLP back-end of the experts.")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Run folder (default runs/SCENARIO-CONTROLLER-TIME).")] = None,
    animate: Annotated[bool, typer.Option(help="Also write an animated GIF.")] = False,
    model: Annotated[Path | None, typer.Option(
        help="Model file of a distilled controller (default: the shipped one).")] = None,
    runtime: Annotated[str | None, typer.Option(
        help="Runtime of a distilled controller: reference (default) or fast.")] = None,
) -> None:
    """Run one closed-loop episode and write a run folder."""
    from mpc_smg.control.controllers import make_controller, read_params_for, runtime_options
    from mpc_smg.metrics import compute_metrics
    from mpc_smg.reference import desired_paths
    from mpc_smg.reports.plots import animate as write_gif
    from mpc_smg.reports.plots import plot_barrier_values, plot_speed_profiles, plot_trajectories
    from mpc_smg.runio import staged_folder, write_rollout
    from mpc_smg.scenarios import get_scenario
    from mpc_smg.sim import simulate

    scen = get_scenario(scenario)
    param_obj = read_params_for(controller, params) if params is not None else None
    options: dict[str, Any] = {"model": model} if model is not None else {}
    options.update(runtime_options(controller, runtime))
    # an expert checks its NLP back-end, a distilled controller its QP solver, before any step
    ctrls = [make_controller(controller, param_obj, backend=backend, **options)
             for _ in range(scen.n_agents)]
    target = out or default_out(scen.name, controller)
    with staged_folder(target) as folder:
        with _progress() as bar:
            solo = bar.add_task("reference paths (each robot alone, cached)",
                                total=scen.n_agents)
            refs = desired_paths(scen, progress=lambda i, n: bar.update(solo, completed=i))
            task = bar.add_task(f"{scen.name} / {controller}: episode steps", total=scen.n_steps)
            rollout = simulate(scen, ctrls, progress=lambda t, n: bar.update(task, completed=t))
        metrics = compute_metrics(rollout, refs)
        write_rollout(folder, rollout, metrics)
        plot_trajectories(rollout, folder / "trajectories.png", desired_paths=refs)
        plot_speed_profiles(rollout, folder / "speed_profiles.png")
        plot_barrier_values(rollout, folder / "barrier_values.png")
        if animate:
            write_gif(rollout, folder / "animation.gif")
    console.print(_metrics_table(metrics.to_json_dict(), f"{scen.name} / {controller}"))
    console.print(f"run folder: {target}")


def _metrics_table(m: dict[str, Any], title: str) -> Table:
    def fmt(x: Any, unit: str = "") -> str:
        if x is None:
            return "n/a"
        if isinstance(x, bool):
            return "yes" if x else "no"
        return f"{x:.4g}{unit}" if isinstance(x, float) else f"{x}{unit}"

    outcome = next((k for k in ("success", "collision", "deadlock", "timeout") if m[k]), "?")
    table = Table("metric", "value", title=title)
    table.add_row("outcome", outcome)
    table.add_row("makespan", fmt(m["makespan"], " s"))
    table.add_row("delta_v", fmt(m["delta_v"], " m/s"))
    table.add_row("delta_path", fmt(m["delta_path"], " m"))
    table.add_row("cycle time median / p95",
                  f"{fmt(m['cycle_time_ms']['median'])} / {fmt(m['cycle_time_ms']['p95'])} ms")
    table.add_row("set-up time", fmt(m["setup_time_s"], " s"))
    table.add_row("fallback steps", fmt(m["fallback_steps"]))
    clear = [a["min_clearance"] for a in m["per_agent"] if a["min_clearance"] is not None]
    table.add_row("min clearance", fmt(min(clear), " m") if clear else "n/a")
    return table


def _episode_figures(folder: Path, stem: str, episode: Any, title: str) -> None:
    from mpc_smg.reports.plots import plot_barrier_values, plot_speed_profiles, plot_trajectories

    plot_trajectories(episode.rollout, folder / f"{stem}_trajectories.png",
                      desired_paths=episode.desired, title=title)
    plot_speed_profiles(episode.rollout, folder / f"{stem}_speed_profiles.png", title=title)
    plot_barrier_values(episode.rollout, folder / f"{stem}_barrier_values.png", title=title)


@app.command("table")
@user_errors
def table_cmd(
    scenario: Annotated[str, typer.Option(help="doorway, intersection or all.")] = "all",
    controllers: Annotated[str, typer.Option(help="Comma-separated controllers.")] = ",".join(
        name for name in PAPER_ORDER if name != "oracle"),
    runs: Annotated[int, typer.Option(min=1, help="Perturbed runs per controller.")] = 50,
    seed: Annotated[int, typer.Option(help="Seed of the start perturbations.")] = 0,
    backend: Annotated[str | None, typer.Option(help="NLP back-end of the experts.")] = None,
    oracle: Annotated[bool, typer.Option(help="Add the centralised optimum row.")] = True,
    out: Annotated[Path | None, typer.Option(
        help="Output folder (default runs/table-TIME).")] = None,
    model: Annotated[Path | None, typer.Option(
        help="Model file for the distilled controller of its kind (default: shipped).")] = None,
    runtime: Annotated[str | None, typer.Option(
        help="Runtime of the distilled controllers: reference (default) or fast.")] = None,
) -> None:
    """The paper's Table 1 over seeded perturbed runs (Markdown + JSON + figures)."""
    from mpc_smg.control.controllers import CONTROLLERS, runtimes
    from mpc_smg.control.nlp import DEFAULT_BACKEND
    from mpc_smg.reports.episodes import model_for
    from mpc_smg.reports.table import table_markdown, table_rows
    from mpc_smg.runio import staged_folder, write_json
    from mpc_smg.scenarios import get_scenario

    names = {"all": ["doorway", "intersection"]}.get(scenario, [scenario])
    scens = [get_scenario(n) for n in names]
    ctrl_list = controllers.split(",")
    for name in ctrl_list:
        if name not in CONTROLLERS:
            raise SmgError(f"--controllers: unknown controller {name!r}; "
                           f"choose from {', '.join(CONTROLLERS)}")
    if runtime is not None and not any(runtime in runtimes(name) for name in ctrl_list):
        raise SmgError(f"--runtime: none of {', '.join(ctrl_list)} runs on {runtime!r}")
    models = model_for(model, ctrl_list)
    target = out or default_out("table")
    rows = []
    with staged_folder(target) as folder:
        with _progress() as bar:
            task = bar.add_task("episodes", total=len(scens) * len(ctrl_list) * runs)
            for scen in scens:
                def tick(ctrl: str, name: str = scen.name) -> None:
                    bar.update(task, advance=1, description=f"{name} / {ctrl}")

                if oracle:  # the oracle row comes first and may take a minute
                    bar.update(task, description=f"{scen.name} / oracle")

                scen_rows, first = table_rows(scen, ctrl_list, runs, seed,
                                              backend or DEFAULT_BACKEND, oracle, progress=tick,
                                              models=models, runtime=runtime)
                rows += scen_rows
                for ctrl, episode in first.items():
                    _episode_figures(folder, f"{scen.name}_{ctrl}", episode,
                                     f"{scen.name}: {ctrl}, run 0 of {runs} (unperturbed "
                                     f"starts; seed {seed})")
        text = table_markdown(rows)
        (folder / "table.md").write_text(
            f"# Table 1 ({runs} runs per controller, seed {seed})\n{text}", encoding="utf-8")
        write_json(folder / "table.json", {"runs": runs, "seed": seed,
                                           "rows": [r.to_json() for r in rows]})
    typer.echo(text)
    console.print(f"table folder: {target}")


@app.command("suite")
@user_errors
def suite_cmd(
    suite: Annotated[str, typer.Argument(help="Suite name (see `smg scenarios`).")],
    controller: Annotated[str, typer.Option(help="Controller name.")] = "smg-cbf",
    params: Annotated[Path | None, typer.Option(
        help="One parameter file, or a folder of <configuration>.json files.")] = None,
    backend: Annotated[str | None, typer.Option(help="NLP back-end of the experts.")] = None,
    oracle: Annotated[bool, typer.Option(help="Add each configuration's T*.")] = False,
    out: Annotated[Path | None, typer.Option(
        help="Output folder (default runs/SUITE-CONTROLLER-TIME).")] = None,
    model: Annotated[Path | None, typer.Option(
        help="Model file of a distilled controller (default: the shipped one).")] = None,
    runtime: Annotated[str | None, typer.Option(
        help="Runtime of a distilled controller: reference (default) or fast.")] = None,
) -> None:
    """Run a controller on every configuration of a suite; one row each and a pass count."""
    from mpc_smg.control.controllers import CONTROLLERS, runtime_options
    from mpc_smg.control.nlp import DEFAULT_BACKEND
    from mpc_smg.reports.episodes import model_for, params_for
    from mpc_smg.reports.suite import suite_markdown, suite_rows
    from mpc_smg.runio import staged_folder, write_json
    from mpc_smg.scenarios import get_suite

    if controller not in CONTROLLERS:
        raise SmgError(f"--controller: unknown controller {controller!r}")
    runtime_options(controller, runtime)  # a runtime the controller lacks stops here
    chosen_model = model_for(model, [controller]).get(controller)
    labels = [label for label, _ in get_suite(suite)]
    params_for(controller, params, labels)  # a bad file or folder fails before any output
    target = out or default_out(suite, controller)
    with staged_folder(target) as folder:
        with _progress() as bar:
            task = bar.add_task(suite, total=len(labels))
            rows = suite_rows(suite, controller, params, backend or DEFAULT_BACKEND, oracle,
                              progress=lambda label: bar.update(task, advance=1,
                                                                description=label),
                              model=chosen_model, runtime=runtime)
        text = suite_markdown(suite, controller, rows)
        (folder / "suite.md").write_text(text, encoding="utf-8")
        write_json(folder / "suite.json", {"suite": suite, "controller": controller,
                                           "passed": sum(r.outcome == "success" for r in rows),
                                           "rows": [r.to_json() for r in rows]})
    typer.echo(text)
    console.print(f"suite folder: {target}")


@bench_app.command("expert")
@user_errors
def bench_expert_cmd(
    scenarios: Annotated[str, typer.Option(help="Comma-separated built-ins or YAML files.")] = (
        "doorway,doorway-3,intersection,intersection-4"),
    controllers: Annotated[str, typer.Option(help="Comma-separated controllers.")] = (
        "mpc-cbf,smg-cbf"),
    backends: Annotated[str, typer.Option(help="Comma-separated NLP back-ends.")] = (
        "fatrop,ipopt,do-mpc"),
    horizon: Annotated[int, typer.Option(min=2, help="Plan steps.")] = 10,
) -> None:
    """Per-step solve time of each expert back-end (set-up apart), side by side in one run.

    "x fastest" compares back-ends on the same scenario and controller; "x per robot" compares
    a scenario's median with the same controller and back-end on the first scenario, divided by
    the ratio of robots: 1.0 means the per-robot time grows linearly with the number of robots.
    """
    from mpc_smg.bench import bench_expert
    from mpc_smg.control.controllers import EXPERTS, params_type
    from mpc_smg.control.nlp import BACKENDS
    from mpc_smg.scenarios import get_scenario

    scens = [get_scenario(s) for s in scenarios.split(",")]
    for name in controllers.split(","):
        if name not in EXPERTS:
            raise SmgError(f"--controllers: unknown controller {name!r}")
    for name in backends.split(","):
        if name not in BACKENDS:
            raise SmgError(f"--backends: unknown back-end {name!r}; choose from "
                           f"{', '.join(BACKENDS)}")
    table = Table("scenario", "controller", "back-end", "median ms", "p95 ms", "x fastest",
                  "x per robot", "set-up s", "fallback share", "note",
                  title=f"per-step solve time, one robot, horizon {horizon}")
    base: dict[tuple[str, str], tuple[float, int]] = {}
    for scen in scens:
        for name in controllers.split(","):
            rows = bench_expert(scen, name, backends.split(","),
                                params_type(name)(horizon=horizon))
            fastest = min((r.median_ms for r in rows if r.median_ms is not None), default=None)
            for r in rows:
                ratio = per_robot = "-"
                if r.median_ms is not None and fastest:
                    ratio = f"{r.median_ms / fastest:.2f}"
                    ref = base.setdefault((name, r.backend), (r.median_ms, scen.n_agents))
                    grow = (r.median_ms / ref[0]) / (scen.n_agents / ref[1])
                    per_robot = f"{grow:.2f}" if scen.n_agents != ref[1] else "1 (base)"
                table.add_row(scen.name, r.controller, r.backend,
                              f"{r.median_ms:.2f}" if r.median_ms is not None else "-",
                              f"{r.p95_ms:.2f}" if r.p95_ms is not None else "-", ratio,
                              per_robot, f"{r.setup_s:.3f}" if r.setup_s is not None else "-",
                              f"{r.failed_share:.3f}" if r.failed_share is not None else "-",
                              r.note)
    console.print(table)


_mounted = False


def smg_app() -> typer.Typer:
    """:data:`app` with the sub-commands of every ``mpc_smg.commands`` entry point (added once).

    A plugin whose module cannot be imported (a missing optional part) is left out, so that it
    never breaks ``smg``.
    """
    global _mounted
    if not _mounted:
        _mounted = True
        for point in plugin_entry_points(COMMANDS_GROUP):
            try:
                register = point.load()
            except ModuleNotFoundError:
                continue
            register(app)
    return app


def main() -> None:
    smg_app()(prog_name="smg")


if __name__ == "__main__":
    main()
