"""``smg dataset``, ``smg train``, ``smg retrain`` and ``smg bench distilled``, mounted by
:mod:`mpc_smg.cli` through :func:`register` (the ``distill`` entry point of the
``mpc_smg.commands`` group). This module imports only typer, rich and
:mod:`mpc_smg.cli_support`; each command imports what it runs in its body."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import TimeElapsedColumn, TimeRemainingColumn

from distill.recipe import Recipe
from mpc_smg.cli_support import (
    RUNS,
    console,
    default_out,
    err_console,
    progress_bar,
    subgroup,
    user_errors,
)

__all__ = ["register"]


def _command_line() -> str:
    return "smg " + " ".join(shlex.quote(a) for a in sys.argv[1:])


_RECIPE = Recipe()
"""The shipped models' recipe: the defaults of ``smg retrain``."""


def register(app: typer.Typer) -> None:
    """Add the distillation commands to the ``smg`` app (and its ``bench`` group)."""
    from distill.qp_spec import QpSpec

    bench_app = subgroup(app, "bench")

    @app.command("dataset")
    @user_errors
    def dataset_cmd(
        suite: Annotated[str | None, typer.Option(help="Record a suite's configurations.")] = None,
        random: Annotated[int | None, typer.Option(
            help="Record N seeded random perturbations (see distill.perturb).")] = None,
        families: Annotated[str, typer.Option(
            help="Comma-separated families for --random.")] = "doorway,intersection",
        params: Annotated[Path | None, typer.Option(
            help="Folder of tuned <configuration>.json files (defaults when absent).")] = None,
        seed: Annotated[int, typer.Option(help="Seed of the perturbations.")] = 0,
        out: Annotated[Path | None, typer.Option(
            help="Dataset folder (default runs/dataset-SUITE or runs/dataset-randomN); reused "
                 "to resume.")] = None,
        scheduler: Annotated[str | None, typer.Option(
            help="Address of an existing Dask scheduler (default: a local cluster).")] = None,
        workers: Annotated[int, typer.Option(min=1, help="Local cluster workers.")] = 2,
        exclude_suite: Annotated[str | None, typer.Option(
            help="Redraw perturbations near this suite's configurations (hold-out).")] = None,
        student: Annotated[Path | None, typer.Option(
            help="A distilled model file that drives while the expert labels every step "
                 "(DAgger); every episode is recorded, whatever the student's outcome.")
                           ] = None,
    ) -> None:
        """Run the expert over perturbations; one Parquet shard per successful episode."""
        from distill.dataset import generate, make_tasks
        from distill.errors import DatasetError
        from distill.export import load_model
        from distill.features import FeatureSpec

        fams = tuple(f.strip() for f in families.split(",") if f.strip())
        from distill.perturb import FAMILIES
        from mpc_smg.runio import check_folder, make_folder

        bad = [f for f in fams if f not in FAMILIES]
        if bad:
            raise DatasetError(f"--families: unknown {bad}; choose from {', '.join(FAMILIES)}")
        if student is not None:
            load_model(student)  # a bad file is refused here, before anything is written
        out = out or default_out("dataset", suite or f"random{random}", stamped=False)
        check_folder(out)
        tasks = make_tasks(out, FeatureSpec(), seed, suite=suite, random=random, families=fams,
                           params_dir=params, exclude_suite=exclude_suite,
                           student=None if student is None else student.read_bytes())
        defaults = [t.label for t in tasks if params is not None and not t.params_source]
        if defaults:
            err_console.print(f"warning: --params: no file for {len(defaults)} of {len(tasks)} "
                              f"configurations, which use the defaults: {', '.join(defaults)}",
                              markup=False, highlight=False, soft_wrap=True)
        make_folder(out)  # a read-only place fails here, before the progress bar
        stats = {"ok": 0, "failed": 0, "rows": 0}
        with progress_bar(TimeElapsedColumn(), TimeRemainingColumn()) as bar:
            task = bar.add_task("perturbations", total=len(tasks))

            def progress(done: int, total: int, summary: dict[str, Any]) -> None:
                if summary:
                    stats["ok" if summary.get("success") else "failed"] += 1
                    stats["rows"] += int(summary.get("rows", 0))
                bar.update(task, completed=done, description=(
                    f"perturbations ({stats['rows']} samples, {stats['failed']} failed)"))

            manifest = generate(tasks, out, scheduler=scheduler, workers=workers,
                                progress=progress, command=_command_line())
        console.print(f"{manifest['succeeded']}/{manifest['perturbations']} episodes succeeded"
                      f"{' (the student driving; all recorded)' if student else ''}, "
                      f"{manifest['failed']} failed {manifest['failures_by_outcome'] or ''}; "
                      f"{manifest['samples']} samples; "
                      f"{manifest['wall_seconds_this_run']:.0f} s this run")
        console.print(f"dataset folder: {out} (manifest.json)")

    @app.command("train")
    @user_errors
    def train_cmd(
        data: Annotated[list[Path], typer.Argument(
            help="Dataset folder(s) from `smg dataset`.")],
        model: Annotated[str, typer.Option(help="livenet or barriernet.")] = "livenet",
        out: Annotated[Path | None, typer.Option(
            help="Model file (.npz; default runs/MODEL.npz); OUT.ckpt.pt resumes it.")] = None,
        epochs: Annotated[int, typer.Option(min=1, help="At most this many epochs.")] = 30,
        batch_size: Annotated[int, typer.Option(min=1, help="Samples per batch.")] = 256,
        lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-3,
        patience: Annotated[int, typer.Option(min=1, help="Early-stopping patience.")] = 5,
        seed: Annotated[int, typer.Option(help="Seed of init, shuffling and split.")] = 0,
        threads: Annotated[int, typer.Option(min=1, help="Torch threads.")] = 2,
        penalty_floor: Annotated[float, typer.Option(
            min=0.0, help="Lower bound of every CBF penalty.")] = QpSpec.penalty_floor,
        penalty_max: Annotated[float, typer.Option(
            min=0.0, help="Upper bound of every CBF penalty (0: unbounded softplus).")] = 0.0,
        resume: Annotated[bool, typer.Option(help="Continue from OUT.ckpt.pt.")] = True,
    ) -> None:
        """Train LiveNet/BarrierNet through the QP layer and export the best epoch."""
        from distill.errors import TrainingError
        from mpc_smg.runio import check_folder

        out = out or RUNS / f"{model}.npz"
        if out.is_dir():
            raise TrainingError(f"--out: {out} is a folder; give the model file to write "
                                f"(e.g. {out / (model + '.npz')})")
        check_folder(out.parent)
        try:
            from distill.train import TrainConfig, train
        except ModuleNotFoundError as exc:
            raise TrainingError(f"training needs PyTorch and scikit-learn ({exc}); install "
                                f"the 'train' extra") from exc
        config = TrainConfig(model=model, epochs=epochs, batch_size=batch_size, lr=lr,
                             patience=patience, seed=seed, threads=threads,
                             penalty_floor=penalty_floor,
                             penalty_max=penalty_max if penalty_max > 0 else None)
        with progress_bar() as bar:
            task = bar.add_task("training", total=1)

            def progress(desc: str, done: int, total: int) -> None:
                bar.update(task, description=desc, completed=done, total=total)

            result = train(data, out, config, progress=progress, resume=resume,
                           command=_command_line())
        last = result.history[-1] if result.history else {}
        console.print(f"{model}: best epoch {result.best_epoch}/{result.epochs_run} "
                      f"({result.stopped}), validation MSE {result.best_val_loss:.4g}, "
                      f"train MSE {last.get('train_mse', float('nan')):.4g}; "
                      f"{result.n_train} training / {result.n_val} validation samples; "
                      f"{result.seconds:.0f} s")
        console.print(f"model file: {result.path}")

    @app.command("retrain")
    @user_errors
    def retrain_cmd(
        work: Annotated[Path, typer.Option(
            help="Working folder: datasets, candidate models, validation counts.")
                        ] = RUNS / "retrain",
        out: Annotated[Path | None, typer.Option(
            help="Where the chosen <kind>.npz files go (default: the package's shipped "
                 "models, which `--controller livenet` then uses).")] = None,
        seeds: Annotated[str, typer.Option(
            help="Comma-separated training seeds.")] = ",".join(map(str, _RECIPE.seeds)),
        main_episodes: Annotated[int, typer.Option(
            min=1, help="2-robot perturbations recorded.")] = _RECIPE.main_episodes,
        multi_episodes: Annotated[int, typer.Option(
            min=0, help="3- and 4-robot perturbations recorded.")] = _RECIPE.multi_episodes,
        crowd_episodes: Annotated[int, typer.Option(
            min=0, help="Crowd perturbations (2-6 robots) recorded.")] = _RECIPE.crowd_episodes,
        dagger_rounds: Annotated[int, typer.Option(
            min=0, help="Rounds in which the chosen model drives and the expert labels "
                        "(DAgger; 0: expert-driven data only).")] = _RECIPE.dagger_rounds,
        dagger_episodes: Annotated[int, typer.Option(
            min=1, help="Perturbations (every family in turn) each DAgger round records.")
                                   ] = _RECIPE.dagger_episodes,
        kinds: Annotated[str, typer.Option(
            help="Comma-separated model kinds to retrain (the others' files are left as they "
                 "are).")] = ",".join(_RECIPE.kinds),
        epochs: Annotated[int, typer.Option(
            min=1, help="At most this many epochs.")] = _RECIPE.epochs,
        validation: Annotated[int, typer.Option(
            min=1, help="Fresh brake-safe perturbations that choose the seed.")
                                  ] = _RECIPE.validation,
        workers: Annotated[int, typer.Option(
            min=1, help="Dask workers (data).")] = _RECIPE.workers,
        jobs: Annotated[int, typer.Option(
            min=1, help="Trainings and validations at once.")] = _RECIPE.jobs,
        scheduler: Annotated[str | None, typer.Option(
            help="Address of an existing Dask scheduler (default: a local cluster).")] = None,
    ) -> None:
        """Retrain the shipped models from scratch: data, every seed, choice by validation."""
        import time

        from distill.errors import TrainingError
        from distill.retrain import retrain
        from distill.runtime import default_model_path
        from mpc_smg.runio import check_folder

        try:
            import torch  # noqa: F401
        except ModuleNotFoundError as exc:
            raise TrainingError(f"training needs PyTorch ({exc}); install the 'train' "
                                f"extra") from exc
        try:
            seed_list = tuple(int(s) for s in seeds.split(",") if s.strip())
        except ValueError:
            raise TrainingError(f"--seeds: {seeds!r} is not a comma-separated list of "
                                f"integers") from None
        if not seed_list:
            raise TrainingError("--seeds: give at least one seed")
        kind_list = tuple(k.strip() for k in kinds.split(",") if k.strip())
        try:
            recipe = Recipe(main_episodes=main_episodes, multi_episodes=multi_episodes,
                            crowd_episodes=crowd_episodes, dagger_rounds=dagger_rounds,
                            dagger_episodes=dagger_episodes, seeds=seed_list, kinds=kind_list,
                            epochs=epochs, validation=validation, workers=workers, jobs=jobs)
        except ValueError as exc:
            raise TrainingError(f"--{exc}") from None
        t0 = time.perf_counter()

        def log(line: str) -> None:
            err_console.print(f"[{time.perf_counter() - t0:7.0f} s] {line}")

        target = out if out is not None else default_model_path("livenet").parent
        check_folder(work, "--work")
        check_folder(target)
        try:
            summary = retrain(work, target, recipe, scheduler=scheduler, log=log)
        except KeyboardInterrupt:
            err_console.print(f"interrupted; finished work is kept in {work}: rerun the same "
                              f"command to resume")
            raise  # the exit status (130, 143) is the signal's: mpc_smg.cli_support.SmgGroup
        for kind, c in summary["chosen"].items():
            console.print(f"{kind}: seed {c['seed']} -> {c['file']}")
        console.print(f"summary: {work / 'retrain.json'}")

    @bench_app.command("distilled")
    @user_errors
    def bench_distilled_cmd(
        scenarios: Annotated[str, typer.Option(help="Comma-separated built-ins or YAML files.")] = (
            "doorway,intersection"),
        model: Annotated[Path | None, typer.Option(help="Model file (default: shipped).")] = None,
        kind: Annotated[str, typer.Option(help="livenet or barriernet.")] = "livenet",
        backends: Annotated[str, typer.Option(
            help="Comma-separated expert NLP back-ends (the fastest is the baseline).")] = (
            "fatrop,ipopt"),
        qp_solver: Annotated[str, typer.Option(
            help="The reference path's QP back-end (piqp, clarabel, exact).")] = "piqp",
        repeats: Annotated[int, typer.Option(min=1, help="Episodes per path.")] = 3,
        batch: Annotated[str, typer.Option(
            help="Comma-separated episode counts of the batched throughput.")] = "1,8,64",
        json_out: Annotated[Path | None, typer.Option(
            "--json", help="Also write the figures to this JSON file.")] = None,
    ) -> None:
        """Expert, reference path and fast path per robot-step, side by side, and the fast
        path's batched throughput."""
        import os

        from rich.table import Table

        from distill.bench import bench_distilled
        from mpc_smg.control.safety import check_solver
        from mpc_smg.errors import ParamsError
        from mpc_smg.runio import write_json
        from mpc_smg.scenarios import get_scenario

        if kind not in ("livenet", "barriernet"):
            raise ParamsError(f"--kind: unknown {kind!r}; choose livenet or barriernet")
        check_solver(qp_solver)
        try:
            sizes = tuple(int(k) for k in batch.split(","))
        except ValueError:
            raise ParamsError(f"--batch: {batch!r} is not a list of integers") from None
        if not sizes or min(sizes) < 1:
            raise ParamsError(f"--batch: {batch!r}: episode counts must be >= 1")
        scens = [get_scenario(name) for name in scenarios.split(",")]
        load = os.getloadavg()[0]
        results = [bench_distilled(scen, kind, model, backends.split(","), qp_solver, repeats,
                                   sizes) for scen in scens]
        load_after = os.getloadavg()[0]

        def f(x: float | None, fmt: str = ".3f") -> str:
            return "-" if x is None else format(x, fmt)

        table = Table("scenario", "expert (fastest) ms", "reference ms", "fast ms",
                      "expert / reference", "expert / fast",
                      *(f"batched K={k} robot-steps/s" for k in sizes),
                      title=f"{kind}: median / p95 per robot-step (set-up apart)")
        for r in results:
            best = r.fastest_expert
            table.add_row(
                r.scenario, "-" if best is None else
                f"{best[1].median_ms:.3f} / {best[1].p95_ms:.3f} ({best[0]})",
                f"{r.reference.median_ms:.3f} / {r.reference.p95_ms:.3f}",
                f"{r.fast.median_ms:.4f} / {r.fast.p95_ms:.4f}",
                f(r.ratio(r.reference), ".1f") + "x", f(r.ratio(r.fast), ".1f") + "x",
                *(f"{r.batched_steps_per_s[k]:,.0f}" for k in sizes))
        console.print(table)
        for r in results:
            parts = ", ".join(f"{k} {v:.1f}" for k, v in r.breakdown_us.items())
            console.print(f"{r.scenario}: reference median µs: {parts}")
            for name, value in r.expert.items():
                if isinstance(value, str):
                    console.print(f"{r.scenario}: expert {name}: {value}")
            console.print(f"{r.scenario}: outcomes: "
                          + ", ".join(f"{k} {v}" for k, v in r.outcomes.items()))
        console.print(f"load average (1 min): {load:.2f} before, {load_after:.2f} after")
        if json_out is not None:
            write_json(json_out, {r.scenario: r.to_json() | {"load_average": [load, load_after]}
                                  for r in results})
            console.print(f"figures: {json_out}")
