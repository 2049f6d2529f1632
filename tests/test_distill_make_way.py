"""LiveNet makes way as the expert does (:mod:`mpc_smg.control.make_way`): the detour becomes
the features' path and goal, and the turn on the spot is the braking invariant's to accept.

``doorway3`` #0 of seed 0: a robot parks at its goal while another waits behind it; without
making way both stay there (the LiveNet shipped before making way lost 145 of 1,000 ``doorway3``
episodes that way; with that file the replay was #2, on which the model retrained with the
crowds deadlocks even making way: one of its 14 ``doorway3`` failures of 1,000)."""

from __future__ import annotations

import numpy as np
import pytest

import distill.fast.batch as batch
from distill.fast.batch import simulate_batch
from distill.features import held_at_goal
from distill.runtime import BarrierNetController, LiveNetController
from mpc_smg.control.turn_first import TURN_STATUS
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import GoalTolerance
from mpc_smg.scenarios.families import sample
from mpc_smg.sim import simulate

EPISODE = ("doorway3", 0, 0)


def _made_way(rollout) -> bool:
    return any(e["making_way"] for step in rollout.extras for e in step)


def test_livenet_makes_way_where_it_deadlocked(monkeypatch: pytest.MonkeyPatch) -> None:
    scen = sample(*EPISODE)
    (rollout,) = simulate_batch([scen])
    assert compute_metrics(rollout, None).outcome == "success"
    assert _made_way(rollout) and TURN_STATUS in rollout.solver_status
    monkeypatch.setattr(batch, "making_way", lambda *args: None)
    (without,) = simulate_batch([scen])
    assert compute_metrics(without, None).outcome == "deadlock"
    assert not _made_way(without)


def test_the_reference_runtime_makes_way_too() -> None:
    scen = sample(*EPISODE)
    rollout = simulate(scen, [LiveNetController() for _ in scen.agents])
    assert compute_metrics(rollout, None).outcome == "success"
    assert _made_way(rollout) and TURN_STATUS in rollout.solver_status


def test_barriernet_makes_no_way() -> None:
    """The ablation without liveness makes no way, as MPC-CBF makes none."""
    scen = sample(*EPISODE)
    controllers = [BarrierNetController() for _ in scen.agents]
    rollout = simulate(scen, controllers)
    assert all(c.way is None for c in controllers)
    assert not _made_way(rollout) and TURN_STATUS not in rollout.solver_status


@pytest.mark.parametrize(("goal", "held"), [
    ((0.0, 0.07), True),     # abreast, 7 cm to the left: the goal cap stops it there
    ((-0.06, 0.0), True),    # 6 cm behind
    ((0.03, 0.02), True),    # just ahead: less than the tolerance to drive
    ((0.3, 0.05), False),    # ahead on its way: drive on
    ((0.0, 0.3), False),     # abreast but beyond the cap's reach: no cap
])
def test_held_at_goal(goal: tuple[float, float], held: bool) -> None:
    """The distilled controllers' "path done" for the turn on the spot: the goal cap leaves the
    robot less than the goal tolerance (5 cm) to drive towards its goal."""
    state = np.array([0.0, 0.0, 0.0, 0.0])
    assert held_at_goal(state, np.array(goal), GoalTolerance()) is held
