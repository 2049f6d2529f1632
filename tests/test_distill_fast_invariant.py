"""The compiled braking invariant (:mod:`distill.fast.invariant`) against its reference
(:mod:`mpc_smg.control.safety.invariant`), over random states on the built-in maps.

The invariant is the reference's to change: when a clause, a stage or a constant changes there,
these tests fail (naming the case) until :mod:`distill.fast.invariant` is ported. Every face is
compared: the free distance (ray cast, stopped robots, leaders), the box
(:meth:`BrakingInvariant.bounds`), the braking paths and the check face
(:meth:`BrakingInvariant.holds_after`, with random liveness ``roles``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from distill.fast import invariant as fast
from distill.fast.layout import CAP_COLUMNS, cap_array, merged_map, robot_params
from distill.features import FeatureSpec
from distill.qp_spec import QpSpec
from mpc_smg.control.safety import BrakingInvariant, SafetySpec, braking_paths_clear
from mpc_smg.control.safety.invariant import is_leader, leader_path
from mpc_smg.control.safety.tolerances import HARD_MARGIN
from mpc_smg.model.geometry import Capsules, point_distances, ray_free_distance
from mpc_smg.scenarios import get_scenario
from mpc_smg.sim import robot_setups

MAPS = ("doorway", "intersection", "doorway-3", "intersection-4")
CASES = 400


def _world(name: str, stopped_speed: float, seed: int):
    scen = get_scenario(name)
    setup = robot_setups(scen)[0]
    safety = SafetySpec(stopped_speed=stopped_speed)
    caps, cap = merged_map(setup.obstacles)
    ref = BrakingInvariant.from_spec(setup.radius, caps, setup.dt, setup.limits, safety)
    prm = robot_params(setup, FeatureSpec(), QpSpec(), safety)
    lo, hi = scen.capsules().start.min(0) - 0.3, scen.capsules().start.max(0) + 0.3
    return np.random.default_rng(seed), setup, ref, cap, prm, (lo, hi)


def _draw(rng: np.random.Generator, box: tuple[np.ndarray, np.ndarray], v_max: float,
          n_others: int) -> tuple[np.ndarray, np.ndarray]:
    """A state (at rest a quarter of the time: the rules for starting) and others: near each
    other (so that the clauses bite), some at rest exactly, some a few 1e-17 m/s above it
    (braking's end), headings anywhere, or half the time leaders (clause 3): ahead, heading
    within 50 degrees of the state's, converging on its line or not."""
    lo, hi = box
    state = np.array([*rng.uniform(lo, hi), rng.uniform(-math.pi, math.pi),
                      rng.choice([0.0, rng.uniform(0.0, v_max)], p=[0.25, 0.75])])
    c, s = math.cos(state[2]), math.sin(state[2])
    rows = []
    for _ in range(n_others):
        v = rng.choice([0.0, 3e-17, rng.uniform(0.0, v_max)])
        if rng.random() < 0.5:
            pos = state[:2] + rng.uniform(-0.8, 0.8, 2)
            theta = rng.uniform(-math.pi, math.pi)
        else:
            ahead, side = rng.uniform(0.0, 1.0), rng.uniform(-0.5, 0.5)
            pos = state[:2] + ahead * np.array([c, s]) + side * np.array([-s, c])
            theta = state[2] + rng.uniform(-0.9, 0.9)
        rows.append([*pos, theta, v, rng.uniform(0.1, 0.2)])
    return state, np.array(rows).reshape(-1, 5)


def _leads(state: np.ndarray, row: np.ndarray, follow_cos: float) -> bool:
    """Whether ``row`` is a moving robot ahead heading within ``arccos(follow_cos)``."""
    c, s = math.cos(state[2]), math.sin(state[2])
    return bool(row[3] > 0.0 and (row[0] - state[0]) * c + (row[1] - state[1]) * s > 0.0
                and math.cos(row[2] - state[2]) >= follow_cos)


@pytest.mark.parametrize("name", MAPS)
@pytest.mark.parametrize("stopped_speed", [0.0, 0.05])
def test_free_distance_and_box_agree(name: str, stopped_speed: float) -> None:
    rng, setup, ref, cap, prm, box = _world(name, stopped_speed, seed=len(name))
    extra, out = np.zeros((8, CAP_COLUMNS)), np.zeros(4)
    finite = led = 0
    for case in range(CASES):
        state, others = _draw(rng, box, setup.limits.v_max, int(rng.integers(0, 4)))
        steps = int(rng.integers(0, 20))
        want = ref.free_distance(state, others, steps)
        got = fast.free_distance_ahead(state[0], state[1], state[2], steps, cap, others,
                                       len(others), prm, extra)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12), f"case {case}: free distance"
        finite += math.isfinite(want) and want > 0.0
        leaders = [row for row in others if _leads(state, row, ref.follow_cos)]
        led += bool(leaders) and want < ref.free_distance(state, np.array(
            [row for row in others if not _leads(state, row, ref.follow_cos)]).reshape(-1, 5),
            steps)
        goal_cap = rng.choice([math.inf, rng.uniform(0.0, 1.0)])
        lb, ub = ref.bounds(state, others, goal_cap)
        fast.bounds(state, others, len(others), goal_cap, cap, prm, extra, out)
        np.testing.assert_allclose(out, [*lb, *ub], rtol=1e-12, atol=1e-12,
                                   err_msg=f"case {case}: box")
    assert finite > CASES // 10  # a free distance that is neither 0 nor inf
    assert led > CASES // 40  # a leader's path decides it


def _touched(origin: np.ndarray, radius: float, start: np.ndarray, end: np.ndarray,
             radii: np.ndarray, n: int) -> bool:
    """Whether the disc at ``origin`` touches one of the first ``n`` capsules already."""
    return n > 0 and bool(np.any(point_distances(origin, Capsules(start, end, radii))[:n]
                                 <= radius))


def test_ray_cast_agrees_with_extra_capsules() -> None:
    """Extra obstacles (clause 2's stopped robots as discs, clause 3's leader paths as
    capsules), given to the reference as rows ``(sx, sy, ex, ey, r)`` and to the mirror in
    the map's layout."""
    rng, _, ref, cap, _, box = _world("intersection", 0.0, seed=3)
    left = 0
    for case in range(CASES):
        origin = rng.uniform(*box)
        angle = rng.uniform(-math.pi, math.pi)
        start = origin + rng.uniform(-1, 1, (3, 2))
        end = np.where(rng.random((3, 1)) < 0.3, start, start + rng.uniform(-1, 1, (3, 2)))
        radius = rng.uniform(0, 0.3, 3)
        n = int(rng.integers(0, 4))
        if case % 2 and n:  # touching the first extra capsule's start disc, up to 8 cm deep
            out = rng.uniform(-math.pi, math.pi)
            start[0] = origin - (radius[0] + 0.1 - rng.uniform(0.0, 0.08)) * np.array(
                [math.cos(out), math.sin(out)])
            end[0] = start[0]
        leave_within = (0.0, 0.05, math.inf)[case // 2 % 3]  # none, some, any touched one left
        want = ray_free_distance(origin, np.array([math.cos(angle), math.sin(angle)]), 0.1,
                                 ref.caps, np.column_stack([start, end, radius])[:n],
                                 leave_within)
        got = fast.ray_free_distance(origin[0], origin[1], math.cos(angle), math.sin(angle),
                                     0.1, cap, cap_array(Capsules(start, end, radius)), n,
                                     leave_within)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12), f"case {case}"
        left += 0.0 < want < math.inf and leave_within > 0.0 and _touched(origin, 0.1, start,
                                                                            end, radius, n)
    assert left > 10, "rays that leave a capsule they touch (and hit another) were compared"


def _check_both(rng: np.random.Generator, state: np.ndarray, others: np.ndarray,
                ref: BrakingInvariant, cap: np.ndarray, prm: np.ndarray, extra: np.ndarray,
                case: int) -> tuple[bool, np.ndarray, np.ndarray, dict[int, bool]]:
    """``holds_after`` of a random control and random liveness roles (none, goes first,
    yields), reference against mirror; returns the verdict, the control and the roles (as an
    array and as the reference's mapping)."""
    lim = ref.limits
    u = np.array([rng.uniform(-lim.omega_max, lim.omega_max), rng.uniform(-lim.a_max, lim.a_max)])
    roles = rng.choice([-1, 0, 1], len(others), p=[0.4, 0.3, 0.3]).astype(np.int8)
    mapping = {j: bool(r == 1) for j, r in enumerate(roles.tolist()) if r >= 0}
    want = ref.holds_after(state, u, others, mapping)
    got = fast.holds_after(state, u[0], u[1], others, len(others), roles, cap, prm, extra)
    assert got == want, f"case {case}: holds_after {got} != reference {want}"
    return want, u, roles, mapping


@pytest.mark.parametrize("name", MAPS)
@pytest.mark.parametrize("stopped_speed", [0.0, 0.05])
def test_check_face_agrees(name: str, stopped_speed: float) -> None:
    """``holds_after`` and ``braking_paths_clear`` for random controls and random liveness
    roles (none, goes first, yields); both verdicts must occur, or the comparison says little."""
    rng, setup, ref, cap, prm, box = _world(name, stopped_speed, seed=7 + len(name))
    lim = setup.limits
    extra = np.zeros((8, CAP_COLUMNS))
    verdicts = {True: 0, False: 0}
    for case in range(CASES):
        state, others = _draw(rng, box, lim.v_max, int(rng.integers(0, 4)))
        want, u, roles, mapping = _check_both(rng, state, others, ref, cap, prm, extra, case)
        paths = braking_paths_clear(state, u, ref.reach, others, ref.dt, lim, stopped_speed,
                                    mapping)
        assert fast.braking_paths_clear(*state, *u, others, len(others), roles, prm) == paths, (
            f"case {case}: braking paths")
        verdicts[want] += 1
    assert min(verdicts.values()) > CASES // 20, verdicts


@pytest.mark.parametrize("name", ["doorway", "intersection-4"])
def test_check_face_agrees_on_the_margins_edge(name: str) -> None:
    """Pairs on, within and beyond the edge of each other's hard margin (where robots stop):
    the rule that lets a robot leave a capsule it touches by at most the margin, in both."""
    rng, setup, ref, cap, prm, box = _world(name, 0.05, seed=11)
    lim = setup.limits
    extra = np.zeros((8, CAP_COLUMNS))
    verdicts = {True: 0, False: 0}
    for case in range(CASES):
        state, others = _draw(rng, box, lim.v_max, int(rng.integers(1, 4)))
        state[3] = rng.choice([0.0, rng.uniform(0.0, 0.05)])
        out = rng.uniform(-math.pi, math.pi)
        inside = rng.choice([0.0, 1e-10, HARD_MARGIN / 2, HARD_MARGIN, 1.5 * HARD_MARGIN])
        reach = setup.radius + others[0, 4] + HARD_MARGIN - inside
        others[0, :2] = state[:2] + reach * np.array([math.cos(out), math.sin(out)])
        others[0, 3] = rng.choice([0.0, rng.uniform(0.0, 0.05)])
        verdicts[_check_both(rng, state, others, ref, cap, prm, extra, case)[0]] += 1
    assert min(verdicts.values()) > CASES // 20, verdicts


def test_leader_path_and_test_agree() -> None:
    """The compiled clause-3 pieces against the reference's, over random leaders."""
    rng, setup, ref, _, prm, _ = _world("doorway", 0.05, seed=3)
    for case in range(CASES):
        x, y, dx, dy = rng.uniform(-2.0, 2.0, 4)
        th, heading = rng.uniform(-math.pi, math.pi, 2)
        v, steps = rng.uniform(0.0, setup.limits.v_max), int(rng.integers(0, 40))
        want = leader_path(x, y, th, v, steps, setup.dt, setup.limits)
        np.testing.assert_allclose(fast.leader_path(x, y, th, v, steps, prm), want,
                                   rtol=1e-12, atol=1e-12, err_msg=f"case {case}: path")
        c, s = math.cos(heading), math.sin(heading)
        assert (fast.is_leader(dx, dy, c, s, th, ref.follow_cos)
                == is_leader(dx, dy, c, s, th, ref.follow_cos)), f"case {case}: test"


@pytest.mark.parametrize("name", ["doorway", "intersection-4"])
def test_starts_of_two_robots_at_rest_agree(name: str) -> None:
    """Clause 4 of a robot that starts from rest beside another at rest, a few millimetres
    apart: the other is sampled staying, or starting only where its own clause 2 lets it
    (``_starts_past``). The random draws above seldom bring two robots this close."""
    rng, setup, ref, _, prm, box = _world(name, 0.0, seed=11)
    lim = setup.limits
    verdicts = set()
    for case in range(CASES):
        state = np.array([*rng.uniform(*box), rng.uniform(-math.pi, math.pi), 0.0])
        bearing = rng.uniform(-math.pi, math.pi)
        r_j = rng.uniform(0.1, 0.15)
        gap = rng.uniform(0.0, 0.012) + ref.reach + r_j
        others = np.array([[state[0] + gap * math.cos(bearing),
                            state[1] + gap * math.sin(bearing),
                            bearing + math.pi + rng.uniform(-0.6, 0.6),
                            rng.choice([0.0, 3e-17]), r_j]])
        u = np.array([rng.uniform(-lim.omega_max, lim.omega_max), lim.a_max])
        want = braking_paths_clear(state, u, ref.reach, others, ref.dt, lim, 0.0)
        got = fast.braking_paths_clear(*state, *u, others, 1, np.array([-1.0]), prm)
        assert got == want, f"case {case}"
        verdicts.add(want)
    assert verdicts == {True, False}


@pytest.mark.parametrize("name", ["doorway", "intersection-4"])
def test_a_robot_ahead_of_one_that_cannot_stop_behind_it_agrees(name: str) -> None:
    """Clause 4 against a robot behind that would meet this one even if both braked (beyond
    the premise, as under an observation spread): only controls that bring this robot nearer
    to its braking than braking would are refused. Random followers close behind and fast,
    heading at or across this robot; the draws above seldom make such pairs."""
    rng, setup, ref, _, prm, box = _world(name, 0.0, seed=13)
    lim, dt = setup.limits, setup.dt
    verdicts, beyond = set(), 0
    for case in range(CASES):
        state = np.array([*rng.uniform(*box), rng.uniform(-math.pi, math.pi),
                          rng.uniform(0.0, lim.v_max)])
        back = state[2] + math.pi + rng.uniform(-0.8, 0.8)
        gap = ref.reach + 0.15 + rng.uniform(0.0, 0.3)
        row = np.array([[state[0] + gap * math.cos(back), state[1] + gap * math.sin(back),
                         back + math.pi + rng.uniform(-0.5, 0.5), rng.uniform(0.05, lim.v_max),
                         0.15]])
        u = np.array([rng.uniform(-lim.omega_max, lim.omega_max),
                      rng.uniform(-lim.a_max, lim.a_max)])
        want = braking_paths_clear(state, u, ref.reach, row, dt, lim, 0.0)
        got = fast.braking_paths_clear(*state, *u, row, 1, np.array([-1.0]), prm)
        assert got == want, f"case {case}"
        verdicts.add(want)
        beyond += _both_braking_meet(state, row[0], ref.reach + 0.15, dt, lim.a_max)
    assert verdicts == {True, False}
    assert beyond > CASES // 10, beyond


def _both_braking_meet(state: np.ndarray, row: np.ndarray, reach: float, dt: float,
                       a_max: float) -> bool:
    """Whether the two robots, both braking along their headings from now, come within
    ``reach`` at the start of some step (a coarse test, for counting)."""
    p, q = state[:2].copy(), row[:2].copy()
    v, w = float(state[3]), float(row[3])
    hp = np.array([math.cos(state[2]), math.sin(state[2])])
    hq = np.array([math.cos(row[2]), math.sin(row[2])])
    while v > 0.0 or w > 0.0:
        p, q = p + v * dt * hp, q + w * dt * hq
        v, w = max(v - a_max * dt, 0.0), max(w - a_max * dt, 0.0)
        if np.linalg.norm(p - q) < reach:
            return True
    return False
