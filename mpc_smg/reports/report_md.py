"""The solver report as files: ``report.md`` with PNG figures, and the raw figures as JSON and CSV.

Every number in the Markdown comes from :func:`summary`, the same dictionary that is written to
``report.json``, so the text, the tables and the JSON cannot disagree. Per-sample data (each
NLP solve, each QP call) goes to ``nlp_samples.csv`` and ``qp_samples.csv`` so that any figure can
be redrawn.
"""

from __future__ import annotations

import csv
import math
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle

from mpc_smg.reports.nlp_bench import COST_FLOOR_SHARE, OUTCOMES, ClosedLoopRun, Replay
from mpc_smg.reports.qp_bench import WRONG_ANSWER, QpRun
from mpc_smg.reports.solvers import SolverReport
from mpc_smg.runio import write_json

__all__ = ["FIGURES", "summary", "write_solver_report"]

FIGURES = {
    "nlp_times.png": "Per-step NLP solve time in closed loop, per back-end and horizon",
    "nlp_horizon.png": "Median and p95 NLP solve time against the horizon",
    "nlp_outcomes.png": "Closed-loop outcome and share of failed solves per back-end",
    "nlp_gap.png": "Objective gap to IPOPT on the replayed problems",
    "qp_times.png": "Per-step QP time per solver, through qpsolvers and natively",
}
"""File name -> caption of every figure the report draws."""

OUTCOME_COLOURS = {"success": "#4caf50", "collision": "#e53935", "deadlock": "#fb8c00",
                   "timeout": "#9e9e9e", None: "#ffffff"}


def _f(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _stats(values: np.ndarray, scale: float = 1.0) -> tuple[float | None, float | None]:
    if values.size == 0:
        return None, None
    return _f(float(np.median(values)) * scale), _f(float(np.percentile(values, 95)) * scale)


def _closed_row(run: ClosedLoopRun) -> dict[str, Any]:
    median, p95 = _stats(run.solve_ms)
    m = run.metrics or {}
    clear = [a["min_clearance"] for a in m.get("per_agent", []) if a["min_clearance"] is not None]
    stopped = bool(run.calls) and run.rollout is None
    return {"controller": run.controller, "backend": run.backend, "horizon": run.horizon,
            "available": run.reason is None or stopped, "stopped": stopped,
            "reason": run.reason, "solves": len(run.calls),
            "median_ms": median, "p95_ms": p95, "setup_s": _f(run.setup_s),
            "failed_share": _f(run.failed_share), "fallback_steps": m.get("fallback_steps"),
            "outcome": run.outcome, "makespan_s": m.get("makespan"),
            "min_clearance_m": min(clear) if clear else None}


def _replay_row(rep: Replay) -> dict[str, Any]:
    median, p95 = _stats(rep.solve_ms)
    gap = rep.rel_gap[np.isfinite(rep.rel_gap)]
    return {"backend": rep.backend, "horizon": rep.horizon, "problems": int(rep.solve_ms.size),
            "median_ms": median, "p95_ms": p95, "failed_share": rep.failed_share,
            "compared": int(gap.size),
            "gap_median": _f(float(np.median(gap))) if gap.size else None,
            "gap_max_abs": _f(float(np.max(np.abs(gap)))) if gap.size else None}


def _qp_row(run: QpRun) -> dict[str, Any]:
    median, p95 = _stats(run.times_ms, 1e3)
    return {"solver": run.solver, "options": run.options, "label": run.label, "path": run.path,
            "reuse": run.reuse, "median_us": median, "p95_us": p95,
            "max_error": _f(run.max_error), "no_answer": run.no_answer,
            "false_answer": run.false_answer, "correct": run.correct}


def summary(report: SolverReport) -> dict[str, Any]:
    """Every figure of the report as plain JSON values."""
    qp: dict[str, Any] | None = None
    if report.qp is not None:
        b = report.qp
        qp = {"problems": b.n_problems, "infeasible": b.n_infeasible,
              "reference": "exact enumeration of active sets (2 variables)",
              "wrong_answer_threshold": WRONG_ANSWER, "default_max_error": b.default_errors,
              "fixes": b.fixes, "no_native_adapter": b.no_native,
              "runs": [_qp_row(r) for r in b.runs]}
    return {
        "scenario": report.scenario, "horizons": report.horizons,
        "controllers": report.controllers, "steps": report.steps,
        "machine": report.machine, "packages": report.packages,
        "nlp": {"availability": report.availability,
                "closed_loop": [_closed_row(r) for r in report.runs],
                "replay": [_replay_row(r) for r in report.replays],
                "replay_notes": {str(k): v for k, v in report.replay_notes.items()}},
        "qp": qp, "qp_note": report.qp_note,
        "recommendation": report.recommendation, "figures": FIGURES,
    }


# Files ---------------------------------------------------------------------------------------
def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    if not rows:
        path.write_text("", encoding="utf-8")
        return
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _samples(report: SolverReport) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    nlp: list[dict[str, Any]] = []
    for run in report.runs:
        for k, call in enumerate(run.calls):
            nlp.append({"kind": "closed_loop", "controller": run.controller,
                        "backend": run.backend, "horizon": run.horizon, "index": k,
                        "robot": call.robot, "solve_ms": call.seconds * 1e3,
                        "success": call.result.success, "status": call.result.status,
                        "iterations": call.result.iterations, "cost": call.result.cost,
                        "rel_gap": ""})
    for rep in report.replays:
        for k in range(rep.solve_ms.size):
            nlp.append({"kind": "replay", "controller": report.controllers[0],
                        "backend": rep.backend, "horizon": rep.horizon, "index": k, "robot": "",
                        "solve_ms": rep.solve_ms[k], "success": bool(rep.success[k]),
                        "status": "", "iterations": "", "cost": rep.cost[k],
                        "rel_gap": "" if math.isnan(rep.rel_gap[k]) else rep.rel_gap[k]})
    qp = [{"label": run.label, "path": run.path, "index": k, "time_us": run.times_ms[k] * 1e3,
           "error": "" if math.isnan(run.errors[k]) else run.errors[k]}
          for run in (report.qp.runs if report.qp else []) for k in range(run.times_ms.size)]
    return nlp, qp


def write_solver_report(report: SolverReport, folder: Path, command: str = "") -> list[Path]:
    """Write every file of the report into ``folder``; returns their paths."""
    folder = Path(folder)
    data = summary(report)
    write_json(folder / "report.json", data)
    _write_csv(folder / "nlp_closed_loop.csv", data["nlp"]["closed_loop"])
    _write_csv(folder / "nlp_replay.csv", data["nlp"]["replay"])
    qp_rows = [{**r, "options": r["label"]} for r in (data["qp"] or {}).get("runs", [])]
    _write_csv(folder / "qp.csv", qp_rows)
    nlp_samples, qp_samples = _samples(report)
    _write_csv(folder / "nlp_samples.csv", nlp_samples)
    _write_csv(folder / "qp_samples.csv", qp_samples)
    _plot_nlp_times(report, folder / "nlp_times.png")
    _plot_nlp_horizon(report, folder / "nlp_horizon.png")
    _plot_outcomes(report, folder / "nlp_outcomes.png")
    _plot_gap(report, folder / "nlp_gap.png")
    _plot_qp(report, folder / "qp_times.png")
    (folder / "report.md").write_text(_markdown(data, command), encoding="utf-8")
    return sorted(folder.iterdir())


# Figures -------------------------------------------------------------------------------------
def _backends(report: SolverReport) -> list[str]:
    return list(report.availability)


def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=8)


def _plot_nlp_times(report: SolverReport, path: Path) -> None:
    names = _backends(report)
    fig = Figure(figsize=(4.2 * len(report.horizons), 3.6))
    axes = fig.subplots(1, len(report.horizons), squeeze=False, sharey=True)
    for ax, horizon in zip(axes[0], report.horizons, strict=True):
        data, labels = [], []
        for name in names:
            run = next((r for r in report.runs if r.horizon == horizon and r.backend == name
                        and r.controller == report.controllers[0]), None)
            if run is not None and run.calls:
                data.append(run.solve_ms)
                labels.append(name)
        if data:
            ax.boxplot(data, whis=(5, 95), showfliers=True, flierprops={"markersize": 2})
            ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20)
            ax.set_yscale("log")
        else:
            _no_data(ax, "no back-end ran")
        ax.set_title(f"{report.controllers[0]}, horizon {horizon}")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0, 0].set_ylabel("NLP solve time per step [ms]\n(box: quartiles, whiskers: p5-p95)")
    _save(fig, path)


def _plot_nlp_horizon(report: SolverReport, path: Path) -> None:
    fig = Figure(figsize=(10, 3.8))
    axes = fig.subplots(1, 2, sharey=True)
    for name in _backends(report):
        for ax, kind in zip(axes, ("closed loop", "replay"), strict=True):
            points = []
            for horizon in report.horizons:
                if kind == "closed loop":
                    ms = next((r.solve_ms for r in report.runs if r.backend == name
                               and r.horizon == horizon and r.controller == report.controllers[0]
                               and r.calls), None)
                else:
                    ms = next((p.solve_ms for p in report.replays if p.backend == name
                               and p.horizon == horizon), None)
                if ms is not None and ms.size:
                    points.append((horizon, np.median(ms), np.percentile(ms, 95)))
            if points:
                h, med, p95 = np.array(points).T
                (line,) = ax.plot(h, med, "o-", label=f"{name} median")
                ax.plot(h, p95, "s--", color=line.get_color(), alpha=0.6, label=f"{name} p95")
    for ax, kind in zip(axes, ("closed loop", "replay of the IPOPT episode"), strict=True):
        ax.set_title(f"{report.controllers[0]}: {kind}")
        ax.set_xlabel("horizon [steps]")
        ax.set_yscale("log")
        ax.set_xticks(report.horizons)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("NLP solve time [ms]")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    _save(fig, path)


def _plot_outcomes(report: SolverReport, path: Path) -> None:
    names = _backends(report)
    fig = Figure(figsize=(max(5.0, 1.6 + 1.5 * len(report.horizons) * len(report.controllers)),
                          1.2 + 0.55 * len(names)))
    axes = fig.subplots(1, len(report.controllers), squeeze=False)
    for ax, controller in zip(axes[0], report.controllers, strict=True):
        for row, name in enumerate(names):
            for col, horizon in enumerate(report.horizons):
                run = next((r for r in report.runs if r.controller == controller
                            and r.backend == name and r.horizon == horizon), None)
                outcome = run.outcome if run is not None else None
                share = run.failed_share if run is not None else None
                ax.add_patch(Rectangle((col, row), 1, 1, color=OUTCOME_COLOURS[outcome],
                                           ec="k", lw=0.5))
                if outcome is not None:
                    text = f"{outcome}\nfailed {100 * (share or 0):.0f} %"
                else:
                    text = "stopped:\ntoo slow" if run and run.calls else "unavailable"
                ax.text(col + 0.5, row + 0.5, text, ha="center", va="center", fontsize=7)
        ax.set_xlim(0, len(report.horizons))
        ax.set_ylim(len(names), 0)
        ax.set_xticks(np.arange(len(report.horizons)) + 0.5, [f"N={h}" for h in report.horizons])
        ax.set_yticks(np.arange(len(names)) + 0.5, names)
        ax.set_title(controller)
    handles = [Patch(color=OUTCOME_COLOURS[o], label=o) for o in OUTCOMES]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=110)


def _plot_gap(report: SolverReport, path: Path) -> None:
    fig = Figure(figsize=(7, 3.6))
    ax = fig.subplots()
    data, labels = [], []
    for rep in report.replays:
        gap = np.abs(rep.rel_gap[np.isfinite(rep.rel_gap)])
        if rep.backend != "ipopt" and gap.size:
            data.append(np.maximum(gap, 1e-12))
            labels.append(f"{rep.backend}\nN={rep.horizon}")
    if data:
        ax.boxplot(data, whis=(5, 95), flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
        ax.set_yscale("log")
    else:
        _no_data(ax, "no replay to compare (IPOPT missing, or no other back-end)")
    ax.set_ylabel(f"|cost - cost_IPOPT| / max(|cost_IPOPT|, {COST_FLOOR_SHARE:g} median)\n"
                  "(floored at 1e-12)")
    ax.set_title("objective gap on identical problems (both solved)")
    ax.grid(True, axis="y", alpha=0.3)
    _save(fig, path)


def _plot_qp(report: SolverReport, path: Path) -> None:
    runs = report.qp.runs if report.qp is not None else []
    labels = list(dict.fromkeys(r.label for r in runs))
    fig = Figure(figsize=(max(6.0, 1.1 * len(labels)), 4.0))
    ax = fig.subplots()
    if not runs:
        _no_data(ax, report.qp_note or "no QP recorded")
    for k, (path_name, colour) in enumerate((("qpsolvers", "#90caf9"), ("native", "#ffcc80"))):
        for i, label in enumerate(labels):
            run = next((r for r in runs if r.label == label and r.path == path_name), None)
            if run is None:
                continue
            box = ax.boxplot([run.times_ms * 1e3], positions=[i + (k - 0.5) * 0.36],
                             widths=0.32, whis=(5, 95), patch_artist=True,
                             flierprops={"markersize": 2})
            box["boxes"][0].set_facecolor(colour if run.correct else "#ef9a9a")
    ax.set_xticks(range(len(labels)), labels, rotation=25, ha="right", fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("time per QP [µs]")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(handles=[Patch(color="#90caf9", label="qpsolvers.solve_problem"),
                       Patch(color="#ffcc80", label="native API (update / warm start)"),
                       Patch(color="#ef9a9a", label=f"wrong answers (> {WRONG_ANSWER:g})")],
              fontsize=7)
    ax.set_title("distilled controller's QP (2 variables), problems from closed-loop states")
    _save(fig, path)


# Markdown ------------------------------------------------------------------------------------
def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def _table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _recommendation_md(rec: dict[str, Any]) -> str:
    nlp, qp = rec["nlp"], rec["qp"]
    out = ["## Recommendation", "",
           "Computed from the figures below (fastest back-end with no loss of success).", ""]
    verdict = "agrees with" if nlp["agrees_with_default"] else "**differs from**"
    out.append(f"- **NLP (experts): `{nlp['backend']}`** — {nlp['reason']}. This {verdict} "
               f"the toolbox default `DEFAULT_BACKEND = \"{nlp['default']}\"`.")
    if qp["qpsolvers"] is not None:
        verdict = "agrees with" if qp["agrees_with_default"] else "**differs from**"
        out.append(f"- **QP through qpsolvers (distilled runtime): "
                   f"`{qp['qpsolvers']['solver']}`** (median {qp['qpsolvers']['median_us']:.3g} "
                   f"µs, correct on every problem at its defaults). This {verdict} "
                   f"`DEFAULT_QP_SOLVER = \"{qp['default']}\"`; the infeasibility verdict and "
                   f"the experts' safety filter use the exact solver "
                   f"(`mpc_smg.control.safety.qp`).")
    if qp["native"] is not None:
        opts = qp["native"]["options"] or "defaults"
        out.append(f"- **QP natively (a deployed distilled controller): "
                   f"`{qp['native']['solver']}`** with {opts} (median "
                   f"{qp['native']['median_us']:.3g} µs).")
    rows = [[name, s["successes"], s["collision_free"], s["episodes"], s["speed_ms"]]
            for name, s in nlp["scores"].items()]
    out += ["", _table(["NLP back-end", "successes", "collision-free", "episodes",
                        "speed: geo-mean of medians [ms]"], rows)]
    return "\n".join(out)


def _markdown(data: dict[str, Any], command: str) -> str:
    m, nlp, qp = data["machine"], data["nlp"], data["qp"]
    steps = "full episodes" if data["steps"] is None else f"at most {data['steps']} steps"
    out = [f"# Solver report: {data['scenario']}", "",
           f"Generated {datetime.now():%Y-%m-%d %H:%M} by `{command or 'smg report solvers'}`; "
           f"horizons {', '.join(map(str, data['horizons']))}; controllers "
           f"{', '.join(data['controllers'])}; {steps}. Raw figures: `report.json`, "
           "`nlp_closed_loop.csv`, `nlp_replay.csv`, `qp.csv`; samples: `nlp_samples.csv`, "
           "`qp_samples.csv`.", "",
           "Timings depend on the machine and its load: compare back-ends within this report "
           "(they were measured side by side), not across machines.", "",
           "## Machine and packages", "",
           _table(["", ""], [[k, v] for k, v in m.items()]), "",
           _table(["package", "version"], list(data["packages"].items())), "",
           _recommendation_md(data["recommendation"]), "",
           "## Experts (NLP)", "",
           _table(["back-end", "status"], [[k, "available" if v is None else f"unavailable: {v}"]
                                           for k, v in nlp["availability"].items()]), "",
           "Closed loop: every robot's expert on the back-end. Times are the NLP solves of each "
           "robot-step (set-up apart; a step that re-solves a relaxed problem counts both); "
           "*failed share* = robot-steps whose problem as posed was not solved to success (the "
           "controller fell back); *solves* counts every NLP solve.", ""]
    rows = [[r["controller"], r["backend"], r["horizon"],
             r["outcome"] or (r["reason"] if r["stopped"] else f"unavailable: {r['reason']}"),
             r["median_ms"], r["p95_ms"],
             r["setup_s"], r["failed_share"], r["solves"], r["makespan_s"], r["min_clearance_m"]]
            for r in nlp["closed_loop"]]
    out += [_table(["controller", "back-end", "N", "outcome", "median ms", "p95 ms", "set-up s",
                    "failed share", "solves", "makespan s", "min clearance m"], rows), "",
            f"![{FIGURES['nlp_times.png']}](nlp_times.png)", "",
            f"![{FIGURES['nlp_horizon.png']}](nlp_horizon.png)", "",
            f"![{FIGURES['nlp_outcomes.png']}](nlp_outcomes.png)", "",
            f"Replay: the NLP inputs recorded along the {data['controllers'][0]} IPOPT episode, "
            "solved again by every back-end from the same warm start, interleaved problem by "
            f"problem. *gap* = (cost − cost_IPOPT) / max(|cost_IPOPT|, {COST_FLOOR_SHARE:g} "
            "median |cost_IPOPT|) where both succeeded; negative: lower cost than IPOPT.", ""]
    rows = [[r["backend"], r["horizon"], r["problems"], r["median_ms"], r["p95_ms"],
             r["failed_share"], r["compared"], r["gap_median"], r["gap_max_abs"]]
            for r in nlp["replay"]]
    out += [_table(["back-end", "N", "problems", "median ms", "p95 ms", "failed share",
                    "compared", "median gap", "max abs gap"], rows)]
    out += [f"- horizon {h}: {note}" for h, note in nlp["replay_notes"].items()]
    out += ["", f"![{FIGURES['nlp_gap.png']}](nlp_gap.png)", "", "## Distilled per-step QP", ""]
    if qp is None:
        out.append(f"Not measured: {data['qp_note']}.")
    else:
        out += [f"{qp['problems']} QPs built by `mpc_smg.control.safety.step_qp` from the "
                f"closed-loop "
                f"states "
                f"(half with the applied input as `u_ref`, half perturbed); {qp['infeasible']} "
                f"are infeasible. Reference: {qp['reference']}. *Correct* = no missing or false "
                f"answer and max |u − u_exact| ≤ {qp['wrong_answer_threshold']:g}. Native calls "
                "include converting the arrays to the solver's format.", ""]
        rows = [[r["label"], r["path"], r["median_us"], r["p95_us"], r["max_error"],
                 r["no_answer"], r["false_answer"], r["correct"], r["reuse"]]
                for r in qp["runs"]]
        out += [_table(["solver", "path", "median µs", "p95 µs", "max error", "no answer",
                        "false answer", "correct", "reused between calls"], rows), ""]
        for solver, fix in qp["fixes"].items():
            default = qp["default_max_error"][solver]
            native = next((r for r in qp["runs"] if r["solver"] == solver
                           and r["options"] == fix and r["path"] == "native"), None)
            status = ("" if native is None else " Natively, with the same settings and a warm "
                      "start: " + ("correct." if native["correct"] else
                                   f"still not correct (max error {_fmt(native['max_error'])}, "
                                   f"{native['no_answer']} missing answers)."))
            out.append(f"- **{solver}: wrong answers at its defaults** (max error "
                       f"{_fmt(default)}); " + (f"fixed by `{fix}` through qpsolvers.{status}"
                                                if fix is not None else
                                                "no setting tried fixed it."))
        if qp["no_native_adapter"]:
            out.append(f"- no native adapter (qpsolvers only): "
                       f"{', '.join(qp['no_native_adapter'])}")
        out += ["", f"![{FIGURES['qp_times.png']}](qp_times.png)"]
    return "\n".join(out) + "\n"
