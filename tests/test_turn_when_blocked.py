"""Turning when blocked (:mod:`mpc_smg.control.turn_first`, "Blocked"): a robot at rest that
cannot start, a wall or a robot at rest ahead at its hard margin, turns on the spot towards the
free heading nearest its goal, and LiveNet robots that stood against a wall or another robot,
facing into it, for good reach their goals."""

from __future__ import annotations

import numpy as np
import pytest

import mpc_smg.control.make_way as make_way
from distill.fast.batch import simulate_batch
from distill.runtime import LiveNetController
from mpc_smg.control.controllers import Observation, SmgCbfController
from mpc_smg.control.safety import BrakingInvariant, with_margin
from mpc_smg.control.safety.tolerances import HARD_MARGIN
from mpc_smg.control.turn_first import (
    ESCAPE_ROOM,
    ESCAPE_STEP,
    TURN_STATUS,
    escape_heading,
    room_ahead,
    standing,
    start_room,
    turn_when_blocked,
)
from mpc_smg.metrics import compute_metrics
from mpc_smg.model.dynamics import euler_step
from mpc_smg.model.geometry import Capsules, point_distances
from mpc_smg.scenario import GoalTolerance, Limits, Scenario, scenario_from_dict
from mpc_smg.scenarios.families import sample
from mpc_smg.sensing import Sensing
from mpc_smg.sim import robot_setups

R, TOL, LIM, DT = 0.1, GoalTolerance(), Limits(), 0.1
# a wall along y = -(R + HARD_MARGIN) that ends at x = 0.5: the robot at the origin touches it
# at the hard margin, where braking lines end
WALL = Capsules(np.array([[-1.0, -(R + HARD_MARGIN)]]), np.array([[0.5, -(R + HARD_MARGIN)]]),
                np.zeros(1))
GOAL = np.array([1.0, -0.3])  # past the wall's end: the straight way to it runs into the wall
NOBODY = np.zeros((0, 5))


def _state(heading: float, speed: float = 0.0) -> np.ndarray:
    return np.array([0.0, 0.0, heading, speed])


def test_the_escape_heading_is_the_free_one_nearest_the_goal():
    aim = float(np.arctan2(GOAL[1], GOAL[0]))
    assert room_ahead(np.zeros(2), aim, R, WALL, []) == 0.0  # into the wall
    heading = escape_heading(np.zeros(2), GOAL, R, WALL, [])
    assert heading is not None
    assert room_ahead(np.zeros(2), heading, R, WALL, []) >= ESCAPE_ROOM
    assert room_ahead(np.zeros(2), heading - ESCAPE_STEP, R, WALL, []) < ESCAPE_ROOM  # the nearest
    assert heading == pytest.approx(aim + 6 * ESCAPE_STEP)  # left, along the wall


@pytest.mark.parametrize("heading", [-1.2, -0.3, 0.0, 0.4, 2.0, -2.8])
def test_the_room_is_the_braking_invariants_free_distance(heading):
    """One free distance: the rule's room is what the invariant's box sees from the walls and
    the robots at rest (clauses 1-2); a moving robot is not in it (it is the invariant's
    clause 3 or 4, not an obstacle where it stands)."""
    others = np.array([[0.25, 0.1, 1.0, 0.0, 0.1],    # at rest, ahead-left
                       [-0.3, 0.0, 0.0, 0.04, 0.1],   # at rest (within the tolerance's speed)
                       [0.0, 0.4, -1.5, 0.3, 0.1]])   # moving
    at_rest = others[:2].copy()
    at_rest[:, 3] = 0.0  # the invariant's clause 2 counts robots at speed 0 as standing
    inv = BrakingInvariant(R, WALL, DT, LIM, stopped_speed=0.0, follow_cos=0.9)
    discs = standing(others, TOL.speed)
    assert len(discs) == 2
    assert room_ahead(np.zeros(2), heading, R, WALL, discs) == inv.free_distance(
        _state(heading), at_rest, 1)


def test_a_blocked_robot_turns_towards_the_escape_heading_braking():
    u = turn_when_blocked(_state(-0.3), GOAL, R, WALL, NOBODY, TOL, LIM, DT, lambda u: True)
    assert u is not None
    assert u[0] == pytest.approx(LIM.omega_max)  # left, as fast as it may
    assert euler_step(_state(-0.3), u, DT)[3] == 0.0  # the speed stays 0


@pytest.mark.parametrize(("state", "goal", "accept", "why"), [
    (_state(0.3), GOAL, True, "its heading leaves the wall: the controller drives"),
    (_state(-0.3, 0.1), GOAL, True, "moving: the controller steers"),
    (_state(-0.3), np.array([0.03, 0.0]), True, "at its goal"),
    (_state(-0.3), GOAL, False, "the braking invariant refuses the turn"),
])
def test_no_turn_when_not_blocked(state, goal, accept, why):
    u = turn_when_blocked(state, goal, R, WALL, NOBODY, TOL, LIM, DT, lambda u: accept)
    assert u is None, why


def test_blocked_on_every_heading_it_stays():
    """A robot touched deeper than the hard margin has no free heading (as the invariant says)."""
    deep = Capsules(np.array([[-1.0, -R + 0.01]]), np.array([[1.0, -R + 0.01]]), np.zeros(1))
    assert escape_heading(np.zeros(2), GOAL, R, deep, []) is None
    assert turn_when_blocked(_state(-0.3), GOAL, R, deep, NOBODY, TOL, LIM, DT,
                                lambda u: True) is None


def test_a_robot_at_rest_ahead_blocks_as_a_wall_does():
    """Two robots touching at the hard margin, the other one ahead: turn; the same robot moving
    on is no obstacle where it stands, and the rule leaves the controller to drive."""
    ahead = np.array([[2 * R + HARD_MARGIN, 0.0, np.pi, 0.0, R]])
    goal = np.array([1.0, 0.0])  # straight through the other robot
    u = turn_when_blocked(_state(0.0), goal, R, Capsules.empty(), ahead, TOL, LIM, DT,
                          lambda u: True)
    assert u is not None and abs(u[0]) == pytest.approx(LIM.omega_max)
    heading = escape_heading(np.zeros(2), goal, R, Capsules.empty(), standing(ahead, TOL.speed))
    assert heading is not None and room_ahead(np.zeros(2), heading, R, Capsules.empty(),
                                              standing(ahead, TOL.speed)) >= ESCAPE_ROOM
    moving = ahead.copy()
    moving[0, 3] = 0.2
    assert turn_when_blocked(_state(0.0), goal, R, Capsules.empty(), moving, TOL, LIM, DT,
                             lambda u: True) is None


@pytest.mark.parametrize(("gap", "turns"), [(HARD_MARGIN, True), (HARD_MARGIN + 0.0014, True),
                                            (HARD_MARGIN + 0.0016, False), (0.02, False)])
def test_blocked_means_it_cannot_start(gap, turns):
    """Blocked is less room beyond the hard margin than braking from one step of full throttle
    needs (1.5 mm here): a robot queued behind another at the experts' 2 cm buffer can start,
    and waits its turn."""
    assert start_room(LIM, DT) == pytest.approx(0.0015)
    ahead = np.array([[2 * R + gap, 0.0, np.pi, 0.0, R]])
    u = turn_when_blocked(_state(0.0), np.array([1.0, 0.0]), R, Capsules.empty(), ahead, TOL,
                          LIM, DT, lambda u: True)
    assert (u is not None) is turns


def _stuck(scen, rollout) -> str | None:
    """What a robot away from its goal stands within 5 mm of at the end: ``wall``, ``robot``
    (checked in that order), or None."""
    centres = np.array([o.circle.center for o in scen.obstacles])
    walls = Capsules(centres, centres.copy(), np.array([o.circle.radius for o in scen.obstacles]))
    last = np.asarray(rollout.states)[-1]
    radii = np.array([a.radius for a in scen.agents])
    away = [i for i, a in enumerate(scen.agents)
            if np.linalg.norm(last[i, :2] - np.array(a.goal)) > TOL.position]
    if any(float(point_distances(last[i, :2], walls).min()) - radii[i] < 0.005 for i in away):
        return "wall"
    gaps = [np.linalg.norm(last[i, :2] - last[j, :2]) - radii[i] - radii[j]
            for i in away for j in range(len(radii)) if j != i]
    return "robot" if min(gaps, default=np.inf) < 0.005 else None


@pytest.mark.parametrize(("episode", "stuck"), [
    # robot 0 stopped 1 mm from a wall's end, 0.41 m from its goal, facing past the end where
    # its goal lies, and the network kept it facing there
    (("merge", 0, 14), "wall"),
    # two robots stopped touching at the hard margin, 0.48 m and 0.06 m from their goals (#9,
    # the case of before, succeeds without the rule since the approach floor)
    (("doorway4", 0, 24), "robot"),
])
def test_livenet_turns_where_it_stood_blocked(episode, stuck, monkeypatch: pytest.MonkeyPatch
                                              ) -> None:
    scen = sample(*episode)
    (rollout,) = simulate_batch([scen])
    assert compute_metrics(rollout, None).outcome == "success"
    monkeypatch.setattr(make_way, "turn_when_blocked", lambda *args: None)
    (without,) = simulate_batch([scen])
    assert compute_metrics(without, None).outcome == "deadlock"
    assert _stuck(scen, without) == stuck


NOISE = Sensing(position=0.01, heading=0.01, speed=0.01, delay=1)  # the (margin 5.06 cm)
BESIDE = np.array([[-0.246, 0.0, 0.0, 0.0, R]])  # at rest at its side, 4.6 cm away, facing it
DOWN = -1.8  # rad; the robot's heading: 77 degrees off the other's side, past it by 3.9 cm


def _side_by_side() -> Scenario:
    """Robot 0 at the origin, heading past robot 1 to its goal 1 m on; robot 1 beside it."""
    goal = [float(np.cos(DOWN)), float(np.sin(DOWN))]
    return scenario_from_dict({
        "name": "side-by-side", "dt": 0.2, "duration": 10.0,
        "limits": {"v_max": 0.3, "a_max": 0.1, "omega_max": 0.5},
        "goal_tolerance": {"position": 0.05, "speed": 0.05}, "obstacles": [],
        "agents": [{"start": {"x": 0.0, "y": 0.0, "theta": DOWN, "v": 0.0}, "goal": goal,
                    "radius": R},
                   {"start": {"x": -0.246, "y": 0.0, "theta": 0.0, "v": 0.0},
                    "goal": [1.0, 0.0], "radius": R}]})


@pytest.mark.parametrize("controller", [LiveNetController, SmgCbfController])
def test_blocked_is_what_the_invariant_sees_under_the_sensing_margin(controller) -> None:
    """Blocked is measured on the others as the braking invariant checks them, radii grown by
    the sensing margin: the heading clears the robot beside it as observed (by 3.9 cm) but runs
    into it as grown, so the invariant lets the robot only brake, and it turns away. Measured
    on the observed radii, the rule saw room, no robot turned, and the pair stood 4.6 cm apart
    for good (``intersection4`` #0 of seed 0 with the issue's noise and delay)."""
    setup = robot_setups(_side_by_side(), NOISE)[0]
    assert setup.sensing_margin == pytest.approx(0.0506, abs=1e-4)
    here = np.array([0.0, 0.0, DOWN, 0.0])
    assert room_ahead(here[:2], DOWN, R, Capsules.empty(),
                      standing(BESIDE, TOL.speed)) >= start_room(setup.limits, setup.dt)
    grown = with_margin(BESIDE, setup.sensing_margin, here, R)
    inv = BrakingInvariant(R, Capsules.empty(), setup.dt, setup.limits, 0.0, 0.5,
                           setup.sensing_spread)
    assert not inv.holds_after(here, np.array([0.0, setup.limits.a_max]), grown)  # can't start
    robot = controller()
    robot.reset(setup)
    u, info = robot.act(Observation(here, BESIDE.copy()))
    assert info.solver_status == TURN_STATUS
    assert u[0] > 0.0  # away from it: its side is on the right of the heading
    assert euler_step(here, u, setup.dt)[3] == 0.0  # on the spot
