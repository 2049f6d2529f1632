"""Unicycle with a double-integrator speed: x = (px, py, theta, v), u = (omega, a).

Continuous model ``px' = v cos(theta), py' = v sin(theta), theta' = omega, v' = a``,
discretised by forward Euler with the scenario's ``dt``. One generic right-hand side is written
once and evaluated with either numpy or CasADi, so the simulator and the optimisers cannot drift.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "NU",
    "NX",
    "braking_control",
    "braking_distance",
    "braking_distance_min",
    "braking_speed_cap",
    "braking_steps",
    "clip_control",
    "euler_step",
    "euler_step_casadi",
    "full_throttle_travel",
    "rhs",
]

NX = 4
NU = 2


def rhs(x: Any, u: Any, cos: Any = np.cos, sin: Any = np.sin) -> list[Any]:
    """Continuous-time right-hand side as a list of four expressions (numpy or CasADi)."""
    return [x[3] * cos(x[2]), x[3] * sin(x[2]), u[0], u[1]]


def euler_step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One forward-Euler step of one state (4,) or a batch (n, 4) with controls (n, 2)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    xt, ut = x.T, u.T
    dx = np.stack(rhs(xt, ut), axis=0).T
    return x + dt * dx


def euler_step_casadi(x: Any, u: Any, dt: Any) -> Any:
    """The same step as :func:`euler_step`, symbolic (CasADi is imported here, not with the
    module: the distilled runtime uses this module without it)."""
    import casadi as ca

    return x + dt * ca.vertcat(*rhs(x, u, ca.cos, ca.sin))


def clip_control(u: np.ndarray, v: float, dt: float, a_max: float, omega_max: float,
                 v_max: float) -> np.ndarray:
    """Clip a control to the actuator box and to the speed limits reachable in one step.

    Non-finite entries are replaced by the braking control, so no NaN reaches the simulator.
    """
    u = np.array(u, dtype=float).reshape(NU)
    v = max(float(v), 0.0)
    if not np.all(np.isfinite(u)):
        u = braking_control(v, dt, a_max)
    omega = float(np.clip(u[0], -omega_max, omega_max))
    a_lo = max(-a_max, -v / dt)
    a_hi = min(a_max, (v_max - v) / dt)
    a = float(np.clip(u[1], a_lo, max(a_lo, a_hi)))
    return np.array([omega, a])


def braking_distance(v: Any, dt: float, a_max: float) -> Any:
    """Distance covered by :func:`braking_control` from speed ``v`` under forward Euler.

    The position moves by the speed *before* each update. With ``v = a dt (n + f)``
    (``n`` whole steps, ``0 <= f < 1``) the distance is ``v^2 / (2 a) + v dt / 2 +
    a dt^2 f (1 - f) / 2``; the last term is at most ``v dt / 2``, so ``v^2 / (2 a) + v dt`` is a
    smooth upper bound that vanishes at rest. Works on numbers and CasADi expressions.
    """
    return v**2 / (2 * a_max) + v * dt


def braking_distance_min(v: Any, dt: float, a_max: float) -> Any:
    """The shortest distance in which a robot at speed ``v`` can stop under forward Euler with
    ``|a| <= a_max``: the lower bound ``v^2 / (2 a) + v dt / 2`` of :func:`braking_distance`'s
    expansion (its ``f (1 - f)`` term is 0 when ``v`` is a whole number of ``a dt``)."""
    return v**2 / (2 * a_max) + 0.5 * v * dt


def braking_steps(v: float, dt: float, a_max: float) -> int:
    """Steps :func:`braking_control` takes from speed ``v`` to rest, the steps in which the
    robot still moves: ``ceil(v / (a_max dt))`` (0 at rest)."""
    return max(math.ceil(v / (a_max * dt)), 0)


def full_throttle_travel(v: float, steps: int, dt: float, a_max: float, v_max: float
                         ) -> tuple[float, float]:
    """The farthest a robot at speed ``v`` can drive in ``steps`` steps, and the speed it then
    has: full throttle to ``v_max`` (the first step moves it ``v dt`` whatever its control,
    under forward Euler). With :func:`braking_distance` of that speed added, the farthest point
    at which it can be at rest if it brakes after those steps."""
    travel, speed = 0.0, max(v, 0.0)
    for _ in range(steps):
        travel += speed * dt
        speed = min(speed + a_max * dt, v_max)
    return travel, speed


def braking_speed_cap(free: float, v: float, dt: float, a_max: float) -> float:
    """The largest next speed from which the robot, now at speed ``v``, still stops within
    ``free`` m: this step moves it ``v dt`` (forward Euler), and braking from the next speed
    ``v'`` covers at most :func:`braking_distance` ``(v')``, so
    ``v dt + v'^2 / (2 a_max) + v' dt <= free``. 0 if even ``v' = 0`` does not fit."""
    room = free - max(float(v), 0.0) * dt
    if room <= 0.0:
        return 0.0
    if not math.isfinite(room):
        return math.inf
    return a_max * (math.sqrt(dt * dt + 2.0 * room / a_max) - dt)


def braking_control(v: float, dt: float, a_max: float) -> np.ndarray:
    """The defined safe action: no turn, full deceleration along the heading, never reversing."""
    return np.array([0.0, -min(a_max, max(v, 0.0) / dt)])
