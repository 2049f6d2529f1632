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

**Blocked.** A robot at rest with a wall or a robot at rest ahead at its hard margin (less free
distance along its heading than :func:`start_room`, to the static map and to the robots at rest,
as the braking invariant's clauses 1-2 measure it: under sensing noise, on the others' radii grown
by the sensing margin, as the invariant checks them) cannot start: its box leaves it no
acceleration, and only its turn rate can free it. A controller that steers for its target
through the obstacle keeps it there: the distilled controller's turn rate comes from a network
that never saw the expert stopped against a wall or another robot, and LiveNet robots stood 1 mm
from a wall, facing into it, in 47 of its 107 crowd failures of 250 (``merge`` #14 of seed 0:
0.41 m from its goal, the straight way to it past a wall's end), and within 3 cm of another
robot, most at the hard margin, in 41 more (``doorway4`` #9: one with the other ahead). The
rule: such a robot, farther from its goal than the goal tolerance, turns on the spot, braking,
towards :func:`escape_heading`: the heading nearest the goal's direction along which the walls
and the robots at rest leave it :data:`ESCAPE_ROOM`, provided the braking invariant accepts the
control. "At rest" is the goal tolerance's speed, for this robot and for the others. Measured on
the observed radii instead, a heading that cleared a robot at rest 4.6 cm away by 3.9 cm looked
free while the invariant, on its radius grown by the 5.06 cm margin, let the robot only brake:
neither robot of the pair moved again (``intersection4`` #0 of seed 0 with the issue's noise and
delay; on the view the invariant checks, LiveNet's successes in the first 100 of that family went
from 71 to 91).

Why "cannot start" and not "near": with any nearer obstacle counted (0.1 m was tried), an
SMG-CBF robot queued a few centimetres behind another at rest turned aside, and ``doorway6``
#41 of seed 0 became a deadlock (35.6 s without the rule); queued at the experts' 2 cm buffer,
a robot can start and waits its turn. Assumptions: a way that starts clear leads on towards the
goal (the controller, free to drive again, steers back to its path); a robot at rest stays where
it stands for the turn (if it drives off, the turn was not needed). A robot blocked on every
heading stays, as it would without the rule; the rule decides where to turn, the braking
invariant whether it may.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mpc_smg.control.safety.tolerances import HARD_MARGIN
from mpc_smg.model.dynamics import braking_distance, clip_control
from mpc_smg.model.geometry import Capsules, ray_free_distance
from mpc_smg.scenario import GoalTolerance, Limits

__all__ = ["ESCAPE_ROOM", "ESCAPE_STEP", "TURN_FIRST", "TURN_STATUS", "escape_heading",
           "room_ahead", "standing", "start_room", "turn_on_the_spot", "turn_when_blocked"]

TURN_FIRST = np.pi / 4
"""rad; a robot at rest whose target lies more than this off its heading turns on the spot
first."""
TURN_STATUS = "turn in place"
"""The status a step records when its control is :func:`turn_on_the_spot`'s."""
ESCAPE_ROOM = 0.1
"""m; the free distance a heading must leave for a blocked robot to turn to it (a robot's
radius: room to gain speed and steer before the box stops it again)."""
Disc = tuple[float, float, float, float, float]
"""A robot at rest as a capsule row ``(x, y, x, y, r)`` of :func:`ray_free_distance`."""
ESCAPE_STEP = 0.05
"""rad; the spacing of the headings :func:`escape_heading` tries, out from the goal's
direction, alternately left and right."""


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
    error = _wrapped(float(np.arctan2(gap[1], gap[0])) - float(state[2]))
    if abs(error) <= TURN_FIRST:
        return None
    return _turn(state, error, limits, dt, accept)


def start_room(limits: Limits, dt: float) -> float:
    """m a robot at rest needs ahead to start: the braking distance of the speed one step at
    full throttle gives it. With less, the braking invariant's box caps its first step below
    full throttle, and at the hard margin (no room) it cannot start at all."""
    return float(braking_distance(limits.a_max * dt, dt, limits.a_max))


def standing(others: np.ndarray, speed: float) -> list[Disc]:
    """The observed robots (rows ``(x, y, theta, v, r)``) at most ``speed`` fast, as discs."""
    return [(x, y, x, y, r) for x, y, _, v, r in np.asarray(others, float).reshape(-1, 5).tolist()
            if v <= speed]


def room_ahead(position: np.ndarray, heading: float, radius: float, walls: Capsules,
               discs: list[Disc]) -> float:
    """m the walls and ``discs`` leave a robot of ``radius`` at ``position`` along ``heading``:
    the braking invariant's free distance to them (its hard margin; an obstacle touched within
    the margin while the heading leaves it is none)."""
    return ray_free_distance(position, (np.cos(heading), np.sin(heading)), radius + HARD_MARGIN,
                             walls, discs, HARD_MARGIN)


def escape_heading(position: np.ndarray, goal: np.ndarray, radius: float, walls: Capsules,
                   discs: list[Disc]) -> float | None:
    """The heading nearest the goal's direction, in steps of :data:`ESCAPE_STEP` alternately
    left and right, along which the walls and ``discs`` leave :data:`ESCAPE_ROOM`; ``None`` if none
    does."""
    gap = np.asarray(goal, float) - np.asarray(position, float)
    aim = float(np.arctan2(gap[1], gap[0]))
    for k in range(int(np.pi / ESCAPE_STEP) + 1):
        for heading in (aim,) if k == 0 else (aim + k * ESCAPE_STEP, aim - k * ESCAPE_STEP):
            if room_ahead(position, heading, radius, walls, discs) >= ESCAPE_ROOM:
                return heading
    return None


def turn_when_blocked(state: np.ndarray, goal: np.ndarray, radius: float, walls: Capsules,
                      others: np.ndarray, tolerance: GoalTolerance, limits: Limits, dt: float,
                      accept: Callable[[np.ndarray], bool]) -> np.ndarray | None:
    """The control that turns a blocked robot at rest towards :func:`escape_heading` on the
    spot, or ``None`` when it is not blocked, is at its goal, no heading has room, or ``accept``
    (the braking invariant's check) refuses (the module docstring's rule). ``others``: the
    rows ``(x, y, theta, v, r)`` that ``accept`` checks (under sensing noise, the radii grown
    by the margin, :func:`mpc_smg.control.safety.with_margin`)."""
    state = np.asarray(state, float)
    if state[3] > tolerance.speed or float(np.linalg.norm(state[:2] - goal)) < tolerance.position:
        return None
    discs = standing(others, tolerance.speed)
    if room_ahead(state[:2], float(state[2]), radius, walls, discs) >= start_room(limits, dt):
        return None
    heading = escape_heading(state[:2], goal, radius, walls, discs)
    if heading is None:
        return None
    return _turn(state, _wrapped(heading - float(state[2])), limits, dt, accept)


def _wrapped(angle: float) -> float:
    return float(np.angle(np.exp(1j * angle)))


def _turn(state: np.ndarray, error: float, limits: Limits, dt: float,
          accept: Callable[[np.ndarray], bool]) -> np.ndarray | None:
    """Turn by ``error`` on the spot, braking, as far as the turn rate allows in one step (clipped
    as the simulator clips), if ``accept`` takes it."""
    u = clip_control(np.array([error / dt, -limits.a_max]), float(state[3]), dt,
                     limits.a_max, limits.omega_max, limits.v_max)
    return u if accept(u) else None
