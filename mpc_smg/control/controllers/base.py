"""What every controller sees and returns. Decentralised by construction: a controller is set up
with its own robot's data only, and at each step observes the others' ``(x, y, theta, v, r)``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from mpc_smg.control.safety.sensing import EXACT, Spread
from mpc_smg.control.safety.shield import Fallback
from mpc_smg.model.geometry import Capsules
from mpc_smg.scenario import GoalTolerance, Limits

__all__ = ["Controller", "Fallback", "Observation", "RobotSetup", "StepInfo"]


@dataclass(frozen=True)
class RobotSetup:
    """Everything a robot knows before the episode: its own task, the map and the clock."""

    dt: float
    limits: Limits
    goal_tolerance: GoalTolerance
    goal: np.ndarray
    radius: float
    obstacles: Capsules
    preferred_path: np.ndarray
    """(m, 2) polyline from the start to the goal around the static obstacles."""
    n_robots: int = 1
    """Robots in the scene (known from the start, like the map); sizes a controller's slots."""
    observation_delay: int = 0
    """Steps by which the observations of the others lag (the sensing's delay): a controller
    moves them on by as much (:func:`mpc_smg.sensing.predict_forward`)."""
    sensing_margin: float = 0.0
    """m by which the safety checks grow every other robot's radius, for the noise and delay of
    the observations (:func:`mpc_smg.control.safety.sensing_margin`; 0 when they are exact)."""
    sensing_spread: Spread = EXACT
    """How far the others' true speeds and headings may lie from the observed ones, which the
    braking invariant widens its samples by (:func:`mpc_smg.control.safety.observation_spread`)."""

    @property
    def exact_observations(self) -> bool:
        """The robot sees the others as they are (no noise, no delay): then every robot decides
        the liveness orders from the same numbers (:class:`mpc_smg.model.liveness.RoleBook`)."""
        return (self.observation_delay == 0 and self.sensing_margin == 0.0
                and self.sensing_spread == EXACT)


@dataclass(frozen=True)
class Observation:
    """One robot's view at one step."""

    state: np.ndarray
    """(4,) own ``(x, y, theta, v)``."""
    others: np.ndarray
    """(k, 5) the other robots' ``(x, y, theta, v, r)``."""


@dataclass(frozen=True)
class StepInfo:
    """What happened inside one controller call."""

    fallback: Fallback = Fallback.NONE
    """The shield stage that chose the control (:class:`mpc_smg.control.safety.Fallback`)."""
    solver_status: str = "ok"
    iterations: int = 0
    extras: dict[str, float] = field(default_factory=dict)
    """Controller-specific scalars (e.g. slack used, liveness role), logged per step."""


class Controller(Protocol):
    """A per-robot controller. ``reset`` may build solvers; ``act`` is the timed per-step call."""

    name: str

    def reset(self, setup: RobotSetup) -> None: ...

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]: ...
