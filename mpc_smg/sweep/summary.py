"""The summary of a sweep: outcome rates with 95 % Wilson intervals per family, per robot count
and overall; makespan against the solo bound; minimum clearance; fallback counts by code. As a
dict (``summary.json``), a terminal table, markdown and figures."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mpc_smg.sweep.episode import OUTCOMES
from mpc_smg.sweep.stats import wilson_interval

if TYPE_CHECKING:
    from rich.table import Table

__all__ = ["RATES", "group_summary", "summarize", "summary_markdown", "summary_table",
           "write_figures"]

RATES = ("success", "collision", "deadlock", "timeout")
"""The outcomes with a rate and an interval (``error`` is counted apart)."""


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "median": None, "p90": None, "max": None, "min": None}
    arr = np.asarray(values, float)
    return {"n": len(values), "median": float(np.median(arr)),
            "p90": float(np.quantile(arr, 0.9)), "max": float(arr.max()), "min": float(arr.min())}


def group_summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    """One entry: ``episodes``, ``<outcome>_rate`` with ``<outcome>_rate_low`` and
    ``<outcome>_rate_high`` (95 % Wilson) for success, collision, deadlock and timeout,
    ``errors``, the makespan ratio to the solo bound and the makespan (successes), the minimum
    clearance (``min`` over episodes and the 5th percentile) and robot-steps by fallback code."""
    n = len(records)
    counts = Counter(r["outcome"] for r in records)
    entry: dict[str, Any] = {"episodes": n}
    for outcome in RATES:
        k = counts.get(outcome, 0)
        low, high = wilson_interval(k, n) if n else (None, None)
        entry.update({f"{outcome}_rate": k / n if n else None, f"{outcome}_rate_low": low,
                      f"{outcome}_rate_high": high, f"{outcome}es" if outcome == "success"
                      else f"{outcome}s": k})
    entry["errors"] = counts.get("error", 0)
    ok = [r for r in records if r["outcome"] == "success"]
    entry["makespan_ratio"] = _quantiles([r["makespan_ratio"] for r in ok
                                          if r["makespan_ratio"] is not None])
    entry["makespan_s"] = _quantiles([r["makespan"] for r in ok if r["makespan"] is not None])
    clear = [r["min_clearance"] for r in records if r["min_clearance"] is not None]
    entry["min_clearance_m"] = {"min": min(clear) if clear else None,
                                "p05": float(np.quantile(clear, 0.05)) if clear else None}
    fallbacks: Counter[str] = Counter()
    for r in records:
        fallbacks.update(json.loads(r["fallback_counts"] or "{}"))
    entry["fallback_robot_steps"] = _by_code(fallbacks)
    entry["episodes_with_fallback"] = sum(1 for r in records if r["fallback_steps"])
    return entry


def _by_code(counts: Counter[str]) -> dict[str, int]:
    """Robot-steps by shield stage, keyed ``"<code> <NAME>"`` in code order."""
    from mpc_smg.control.safety.shield import Fallback

    return {f"{Fallback[name].value} {name}": int(counts[name])
            for name in sorted(counts, key=lambda name: Fallback[name].value)}


def summarize(records: list[dict[str, Any]], header: dict[str, Any]) -> dict[str, Any]:
    """``summary.json``: ``header`` (command, configuration, wall time), then ``all``,
    ``families`` (by name, in the order first seen) and ``robots`` (by count)."""
    families: dict[str, list[dict[str, Any]]] = {}
    robots: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        families.setdefault(r["family"], []).append(r)
        if r["n_robots"] is not None:
            robots.setdefault(int(r["n_robots"]), []).append(r)
    errors = [{"family": r["family"], "index": r["index"], "error": r["error"]}
              for r in records if r["outcome"] == "error"]
    return {**header, "all": group_summary(records),
            "families": {f: group_summary(rs) for f, rs in families.items()},
            "robots": {str(n): group_summary(robots[n]) for n in sorted(robots)},
            "errors": errors[:20], "outcomes": list(OUTCOMES)}


def _pct(entry: dict[str, Any], outcome: str) -> str:
    rate = entry[f"{outcome}_rate"]
    if rate is None:
        return "n/a"
    return (f"{100 * rate:.1f} [{100 * entry[f'{outcome}_rate_low']:.1f}, "
            f"{100 * entry[f'{outcome}_rate_high']:.1f}]")


def _fmt(x: float | None, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def _rows(summary: dict[str, Any]) -> list[list[str]]:
    rows = []
    groups = [(f, e) for f, e in summary["families"].items()]
    groups += [(f"{n} robots", e) for n, e in summary["robots"].items()]
    groups.append(("all", summary["all"]))
    for name, e in groups:
        fb = {k.split(" ", 1)[1]: v for k, v in e["fallback_robot_steps"].items()
              if not k.startswith("0 ")}
        rows.append([name, str(e["episodes"]), *(_pct(e, o) for o in RATES), str(e["errors"]),
                     _fmt(e["makespan_ratio"]["median"], ".2f"),
                     _fmt(e["makespan_ratio"]["p90"], ".2f"),
                     _fmt(e["min_clearance_m"]["min"], ".3f"),
                     ", ".join(f"{k} {v}" for k, v in fb.items()) or "-"])
    return rows


_HEADERS = ["group", "episodes", "success % [95 % CI]", "collision %", "deadlock %",
            "timeout %", "errors", "makespan / solo (median)", "p90", "min clearance m",
            "fallback robot-steps"]


def summary_table(summary: dict[str, Any]) -> Table:
    """The terminal table: one row per family, per robot count, and overall."""
    from rich.table import Table

    table = Table(*_HEADERS, title=f"sweep: {summary['controller']}, seed {summary['seed']}")
    for row in _rows(summary):
        table.add_row(*row)
    return table


def summary_markdown(summary: dict[str, Any]) -> str:
    """``summary.md``: the command, the configuration, the table and the figures."""
    lines = [f"# Sweep: {summary['controller']}", "", f"`{summary['command']}`", "",
             f"- seed {summary['seed']}, sensing {json.dumps(summary['sensing'])}",
             f"- {summary['all']['episodes']} episodes; wall time this run "
             f"{summary['wall_seconds_this_run']:.0f} s",
             "- rates in %, with 95 % Wilson intervals; makespan over the solo bound (the "
             "slowest robot's fastest time alone along its preferred path), successes only",
             "", "| " + " | ".join(_HEADERS) + " |", "|" + "---|" * len(_HEADERS)]
    lines += ["| " + " | ".join(row) + " |" for row in _rows(summary)]
    lines += ["", "![rates](figures/rates.png)", "",
              "![makespan over the solo bound](figures/makespan_ratio.png)", "",
              "![minimum clearance](figures/clearance.png)", ""]
    return "\n".join(lines)


def write_figures(summary: dict[str, Any], records: list[dict[str, Any]], folder: Path
                  ) -> list[Path]:
    """``rates.png`` (outcome rates per family with their intervals), ``makespan_ratio.png``
    and ``clearance.png`` (per family), written atomically."""
    from mpc_smg.reports.plots import new_figure, save_png

    families = list(summary["families"])
    x = np.arange(len(families))
    fig = new_figure(max(6.0, 1.1 * len(families) + 2), 3.6)
    ax = fig.add_subplot()
    width = 0.2
    for k, outcome in enumerate(RATES):
        entries = [summary["families"][f] for f in families]
        rate = np.array([100 * e[f"{outcome}_rate"] for e in entries])
        low = rate - np.array([100 * e[f"{outcome}_rate_low"] for e in entries])
        high = np.array([100 * e[f"{outcome}_rate_high"] for e in entries]) - rate
        ax.bar(x + (k - 1.5) * width, rate, width, yerr=[low, high], capsize=2, label=outcome)
    ax.set_xticks(x, families, rotation=30, ha="right")
    ax.set_ylabel("% of episodes (95 % Wilson)")
    ax.set_ylim(0, 105)
    ax.legend(ncol=4, fontsize="small", loc="upper center", bbox_to_anchor=(0.5, 1.15))
    paths = [save_png(fig, folder / "rates.png")]
    for name, column, label, zero in (
            ("makespan_ratio", "makespan_ratio", "makespan / solo bound (successes)", 1.0),
            ("clearance", "min_clearance", "minimum clearance, m", 0.0)):
        fig = new_figure(max(6.0, 1.1 * len(families) + 2), 3.4)
        ax = fig.add_subplot()
        data = [[r[column] for r in records if r["family"] == f and r[column] is not None
                 and (column != "makespan_ratio" or r["outcome"] == "success")] or [np.nan]
                for f in families]
        ax.boxplot(data, tick_labels=families, whis=(0, 100))
        ax.axhline(zero, color="0.5", lw=0.8, ls="--")
        ax.set_ylabel(label)
        ax.tick_params(axis="x", rotation=30)
        paths.append(save_png(fig, folder / f"{name}.png"))
    return paths
