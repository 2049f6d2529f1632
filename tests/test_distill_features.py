"""The per-step FeatureExtractor (plain-float arithmetic) against a plain reference.

The reference below is written from the vectorised primitives (capsule distances and closest
points for every capsule at once, the conflict order, liveness and barrier terms) in the order
the feature table documents, with the same role memory as the expert; the box is the braking
invariant's (production code, tested on its own in ``test_safety_invariant.py``) with the goal
cap. The extractor must give the same ``z`` and QP terms to 1e-12 on random observations: scenes
with no, few and more robots than slots, stopped robots.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from distill.features import (
    CAPSULE,
    GOAL,
    GOAL_CAP_REACH,
    OWN,
    ROBOT,
    FeatureExtractor,
    FeatureSpec,
    StepTerms,
    free_distance_to_goal,
)
from mpc_smg.control.controllers.base import Observation, RobotSetup
from mpc_smg.control.safety import BrakingInvariant, SafetySpec
from mpc_smg.model.barriers import obstacle_barrier_terms
from mpc_smg.model.geometry import (
    Capsules,
    closest_points,
    merge_circle_chains,
    point_distances,
    segment_contacts,
)
from mpc_smg.model.liveness import LivenessTerms, RoleBook, decide_order, liveness_terms
from mpc_smg.model.paths import Polyline
from mpc_smg.scenarios import get_scenario
from mpc_smg.sim import robot_setups

TOL = 1e-12


class _Reference:
    """Features and terms of one robot, step by step, from the shared primitives."""

    def __init__(self, spec: FeatureSpec, setup: RobotSetup) -> None:
        self.spec, self.setup = spec, setup
        self.caps = merge_circle_chains(setup.obstacles)
        self.path = np.asarray(setup.preferred_path, float)
        self.length = float(np.sum(np.linalg.norm(np.diff(self.path, axis=0), axis=1)))
        self.progress = 0.0
        self.book = RoleBook()
        self.roles: dict[int, bool] = {}

    def __call__(self, obs: Observation, u_prev: np.ndarray) -> tuple[np.ndarray, StepTerms]:
        spec, setup = self.spec, self.setup
        state = np.asarray(obs.state, float)
        p, theta, v = state[:2], float(state[2]), float(state[3])
        rot = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
        line = Polyline(self.path)
        s_now, _ = line.project(p, max(0.0, self.progress - 0.05))
        self.progress = max(self.progress, s_now)
        ahead = line.points(s_now + np.array(spec.path_lookahead))
        z = [v, u_prev[0], u_prev[1], *(rot @ (setup.goal - p)), max(self.length - s_now, 0.0),
             *((ahead - p) @ rot.T).ravel()]
        K = min(spec.n_capsules, len(self.caps))
        dist = point_distances(p, self.caps)
        order = np.argsort(dist, kind="stable")[:K]
        closest = closest_points(p, self.caps)[order]
        for k in range(spec.n_capsules):
            z += ([*(rot @ (closest[k] - p)), dist[order[k]] - setup.radius, 1.0] if k < K
                  else [0.0] * len(CAPSULE))
        others = np.asarray(obs.others, float).reshape(-1, 5)
        d_rob = np.linalg.norm(others[:, :2] - p, axis=1)
        order_r = np.argsort(d_rob, kind="stable")[: spec.n_robots]
        chosen = others[order_r]
        ego = np.append(state, setup.radius)
        observed = [tuple(ego.tolist()), *map(tuple, others.tolist())]
        # the order of every observed pair, kept and never cyclic; the slots read their own
        self.book.update(dict(enumerate(observed)), lambda a, b: getattr(
            decide_order(observed[a], observed[b], spec.v_floor, observed), "ego_first", None))
        live: list[LivenessTerms] = []
        slots: list[int] = []
        self.roles = {}
        for slot, index in enumerate(order_r.tolist()):
            row = chosen[slot]
            entry = [*(rot @ (row[:2] - p)), math.cos(row[2] - theta), math.sin(row[2] - theta),
                     row[3], row[4], d_rob[index] - row[4] - setup.radius, 0.0, 0.0, 0.0, 0.0,
                     1.0]
            conflict = decide_order(ego, row, spec.v_floor, observed)
            if conflict is not None:
                first = self.roles[index] = self.book.goes_first(0, index + 1)
                conflict = dataclasses.replace(conflict, ego_first=first)
                lt = liveness_terms(conflict, v, spec.v_floor)
                live.append(lt)
                slots.append(slot)
                entry[7:11] = [1.0, lt.delta, min(conflict.t_ego, spec.time_cap),
                               min(conflict.t_other, spec.time_cap)]
            z += entry
        z += [0.0] * (len(ROBOT) * (spec.n_robots - len(order_r)))
        caps = self.caps.subset(order) if K else Capsules.empty()
        terms = obstacle_barrier_terms(state, setup.radius, caps, chosen)
        goal = free_distance_to_goal(state, setup.goal,
                                     GOAL_CAP_REACH * setup.goal_tolerance.position)
        bounds = _invariant(setup).bounds(state, others, goal)
        return np.array(z), StepTerms(terms, K, live, slots, bounds)


def _invariant(setup: RobotSetup) -> BrakingInvariant:
    return BrakingInvariant.from_spec(setup.radius, merge_circle_chains(setup.obstacles),
                                      setup.dt, setup.limits, SafetySpec())


def _observations(setup: RobotSetup, rng: np.random.Generator, n: int) -> list[Observation]:
    """Random states near the robot's path, 0-5 others around it (a third of them stopped)."""
    out = []
    for _ in range(n):
        s = rng.uniform(0.0, 1.0)
        base = setup.preferred_path[0] * (1 - s) + setup.preferred_path[-1] * s
        state = np.array([*(base + rng.normal(0.0, 0.2, 2)), rng.uniform(-math.pi, math.pi),
                          rng.uniform(0.0, 0.5)])
        k = int(rng.integers(0, 6))
        others = np.column_stack([state[:2] + rng.normal(0.0, 0.6, (k, 2)),
                                  rng.uniform(-math.pi, math.pi, k),
                                  np.where(rng.random(k) < 0.3, 0.0, rng.uniform(0.0, 0.5, k)),
                                  np.full(k, 0.1)])
        out.append(Observation(state, others.reshape(-1, 5)))
    return out


def _assert_same(a: StepTerms, b: StepTerms) -> None:
    for name in ("b", "lf", "lf2", "lglf"):
        np.testing.assert_allclose(getattr(a.obstacle, name), getattr(b.obstacle, name),
                                   rtol=TOL, atol=TOL)
    assert (a.n_caps, a.live_slots) == (b.n_caps, b.live_slots)
    for x, y in zip(a.liveness, b.liveness, strict=True):
        assert x.delta == y.delta
        np.testing.assert_allclose([x.b, x.lf, *x.lg], [y.b, y.lf, *y.lg], rtol=TOL, atol=TOL)
    for x, y in zip(a.bounds, b.bounds, strict=True):
        np.testing.assert_allclose(x, y, rtol=TOL, atol=TOL)


@pytest.mark.parametrize("name", ["doorway-3", "intersection-4"])
def test_extractor_matches_the_plain_reference(name: str) -> None:
    spec = FeatureSpec()
    rng = np.random.default_rng(len(name))
    n_live = 0
    for setup in robot_setups(get_scenario(name))[:2]:
        fast, ref = FeatureExtractor(spec, setup, _invariant(setup)), _Reference(spec, setup)
        for obs in _observations(setup, rng, 120):
            u_prev = rng.normal(0.0, 0.3, 2)
            z, terms = fast(obs, u_prev)
            z_ref, terms_ref = ref(obs, u_prev)
            np.testing.assert_allclose(z, z_ref, rtol=TOL, atol=TOL)
            _assert_same(terms, terms_ref)
            n_live += len(terms.liveness)
        assert fast.memory.roles == ref.roles
    assert len(z_ref) == spec.size == len(OWN) + len(GOAL) + 6 + 4 * 4 + 12 * 3
    assert n_live > 20  # the liveness paths were exercised


def test_segment_contacts_are_closest_points() -> None:
    """The per-capsule scalar closest points are :func:`closest_points` (one formula,
    :func:`mpc_smg.model.geometry.segment_parameter`, in floats and numpy), to round-off."""
    rng = np.random.default_rng(3)
    start = rng.normal(size=(6, 2))
    end = np.where(rng.random((6, 1)) < 0.3, start, start + rng.normal(size=(6, 2)))
    caps = Capsules(start, end, rng.uniform(0.0, 0.2, 6))
    for p in rng.normal(size=(200, 2)):
        want = closest_points(p, caps)
        got = np.array([(cx, cy) for _, cx, cy in segment_contacts(p[0], p[1], caps.segments)])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
