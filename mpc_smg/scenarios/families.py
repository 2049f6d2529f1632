r"""Seeded scenario families: the perturbations of the expert's training data and of ``smg sweep``.

A *family* draws a random scenario from a ``numpy.random.Generator``. Every family keeps a
canonical map (the paper's doorway walls, or the intersection's corridors) and redraws the
robots. Robots are drawn independently of each other (asymmetric starts), so which robot arrives
first at a conflict, and therefore which one yields, varies. The ranges (uniform unless said
otherwise; ``U(a, b)``):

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

``doorway3`` and ``intersection4`` (on the maps of the built-ins ``doorway-3`` and
``intersection-4``, 30 s episodes):

* ``doorway3``: two robots as in ``doorway`` plus a third behind them, start ``x`` ``U(-1.9,
  -1.4)``, ``y`` ``U(-0.15, 0.15)``, speed ``U(0, 0.3)``, goal ``x`` ``U(2.2, 2.6)``, ``y``
  ``U(-0.1, 0.1)``, heading facing its goal plus ``U(-0.25, 0.25)``; mirrored as ``doorway``;
* ``intersection4``: two robots queued on each arm (directions drawn per arm as above); the
  leader starts ``U(0.8, 1.1)`` m from the centre, its follower ``U(0.45, 0.6)`` m behind it,
  from rest or ``U(0, 0.3)`` m/s; the leader's goal ``U(1.2, 1.6)`` m past the centre, the
  follower's ``U(0.7, 1.0)`` m (the leader does not block its follower), lateral offsets
  ``U(-0.05, 0.05)`` m.

Crowds (:data:`CROWD_FAMILIES`: ``smg sweep`` and the crowd dataset of ``smg retrain``; the
doorway map, or the intersection map whose walls end 1.0 m from the centre, so that goals can
lie in the open beyond the corridors):

* ``doorway4``, ``doorway5``, ``doorway6``: 4, 5 or 6 robots from one side through the door.
  Starts ``x`` ``U(-2.0, -0.4)``, ``y`` ``U(-0.8, 0.8)``, at least 0.35 m apart (centres);
  goals ``x`` ``U(1.6, 2.6)``, ``y`` ``U(-0.8, 0.8)``, at least 0.3 m apart; heading facing the
  door ``(1, 0)`` plus ``U(-0.25, 0.25)``; start speed ``U(0, 0.1)`` m/s; mirrored about
  ``x = 1`` with even odds; ``30 + 5 (n - 3)`` s episodes.
* ``platoon``: 2 or 3 robots queued on each of two crossing arms (4 or 6 robots; directions
  drawn per arm). The first starts ``U(0.8, 1.1)`` m from the centre, each next one ``U(0.45,
  0.6)`` m behind the one before, from rest or ``U(0, 0.3)`` m/s, lateral offset ``U(-0.05,
  0.05)``; every robot's goal is drawn on its own, ``U(1.3, 1.9)`` m past the centre with a
  lateral offset ``U(-0.3, 0.3)`` m (goals at least 0.3 m apart), so a platoon leaves in any
  order and a robot's goal may lie on another's path (the open space past the walls leaves a
  way round); 40 s episodes.
* ``merge``: 1 or 2 robots queued (as in ``platoon``) on each of two perpendicular arms, all of
  them leaving by one exit: the continuation of one arm (drawn), so that queue drives on and the
  other one turns into it; goals ``U(1.3, 1.9)`` m past
  the centre on the exit arm, lateral offset ``U(-0.3, 0.3)`` m, at least 0.3 m apart; every
  preferred path passes the centre (a ``via`` point: round the outside of the walls, a robot
  that turns would have a shorter way, backwards out of its arm); 40 s.

Parking room: :func:`sample` redraws (from the same generator) an episode in which two goals lie
closer than ``r_i + r_j + 2 tol`` (0.3 m; ``tol`` the goal tolerance): two robots parked there
would touch, or one could not come within the tolerance of its goal while the other sits on
its own, so no controller and not the oracle can solve it. Of 200 unturned draws of seed 0,
``doorway3`` had 34 such episodes, ``intersection4`` 15 and ``doorway`` 2 (the crowd families
draw their goals 0.3 m apart already). :func:`draw` of ``distill.perturb`` (the training data)
keeps them, so the shipped datasets regenerate unchanged.

Brake-safe starts: :func:`sample` also redraws an episode whose start is not brake-safe
(:func:`mpc_smg.control.safety.brake_safe_start`: some robot cannot brake to a stop clear of
the walls, the stopped robots and its leaders' stopping points, as in ``intersection4`` #10 of
seed 0: a queued robot at 0.30 m/s drawn 0.53 m, centre to centre, behind a stopped one, where
it needs about 0.5 m to stop). That is the premise of the braking invariant, so no
controller's safety is tested from such a start, and both contacts of SMG-CBF in 120 episodes
of the four paper families came from one. Of 200 unturned draws of seed 0 (with room to park),
``intersection4`` had 30 such episodes, ``platoon`` 46, ``merge`` 15, ``intersection`` and
``doorway3`` 1 each, the doorway crowds none. :func:`draw` keeps them too.

Orientation: :func:`sample` turns every episode of every family about the origin by an angle
``U(0, 2 pi)`` (map, starts, headings, goals and via points), drawn from its own stream, so a
controller is never tested only along the axes. :func:`draw` (the training data) does not turn.

Seeding: :func:`sample` of ``(family, seed, index)`` uses ``numpy.random.default_rng([seed,
family_id, index])`` with :func:`family_id` a CRC-32 of the name, and :func:`draw` of ``(index,
seed)`` ``default_rng([seed, index])``: the same arguments give the same scenario on every
machine, which is what makes datasets and sweeps resumable.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from mpc_smg.errors import ScenarioError
from mpc_smg.scenario import Scenario
from mpc_smg.scenarios import doorway, doorway_3, intersection, intersection_4

__all__ = [
    "CROWD_FAMILIES",
    "FAMILIES",
    "FAMILIES_VERSION",
    "TRAINING_FAMILIES",
    "Family",
    "build",
    "check_families",
    "family_id",
    "parking_room",
    "rotate",
    "sample",
]

FAMILIES_VERSION = 1
"""Bump when a family's draws change: a sweep folder made with another version is refused."""
_ORIENTATION_STREAM = 1
"""Extra seed word of the orientation stream: turning an episode never changes its robots."""
_MIN_START_GAP = 0.35
_MIN_GOAL_GAP = 0.3
_MAX_TRIES = 1000


@dataclass(frozen=True)
class Family:
    """A seeded scenario family: its builder, a one-line description and its robot counts."""

    name: str
    description: str
    robots: tuple[int, ...]
    build: Callable[[np.random.Generator], Scenario]


# The paper's maps, two to four robots (the training families) -----------------------------------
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
    return _maybe_mirror(rng, base, agents)


def _maybe_mirror(rng: np.random.Generator, base: Scenario,
                  agents: list[dict[str, Any]]) -> Scenario:
    """With even odds, mirror the robots about the wall line ``x = 1`` (right to left)."""
    if rng.random() < 0.5:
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


def _arm_point(axis: int, direction: float, along: float, lateral: float) -> list[float]:
    """The point ``along`` m past the centre in ``direction`` on an arm, ``lateral`` m aside."""
    return [lateral, direction * along] if axis == 1 else [direction * along, lateral]


def _arm_agent(axis: int, direction: float, ds: float, dg: float, lat0: float, latg: float,
               theta: float, v0: float) -> dict[str, Any]:
    """A robot ``ds`` before the centre on one arm, its goal ``dg`` past it (lateral offsets)."""
    x, y = _arm_point(axis, -direction, ds, lat0)
    return {"start": {"x": x, "y": y, "theta": theta, "v": v0},
            "goal": _arm_point(axis, direction, dg, latg), "radius": 0.1}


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


# Crowds ------------------------------------------------------------------------------------------
def _spread(rng: np.random.Generator, n: int, draw: Callable[[], tuple[float, float]],
            gap: float) -> list[tuple[float, float]]:
    """``n`` points from ``draw``, redrawn until every pair is at least ``gap`` apart."""
    for _ in range(_MAX_TRIES):
        pts = [draw() for _ in range(n)]
        arr = np.array(pts)
        dist = np.linalg.norm(arr[:, None] - arr[None], axis=2) + np.eye(n) * gap
        if float(dist.min()) >= gap:
            return pts
    raise RuntimeError(f"no {n} points {gap} m apart in {_MAX_TRIES} draws")


def _doorway_crowd(rng: np.random.Generator, n: int) -> Scenario:
    starts = _spread(rng, n, lambda: (rng.uniform(-2.0, -0.4), rng.uniform(-0.8, 0.8)),
                     _MIN_START_GAP)
    goals = _spread(rng, n, lambda: (rng.uniform(1.6, 2.6), rng.uniform(-0.8, 0.8)),
                    _MIN_GOAL_GAP)
    agents = []
    for (x0, y0), (gx, gy) in zip(starts, goals, strict=True):
        theta = math.atan2(-y0, 1.0 - x0) + rng.uniform(-0.25, 0.25)
        agents.append({"start": {"x": x0, "y": y0, "theta": theta, "v": rng.uniform(0.0, 0.1)},
                       "goal": [gx, gy], "radius": 0.1, "via": [[1.0, 0.0]]})
    return _maybe_mirror(rng, doorway(duration=30.0 + 5.0 * (n - 3)), agents)


def _queue(rng: np.random.Generator, axis: int, direction: float, count: int
           ) -> list[dict[str, Any]]:
    """``count`` robots queued on an arm towards the centre (no goals yet)."""
    robots, ds = [], rng.uniform(0.8, 1.1)
    for k in range(count):
        if k:
            ds += rng.uniform(0.45, 0.6)
        x, y = _arm_point(axis, -direction, ds, rng.uniform(-0.05, 0.05))
        v0 = 0.0 if rng.random() < 0.5 else rng.uniform(0.0, 0.3)
        robots.append({"start": {"x": x, "y": y, "theta": _along(axis, direction), "v": v0},
                       "radius": 0.1})
    return robots


def _exit_goals(rng: np.random.Generator, n: int, axis: int, direction: float
                ) -> list[list[float]]:
    """``n`` goals in the open past the end of an exit arm, at least 0.3 m apart."""
    pts = _spread(rng, n, lambda: (rng.uniform(1.3, 1.9), rng.uniform(-0.3, 0.3)),
                  _MIN_GOAL_GAP)
    return [_arm_point(axis, direction, along, lateral) for along, lateral in pts]


def _platoon(rng: np.random.Generator) -> Scenario:
    per_arm = int(rng.integers(2, 4))
    agents = []
    for axis in (1, 0):
        direction = 1.0 if rng.random() < 0.5 else -1.0
        robots = _queue(rng, axis, direction, per_arm)
        for robot, goal in zip(robots, _exit_goals(rng, per_arm, axis, direction),
                               strict=True):
            robot["goal"] = goal
        agents += robots
    return intersection(duration=40.0).with_overrides(agents=agents)


def _merge(rng: np.random.Generator) -> Scenario:
    arms = [(1, 1.0 if rng.random() < 0.5 else -1.0), (0, 1.0 if rng.random() < 0.5 else -1.0)]
    agents = []
    for axis, direction in arms:
        agents += _queue(rng, axis, direction, int(rng.integers(1, 3)))
    # the exit continues one arm past the centre: that queue drives on, the other one turns in
    exit_axis, exit_dir = arms[int(rng.integers(0, 2))]
    for robot, goal in zip(agents, _exit_goals(rng, len(agents), exit_axis, exit_dir),
                           strict=True):
        robot["goal"] = goal
        robot["via"] = [[0.0, 0.0]]  # through the crossing: the way round the outside is shorter
    return intersection(duration=40.0).with_overrides(agents=agents)


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("doorway", "two robots through the doorway from opposite sides", (2,), _doorway),
    Family("intersection", "two robots crossing at the intersection", (2,), _intersection),
    Family("doorway3", "three robots through the doorway, two from one side", (3,),
           lambda rng: _doorway(rng, third=True)),
    Family("intersection4", "two robots queued on each of two crossing arms", (4,),
           _intersection4),
    *(Family(f"doorway{n}", f"{n} robots from one side through the doorway", (n,),
             partial(_doorway_crowd, n=n)) for n in (4, 5, 6)),
    Family("platoon", "2 or 3 robots queued on each of two crossing arms, leaving in any "
           "order", (4, 6), _platoon),
    Family("merge", "1 or 2 robots on each of two arms, merging into one exit", (2, 3, 4),
           _merge),
)}
"""Every family by name (the module docstring gives the ranges)."""

TRAINING_FAMILIES = ("doorway", "intersection", "doorway3", "intersection4")
"""The paper's scenes, perturbed: the families of ``smg dataset``'s default and of the first
two datasets of ``smg retrain`` (unturned, :func:`distill.perturb.draw`)."""

CROWD_FAMILIES = ("doorway4", "doorway5", "doorway6", "platoon", "merge")
"""The crowds: ``smg retrain`` records them too (its third dataset), so the student sees
4-6 robots, queues that leave in any order and merging flows."""


def check_families(names: tuple[str, ...] | list[str], option: str = "--family") -> None:
    """Every name must be a family; a :class:`ScenarioError` names the first unknown one."""
    bad = [n for n in names if n not in FAMILIES]
    if bad or not names:
        raise ScenarioError(f"{option}: unknown family {bad[0] if bad else ''!r}; choose from "
                            f"{', '.join(FAMILIES)}")


def build(family: str, rng: np.random.Generator) -> Scenario:
    """One scenario of ``family`` drawn from ``rng`` (not turned)."""
    check_families([family])
    return FAMILIES[family].build(rng)


def family_id(family: str) -> int:
    """A stable 32-bit number of the family's name (the second word of its seed)."""
    return zlib.crc32(family.encode())


def rotate(scenario: Scenario, angle: float) -> Scenario:
    """The scenario turned by ``angle`` rad about the origin (map, starts, goals, via points)."""
    c, s = math.cos(angle), math.sin(angle)

    def turn(p: Any) -> list[float]:
        return [c * p[0] - s * p[1], s * p[0] + c * p[1]]

    data = scenario.model_dump(mode="json")
    for obstacle in data["obstacles"]:
        if "circle" in obstacle:
            obstacle["circle"]["center"] = turn(obstacle["circle"]["center"])
        else:
            seg = obstacle["segment"]
            seg["start"], seg["end"] = turn(seg["start"]), turn(seg["end"])
    for agent, x0 in zip(data["agents"], scenario.initial_states(), strict=True):
        x, y = turn(x0[:2])
        agent["start"].update(x=x, y=y, theta=float(x0[2]) + angle)
        agent["goal"] = turn(agent["goal"])
        agent["via"] = [turn(p) for p in agent.get("via", [])]
    return Scenario.model_validate(data)


def parking_room(scenario: Scenario) -> bool:
    """Whether every two goals lie at least ``r_i + r_j + 2 tol`` apart (see the module
    docstring): room for both robots to park within the goal tolerance."""
    goals, radii = scenario.goals(), scenario.radii()
    need = radii[:, None] + radii[None, :] + 2 * scenario.goal_tolerance.position
    gaps = np.linalg.norm(goals[:, None] - goals[None, :], axis=2)
    return bool(np.all((gaps >= need) | np.eye(len(goals), dtype=bool)))


def sample(family: str, seed: int, index: int, turn: bool = True) -> Scenario:
    """Episode ``index`` of ``family`` under ``seed``, turned by its own random angle (``turn``);
    named ``<family>-s<seed>-<index>``. The same arguments give the same scenario everywhere.
    Draws without :func:`parking_room` or a brake-safe start are redrawn from the same
    generator."""
    from mpc_smg.control.safety import brake_safe_start

    rng = np.random.default_rng([seed, family_id(family), index])
    for _ in range(_MAX_TRIES):
        scen = build(family, rng)
        if parking_room(scen) and brake_safe_start(scen):
            break
    else:
        raise RuntimeError(f"{family}: no brake-safe draw with room to park in {_MAX_TRIES} "
                           "tries")
    if turn:
        angle = np.random.default_rng([seed, family_id(family), index, _ORIENTATION_STREAM])
        scen = rotate(scen, float(angle.uniform(0.0, 2.0 * math.pi)))
    return scen.with_overrides(name=f"{family}-s{seed}-{index:05d}")
