"""The reference's floor at the goal (:func:`distill.features.approach_floor`): a distilled robot
at rest short of its goal drives on, on every runtime, and only the box decides how far."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _distill_models import random_arrays

from distill.export import load_model, save_model
from distill.fast import FastBarrierNetController, FastLiveNetController
from distill.fast.batch import simulate_batch
from distill.features import GOAL_CAP_REACH, FeatureSpec, approach_floor
from distill.qp_spec import QpSpec
from distill.runtime import BarrierNetController, LiveNetController
from mpc_smg.control.safety import SafetySpec
from mpc_smg.control.turn_first import TURN_FIRST
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import GoalTolerance, Limits, Scenario, scenario_from_dict
from mpc_smg.sim import simulate

TOL, LIM = GoalTolerance(), Limits()
REACH = GOAL_CAP_REACH * TOL.position


def _floor(v: float, distance: float, bearing: float) -> float:
    return approach_floor(v, distance * math.cos(bearing), distance * math.sin(bearing),
                          TOL.position, REACH, TOL.speed, LIM.a_max)


@pytest.mark.parametrize(("v", "distance", "bearing", "floored"), [
    (0.0, 0.07, 0.0, True),  # at rest 7 cm short, the goal straight ahead
    (TOL.speed, 0.09, -0.7, True),  # as fast as "at rest" allows, the goal 40 degrees off
    (0.0, REACH, 0.0, True),  # at the goal cap's reach
    (TOL.speed + 1e-3, 0.07, 0.0, False),  # moving: the network's approach
    (0.0, TOL.position, 0.0, True),  # on the tolerance's edge: not yet at the goal
    (0.0, TOL.position - 1e-3, 0.0, False),  # within the tolerance: parked, the box holds it
    (0.0, REACH + 1e-3, 0.0, False),  # beyond the goal cap's reach
    (0.0, 0.07, TURN_FIRST + 1e-3, False),  # the goal beside: the turn on the spot first
    (0.0, 0.07, math.pi, False),  # the goal behind
])
def test_the_floor_acts_at_rest_short_of_a_goal_ahead_within_the_caps_reach(
        v: float, distance: float, bearing: float, floored: bool) -> None:
    assert _floor(v, distance, bearing) == (LIM.a_max if floored else -math.inf)


def _idle_model(tmp_path: Path, kind: str) -> Path:
    """A network that asks for nothing anywhere (``u_ref = 0``): the resting point that the
    shipped network has 5-8 cm short of a goal, everywhere."""
    heads = ["ref", "obstacle", "liveness"] if kind == "livenet" else ["ref", "obstacle"]
    spec = FeatureSpec()
    arrays = random_arrays(spec, len(heads), 0)
    arrays["heads.W2"] = np.zeros_like(arrays["heads.W2"])
    arrays["heads.b2"] = np.array([0.0, 0.0] + [20.0] * (2 * len(heads) - 2))
    return save_model(tmp_path / f"idle-{kind}.npz", kind, arrays, spec,
                      QpSpec(liveness=kind == "livenet"), SafetySpec(), heads,
                      {"note": "a test model whose reference asks for nothing"})


def _short_of_goal(distance: float, bearing: float = 0.0, parked: bool = False) -> Scenario:
    """A robot at rest ``distance`` short of its goal, the goal ``bearing`` off its heading;
    with ``parked``, a second robot stands at its own goal just ahead of it, on the way."""
    agents = [{"start": {"x": -distance * math.cos(bearing), "y": -distance * math.sin(bearing),
                         "theta": 0.0, "v": 0.0}, "goal": [0.0, 0.0]}]
    if parked:  # 3 cm in front of the first robot, over its goal
        agents.append({"start": {"x": 0.23 - distance, "y": 0.0, "theta": 0.0, "v": 0.0},
                       "goal": [0.23 - distance, 0.0]})
    return scenario_from_dict({"name": "short of the goal", "duration": 6.0, "agents": agents})


RUNTIMES = {"livenet": (LiveNetController, FastLiveNetController),
            "barriernet": (BarrierNetController, FastBarrierNetController)}


def _runs(scen: Scenario, model: Path, kind: str) -> list:
    """The reference (its exact QP solver), the fast per-robot and the batched closed loops of
    one episode."""
    mf = load_model(model)
    reference, fast = RUNTIMES[kind]
    runs = [simulate(scen, [reference(backend="exact", model=mf) for _ in scen.agents]),
            simulate(scen, [fast(model=mf) for _ in scen.agents])]
    runs += simulate_batch([scen], mf, kind)
    for other in runs[1:]:
        np.testing.assert_allclose(other.states, runs[0].states, rtol=0, atol=1e-9)
    return runs


@pytest.mark.parametrize("kind", ["livenet", "barriernet"])
def test_a_robot_at_rest_short_of_its_goal_drives_on_whatever_its_network_asks(
        tmp_path: Path, kind: str) -> None:
    """7 cm short, the goal ahead: the floor drives it in (without the floor the idle network
    stays there: a deadlock); the goal cap stops it at the goal, not past it."""
    for run in _runs(_short_of_goal(0.07, 0.3), _idle_model(tmp_path, kind), kind):
        assert compute_metrics(run, None).outcome == "success"
        assert float(np.linalg.norm(run.states[-1, 0, :2])) < TOL.position
        assert run.states[:, 0, 0].max() <= 1e-9  # never past the goal along the heading


def test_beyond_the_caps_reach_the_network_drives(tmp_path: Path) -> None:
    """20 cm short, the idle network keeps the robot where it is: the floor is no
    controller of its own, only the end of the approach."""
    for run in _runs(_short_of_goal(0.2), _idle_model(tmp_path, "livenet"), "livenet"):
        assert compute_metrics(run, None).outcome != "success"
        assert float(np.abs(run.states[:, 0, :2] - run.states[0, 0, :2]).max()) == 0.0


def test_a_robot_beside_its_goal_turns_first_then_drives_on(tmp_path: Path) -> None:
    """7 cm away with the goal abeam: the turn on the spot faces the goal, then the floor
    drives the robot in (LiveNet: BarrierNet has no turn)."""
    for run in _runs(_short_of_goal(0.07, math.pi / 2), _idle_model(tmp_path, "livenet"),
                     "livenet"):
        assert compute_metrics(run, None).outcome == "success"


def test_the_box_decides_how_far_a_floored_robot_drives(tmp_path: Path) -> None:
    """A robot at rest 8 cm short of its goal, with a robot parked over that goal 3 cm ahead of
    it: the floor asks for full throttle, the braking invariant's box (clause 2, a stopped robot
    ahead) lets it drive up to its hard margin and no further."""
    scen = _short_of_goal(0.08, parked=True)
    for run in _runs(scen, _idle_model(tmp_path, "livenet"), "livenet"):
        gap = np.linalg.norm(run.states[:, 1, :2] - run.states[:, 0, :2], axis=1) - 0.2
        assert gap[0] == pytest.approx(0.03)
        assert 0.0 < gap.min() < 0.01  # drove on (the idle network alone stays), never touched
