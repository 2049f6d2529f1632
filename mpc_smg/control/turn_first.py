r"""Turning on the spot before driving, for a robot at rest whose target lies well off its heading.

Why: the experts track positions only, over a 2 s horizon, and a robot at rest changes no planned
position to first order by turning (the NLP's at-rest heading term points at the reference point,
and there is none once the reference has arrived at the path's end). A turn the plan cannot
finish within the horizon therefore shows it no gain, and a nonholonomic robot at rest with its
target beside or behind it stays there: a robot 0.29 m from its goal and 2.1 rad off it
(``platoon`` #3 of seed 0), robots stopped 5-6 cm beside their goals with the goal abeam, or 7 cm
past them facing away after arriving too fast to stop (``doorway4`` #23, ``platoon`` #4 among
the crowds' deadlocks).

The rule: a robot at most the goal tolerance's speed fast, farther from its target than the goal
tolerance's distance, with the target more than :data:`TURN_FIRST` off its heading, turns
towards it on the spot at the largest turn rate that does not overshoot, braking (so its speed
stays 0), provided the braking invariant accepts the control. Otherwise (or once the target lies
within :data:`TURN_FIRST`) the NLP drives: the position terms then see the target ahead.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mpc_smg.model.dynamics import clip_control
from mpc_smg.scenario import GoalTolerance, Limits

__all__ = ["TURN_FIRST", "TURN_STATUS", "turn_on_the_spot"]

TURN_FIRST = np.pi / 4
"""rad; a robot at rest whose target lies more than this off its heading turns on the spot
first."""
TURN_STATUS = "turn in place"
"""The status a step records when its control is :func:`turn_on_the_spot`'s."""


def turn_on_the_spot(state: np.ndarray, target: np.ndarray | None, tolerance: GoalTolerance,
                     limits: Limits, dt: float, accept: Callable[[np.ndarray], bool]
                     ) -> np.ndarray | None:
    """The control ``(omega, a)`` that turns a robot at rest towards ``target`` on the spot, or
    ``None`` when the rule does not apply (see the module docstring) or ``accept`` (the braking
    invariant's check) refuses it. Clipped as the simulator clips."""
    if target is None or state[3] > tolerance.speed:
        return None
    gap = np.asarray(target, float) - np.asarray(state, float)[:2]
    if float(np.linalg.norm(gap)) < tolerance.position:
        return None
    error = float(np.angle(np.exp(1j * (np.arctan2(gap[1], gap[0]) - state[2]))))
    if abs(error) <= TURN_FIRST:
        return None
    u = clip_control(np.array([error / dt, -limits.a_max]), float(state[3]), dt,
                     limits.a_max, limits.omega_max, limits.v_max)
    return u if accept(u) else None
