"""``smg sweep``: many seeded episodes of one controller over scenario families, on Dask,
resumable, summarised with Wilson intervals (docs/sweeps.md).

Importing the package is light (``smg --help`` imports :mod:`mpc_smg.sweep.cli`): the names
below are imported on first access.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mpc_smg.sweep.episode import (
        EpisodeTask,
        error_record,
        makespan_ratio,
        record_from_rollout,
        run_episode_task,
        solo_bound,
    )
    from mpc_smg.sweep.runner import BatchedRollouts, SweepRequest, run_sweep, tasks_for
    from mpc_smg.sweep.stats import wilson_interval
    from mpc_smg.sweep.store import SweepError, SweepFolder
    from mpc_smg.sweep.summary import summarize

__all__ = [
    "BatchedRollouts",
    "EpisodeTask",
    "SweepError",
    "SweepFolder",
    "SweepRequest",
    "error_record",
    "makespan_ratio",
    "record_from_rollout",
    "run_episode_task",
    "run_sweep",
    "solo_bound",
    "summarize",
    "tasks_for",
    "wilson_interval",
]

_HOME = {"EpisodeTask": "episode", "error_record": "episode", "makespan_ratio": "episode",
         "record_from_rollout": "episode", "run_episode_task": "episode", "solo_bound": "episode",
         "BatchedRollouts": "runner",
         "SweepRequest": "runner", "run_sweep": "runner", "tasks_for": "runner",
         "wilson_interval": "stats", "SweepError": "store", "SweepFolder": "store",
         "summarize": "summary"}


def __getattr__(name: str) -> Any:
    if name in _HOME:
        return getattr(import_module(f"mpc_smg.sweep.{_HOME[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
