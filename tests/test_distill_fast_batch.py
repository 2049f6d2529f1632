"""Batched rollouts (:func:`distill.fast.batch.simulate_batch`) reproduce the per-episode
closed loop of the fast controllers (:func:`mpc_smg.sim.simulate`) to 1e-9."""

from __future__ import annotations

import numpy as np
import pytest

from distill.fast import FastBarrierNetController, FastLiveNetController
from distill.fast.batch import batch_metrics, simulate_batch
from mpc_smg.control.turn_first import TURN_STATUS
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import Scenario
from mpc_smg.scenarios import get_scenario, get_suite
from mpc_smg.scenarios.families import sample
from mpc_smg.sim import simulate


@pytest.mark.parametrize(("kind", "suite", "picks"),
                         # both halves of doorway-28 (x -1.0, -0.5); #14 and #15 had a step whose
                         # stage QPs were one problem on one path and two on the other (round-off
                         # of the forward pass, before SAME_QP_TOL): QP counts 4 and 3
                         [("livenet", "doorway-28", (0, 9, 14, 15, 18, 27)),
                          ("barriernet", "intersection-9", (0, 1))])
def test_batched_rollouts_reproduce_the_per_episode_ones(kind: str, suite: str,
                                                         picks: tuple[int, ...]) -> None:
    configurations = get_suite(suite)
    scens = [configurations[i][1] for i in picks]
    scens.append(scens[0])  # a repeated configuration: its set-up comes from the cache
    lengths = _compare(scens, kind)
    assert len(lengths) > 1, "episodes of different lengths finish at different steps"


def test_batched_rollouts_make_way_as_the_per_episode_ones() -> None:
    """``doorway3`` #2 and #999 of seed 0: a robot parked at its goal makes way, turning on the
    spot first (:mod:`distill.runtime`'s ``making_way``), in both closed loops alike."""
    for index in (2, 999):
        scen = sample("doorway3", 0, index)
        _compare([scen], "livenet")
        (rollout,) = simulate_batch([scen])
        assert any(e["making_way"] for step in rollout.extras for e in step)
        assert TURN_STATUS in rollout.solver_status


def _compare(scens: list[Scenario], kind: str) -> set[int]:
    """Assert each batched rollout is the per-episode one; returns the episodes' lengths."""
    ctrl = FastLiveNetController if kind == "livenet" else FastBarrierNetController
    batched = simulate_batch(scens, kind=kind)
    lengths = set()
    for scen, got in zip(scens, batched, strict=True):
        want = simulate(scen, [ctrl() for _ in scen.agents])
        lengths.add(want.n_steps)
        assert got.states.shape == want.states.shape, scen.name
        np.testing.assert_allclose(got.states, want.states, rtol=0, atol=1e-9, err_msg=scen.name)
        np.testing.assert_allclose(got.controls, want.controls, rtol=0, atol=1e-9,
                                   err_msg=scen.name)
        np.testing.assert_array_equal(got.fallback, want.fallback, err_msg=scen.name)
        assert got.solver_status.tolist() == want.solver_status.tolist()
        for key in ("qp_solves", "making_way"):
            assert [[e[key] for e in step] for step in got.extras] == [
                [e[key] for e in step] for step in want.extras], key
        m_got, m_want = compute_metrics(got, None), compute_metrics(want, None)
        assert (m_got.outcome, m_got.makespan) == (m_want.outcome, m_want.makespan)
    return lengths


def test_batch_metrics_and_one_map() -> None:
    scen = get_scenario("doorway")
    (m,) = batch_metrics([scen])
    assert m.outcome == compute_metrics(simulate(scen, [FastLiveNetController()
                                                        for _ in scen.agents]), None).outcome
    assert simulate_batch([]) == []
    with pytest.raises(ValueError, match="is not on doorway's map"):
        simulate_batch([scen, get_scenario("intersection")])
