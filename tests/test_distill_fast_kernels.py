"""The compiled mirrors of :mod:`distill.fast.kernels` against their reference functions over
random inputs: the conflict order, the features and QP terms, each shield stage's QP, the exact
QP solver and the whole shield."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from distill.fast.cache import refresh
from distill.fast.kernels import (
    decide_order,
    robot_shield,
    solve_exact,
    stage_qp,
    update_book,
)
from distill.fast.runtime import FastLiveNetController, stage_table
from distill.features import FeatureExtractor
from distill.runtime import LiveNetController, LiveNetParams
from mpc_smg.control.controllers.base import Observation
from mpc_smg.control.safety import FEASIBILITY_TOL, StepQp
from mpc_smg.control.safety import solve_exact as reference_solve_exact
from mpc_smg.model.liveness import (
    PARALLEL_TOLERANCE,
    QUEUE_COS,
    TIE_TOLERANCE,
    V_FLOOR,
    RoleBook,
    in_the_way,
    queue_pairs,
    queued_ahead,
)
from mpc_smg.model.liveness import decide_order as reference_decide_order
from mpc_smg.scenarios import get_scenario
from mpc_smg.sim import robot_setups


def test_update_book_agrees() -> None:
    """The role book over random decisions for 2 to 7 robots and 30 steps (rows with ties in
    their first fields, so the new pairs' order falls to later fields and to the labels): the
    same kept orders as :class:`mpc_smg.model.liveness.RoleBook` at every step, many of them
    other than the step's own decision (kept from before, implied by a chain, or forced by a
    queue: :func:`mpc_smg.model.liveness.queue_pairs`)."""
    rng = np.random.default_rng(7)
    differ = forced = 0
    for trial in range(200):
        n = int(rng.integers(2, 8))
        rows = rng.integers(0, 3, size=(n, 5)).astype(float)
        while len({tuple(r) for r in rows.tolist()}) < n:  # two robots in one place: none
            rows = rng.integers(0, 3, size=(n, 5)).astype(float)
        ref, book = RoleBook(), np.full((n, n), -1, dtype=np.int8)
        labelled = {i: tuple(r) for i, r in enumerate(rows.tolist())}
        for _ in range(30):
            now = np.full((n, n), -1, dtype=np.int8)
            for i in range(n):
                for j in range(i + 1, n):
                    if rng.random() < 0.6:
                        now[i, j] = int(rng.random() < 0.5)
            ref.update(labelled, lambda a, b, now=now: None if now[a, b] < 0 else bool(now[a, b]))
            update_book(rows, n, now, book, QUEUE_COS)
            want = {(i, j): int(f) for (i, j), f in ref.first.items()}
            got = {(i, j): int(book[i, j]) for i in range(n) for j in range(i + 1, n)
                   if book[i, j] >= 0}
            assert got == want, trial
            differ += sum(want[ij] != now[ij] for ij in want)
        behind = queue_pairs([tuple(r) for r in rows.tolist()])
        forced += sum(behind[i][j] for i in range(n) for j in range(n))
    assert differ > 100 and forced > 50, (differ, forced)

def test_decide_order_agrees() -> None:
    """The pair's order and times, with the queue floors of up to three more robots, some of
    them queued ahead of one of the pair (near its heading, in front of it), and pairs where
    one robot is queued behind the other (it never goes first)."""
    rng = np.random.default_rng(0)
    found = floored = queued = 0
    for case in range(3000):
        ego = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi),
                        rng.choice([0.0, rng.uniform(0, 0.3)]), 0.1])
        other = np.array([*rng.uniform(-1, 1, 2), rng.uniform(-math.pi, math.pi),
                          rng.choice([0.0, ego[3], rng.uniform(0, 0.3)]), 0.1])
        if case % 7 == 0:
            other[0] = ego[0]  # ties in x: the order falls to y, theta, ...
        if case % 5 == 1:  # the other queued behind the ego, in its lane
            back = rng.uniform(0.25, 0.8)
            other[:3] = [ego[0] - back * math.cos(ego[2]), ego[1] - back * math.sin(ego[2]),
                         ego[2] + rng.normal(0.0, 0.4)]
        extra = []
        for _ in range(int(rng.integers(0, 4))):
            base = ego if rng.random() < 0.5 else other
            ahead = rng.uniform(0.25, 0.8)
            th = base[2] + rng.normal(0.0, 0.4)
            extra.append([base[0] + ahead * math.cos(base[2]), base[1] + ahead * math.sin(base[2]),
                          th, rng.choice([0.0, rng.uniform(0, 0.3)]), 0.1])
        rows = np.array([ego, other, *extra]).reshape(-1, 5)
        seen = [tuple(r) for r in rows.tolist()]
        want = reference_decide_order(ego, other, V_FLOOR, seen)
        got = decide_order(rows, len(rows), 0, 1, V_FLOOR, PARALLEL_TOLERANCE, TIE_TOLERANCE,
                           QUEUE_COS)
        assert got[0] == (want is not None), f"case {case}"
        if want is not None:
            found += 1
            queued += (tuple(ego) in queued_ahead(tuple(other), sorted(seen))
                       and in_the_way(tuple(other), tuple(ego)))  # the rule decides
            plain = reference_decide_order(ego, other, V_FLOOR)
            floored += plain.t_other != want.t_other
            assert got[4] == want.ego_first, case  # floats to rounding (LLVM may fuse a*b+c)
            times = (want.d_ego, want.t_ego, want.t_other)
            assert got[1:4] == pytest.approx(times, rel=1e-12), case
    assert found > 300 and floored > 30 and queued > 20, (found, floored, queued)
    # platoon #31 of seed 0 (tests/test_liveness.py): robot 5, queued behind robot 4, "arrives"
    # first by the times; the robot ahead goes first
    platoon = np.array([[0.0054, 0.3115, 4.6444, 0.2998], [0.0496, 1.1811, 4.7168, 0.2383],
                        [-0.0433, 1.5537, 4.6693, 0.2417], [0.464, -0.0139, 9.2052, 0.2262],
                        [0.829, 0.0517, 9.4906, 0.2276], [1.343, -0.0707, 9.4233, 0.2999]])
    platoon = np.column_stack([platoon, np.full(6, 0.1)])
    args = (V_FLOOR, PARALLEL_TOLERANCE, TIE_TOLERANCE, QUEUE_COS)
    assert decide_order(platoon, 6, 4, 5, *args)[4] and not decide_order(platoon, 6, 5, 4, *args)[4]


def _random_qp(rng: np.random.Generator) -> StepQp:
    m = int(rng.integers(0, 9))
    G = rng.normal(size=(m, 2)) * rng.choice([1.0, 100.0], size=(m, 1))
    h = rng.normal(size=m) * rng.choice([0.1, 1.0, 1e4])
    if m and rng.random() < 0.1:
        G[0] = 0.0  # a row with no gradient
    lb = np.array([-0.5, rng.uniform(-0.2, 0.0)])
    ub = np.array([0.5, rng.uniform(lb[1], 0.2)])
    u = np.clip(rng.normal(size=2) * 0.5, lb, ub)
    return StepQp(u, G, h, lb, ub)


def test_solve_exact_agrees() -> None:
    rng = np.random.default_rng(1)
    A, r, out = np.zeros((20, 2)), np.zeros(20), np.zeros(2)
    verdicts = {True: 0, False: 0}
    for case in range(4000):
        qp = _random_qp(rng)
        want = reference_solve_exact(qp)
        box = np.array([*qp.lb, *qp.ub])
        ok = solve_exact(qp.u_ref, qp.G, qp.h, len(qp.h), box, FEASIBILITY_TOL, A, r, out)
        assert ok == (want is not None), f"case {case}"
        verdicts[ok] += 1
        if ok:
            np.testing.assert_allclose(out, want, rtol=0, atol=1e-12, err_msg=f"case {case}")
    assert min(verdicts.values()) > 200, verdicts


def _random_observation(rng: np.random.Generator, setup, n_others: int,
                        around: np.ndarray) -> Observation:
    state = np.array([*(around + rng.uniform(-0.4, 0.4, 2)), rng.uniform(-math.pi, math.pi),
                      rng.uniform(0.0, setup.limits.v_max)])
    others = np.array([[*(state[:2] + rng.uniform(-0.7, 0.7, 2)),
                        rng.uniform(-math.pi, math.pi),
                        rng.choice([0.0, rng.uniform(0.0, 0.3)]), 0.1]
                       for _ in range(n_others)]).reshape(-1, 5)
    return Observation(state, others)


@pytest.mark.parametrize("name", ["doorway", "intersection-4"])
def test_features_terms_and_shield_agree(name: str) -> None:
    """Random observations along each robot's preferred path (so that the path progress, the
    kept roles and the conflicts all move), through the reference extractor and stages and
    the compiled ones, step after step."""
    scen = get_scenario(name)
    rng = np.random.default_rng(len(name))
    setups = robot_setups(scen)
    ref = LiveNetController(LiveNetParams(qp_solver="exact"))
    fast = FastLiveNetController()
    stages = stage_table(fast.policy)
    checked = {"liveness": 0, "fallback": 0}
    for setup in setups:
        ref.reset(setup)
        fast.reset(setup)
        ext = ref.extractor
        assert isinstance(ext, FeatureExtractor)
        path = setup.preferred_path
        u_prev = np.zeros(2)
        for step in range(60):
            around = path[min(step * len(path) // 60, len(path) - 1)]
            obs = _random_observation(rng, setup, scen.n_agents - 1, around)
            z, terms = ext(obs, u_prev)
            b = fast.buf
            counts = fast_features(fast, obs, u_prev)
            where = f"{name} robot at {setup.goal} step {step}"
            np.testing.assert_allclose(b.z, z, rtol=1e-12, atol=1e-12, err_msg=where)
            n_ob = counts[0] + counts[1]
            ob = terms.obstacle
            np.testing.assert_allclose(
                b.ob[:n_ob], np.column_stack([ob.b, ob.lf, ob.lf2, ob.lglf]), rtol=1e-12,
                atol=1e-12, err_msg=where)
            assert counts[2] == len(terms.liveness), where
            for j, lt in enumerate(terms.liveness):
                assert b.lv[j].tolist() == pytest.approx([lt.b, lt.lg[1], lt.delta]), where
            np.testing.assert_allclose(b.box, [*terms.bounds[0], *terms.bounds[1]],
                                       rtol=1e-12, atol=1e-12, err_msg=where)
            checked["liveness"] += bool(terms.liveness)
            u_ref, p = ref.policy.outputs(z)
            u_ref = u_ref + rng.normal(size=2) * 0.3  # reach the later stages too
            G, h, sbox, uc = np.zeros((20, 2)), np.zeros(20), np.zeros(4), np.zeros(2)
            for k, stage in enumerate(ref.policy.stages):
                want = ref.policy.stage_qp(stage, u_ref, p, terms)
                m = stage_qp(stages[k, 0], stages[k, 1], u_ref, p, b.ob, n_ob, b.lv, counts[2],
                             b.box, fast.prm, G, h, sbox, uc)
                np.testing.assert_allclose(G[:m], want.G, rtol=1e-12, atol=1e-12, err_msg=where)
                np.testing.assert_allclose(h[:m], want.h, rtol=1e-12, atol=1e-9, err_msg=where)
                np.testing.assert_allclose(sbox, [*want.lb, *want.ub], rtol=0, atol=1e-12,
                                           err_msg=where)
                np.testing.assert_allclose(uc, want.u_ref, rtol=0, atol=1e-12, err_msg=where)
            roles = dict(ext.memory.roles)
            out = ref.policy.shield(u_ref, p, terms,
                                    lambda u, o=obs, d=roles: ref.invariant.holds_after(
                                        o.state, u, o.others, d))
            stage, solves = robot_shield(
                obs.state, obs.others, len(obs.others), b.roles, u_ref, p, b.ob, n_ob, b.lv,
                counts[2], b.box, stages, fast.cap, fast.prm, b.u)
            code = fast.policy.stages[stage].code if stage >= 0 else 8
            assert (int(code), solves) == (int(out.fallback), out.qp_solves), where
            np.testing.assert_allclose(b.u, out.u, rtol=0, atol=1e-12, err_msg=where)
            checked["fallback"] += int(code) > 0
            u_prev = out.u
    assert checked["liveness"] > 10 and checked["fallback"] > 10, checked


def fast_features(fast: FastLiveNetController, obs: Observation, u_prev: np.ndarray
                  ) -> tuple[int, int, int]:
    from distill.fast.kernels import robot_features

    b, path = fast.buf, fast.path
    return robot_features(obs.state, obs.others, len(obs.others), u_prev, fast.goal,
                          path.points, path.seg, path.seg_len, path.cum, path.length, fast.look,
                          fast.cap, fast.prm, b.mem, b.roles, b.book, b.z, b.ob, b.lv, b.box)


def test_the_disk_cache_follows_every_source(tmp_path) -> None:
    """numba sees only a kernel's own file: :func:`distill.fast.cache.refresh` flushes the
    cache when another source the kernels compile changes, once per change."""

    class FakeCache:
        cache_path = str(tmp_path / "cache")
        flushed = 0

        def flush(self) -> None:
            FakeCache.flushed += 1

    class Kernel:
        _cache = FakeCache()

    source = tmp_path / "mirror.py"
    source.write_text("X = 1\n")
    module = types.ModuleType("mirror")
    module.__file__ = str(source)
    refresh([Kernel], [module])
    refresh([Kernel], [module])
    assert FakeCache.flushed == 1
    source.write_text("X = 2\n")
    refresh([Kernel], [module])
    refresh([Kernel], [module])
    assert FakeCache.flushed == 2
