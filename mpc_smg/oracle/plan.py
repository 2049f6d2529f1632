"""A joint open-loop plan, the replay controller that feeds it to the simulator, and checks."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_smg.control.controllers.base import Observation, RobotSetup, StepInfo
from mpc_smg.model.geometry import point_distances
from mpc_smg.scenario import Scenario
from mpc_smg.sim import Rollout, simulate

__all__ = ["Plan", "ReplayController", "resimulate", "step_clearances"]


@dataclass(frozen=True)
class Plan:
    """Every robot's planned trajectory.

    ``states`` (N+1, n, 4) [m, m, rad, m/s], ``controls`` (N, n, 2) [rad/s, m/s^2]; every robot
    is inside its goal tolerance from step ``reach_step`` on and at rest at step N.
    """

    states: np.ndarray
    controls: np.ndarray
    reach_step: int

    @property
    def n_steps(self) -> int:
        return int(self.controls.shape[0])


class ReplayController:
    """Applies one robot's planned controls in order, then stands still.

    It has the decentralised interface but ignores its observations: the oracle is an
    open-loop plan, and re-simulating it checks that the simulator agrees with the plan.
    """

    name = "oracle"

    def __init__(self, controls: np.ndarray) -> None:
        self.controls = np.asarray(controls, dtype=float).reshape(-1, 2)
        self._t = 0

    def reset(self, setup: RobotSetup) -> None:
        self._t = 0

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        t = self._t
        self._t += 1
        if t < self.controls.shape[0]:
            return self.controls[t].copy(), StepInfo(solver_status="replay")
        return np.zeros(2), StepInfo(solver_status="hold")


def resimulate(scenario: Scenario, plan: Plan) -> Rollout:
    """The plan's controls through :func:`mpc_smg.sim.simulate`, one replay per robot.

    The episode is lengthened if the plan (with its hold) outlasts the scenario's duration.
    """
    duration = max(scenario.duration, plan.n_steps * scenario.dt)
    if duration > scenario.duration:
        scenario = scenario.with_overrides(duration=duration)
    return simulate(scenario, [ReplayController(plan.controls[:, i])
                               for i in range(scenario.n_agents)])


def step_clearances(states: np.ndarray, scenario: Scenario) -> np.ndarray:
    """(T+1,) smallest surface gap (m) between any robot and any robot or obstacle per state."""
    radii = scenario.radii()
    caps = scenario.capsules()
    pos = states[:, :, :2]
    gap = np.full(states.shape[0], np.inf)
    n = scenario.n_agents
    for i in range(n):
        if len(caps):
            gap = np.minimum(gap, point_distances(pos[:, i], caps).min(axis=1) - radii[i])
        for j in range(i + 1, n):
            dist = np.linalg.norm(pos[:, i] - pos[:, j], axis=1)
            gap = np.minimum(gap, dist - radii[i] - radii[j])
    return gap
