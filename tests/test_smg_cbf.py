"""SMG-CBF in closed loop: safe and live where MPC-CBF deadlocks, with the paper's targets."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _cli import smg

from mpc_smg.control.controllers import SmgCbfController, SmgCbfParams
from mpc_smg.metrics import compute_metrics
from mpc_smg.model.liveness import decide_order
from mpc_smg.reports import suite as suite_module
from mpc_smg.reports.suite import suite_rows
from mpc_smg.scenarios import get_scenario, get_suite
from mpc_smg.sim import simulate


def _run(name, **params):
    scen = get_scenario(name)
    ctrls = [SmgCbfController(SmgCbfParams(**params)) for _ in scen.agents]
    rollout = simulate(scen, ctrls)
    return rollout, compute_metrics(rollout, None)


@pytest.mark.parametrize(("name", "makespan", "delta_v"), [
    ("doorway", 12.8, 1.5 * 0.0040), ("intersection", 11.0, 1.5 * 0.0084)])
def test_time_to_conflict_is_safe_live_and_near_the_optimum(name, makespan, delta_v):
    """Paper: SMG-CBF 13.8 s / 12.2 s. Goal here: 12.8 s / 11.0 s and delta V within 1.5x of
    the centralised optimum's."""
    _, m = _run(name)
    assert m.success and not m.collision and not m.deadlock
    assert m.fallback_steps == 0
    assert m.makespan <= makespan + 1e-9
    assert m.delta_v <= delta_v
    assert min(a.min_clearance for a in m.per_agent) > 0.0


def test_robots_yield_by_speed_and_keep_their_order():
    rollout, m = _run("doorway")
    assert m.success
    yielding = np.array([[e.get("yielding_to", 0.0) for e in step] for step in rollout.extras])
    leading = np.array([[e.get("leading", 0.0) for e in step] for step in rollout.extras])
    # the perfectly symmetric doorway: the tie goes to the robot with the larger y (robot 0)
    assert yielding[:, 0].max() == 0.0 and leading[:, 0].max() == 1.0
    assert yielding[:, 1].max() == 1.0 and leading[:, 1].max() == 0.0
    # the yielder slows down below the leader while it waits, and finishes later
    assert rollout.states[:40, 1, 3].min() < rollout.states[:40, 0, 3].min()
    assert m.per_agent[0].reached_time < m.per_agent[1].reached_time


@pytest.mark.parametrize("name", ["doorway-3", "intersection-4"])
def test_more_robots_finish_without_collision_or_deadlock(name):
    _, m = _run(name)
    assert m.success and not m.collision and not m.deadlock


@pytest.mark.parametrize("name", ["doorway", "intersection"])
def test_threshold_baseline_never_collides(name):
    _, m = _run(name, strategy="threshold")
    assert not m.collision
    assert m.success


def test_suite_rows_use_one_tuned_file_per_configuration(tmp_path, monkeypatch):
    configs = get_suite("doorway-28")[:2]
    monkeypatch.setattr(suite_module, "get_suite", lambda name: configs)
    slow = SmgCbfParams(q_speed=0.0, q_position=1.0).model_dump(mode="json")
    (tmp_path / f"{configs[0][0]}.json").write_text(json.dumps(slow))
    rows = suite_rows("doorway-28", "smg-cbf", tmp_path, "fatrop", with_oracle=False)
    assert [r.tuned for r in rows] == [True, False]
    assert rows[1].outcome == "success"
    assert rows[0].makespan is None or rows[0].makespan > rows[1].makespan


def test_table_command_writes_markdown_json_and_figures(tmp_path):
    out = tmp_path / "t"
    res = smg("table", "--scenario", "doorway", "--controllers", "smg-cbf", "--runs", "2",
              "--no-oracle", "--out", str(out))
    assert res.exit_code == 0, res.stderr
    data = json.loads((out / "table.json").read_text())
    (row,) = data["rows"]
    assert row["runs"] == 2 and row["collisions"] == 0 and row["deadlocks"] == 0
    assert row["makespan"]["mean"] <= 13.8
    assert "| smg-cbf | 0 | 0 |" in (out / "table.md").read_text()
    for kind in ("trajectories", "speed_profiles", "barrier_values"):
        assert (out / f"doorway_smg-cbf_{kind}.png").stat().st_size > 0


def test_the_nlp_keeps_clear_of_the_leaders_path_where_the_safety_filter_answered():
    """x = -0.5 doorways converge on the door, where clause 3's leader path binds: before the
    NLP encoded it, the check face refused its answer 7 times here and the safety filter
    answered (1-7 times in 11 of the 14 such configurations)."""
    scen = dict(get_suite("doorway-28"))["x-0.5_y0.5_g0.15_heading0"]
    m = compute_metrics(simulate(scen, [SmgCbfController() for _ in scen.agents]), None)
    assert m.success and m.fallback_steps == 0


@pytest.mark.slow
def test_doorway_28_with_one_default_parameter_set():
    """Target: >= 22/28 and no collision anywhere (the paper: 16/28)."""
    outcomes = []
    for _, scen in get_suite("doorway-28"):
        m = compute_metrics(simulate(scen, [SmgCbfController() for _ in scen.agents]), None)
        outcomes.append(m)
    assert not any(m.collision for m in outcomes)
    assert sum(m.success for m in outcomes) >= 22


@pytest.mark.slow
def test_threshold_baseline_never_collides_on_doorway_28():
    for _, scen in get_suite("doorway-28"):
        ctrls = [SmgCbfController(SmgCbfParams(strategy="threshold")) for _ in scen.agents]
        assert not compute_metrics(simulate(scen, ctrls), None).collision


def test_a_robot_keeps_no_rows_for_one_behind_it_and_leads_it():
    """The one behind keeps the one ahead clear: the robot in front does not plan around its
    constant-velocity prediction (issue 14: pushed past its goal)."""
    from mpc_smg.sim import robot_setups

    scen = get_scenario("doorway-3")
    ctrl = SmgCbfController()
    ctrl.reset(robot_setups(scen)[0])
    ego = np.array([0.5, 0.0, 0.0, 0.05])
    others = np.array([[0.1, 0.05, -0.02, 0.3, 0.1, 0.0],   # behind, closing fast
                       [0.5, 0.6, -np.pi / 2, 0.2, 0.1, 1.0]])  # crossing ahead
    ctrl._update_roles(ego, others)
    assert ctrl.behind == frozenset({0})
    decay, hard = ctrl._robot_row_steps(others)
    assert decay[0] == hard[0] == 0
    assert decay[1] > 0 and hard[1] > 0


def test_three_robots_keep_orders_without_a_cycle():
    """doorway3 of seed 0, #22 (its states at 0 s and 1 s, to the mm): at 0 s robot 1 goes
    before 0 and 0 before 2, the pair (1, 2) has no conflict; at 1 s that pair first conflicts,
    and on its own is decided 2 before 1, which closed a cycle (all three crept for 26 s). Each
    robot's book gives the new pair the order of the chain, 1 before 2, and the three robots
    agree on every pair."""
    from mpc_smg.scenarios.families import sample
    from mpc_smg.sim import robot_setups

    steps = [np.array([[-0.367, 0.439, 5.712, 0.017], [-0.806, 0.07, 5.927, 0.066],
                       [-1.681, 0.591, 6.043, 0.191]]),
             np.array([[-0.337, 0.42, 5.732, 0.048], [-0.706, 0.038, 6.028, 0.124],
                       [-1.528, 0.548, 5.949, 0.112]])]
    late = [tuple(np.append(x, 0.1)) for x in steps[1]]
    assert not decide_order(late[1], late[2], 0.05, late).ego_first  # alone: 2 before 1
    ctrls = [SmgCbfController() for _ in range(3)]
    for ctrl, setup in zip(ctrls, robot_setups(sample("doorway3", 0, 22)), strict=True):
        ctrl.reset(setup)
    first = {}
    for x in steps:
        for i, ctrl in enumerate(ctrls):
            others = [j for j in range(3) if j != i]
            rows = np.array([[*x[j], 0.1, row] for row, j in enumerate(others)])
            ctrl._update_roles(x[i], rows)
            first.update({(i, others[row]): f for row, f in ctrl.roles.items()})
    assert first[(1, 0)] and first[(0, 2)] and first[(1, 2)]
    assert all(first[(j, i)] == (not f) for (i, j), f in first.items())

@pytest.mark.slow
@pytest.mark.parametrize("index", [6, 13, 22, 26])
def test_three_robot_doorways_that_deadlocked_now_succeed(index):
    """doorway3 of seed 0: #6 and #13 pushed a robot past its goal (docs/sweeps.md, why crowds
    failed); #22 and #26 crept in a cycle of kept orders (the role book)."""
    from mpc_smg.scenarios.families import sample

    scen = sample("doorway3", 0, index)
    m = compute_metrics(simulate(scen, [SmgCbfController() for _ in scen.agents]), None)
    assert m.success and not m.collision


@pytest.mark.slow
@pytest.mark.parametrize(("family", "index"), [
    ("platoon", 43), ("merge", 43), ("doorway5", 42),  # stopped beside or past a goal
    ("doorway4", 7), ("merge", 23), ("merge", 38),     # a used-up plan as the NLP's guess
    ("doorway6", 30), ("platoon", 15)])                 # a follower given the way first
def test_crowds_that_deadlocked_now_succeed(family, index):
    """Seed 0: robots stopped for good beside or past their goals (now they turn on the spot
    first, :mod:`mpc_smg.control.turn_first`), braked for many steps because a used-up plan
    was the NLP's initial guess, or waited for a follower that the times gave the way (a
    queued robot never goes first now; docs/sweeps.md)."""
    from mpc_smg.scenarios.families import sample

    scen = sample(family, 0, index)
    m = compute_metrics(simulate(scen, [SmgCbfController() for _ in scen.agents]), None)
    assert m.success and not m.collision
