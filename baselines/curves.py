"""Training curves of the learned baselines as figures (the project's figure helpers)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mpc_smg.reports.plots import new_figure, save_png

__all__ = ["plot_training_curves"]

WINDOW = 50
"""Episodes of the moving averages."""


def _smooth(values: np.ndarray) -> np.ndarray:
    k = min(WINDOW, len(values))
    return np.convolve(values, np.ones(k) / k, mode="valid") if k else values


def plot_training_curves(kind: str, history: list[dict[str, Any]], path: Path) -> Path:
    """Left: the training losses (MACBF) or the team return (PIC) per episode; right: the share
    of episodes that collided, succeeded and timed out, over the last ``WINDOW`` episodes."""
    fig = new_figure(10.0, 3.6)
    ax1, ax2 = fig.subplots(1, 2)
    ep = np.array([h["episode"] for h in history])
    keys = (["dang", "safe", "dang_deriv", "safe_deriv", "action"] if kind == "macbf"
            else ["return"])
    for key in keys:
        vals = np.array([h.get(key, np.nan) for h in history], dtype=float)
        ok = np.isfinite(vals)
        if ok.any():
            sm = _smooth(vals[ok])
            ax1.plot(ep[ok][len(ep[ok]) - len(sm):], sm, label=key)
    ax1.set_xlabel("episode")
    ax1.set_ylabel("loss term" if kind == "macbf" else "team return")
    if kind == "macbf":
        ax1.set_yscale("symlog", linthresh=1e-3)
    ax1.legend(fontsize=7)
    for outcome in ("collision", "success", "timeout"):
        share = np.array([h["outcome"] == outcome for h in history], dtype=float)
        sm = _smooth(share)
        ax2.plot(ep[len(ep) - len(sm):], sm, label=outcome)
    ax2.set_ylim(-0.02, 1.02)
    ax2.set_xlabel("episode")
    ax2.set_ylabel(f"share of the last {WINDOW} episodes")
    ax2.legend(fontsize=7)
    fig.suptitle(f"{kind} training ({len(history)} episodes)")
    return save_png(fig, path)
