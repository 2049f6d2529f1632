r"""Seeded perturbations of the doorway and the intersection: the expert's training episodes.

Every perturbation keeps the canonical map (the paper's doorway walls and intersection
corridors) and redraws the robots. Robots are drawn independently of each other (asymmetric
starts), so which robot arrives first at the conflict, and therefore which one yields, varies.
The ranges (uniform unless said otherwise; ``U(a, b)``):

Doorway (two robots, walls at ``x = 1``, 0.3 m gap; preferred path through ``(1, 0)``):

* start ``x`` per robot ``U(-1.3, -0.4)`` m; start ``|y|`` per robot ``U(0.2, 0.6)`` m, robot 1
  above the door axis and robot 2 below;
* heading: facing the goal or ``0`` (even odds), plus ``U(-0.25, 0.25)`` rad;
* start speed ``U(0, 0.3)`` m/s;
* goal ``x`` per robot ``U(1.6, 2.3)`` m, goal ``|y|`` per robot ``U(0.1, 0.5)`` m on the other
  side of the axis (the paths cross in the door);
* with even odds the whole episode is mirrored about ``x = 1`` (robots drive right to left).

Intersection (two robots, 0.4 m corridors, walls from 0.3 to 1.0 m):

* robot A on the vertical corridor drives up or down, robot B on the horizontal one right or
  left (each with even odds);
* start distance from the centre per robot ``U(0.6, 1.3)`` m, lateral offset ``U(-0.05, 0.05)``
  m, heading along the corridor plus ``U(-0.15, 0.15)`` rad;
* start speed: from rest with probability 1/2, else ``U(0, 0.3)`` m/s;
* goal distance per robot ``U(0.6, 1.3)`` m past the centre, lateral offset ``U(-0.05, 0.05)``.

More robots (families ``doorway3`` and ``intersection4``, on the maps of the built-ins
``doorway-3`` and ``intersection-4``, 30 s episodes):

* ``doorway3``: two robots as in ``doorway`` plus a third behind them, start ``x`` ``U(-1.9,
  -1.4)``, ``y`` ``U(-0.15, 0.15)``, speed ``U(0, 0.3)``, goal ``x`` ``U(2.2, 2.6)``, ``y``
  ``U(-0.1, 0.1)``, heading facing its goal plus ``U(-0.25, 0.25)``; mirrored as ``doorway``;
* ``intersection4``: two robots queued on each arm (directions drawn per arm as above); the
  leader starts ``U(0.8, 1.1)`` m from the centre, its follower ``U(0.45, 0.6)`` m behind it,
  from rest or ``U(0, 0.3)`` m/s; the leader's goal ``U(1.2, 1.6)`` m past the centre, the
  follower's ``U(0.7, 1.0)`` m (the leader does not block its follower), lateral offsets
  ``U(-0.05, 0.05)`` m.

Perturbation ``i`` of seed ``s`` uses ``numpy.random.default_rng([s, i])``: the same ``(s, i)``
gives the same scenario on every machine, which is what makes the dataset resumable.

Hold-out: :func:`near_configuration` tells whether a perturbation lies within
:data:`HOLDOUT_RADIUS` of a suite's configuration (every robot, in some order, within 0.1 m in
start and goal, 0.2 rad in heading and 0.1 m/s in speed); ``smg dataset --exclude-suite`` redraws
such perturbations so that the suite's configurations, and their near neighbours, are never
seen in training.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import permutations
from typing import Any

import numpy as np

from mpc_smg.scenario import Scenario
from mpc_smg.scenarios import doorway, doorway_3, intersection, intersection_4

__all__ = [
    "FAMILIES",
    "HOLDOUT_RADIUS",
    "Perturbation",
    "draw",
    "near_configuration",
]

FAMILIES = ("doorway", "intersection", "doorway3", "intersection4")
HOLDOUT_RADIUS = {"position_m": 0.1, "heading_rad": 0.2, "speed_mps": 0.1}
"""How close (every robot) a perturbation must be to a held-out configuration to be redrawn."""
_MAX_REDRAWS = 1000


@dataclass(frozen=True)
class Perturbation:
    """One training episode: a label, its family and the scenario."""

    index: int
    label: str
    family: str
    scenario: Scenario


def _doorway(rng: np.random.Generator, third: bool = False) -> Scenario:
    base = doorway_3() if third else doorway()
    agents: list[dict[str, Any]] = []
    for sign in (1.0, -1.0):
        x0 = rng.uniform(-1.3, -0.4)
        y0 = sign * rng.uniform(0.2, 0.6)
        gx, gy = rng.uniform(1.6, 2.3), -sign * rng.uniform(0.1, 0.5)
        facing = rng.random() < 0.5
        theta = (math.atan2(gy - y0, gx - x0) if facing else 0.0) + rng.uniform(-0.25, 0.25)
        agents.append({"start": {"x": x0, "y": y0, "theta": theta, "v": rng.uniform(0.0, 0.3)},
                       "goal": [gx, gy], "radius": 0.1, "via": [[1.0, 0.0]]})
    if third:
        x0, y0 = rng.uniform(-1.9, -1.4), rng.uniform(-0.15, 0.15)
        gx, gy = rng.uniform(2.2, 2.6), rng.uniform(-0.1, 0.1)
        theta = math.atan2(gy - y0, gx - x0) + rng.uniform(-0.25, 0.25)
        agents.append({"start": {"x": x0, "y": y0, "theta": theta, "v": rng.uniform(0.0, 0.3)},
                       "goal": [gx, gy], "radius": 0.1, "via": [[1.0, 0.0]]})
    if rng.random() < 0.5:  # mirror about the wall line x = 1
        for a in agents:
            a["start"]["x"] = 2.0 - a["start"]["x"]
            a["start"]["theta"] = math.pi - a["start"]["theta"]
            a["goal"][0] = 2.0 - a["goal"][0]
    return base.with_overrides(agents=agents)


def _intersection(rng: np.random.Generator) -> Scenario:
    base = intersection()
    agents = []
    for axis in (1, 0):  # A: vertical corridor (moves along y); B: horizontal (along x)
        direction = 1.0 if rng.random() < 0.5 else -1.0
        ds, dg = rng.uniform(0.6, 1.3), rng.uniform(0.6, 1.3)
        lat0, latg = rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)
        theta = _along(axis, direction) + rng.uniform(-0.15, 0.15)
        v0 = 0.0 if rng.random() < 0.5 else rng.uniform(0.0, 0.3)
        agents.append(_arm_agent(axis, direction, ds, dg, lat0, latg, theta, v0))
    return base.with_overrides(agents=agents)


def _along(axis: int, direction: float) -> float:
    """Heading along an intersection arm (axis 1: y, axis 0: x) in ``direction`` (+1 or -1)."""
    return math.atan2(direction, 0.0) if axis == 1 else (0.0 if direction > 0 else math.pi)


def _arm_agent(axis: int, direction: float, ds: float, dg: float, lat0: float, latg: float,
               theta: float, v0: float) -> dict[str, Any]:
    """A robot ``ds`` before the centre on one arm, its goal ``dg`` past it (lateral offsets)."""
    if axis == 1:
        start, goal = (lat0, -direction * ds), [latg, direction * dg]
    else:
        start, goal = (-direction * ds, lat0), [direction * dg, latg]
    return {"start": {"x": start[0], "y": start[1], "theta": theta, "v": v0},
            "goal": goal, "radius": 0.1}


def _intersection4(rng: np.random.Generator) -> Scenario:
    base = intersection_4()
    agents = []
    for axis in (1, 0):
        direction = 1.0 if rng.random() < 0.5 else -1.0
        lead = rng.uniform(0.8, 1.1)
        for ds, dg in ((lead, rng.uniform(1.2, 1.6)), (lead + rng.uniform(0.45, 0.6),
                                                        rng.uniform(0.7, 1.0))):
            lat0, latg = rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05)
            v0 = 0.0 if rng.random() < 0.5 else rng.uniform(0.0, 0.3)
            agents.append(_arm_agent(axis, direction, ds, dg, lat0, latg,
                                     _along(axis, direction), v0))
    return base.with_overrides(agents=agents)


_BUILDERS = {"doorway": _doorway, "intersection": _intersection,
             "doorway3": lambda rng: _doorway(rng, third=True), "intersection4": _intersection4}


def _robots(scenario: Scenario) -> np.ndarray:
    """(n, 7): start x, y, theta, v, goal x, y per robot."""
    goals = scenario.goals()
    return np.concatenate([scenario.initial_states(), goals], axis=1)


def near_configuration(scenario: Scenario, configs: list[Scenario]) -> bool:
    """Whether ``scenario`` lies within :data:`HOLDOUT_RADIUS` of any of ``configs``."""
    mine = _robots(scenario)
    r = HOLDOUT_RADIUS
    for other in configs:
        theirs = _robots(other)
        if theirs.shape != mine.shape:
            continue
        for perm in permutations(range(len(mine))):
            t = theirs[list(perm)]
            dpos = np.linalg.norm(mine[:, :2] - t[:, :2], axis=1)
            dgoal = np.linalg.norm(mine[:, 4:6] - t[:, 4:6], axis=1)
            dth = np.abs((mine[:, 2] - t[:, 2] + math.pi) % (2 * math.pi) - math.pi)
            dv = np.abs(mine[:, 3] - t[:, 3])
            if (np.all(dpos < r["position_m"]) and np.all(dgoal < r["position_m"])
                    and np.all(dth < r["heading_rad"]) and np.all(dv < r["speed_mps"])):
                return True
    return False


def draw(index: int, seed: int, families: tuple[str, ...] = FAMILIES,
         exclude: list[Scenario] | None = None) -> Perturbation:
    """Perturbation ``index`` of ``seed``: family ``families[index % len(families)]``.

    With ``exclude``, a draw near one of those scenarios is redrawn from the same generator
    (deterministic too).
    """
    family = families[index % len(families)]
    if family not in _BUILDERS:
        raise ValueError(f"family: unknown {family!r}; choose from {', '.join(FAMILIES)}")
    rng = np.random.default_rng([seed, index])
    for _ in range(_MAX_REDRAWS):
        scen = _BUILDERS[family](rng)
        if not exclude or not near_configuration(scen, exclude):
            label = f"{family}-s{seed}-{index:05d}"
            return Perturbation(index, label, family, scen.with_overrides(name=label))
    raise RuntimeError(f"perturbation {index}: every draw was near a held-out configuration")
