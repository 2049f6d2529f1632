r"""The margin a robot keeps for noisy, delayed observations of the others (:mod:`mpc_smg.sensing`).

The safety checks (the braking invariant's two faces and the experts' safety filter) treat every
other robot as a disc of its radius, at its observed state. With noise of standard deviation
``sigma_p`` per coordinate, ``sigma_theta`` on headings and ``sigma_v`` on speeds, and a delay
of ``d`` steps, the true disc may lie further in by up to about

.. math::

    m = z (\sigma_p + \Delta t (\sigma_v + v_{max} \sigma_\theta)) + d \Delta t v_{max},

* ``z sigma_p``: the position error along the line of centres (one coordinate's worth, ``z =
  3``: exceeded with probability 0.13 % per observation);
* ``z dt (sigma_v + v_max sigma_theta)``: the error that a wrong speed or heading adds to the
  constant-velocity prediction over the one step before the next observation;
* ``d dt v_max``: how far the robot can have driven since the state that is observed.

so the checks grow every other robot's radius by ``m`` (:func:`with_margin`), and the noiseless,
undelayed case keeps ``m = 0``: nothing changes there. Static obstacles are known exactly and
get no margin. The liveness decisions keep the observed radii: both robots of a pair must feed
:func:`mpc_smg.model.liveness.decide_order` the same kind of numbers.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SENSING_Z", "sensing_margin", "with_margin"]

SENSING_Z = 3.0
"""Standard deviations of noise the margin covers."""


def sensing_margin(position: float, heading: float, speed: float, delay: int, dt: float,
                   v_max: float) -> float:
    """The margin ``m`` (m) of the module docstring for these noise levels and this delay."""
    return float(SENSING_Z * (position + dt * (speed + v_max * heading)) + delay * dt * v_max)


def with_margin(others: np.ndarray, margin: float) -> np.ndarray:
    """Observed robots ``(k, >= 5)`` with their radii (column 4) grown by ``margin``."""
    if margin <= 0.0:
        return others
    grown = np.array(others, dtype=float, copy=True)
    grown[:, 4] += margin
    return grown
