r"""Seeded perturbations of the scenario families: the expert's training episodes.

The families and their ranges are :mod:`mpc_smg.scenarios.families` (any of them, drawn
unturned; by default the paper's scenes,
:data:`~mpc_smg.scenarios.families.TRAINING_FAMILIES`); this module numbers the draws and keeps
the hold-out.

Perturbation ``i`` of seed ``s`` uses ``numpy.random.default_rng([s, i])``: the same ``(s, i)``
gives the same scenario on every machine, which is what makes the dataset resumable.

Hold-out: :func:`near_configuration` tells whether a perturbation lies within
:data:`HOLDOUT_RADIUS` of a suite's configuration (every robot, in some order, within 0.1 m in
start and goal, 0.2 rad in heading and 0.1 m/s in speed); ``smg dataset --exclude-suite`` redraws
such perturbations so that the suite's configurations, and their near neighbours, are never
seen in training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import permutations

import numpy as np

from mpc_smg.scenario import Scenario
from mpc_smg.scenarios.families import FAMILIES as _ALL
from mpc_smg.scenarios.families import TRAINING_FAMILIES, build

__all__ = [
    "FAMILIES",
    "HOLDOUT_RADIUS",
    "Perturbation",
    "draw",
    "near_configuration",
]

FAMILIES = tuple(_ALL)
"""Every family a perturbation may be drawn from."""
HOLDOUT_RADIUS = {"position_m": 0.1, "heading_rad": 0.2, "speed_mps": 0.1}
"""How close (every robot) a perturbation must be to a held-out configuration to be redrawn."""
_MAX_REDRAWS = 1000


@dataclass(frozen=True)
class Perturbation:
    """One training episode: a label, its family and the scenario."""

    index: int
    label: str
    family: str
    scenario: Scenario


def _robots(scenario: Scenario) -> np.ndarray:
    """(n, 7): start x, y, theta, v, goal x, y per robot."""
    goals = scenario.goals()
    return np.concatenate([scenario.initial_states(), goals], axis=1)


def near_configuration(scenario: Scenario, configs: list[Scenario]) -> bool:
    """Whether ``scenario`` lies within :data:`HOLDOUT_RADIUS` of any of ``configs``."""
    mine = _robots(scenario)
    r = HOLDOUT_RADIUS
    for other in configs:
        theirs = _robots(other)
        if theirs.shape != mine.shape:
            continue
        for perm in permutations(range(len(mine))):
            t = theirs[list(perm)]
            dpos = np.linalg.norm(mine[:, :2] - t[:, :2], axis=1)
            dgoal = np.linalg.norm(mine[:, 4:6] - t[:, 4:6], axis=1)
            dth = np.abs((mine[:, 2] - t[:, 2] + math.pi) % (2 * math.pi) - math.pi)
            dv = np.abs(mine[:, 3] - t[:, 3])
            if (np.all(dpos < r["position_m"]) and np.all(dgoal < r["position_m"])
                    and np.all(dth < r["heading_rad"]) and np.all(dv < r["speed_mps"])):
                return True
    return False


def draw(index: int, seed: int, families: tuple[str, ...] = TRAINING_FAMILIES,
         exclude: list[Scenario] | None = None) -> Perturbation:
    """Perturbation ``index`` of ``seed``: family ``families[index % len(families)]``.

    With ``exclude``, a draw near one of those scenarios is redrawn from the same generator
    (deterministic too).
    """
    family = families[index % len(families)]
    if family not in FAMILIES:
        raise ValueError(f"family: unknown {family!r}; choose from {', '.join(FAMILIES)}")
    rng = np.random.default_rng([seed, index])
    for _ in range(_MAX_REDRAWS):
        scen = build(family, rng)
        if not exclude or not near_configuration(scen, exclude):
            label = f"{family}-s{seed}-{index:05d}"
            return Perturbation(index, label, family, scen.with_overrides(name=label))
    raise RuntimeError(f"perturbation {index}: every draw was near a held-out configuration")
