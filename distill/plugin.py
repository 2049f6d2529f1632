"""The distilled controllers as plugins of :mod:`mpc_smg.control.controllers` (entry points
``livenet`` and ``barriernet`` of the ``mpc_smg.controllers`` group in ``pyproject.toml``).

Importing this module is light: :mod:`distill.runtime` is imported when a controller is made,
its parameter model is asked for, or a model file is identified.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from mpc_smg.errors import ParamsError

if TYPE_CHECKING:
    from mpc_smg.control.controllers.base import Controller
    from mpc_smg.sweep.episode import EpisodeTask

__all__ = ["BARRIERNET", "LIVENET", "RUNTIMES", "DistilledPlugin"]

RUNTIMES = ("reference", "fast")
"""The reference path (:mod:`distill.runtime`, the default) and the compiled fast path
(:mod:`distill.fast`)."""


class DistilledPlugin:
    """One distilled kind: :func:`distill.runtime.make_distilled` by name, and the owner of the
    model files of that kind (``--model``). ``runtimes``: the reference path (the default) and
    the compiled fast path (:mod:`distill.fast`), chosen by ``make(runtime=...)``."""

    runtimes = RUNTIMES

    def __init__(self, name: str) -> None:
        self.name = name

    @property
    def params_type(self) -> type[BaseModel]:
        from distill.runtime import KINDS

        return KINDS[self.name][1]

    def make(self, params: BaseModel | None = None, backend: str | None = None,
             model: str | Path | None = None, runtime: str = "reference", **options: Any
             ) -> Controller:
        """``backend``: a QP solver name, or an expert's NLP back-end (ignored); ``model``: a
        model file that overrides ``params.model``; ``runtime``: one of :attr:`runtimes`."""
        from distill.runtime import make_distilled

        if options:
            raise ParamsError(f"{self.name}: no such option {', '.join(sorted(options))}")
        return make_distilled(self.name, params, backend, model=model, runtime=runtime)

    def rollout_batch(self, tasks: Sequence[EpisodeTask]) -> Iterator[dict[str, Any]]:
        """Sweep episodes (:class:`mpc_smg.sweep.runner.BatchedRollouts`) on the fast path, in
        lockstep per map and model (:func:`distill.fast.batch.simulate_many`; a sweep turns
        every episode's map, so its batches are mostly of one). Episodes with sensing noise or
        delay run one by one on the reference path, which has the sensing model (delay
        prediction, margin) that the fast path lacks. ``wall_s``: the batch's time shared
        equally by its episodes. An episode that raises is recorded, never raised."""
        from mpc_smg.sensing import Sensing
        from mpc_smg.sweep.episode import run_episode_task

        groups: dict[str | None, list[EpisodeTask]] = {}
        for task in tasks:
            if not Sensing(**task.sensing).exact:
                yield run_episode_task(task)
                continue
            model = task.options.get("model") or (task.params or {}).get("model")
            groups.setdefault(model, []).append(task)
        for model, group in groups.items():
            yield from self._fast_records(group, model)

    def _fast_records(self, tasks: list[EpisodeTask], model: str | None
                      ) -> Iterator[dict[str, Any]]:
        from distill.fast.batch import simulate_many
        from mpc_smg.sweep.episode import error_record, record_from_rollout

        t0 = time.perf_counter()
        scenarios: list[Any] = []
        try:
            scenarios = [task.scenario() for task in tasks]
            rollouts = simulate_many(scenarios, model, self.name)
        except Exception as exc:
            if len(tasks) == 1:  # the episode that raised: its record (and scenario, if built)
                yield error_record(tasks[0], scenarios[0] if scenarios else None, exc,
                                   time.perf_counter() - t0)
                return
            for task in tasks:  # one by one, so that only the episode that raises is lost
                yield from self._fast_records([task], model)
            return
        share = (time.perf_counter() - t0) / len(tasks)
        for task, rollout in zip(tasks, rollouts, strict=True):
            yield record_from_rollout(task, rollout, share)

    def controller_for_model(self, path: Path) -> str | None:
        """The kind written in the model file (an unreadable file raises ``ModelFileError``)."""
        from distill.runtime import get_model

        return get_model(path).kind


LIVENET = DistilledPlugin("livenet")
BARRIERNET = DistilledPlugin("barriernet")
