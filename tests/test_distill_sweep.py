"""``smg sweep`` with a distilled controller: its episodes run on the fast path, in this process
(:meth:`distill.plugin.DistilledPlugin.rollout_batch`), with the rows a per-episode run gives."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from distill.fast import FastLiveNetController
from distill.plugin import LIVENET
from mpc_smg.control.safety import Spread
from mpc_smg.errors import ParamsError
from mpc_smg.scenarios.families import sample
from mpc_smg.sensing import Sensing
from mpc_smg.sim import robot_setups
from mpc_smg.sweep import EpisodeTask, run_episode_task
from mpc_smg.sweep.runner import runs_batched
from tests._cli import smg


def _task(family: str, index: int, **changes) -> EpisodeTask:
    return EpisodeTask(family, 0, index, "livenet", **changes)


def test_the_distilled_plugins_run_their_sweeps_batched():
    assert runs_batched("livenet") and runs_batched("barriernet")
    assert not runs_batched("smg-cbf")


def test_batched_rows_are_the_fast_path_run_episode_by_episode():
    tasks = [_task("doorway", 0), _task("doorway", 1), _task("intersection", 0)]
    rows = list(LIVENET.rollout_batch(tasks))
    assert [(r["family"], r["index"]) for r in rows] == [t.key for t in tasks]
    for task, row in zip(tasks, rows, strict=True):
        alone = run_episode_task(EpisodeTask(task.family, 0, task.index, "livenet",
                                             options={"runtime": "fast"}))
        assert set(row) == set(alone)
        assert row["error"] is None and row["outcome"] == alone["outcome"]
        assert row["steps"] == alone["steps"]
        assert math.isclose(row["makespan"], alone["makespan"])
        assert math.isclose(row["min_clearance"], alone["min_clearance"], abs_tol=1e-9)
        assert row["scenario"] == alone["scenario"]


def test_noisy_episodes_run_on_the_reference_path_and_a_broken_one_is_recorded():
    noisy = _task("doorway", 0, sensing=Sensing(position=0.01, delay=1).to_dict())
    broken = _task("doorway", 0, options={"model": "/nonexistent/livenet.npz"})
    rows = {(r["index"], r["error"] is None): r for r in LIVENET.rollout_batch([noisy, broken])}
    reference = run_episode_task(noisy)
    assert rows[(0, True)]["outcome"] == reference["outcome"]
    assert rows[(0, True)]["makespan"] == reference["makespan"]
    assert rows[(0, False)]["outcome"] == "error"
    assert "nonexistent" in rows[(0, False)]["error"]


def test_an_episode_that_raises_in_a_batch_loses_only_itself():
    good, bad = _task("doorway", 0), _task("nosuch", 0)
    rows = {r["family"]: r for r in LIVENET.rollout_batch([good, bad])}
    assert rows["doorway"]["error"] is None and rows["doorway"]["outcome"] == "success"
    assert rows["nosuch"]["outcome"] == "error" and "nosuch" in rows["nosuch"]["error"]
    broken = _task("doorway", 1, options={"model": "/nonexistent/livenet.npz"})
    (row,) = LIVENET.rollout_batch([broken])
    assert row["outcome"] == "error" and row["n_robots"] == 2  # its scenario was built


def test_the_fast_path_refuses_a_sensing_model_it_does_not_have():
    setup = robot_setups(sample("doorway", 0, 0))[0]
    ctrl = FastLiveNetController()
    for change in ({"observation_delay": 1}, {"sensing_margin": 0.05},
                   {"sensing_spread": Spread(speed=0.03)}):
        with pytest.raises(ParamsError, match="runtime fast has no sensing model"):
            ctrl.reset(dataclasses.replace(setup, **change))


def test_a_livenet_sweep_writes_its_rows(tmp_path):
    """The quick form of docs/sweeps.md's LiveNet sweep."""
    out = tmp_path / "sw"
    res = smg("sweep", "--family", "doorway,doorway3", "--episodes", "2", "--controller",
              "livenet", "--out", str(out))
    assert res.exit_code == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["all"]["episodes"] == 4
    assert summary["all"]["collision_rate"] == 0.0
