"""Two LiveNet deadlocks under the issue's sensing noise and delay (1 cm, 0.01 rad, 0.01 m/s,
one step; seed 0), replayed with the rule that ends each and without it (docs/sweeps.md,
"Noisy standoffs"). Each robot's view is its own draw of the noise, so the rules live where a
robot's view enters: what "blocked" means to the turn rule, and how long a first-sight order is
kept."""

from __future__ import annotations

import pytest

import distill.features as features
import mpc_smg.control.make_way as make_way
from distill.runtime import LiveNetController
from mpc_smg.control.controllers.base import RobotSetup
from mpc_smg.metrics import compute_metrics
from mpc_smg.model.liveness import RoleBook, kept_conflicts
from mpc_smg.sensing import Sensing
from mpc_smg.sim import robot_setups, simulate
from mpc_smg.sweep.episode import EpisodeTask

NOISE = {"position": 0.01, "heading": 0.01, "speed": 0.01, "delay": 1}


def _outcome(family: str, index: int) -> str:
    task = EpisodeTask(family, 0, index, "livenet", sensing=NOISE)
    scen = task.scenario()
    rollout = simulate(scen, [LiveNetController() for _ in scen.agents],
                       sensing=Sensing(**NOISE), sensing_seed=task.sensing_seed)
    return compute_metrics(rollout, None).outcome


def test_a_robot_blocked_by_the_margin_turns_away(monkeypatch: pytest.MonkeyPatch) -> None:
    """``intersection4`` #0: robot 1 at rest, 4.6 cm from robot 3 at rest beside it, with a
    heading that cleared robot 3 as observed and ran into it as the invariant grows it."""
    assert _outcome("intersection4", 0) == "success"
    observed = make_way.turn_when_blocked

    def on_observed_radii(state, goal, radius, walls, others, *rest):  # type: ignore[no-untyped-def]
        others = others.copy()
        others[:, 4] = radius  # every robot here has the same radius: the observed one
        return observed(state, goal, radius, walls, others, *rest)

    monkeypatch.setattr(make_way, "turn_when_blocked", on_observed_radii)
    assert _outcome("intersection4", 0) == "deadlock"


def test_a_pair_both_yielding_decides_again_once_settled(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """``doorway3`` #24: robots 0 and 2 each yielded to the other from the first step and
    stopped 13 cm apart; once both are slower than the floor, the pair is decided afresh."""
    assert _outcome("doorway3", 24) == "success"

    def kept_for_good(*args, settle=False, **kwargs):  # type: ignore[no-untyped-def]
        return kept_conflicts(*args, **kwargs)

    monkeypatch.setattr(features, "kept_conflicts", kept_for_good)
    assert _outcome("doorway3", 24) == "deadlock"


def test_exact_observations_keep_every_order() -> None:
    """With exact observations the books agree by construction: nothing is decided afresh."""
    rows = {0: (0.0, 0.0, 0.0, 0.0, 0.1), 1: (0.5, -0.5, 1.5707963, 0.0, 0.1)}
    for settle, first in ((False, True), (True, False)):
        book = RoleBook()
        book.first = {(0, 1): True}
        kept_conflicts(book, rows, 0, 0.05, lambda a, b, c: False, settle=settle)
        assert book.goes_first(0, 1) is first


@pytest.mark.parametrize(("sensing", "exact"), [
    (Sensing(), True), (Sensing(delay=1), False), (Sensing(speed=0.01), False),
    (Sensing(position=0.01), False), (Sensing(heading=0.01), False),
])
def test_a_setup_knows_whether_its_observations_are_exact(sensing: Sensing, exact: bool
                                                          ) -> None:
    scen = EpisodeTask("doorway", 0, 0, "livenet").scenario()
    setup: RobotSetup = robot_setups(scen, sensing)[0]
    assert setup.exact_observations is exact
