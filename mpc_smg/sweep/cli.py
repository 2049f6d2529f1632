"""``smg sweep``, mounted by :mod:`mpc_smg.cli` through :func:`register` (the ``sweep`` entry
point of ``mpc_smg.commands``). This module imports only typer, rich and
:mod:`mpc_smg.cli_support`; the command imports what it runs in its body.

Every input is checked, and an existing scheduler reached, before anything is written: bad input
prints one line and exits with status 2. Ctrl-C keeps every finished episode (exit 130); the same
command resumes.
"""

from __future__ import annotations

import shlex
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import TimeElapsedColumn, TimeRemainingColumn

from mpc_smg.cli_support import console, err_console, progress_bar, user_errors

__all__ = ["register"]


def register(app: typer.Typer) -> None:
    """Add the ``sweep`` command to ``app``."""
    app.command("sweep")(sweep_cmd)


@user_errors
def sweep_cmd(
    family: Annotated[str, typer.Option(
        help="Family or comma-separated families (docs/sweeps.md lists them).")],
    episodes: Annotated[int, typer.Option(help="Episodes per family.")],
    controller: Annotated[str, typer.Option(help="A registered controller.")] = "smg-cbf",
    seed: Annotated[int, typer.Option(help="Seed of the episodes (scenarios and noise).")] = 0,
    params: Annotated[Path | None, typer.Option(
        help="Parameter file for every family, or a folder of <family>.json files.")] = None,
    model: Annotated[Path | None, typer.Option(
        help="Model file of a distilled controller.")] = None,
    backend: Annotated[str | None, typer.Option(
        help="The experts' NLP back-end (default: theirs).")] = None,
    noise_pos: Annotated[float, typer.Option(
        help="m; std of the noise on observed positions.")] = 0.0,
    noise_heading: Annotated[float, typer.Option(
        help="rad; std of the noise on observed headings.")] = 0.0,
    noise_speed: Annotated[float, typer.Option(
        help="m/s; std of the noise on observed speeds.")] = 0.0,
    delay: Annotated[int, typer.Option(help="Steps by which observations lag.")] = 0,
    workers: Annotated[int, typer.Option(
        help="Local Dask workers (0: run in this process).")] = 2,
    scheduler: Annotated[str | None, typer.Option(
        help="Address of an existing Dask scheduler (default: a local cluster).")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Sweep folder (default runs/sweep-CONTROLLER-sSEED); rerun to resume.")] = None,
) -> None:
    """Run a controller over seeded episodes of scenario families; rates with 95 % intervals."""
    import os
    import time

    from mpc_smg.sweep.runner import run_sweep, runs_batched
    from mpc_smg.sweep.store import SweepError, SweepFolder

    request = _request(family, episodes, controller, seed, params, model, backend,
                       (noise_pos, noise_heading, noise_speed, delay))
    if workers < 0:
        raise SweepError(f"--workers: must be >= 0, got {workers}")
    folder = SweepFolder(out or Path("runs") / f"sweep-{controller}-s{seed}")
    folder.check_config(request.config())
    load = os.getloadavg()[0]
    batched = runs_batched(controller)
    t0 = time.perf_counter()
    with _client(None if batched else scheduler, 0 if batched else workers) as client:
        keys = _run(request, folder, client, run_sweep)
    wall = time.perf_counter() - t0
    header = {"command": "smg " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
              "controller": controller, "seed": seed, "sensing": request.sensing,
              "workers": workers if scheduler is None else None, "scheduler": scheduler,
              "wall_seconds_this_run": wall, "load_average_at_start": load}
    _write_summary(folder, keys, header)


def _request(family: str, episodes: int, controller: str, seed: int, params: Path | None,
             model: Path | None, backend: str | None, sensing: tuple[float, float, float, int]
             ) -> Any:
    from mpc_smg.control.controllers import CONTROLLERS
    from mpc_smg.reports.episodes import model_for, params_for
    from mpc_smg.scenarios.families import check_families
    from mpc_smg.sensing import Sensing
    from mpc_smg.sweep.runner import SweepRequest
    from mpc_smg.sweep.store import SweepError

    families = tuple(dict.fromkeys(f.strip() for f in family.split(",") if f.strip()))
    check_families(families)
    if episodes < 1:
        raise SweepError(f"--episodes: must be at least 1, got {episodes}")
    noise = Sensing(*sensing)
    CONTROLLERS.check(controller)
    lookup = params_for(controller, params, families)
    per_family = params is not None and params.is_dir()
    chosen: Any
    if per_family:
        chosen = {f: (p.model_dump(mode="json") if (p := lookup(f)) is not None else None)
                  for f in families}
    else:
        p = lookup(families[0])
        chosen = p.model_dump(mode="json") if p is not None else None
    options = {k: str(v.resolve()) for k, v in model_for(model, [controller]).items()}
    return SweepRequest(families, episodes, seed, controller, chosen, per_family,
                        {"model": options[controller]} if controller in options else {},
                        backend, noise.to_dict())


def _client(scheduler: str | None, workers: int) -> Any:
    """A Dask client (a context manager), or none for ``--workers 0``."""
    from mpc_smg.dask_pool import dask_client

    if scheduler is None and workers == 0:
        return nullcontext(None)
    return dask_client(scheduler, workers)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _run(request: Any, folder: Any, client: Any, run_sweep: Any) -> list[tuple[str, int]]:
    """The sweep under a progress bar; Ctrl-C or SIGTERM (a batch system's stop) keeps every
    finished episode and exits with status 130."""
    import signal

    stats: dict[str, int] = {}
    with progress_bar(TimeElapsedColumn(), TimeRemainingColumn()) as bar:
        task = bar.add_task("episodes", total=len(request.families) * request.episodes)

        def progress(done: int, total: int, record: dict[str, Any] | None) -> None:
            if record is not None:
                stats[record["outcome"]] = stats.get(record["outcome"], 0) + 1
            shown = ", ".join(f"{v} {k}" for k, v in sorted(stats.items()))
            bar.update(task, completed=done, total=total,
                       description=f"episodes ({shown})" if shown else "episodes")

        previous = signal.signal(signal.SIGTERM, _interrupt)
        try:
            return run_sweep(request, folder, client, progress)
        except KeyboardInterrupt:
            bar.stop()
            err_console.print(f"interrupted: {len(folder.done())} episodes are saved in "
                              f"{folder.root}; run the same command again to resume",
                              markup=False, highlight=False)
            raise typer.Exit(130) from None
        finally:
            signal.signal(signal.SIGTERM, previous)


def _write_summary(folder: Any, keys: list[tuple[str, int]], header: dict[str, Any]) -> None:
    import json

    from mpc_smg.sweep.summary import summarize, summary_markdown, summary_table, write_figures

    records = folder.load(keys)
    summary = summarize(records, header)
    folder.write_table(records)
    folder.write_text("summary.json", json.dumps(summary, indent=2))
    write_figures(summary, records, folder.root / "figures")
    folder.write_text("summary.md", summary_markdown(summary))
    console.print(summary_table(summary))
    console.print(f"wall time {header['wall_seconds_this_run']:.0f} s (load average at start "
                  f"{header['load_average_at_start']:.1f}); sweep folder: {folder.root} "
                  f"(summary.json, summary.md, episodes.parquet, figures/)")
