r"""A PettingZoo Parallel API environment over the simulator, for learned baselines.

One agent per robot (``robot_0``, ``robot_1``, ...), all acting at once every ``dt``:

- **observation**: the robot's decentralised view as a fixed-size vector
  (:class:`mpc_smg.env.observation.Observer`: own state and goal, the preferred path's
  look-ahead point, the nearest robots and obstacle points within the sensing radius, padded and
  masked);
- **action**: ``(omega, a)`` in the box of the scenario's limits; the simulator's step
  (:func:`mpc_smg.sim.step_robots`) clips it further to the speed range, exactly as in
  ``smg run``;
- **reward** (:class:`RewardWeights`), per robot and step:
  ``progress * ds / (v_max dt) - collision * [in contact] - effort * ((omega/omega_max)^2 +
  (a/a_max)^2) / 2 + goal * [arrived this step]``, with ``ds`` the advance along the robot's
  preferred path (m);
- **termination**: every agent at once when every robot has arrived (within the goal tolerance)
  or when any robot is in contact (:func:`mpc_smg.metrics.clearances` < 0); a robot that arrives
  earlier stays parked (it brakes, whatever its action, and earns nothing more), so the agent set
  is fixed until the episode ends; **truncation**: every agent after ``scenario.duration``;
- **seeding**: ``reset(seed=...)`` seeds the start perturbation (uniform, :class:`StartNoise`);
  with ``scenario`` a list, the scene of each episode is drawn from it too;
- **render**: ``render_mode="rgb_array"`` returns the project's trajectory figure of the episode
  so far (:func:`mpc_smg.reports.plots.plot_trajectories`) as an RGB array.

:meth:`NavigationEnv.rollout` returns the episode as a :class:`mpc_smg.sim.Rollout`, so the
toolbox's metrics and figures apply to anything trained here.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mpc_smg.env.observation import ObservationSpec, Observer
from mpc_smg.errors import ScenarioError
from mpc_smg.metrics import clearances
from mpc_smg.model.dynamics import braking_control
from mpc_smg.scenario import Scenario
from mpc_smg.sim import Rollout, robot_setups, step_robots

__all__ = ["NavigationEnv", "RewardWeights", "StartNoise", "parallel_env"]


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the module docstring)."""

    progress: float = 1.0
    collision: float = 10.0
    effort: float = 0.05
    goal: float = 10.0


@dataclass(frozen=True)
class StartNoise:
    """Half-widths of the uniform perturbation of every start at reset (the table's by
    default: :data:`mpc_smg.reports.episodes.PERTURBATION`)."""

    position: float = 0.02
    """m, in x and in y."""
    heading: float = 0.02
    """rad."""


class NavigationEnv(ParallelEnv):
    """See the module docstring; build it with :func:`parallel_env`."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "mpc_smg_navigation_v0", "render_modes": ["rgb_array"],
        "is_parallelizable": True}

    def __init__(self, scenarios: Sequence[Scenario], render_mode: str | None = None,
                 spec: ObservationSpec | None = None, reward: RewardWeights | None = None,
                 start_noise: StartNoise | None = None) -> None:
        if not scenarios:
            raise ScenarioError("scenario: give at least one scenario")
        counts = {s.n_agents for s in scenarios}
        if len(counts) != 1:
            raise ScenarioError(f"scenario: every scene of one environment needs the same "
                                f"number of robots, got {sorted(counts)}")
        limits = {(s.limits, s.dt) for s in scenarios}
        if len(limits) != 1:
            raise ScenarioError("scenario: every scene of one environment needs the same "
                                "limits and dt")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not one of "
                             f"{self.metadata['render_modes']}")
        self.scenarios = list(scenarios)
        self.render_mode = render_mode
        self.spec = spec or ObservationSpec()
        self.weights = reward or RewardWeights()
        self.noise = start_noise or StartNoise()
        self.possible_agents = [f"robot_{i}" for i in range(scenarios[0].n_agents)]
        self.agents: list[str] = []
        self._rng = np.random.default_rng()
        lim = scenarios[0].limits
        high = np.array([lim.omega_max, lim.a_max], dtype=np.float32)
        # one space object per agent, kept: PettingZoo expects the same object at every call
        self._obs_spaces = {a: spaces.Box(-np.inf, np.inf, shape=(self.spec.size,),
                                          dtype=np.float32) for a in self.possible_agents}
        self._act_spaces = {a: spaces.Box(-high, high, dtype=np.float32)
                            for a in self.possible_agents}

    # spaces -----------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_spaces[agent]

    # episode ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        base = self.scenarios[int(self._rng.integers(len(self.scenarios)))]
        self.scenario = self._perturbed(base)
        self.setups = robot_setups(self.scenario)
        self.observers = [Observer(self.spec, s) for s in self.setups]
        self.states = self.scenario.initial_states()
        self.radii = self.scenario.radii()
        self.caps = self.scenario.capsules()
        self._history = [self.states.copy()]
        self._controls: list[np.ndarray] = []
        self.arrived = np.zeros(len(self.possible_agents), dtype=bool)
        self.t = 0
        self.agents = list(self.possible_agents)
        obs = self._observe()
        return obs, {a: {} for a in self.agents}

    def _perturbed(self, scenario: Scenario) -> Scenario:
        if self.noise.position == 0 and self.noise.heading == 0:
            return scenario
        data = scenario.model_dump(mode="json")
        for agent, x0 in zip(data["agents"], scenario.initial_states(), strict=True):
            dx, dy = self._rng.uniform(-self.noise.position, self.noise.position, 2)
            dth = self._rng.uniform(-self.noise.heading, self.noise.heading)
            agent["start"].update(x=float(x0[0] + dx), y=float(x0[1] + dy),
                                  theta=float(x0[2] + dth))
        return scenario.model_validate(data)

    def others(self, i: int) -> np.ndarray:
        """What robot ``i`` observes of the others: (n-1, 5) ``(x, y, theta, v, r)``."""
        full = np.concatenate([self.states, self.radii[:, None]], axis=1)
        return np.delete(full, i, axis=0)

    def _observe(self) -> dict[str, np.ndarray]:
        return {a: obs(self.states[i], self.others(i)).astype(np.float32)
                for i, (a, obs) in enumerate(zip(self.possible_agents, self.observers,
                                                 strict=True))}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[
            dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool],
            dict[str, dict[str, Any]]]:
        if not self.agents:
            raise RuntimeError("step() after the episode ended: call reset()")
        lim, dt = self.scenario.limits, self.scenario.dt
        u = np.zeros((len(self.possible_agents), 2))
        for i, agent in enumerate(self.possible_agents):
            if self.arrived[i] or agent not in actions:
                u[i] = braking_control(self.states[i, 3], dt, lim.a_max)
            else:
                u[i] = np.asarray(actions[agent], dtype=float).reshape(2)
        s_before = np.array([o.s for o in self.observers])
        was_arrived = self.arrived.copy()
        applied, self.states = step_robots(self.scenario, self.states, u)
        self._history.append(self.states.copy())
        self._controls.append(applied)
        self.t += 1
        obs = self._observe()

        clear = clearances(self.states[None, :, :2], self.radii, self.caps)[0]
        contact = clear < 0
        tol = self.scenario.goal_tolerance
        at_goal = ((np.linalg.norm(self.states[:, :2] - self.scenario.goals(), axis=1)
                    < tol.position) & (self.states[:, 3] < tol.speed))
        self.arrived |= at_goal
        w = self.weights
        progress = np.array([o.s for o in self.observers]) - s_before
        effort = 0.5 * ((applied[:, 0] / lim.omega_max) ** 2 + (applied[:, 1] / lim.a_max) ** 2)
        reward = np.where(was_arrived, 0.0,
                          w.progress * progress / (lim.v_max * dt) - w.effort * effort
                          + w.goal * (self.arrived & ~was_arrived))
        reward = reward - w.collision * contact

        done = bool(contact.any() or self.arrived.all())
        out_of_time = self.t >= self.scenario.n_steps and not done
        names = self.possible_agents
        rewards = {a: float(reward[i]) for i, a in enumerate(names)}
        terms = {a: done for a in names}
        truncs = {a: out_of_time for a in names}
        infos = {a: {"contact": bool(contact[i]), "arrived": bool(self.arrived[i]),
                     "clearance": float(clear[i])} for i, a in enumerate(names)}
        if done or out_of_time:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """The global state: every robot's ``(x, y, theta, v)``, flattened."""
        return self.states.astype(np.float32).ravel()

    # records ----------------------------------------------------------------------------------
    def rollout(self, controller: str = "env") -> Rollout:
        """The episode so far as a :class:`~mpc_smg.sim.Rollout` (no controller timings)."""
        n, T = len(self.possible_agents), len(self._controls)
        return Rollout(scenario=self.scenario, controller=controller,
                       states=np.array(self._history),
                       controls=np.array(self._controls).reshape(T, n, 2),
                       solve_times=np.zeros((T, n)), fallback=np.zeros((T, n), dtype=int),
                       solver_status=np.full((T, n), "ok", dtype=object),
                       setup_times=np.zeros(n),
                       preferred_paths=[s.preferred_path for s in self.setups])

    def render(self) -> np.ndarray | None:
        """The trajectory figure of the episode so far as an (H, W, 3) uint8 array."""
        if self.render_mode is None:
            return None
        from PIL import Image

        from mpc_smg.reports.plots import plot_trajectories

        with tempfile.TemporaryDirectory() as tmp:
            path = plot_trajectories(self.rollout(), Path(tmp) / "frame.png")
            with Image.open(path) as image:
                return np.asarray(image.convert("RGB"))

    def close(self) -> None:
        """Nothing to release: render() opens no window."""


def parallel_env(scenario: str | Path | Scenario | Sequence[str | Path | Scenario] = "doorway",
                 render_mode: str | None = None, spec: ObservationSpec | None = None,
                 reward: RewardWeights | None = None,
                 start_noise: StartNoise | None = None) -> NavigationEnv:
    """The navigation environment of ``scenario``: a built-in name, a YAML file, a
    :class:`~mpc_smg.scenario.Scenario`, or a list of them (one drawn per episode, all with the
    same number of robots)."""
    from mpc_smg.scenarios import get_scenario

    items = [scenario] if isinstance(scenario, str | Path | Scenario) else list(scenario)
    scens = [s if isinstance(s, Scenario) else get_scenario(s) for s in items]
    return NavigationEnv(scens, render_mode=render_mode, spec=spec, reward=reward,
                         start_noise=start_noise)
