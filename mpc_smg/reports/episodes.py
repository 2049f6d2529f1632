"""Run one controller on many scenarios and keep what the reports need: metrics and the run."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from mpc_smg.control.controllers import (
    controller_for_model,
    make_controller,
    read_params_for,
    runtime_options,
)
from mpc_smg.control.nlp import DEFAULT_BACKEND
from mpc_smg.errors import ParamsError
from mpc_smg.metrics import EpisodeMetrics, compute_metrics
from mpc_smg.reference import desired_paths
from mpc_smg.scenario import Scenario
from mpc_smg.sim import Rollout, simulate

__all__ = ["PERTURBATION", "Episode", "model_for", "params_for", "perturb_starts", "run_episode"]

PERTURBATION = {"position_m": 0.02, "heading_rad": 0.02}
"""Half-widths of the uniform start perturbation of ``smg table``'s runs (run 0 is exact)."""


@dataclass(frozen=True)
class Episode:
    label: str
    controller: str
    rollout: Rollout
    metrics: EpisodeMetrics
    desired: list[np.ndarray]


def run_episode(label: str, scenario: Scenario, controller: str, params: BaseModel | None = None,
                backend: str = DEFAULT_BACKEND, model: Path | None = None,
                runtime: str | None = None) -> Episode:
    """One closed-loop episode; ``model``: a distilled controller's model file (None: shipped);
    ``runtime``: the controller's runtime where it has a choice (None: its default)."""
    options: dict[str, object] = {"model": model} if model is not None else {}
    options.update(runtime_options(controller, runtime, strict=False))
    ctrls = [make_controller(controller, params, backend=backend, **options)
             for _ in scenario.agents]
    rollout = simulate(scenario, ctrls)
    desired = desired_paths(scenario)
    return Episode(label, controller, rollout, compute_metrics(rollout, desired), desired)


def model_for(model: Path | None, controllers: Iterable[str]) -> dict[str, Path]:
    """Which of ``controllers`` runs the model file ``model``: the controller whose plugin claims
    the file (e.g. ``livenet`` or ``barriernet``, by the file's kind), which must be among them."""
    if model is None:
        return {}
    controllers = list(controllers)
    kind = controller_for_model(model, prefer=controllers)
    if kind is None:
        raise ParamsError(f"--model: no installed controller runs the model file {model}")
    if kind not in controllers:
        raise ParamsError(f"--model: {model} is a {kind} model, but {kind} is not among the "
                          f"controllers ({', '.join(controllers)})")
    return {kind: model}


def perturb_starts(scenario: Scenario, seed: int, run: int) -> Scenario:
    """A copy with every start moved by U(-2, 2) cm in x and y and U(-0.02, 0.02) rad in
    heading (``facing_goal`` resolved first); run 0 is the scenario itself."""
    if run == 0:
        return scenario
    rng = np.random.default_rng([seed, run])
    data = scenario.model_dump(mode="json")
    starts = scenario.initial_states()
    for agent, x0 in zip(data["agents"], starts, strict=True):
        dx, dy = rng.uniform(-PERTURBATION["position_m"], PERTURBATION["position_m"], 2)
        dth = rng.uniform(-PERTURBATION["heading_rad"], PERTURBATION["heading_rad"])
        agent["start"].update(x=float(x0[0] + dx), y=float(x0[1] + dy), theta=float(x0[2] + dth))
    data["name"] = f"{scenario.name}-run{run}"
    return scenario.model_validate(data)


def params_for(controller: str, source: Path | None, labels: Iterable[str]
               ) -> Callable[[str], BaseModel | None]:
    """Parameters per configuration: one file for all, or a folder of ``<label>.json`` files
    (the tuner's output); a configuration without a file uses the defaults, and a folder with
    a file for none of them is an error (its names do not match)."""
    if source is None:
        return lambda label: None
    if source.is_file():
        params = read_params_for(controller, source)
        return lambda label: params
    if not source.is_dir():
        raise ParamsError(f"--params: {source} is neither a file nor a folder")
    found: dict[str, BaseModel] = {}
    labels = list(labels)
    for label in labels:
        for name in (f"{label}.json", f"{label}.yaml"):
            if (source / name).is_file():
                found[label] = read_params_for(controller, source / name)
                break
    if labels and not found:
        raise ParamsError(f"--params: {source} has no parameter file for any of the "
                          f"{len(labels)} configurations (expected names like {labels[0]}.json)")
    return found.get
