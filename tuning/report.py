"""What a tuning run shows: default vs tuned per configuration, and two figures per study.

``summary.md`` and ``summary.json`` hold one row per configuration (outcome, ``delta_path``,
``delta_v`` and makespan of the baseline and of the written parameters); in multi-objective
mode also each feasible Pareto front. Per configuration, ``figures/<config>-history.png`` shows
every complete trial's score (infeasible ones greyed) and the score of what would have been
written after each trial; ``figures/<config>-importance.png`` the PED-ANOVA importance of each
parameter for a good score over the feasible trials. The figures are drawn like
:mod:`mpc_smg.reports.plots` (no pyplot, Agg canvas) and every file is written under a temporary
name and renamed.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import optuna
from matplotlib.ticker import MaxNLocator
from optuna.trial import FrozenTrial

from mpc_smg.reports.plots import new_figure, save_png
from mpc_smg.runio import write_json
from tuning.objective import BASELINE_ATTR, Evaluation, choose
from tuning.study import StudyResult

__all__ = ["MIN_IMPORTANCE_TRIALS", "summary", "write_figures", "write_summary"]

MIN_IMPORTANCE_TRIALS = 3
"""Feasible trials needed before parameter importances mean anything."""


def _evaluated(result: StudyResult) -> list[tuple[FrozenTrial, Evaluation]]:
    return [(t, Evaluation.from_trial(t)) for t in result.complete]


def _xy(points: list[tuple[int, float]]) -> tuple[list[int], list[float]]:
    return [p[0] for p in points], [p[1] for p in points]


def _plot_history(result: StudyResult, path: Path) -> Path:
    rows = _evaluated(result)
    fig = new_figure(7.0, 3.8)
    ax = fig.add_subplot()
    feas = [(t.number, e.score) for t, e in rows if e.feasible]
    infeas = [(t.number, e.score) for t, e in rows if not e.feasible]
    if infeas:
        ax.scatter(*_xy(infeas), marker="x", color="0.6", label="infeasible")
    if feas:
        ax.scatter(*_xy(feas), color="C0", s=18, label="feasible")
    so_far = [(t.number, choose(result.complete[: i + 1])) for i, (t, _) in enumerate(rows)]
    line = [(n, c.evaluation.score) for n, c in so_far if c is not None]
    if line:
        ax.step(*_xy(line), where="post", color="C0", lw=1, label="written so far")
    base = [(t.number, e.score) for t, e in rows if t.user_attrs.get(BASELINE_ATTR)]
    if base:
        ax.scatter(*_xy(base), marker="*", s=120, color="C3", zorder=3,
                   label="baseline")
    if result.choice is not None and result.choice.tuned:
        ax.scatter([result.choice.trial.number], [result.choice.evaluation.score], s=160,
                   facecolors="none", edgecolors="k", zorder=4, label="written")
    if rows and min(e.score for _, e in rows) > 0:
        ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("score = delta_path + eps delta_v [m]")
    ax.set_title(f"{result.study_name}: optimisation history")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return save_png(fig, path)


def _importances(result: StudyResult) -> dict[str, float] | None:
    """PED-ANOVA importances for the score over the feasible trials, None if not meaningful.

    PED-ANOVA measures how far each parameter's distribution in the best 10 % of the trials
    departs from its distribution in all of them: what matters for a *good* score, which is what
    a tuner wants to know. Unlike fANOVA it needs no scikit-learn.
    """
    from optuna.importance import PedAnovaImportanceEvaluator, get_param_importances  # slow

    feasible = [t for t, e in _evaluated(result) if e.feasible]
    if len(feasible) < MIN_IMPORTANCE_TRIALS or len({t.user_attrs["score"] for t in feasible}) < 2:
        return None
    copy = optuna.create_study(directions=["minimize"] * len(feasible[0].values))
    copy.add_trials(feasible)
    try:
        with warnings.catch_warnings():  # it warns that low targets count as good: they do
            warnings.simplefilter("ignore", UserWarning)
            imp = get_param_importances(copy, evaluator=PedAnovaImportanceEvaluator(),
                                        target=lambda t: t.user_attrs["score"])
    except (RuntimeError, ValueError):  # too few distinct trials for its quantile split
        return None
    return {k: float(v) for k, v in imp.items()}


def _plot_importances(result: StudyResult, imp: dict[str, float], path: Path) -> Path:
    names = list(imp)[::-1]
    fig = new_figure(6.0, 0.8 + 0.28 * len(names))
    ax = fig.add_subplot()
    ax.barh(names, [imp[n] for n in names], color="C0")
    n = sum(e.feasible for _, e in _evaluated(result))
    ax.set_xlabel(f"importance for a good score (PED-ANOVA over {n} feasible trials)")
    ax.set_title(f"{result.study_name}: parameter importances, {n} of "
                 f"{len(result.complete)} complete trials ranked")
    ax.grid(alpha=0.3, axis="x")
    return save_png(fig, path)


def write_figures(result: StudyResult, folder: Path) -> dict[str, str | None]:
    """Both figures of one study; the importance figure is left out (None) when fewer than
    :data:`MIN_IMPORTANCE_TRIALS` feasible trials exist or their scores do not vary."""
    history = _plot_history(result, folder / f"{result.label}-history.png")
    imp = _importances(result)
    importance = (None if imp is None else
                  _plot_importances(result, imp, folder / f"{result.label}-importance.png"))
    return {"history": str(history), "importance": None if importance is None
            else str(importance)}


def _brief(ev: Evaluation | None) -> dict[str, Any] | None:
    if ev is None:
        return None
    return {"outcome": ev.outcome, "feasible": ev.feasible, "delta_path": ev.delta_path,
            "delta_v": ev.delta_v, "makespan": ev.makespan, "score": ev.score}


def _row(result: StudyResult, out: Path) -> dict[str, Any]:
    choice = result.choice
    row: dict[str, Any] = {
        "config": result.label, "study": result.study_name,
        "complete_trials": len(result.complete), "skipped": result.skipped,
        "elapsed_s": result.elapsed_s,
        "written": None if choice is None else (
            f"trial {choice.trial.number}" if choice.tuned else "default"),
        "params_file": (None if result.params_path is None
                        else str(result.params_path.relative_to(out))),
        "default": _brief(result.baseline),
        "tuned": None if choice is None else _brief(choice.evaluation),
    }
    if result.pareto:
        row["pareto"] = [{"trial": t.number, "params": t.params,
                          **(_brief(Evaluation.from_trial(t)) or {})}
                         for t in result.pareto]
    return row


def summary(results: Sequence[StudyResult], out: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """The JSON summary: ``meta`` (how the run was made), one row per configuration, totals."""
    rows = [_row(r, out) for r in results]

    def count(side: str) -> int:
        return sum(1 for r in rows if r[side] is not None and r[side]["feasible"])

    return {**meta, "configurations": rows, "totals": {
        "configurations": len(rows), "solved_default": count("default"),
        "solved_tuned": count("tuned"),
        "improved": sum(1 for r in rows if r["written"] not in (None, "default")),
        "collisions_tuned": sum(1 for r in rows
                                if r["tuned"] is not None and r["tuned"]["outcome"] == "collision"),
    }}


def _num(x: float | None, scale: float = 1.0) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x * scale:.4g}"


def _markdown(data: dict[str, Any]) -> str:
    lines = [f"# Tuning summary: {data['target']} / {data['controller']}", "",
             f"{data['trials']} complete trials per configuration"
             f"{' (multi-objective)' if data['multi'] else ''}; storage `{data['storage']}`, "
             f"studies `{data['study']}/<config>`.", "",
             "| config | trials | outcome default | outcome tuned | delta_path [mm] default "
             "/ tuned | delta_v [mm/s] default / tuned | makespan [s] default / tuned | "
             "written |",
             "|---|---|---|---|---|---|---|---|"]
    for r in data["configurations"]:
        d, t = r["default"] or {}, r["tuned"] or {}

        def pair(key: str, scale: float, d: dict[str, Any] = d, t: dict[str, Any] = t) -> str:
            return f"{_num(d.get(key), scale)} / {_num(t.get(key), scale)}"

        lines.append(f"| {r['config']} | {r['complete_trials']} | {d.get('outcome', 'n/a')} | "
                     f"{t.get('outcome', 'n/a')} | {pair('delta_path', 1e3)} | "
                     f"{pair('delta_v', 1e3)} | {pair('makespan', 1.0)} | "
                     f"{r['written'] or 'nothing'} |")
    tot = data["totals"]
    lines += ["", f"Solved (all robots at their goals, no collision, no fallback): "
              f"{tot['solved_default']}/{tot['configurations']} with the defaults, "
              f"{tot['solved_tuned']}/{tot['configurations']} tuned; tuned parameters written "
              f"for {tot['improved']}, the defaults for the rest; collisions (tuned): "
              f"{tot['collisions_tuned']}."]
    for r in data["configurations"]:
        if r.get("pareto"):
            lines += ["", f"## Pareto front: {r['config']}", "",
                      "| trial | delta_path [mm] | delta_v [mm/s] | makespan [s] |",
                      "|---|---|---|---|"]
            lines += [f"| {p['trial']} | {_num(p['delta_path'], 1e3)} | "
                      f"{_num(p['delta_v'], 1e3)} | {_num(p['makespan'])} |"
                      for p in r["pareto"]]
    return "\n".join(lines) + "\n"


def write_summary(results: Sequence[StudyResult], out: Path,
                  meta: dict[str, Any]) -> tuple[Path, Path]:
    """``summary.json`` and ``summary.md`` in ``out``, each written atomically."""
    data = summary(results, out, meta)
    json_path = write_json(out / "summary.json", data)
    md_path = out / "summary.md"
    tmp = md_path.with_name(md_path.name + ".tmp")
    tmp.write_text(_markdown(data), encoding="utf-8")
    tmp.replace(md_path)
    return md_path, json_path
