"""Run a sweep: the missing episodes of every requested family, on Dask or in this process, each
row saved as soon as it comes back.

Rollouts come from one of two places. By default each episode is one Dask task
(:func:`~mpc_smg.sweep.episode.run_episode_task`), the right grain for the experts, whose
episodes cost seconds. A controller plugin that has a ``rollout_batch`` attribute (the
:class:`BatchedRollouts` protocol; a distilled runtime stepping many episodes in lockstep) runs
its episodes itself, in this process, in batches: the seam where a batched simulator replaces
per-episode rollouts, with the same rows and the same folder.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from mpc_smg.sweep.episode import EpisodeTask, run_episode_task
from mpc_smg.sweep.store import SweepFolder

__all__ = [
    "BATCH_SIZE",
    "BatchedRollouts",
    "SweepRequest",
    "run_sweep",
    "runs_batched",
    "tasks_for",
]

BATCH_SIZE = 64
"""Episodes handed at once to a :class:`BatchedRollouts` plugin."""


@runtime_checkable
class BatchedRollouts(Protocol):
    """A controller plugin that simulates many episodes at once (optional hook)."""

    def rollout_batch(self, tasks: Sequence[EpisodeTask]) -> Iterable[dict[str, Any]]:
        """One record per task (:func:`mpc_smg.sweep.episode.record_from_rollout` of its
        rollout), in any order, each as soon as it is done."""
        ...


@dataclass(frozen=True)
class SweepRequest:
    """What to run: ``episodes`` per family under ``seed``, and how every episode is set up."""

    families: tuple[str, ...]
    episodes: int
    seed: int
    controller: str
    params: dict[str, Any] | dict[str, dict[str, Any] | None] | None
    """One parameter set for every family, or one per family (``per_family``)."""
    per_family: bool
    options: dict[str, str]
    backend: str | None
    sensing: dict[str, Any]

    def config(self) -> dict[str, Any]:
        """What every episode of a folder shares (``sweep.json``): families and episode counts
        may grow on a rerun, nothing else may change."""
        from mpc_smg.scenarios.families import FAMILIES_VERSION

        return {"families_version": FAMILIES_VERSION, "seed": self.seed,
                "controller": self.controller, "params": self.params,
                "per_family_params": self.per_family, "options": self.options,
                "backend": self.backend, "sensing": self.sensing}

    def params_of(self, family: str) -> dict[str, Any] | None:
        if self.per_family:
            return (self.params or {}).get(family)
        return self.params


def tasks_for(request: SweepRequest) -> list[EpisodeTask]:
    """Every episode of the request, family by family, in index order."""
    return [EpisodeTask(family, request.seed, index, request.controller,
                        request.params_of(family), dict(request.options), request.backend,
                        dict(request.sensing))
            for family in request.families for index in range(request.episodes)]


Progress = Callable[[int, int, dict[str, Any] | None], None]


def runs_batched(controller: str) -> bool:
    """Whether ``controller``'s plugin simulates its episodes itself (:class:`BatchedRollouts`)."""
    from mpc_smg.control.controllers import CONTROLLERS

    return isinstance(CONTROLLERS.check(controller), BatchedRollouts)


def run_sweep(request: SweepRequest, folder: SweepFolder, client: Any | None = None,
              progress: Progress | None = None) -> list[tuple[str, int]]:
    """Run every episode of ``request`` that ``folder`` lacks and save each row as it returns;
    the keys of all the request's episodes. ``client``: a Dask client (``None``: run in this
    process, one episode after the other); a batched plugin needs none."""
    from mpc_smg.control.controllers import CONTROLLERS

    tasks = tasks_for(request)
    folder.open(request.config())
    done = folder.done()
    todo = [t for t in tasks if t.key not in done]
    finished = len(tasks) - len(todo)
    if progress is not None:
        progress(finished, len(tasks), None)
    plugin = CONTROLLERS.check(request.controller)
    for record in _records(todo, plugin, client):
        folder.save(record)
        finished += 1
        if progress is not None:
            progress(finished, len(tasks), record)
    return [t.key for t in tasks]


def _records(todo: list[EpisodeTask], plugin: Any, client: Any | None
             ) -> Iterator[dict[str, Any]]:
    if not todo:
        return
    if isinstance(plugin, BatchedRollouts):
        for start in range(0, len(todo), BATCH_SIZE):
            yield from plugin.rollout_batch(todo[start:start + BATCH_SIZE])
        return
    if client is None:
        for task in todo:
            yield run_episode_task(task)
        return
    from dask.base import tokenize

    from mpc_smg.dask_pool import run_tasks

    yield from run_tasks(client, run_episode_task, todo,
                         key=lambda t: f"sweep-{t.family}-{t.index}-{tokenize(t)}")
