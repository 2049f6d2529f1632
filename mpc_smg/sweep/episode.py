"""One sweep episode, from its key to a flat record: the task travels to a Dask worker as plain
data, the record comes back as plain data, and nothing here reads or writes a file."""

from __future__ import annotations

import json
import math
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_smg.scenario import Scenario

__all__ = ["OUTCOMES", "EpisodeTask", "error_record", "makespan_ratio", "record_from_rollout",
           "run_episode_task", "solo_bound"]

OUTCOMES = ("success", "collision", "deadlock", "timeout", "error")
"""Exactly one per episode; ``error``: the episode raised (a counted failure, never a crash)."""


@dataclass(frozen=True)
class EpisodeTask:
    """Everything one episode needs: the family, the seeds, the controller and the sensing."""

    family: str
    seed: int
    index: int
    controller: str
    params: dict[str, Any] | None = None
    """The controller's parameters as content (``None``: its defaults)."""
    options: dict[str, str] = field(default_factory=dict)
    """The controller plugin's options (``model``: a model file's path)."""
    backend: str | None = None
    sensing: dict[str, Any] = field(default_factory=dict)
    """:class:`mpc_smg.sensing.Sensing` fields (empty: exact observations)."""

    @property
    def key(self) -> tuple[str, int]:
        return self.family, self.index

    @property
    def sensing_seed(self) -> list[int]:
        """The noise's seed: the episode's own, one word longer than its scenario's."""
        from mpc_smg.scenarios.families import family_id

        return [self.seed, family_id(self.family), self.index, 2]

    def scenario(self) -> Scenario:
        from mpc_smg.scenarios.families import sample

        return sample(self.family, self.seed, self.index)


def solo_bound(scenario: Scenario, paths: list[np.ndarray]) -> float | None:
    """s; the slowest robot's 1-D time bound along its preferred path at the speed and
    acceleration limits (:func:`mpc_smg.oracle.bounds.min_steps_1d`): what it needs alone, at
    best, on the route it tracks. None if some robot cannot make it within ten durations."""
    from mpc_smg.oracle.bounds import min_steps_1d

    lim, tol, dt = scenario.limits, scenario.goal_tolerance, scenario.dt
    worst = 0
    for x0, path in zip(scenario.initial_states(), paths, strict=True):
        length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
        steps = min_steps_1d(length, float(x0[3]), dt, lim.v_max, lim.a_max, tol.speed,
                             tol.position, 10 * scenario.n_steps)
        if steps is None:
            return None
        worst = max(worst, steps)
    return worst * dt


def makespan_ratio(makespan: float | None, bound: float | None) -> float | None:
    """The makespan over the episode's :func:`solo_bound`: how much longer the robots take
    together than the slowest alone, at best. None unless both are known (a failed episode has
    no makespan)."""
    return _finite(makespan / bound) if makespan is not None and bound else None


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def record_from_rollout(task: EpisodeTask, rollout: Any, wall_s: float) -> dict[str, Any]:
    """The record of a finished episode (the metrics of :func:`mpc_smg.metrics.compute_metrics`,
    without ``delta_path``: a sweep runs no solo reference)."""
    from mpc_smg.metrics import compute_metrics

    scenario = rollout.scenario
    m = compute_metrics(rollout, None)
    outcome = next(k for k in OUTCOMES if getattr(m, k))
    clearances = [a.min_clearance for a in m.per_agent if a.min_clearance is not None]
    bound = solo_bound(scenario, rollout.preferred_paths)
    return {
        **_key_fields(task, scenario), "outcome": outcome,
        "makespan": _finite(m.makespan), "solo_bound": bound,
        "makespan_ratio": makespan_ratio(m.makespan, bound),
        "min_clearance": min(clearances) if clearances else None,
        "delta_v": _finite(m.delta_v), "fallback_steps": int(m.fallback_steps),
        "fallback_counts": json.dumps(m.fallback_counts, sort_keys=True),
        "cycle_ms_median": _finite(m.cycle_time_ms.get("median")),
        "cycle_ms_p95": _finite(m.cycle_time_ms.get("p95")),
        "steps": int(rollout.n_steps), "wall_s": float(wall_s), "error": None,
    }


def _key_fields(task: EpisodeTask, scenario: Scenario | None) -> dict[str, Any]:
    return {"family": task.family, "index": task.index, "seed": task.seed,
            "n_robots": scenario.n_agents if scenario is not None else None,
            "controller": task.controller,
            "scenario": (json.dumps(scenario.model_dump(mode="json"), sort_keys=True)
                         if scenario is not None else None)}


def run_episode_task(task: EpisodeTask) -> dict[str, Any]:
    """Build the scenario and the controllers, run the episode and return its record. Any error
    of the episode is recorded (outcome ``error``) rather than raised."""
    from mpc_smg.control.controllers import make_controller, params_type
    from mpc_smg.sensing import Sensing
    from mpc_smg.sim import simulate

    t0 = time.perf_counter()
    scenario: Scenario | None = None
    try:
        scenario = task.scenario()
        params = (params_type(task.controller).model_validate(task.params)
                  if task.params is not None else None)
        controllers = [make_controller(task.controller, params, backend=task.backend,
                                       **task.options) for _ in scenario.agents]
        rollout = simulate(scenario, controllers, sensing=Sensing(**task.sensing),
                           sensing_seed=task.sensing_seed)
        return record_from_rollout(task, rollout, time.perf_counter() - t0)
    except Exception as exc:  # a broken episode is a counted failure, never a crash
        return error_record(task, scenario, exc, time.perf_counter() - t0)


def error_record(task: EpisodeTask, scenario: Scenario | None, exc: Exception, wall_s: float
                 ) -> dict[str, Any]:
    """The record of an episode that raised ``exc`` (outcome ``error``, where it was raised)."""
    last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    where = f" ({last.filename}:{last.lineno})" if last is not None else ""
    return {**_key_fields(task, scenario), "outcome": "error", "makespan": None,
            "solo_bound": None, "makespan_ratio": None, "min_clearance": None,
            "delta_v": None, "fallback_steps": 0, "fallback_counts": "{}",
            "cycle_ms_median": None, "cycle_ms_p95": None, "steps": 0, "wall_s": float(wall_s),
            "error": f"{type(exc).__name__}: {exc}{where}"}
