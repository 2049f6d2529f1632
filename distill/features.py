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
on it. The conflict entries are the ones :mod:`mpc_smg.liveness` computes from the same
observation (no message): they also feed the liveness rows of the QP.

QP data (:class:`StepTerms`): the obstacle barrier terms of
:func:`mpc_smg.barriers.obstacle_barrier_terms` for the same ``K`` capsules and ``M`` robots (in
that order), the liveness terms of :func:`mpc_smg.liveness.liveness_terms` for every robot slot
in conflict (with the role kept for the whole conflict, as the expert does), and the actuator
box of :func:`mpc_smg.cbf_qp.control_bounds` (with the braking cap of
:func:`mpc_smg.cbf_qp.free_distance_ahead` over every static capsule, the stopped robots and
(``FeatureSpec.follow_cap``) the stopping points of the leaders among the ``M`` nearest, when
``FeatureSpec.braking_cap``, and the goal cap of
:func:`mpc_smg.cbf_qp.free_distance_to_goal`, when ``FeatureSpec.goal_cap``). :func:`pad_terms`
turns them into fixed-size arrays for the dataset and the training QP layer (mask 0 rows are
inactive).
"""

from __future__ import annotations

import dataclasses
import math
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from distill.errors import ModelFileError
from mpc_smg.barriers import BarrierTerms, obstacle_barrier_terms
from mpc_smg.cbf_qp import control_bounds, free_distance_ahead, free_distance_to_goal
from mpc_smg.controllers.base import Observation, RobotSetup
from mpc_smg.geometry import Capsules, merge_circle_chains
from mpc_smg.liveness import LivenessTerms, decide_order, liveness_terms
from mpc_smg.ocp import HARD_MARGIN

Pair = tuple[float, float]

__all__ = [
    "GOAL_CAP_REACH",
    "FeatureExtractor",
    "FeatureSpec",
    "PaddedTerms",
    "StepTerms",
    "pad_terms",
    "unpad_terms",
]

OWN = ("v", "omega_prev", "a_prev")
GOAL = ("goal_x", "goal_y", "path_remaining")
CAPSULE = ("x", "y", "clearance", "mask")
ROBOT = ("x", "y", "cos_dtheta", "sin_dtheta", "v", "radius", "clearance", "conflict",
         "delta", "t_ego", "t_other", "mask")


GOAL_CAP_REACH = 2.0
"""The goal cap's reach (:func:`mpc_smg.cbf_qp.free_distance_to_goal`) in goal tolerances: a
robot whose heading passes its goal closer than this stops abreast of it."""


@dataclass(frozen=True)
class FeatureSpec:
    """Sizes and constants of the feature vector; saved with every model and dataset."""

    n_capsules: int = 4
    """K: nearest static capsules (after :func:`mpc_smg.geometry.merge_circle_chains`)."""
    n_robots: int = 3
    """M: nearest other robots (more robots in the scene are ignored by features and QP)."""
    path_lookahead: tuple[float, ...] = (0.2, 0.5, 1.0)
    """m beyond the robot's projection on its preferred path."""
    v_floor: float = 0.05
    """m/s; the liveness guard of :mod:`mpc_smg.liveness` (the expert's default)."""
    time_cap: float = 10.0
    """s; arrival times beyond this are fed as this."""
    skip_queues: bool = True
    """A robot driving in another's lane ahead of it is no liveness conflict
    (:func:`mpc_smg.liveness.queued`): with the leader's row, which forbids slowing down, a
    follower that "leads" a robot queued ahead of it would be pushed into it. Model files
    written before this field existed read as False."""
    braking_cap: bool = True
    """Cap the next speed so that braking along the heading still stops short of every wall
    and every stopped robot (speed <= ``v_floor``) by the experts' 1 mm ``HARD_MARGIN``
    (:func:`mpc_smg.cbf_qp.free_distance_ahead`).
    The QP's HOCBF rows are continuous-time conditions checked every 0.2 s; with large learned
    penalties they let a robot close in on a stopped one faster than it can brake. (Against
    walls this is the expert's own braking-line invariant.) Model files written before read as
    False."""
    follow_cap: bool = True
    """With ``braking_cap``: count, too, every moving robot among the ``M`` nearest that heads the
    same way (within 60 degrees), at the nearest point where it could stop (the ``brake`` option
    of :func:`mpc_smg.cbf_qp.free_distance_ahead`), so a follower can always stop behind its
    leader. Without it, followers closing in on a slower leader rear-ended it in 6 of 40
    validation episodes with 3 and 4 robots. Model files written before read as False."""
    goal_cap: bool = True
    """Cap the next speed, too, so that a robot driving past its goal can still stop abreast of
    it (:func:`mpc_smg.cbf_qp.free_distance_to_goal`, reach :data:`GOAL_CAP_REACH`).
    The robots cannot reverse: one that overshoots its goal by more than the tolerance must turn
    on the spot and drive back, and the learned ``u_ref`` of a late arrival overshot by
    5-9 cm in ``intersection-4``. Model files written before read as False."""
    version: int = 1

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
                "time_cap": self.time_cap, "skip_queues": self.skip_queues,
                "braking_cap": self.braking_cap, "follow_cap": self.follow_cap,
                "goal_cap": self.goal_cap,
                "version": self.version}

    @classmethod
    def from_dict(cls, data: Any) -> FeatureSpec:
        try:
            spec = cls(n_capsules=int(data["n_capsules"]), n_robots=int(data["n_robots"]),
                       path_lookahead=tuple(data["path_lookahead"]),
                       v_floor=float(data["v_floor"]), time_cap=float(data["time_cap"]),
                       skip_queues=bool(data.get("skip_queues", False)),
                       braking_cap=bool(data.get("braking_cap", False)),
                       follow_cap=bool(data.get("follow_cap", False)),
                       goal_cap=bool(data.get("goal_cap", False)),
                       version=int(data["version"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"feature spec: invalid ({exc})") from exc
        if spec.version != 1:
            raise ModelFileError(f"feature spec: version {spec.version} is not supported (1)")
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


@dataclass
class _Memory:
    progress: float = 0.0
    roles: dict[int, bool] = field(default_factory=dict)


class _Path:
    """The preferred path as plain floats: the projection of
    :func:`mpc_smg.paths.project_on_polyline` (times a precomputed ``1 / |g|^2``, as the
    recorded data were computed) and the resampling of :func:`mpc_smg.paths.resample_polyline`
    (``numpy.interp``'s operations). A path has a handful of segments, so scalar arithmetic
    beats numpy's per-call overhead, and the same operations give the same numbers."""

    def __init__(self, path: np.ndarray) -> None:
        seg = np.diff(path, axis=0)
        length = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(length)])
        self.x, self.y = path[:, 0].tolist(), path[:, 1].tolist()
        self.cum: list[float] = cum.tolist()
        self.length = self.cum[-1]
        self.segments = [(ax, ay, gx, gy, n, 1.0 / (n * n) if n > 0 else 0.0)
                         for (ax, ay), (gx, gy), n in zip(path[:-1].tolist(), seg.tolist(),
                                                          length.tolist(), strict=True)]
        self.slopes = [((x1 - x0) / dc, (y1 - y0) / dc) if dc > 0 else (0.0, 0.0)
                       for x0, x1, y0, y1, dc in zip(self.x, self.x[1:], self.y, self.y[1:],
                                                     np.diff(cum).tolist(), strict=False)]

    def at(self, s: float) -> tuple[float, float]:
        """The point at arc length ``s`` (clipped to the path), as ``numpy.interp``: exact
        knots and the end return the knot, else ``slope * (s - s_j) + y_j``."""
        s = min(max(s, 0.0), self.length)
        j = bisect_right(self.cum, s) - 1
        if j >= len(self.cum) - 1 or self.cum[j] == s:
            return self.x[j], self.y[j]
        sx, sy = self.slopes[j]
        ds = s - self.cum[j]
        return sx * ds + self.x[j], sy * ds + self.y[j]

    def project(self, px: float, py: float, s_min: float) -> float:
        """Arc length of the point of the path nearest to ``(px, py)`` among each segment's
        projection, floored at ``s_min`` (the first one on ties)."""
        best, s_best = math.inf, 0.0
        for (ax, ay, gx, gy, n, inv), c in zip(self.segments, self.cum, strict=False):
            t = min(max(((px - ax) * gx + (py - ay) * gy) * inv, 0.0), 1.0)
            s = max(c + t * n, s_min)
            qx, qy = self.at(s)
            d2 = (qx - px) * (qx - px) + (qy - py) * (qy - py)
            if d2 < best:
                best, s_best = d2, s
        return s_best


class FeatureExtractor:
    """One robot's features and QP terms, step by step (it keeps the path progress and the
    liveness roles, as the expert does). Used by the dataset recorder and by the runtime.

    The map and the preferred path are fixed for the episode, so their segment data is computed
    once here. Per step the handful of capsules, path segments and robots are handled in plain
    floats, with the same floating-point operations as the vectorised definitions (so the same
    numbers); the rotations into the robot's frame stay numpy matrix products, whose BLAS
    rounding the recorded data depend on. The QP terms come from the shared functions of
    :mod:`mpc_smg` (barrier terms, conflict order, liveness terms, control bounds).
    """

    def __init__(self, spec: FeatureSpec, setup: RobotSetup) -> None:
        self.spec = spec
        self.setup = setup
        self.caps: Capsules = merge_circle_chains(setup.obstacles)
        self._cap_inv = [1.0 / c.len2 if c.len2 > 0 else 0.0 for c in self.caps.segments]
        self._subsets: dict[tuple[int, ...], Capsules] = {}
        self.path = np.asarray(setup.preferred_path, float)
        self._path = _Path(self.path)
        self.path_length = self._path.length
        self.goal = np.asarray(setup.goal, float)
        self.memory = _Memory()
        self._o_path = len(OWN) + len(GOAL)
        self._o_caps = self._o_path + 2 * len(spec.path_lookahead)
        self._o_rob = self._o_caps + len(CAPSULE) * spec.n_capsules
        self._K = min(spec.n_capsules, len(self.caps))
        self._goal_reach = GOAL_CAP_REACH * setup.goal_tolerance.position
        self._brake = (setup.dt, setup.limits.a_max) if spec.follow_cap else None

    def reset(self) -> None:
        self.memory = _Memory()

    def _progress(self, px: float, py: float) -> float:
        """:func:`mpc_smg.paths.project_on_polyline` with ``s_min`` = progress - 0.05 m, and
        the monotone progress update of the expert's reference."""
        mem = self.memory
        s_now = self._path.project(px, py, max(0.0, mem.progress - 0.05))
        mem.progress = max(mem.progress, s_now)
        return s_now

    def _nearest_capsules(self, px: float, py: float) -> tuple[list[int], list[Pair],
                                                                 list[float]]:
        """The ``K`` nearest capsules by surface distance (as
        :func:`mpc_smg.geometry.point_distances`, ties in map order): indices, closest point of
        each core segment relative to the robot (world axes), surface distance."""
        rel: list[Pair] = []
        dist: list[float] = []
        for (sx, sy, gx, gy, _, _, r), inv in zip(self.caps.segments, self._cap_inv,
                                                  strict=True):
            t = min(max(((px - sx) * gx + (py - sy) * gy) * inv, 0.0), 1.0)
            rx, ry = sx + t * gx - px, sy + t * gy - py
            rel.append((rx, ry))
            dist.append(math.sqrt(rx * rx + ry * ry) - r)
        order = sorted(range(len(dist)), key=dist.__getitem__)[: self._K]
        return order, [rel[i] for i in order], [dist[i] for i in order]

    def _capsules(self, z: list[float], px: float, py: float, rot: np.ndarray) -> Capsules:
        """The ``K`` nearest capsules into ``z``; returns them, in slot order, for the QP rows
        (one :class:`Capsules` per order seen, so their segment tables are computed once)."""
        order, rel, dist = self._nearest_capsules(px, py)
        if order:
            own = (np.array(rel) @ rot.T).tolist()
            for k, ((x, y), d) in enumerate(zip(own, dist, strict=True)):
                o = self._o_caps + len(CAPSULE) * k
                z[o:o + 4] = x, y, d - self.setup.radius, 1.0
        key = tuple(order)
        caps = self._subsets.get(key)
        if caps is None:
            caps = self._subsets[key] = self.caps.subset(np.array(order, dtype=int))
        return caps

    def __call__(self, obs: Observation, u_prev: np.ndarray) -> tuple[np.ndarray, StepTerms]:
        spec, setup = self.spec, self.setup
        z = [0.0] * spec.size
        state = np.asarray(obs.state, float)
        p = state[:2]
        px, py, theta, v = state.tolist()
        c, s = math.cos(theta), math.sin(theta)
        rot = np.array([[c, s], [-s, c]])  # world -> own frame
        z[0], z[1], z[2] = v, float(u_prev[0]), float(u_prev[1])
        z[3:5] = (rot @ (self.goal - p)).tolist()
        s_now = self._progress(px, py)
        z[5] = max(self.path_length - s_now, 0.0)
        ahead = [self._path.at(s_now + la) for la in spec.path_lookahead]
        z[self._o_path:self._o_caps] = (np.array([(x - px, y - py) for x, y in ahead])
                                        @ rot.T).ravel().tolist()
        caps = self._capsules(z, px, py, rot)
        others = np.asarray(obs.others, float).reshape(-1, 5)
        chosen, live, slots = self._robots(z, state, rot, others)
        terms = obstacle_barrier_terms(state, setup.radius, caps, chosen)
        free = (free_distance_ahead(state, setup.radius + HARD_MARGIN, self.caps, chosen,
                                    spec.v_floor, self._brake) if spec.braking_cap else math.inf)
        if spec.goal_cap:
            free = min(free, free_distance_to_goal(state, self.goal, self._goal_reach))
        bounds = control_bounds(v, setup.dt, setup.limits, free)
        return np.array(z), StepTerms(terms, self._K, live, slots, bounds)

    def _robots(self, z: list[float], state: np.ndarray, rot: np.ndarray, others: np.ndarray
                ) -> tuple[np.ndarray, list[LivenessTerms], list[int]]:
        """The ``M`` nearest other robots (by centre distance, ties in observation order, as the
        expert's slots) into ``z``, their liveness terms and slots; returns their rows too."""
        spec, radius = self.spec, self.setup.radius
        px, py, theta, v = state.tolist()
        rows = others.tolist()
        d_rob = [math.sqrt((x - px) * (x - px) + (y - py) * (y - py)) for x, y, *_ in rows]
        order = sorted(range(len(rows)), key=d_rob.__getitem__)[: spec.n_robots]
        chosen = others[order]
        live: list[LivenessTerms] = []
        slots: list[int] = []
        mem = self.memory
        seen: set[int] = set()
        if order:
            own = ((chosen[:, :2] - state[:2]) @ rot.T).tolist()
            ego = (px, py, theta, v, radius)
            for slot, index in enumerate(order):
                row = rows[index]
                o = self._o_rob + len(ROBOT) * slot
                dth = row[2] - theta
                z[o:o + 7] = (own[slot][0], own[slot][1], math.cos(dth), math.sin(dth), row[3],
                              row[4], d_rob[index] - row[4] - radius)
                z[o + 11] = 1.0
                conflict = decide_order(ego, tuple(row), spec.v_floor, spec.skip_queues)
                if conflict is None:
                    continue
                seen.add(index)
                first = mem.roles.setdefault(index, conflict.ego_first)
                if first != conflict.ego_first:
                    conflict = dataclasses.replace(conflict, ego_first=first)
                lt = liveness_terms(conflict, v, spec.v_floor)
                live.append(lt)
                slots.append(slot)
                z[o + 7:o + 11] = (1.0, lt.delta, min(conflict.t_ego, spec.time_cap),
                                   min(conflict.t_other, spec.time_cap))
        if len(mem.roles) != len(seen):
            for index in [i for i in mem.roles if i not in seen]:
                del mem.roles[index]
        return chosen, live, slots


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
