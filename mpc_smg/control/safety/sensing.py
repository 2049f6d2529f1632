r"""The margin a robot keeps for noisy, delayed observations of the others (:mod:`mpc_smg.sensing`).

The safety checks (the braking invariant's two faces and the experts' safety filter) treat every
other robot as a disc of its radius, at its observed state. With noise of standard deviation
``sigma_p`` per coordinate, ``sigma_theta`` on headings and ``sigma_v`` on speeds, and a delay
of ``d`` steps, the true disc may lie further in by up to about

.. math::

    m = z (\sigma_p + (d + 1) \Delta t (\sigma_v + v_{max} \sigma_\theta))
        + \tfrac12 (a_{max} + v_{max} \omega_{max}) (d \Delta t)^2,

* ``z sigma_p``: the position error along the line of centres (one coordinate's worth, ``z =
  3``: exceeded with probability 0.13 % per observation);
* ``z (d + 1) dt (sigma_v + v_max sigma_theta)``: the error that a wrong speed or heading adds
  to the constant-velocity prediction over the delay and the one step before the next
  observation;
* ``(a_max + v_max omega_max) (d dt)^2 / 2``: how far the robot can have strayed from that
  prediction by speeding up, braking or turning since the state that is observed. A controller
  first moves every delayed observation on by the delay at its observed velocity
  (:func:`mpc_smg.sensing.predict_forward`); the margin covers what that prediction misses.

so the checks grow every other robot's radius by ``m`` (:func:`with_margin`), and the noiseless,
undelayed case keeps ``m = 0``: nothing changes there. A robot already closer than ``m`` (gap
``g`` between the observed discs) is grown by ``max(g - HARD_MARGIN, 0)`` only: a grown disc that
reached into the robot would make every control but braking fail the checks, even at rest, and
two robots queued closer than ``m`` froze for good (``doorway3`` with 1 cm noise and a one-step
delay: 8 of 10 deadlocked, braking on a third of their steps). Such a pair may still part, or
keep its gap, but not close in. Static obstacles are known exactly and
get no margin. The liveness decisions keep the observed radii: both robots of a pair must feed
:func:`mpc_smg.model.liveness.decide_order` the same kind of numbers.
"""

from __future__ import annotations

import numpy as np

from mpc_smg.control.safety.tolerances import HARD_MARGIN

__all__ = ["SENSING_Z", "sensing_margin", "with_margin"]

SENSING_Z = 3.0
"""Standard deviations of noise the margin covers."""


def sensing_margin(position: float, heading: float, speed: float, delay: int, dt: float,
                   v_max: float, a_max: float, omega_max: float) -> float:
    """The margin ``m`` (m) of the module docstring for these noise levels and this delay."""
    lag = delay * dt
    return float(SENSING_Z * (position + (lag + dt) * (speed + v_max * heading))
                 + 0.5 * (a_max + v_max * omega_max) * lag * lag)


def with_margin(others: np.ndarray, margin: float, state: np.ndarray, radius: float
                ) -> np.ndarray:
    """Observed robots ``(k, >= 5)`` with their radii (column 4) grown by ``margin``, or by
    what is left of the gap to the robot at ``state`` (``radius``) where that is less."""
    if margin <= 0.0 or len(others) == 0:
        return others
    grown = np.array(others, dtype=float, copy=True)
    gap = np.hypot(grown[:, 0] - state[0], grown[:, 1] - state[1]) - grown[:, 4] - radius
    grown[:, 4] += np.clip(gap - HARD_MARGIN, 0.0, margin)
    return grown
