"""Figures and numbers of docs/distillation.md: training curves and closed-loop runs.

``python -m distill.figures MODEL [MODEL ...] --out docs/figures`` writes, per model,
``distill_<kind>_training.png`` (train / validation MSE per epoch, from the file's metadata) and
``distill_<kind>_<scenario>_trajectories.png`` / ``..._speeds.png`` for the doorway, the
intersection, doorway-3 and intersection-4 (matplotlib's Agg canvas; no pyplot), and prints a
Markdown table of the closed-loop results (those four scenarios and the doorway-28 and
intersection-9 suites).

``python -m distill.figures MODEL [MODEL ...] --validation 40`` instead counts the closed-loop
outcomes of each model on 40 fresh perturbations (:func:`closed_loop_validation`) and the mean
makespan ratio of its successes: what the shipped model is chosen by among training seeds
(:mod:`distill.selection`), on episodes that are neither training data nor a test suite.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from distill.export import ModelFile, load_model
from distill.perturb import FAMILIES, Perturbation, draw
from distill.runtime import BarrierNetController, LiveNetController
from distill.selection import ValidationEpisode, outcome_counts, score
from mpc_smg.control.safety import brake_safe_start
from mpc_smg.metrics import EpisodeMetrics, compute_metrics
from mpc_smg.reports.plots import plot_speed_profiles, plot_trajectories
from mpc_smg.scenario import Scenario
from mpc_smg.scenarios import get_scenario, get_suite
from mpc_smg.sim import simulate
from mpc_smg.sweep.episode import makespan_ratio, solo_bound

__all__ = ["VALIDATION_SEED", "closed_loop_validation", "evaluate", "plot_training",
           "validation_perturbations", "write_figures"]

SCENARIOS = ("doorway", "intersection", "doorway-3", "intersection-4")
VALIDATION_SEED = 99
"""Seed of the validation perturbations; the data commands in docs/distillation.md use 0, 1."""


def plot_training(model: ModelFile, path: Path) -> Path:
    history = model.training.get("history", [])
    fig = Figure(figsize=(5.0, 3.2), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    epochs = [h["epoch"] for h in history]
    ax.plot(epochs, [h["train_mse"] for h in history], "o-", label="training")
    ax.plot(epochs, [h["val_mse"] for h in history], "s-", label="validation (held-out episodes)")
    best = model.training.get("best_epoch")
    if best:
        ax.axvline(best, color="0.6", ls="--", lw=1, label=f"best epoch {best}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE of u after the QP (scaled)")
    ax.set_yscale("log")
    ax.set_title(f"{model.kind}: {model.training.get('n_train_samples')} training samples")
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    tmp.replace(path)
    return path


def write_figures(model_path: Path, out: Path) -> list[Path]:
    model = load_model(model_path)
    out.mkdir(parents=True, exist_ok=True)
    paths = [plot_training(model, out / f"distill_{model.kind}_training.png")]
    ctrl = LiveNetController if model.kind == "livenet" else BarrierNetController
    for name in SCENARIOS:
        scen = get_scenario(name)
        rollout = simulate(scen, [ctrl(model=model) for _ in scen.agents])
        stem = f"distill_{model.kind}_{name}"
        paths.append(plot_trajectories(rollout, out / f"{stem}_trajectories.png"))
        paths.append(plot_speed_profiles(rollout, out / f"{stem}_speeds.png"))
    return paths


def _outcome(m: EpisodeMetrics) -> str:
    return next(k for k in ("success", "collision", "deadlock", "timeout") if getattr(m, k))


def _run(model: ModelFile, scen: Scenario, solves: list[float] | None = None
         ) -> EpisodeMetrics:
    """One closed-loop episode; ``solves`` collects the QP solves of every robot-step."""
    ctrl = LiveNetController if model.kind == "livenet" else BarrierNetController
    rollout = simulate(scen, [ctrl(model=model) for _ in scen.agents])
    if solves is not None:
        solves += [info["qp_solves"] for step in rollout.extras for info in step]
    return compute_metrics(rollout, None)


def evaluate(model_path: Path) -> str:
    """Markdown rows: the four scenarios, then the two suites (counts and worst clearance), and
    the QP solves per robot-step over all of them (median and max)."""
    model = load_model(model_path)
    solves: list[float] = []
    lines = [f"| {model.kind} | scenario | outcome | makespan (s) | ΔV (m/s per step) | "
             "min clearance (m) | fallback steps |", "|---|---|---|---|---|---|---|"]
    for name in SCENARIOS:
        m = _run(model, get_scenario(name), solves)
        clear = min(a.min_clearance for a in m.per_agent if a.min_clearance is not None)
        lines.append(f"| | {name} | {_outcome(m)} | "
                     f"{'-' if m.makespan is None else f'{m.makespan:.1f}'} | "
                     f"{m.delta_v:.4f} | {clear:.3f} | {m.fallback_steps} |")
    for suite in ("doorway-28", "intersection-9"):
        ms = [(label, _run(model, scen, solves)) for label, scen in get_suite(suite)]
        outs = [_outcome(m) for _, m in ms]
        solved = outs.count("success")
        clear = min(a.min_clearance for _, m in ms for a in m.per_agent
                    if a.min_clearance is not None)
        spans = [m.makespan for _, m in ms if m.makespan is not None]
        failed = ", ".join(f"{label}: {o}" for (label, _), o in zip(ms, outs, strict=True)
                           if o != "success")
        lines.append(f"| | {suite} | {solved}/{len(ms)} solved, "
                     f"{outs.count('collision')} collisions{'; ' + failed if failed else ''} | "
                     f"{'-' if not spans else f'mean {sum(spans) / len(spans):.1f}'} | | "
                     f"{clear:.3f} | {sum(m.fallback_steps for _, m in ms)} |")
    ordered = sorted(solves)
    lines.append(f"\nQP solves per robot-step over these episodes ({len(ordered)} steps): "
                 f"median {ordered[len(ordered) // 2]:g}, max {ordered[-1]:g}.")
    return "\n".join(lines)


def validation_perturbations(n: int, seed: int = VALIDATION_SEED) -> list[Perturbation]:
    """The first ``n`` perturbations of ``seed`` (every family in turn, the paper's four and the
    crowds, doorway-28's neighbourhood excluded as in the data) whose start keeps the braking
    invariant
    (:func:`~mpc_smg.control.safety.brake_safe_start`): from any other start a contact may be
    unavoidable, and it would say nothing of the model."""
    held_out = [scen for _, scen in get_suite("doorway-28")]
    perts: list[Perturbation] = []
    index = 0
    while len(perts) < n:
        pert = draw(index, seed, FAMILIES, exclude=held_out)
        index += 1
        if brake_safe_start(pert.scenario):
            perts.append(pert)
    return perts


def closed_loop_validation(model_path: Path, n: int, seed: int = VALIDATION_SEED
                           ) -> list[ValidationEpisode]:
    """Each episode's outcome and makespan ratio (:func:`mpc_smg.sweep.makespan_ratio`, the
    sweep's) over :func:`validation_perturbations`, driven on the fast path in batches of one
    map (:func:`distill.fast.batch.simulate_many`; the reference path has the same outcomes,
    ``tests/test_distill_fast.py``)."""
    from distill.fast.batch import simulate_many

    model = load_model(model_path)
    perts = validation_perturbations(n, seed)
    rollouts = simulate_many([p.scenario for p in perts], model, model.kind)
    episodes = []
    for p, r in zip(perts, rollouts, strict=True):
        m = compute_metrics(r, None)
        ratio = makespan_ratio(m.makespan, solo_bound(r.scenario, r.preferred_paths))
        episodes.append(ValidationEpisode(p.scenario.name, p.family, _outcome(m), ratio))
    return episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("models", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument("--validation", type=int, default=0, metavar="N",
                        help="only count closed-loop outcomes on N fresh perturbations")
    args = parser.parse_args()
    for m in args.models:
        if args.validation:
            episodes = closed_loop_validation(m, args.validation)
            detail = ", ".join(f"{f} {o}: {v}"
                               for (f, o), v in sorted(outcome_counts(episodes).items()))
            print(f"{m}: {score(0, episodes)} ({detail})")
            continue
        if not args.no_figures:
            for p in write_figures(m, args.out):
                print(p)
        print(evaluate(m))


if __name__ == "__main__":
    main()
