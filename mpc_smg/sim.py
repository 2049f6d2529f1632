"""Decentralised closed-loop simulator: one controller per robot, all stepped together.

With a :class:`~mpc_smg.sensing.Sensing` model, each robot observes the others with seeded
noise and a delay (:func:`mpc_smg.sensing.perceive`); every controller is told the margin its
safety checks keep for it (``RobotSetup.sensing_margin``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from mpc_smg.control.controllers.base import Controller, Observation, RobotSetup, StepInfo
from mpc_smg.control.safety.sensing import EXACT, observation_spread, sensing_margin
from mpc_smg.model.dynamics import clip_control, euler_step
from mpc_smg.scenario import Scenario
from mpc_smg.sensing import Sensing, perceive

__all__ = ["Rollout", "robot_setups", "simulate", "step_robots"]


@dataclass
class Rollout:
    """A closed-loop episode. Time index ``t`` runs over control steps of ``scenario.dt``.

    Arrays: ``states`` (T+1, n, 4) [m, m, rad, m/s]; ``controls`` (T, n, 2) [rad/s, m/s^2] as
    applied (after clipping); ``solve_times`` (T, n) wall time of each controller call [s];
    ``fallback`` (T, n) :class:`Fallback` codes; ``solver_status`` (T, n) strings;
    ``setup_times`` (n,) time to build each controller [s].
    """

    scenario: Scenario
    controller: str
    states: np.ndarray
    controls: np.ndarray
    solve_times: np.ndarray
    fallback: np.ndarray
    solver_status: np.ndarray
    setup_times: np.ndarray
    preferred_paths: list[np.ndarray]
    extras: list[list[dict[str, float]]] = field(default_factory=list)
    """Per step, per robot: the controller's extra scalars."""

    @property
    def n_steps(self) -> int:
        return int(self.controls.shape[0])

    @property
    def times(self) -> np.ndarray:
        """(T+1,) time of each state, s."""
        return np.arange(self.states.shape[0]) * self.scenario.dt


def robot_setups(scenario: Scenario, sensing: Sensing | None = None) -> list[RobotSetup]:
    """Each robot's private set-up: its goal, its preferred path, the shared static map and the
    margin for the ``sensing`` model's noise and delay."""
    lim = scenario.limits
    margin = 0.0 if sensing is None else sensing_margin(
        sensing.position, sensing.heading, sensing.speed, sensing.delay, scenario.dt, lim.v_max,
        lim.a_max, lim.omega_max)
    spread = EXACT if sensing is None else observation_spread(
        sensing.heading, sensing.speed, sensing.delay, scenario.dt, lim.a_max)
    caps = scenario.capsules()
    setups = []
    for agent, path in zip(scenario.agents, scenario.preferred_paths(), strict=True):
        setups.append(RobotSetup(dt=scenario.dt, limits=scenario.limits,
                                 goal_tolerance=scenario.goal_tolerance,
                                 goal=np.array(agent.goal, dtype=float), radius=agent.radius,
                                 obstacles=caps, preferred_path=path,
                                 n_robots=scenario.n_agents, sensing_margin=margin,
                                 sensing_spread=spread,
                                 observation_delay=0 if sensing is None else sensing.delay))
    return setups


def _observations(states: np.ndarray, seen: np.ndarray, radii: np.ndarray
                  ) -> list[Observation]:
    """Robot ``i``: its own true state, and row ``i`` of ``seen`` ((n, n, 4), what each robot
    observes of every robot) without its own entry, with the radii."""
    n = states.shape[0]
    return [Observation(state=states[i].copy(),
                        others=np.delete(np.concatenate([seen[i], radii[:, None]], axis=1), i,
                                         axis=0))
            for i in range(n)]


def step_robots(scenario: Scenario, x: np.ndarray, u: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """One step of every robot: the controls (n, 2) clipped to the limits (non-finite ones
    replaced by braking), then forward Euler with the speed kept in ``[0, v_max]``. Returns the
    applied controls and the next states (n, 4); shared by :func:`simulate` and
    :mod:`mpc_smg.env`."""
    lim, dt = scenario.limits, scenario.dt
    applied = np.array([clip_control(u_i, x_i[3], dt, lim.a_max, lim.omega_max, lim.v_max)
                        for u_i, x_i in zip(u, x, strict=True)]).reshape(-1, 2)
    x_next = euler_step(x, applied, dt)
    x_next[:, 3] = np.clip(x_next[:, 3], 0.0, lim.v_max)
    return applied, x_next


def simulate(scenario: Scenario, controllers: Sequence[Controller],
             progress: Callable[[int, int], None] | None = None,
             stop_when_done: bool = True, sensing: Sensing | None = None,
             sensing_seed: int | Sequence[int] = 0) -> Rollout:
    """Run one episode. ``controllers[i]`` drives robot ``i`` and sees only its observation.

    The episode ends after ``scenario.duration`` or, with ``stop_when_done``, once every robot
    is within the goal tolerance. Controls are clipped to the limits and non-finite ones replaced
    by braking, so no NaN reaches the dynamics. ``sensing``: the noise and delay of what each
    robot observes of the others (none: the true states), drawn from
    ``numpy.random.default_rng(sensing_seed)``.
    """
    n = scenario.n_agents
    if len(controllers) != n:
        raise ValueError(f"controllers: expected {n} (one per robot), got {len(controllers)}")
    sensing = sensing if sensing is not None and not sensing.exact else None
    rng = np.random.default_rng(sensing_seed)
    setups = robot_setups(scenario, sensing)
    setup_times = np.zeros(n)
    for i, (ctrl, setup) in enumerate(zip(controllers, setups, strict=True)):
        t0 = time.perf_counter()
        ctrl.reset(setup)
        setup_times[i] = time.perf_counter() - t0

    tol = scenario.goal_tolerance
    radii, goals = scenario.radii(), scenario.goals()
    T = scenario.n_steps
    states = [scenario.initial_states()]
    controls, solve_times, fallback, status, extras = [], [], [], [], []
    for t in range(T):
        x = states[-1]
        if sensing is None:
            seen = np.broadcast_to(x, (n, n, 4))
        else:
            seen = perceive(states[max(t - sensing.delay, 0)], sensing, rng)
        obs = _observations(x, seen, radii)
        u_t = np.zeros((n, 2))
        times_t = np.zeros(n)
        infos: list[StepInfo] = []
        for i, ctrl in enumerate(controllers):
            t0 = time.perf_counter()
            u, info = ctrl.act(obs[i])
            times_t[i] = time.perf_counter() - t0
            u_t[i] = u
            infos.append(info)
        u_t, x_next = step_robots(scenario, x, u_t)
        states.append(x_next)
        controls.append(u_t)
        solve_times.append(times_t)
        fallback.append([int(info.fallback) for info in infos])
        status.append([info.solver_status for info in infos])
        extras.append([dict(info.extras) for info in infos])
        if progress is not None:
            progress(t + 1, T)
        done = (np.linalg.norm(x_next[:, :2] - goals, axis=1) < tol.position) & (
            x_next[:, 3] < tol.speed)
        if stop_when_done and bool(np.all(done)):
            break
    return Rollout(
        scenario=scenario,
        controller=getattr(controllers[0], "name", type(controllers[0]).__name__),
        states=np.array(states),
        controls=np.array(controls).reshape(-1, n, 2),
        solve_times=np.array(solve_times).reshape(-1, n),
        fallback=np.array(fallback, dtype=int).reshape(-1, n),
        solver_status=np.array(status, dtype=object).reshape(-1, n),
        setup_times=setup_times,
        preferred_paths=[s.preferred_path for s in setups],
        extras=extras,
    )


