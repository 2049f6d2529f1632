r"""LiveNet's input ``z`` and the data of its per-step QP, from one robot's observation.

Everything is expressed in the **robot's own frame** (origin at its centre, x along its heading),
so one network serves every perturbation, every map orientation and any number of robots.

Feature vector (``FeatureSpec.names()`` lists every entry; the spec is saved with the model):

===================  ======  ==============================================================
group                size    entries
===================  ======  ==============================================================
own                  3       ``v`` (m/s); previous applied control ``omega`` (rad/s), ``a``
goal                 3       goal ``x, y`` (m, own frame); remaining preferred-path length (m)
path                 2 P     points of the preferred path at ``path_lookahead`` m beyond the
                             robot's projection on it (``x, y`` each, own frame)
capsules             4 K     per nearest static capsule (by surface distance): closest point of
                             its core segment ``x, y``; clearance ``|d| - r_o - r``; mask
robots               12 M    per nearest other robot (by centre distance): ``x, y``;
                             ``cos, sin`` of the relative heading; speed; radius; clearance
                             ``|d| - r_j - r``; conflict flag; role ``delta`` (+1 goes first,
                             -1 yields); times to the conflict point ``t_ego, t_other`` (s,
                             capped at ``time_cap``); mask
===================  ======  ==============================================================

Absent capsules or robots are padded with zeros and mask 0. The previous control is part of the
robot's own state as it knows it: the expert's cost penalises input rates, so its ``u*`` depends
on it. The conflict entries are the ones :mod:`mpc_smg.model.liveness` computes from the same
observation (no message): they also feed the liveness rows of the QP.

QP data (:class:`StepTerms`): the obstacle barrier terms of
:func:`mpc_smg.model.barriers.obstacle_barrier_terms` for the same ``K`` capsules and ``M`` robots
(in that order), the liveness terms of :func:`mpc_smg.model.liveness.liveness_terms` for every robot
slot in conflict (with the role kept for the whole conflict, as the expert does), and the actuator
box: the braking invariant's box face (:meth:`mpc_smg.control.safety.BrakingInvariant.bounds`,
against every wall, stopped robot and leader) with the goal cap (:func:`free_distance_to_goal`), the
one part of the box that only the distilled controllers need. :func:`pad_terms` turns them into
fixed-size arrays for the dataset and the training QP layer (mask 0 rows are inactive).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from distill.errors import ModelFileError
from mpc_smg.control.controllers.base import Observation, RobotSetup
from mpc_smg.control.safety import BrakingInvariant
from mpc_smg.control.turn_first import TURN_FIRST
from mpc_smg.model.barriers import BarrierTerms, obstacle_barrier_terms
from mpc_smg.model.geometry import Capsules, segment_contacts
from mpc_smg.model.liveness import (
    V_FLOOR,
    LivenessTerms,
    RoleBook,
    kept_conflicts,
    liveness_terms,
)
from mpc_smg.model.paths import Polyline
from mpc_smg.scenario import GoalTolerance

Pair = tuple[float, float]

__all__ = [
    "FEATURE_SPEC_VERSION",
    "GOAL_CAP_REACH",
    "Z_GOAL_X",
    "Z_GOAL_Y",
    "Z_SPEED",
    "FeatureExtractor",
    "FeatureSpec",
    "PaddedTerms",
    "StepTerms",
    "approach_floor",
    "free_distance_to_goal",
    "held_at_goal",
    "pad_terms",
    "unpad_terms",
]

OWN = ("v", "omega_prev", "a_prev")
GOAL = ("goal_x", "goal_y", "path_remaining")
CAPSULE = ("x", "y", "clearance", "mask")
ROBOT = ("x", "y", "cos_dtheta", "sin_dtheta", "v", "radius", "clearance", "conflict",
         "delta", "t_ego", "t_other", "mask")
Z_SPEED = OWN.index("v")
Z_GOAL_X = len(OWN) + GOAL.index("goal_x")
Z_GOAL_Y = len(OWN) + GOAL.index("goal_y")
"""Where ``z`` holds the robot's speed and its goal (own frame): what :func:`approach_floor`
reads, on every runtime alike."""


GOAL_CAP_REACH = 2.0
"""The goal cap's reach (:func:`free_distance_to_goal`) in goal tolerances: a robot whose
heading passes its goal closer than this stops abreast of it."""
FEATURE_SPEC_VERSION = 2
"""2: the box is always the braking invariant's with the goal cap, conflicts skip queues."""


def free_distance_to_goal(state: np.ndarray, goal: np.ndarray, reach: float) -> float:
    """How far the robot can drive along its heading before it passes its goal: the goal's
    distance along the heading (0 once it is behind), when the heading's line passes within
    ``reach`` of the goal and the goal is at most ``reach`` behind; ``inf`` otherwise.

    The goal cap of the distilled box. The robots cannot reverse: one that overshoots its goal
    by more than the tolerance must turn on the spot and drive back, and a learned ``u_ref``
    that arrives late overshot by 5-9 cm in ``intersection-4``. (The experts' reference speed
    already stops at the goal.)
    """
    c, s = math.cos(state[2]), math.sin(state[2])
    dx, dy = float(goal[0] - state[0]), float(goal[1] - state[1])
    along, lateral = dx * c + dy * s, abs(dy * c - dx * s)
    if lateral > reach or along < -reach:
        return math.inf
    return max(along, 0.0)


def approach_floor(v: float, goal_x: float, goal_y: float, tolerance: float, reach: float,
                   speed: float, a_max: float) -> float:
    """The lowest acceleration a distilled robot's reference may ask for: ``a_max`` for a robot
    at rest short of its goal, ``-inf`` (no floor) otherwise.

    "At rest short of its goal": at most ``speed`` fast (the goal tolerance's speed, the
    turn on the spot's "at rest"), not within ``tolerance`` of its goal (the goal tolerance's
    distance, as the goal test and the turn on the spot count it) but within ``reach`` of it
    (the goal cap's, ``GOAL_CAP_REACH`` tolerances), the goal within
    :data:`~mpc_smg.control.turn_first.TURN_FIRST` of its heading (beyond that the robot turns
    on the spot first); ``goal_x, goal_y``: the goal in the robot's frame, as ``z`` holds it
    (:data:`Z_GOAL_X`).

    Why: the learned reference has a resting point there that the expert has not. The expert's
    data hold about 26,000 samples of robots parked 1-3 cm from their goals, which ask for no
    acceleration (the box holds them anyway), against about 1,300 of a robot at rest 5-10 cm
    short of a goal ahead, which ask for +0.03 m/s^2 (median; shipped data, ``smg retrain``).
    The network blurs the two: in LiveNet's crowds (seed 0, the first 200 episodes of each
    family) half of the robots left away from their goals at the end of a failed episode stood
    within 12 cm of them, 60 % of these at rest within 10 cm with the goal ahead, its
    acceleration about 0 (``doorway4`` #20, robot 1: 7.7 cm short from step 88 to the end).
    The QP cannot push a robot that its reference does not move. The expert's own reference
    (its path reference) accelerates at ``a_max`` towards the fastest speed that still stops
    at the goal; the floor is that reference, and the box bounds it as it bounds any
    ``u_ref``: the goal cap stops the robot at its goal, the braking invariant short of
    everything else, and the liveness rows still hold a robot that yields. Within the goal
    tolerance the box holds a parked robot, and the floor does not act.
    """
    d = math.hypot(goal_x, goal_y)
    if v > speed or d < tolerance or d > reach or goal_x < d * math.cos(TURN_FIRST):
        return -math.inf
    return a_max


def held_at_goal(state: np.ndarray, goal: np.ndarray | list[float],
                 tolerance: GoalTolerance) -> bool:
    """Whether the goal cap holds the robot short of its goal: it lets it drive less than the
    goal tolerance on along its heading (the goal beside or behind it, or just ahead).

    The distilled controllers' test that their path gives them no way on, for the turn on the
    spot (:meth:`mpc_smg.control.make_way.MakeWay.turn`): the cap stops a robot abreast of its
    goal, up to 7 cm short of its path's end (``intersection4``, shipped LiveNet), where the
    experts' test (their reference has reached the path's end) never holds."""
    reach = GOAL_CAP_REACH * tolerance.position
    return free_distance_to_goal(state, goal, reach) < tolerance.position


@dataclass(frozen=True)
class FeatureSpec:
    """Sizes and constants of the feature vector; saved with every model and dataset."""

    n_capsules: int = 4
    """K: nearest static capsules (after :func:`mpc_smg.model.geometry.merge_circle_chains`)."""
    n_robots: int = 3
    """M: nearest other robots (more robots in the scene are ignored by features and QP)."""
    path_lookahead: tuple[float, ...] = (0.2, 0.5, 1.0)
    """m beyond the robot's projection on its preferred path."""
    v_floor: float = V_FLOOR
    """m/s; the liveness guard of :mod:`mpc_smg.model.liveness` (the expert's default)."""
    time_cap: float = 10.0
    """s; arrival times beyond this are fed as this."""
    version: int = FEATURE_SPEC_VERSION

    def __post_init__(self) -> None:
        object.__setattr__(self, "path_lookahead", tuple(float(x) for x in self.path_lookahead))
        if self.n_capsules < 0 or self.n_robots < 0:
            raise ValueError("feature spec: n_capsules and n_robots must be >= 0")
        if self.v_floor <= 0 or self.time_cap <= 0:
            raise ValueError("feature spec: v_floor and time_cap must be > 0")

    # Layout ------------------------------------------------------------------------------
    def names(self) -> list[str]:
        out = [f"own.{n}" for n in OWN] + [f"goal.{n}" for n in GOAL]
        for k, s in enumerate(self.path_lookahead):
            out += [f"path[{k}]@{s:g}m.x", f"path[{k}]@{s:g}m.y"]
        for k in range(self.n_capsules):
            out += [f"capsule[{k}].{n}" for n in CAPSULE]
        for k in range(self.n_robots):
            out += [f"robot[{k}].{n}" for n in ROBOT]
        return out

    @property
    def size(self) -> int:
        return (len(OWN) + len(GOAL) + 2 * len(self.path_lookahead)
                + len(CAPSULE) * self.n_capsules + len(ROBOT) * self.n_robots)

    @property
    def n_obstacle_rows(self) -> int:
        return self.n_capsules + self.n_robots

    def to_dict(self) -> dict[str, Any]:
        return {"n_capsules": self.n_capsules, "n_robots": self.n_robots,
                "path_lookahead": list(self.path_lookahead), "v_floor": self.v_floor,
                "time_cap": self.time_cap, "version": self.version}

    @classmethod
    def from_dict(cls, data: Any) -> FeatureSpec:
        try:
            spec = cls(n_capsules=int(data["n_capsules"]), n_robots=int(data["n_robots"]),
                       path_lookahead=tuple(data["path_lookahead"]),
                       v_floor=float(data["v_floor"]), time_cap=float(data["time_cap"]),
                       version=int(data["version"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"feature spec: invalid ({exc})") from exc
        if spec.version != FEATURE_SPEC_VERSION:
            raise ModelFileError(f"feature spec: version {spec.version} is not supported "
                                 f"({FEATURE_SPEC_VERSION})")
        return spec


@dataclass
class StepTerms:
    """The QP data of one step (real rows only, as the runtime QP takes them)."""

    obstacle: BarrierTerms
    """Rows: the ``n_caps`` nearest capsules, then the ``n_others`` nearest robots."""
    n_caps: int
    liveness: list[LivenessTerms]
    live_slots: list[int]
    """Robot slot (0..M-1) of each liveness term."""
    bounds: tuple[np.ndarray, np.ndarray]


@dataclass
class PaddedTerms:
    """:class:`StepTerms` as fixed-size arrays (K + M obstacle rows, M liveness rows)."""

    obs_b: np.ndarray
    obs_lf: np.ndarray
    obs_lf2: np.ndarray
    obs_lglf: np.ndarray
    """(K + M, 2)."""
    obs_mask: np.ndarray
    live_b: np.ndarray
    live_lf: np.ndarray
    live_lg: np.ndarray
    """(M, 2)."""
    live_delta: np.ndarray
    live_mask: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return dict(self.__dict__)


def pad_terms(terms: StepTerms, spec: FeatureSpec) -> PaddedTerms:
    """Fixed-size arrays: capsule rows in slots ``0..K-1``, robot rows in ``K..K+M-1``."""
    K, M = spec.n_capsules, spec.n_robots
    n_rob = len(terms.obstacle) - terms.n_caps
    idx = np.concatenate([np.arange(terms.n_caps), K + np.arange(n_rob)]).astype(int)
    ob = terms.obstacle

    def put(values: np.ndarray, width: int | None = None) -> np.ndarray:
        out = np.zeros((K + M,) if width is None else (K + M, width))
        out[idx] = values
        return out

    mask = np.zeros(K + M)
    mask[idx] = 1.0
    live = [np.zeros(M), np.zeros(M), np.zeros((M, 2)), np.zeros(M), np.zeros(M)]
    for slot, lt in zip(terms.live_slots, terms.liveness, strict=True):
        live[0][slot], live[1][slot], live[2][slot] = lt.b, lt.lf, lt.lg
        live[3][slot], live[4][slot] = lt.delta, 1.0
    return PaddedTerms(put(ob.b), put(ob.lf), put(ob.lf2), put(ob.lglf, 2), mask,
                       live[0], live[1], live[2], live[3], live[4],
                       np.array(terms.bounds[0], float), np.array(terms.bounds[1], float))


def _own(dx: float, dy: float, c: float, s: float) -> tuple[float, float]:
    """A world-frame offset in the robot's own frame (``c, s``: cosine and sine of its
    heading)."""
    return dx * c + dy * s, dy * c - dx * s


@dataclass
class _Memory:
    progress: float = 0.0
    book: RoleBook = field(default_factory=RoleBook)
    """The kept orders of every pair observed: label 0 this robot, ``k + 1`` observed row ``k``."""
    roles: dict[int, bool] = field(default_factory=dict)
    """Observed row -> whether this robot goes first, for the robots of its slots in conflict."""


class FeatureExtractor:
    """One robot's features and QP terms, step by step (it keeps the path progress and the
    liveness roles, as the expert does). Used by the dataset recorder and by the runtime.

    The map, the preferred path and the braking invariant are fixed for the episode, so they are
    made once here. The QP terms come from the shared functions of :mod:`mpc_smg` (barrier terms,
    conflict order, liveness terms, the invariant's box).
    """

    def __init__(self, spec: FeatureSpec, setup: RobotSetup, invariant: BrakingInvariant
                 ) -> None:
        self.spec = spec
        self.setup = setup
        self.invariant = invariant
        self.caps: Capsules = invariant.caps
        self._subsets: dict[tuple[int, ...], Capsules] = {}
        self.path = Polyline(setup.preferred_path)
        self.goal = np.asarray(setup.goal, float)
        self._goal_xy = self.goal.tolist()
        self.memory = _Memory()
        self._o_path = len(OWN) + len(GOAL)
        self._o_caps = self._o_path + 2 * len(spec.path_lookahead)
        self._o_rob = self._o_caps + len(CAPSULE) * spec.n_capsules
        self._K = min(spec.n_capsules, len(self.caps))
        self._goal_reach = GOAL_CAP_REACH * setup.goal_tolerance.position
        self._size = spec.size

    def reset(self) -> None:
        self.memory = _Memory()

    def follow(self, path: np.ndarray) -> None:
        """Take ``path`` (a detour, :class:`mpc_smg.control.make_way.MakeWay`'s) as the
        preferred path from now on, its end as the goal, its progress from 0: the network sees
        a detour as it sees any path (the goal cap stops the robot at its end)."""
        self.path = Polyline(path)
        self.goal = np.asarray(path[-1], float)
        self._goal_xy = self.goal.tolist()
        self.memory.progress = 0.0

    def held_at_goal(self, state: np.ndarray) -> bool:
        """:func:`held_at_goal` of this robot's goal of the moment."""
        return held_at_goal(state, self._goal_xy, self.setup.goal_tolerance)

    def approach_floor(self, z: np.ndarray) -> float:
        """:func:`approach_floor` of the feature vector ``z`` this extractor made."""
        tol = self.setup.goal_tolerance
        return approach_floor(float(z[Z_SPEED]), float(z[Z_GOAL_X]), float(z[Z_GOAL_Y]),
                              tol.position, self._goal_reach, tol.speed,
                              self.setup.limits.a_max)

    def _progress(self, px: float, py: float) -> float:
        """The projection on the preferred path with the expert's monotone progress (its
        :class:`mpc_smg.control.controllers.mpc_cbf.PathReference`)."""
        mem = self.memory
        s_now, _ = self.path.project((px, py), max(0.0, mem.progress - 0.05))
        mem.progress = max(mem.progress, s_now)
        return s_now

    def _capsules(self, z: list[float], px: float, py: float, c: float, s: float) -> Capsules:
        """The ``K`` nearest capsules by surface distance (ties in map order) into ``z``;
        returns them, in slot order, for the QP rows (one :class:`Capsules` per order seen)."""
        segs = self.caps.segments
        contacts = segment_contacts(px, py, segs)
        rel = [(cx - px, cy - py) for _, cx, cy in contacts]
        dist = [math.hypot(rx, ry) - seg.radius for (rx, ry), seg in zip(rel, segs, strict=True)]
        order = sorted(range(len(dist)), key=dist.__getitem__)[: self._K]
        for k, i in enumerate(order):
            rx, ry = rel[i]
            o = self._o_caps + len(CAPSULE) * k
            z[o:o + 4] = *_own(rx, ry, c, s), dist[i] - self.setup.radius, 1.0
        key = tuple(order)
        caps = self._subsets.get(key)
        if caps is None:
            caps = self._subsets[key] = self.caps.subset(np.array(order, dtype=int))
        return caps

    def __call__(self, obs: Observation, u_prev: np.ndarray) -> tuple[np.ndarray, StepTerms]:
        spec, setup = self.spec, self.setup
        z = [0.0] * self._size
        state = np.asarray(obs.state, float)
        px, py, theta, v = state.tolist()
        c, s = math.cos(theta), math.sin(theta)
        gx, gy = self._goal_xy[0] - px, self._goal_xy[1] - py
        z[0], z[1], z[2] = v, float(u_prev[0]), float(u_prev[1])
        z[3], z[4] = _own(gx, gy, c, s)
        s_now = self._progress(px, py)
        z[5] = max(self.path.length - s_now, 0.0)
        o = self._o_path
        for ahead in spec.path_lookahead:
            qx, qy = self.path.point(s_now + ahead)
            dx, dy = qx - px, qy - py
            z[o], z[o + 1] = _own(dx, dy, c, s)
            o += 2
        caps = self._capsules(z, px, py, c, s)
        others = np.asarray(obs.others, float).reshape(-1, 5)
        chosen, live, slots = self._robots(z, state, c, s, others)
        terms = obstacle_barrier_terms(state, setup.radius, caps, chosen)
        bounds = self.invariant.bounds(
            state, others, free_distance_to_goal(state, self._goal_xy, self._goal_reach))
        return np.array(z), StepTerms(terms, self._K, live, slots, bounds)

    def _robots(self, z: list[float], state: np.ndarray, c: float, s: float, others: np.ndarray
                ) -> tuple[np.ndarray, list[LivenessTerms], list[int]]:
        """The ``M`` nearest other robots (by centre distance, ties in observation order, as the
        expert's slots) into ``z``, their liveness terms and slots; returns their rows too."""
        spec, radius = self.spec, self.setup.radius
        px, py, theta, v = state.tolist()
        rows = others.tolist()
        d_rob = [math.sqrt((x - px) * (x - px) + (y - py) * (y - py)) for x, y, *_ in rows]
        order = sorted(range(len(rows)), key=d_rob.__getitem__)[: spec.n_robots]
        live: list[LivenessTerms] = []
        slots: list[int] = []
        mem = self.memory
        ego = (px, py, theta, v, radius)
        seen_rows = [ego, *(tuple(r) for r in rows)]
        conflicts = kept_conflicts(mem.book, dict(enumerate(seen_rows)), 0, spec.v_floor,
                                   settle=not self.setup.exact_observations)
        mem.roles = {}
        for slot, index in enumerate(order):
            row = rows[index]
            dx, dy = row[0] - px, row[1] - py
            o = self._o_rob + len(ROBOT) * slot
            dth = row[2] - theta
            z[o:o + 7] = (*_own(dx, dy, c, s), math.cos(dth), math.sin(dth), row[3],
                          row[4], d_rob[index] - row[4] - radius)
            z[o + 11] = 1.0
            conflict = conflicts.get(index + 1)
            if conflict is None:
                continue
            first = mem.roles[index] = bool(mem.book.goes_first(0, index + 1))
            if first != conflict.ego_first:
                conflict = dataclasses.replace(conflict, ego_first=first)
            lt = liveness_terms(conflict, v, spec.v_floor)
            live.append(lt)
            slots.append(slot)
            z[o + 7:o + 11] = (1.0, lt.delta, min(conflict.t_ego, spec.time_cap),
                               min(conflict.t_other, spec.time_cap))
        return others[order], live, slots


def unpad_terms(row: dict[str, np.ndarray], spec: FeatureSpec) -> StepTerms:
    """The inverse of :func:`pad_terms` for one sample (arrays of one dataset row)."""
    K, M = spec.n_capsules, spec.n_robots
    mask = np.asarray(row["obs_mask"]).reshape(K + M) > 0
    lglf = np.asarray(row["obs_lglf"]).reshape(K + M, 2)
    ob = BarrierTerms(np.asarray(row["obs_b"])[mask], np.asarray(row["obs_lf"])[mask],
                      np.asarray(row["obs_lf2"])[mask], lglf[mask])
    lg = np.asarray(row["live_lg"]).reshape(M, 2)
    slots = np.flatnonzero(np.asarray(row["live_mask"]) > 0).tolist()
    live = [LivenessTerms(float(row["live_b"][j]), float(row["live_lf"][j]), lg[j].copy(),
                          float(row["live_delta"][j])) for j in slots]
    return StepTerms(ob, int(mask[:K].sum()), live, slots,
                     (np.asarray(row["lb"], float), np.asarray(row["ub"], float)))
