"""Liveness geometry and barrier: conflict point, who goes first, the guards, and the Lie
derivatives checked against CasADi."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from mpc_smg.model.liveness import (
    PARALLEL_TOLERANCE,
    RoleBook,
    ahead_of,
    arrival_floor,
    decide_order,
    in_the_way,
    kept_conflicts,
    liveness_terms,
    liveness_value,
    queue_leader,
    queue_pairs,
    queued_ahead,
    ray_conflict,
)

V_FLOOR = 0.05


def row(x, y, theta, v, r=0.1):
    return np.array([x, y, theta, v, r], dtype=float)


def test_conflict_point_of_crossing_rays():
    ego = row(-1.0, 0.0, 0.0, 0.3)
    other = row(0.0, -1.0, np.pi / 2, 0.2)
    c = decide_order(ego, other, V_FLOOR)
    assert c is not None
    # critical points sit 0.1 m towards each other along the line between the centres
    e = np.array([1.0, -1.0]) / np.sqrt(2)
    crit_ego = ego[:2] + 0.1 * e
    crit_other = other[:2] - 0.1 * e
    assert c.point == pytest.approx([crit_other[0], crit_ego[1]])
    assert c.d_ego == pytest.approx(c.point[0] - crit_ego[0])
    assert c.t_ego == pytest.approx(c.d_ego / 0.3)  # t = d / v (the paper prints v / d)
    assert c.t_other == pytest.approx(c.d_other / 0.2)
    assert c.ego_first


def test_rays_that_diverge_or_are_parallel_have_no_conflict():
    ego = row(0.0, 0.0, 0.0, 0.3)
    assert decide_order(ego, row(1.0, 1.0, np.pi / 2, 0.3), V_FLOOR) is None  # behind
    assert decide_order(ego, row(0.0, 1.0, 0.0, 0.3), V_FLOOR) is None  # parallel
    assert decide_order(ego, row(2.0, 0.0, np.pi, 0.3), V_FLOOR) is None  # anti-parallel
    almost = row(0.0, 1.0, PARALLEL_TOLERANCE / 2, 0.3)
    assert not ray_conflict(ego, almost)


def test_both_robots_reach_complementary_decisions():
    rng = np.random.default_rng(3)
    decided = 0
    for _ in range(500):
        a = row(*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.3))
        b = row(*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.3))
        ca_, cb = decide_order(a, b, V_FLOOR), decide_order(b, a, V_FLOOR)
        assert (ca_ is None) == (cb is None)
        if ca_ is not None and cb is not None:
            decided += 1
            assert ca_.ego_first != cb.ego_first
            assert ca_.t_ego == cb.t_other and ca_.d_ego == cb.d_other
    assert decided > 50


def test_an_exact_tie_goes_to_the_robot_with_the_larger_y():
    upper = row(-1.0, 0.5, -0.4, 0.3)
    lower = row(-1.0, -0.5, 0.4, 0.3)
    cu, cl = decide_order(upper, lower, V_FLOOR), decide_order(lower, upper, V_FLOOR)
    assert cu.t_ego == pytest.approx(cu.t_other)
    assert cu.ego_first and not cl.ego_first


def test_lie_derivatives_match_casadi():
    """b = delta (d_j / v_j - d_i / v_i) with d' = -v along the rays and v_i' = a."""
    d_i, d_j, v_i, v_j = (ca.SX.sym(n) for n in ("d_i", "d_j", "v_i", "v_j"))
    z = ca.vertcat(d_i, d_j, v_i, v_j)
    f = ca.vertcat(-v_i, -v_j, 0, 0)
    g = ca.vertcat(0, 0, 1, 0)
    rng = np.random.default_rng(0)
    for delta in (1.0, -1.0):
        b = delta * (d_j / v_j - d_i / v_i)
        fun = ca.Function("lie", [z], [ca.jacobian(b, z) @ f, ca.jacobian(b, z) @ g])
        for _ in range(200):
            vals = [rng.uniform(0.05, 2.0), rng.uniform(0.05, 2.0), rng.uniform(0.06, 0.3),
                    rng.uniform(0.06, 0.3)]
            lf, lg = (float(x) for x in fun(vals))
            conflict = _conflict(vals, delta)
            terms = liveness_terms(conflict, vals[2], V_FLOOR)
            assert terms.lf == pytest.approx(lf, abs=1e-12)
            assert terms.lg[1] == pytest.approx(lg, rel=1e-12)
            assert terms.lg[0] == 0.0  # the heading is never pushed
            assert terms.b == pytest.approx(delta * (vals[1] / vals[3] - vals[0] / vals[2]))


def _conflict(vals, delta):
    from mpc_smg.model.liveness import Conflict

    return Conflict(point=np.zeros(2), d_ego=vals[0], d_other=vals[1], t_ego=vals[0] / vals[2],
                    t_other=vals[1] / vals[3], ego_first=delta > 0)


def test_singularity_guard_at_zero_speed():
    c = decide_order(row(-1.0, 0.0, 0.0, 0.0), row(0.0, -1.0, np.pi / 2, 0.0), V_FLOOR)
    assert c is not None and np.isfinite(c.t_ego) and np.isfinite(c.t_other)
    terms = liveness_terms(c, 0.0, V_FLOOR)
    assert np.all(np.isfinite(terms.lg)) and np.isfinite(terms.b)
    assert abs(terms.lg[1]) == pytest.approx(c.d_ego / V_FLOOR**2)


def test_liveness_value_is_small_head_on_and_pi_without_relative_motion():
    assert liveness_value(row(0, 0, 0, 0.3), row(1, 0, np.pi, 0.3)) == pytest.approx(0.0)
    assert liveness_value(row(0, 0, 0, 0.3), row(1, 0, 0, 0.3)) == pytest.approx(np.pi)


def test_crossings_and_the_doorway_pair_are_conflicts():
    crossing = (row(-1.0, 0.0, 0.0, 0.3), row(0.0, -1.0, np.pi / 2, 0.2))
    upper, lower = row(-1.0, 0.5, -0.24, 0.3), row(-1.0, -0.5, 0.24, 0.3)  # doorway start
    for a, b in (crossing, (upper, lower)):
        c = decide_order(a, b, V_FLOOR)
        assert c is not None and c.t_ego > 0.0


def test_a_queue_is_a_conflict_like_any_other_and_the_pair_agrees():
    """The one conflict rule: a follower in the leader's lane whose ray crosses the leader's
    ahead has a conflict; over random near-queues, the pair always agrees."""
    leader = row(0.005, 1.2, np.pi / 2 + 0.01, 0.05)
    follower = row(-0.005, 0.6, np.pi / 2 - 0.01, 0.28)
    cf, cl = decide_order(follower, leader, V_FLOOR), decide_order(leader, follower, V_FLOOR)
    assert cf is not None and cl is not None and cf.ego_first != cl.ego_first
    rng = np.random.default_rng(4)
    for _ in range(2000):
        a = row(*rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 0.3))
        heading = a[2] + rng.normal(0.0, 0.05)
        ahead = a[:2] + rng.uniform(0.2, 1.0) * np.array([np.cos(a[2]), np.sin(a[2])])
        b = row(*(ahead + rng.normal(0.0, 0.05, 2)), heading, rng.uniform(0, 0.3))
        ca_, cb = decide_order(a, b, V_FLOOR), decide_order(b, a, V_FLOOR)
        assert (ca_ is None) == (cb is None) == (not ray_conflict(a, b))
        if ca_ is not None and cb is not None:
            assert ca_.ego_first != cb.ego_first


def test_ahead_of_tells_a_robot_in_front_from_robots_side_by_side():
    """:func:`ahead_of` (which robots an expert keeps no rows for): a robot in front of the
    other's heading normal with the other behind its own; robots side by side are neither."""
    leader = row(0.005, 1.2, np.pi / 2 + 0.01, 0.05)
    follower = row(-0.005, 0.6, np.pi / 2 - 0.01, 0.28)
    assert ahead_of(leader, follower) and not ahead_of(follower, leader)
    upper, lower = row(-1.0, 0.5, -0.24, 0.3), row(-1.0, -0.5, 0.24, 0.3)
    assert not ahead_of(upper, lower) and not ahead_of(lower, upper)


def test_a_queued_robot_arrives_no_sooner_than_the_robot_it_follows():
    """intersection4's deadlock (sweep seed 0 #19, by hand): robot 3 drives at 0.2 m/s behind the
    stopped robot 2, so by its own speed it is due at the crossing before robot 0 (stopped on the
    other arm), and robot 0 yields to it while robot 2 yields to robot 0: a cycle. With every
    robot's queue floor the pair (0, 3) goes the other way, and both robots decide it alike."""
    r0 = (0.9, 0.0, math.pi, 0.0, 0.1)
    r2 = (0.0, 1.0, -math.pi / 2, 0.0, 0.1)
    r3 = (0.0, 1.55, -math.pi / 2, 0.2, 0.1)
    rows = [r0, r2, r3]
    assert queue_leader(r3, rows) == r2 and queue_leader(r2, rows) is None
    assert queue_leader(r0, rows) is None
    plain = decide_order(r0, r3, V_FLOOR)
    assert plain is not None and not plain.ego_first  # robot 0 yields to the queued robot 3
    assert not decide_order(r2, r0, V_FLOOR).ego_first  # robot 2 yields to robot 0: a cycle
    queued = decide_order(r0, r3, V_FLOOR, rows)
    seen_by_3 = decide_order(r3, r0, V_FLOOR, rows[::-1])
    assert queued.ego_first and not seen_by_3.ego_first
    assert queued.t_other >= arrival_floor(r3, tuple(queued.point), sorted(rows), V_FLOOR) > 0.0
    assert arrival_floor(r2, tuple(queued.point), sorted(rows), V_FLOOR) == 0.0


def test_a_robot_queued_behind_the_other_never_goes_first():
    """platoon sweep seed 0 #31 at 3.2 s, robots 4 and 5 of one arm (5 follows 4, 0.53 m
    behind). The floor compares robot 4's distance along its heading from its centre with the
    pair's times from the critical points (robot 4's lies behind its centre), so robot 5's
    floored time undercut robot 4's own and robot 5 went first; robot 4 then waited for the
    robot behind it, for good. With every robot seen, the robot ahead goes first, by both."""
    rows = [(0.0054, 0.3115, 4.6444, 0.2998, 0.1), (0.0496, 1.1811, 4.7168, 0.2383, 0.1),
            (-0.0433, 1.5537, 4.6693, 0.2417, 0.1), (0.464, -0.0139, 9.2052, 0.2262, 0.1),
            (0.829, 0.0517, 9.4906, 0.2276, 0.1), (1.343, -0.0707, 9.4233, 0.2999, 0.1)]
    leader, follower = rows[4], rows[5]
    assert queued_ahead(follower, sorted(rows))[0] == leader
    c = decide_order(leader, follower, V_FLOOR, rows)
    floor = arrival_floor(follower, tuple(c.point), sorted(rows), V_FLOOR)
    assert floor < c.t_other < c.t_ego  # floored, robot 5 still "arrived" first
    assert c.ego_first and not decide_order(follower, leader, V_FLOOR, rows[::-1]).ego_first


def test_robots_side_by_side_keep_the_times_order_under_sensing_noise():
    """doorway sweep seed 0 #1 at 0 s: the two robots converge on the door from either side,
    robot 1 "ahead of" robot 0 by 7 mm (:func:`ahead_of` is a sign test) and in its queue. It is
    not in robot 0's way, so the times decide (robot 0 first), and with 1 cm, 0.01 rad and
    0.01 m/s of noise on what each sees of the other, the pair never disagrees (before, one
    robot's noise put robot 1 in front, both yielded and both crept for 30 s)."""
    rows = [(-0.2785, 0.7187, 5.3946, 0.1194, 0.1), (-0.7269, 0.0583, 5.6694, 0.0171, 0.1)]
    assert queued_ahead(rows[0], sorted(rows)) == [rows[1]]
    assert not in_the_way(rows[0], rows[1])
    assert decide_order(rows[0], rows[1], V_FLOOR, rows).ego_first
    rng = np.random.default_rng(0)
    for _ in range(200):
        seen = [tuple(np.add(r, [*rng.normal(0.0, 0.01, 4), 0.0])) for r in rows]
        first = decide_order(rows[0], seen[1], V_FLOOR, [rows[0], seen[1]]).ego_first
        second = decide_order(rows[1], seen[0], V_FLOOR, [rows[1], seen[0]]).ego_first
        assert first != second


def _orders(book: RoleBook, rows: dict) -> dict:
    """The book's orders by the robots' rows (labels differ from robot to robot)."""
    return {(rows[a], rows[b]) if rows[a] < rows[b] else (rows[b], rows[a]):
            f if rows[a] < rows[b] else not f for (a, b), f in book.first.items()}


def _has_cycle(book: RoleBook, labels) -> bool:
    first = {x: {y for y in labels if y != x and book.goes_first(x, y)} for x in labels}
    reach = {x: set(first[x]) for x in labels}
    for _ in labels:
        for x in labels:
            reach[x] |= set().union(*(reach[y] for y in reach[x]))
    return any(x in reach[x] for x in labels)


def test_a_new_pair_takes_the_order_the_kept_ones_imply():
    """doorway3 sweep seed 0 #22: at the first step 1 goes before 0 and 0 before 2; at a later
    step the pair (1, 2) first conflicts, decided 2 before 1 on its own: a cycle in which all
    three crept for 26 s. The book gives the new pair the order of the chain (1 before 2), and
    keeps the first orders when a later step decides them otherwise."""
    rows = {0: (0.0, 0.4, 0.0, 0.02, 0.1), 1: (-0.8, 0.1, 0.0, 0.07, 0.1),
            2: (-1.7, 0.6, 0.0, 0.19, 0.1)}
    step1 = {(0, 1): False, (0, 2): True}
    step2 = {(0, 1): True, (0, 2): False, (1, 2): False}  # every pair decided the other way
    book = RoleBook()
    book.update(rows, lambda a, b: step1.get((a, b)))
    assert book.goes_first(1, 0) and book.goes_first(0, 2) and book.goes_first(1, 2) is None
    book.update(rows, lambda a, b: step2.get((a, b)))
    assert book.goes_first(1, 0) and book.goes_first(0, 2) and book.goes_first(1, 2)
    assert not _has_cycle(book, rows)
    book.update(rows, lambda a, b: {(0, 1): True}.get((a, b)))  # the other conflicts end
    assert book.first == {(0, 1): False}
    plain = RoleBook()  # with no chain, a new pair takes its own decision
    plain.update(rows, lambda a, b: {(1, 2): False}.get((a, b)))
    assert plain.goes_first(2, 1)


@pytest.mark.parametrize(("speeds", "settled"), [
    ((0.0, 0.0), True), ((0.03, 0.049), True),  # both slower than the floor: decided afresh
    ((0.0, 0.05), False), ((0.3, 0.0), False),  # one at the floor or faster: kept
])
def test_a_settled_pair_is_decided_afresh(speeds, settled):
    """``doorway3`` #24 of seed 0 (LiveNet, the issue's noise and delay): robots 0 and 2 each
    yielded to the other from the first step (their noisy views ordered the pair each its own
    way) and both stopped 13 cm apart for good, while the fresh decisions came to agree. A pair
    of robots both slower than the floor of the arrival times has no approach to protect: it
    takes this step's decision; otherwise the kept order stands."""
    rows = {0: (0.0, 0.0, 0.0, speeds[0], 0.1), 1: (0.5, -0.5, math.pi / 2, speeds[1], 0.1)}
    book = RoleBook()
    book.first = {(0, 1): True}  # kept: 0 first
    book.update(rows, lambda a, b: False, settle_below=V_FLOOR)  # this step: 1 first
    assert book.goes_first(1, 0) is settled
    book.update(rows, lambda a, b: True, settle_below=V_FLOOR)
    assert book.goes_first(0, 1)  # kept, or decided afresh again


def test_a_settled_pair_takes_the_order_a_chain_implies():
    """Decided afresh as a new pair, a settled pair still follows the chains: no cycle."""
    rows = {0: (0.0, 0.0, 0.0, 0.0, 0.1), 1: (0.5, -0.5, math.pi / 2, 0.0, 0.1),
            2: (-1.0, 1.0, 0.0, 0.3, 0.1)}
    book = RoleBook()
    book.first = {(0, 1): True, (0, 2): True, (1, 2): False}  # 0 before 2 before 1
    book.update(rows, lambda a, b: {(0, 1): False, (0, 2): True, (1, 2): False}[(a, b)],
                settle_below=V_FLOOR)  # this step: 1 before 0, against the chain via 2
    assert book.goes_first(0, 1) and not _has_cycle(book, rows)
    book.update(rows, lambda a, b: {(0, 1): False}.get((a, b)), settle_below=V_FLOOR)
    assert book.goes_first(1, 0)  # no chain left: this step's decision


def test_a_queue_forces_its_pairs_order_over_a_kept_one():
    """``doorway3`` #16 of seed 0 (LiveNet): a robot kept going first over the one that had come
    to stand in its way, which yielded to it, and neither ever moved. A robot queued behind
    another with it in its way goes after it, whatever was kept."""
    leader, follower = (0.0, 0.0, 0.0, 0.0, 0.1), (-0.25, 0.0, 0.0, 0.0, 0.1)
    rows = {0: leader, 1: follower}
    assert queue_pairs([leader, follower]) == [[False, False], [True, False]]
    book = RoleBook()
    book.first = {(0, 1): False}  # kept from before the queue formed: the follower first
    book.update(rows, lambda a, b: False)
    assert book.goes_first(0, 1)


def test_a_queue_counts_in_the_chains_of_new_pairs():
    """``intersection4`` #125 of seed 0 (expert and LiveNet): robot 2 went first over robot 0,
    then a new pair gave robot 0's follower the way over robot 2, and all four waited. The
    queue (0 before its follower 1) is a link of the chains, conflict or not."""
    rows = {0: (0.0, 0.0, math.pi / 2, 0.0, 0.1), 1: (0.0, -0.3, math.pi / 2, 0.13, 0.1),
            2: (-0.5, 0.5, 0.0, 0.0, 0.1)}
    book = RoleBook()
    book.update(rows, lambda a, b: {(0, 2): False}.get((a, b)))  # 2 before 0
    book.update(rows, lambda a, b: {(0, 2): False, (1, 2): True}.get((a, b)))
    assert book.goes_first(2, 1)  # its own decision said 1 first: a cycle through the queue


def test_a_queue_that_closes_a_cycle_with_kept_orders_turns_one_of_them():
    """``doorway3`` #870 of seed 0 (SMG-CBF): 0 before 1 and 2 before 0 were kept when robot 1
    came to queue ahead of robot 2 (forced: 1 before 2), and the three crept through the door
    for 16 s into a timeout. The kept orders are taken after the queue, each as kept unless
    the orders before it imply the other, and those the step's decision still supports first:
    the one it contests turns, and the book holds no cycle (``doorway5`` #9, LiveNet: turning
    the order the times still supported deadlocked all five)."""
    rows = {0: (0.4, 0.5, -math.pi / 2, 0.05, 0.1), 1: (0.0, 0.0, 0.0, 0.05, 0.1),
            2: (-0.25, 0.0, 0.0, 0.05, 0.1)}
    assert queue_pairs(list(rows.values()))[2][1]  # 2 queues behind 1, which is in its way
    kept = {(0, 1): True, (0, 2): False}
    for contested in kept:
        now = {pair: f != (pair == contested) for pair, f in kept.items()}
        book = RoleBook()
        book.first = dict(kept)
        book.update(rows, lambda a, b, now=now: now.get((a, b), True))
        assert book.goes_first(1, 2) and not _has_cycle(book, rows)
        assert {pair for pair, f in kept.items() if book.first[pair] != f} == {contested}
        again = dict(book.first)
        book.update(rows, lambda a, b: True)  # then kept, whatever the step decides
        assert book.first == again


def test_role_books_never_cycle_and_agree_under_any_labels():
    """Random decisions over 40 steps for 3 to 6 robots: no book ever holds a cycle, and books
    kept under different labels of the same robots (each robot labels the others its own way)
    hold the same orders by robot."""
    rng = np.random.default_rng(3)
    for trial in range(60):
        n = int(rng.integers(3, 7))
        robots = [tuple(rng.normal(size=5).round(3).tolist()) for _ in range(n)]
        books = [(RoleBook(), {int(k): r for k, r in zip(rng.permutation(n), robots, strict=True)})
                 for _ in range(3)]
        for _ in range(40):
            decided = {}
            for i in range(n):
                for j in range(i + 1, n):
                    if rng.random() < 0.6:
                        decided[(robots[i], robots[j])] = bool(rng.random() < 0.5)

            def decide(a, b, rows, decided=decided):
                ra, rb = rows[a], rows[b]
                f = decided.get((ra, rb) if ra < rb else (rb, ra))
                return None if f is None else f if ra < rb else not f

            for book, rows in books:
                book.update(rows, lambda a, b, rows=rows: decide(a, b, rows))
                assert not _has_cycle(book, list(rows)), trial
            reference = _orders(*books[0])
            assert all(_orders(*b) == reference for b in books[1:]), trial


def test_kept_conflicts_are_the_egos_and_need_its_label_first():
    """The book of every pair and the ego's own conflicts, by the other's label; a label order
    that puts the ego elsewhere is refused (its pairs would be decided from the other side)."""
    rows = {0: (0.0, 0.0, 0.0, 0.2, 0.1), 1: (1.0, -1.0, math.pi / 2, 0.2, 0.1),
            2: (1.5, 1.0, -2.0, 0.2, 0.1)}
    book = RoleBook()
    mine = kept_conflicts(book, rows, 0, V_FLOOR)
    assert set(mine) == {1, 2}
    assert all(book.goes_first(0, k) == mine[k].ego_first for k in mine)
    assert book.goes_first(1, 2) is not None  # a pair the ego is not in
    with pytest.raises(ValueError, match="must sort first"):
        kept_conflicts(RoleBook(), rows, 1, V_FLOOR)
