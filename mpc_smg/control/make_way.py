r"""Making way: a robot parked at its goal on another robot's way steps aside, then returns.

Why: the liveness rows make robots yield by changing speed, and speed cannot free a robot that
waits behind one that has already arrived. In an intersection platoon whose leader's goal lies
on its follower's path (the ``platoon`` family) the leader parks on the follower's way and both
stay there; with sensing noise, a robot parked 0.23 m beside a passage that needs its observed
disc grown by the sensing margin blocks the robot behind it the same way (``doorway3``). The
parked robot is the only one that can move, so it does, and comes back when the way is clear.

The rule, decentralised (each robot applies it on what it observes; no messages):

* **parked**: this robot is within the goal tolerance of its goal (position and speed);
* **waiting on me**: another robot ``k``, at most :data:`WAITING_SPEED` fast, that has this
  robot ahead on its heading ray, at most :data:`REACH` away along it and nearer to the ray
  than the *passing width* ``w = r + r_k + margin`` (``margin``: the hard margin,
  :data:`PASSING_BUFFER` and the sensing margin, :meth:`MakeWay.for_robot`);
* **aside point**: the goal moved across ``k``'s heading to where the ray passes it at
  ``w + ROOM``, on the side where this robot already is, else on the other side; a side is
  usable when the point's disc, grown by ``ROOM``, is clear of every wall and every other
  observed robot. Neither side usable: no move (the robot stays parked);
* **way clear**: ``k`` has passed the goal (its centre more than ``w`` beyond it along ``k``'s
  heading), or is more than :data:`REACH` from it, or :data:`PATIENCE_S` has elapsed.

A robot at rest whose detour's end lies well off its heading turns on the spot first
(:mod:`mpc_smg.control.turn_first`, on :attr:`MakeWay.target`).

Assumption: the waiting robot's way goes on along its heading past this robot (its path is
locally straight; a robot that must turn right there may still find the aside point in its way,
and is then no worse off than before). A controller drives the detour with its usual safety:
SMG-CBF tracks it instead of its preferred path; every control, the turn on the spot included,
must keep the braking invariant.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mpc_smg.control.safety.tolerances import HARD_MARGIN
from mpc_smg.control.turn_first import turn_on_the_spot, turn_when_blocked
from mpc_smg.model.geometry import Capsules, point_distances, ray_frame
from mpc_smg.scenario import GoalTolerance, Limits

__all__ = [
    "PASSING_BUFFER",
    "PATIENCE_S",
    "REACH",
    "ROOM",
    "WAITING_SPEED",
    "Aside",
    "MakeWay",
    "aside_point",
    "passing_width",
    "waiting_on",
    "way_clear",
]

WAITING_SPEED = 0.05
"""m/s; a robot at most this fast is waiting (the goal tolerance's speed of the scenes)."""
REACH = 1.0
"""m; how far ahead along its heading a waiting robot's way is taken to be blocked."""
PASSING_BUFFER = 0.02
"""m; the passage's clearance beyond the hard margin (the experts' default ``robot_buffer``)."""
ROOM = 0.05
"""m; how much wider than the passing width the aside point leaves the way, and how clear of
walls and robots it must be."""
PATIENCE_S = 15.0
"""s; the longest a robot stays aside for one waiting robot."""


@dataclass(frozen=True)
class Aside:
    """A move aside in progress: where to, for which observed robot, since which step."""

    point: np.ndarray
    waiting: int
    """The waiting robot's row in the observations."""
    since: int


@dataclass
class MakeWay:
    """One robot's making-way state, stepped once per control step with what it observes."""

    goal: np.ndarray
    radius: float
    tolerance: GoalTolerance
    walls: Capsules
    margin: float
    """m the passage needs beyond contact (see :func:`passing_width`)."""
    dt: float
    aside: Aside | None = None
    target: np.ndarray | None = None
    """The end of the detour being driven (the aside point, then the goal), if any."""

    @classmethod
    def for_robot(cls, goal: np.ndarray, radius: float, tolerance: GoalTolerance,
                  walls: Capsules, sensing_margin: float, dt: float) -> MakeWay:
        """The rule for one robot; the passage needs the hard margin, :data:`PASSING_BUFFER`
        and the sensing margin beyond contact."""
        return cls(np.asarray(goal, float), radius, tolerance, walls,
                   HARD_MARGIN + PASSING_BUFFER + sensing_margin, dt)

    def update(self, state: np.ndarray, others: np.ndarray, step: int) -> np.ndarray | None:
        """A new detour ``(2, 2)``, from here to the aside point or back to the goal, when one
        starts at control step ``step``; ``None`` otherwise. ``others``: (k, 5) observed."""
        if self.aside is None and state[3] >= self.tolerance.speed:
            return None  # not parked: the test of most steps, before any array work
        here = np.asarray(state, float)[:2]
        if self.aside is None:
            if float(np.linalg.norm(here - self.goal)) >= self.tolerance.position:
                return None  # not parked
            others = np.asarray(others, float).reshape(-1, 5)
            k = waiting_on(here, self.radius, others, self.margin)
            point = (None if k is None else aside_point(self.goal, here, self.radius, others[k],
                                                        others, self.walls, self.margin))
            if k is None or point is None:
                return None
            self.aside = Aside(point, k, step)
        elif way_clear(self.goal, self.radius, np.asarray(others, float)[self.aside.waiting],
                       self.margin, (step - self.aside.since) * self.dt):
            self.aside = None
        else:
            return None
        self.target = self.goal if self.aside is None else self.aside.point
        return np.array([here, self.target])

    def turn(self, state: np.ndarray, others: np.ndarray, path_done: bool, limits: Limits,
             accept: Callable[[np.ndarray], bool]) -> np.ndarray | None:
        """The turn on the spot of :func:`mpc_smg.control.turn_first.turn_on_the_spot` towards
        where the robot goes once its path gives it no way to go: the end of its detour while it
        makes way or comes back, else its goal once ``path_done`` (the controller's own test: the
        expert's path reference has arrived at the path's end, the distilled controller's goal
        cap holds it; a robot stopped beside or past its goal); on the way, away from a wall
        or robot at rest just ahead (:func:`~mpc_smg.control.turn_first.turn_when_blocked`;
        ``others``: the rows ``accept`` checks, as the braking invariant sees them, radii
        grown by the sensing margin, so that "blocked" means what the invariant says);
        ``None`` when no rule applies or ``accept`` (the braking invariant's check) refuses."""
        target = self.target if self.target is not None else (self.goal if path_done else None)
        if target is None:  # on the way: only a blocked heading turns it
            return turn_when_blocked(state, self.goal, self.radius, self.walls, others,
                                     self.tolerance, limits, self.dt, accept)
        return turn_on_the_spot(state, target, self.tolerance, limits, self.dt, accept)


def passing_width(radius: float, other_radius: float, margin: float) -> float:
    """m; how near a robot's centre may be to another's heading ray for the other to pass."""
    return radius + other_radius + margin


def waiting_on(position: np.ndarray, radius: float, others: np.ndarray, margin: float
               ) -> int | None:
    """The row of the nearest observed robot that waits on a robot at ``position``, if any.

    ``others``: (k, 5) observed ``(x, y, theta, v, r)``.
    """
    best: tuple[float, int] | None = None
    for k, row in enumerate(np.asarray(others, float).reshape(-1, 5)):
        if row[3] > WAITING_SPEED:
            continue
        along, across = ray_frame(row, position)
        blocked = 0.0 < along <= REACH and abs(across) < passing_width(radius, row[4], margin)
        if blocked and (best is None or along < best[0]):
            best = (along, k)
    return None if best is None else best[1]


def aside_point(goal: np.ndarray, position: np.ndarray, radius: float, waiting: np.ndarray,
                others: np.ndarray, walls: Capsules, margin: float) -> np.ndarray | None:
    """Where to wait while ``waiting`` (its observed ``(x, y, theta, v, r)``) passes; ``None``
    if neither side of its way has room (see the module docstring)."""
    _, across = ray_frame(waiting, position)
    normal = np.array([-np.sin(waiting[2]), np.cos(waiting[2])])
    _, goal_across = ray_frame(waiting, goal)
    offset = passing_width(radius, waiting[4], margin) + ROOM
    side = 1.0 if across >= 0.0 else -1.0
    rest = np.asarray(others, float).reshape(-1, 5)
    for s in (side, -side):
        point = np.asarray(goal, float) + (s * offset - goal_across) * normal
        clear_walls = len(walls) == 0 or bool(np.all(point_distances(point, walls)
                                                     >= radius + ROOM))
        gaps = np.linalg.norm(rest[:, :2] - point, axis=1) - rest[:, 4] - radius
        if clear_walls and bool(np.all(gaps >= ROOM)):
            return point
    return None


def way_clear(goal: np.ndarray, radius: float, waiting: np.ndarray, margin: float,
              waited_s: float) -> bool:
    """Whether a robot aside for ``waiting`` (its observed state) may go back to ``goal``."""
    along, _ = ray_frame(waiting, goal)
    gone = float(np.linalg.norm(np.asarray(goal, float) - waiting[:2])) > REACH
    return bool(-along > passing_width(radius, waiting[4], margin) or gone
                or waited_s >= PATIENCE_S)
