"""The do-mpc back-end solves the very OCP of the direct IPOPT back-end: same plan and cost on
doorway problems, failed solves reported instead of raised, and a robot driven through a door."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpc_smg.control.controllers import MpcCbfController, MpcCbfParams, Observation
from mpc_smg.control.controllers.mpc_cbf import FAR_AWAY
from mpc_smg.control.nlp import NlpBackend, make_backend
from mpc_smg.control.ocp import StageOcp, build_stage_ocp
from mpc_smg.scenario import Limits, scenario_from_dict
from mpc_smg.sim import simulate

N, DT, RADIUS = 10, 0.2, 0.1
DOOR_WALLS = np.array([[1.0, 0.25, 1.0, 1.05, 0.1], [1.0, -0.25, 1.0, -1.05, 0.1]])
"""The doorway's two walls as capsules (start, end, radius): its 18 circles, merged."""
GOAL = np.array([2.0, -0.15])
PARAMS = MpcCbfParams()


def _expert() -> MpcCbfController:
    """An MPC-CBF expert of the doorway's first robot: it packs the stage parameters."""
    from mpc_smg.scenarios import doorway
    from mpc_smg.sim import robot_setups

    ctrl = MpcCbfController(PARAMS, backend="ipopt")
    ctrl.reset(robot_setups(doorway())[0])
    return ctrl


EXPERT = _expert()
LAYOUT = EXPERT.layout


def _thetas(state: np.ndarray, other: np.ndarray, obstacles: np.ndarray = DOOR_WALLS
            ) -> np.ndarray:
    """Stage parameters exactly as the MPC-CBF expert packs them (reference along its
    preferred path, the other robot ``(x, y, theta, v, r)`` at constant velocity), with the
    static capsules replaced by ``obstacles``."""
    EXPERT.reference.progress = 0.0
    obs = Observation(state=state, others=other[None])
    thetas = EXPERT._stage_parameters(state, obs, EXPERT._nearest_others(state, obs.others), {})
    thetas[:, LAYOUT.slices["obstacles"]] = np.asarray(obstacles).ravel()
    return thetas


def _coast(ocp: StageOcp, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The expert's first guess: zero inputs, rolled out."""
    us = np.zeros((N, ocp.nu))
    xs = np.zeros((N + 1, ocp.nx))
    xs[0] = x0
    for k in range(N):
        xs[k + 1] = np.asarray(ocp.dynamics(xs[k], us[k])).ravel()
    return xs, us


def _random_problem(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A feasible doorway step: robot left of the door, the other robot beyond it."""
    rng = np.random.default_rng(seed)
    state = np.array([rng.uniform(-0.9, 0.3), rng.uniform(-0.4, 0.4), rng.uniform(-0.5, 0.5),
                      rng.uniform(0.0, 0.3)])
    x0 = np.r_[state, rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.1), 0.0]
    other = np.array([rng.uniform(1.5, 2.0), rng.uniform(-0.5, 0.5), rng.uniform(-np.pi, np.pi),
                      rng.uniform(0.0, 0.3), RADIUS])
    return x0, _thetas(state, other)


def _assert_same_solution(ocp: StageOcp, dm: NlpBackend, ip: NlpBackend, x0: np.ndarray,
                          thetas: np.ndarray) -> None:
    a = ip.solve(x0, thetas, *_coast(ocp, x0))
    b = dm.solve(x0, thetas, *_coast(ocp, x0))
    assert a.success and b.success, (a.status, b.status)
    np.testing.assert_allclose(b.u[0], a.u[0], atol=1e-4, rtol=0)
    assert abs(b.cost - a.cost) <= 1e-6 * abs(a.cost)
    np.testing.assert_allclose(b.x[0], x0, atol=1e-9, rtol=0)


@pytest.fixture(scope="module")
def ocp() -> StageOcp:
    return build_stage_ocp(N, DT, Limits(), LAYOUT)


@pytest.fixture(scope="module")
def backends(ocp: StageOcp) -> tuple[NlpBackend, NlpBackend]:
    return make_backend("do-mpc", ocp), make_backend("ipopt", ocp)


@pytest.mark.parametrize("seed", range(6))
def test_same_plan_and_cost_as_direct_ipopt(ocp, backends, seed):
    dm, ip = backends
    assert dm.name == "do-mpc"
    _assert_same_solution(ocp, dm, ip, *_random_problem(seed))


def test_two_sided_and_upper_rows_are_enforced_like_direct_ipopt():
    """Extra rows with a finite upper bound reach do-mpc as ``g <= ub`` (and ``-g <= -lb``):
    a turn-rate band that binds and an acceleration cap."""
    def band(x, u, x_next, theta, layout):
        return [u[0], u[1]], [-0.2, -np.inf], [0.2, 0.05], ca.SX(0)

    ocp = build_stage_ocp(N, DT, Limits(), LAYOUT, extra_rows=band)
    dm, ip = make_backend("do-mpc", ocp), make_backend("ipopt", ocp)
    state = np.array([-0.8, 0.4, 1.2, 0.1])  # facing away from the door: it must turn hard
    x0 = np.r_[state, 0.0, 0.0, 0.0]
    thetas = _thetas(state, np.array([FAR_AWAY, FAR_AWAY, 0.0, 0.0, RADIUS]))
    _assert_same_solution(ocp, dm, ip, x0, thetas)
    plan = dm.solve(x0, thetas, *_coast(ocp, x0))
    assert np.max(np.abs(plan.u[:, 0])) == pytest.approx(0.2, abs=1e-5)
    assert np.max(plan.u[:, 1]) <= 0.05 + 1e-6


def test_infeasible_step_is_reported_not_raised_and_the_next_one_solves(ocp, backends):
    """At 0.3 m/s, 0.05 m from a wall: braking at 0.1 m/s^2 cannot keep the hard row of plan
    step 2, so the solve fails; the back-end says so and recovers on the next problem."""
    dm, ip = backends
    wall = np.array([[0.2, -1.0, 0.2, 1.0, 0.05], [5.0, 5.0, 5.0, 6.0, 0.1]])
    x0 = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    thetas = _thetas(x0[:4], np.array([FAR_AWAY, FAR_AWAY, 0.0, 0.0, RADIUS]), wall)
    failed = dm.solve(x0, thetas, *_coast(ocp, x0))
    assert not failed.success
    assert failed.status == ip.solve(x0, thetas, *_coast(ocp, x0)).status
    assert failed.status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    _assert_same_solution(ocp, dm, ip, *_random_problem(0))


def test_do_mpc_expert_threads_a_doorway_like_direct_ipopt():
    walls = [{"circle": {"center": [1.0, sign * (0.25 + 0.1 * k)], "radius": 0.1}}
             for k in range(9) for sign in (1, -1)]
    scen = scenario_from_dict({"obstacles": walls, "agents": [
        {"start": {"x": -1.0, "y": 0.5, "v": 0.3}, "goal": GOAL.tolist(), "via": [[1.0, 0.0]]}]})
    rollout = simulate(scen, [MpcCbfController(backend="do-mpc")])
    final = rollout.states[-1, 0]
    assert np.linalg.norm(final[:2] - GOAL) < 0.05 and final[3] < 0.05
    assert np.all(rollout.fallback == 0)
    reference = simulate(scen, [MpcCbfController(backend="ipopt")])
    np.testing.assert_allclose(rollout.states, reference.states, atol=1e-6, rtol=0)


def test_state_bounds_hold_on_the_last_plan_state_too(ocp, backends):
    """do-mpc bounds x_N only through its terminal bounds: a reference faster than v_max makes
    the speed bound bind up to the last state, and both back-ends stop there."""
    dm, ip = backends
    state = np.array([-0.9, 0.0, 0.0, 0.3])
    x0 = np.r_[state, 0.0, 0.0, 0.0]
    thetas = _thetas(state, np.array([FAR_AWAY, FAR_AWAY, 0.0, 0.0, RADIUS]))
    thetas[:, LAYOUT.slices["ref"].start + 2] = 0.5
    _assert_same_solution(ocp, dm, ip, x0, thetas)
    plan = dm.solve(x0, thetas, *_coast(ocp, x0))
    assert plan.x[-1, 3] == pytest.approx(0.3, abs=1e-4)  # IPOPT stops at tol 1e-4
    assert np.all(plan.x[1:] <= ocp.ubx + 1e-8) and np.all(plan.x[1:] >= ocp.lbx - 1e-8)
