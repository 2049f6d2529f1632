"""Turning on the spot first (:mod:`mpc_smg.control.turn_first`): the rule, and SMG-CBF robots
stopped beside or past their goals that reach them with it and stay put without it."""

from __future__ import annotations

import numpy as np
import pytest

import mpc_smg.control.make_way as make_way
from mpc_smg.control.controllers import Observation, SmgCbfController
from mpc_smg.control.turn_first import TURN_FIRST, TURN_STATUS, turn_on_the_spot
from mpc_smg.model.dynamics import euler_step
from mpc_smg.scenario import GoalTolerance, Limits
from mpc_smg.scenarios.families import sample
from mpc_smg.sim import robot_setups

TOL, LIM, DT = GoalTolerance(), Limits(), 0.2


def _turn(state, target, accept=lambda u: True, limits=LIM):
    return turn_on_the_spot(np.array(state, float), None if target is None else
                            np.array(target, float), TOL, limits, DT, accept)


def test_a_robot_at_rest_with_its_target_behind_turns_towards_it_braking():
    u = _turn([0.0, 0.0, 0.0, 0.0], [-0.1, 0.02])  # behind, a little to the left
    assert u is not None
    assert u[0] == pytest.approx(LIM.omega_max)  # left, as fast as it may
    assert euler_step(np.array([0.0, 0.0, 0.0, 0.0]), u, DT)[3] == 0.0  # the speed stays 0
    right = _turn([0.0, 0.0, 0.0, 0.0], [0.0, -0.1])
    assert right is not None and right[0] == pytest.approx(-LIM.omega_max)


def test_a_turn_within_one_step_of_the_turn_rate_limit_ends_facing_the_target():
    off = TURN_FIRST + 0.05
    u = _turn([0.0, 0.0, 0.0, 0.0], [np.cos(off), np.sin(off)], limits=Limits(omega_max=10.0))
    assert u is not None and u[0] == pytest.approx(off / DT)


@pytest.mark.parametrize(("state", "target", "why"), [
    ([0.0, 0.0, 0.0, 0.0], None, "no target"),
    ([0.0, 0.0, 0.0, 0.1], [0.0, 1.0], "moving: the NLP steers"),
    ([0.0, 0.0, 0.0, 0.0], [0.0, 0.04], "already within the goal tolerance of it"),
    ([0.0, 0.0, 0.0, 0.0], [1.0, 0.9], "ahead enough: the NLP drives there"),
])
def test_no_turn_on_the_spot(state, target, why):
    assert _turn(state, target) is None, why


def test_a_turn_the_braking_invariant_refuses_is_not_made():
    assert _turn([0.0, 0.0, 0.0, 0.0], [0.0, 1.0], accept=lambda u: False) is None


STOPPED_NEAR_THE_GOAL = {
    # platoon #43 of seed 0, robot 3, where it stopped for good: 5.9 cm from its goal (the
    # tolerance is 5 cm), the goal abeam (91 degrees to the right), its path's reference arrived
    "beside its goal": ("platoon", 43, 3, [1.5848, -0.9403, 2.8083, 0.0],
                        [[-0.434, -1.5863, 4.5289, 0.0, 0.1], [-0.696, -1.1696, 3.5383, 0.0, 0.1],
                         [1.3602, -0.6151, 5.6548, 0.0, 0.1]]),
    # doorway4 #23 of seed 0, robot 3: it arrived at 0.135 m/s, too fast to stop within 5 cm at
    # 0.1 m/s^2, and stopped 7.6 cm past its goal, facing away from it (177 degrees)
    "past its goal": ("doorway4", 23, 3, [-0.1344, -0.6871, 4.3548, 0.0],
                      [[0.7859, 0.3788, 8.9527, 0.0, 0.1], [-0.4633, -0.0662, 5.1587, 0.0, 0.1],
                       [-0.0634, 0.2968, 6.0487, 0.0, 0.1]]),
}


def _drive(setup, stuck, parked):
    """Drive the robot for 20 s among the parked others: whether it arrived (within the goal
    tolerance, position and speed), its nearest distance to the goal, and whether it turned on
    the spot."""
    ctrl = SmgCbfController()
    ctrl.reset(setup)
    tol = setup.goal_tolerance
    x, arrived, nearest, turned = np.array(stuck, float), False, np.inf, False
    for _ in range(100):
        u, info = ctrl.act(Observation(x.copy(), np.array(parked, float)))
        turned |= info.solver_status == TURN_STATUS
        x = euler_step(x, u, setup.dt)
        distance = float(np.linalg.norm(x[:2] - setup.goal))
        arrived |= distance < tol.position and x[3] < tol.speed
        nearest = min(nearest, distance)
    return arrived, nearest, turned


@pytest.mark.parametrize("case", sorted(STOPPED_NEAR_THE_GOAL))
def test_a_robot_stopped_near_its_goal_turns_and_reaches_it(case, monkeypatch):
    """At the path's end the position terms give a robot at rest no gain for a turn (the goal
    beside or behind it is a stationary point); turned towards its goal first, it drives
    there."""
    family, index, robot, stuck, parked = STOPPED_NEAR_THE_GOAL[case]
    setup = robot_setups(sample(family, 0, index))[robot]
    arrived, _, turned = _drive(setup, stuck, parked)
    assert arrived and turned
    monkeypatch.setattr(make_way, "turn_on_the_spot", lambda *args: None)
    arrived, nearest, _ = _drive(setup, stuck, parked)
    assert not arrived and nearest > setup.goal_tolerance.position  # as in the sweep
