"""``smg baselines train``: the shipped MACBF and PIC models from scratch, resumable, mounted by
:mod:`mpc_smg.cli` through :func:`register` (the ``baselines`` entry point of the
``mpc_smg.commands`` group). This module imports only typer, rich and
:mod:`mpc_smg.cli_support`; the command imports torch in its body."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import TaskID, TimeElapsedColumn, TimeRemainingColumn

from mpc_smg.cli_support import console, err_console, progress_bar, subgroup, user_errors

__all__ = ["register"]

KINDS = ("macbf", "pic")


def register(app: typer.Typer) -> None:
    """Add the ``baselines`` command group to the ``smg`` app."""
    group = subgroup(app, "baselines", help="The learned baselines of Table 1: MACBF and PIC.")

    @group.command("train")
    @user_errors
    def train_cmd(
        only: Annotated[str, typer.Option(help="Comma-separated: macbf, pic.")] = "macbf,pic",
        work: Annotated[Path, typer.Option(
            help="Working folder: checkpoints, histories, training curves.")
                        ] = Path("data/baselines"),
        out: Annotated[Path | None, typer.Option(
            help="Where <kind>.npz goes (default: the package's shipped models, which "
                 "`--controller macbf|pic` then uses).")] = None,
        seed: Annotated[int, typer.Option(help="Seed of the networks and the episodes.")] = 0,
        macbf_episodes: Annotated[int, typer.Option(
            min=1, help="MACBF iterations (one episode each).")] = 1000,
        pic_episodes: Annotated[int, typer.Option(min=1, help="PIC episodes.")] = 1000,
        threads: Annotated[int, typer.Option(min=1, help="Torch threads.")] = 1,
    ) -> None:
        """Train MACBF and/or PIC on the doorway and intersection (mpc_smg.env); rerun the same
        command to resume an interrupted training."""
        from baselines.errors import BaselineError

        kinds = [k.strip() for k in only.split(",") if k.strip()]
        bad = [k for k in kinds if k not in KINDS]
        if bad or not kinds:
            raise BaselineError(f"--only: {', '.join(bad) or 'nothing'} is not a baseline "
                                f"to train; choose from {', '.join(KINDS)}")
        try:
            import torch
        except ModuleNotFoundError as exc:
            raise BaselineError(f"training needs PyTorch ({exc}); install the 'train' "
                                f"extra") from exc
        from baselines.curves import plot_training_curves
        from baselines.macbf_train import MacbfRecipe, train_macbf
        from baselines.modelfile import default_model_path
        from baselines.pic_train import PicRecipe, train_pic
        from baselines.training import resumable

        torch.set_num_threads(threads)
        target = out if out is not None else default_model_path("macbf").parent
        recipes: dict[str, Any] = {"macbf": MacbfRecipe(episodes=macbf_episodes, seed=seed),
                   "pic": PicRecipe(episodes=pic_episodes, seed=seed)}
        for kind in kinds:  # refuse a mismatched checkpoint before any training starts
            resumable(work / f"{kind}.ckpt.pt", asdict(recipes[kind]))
        for kind in kinds:
            work.mkdir(parents=True, exist_ok=True)
            with progress_bar(TimeElapsedColumn(), TimeRemainingColumn()) as bar:
                task = bar.add_task(kind, total=1)

                def progress(desc: str, done: int, total: int, task: TaskID = task) -> None:
                    bar.update(task, description=desc, completed=done, total=total)

                try:
                    if kind == "macbf":
                        result = train_macbf(work, target / "macbf.npz", recipes["macbf"],
                                             progress=progress)
                    else:
                        result = train_pic(work, target / "pic.npz", recipes["pic"],
                                           progress=progress)
                except KeyboardInterrupt:
                    err_console.print(f"interrupted; the last checkpoint is kept in {work}: "
                                      f"rerun the same command to resume")
                    raise typer.Exit(130) from None
            history = result["history"]
            (work / f"{kind}_history.json").write_text(json.dumps(history), encoding="utf-8")
            figure = plot_training_curves(kind, history, work / f"{kind}_curves.png")
            recent = history[-100:]
            share = {o: sum(h["outcome"] == o for h in recent) for o in
                     ("collision", "success", "timeout")}
            console.print(f"{kind}: {len(history)} episodes, {result['seconds']:.0f} s; last "
                          f"{len(recent)} episodes: {share}; model {result['model']}; curves "
                          f"{figure}")
