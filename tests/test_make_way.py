"""Making way: the rule of :mod:`mpc_smg.control.make_way`, and SMG-CBF freeing a robot that waits
behind one parked at its goal."""

from __future__ import annotations

import numpy as np
import pytest

import mpc_smg.control.make_way as make_way
from mpc_smg.control.controllers import SmgCbfController
from mpc_smg.control.make_way import (
    PATIENCE_S,
    REACH,
    ROOM,
    aside_point,
    passing_width,
    waiting_on,
    way_clear,
)
from mpc_smg.metrics import compute_metrics
from mpc_smg.model.geometry import Capsules
from mpc_smg.scenario import GoalTolerance, Limits, Scenario
from mpc_smg.sim import simulate

R = 0.1
MARGIN = 0.03
WIDTH = passing_width(R, R, MARGIN)
NO_WALLS = Capsules.empty()


def robot(x, y, theta=0.0, v=0.0, r=R):
    return [x, y, theta, v, r]


def wall(y):
    return Capsules(np.array([[-5.0, y]]), np.array([[5.0, y]]), np.zeros(1))


def test_a_slow_robot_with_this_one_on_its_way_waits_on_it():
    me = np.array([1.0, 0.0])
    assert waiting_on(me, R, np.array([robot(0.7, 0.05)]), MARGIN) == 0


@pytest.mark.parametrize(("other", "why"), [
    (robot(0.7, 0.0, v=0.2), "moving: it is not waiting"),
    (robot(0.7, WIDTH + 0.01), "passes beside"),
    (robot(1.3, 0.0), "this robot is behind it"),
    (robot(1.0 - REACH - 0.05, 0.0), "too far back"),
    (robot(0.7, 0.0, theta=np.pi / 2), "heading elsewhere"),
])
def test_robots_that_do_not_wait_on_this_one(other, why):
    assert waiting_on(np.array([1.0, 0.0]), R, np.array([other]), MARGIN) is None, why


def test_the_nearest_waiting_robot_is_the_one():
    others = np.array([robot(0.2, 0.0), robot(0.7, 0.0)])
    assert waiting_on(np.array([1.0, 0.0]), R, others, MARGIN) == 1


def test_the_aside_point_clears_the_way_on_this_robots_side():
    goal = np.array([1.0, 0.02])
    point = aside_point(goal, goal, R, np.array(robot(0.7, 0.0)), np.zeros((0, 5)),
                        NO_WALLS, MARGIN)
    assert point is not None
    assert point[0] == pytest.approx(1.0)
    assert point[1] == pytest.approx(WIDTH + ROOM)


def test_a_wall_on_this_side_sends_it_to_the_other():
    goal = np.array([1.0, 0.02])
    point = aside_point(goal, goal, R, np.array(robot(0.7, 0.0)), np.zeros((0, 5)),
                        wall(0.4), MARGIN)
    assert point is not None and point[1] == pytest.approx(-(WIDTH + ROOM))


def test_no_room_on_either_side_means_no_move():
    goal = np.array([1.0, 0.0])
    walls = Capsules(np.array([[-5.0, 0.35], [-5.0, -0.35]]), np.array([[5.0, 0.35],
                                                                        [5.0, -0.35]]),
                     np.zeros(2))
    assert aside_point(goal, goal, R, np.array(robot(0.7, 0.0)), np.zeros((0, 5)), walls,
                       MARGIN) is None


def test_a_robot_on_the_aside_point_makes_that_side_unusable():
    goal = np.array([1.0, 0.02])
    blocker = np.array([robot(1.0, WIDTH + ROOM + 0.05)])
    point = aside_point(goal, goal, R, np.array(robot(0.7, 0.0)), blocker, NO_WALLS, MARGIN)
    assert point is not None and point[1] < 0


@pytest.mark.parametrize(("waiting", "waited", "clear"), [
    (robot(0.7, 0.0), 0.0, False),                       # still behind
    (robot(1.0 + WIDTH - 0.01, 0.0, v=0.2), 0.0, False),  # alongside, not past
    (robot(1.0 + WIDTH + 0.01, 0.0), 0.0, True),          # past the goal
    (robot(1.0, REACH + 0.1, theta=np.pi / 2), 0.0, True),  # gone elsewhere
    (robot(0.7, 0.0), PATIENCE_S, True),                  # waited long enough
])
def test_the_way_is_clear_once_the_waiting_robot_is_past_gone_or_too_slow(waiting, waited,
                                                                           clear):
    assert way_clear(np.array([1.0, 0.0]), R, np.array(waiting), MARGIN, waited) is clear


def _corridor() -> Scenario:
    """A 1 m corridor; the first robot's goal lies on the second's way, 0.6 m short of its
    goal."""
    walls = [{"segment": {"start": [-1.0, y], "end": [3.0, y]}} for y in (0.5, -0.5)]
    return Scenario.model_validate({
        "name": "parked-on-the-way", "duration": 30.0, "obstacles": walls,
        "agents": [{"start": {"x": 0.0, "y": 0.0, "theta": 0.0}, "goal": [1.6, 0.0]},
                   {"start": {"x": -0.5, "y": 0.0, "theta": 0.0}, "goal": [2.2, 0.0]}]})


def test_a_robot_parked_on_the_way_steps_aside_and_comes_back():
    scen = _corridor()
    rollout = simulate(scen, [SmgCbfController() for _ in scen.agents])
    m = compute_metrics(rollout, None)
    assert m.success and not m.collision
    final = rollout.states[-1]
    assert np.all(np.linalg.norm(final[:, :2] - scen.goals(), axis=1)
                  < scen.goal_tolerance.position)  # both at their goals at the end
    assert rollout.n_steps < scen.n_steps  # ... so the episode stopped early
    made_way = [step[0].get("making_way", 0.0) for step in rollout.extras]
    assert max(made_way) == 1.0
    assert not any(step[1].get("making_way", 0.0) for step in rollout.extras)


def test_without_making_way_the_pair_deadlocks(monkeypatch):
    monkeypatch.setattr(make_way, "waiting_on", lambda *args: None)
    scen = _corridor()
    m = compute_metrics(simulate(scen, [SmgCbfController() for _ in scen.agents]), None)
    assert m.deadlock and not m.collision


def test_the_dataset_records_the_steps_that_make_way_with_the_detour_as_path():
    """The features follow the expert's detour (its end as the goal), as LiveNet's do at run
    time, so the steps that make way are data like any other."""
    from distill.dataset import Recorder
    from distill.features import OWN, FeatureSpec

    scen = _corridor()
    recorders = [Recorder(SmgCbfController(), FeatureSpec(), i) for i in range(2)]
    detours = []
    act = recorders[0].act

    def act_and_keep(obs):
        out = act(obs)
        detours.append(recorders[0].expert.detour)
        return out

    recorders[0].act = act_and_keep
    rollout = simulate(scen, recorders)
    making_way = [t for t, step in enumerate(rollout.extras) if step[0].get("making_way")]
    assert making_way
    assert [len(r.rows) for r in recorders] == [rollout.n_steps] * 2
    for t in (0, making_way[0]):
        x, y, theta, _ = rollout.states[t, 0]
        goal = scen.goals()[0] if detours[t] is None else detours[t][-1]
        dx, dy = goal[0] - x, goal[1] - y
        want = [np.cos(theta) * dx + np.sin(theta) * dy, np.cos(theta) * dy - np.sin(theta) * dx]
        z = recorders[0].rows[t][1]
        np.testing.assert_allclose(z[len(OWN):len(OWN) + 2], want, atol=1e-12)
    assert detours[making_way[0]] is not None


def test_the_turns_target_is_the_detours_end_else_the_goal_once_the_path_is_done():
    """:meth:`MakeWay.turn` picks the target; :mod:`mpc_smg.control.turn_first` turns to it."""
    rule = make_way.MakeWay.for_robot(np.array([0.0, 1.0]), R, GoalTolerance(), NO_WALLS, 0.0,
                                      0.1)
    at_rest = np.array([0.0, 0.0, 0.0, 0.0])  # the goal 90 degrees to the left

    def yes(u):
        return True

    nobody = np.zeros((0, 5))
    assert rule.turn(at_rest, nobody, False, Limits(), yes) is None  # on the way: path turns it
    blocked = np.array([[2 * R + 1e-3, 0.0, 0.0, 0.0, R]])  # unless one at rest touches it
    assert rule.turn(at_rest, blocked, False, Limits(), yes) is not None
    left = rule.turn(at_rest, nobody, True, Limits(), yes)
    assert left is not None and left[0] > 0.0
    rule.target = np.array([0.0, -1.0])  # a detour's end, to the right: the path test is moot
    right = rule.turn(at_rest, nobody, False, Limits(), yes)
    assert right is not None and right[0] < 0.0
    assert rule.turn(at_rest, nobody, False, Limits(), lambda u: False) is None
