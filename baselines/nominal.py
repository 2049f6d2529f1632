"""Velocity to ``(omega, a)`` for the unicycle with speed, and the nominal path-tracking control.

ORCA's new velocity and MACBF's nominal control both become ``(omega, a)`` here, through one
heading-tracking law: turn towards the wanted heading (proportional, saturated), and drive the
speed to the wanted speed scaled by how well the robot is aligned, within one step's reach.
"""

from __future__ import annotations

import math

import numpy as np

from mpc_smg.env.observation import Observer
from mpc_smg.model.dynamics import braking_speed_cap
from mpc_smg.scenario import Limits

__all__ = ["HEADING_GAIN", "path_target_velocity", "track_velocity"]

HEADING_GAIN = 2.0
"""1/s: ``omega = HEADING_GAIN * heading error`` before saturation."""


def track_velocity(state: np.ndarray, velocity: np.ndarray, dt: float, limits: Limits
                   ) -> np.ndarray:
    """``(omega, a)`` that steers ``state`` (4,) towards the world ``velocity`` (2,): the
    heading error ``e`` to ``atan2(velocity)`` gives ``omega = clip(HEADING_GAIN e)``, the speed
    target ``|velocity| max(cos e, 0)`` gives ``a = clip((target - v) / dt)``. A robot does not
    drive fast while facing away from where it should go."""
    speed = float(np.hypot(velocity[0], velocity[1]))
    theta, v = float(state[2]), float(state[3])
    err = 0.0 if speed < 1e-9 else math.remainder(
        math.atan2(velocity[1], velocity[0]) - theta, math.tau)
    omega = float(np.clip(HEADING_GAIN * err, -limits.omega_max, limits.omega_max))
    target = min(speed, limits.v_max) * max(math.cos(err), 0.0)
    a = float(np.clip((target - v) / dt, -limits.a_max, limits.a_max))
    return np.array([omega, a])


def path_target_velocity(state: np.ndarray, observer: Observer) -> np.ndarray:
    """The preferred velocity along the robot's preferred path: towards the look-ahead point at
    the highest speed from which it can still stop at the goal
    (:func:`mpc_smg.model.dynamics.braking_speed_cap` over the path length left)."""
    look, remaining = observer.target()
    lim, dt = observer.setup.limits, observer.setup.dt
    d = look - state[:2]
    dist = float(np.hypot(d[0], d[1]))
    if dist < 1e-9:
        return np.zeros(2)
    speed = min(lim.v_max, braking_speed_cap(remaining, float(state[3]), dt, lim.a_max))
    return d / dist * speed
