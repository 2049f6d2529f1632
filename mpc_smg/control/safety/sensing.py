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

The margin bounds where another robot *is*; the braking invariant also reasons about where it
*stops* and which way it may turn, which a speed or heading error moves much farther (about
``v / a_max + dt`` times the speed error: 9.6 cm at 0.3 m/s for a 3-sigma error of 0.03 m/s).
That part is :class:`Spread` (:func:`observation_spread`), by which the invariant widens what
it samples of the others (clauses 3 and 4 of :mod:`mpc_smg.control.safety.invariant`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_smg.control.safety.tolerances import HARD_MARGIN

__all__ = ["EXACT", "SENSING_Z", "Spread", "observation_spread", "sensing_margin", "with_margin"]

SENSING_Z = 3.0
"""Standard deviations of noise the margin covers."""


def sensing_margin(position: float, heading: float, speed: float, delay: int, dt: float,
                   v_max: float, a_max: float, omega_max: float) -> float:
    """The margin ``m`` (m) of the module docstring for these noise levels and this delay."""
    lag = delay * dt
    return float(SENSING_Z * (position + (lag + dt) * (speed + v_max * heading))
                 + 0.5 * (a_max + v_max * omega_max) * lag * lag)


@dataclass(frozen=True)
class Spread:
    """How far another robot's true speed (m/s) and heading (rad) may lie from the ones a
    robot takes it to have (observed, then moved on by the delay): the braking invariant's
    clauses 3 and 4 widen what they assume of that robot by as much
    (:mod:`mpc_smg.control.safety.invariant`). Zero for exact observations."""

    speed: float = 0.0
    heading: float = 0.0


EXACT = Spread()
"""The spread of exact, undelayed observations: nothing widens."""


def observation_spread(heading: float, speed: float, delay: int, dt: float, a_max: float
                       ) -> Spread:
    """``z sigma_v + a_max d dt`` and ``z sigma_theta``: the noise (``z =`` :data:`SENSING_Z`
    standard deviations) and, for the speed, what the robot can have changed since the observed
    state (the prediction keeps the observed speed).

    Why the radius margin does not cover it: the margin bounds where the other robot *is*; the
    invariant also reasons about where it *stops*, and a speed error moves that point by about
    ``(v / a_max + dt)`` times the error. At 0.3 m/s with the built-in limits (``a_max = 0.1``)
    a 3-sigma error of 0.03 m/s moves it by 9.6 cm, twice the margin of 1 cm, 0.01 rad, 0.01
    m/s and a one-step delay (5.06 cm). With speed noise alone (no delay: a margin of 6 mm)
    LiveNet and SMG-CBF robots touched (``intersection4`` #3 and #5 of seed 0), and with the
    noise's spread but not the delay's, LiveNet touched a wall after a robot came on faster
    than its observation said (``intersection4`` #81, the issue's noise and delay).

    The turn a robot may have made since the observed state (``omega_max d dt``, 0.1 rad for
    one step) is left out, as clause 3 leaves out a leader's turn: with it, LiveNet's doorway
    with the issue's noise and delay fell from 99 to 78 of 100 (21 timeouts; docs/safety.md)."""
    return Spread(SENSING_Z * speed + a_max * delay * dt, SENSING_Z * heading)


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
