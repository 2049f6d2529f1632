"""Initial guesses for the joint problem: which homotopy class IPOPT starts in decides what it
finds, so the search seeds it with every order in which the robots may pass a bottleneck.

A guess is each robot's preferred path (static obstacles only) driven with the fastest 1-D
speed profile, shifted in time by ``rank * gap`` for the robot's rank in the order and
compressed to arrive by the reach step. Random guesses draw the delays and a lateral bulge of
the path; a previous level's iterate, stretched in time, is offered too.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from mpc_smg.model.paths import Polyline
from mpc_smg.oracle.plan import Plan
from mpc_smg.scenario import Scenario

__all__ = ["Guess", "fastest_profile", "order_guesses", "path_guess", "stretch"]


@dataclass(frozen=True)
class Guess:
    """A labelled initial guess (the label is reported: which order found the optimum)."""

    label: str
    plan: Plan


def fastest_profile(length: float, v0: float, dt: float, v_max: float,
                    a_max: float) -> np.ndarray:
    """Arc length per step (m) of the fastest drive along ``length`` that stops at its end."""
    s, v, out = 0.0, v0, [0.0]
    dv = a_max * dt
    for _ in range(100_000):
        if s >= length - 1e-9 and v <= 1e-9:
            break
        s = min(s + dt * v, length)
        v_stop = math.sqrt(max(2.0 * a_max * (length - s), 0.0))
        v = float(np.clip(min(v_max, v_stop), v - dv, v + dv))
        v = max(v, 0.0)
        out.append(s)
    return np.array(out)


def path_guess(scenario: Scenario, paths: list[np.ndarray], n_reach: int, n_steps: int,
               delays: list[float], bulges: list[float] | None = None) -> Plan:
    """Robots along ``paths``; robot i starts ``delays[i]`` steps late and, if needed, is
    hurried to arrive by ``n_reach``; ``bulges[i]`` (m) pushes its path sideways mid-way."""
    dt, lim = scenario.dt, scenario.limits
    x0s = scenario.initial_states()
    n = scenario.n_agents
    states = np.zeros((n_steps + 1, n, 4))
    t = np.arange(n_steps + 1, dtype=float)
    for i in range(n):
        line = Polyline(paths[i])
        length = line.length
        prof = fastest_profile(length, x0s[i, 3], dt, lim.v_max, lim.a_max)
        n_fast = len(prof) - 1
        d = min(float(delays[i]), max(n_reach - 1.0, 0.0))
        rate = max(1.0, n_fast / max(n_reach - d, 1.0))
        tau = np.clip((t - d) * rate, 0.0, n_fast)
        s = np.interp(tau, np.arange(n_fast + 1), prof)
        pos = line.points(s)
        ahead = line.points(np.minimum(s + 1e-3, length)) - pos
        ahead[np.linalg.norm(ahead, axis=1) < 1e-12] = [math.cos(x0s[i, 2]),
                                                      math.sin(x0s[i, 2])]
        if bulges is not None and bulges[i]:
            normal = np.stack([-ahead[:, 1], ahead[:, 0]], axis=1)
            normal /= np.linalg.norm(normal, axis=1, keepdims=True)
            pos = pos + bulges[i] * np.sin(math.pi * s / max(length, 1e-9))[:, None] * normal
        heading = np.unwrap(np.concatenate([[x0s[i, 2]], np.arctan2(ahead[:, 1], ahead[:, 0])]))
        speed = np.concatenate([np.diff(s) / dt, [0.0]])
        states[:, i] = np.column_stack([pos, heading[1:], np.clip(speed, 0.0, lim.v_max)])
        states[0, i] = x0s[i]
    return Plan(states=states, controls=_controls(states, scenario), reach_step=n_reach)


def _controls(states: np.ndarray, scenario: Scenario) -> np.ndarray:
    dt, lim = scenario.dt, scenario.limits
    omega = np.clip(np.diff(states[:, :, 2], axis=0) / dt, -lim.omega_max, lim.omega_max)
    accel = np.clip(np.diff(states[:, :, 3], axis=0) / dt, -lim.a_max, lim.a_max)
    return np.stack([omega, accel], axis=-1)


def order_guesses(scenario: Scenario, paths: list[np.ndarray], n_reach: int, n_steps: int,
                  gaps_s: tuple[float, ...], n_random: int, max_orders: int,
                  seed: int) -> list[Guess]:
    """All robots at once, then every order (at most ``max_orders``) at every gap, then random."""
    n, dt = scenario.n_agents, scenario.dt
    rng = np.random.default_rng([seed, n_reach])
    out = [Guess("together", path_guess(scenario, paths, n_reach, n_steps, [0.0] * n))]
    if n > 1:
        orders = list(itertools.permutations(range(n)))
        if len(orders) > max_orders:
            pick = rng.choice(len(orders), size=max_orders, replace=False)
            orders = [orders[int(k)] for k in sorted(pick)]
        for gap in gaps_s:
            for order in orders:
                delays = [0.0] * n
                for rank, i in enumerate(order):
                    delays[i] = rank * gap / dt
                label = f"order {'-'.join(map(str, order))}, gap {gap:g} s"
                out.append(Guess(label, path_guess(scenario, paths, n_reach, n_steps, delays)))
    spread = max(gaps_s, default=1.0) * max(n - 1, 1) / dt
    for r in range(n_random):
        delays = list(rng.uniform(0.0, spread, size=n)) if n > 1 else [0.0]
        bulges = list(rng.uniform(-0.1, 0.1, size=n))
        out.append(Guess(f"random {r}",
                         path_guess(scenario, paths, n_reach, n_steps, delays, bulges)))
    return out


def stretch(plan: Plan, n_reach: int, scenario: Scenario) -> Plan:
    """The plan re-timed so that its reach step becomes ``n_reach`` (hold steps kept)."""
    hold = plan.n_steps - plan.reach_step
    old = np.concatenate([np.linspace(0.0, plan.reach_step, n_reach + 1),
                          plan.reach_step + np.arange(1, hold + 1)])
    idx = np.arange(plan.states.shape[0])
    states = np.empty((old.size, *plan.states.shape[1:]))
    for i in range(plan.states.shape[1]):
        for c in range(4):
            states[:, i, c] = np.interp(old, idx, plan.states[:, i, c])
    states[:, :, 3] *= plan.reach_step / max(n_reach, 1)
    states[0] = plan.states[0]
    return Plan(states=states, controls=_controls(states, scenario), reach_step=n_reach)
