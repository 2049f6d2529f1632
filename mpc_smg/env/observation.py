"""The decentralised observation of one robot as a fixed-size vector.

One robot sees what a controller of :mod:`mpc_smg.control.controllers` sees (its own state and
set-up, the others' ``(x, y, theta, v, r)``, the static map) and encodes it as

``[own (6) | robot slots (robot_slots x 6) | wall slots (wall_slots x 6)]``

- own: ``v / v_max``, the look-ahead point of the preferred path in the body frame divided by
  the look-ahead distance (2), the goal in the body frame in m (2), the path length left in m;
- a slot: :func:`pair_features` of one neighbour (5) and a mask (1: present, 0: padding). Robot
  slots hold the robots within the sensing radius, nearest first; wall slots the nearest points
  of the obstacles (circle chains merged into capsules) within the sensing radius. Slots beyond
  what is sensed are zeros with mask 0.

The same encoder serves the PettingZoo environment (:mod:`mpc_smg.env.parallel`) and the learned
baselines at run time, so training and deployment cannot drift. :func:`pair_features` is written
once for numpy and torch (``cos``, ``sin`` passed in, like :func:`mpc_smg.model.dynamics.rhs`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from mpc_smg.control.controllers.base import RobotSetup
from mpc_smg.model.geometry import closest_points, merge_circle_chains
from mpc_smg.model.paths import Polyline

__all__ = ["OWN_SIZE", "PAIR_SIZE", "SLOT_SIZE", "Neighbours", "ObservationSpec", "Observer",
           "pair_features"]

OWN_SIZE = 6
PAIR_SIZE = 5
SLOT_SIZE = PAIR_SIZE + 1


@dataclass(frozen=True)
class ObservationSpec:
    """Sizes and ranges of the observation (one default per field, here)."""

    sensing_radius: float = 1.0
    """m: neighbours (robots, obstacle points) farther than this are not seen."""
    robot_slots: int = 3
    wall_slots: int = 4
    lookahead: float = 0.3
    """m along the preferred path: the point the own block (and the nominal control) aims at."""

    def __post_init__(self) -> None:
        for name in ("sensing_radius", "lookahead"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        for name in ("robot_slots", "wall_slots"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")

    @property
    def slots(self) -> int:
        return self.robot_slots + self.wall_slots

    @property
    def size(self) -> int:
        return OWN_SIZE + SLOT_SIZE * self.slots


def pair_features(rel_x: Any, rel_y: Any, vel_x: Any, vel_y: Any, gap: Any, theta: Any, v: Any,
                  sensing_radius: float, v_max: float, cos: Callable[[Any], Any] = np.cos,
                  sin: Callable[[Any], Any] = np.sin) -> list[Any]:
    """A neighbour seen from a robot at heading ``theta`` and speed ``v``, in its body frame:
    relative position ``(rel_x, rel_y)`` (world, m) over the sensing radius, relative velocity
    ``vel - v h(theta)`` (neighbour's world velocity ``(vel_x, vel_y)``) over ``v_max``, and the
    surface gap (m, negative in contact) over the sensing radius. Five expressions (numpy or
    torch, elementwise)."""
    c, s = cos(theta), sin(theta)
    return [(c * rel_x + s * rel_y) / sensing_radius,
            (-s * rel_x + c * rel_y) / sensing_radius,
            (c * vel_x + s * vel_y - v) / v_max,
            (-s * vel_x + c * vel_y) / v_max,
            gap / sensing_radius]


class Neighbours(NamedTuple):
    """What one robot senses of its slots (``S = robot_slots + wall_slots`` rows)."""

    rel: np.ndarray
    """(S, 2) world vector from the robot to the neighbour's centre (robot) or nearest surface
    point (obstacle), m."""
    vel: np.ndarray
    """(S, 2) the neighbour's world velocity, m/s (0 for obstacles)."""
    gap: np.ndarray
    """(S,) surface-to-surface distance, m."""
    mask: np.ndarray
    """(S,) 1 where the slot holds a neighbour."""
    robot_index: np.ndarray
    """(robot_slots,) row of ``others`` in each robot slot, -1 for padding."""
    wall_index: np.ndarray
    """(wall_slots,) obstacle (merged capsule) in each wall slot, -1 for padding."""


class Observer:
    """The encoder of one robot for one episode: :meth:`__call__` is the observation vector.

    It keeps the robot's progress along its preferred path (monotone arc length), so make one
    per robot and episode, and call it once per step.
    """

    def __init__(self, spec: ObservationSpec, setup: RobotSetup) -> None:
        self.spec = spec
        self.setup = setup
        self.walls = merge_circle_chains(setup.obstacles)
        self.path = Polyline(setup.preferred_path)
        self.s = 0.0
        """Arc length of the robot's progress along its preferred path, m."""

    # geometry -------------------------------------------------------------------------------
    def progress(self, p: np.ndarray) -> float:
        """Advance and return the arc length of the closest path point at or beyond the last."""
        self.s, _ = self.path.project(p, self.s)
        return self.s

    def target(self) -> tuple[np.ndarray, float]:
        """The look-ahead point (world, m) and the path length left (m) from the progress."""
        look = self.path.points(np.array([self.s + self.spec.lookahead]))[0]
        return look, max(self.path.length - self.s, 0.0)

    def select(self, p: np.ndarray, others: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The slot assignment at position ``p``: robots then obstacles within the sensing
        radius, nearest surface first."""
        spec, r = self.spec, self.setup.radius
        robots = np.full(spec.robot_slots, -1)
        if len(others) and spec.robot_slots:
            gaps = np.hypot(others[:, 0] - p[0], others[:, 1] - p[1]) - others[:, 4] - r
            order = [j for j in np.argsort(gaps, kind="stable")
                     if gaps[j] + others[j, 4] + r <= spec.sensing_radius]
            order = order[: spec.robot_slots]
            robots[: len(order)] = order
        walls = np.full(spec.wall_slots, -1)
        if len(self.walls) and spec.wall_slots:
            gaps = self._wall_points(p)[1]
            order = [k for k in np.argsort(gaps, kind="stable")
                     if gaps[k] + r <= spec.sensing_radius][: spec.wall_slots]
            walls[: len(order)] = order
        return robots, walls

    def _wall_points(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest surface point of every obstacle (n, 2) and the robot's gap to it (n,)."""
        core = closest_points(p, self.walls)
        d = core - p
        dist = np.hypot(d[:, 0], d[:, 1])
        unit = d / np.maximum(dist, 1e-12)[:, None]
        surface = core - unit * self.walls.radius[:, None]
        return surface, dist - self.walls.radius - self.setup.radius

    def neighbours(self, p: np.ndarray, others: np.ndarray,
                   assignment: tuple[np.ndarray, np.ndarray] | None = None) -> Neighbours:
        """The slots seen from position ``p`` (with ``others`` (k, 5)); ``assignment`` keeps a
        previous step's slots (:meth:`select` by default)."""
        robots, walls = assignment if assignment is not None else self.select(p, others)
        S = self.spec.slots
        rel, vel, gap, mask = np.zeros((S, 2)), np.zeros((S, 2)), np.zeros(S), np.zeros(S)
        for slot, j in enumerate(robots):
            if j < 0:
                continue
            o = others[j]
            rel[slot] = o[:2] - p
            vel[slot] = o[3] * math.cos(o[2]), o[3] * math.sin(o[2])
            gap[slot] = math.hypot(*rel[slot]) - o[4] - self.setup.radius
            mask[slot] = 1.0
        if (walls >= 0).any():
            surface, gaps = self._wall_points(p)
            for k, w in enumerate(walls):
                if w < 0:
                    continue
                slot = self.spec.robot_slots + k
                rel[slot] = surface[w] - p
                gap[slot] = gaps[w]
                mask[slot] = 1.0
        return Neighbours(rel, vel, gap, mask, robots, walls)

    # the vector -----------------------------------------------------------------------------
    def own(self, state: np.ndarray) -> np.ndarray:
        """The own block from ``state`` (4,) and the current progress (call :meth:`progress`
        first)."""
        look, remaining = self.target()
        c, s = math.cos(state[2]), math.sin(state[2])
        def body(q: np.ndarray) -> tuple[float, float]:
            dx, dy = q[0] - state[0], q[1] - state[1]
            return c * dx + s * dy, -s * dx + c * dy
        lx, ly = body(look)
        gx, gy = body(self.setup.goal)
        L = self.spec.lookahead
        return np.array([state[3] / self.setup.limits.v_max, lx / L, ly / L, gx, gy, remaining])

    def slots(self, state: np.ndarray, nb: Neighbours) -> np.ndarray:
        """(S, 6) slot block: :func:`pair_features` and the mask, zeros where padded."""
        f = pair_features(nb.rel[:, 0], nb.rel[:, 1], nb.vel[:, 0], nb.vel[:, 1], nb.gap,
                          state[2], state[3], self.spec.sensing_radius,
                          self.setup.limits.v_max)
        block = np.stack([*f, np.ones_like(nb.gap)], axis=1)
        return block * nb.mask[:, None]

    def __call__(self, state: np.ndarray, others: np.ndarray) -> np.ndarray:
        """The observation vector (``spec.size``,) of ``state`` (4,) among ``others`` (k, 5);
        advances the progress."""
        state = np.asarray(state, dtype=float)
        self.progress(state[:2])
        nb = self.neighbours(state[:2], np.asarray(others, dtype=float).reshape(-1, 5))
        return np.concatenate([self.own(state), self.slots(state, nb).ravel()])
