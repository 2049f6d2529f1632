"""Closed-loop behaviour of the MPC-CBF expert: it reaches goals, threads a doorway, never
collides, deadlocks where the paper says it must, and falls back safely when its NLP fails."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_smg.control.controllers import (
    Fallback,
    MpcCbfController,
    MpcCbfParams,
    SmgCbfController,
    SmgCbfParams,
)
from mpc_smg.control.controllers.base import Observation
from mpc_smg.control.nlp import NlpResult, make_backend
from mpc_smg.control.ocp import WEIGHTS
from mpc_smg.metrics import compute_metrics
from mpc_smg.model.dynamics import euler_step
from mpc_smg.scenario import scenario_from_dict
from mpc_smg.scenarios import doorway, intersection
from mpc_smg.scenarios.families import sample
from mpc_smg.sim import robot_setups, simulate

BACKEND = "fatrop"


def _run(scenario, backend=BACKEND, params=None):
    ctrls = [MpcCbfController(params, backend=backend) for _ in scenario.agents]
    rollout = simulate(scenario, ctrls)
    return rollout, compute_metrics(rollout, None)


def _solo_doorway(**start):
    base = doorway()
    data = base.model_dump(mode="json")
    agent = data["agents"][0]
    agent["start"].update(start.pop("start", {}))
    agent.update(start)
    data["agents"] = [agent]
    return scenario_from_dict(data)


@pytest.mark.parametrize("backend", ["fatrop", "ipopt"])
def test_one_robot_without_obstacles_reaches_its_goal(backend):
    scen = scenario_from_dict({"duration": 12.0, "agents": [
        {"start": {"x": 0.0, "y": 0.0, "theta": 0.5, "v": 0.0}, "goal": [2.0, 0.5]}]})
    rollout, m = _run(scen, backend)
    assert m.success and m.fallback_steps == 0
    final = rollout.states[-1, 0]
    assert np.linalg.norm(final[:2] - [2.0, 0.5]) < 0.05 and final[3] < 0.05


def test_one_robot_passes_the_doorway_close_to_the_time_bound():
    _, m = _run(_solo_doorway())
    assert m.success and not m.collision and m.fallback_steps == 0
    # the path is ~3.06 m; cruising at 0.3 m/s and braking at 0.1 m/s^2 takes >= 11.2 s
    assert 11.0 <= m.makespan <= 12.0


def test_preferred_path_threads_the_gap_when_the_straight_line_misses_it():
    # no via waypoint: the straight line from (-0.5, 0.5) to (2, 0.45) hits the wall face
    scen = _solo_doorway(start={"x": -0.5, "y": 0.5, "theta": 0.0}, goal=[2.0, 0.45], via=[])
    setup = robot_setups(scen)[0]
    door = setup.preferred_path[np.argmin(np.abs(setup.preferred_path[:, 0] - 1.0))]
    assert abs(door[1]) < 0.06
    _, m = _run(scen)
    assert m.success and not m.collision


@pytest.mark.parametrize("build", [doorway, intersection], ids=["doorway", "intersection"])
def test_two_robots_are_safe_but_deadlock(build):
    """The paper's finding: MPC-CBF without liveness never collides and never gets through."""
    _rollout, m = _run(build())
    assert not m.collision
    assert m.deadlock and not m.success
    assert min(a.min_clearance for a in m.per_agent) > 0.0


def test_fallback_keeps_clearance_on_an_infeasible_start():
    """Two robots at rest 0.5 mm apart, facing each other with goals behind one another: the
    hard robot rows (1 mm margin) cannot hold at plan step 2, not even relaxed, so the NLP
    fails; the safety filter takes over and the robots never touch."""
    scen = scenario_from_dict({"duration": 6.0, "agents": [
        {"start": {"x": -0.10025, "y": 0.0, "theta": 0.0, "v": 0.0}, "goal": [1.0, 0.0]},
        {"start": {"x": 0.10025, "y": 0.0, "theta": np.pi, "v": 0.0}, "goal": [-1.0, 0.0]}]})
    rollout, m = _run(scen)
    assert m.fallback_steps > 0
    assert np.all(rollout.fallback[:5] != Fallback.NONE)
    assert not m.collision
    assert min(a.min_clearance for a in m.per_agent) > 0.0


def test_fallback_keeps_clearance_to_a_wall():
    scen = scenario_from_dict({"duration": 6.0, "obstacles": [
        {"segment": {"start": [0.1005, -1.0], "end": [0.1005, 1.0]}}], "agents": [
        {"start": {"x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.0}, "goal": [-1.0, 0.5]}]})
    _, m = _run(scen)
    assert not m.collision and m.per_agent[0].min_clearance > 0.0


class _NanBackend:
    name = "nan"

    def solve(self, x0, thetas, x_guess, u_guess):
        n = len(thetas)
        return NlpResult(x=np.full((n + 1, 7), np.nan), u=np.full((n, 4), np.nan),
                         success=True, status="lies", iterations=0, cost=float("nan"))


def test_a_non_finite_solution_never_reaches_the_simulator():
    scen = _solo_doorway()
    ctrl = MpcCbfController(backend=BACKEND)
    ctrl.reset(robot_setups(scen)[0])
    ctrl.backend = _NanBackend()
    u, info = ctrl.act(Observation(state=scen.initial_states()[0], others=np.zeros((0, 5))))
    assert np.all(np.isfinite(u)) and info.fallback != Fallback.NONE


def test_backends_agree_on_the_same_problem():
    """FATROP and IPOPT solve the identical NLP: the same optimum up to their stopping tolerances
    (FATROP stops at 1e-4 for speed, IPOPT at 1e-6; on a cost of ~3e-3 that leaves a few %)."""
    scen = doorway()
    ctrl = MpcCbfController(backend="fatrop")
    ctrl.reset(robot_setups(scen)[0])
    state = scen.initial_states()[0]
    obs = Observation(state=state, others=np.append(scen.initial_states()[1], 0.1)[None])
    thetas = ctrl._stage_parameters(state, obs, ctrl._nearest_others(state, obs.others), {})
    x0 = np.concatenate([state, np.zeros(3)])
    guess = ctrl._initial_guess(x0)
    results = [make_backend(name, ctrl.ocp).solve(x0, thetas, *guess)
               for name in ("fatrop", "ipopt")]
    assert all(r.success for r in results)
    assert results[0].cost == pytest.approx(results[1].cost, rel=0.1)
    assert np.allclose(results[0].u[0, :2], results[1].u[0, :2], atol=2e-3)


def test_parameters_change_the_nlp_without_rebuilding_it():
    scen = _solo_doorway()
    slow = MpcCbfParams(q_speed=0.0, q_position=1.0, r_accel=50.0)
    _, fast_m = _run(scen)
    _, slow_m = _run(scen, params=slow)
    assert fast_m.success
    assert slow_m.makespan is None or slow_m.makespan > fast_m.makespan


def test_simulation_is_deterministic():
    scen = doorway()
    first, _ = _run(scen)
    second, _ = _run(scen)
    assert np.array_equal(first.states, second.states)
    assert np.array_equal(first.controls, second.controls)


STUCK_AT_REST = {
    # intersection4 #4 of seed 0, robot 3, where it stopped for good before the heading term:
    # 1 cm from the arm's wall, 24 degrees into it, 7 cm beside its path; its goal 1.29 m off
    "into a wall": ("intersection4", 4, 3, [0.145, -0.4786, 7.539, 0.0],
                    [[-1.253, -0.095, 3.255, 0.0, 0.1], [-0.747, -0.136, 3.291, 0.0, 0.1],
                     [-0.159, 1.433, 7.97, 0.0, 0.1]], 1.0),
    # merge #3 of seed 0, robot 2, where it stopped for good with the path's direction as the
    # target: 13 cm left of its path, heading along it, a wall's end 1 cm ahead-left (the
    # path's direction asked for no turn); its goal 1.41 m off
    "beside its path": ("merge", 3, 2, [-0.126, 0.1879, 7.4996, 0.0],
                        [[0.7206, 1.639, 7.4395, 0.0, 0.1], [0.719, 1.2674, 7.1727, 0.0, 0.1]],
                        0.5),
}


@pytest.mark.parametrize("controller", [MpcCbfController, SmgCbfController])
@pytest.mark.parametrize("case", sorted(STUCK_AT_REST))
def test_a_robot_at_rest_whose_way_ahead_is_blocked_turns_and_goes(controller, case):
    """With positions alone the NLP's rest is a stationary point (no small change of the inputs
    lowers the cost); the heading term, toward the reference point, turns the robot and it
    drives on. The others stand parked at their goals."""
    family, index, robot, stuck, parked, on_its_way = STUCK_AT_REST[case]
    setup = robot_setups(sample(family, 0, index))[robot]
    stuck, parked = np.array(stuck), np.array(parked)
    params_type = SmgCbfParams if controller is SmgCbfController else MpcCbfParams
    moved = {}
    for q_heading in (0.0, params_type().q_heading):
        ctrl = controller(params_type(q_heading=q_heading))
        ctrl.reset(setup)
        x = stuck.copy()
        for _ in range(40):
            u, _ = ctrl.act(Observation(x.copy(), parked))
            x = euler_step(x, u, setup.dt)
        moved[q_heading] = float(np.linalg.norm(x[:2] - stuck[:2]))
    assert moved[0.0] < 0.01  # the stationary point the term removes
    assert moved[params_type().q_heading] > on_its_way


def test_the_heading_term_is_on_at_rest_only_and_holds_no_heading_at_the_goal():
    scenario = doorway()
    setup = robot_setups(scenario)[0]
    ctrl = MpcCbfController()
    ctrl.reset(setup)
    column = ctrl.layout.slices["weights"].start + WEIGHTS.index("q_heading")
    ref = ctrl.layout.slices["ref"]
    start = scenario.initial_states()[0]
    others = ctrl._nearest_others(start, np.zeros((0, 5)))

    def thetas(state):
        return ctrl._stage_parameters(state, Observation(state, np.zeros((0, 5))), others, {})

    moving = np.array([*start[:3], 0.2])
    resting = np.array([*start[:3], 0.0])
    assert np.all(thetas(moving)[:, column] == 0.0)
    assert np.all(thetas(resting)[:, column] == ctrl.params.q_heading)
    np.testing.assert_allclose(np.linalg.norm(thetas(resting)[:, ref][:, 3:5], axis=1), 1.0)
    at_goal = np.array([*setup.goal, start[2], 0.0])
    assert np.all(thetas(at_goal)[:, ref][:, 3:5] == 0.0)


def test_a_used_up_plan_is_no_initial_guess():
    """The fallbacks may have left the robot anywhere since its last accepted plan: once that
    plan is used up, the guess is a coast from the current state (``doorway6`` #7: a plan 32
    steps old guessed 0.18 m off, and both FATROP and IPOPT called a feasible problem
    infeasible)."""
    ctrl = MpcCbfController()
    ctrl.reset(robot_setups(doorway())[0])
    N = ctrl.params.horizon
    x0 = np.concatenate([[0.3, 0.1, 0.5, 0.0], [0.0, 0.0, 0.0]])
    fresh_x, fresh_u = ctrl._initial_guess(x0)
    np.testing.assert_allclose(fresh_x, np.tile(x0, (N + 1, 1)))  # at rest: it stays
    ctrl.plan_x = np.tile(x0 + np.array([0.18, 0, 0, 0, 0, 0, 0]), (N + 1, 1))
    ctrl.plan_u = np.zeros_like(fresh_u)
    ctrl._plan_age = N - 2  # one stage of it left: still the guess
    young_x, _ = ctrl._initial_guess(x0)
    assert young_x[1, 0] == pytest.approx(x0[0] + 0.18)
    ctrl._plan_age = N - 1  # used up
    stale_x, stale_u = ctrl._initial_guess(x0)
    np.testing.assert_array_equal(stale_x, fresh_x)
    np.testing.assert_array_equal(stale_u, fresh_u)
