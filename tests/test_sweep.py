"""``smg sweep``: Wilson intervals, families, sensing noise and delay, resume, bad input."""

from __future__ import annotations

import json
import math
import socket

import numpy as np
import pytest

from mpc_smg.control.controllers.base import Observation, RobotSetup, StepInfo
from mpc_smg.control.safety import (
    brake_safe_start,
    observation_spread,
    sensing_margin,
    with_margin,
)
from mpc_smg.control.safety.sensing import EXACT
from mpc_smg.errors import ScenarioError
from mpc_smg.scenarios import doorway
from mpc_smg.scenarios.families import (
    FAMILIES,
    build,
    family_id,
    parking_room,
    rotate,
    sample,
)
from mpc_smg.sensing import Sensing, perceive, predict_forward
from mpc_smg.sim import robot_setups, simulate
from mpc_smg.sweep import EpisodeTask, SweepFolder, SweepRequest, run_sweep, wilson_interval
from mpc_smg.sweep import runner as sweep_runner
from mpc_smg.sweep.store import SCHEMA_FIELDS
from tests._cli import smg


# Wilson intervals -------------------------------------------------------------------------------
@pytest.mark.parametrize(("k", "n", "low", "high"), [
    (0, 10, 0.0, 0.2775),          # upper bound z^2 / (n + z^2)
    (10, 10, 0.7225, 1.0),
    (5, 10, 0.2366, 0.7634),
    (1, 4, 0.0456, 0.6994),
    (95, 100, 0.8883, 0.9785),
])
def test_wilson_interval_matches_hand_values(k, n, low, high):
    """Values worked out by hand to four places (and as R's binom.confint tabulates them)."""
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=6e-5) and hi == pytest.approx(high, abs=6e-5)


def test_wilson_interval_rejects_impossible_counts():
    for k, n in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError):
            wilson_interval(k, n)


# Families ----------------------------------------------------------------------------------
def test_every_family_is_reproducible_from_its_seed_and_varies_with_it():
    for name, family in FAMILIES.items():
        a, b = sample(name, 3, 7), sample(name, 3, 7)
        assert a.model_dump() == b.model_dump(), name
        assert a.n_agents in family.robots, name
        assert sample(name, 3, 8).model_dump() != a.model_dump(), name
        assert sample(name, 4, 7).model_dump() != a.model_dump(), name
        starts = a.initial_states()
        gaps = np.linalg.norm(starts[:, None, :2] - starts[None, :, :2], axis=2)
        assert gaps[~np.eye(a.n_agents, dtype=bool)].min() > 0.3, name  # no overlap at t = 0
        assert parking_room(a), name


def test_starts_that_are_not_brake_safe_are_redrawn():
    """The braking invariant's premise: a queued robot drawn too fast behind a stopped one is
    redrawn (intersection4 draws such starts about one time in six)."""
    raw = [build("intersection4", np.random.default_rng([0, family_id("intersection4"), i]))
           for i in range(40)]
    assert sum(not brake_safe_start(s) for s in raw) >= 3
    assert all(brake_safe_start(sample("intersection4", 0, i)) for i in range(40))


def test_goals_without_room_to_park_are_redrawn():
    tight = doorway().with_overrides(agents=[
        {"start": {"x": -1.0, "y": 0.5}, "goal": [2.0, 0.0], "radius": 0.1},
        {"start": {"x": -1.0, "y": -0.5}, "goal": [2.0, 0.29], "radius": 0.1}])
    assert not parking_room(tight)
    assert parking_room(tight.with_overrides(agents=[
        {"start": {"x": -1.0, "y": 0.5}, "goal": [2.0, 0.0], "radius": 0.1},
        {"start": {"x": -1.0, "y": -0.5}, "goal": [2.0, 0.31], "radius": 0.1}]))


def test_family_ids_are_stable_numbers_so_seeds_mean_the_same_everywhere():
    assert (family_id("doorway"), family_id("platoon")) == (0xC5E26F27, 0x45D91E68)  # CRC-32
    assert len({family_id(f) for f in FAMILIES}) == len(FAMILIES)


def test_rotation_turns_map_and_robots_together():
    scen = doorway()
    turned = rotate(scen, math.pi / 2)
    x0, t0 = scen.initial_states(), turned.initial_states()
    assert np.allclose(t0[:, 0], -x0[:, 1]) and np.allclose(t0[:, 1], x0[:, 0])
    assert np.allclose(t0[:, 2], x0[:, 2] + math.pi / 2)
    assert np.allclose(turned.goals(), scen.goals()[:, ::-1] * [-1, 1])
    caps, tcaps = scen.capsules(), turned.capsules()
    assert np.allclose(tcaps.start, caps.start[:, ::-1] * [-1, 1])


def test_an_episode_record_names_the_scenario_its_seed_rebuilds():
    task = EpisodeTask("merge", 5, 2, "smg-cbf")
    assert task.scenario().model_dump() == sample("merge", 5, 2).model_dump()
    assert task.scenario().name == "merge-s5-00002"


# Sensing -----------------------------------------------------------------------------------
def test_noise_is_seeded_and_of_the_requested_scale():
    states = np.tile([1.0, 2.0, 0.5, 0.2], (3, 1))
    sensing = Sensing(position=0.01, heading=0.02, speed=0.03)
    a = perceive(states, sensing, np.random.default_rng(5))
    b = perceive(states, sensing, np.random.default_rng(5))
    assert a.shape == (3, 3, 4) and np.array_equal(a, b)
    many = perceive(np.tile(states, (2000, 1, 1)), sensing, np.random.default_rng(1))
    err = (many - states).reshape(-1, 4)
    assert np.allclose(err.std(axis=0), [0.01, 0.01, 0.02, 0.03], rtol=0.05)
    assert np.allclose(err.mean(axis=0), 0.0, atol=3e-4)
    slow = perceive(np.zeros((2, 4)), Sensing(speed=0.1), np.random.default_rng(0))
    assert slow[..., 3].min() == 0.0  # observed speeds are clipped at 0
    assert np.array_equal(perceive(states, Sensing(), np.random.default_rng(0))[1], states)


@pytest.mark.parametrize("field", ["position", "heading", "speed"])
def test_negative_or_non_finite_noise_is_refused(field):
    for bad in (-0.01, math.nan, math.inf):
        with pytest.raises(ScenarioError, match=field.replace("position", "pos")):
            Sensing(**{field: bad})
    with pytest.raises(ScenarioError, match="--delay"):
        Sensing(delay=-1)


def test_sensing_margin_by_hand_and_only_on_robot_radii():
    assert sensing_margin(0, 0, 0, 0, 0.2, 0.3, 0.1, 0.5) == 0.0
    assert sensing_margin(0.01, 0.01, 0.01, 1, 0.2, 0.3, 0.1, 0.5) == pytest.approx(
        3 * (0.01 + 0.4 * (0.01 + 0.3 * 0.01)) + 0.5 * (0.1 + 0.3 * 0.5) * 0.2**2)  # 5.06 cm
    others = np.array([[1.0, 2.0, 0.0, 0.1, 0.1, 7.0], [0.0, 0.23, 0.0, 0.1, 0.1, 8.0]])
    grown = with_margin(others, 0.05, np.array([0.0, 0.0, 0.0, 0.2]), 0.1)
    # far: the full margin; 3 cm apart: what is left of the gap (less the hard margin)
    assert np.allclose(grown, [[1.0, 2.0, 0.0, 0.1, 0.15, 7.0], [0.0, 0.23, 0.0, 0.1, 0.129, 8.0]])
    assert others[0, 4] == 0.1  # the observation itself is left alone
    setups = robot_setups(doorway(), Sensing(position=0.01, delay=1))
    assert setups[0].sensing_margin == pytest.approx(
        sensing_margin(0.01, 0, 0, 1, 0.2, 0.3, 0.1, 0.5))
    assert setups[0].observation_delay == 1
    assert setups[0].sensing_spread == observation_spread(0.0, 0.0, 1, 0.2, 0.1)  # 0.02 m/s
    assert robot_setups(doorway())[0].sensing_margin == 0.0
    assert robot_setups(doorway())[0].sensing_spread == EXACT


def test_speed_noise_alone_no_longer_brings_livenet_robots_into_contact():
    """``intersection4`` #3 of seed 0 with 1 cm/s of speed noise: two robots crossing, each
    seeing the other slower than it was, braked too late (-7.3 mm) while the checks took the
    observed speeds for true; with the observation spread they do not touch."""
    from distill.runtime import LiveNetController
    from mpc_smg.metrics import compute_metrics

    task = EpisodeTask("intersection4", 0, 3, "livenet", sensing={"speed": 0.01})
    scen = task.scenario()
    rollout = simulate(scen, [LiveNetController() for _ in scen.agents],
                       sensing=Sensing(speed=0.01), sensing_seed=task.sensing_seed)
    metrics = compute_metrics(rollout, None)
    assert not metrics.collision
    assert min(a.min_clearance for a in metrics.per_agent) >= 0.0


def test_a_delayed_observation_is_moved_on_by_its_observed_velocity():
    others = np.array([[1.0, 2.0, math.pi / 2, 0.3, 0.1], [0.0, 0.0, 0.0, 0.0, 0.1]])
    now = predict_forward(others, 2, 0.2)
    assert np.allclose(now, [[1.0, 2.12, math.pi / 2, 0.3, 0.1], [0.0, 0.0, 0.0, 0.0, 0.1]])
    assert predict_forward(others, 0, 0.2) is others


class _Recorder:
    """Drives straight at constant speed and keeps every observation."""

    name = "recorder"

    def reset(self, setup: RobotSetup) -> None:
        self.seen: list[Observation] = []

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        self.seen.append(obs)
        return np.array([0.0, 0.05]), StepInfo()


def test_delay_shows_each_robot_the_others_as_they_were_and_itself_as_it_is():
    scen = doorway(duration=2.0)
    ctrls = [_Recorder(), _Recorder()]
    rollout = simulate(scen, ctrls, sensing=Sensing(delay=2))
    for t, obs in enumerate(ctrls[0].seen):
        assert np.array_equal(obs.state, rollout.states[t, 0])
        assert np.array_equal(obs.others[0, :4], rollout.states[max(t - 2, 0), 1])
        assert obs.others[0, 4] == scen.agents[1].radius
    exact = [_Recorder(), _Recorder()]
    simulate(scen, exact)
    assert np.array_equal(exact[1].seen[5].others[0, :4], rollout.states[5, 0])


def test_the_noise_of_an_episode_is_fixed_by_its_seed():
    scen = doorway(duration=1.0)
    noisy = Sensing(position=0.01, heading=0.01, speed=0.01)
    runs = []
    for seed in (3, 3, 4):
        ctrls = [_Recorder(), _Recorder()]
        simulate(scen, ctrls, sensing=noisy, sensing_seed=seed)
        runs.append(np.array([o.others for o in ctrls[0].seen]))
    assert np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[0], runs[2])


# Runner and folder ----------------------------------------------------------------------------
def _fake_record(task: EpisodeTask) -> dict:
    record = {k: None for k in SCHEMA_FIELDS}
    record.update(family=task.family, index=task.index, seed=task.seed, n_robots=2,
                  controller=task.controller, outcome="success" if task.index % 3 else "timeout",
                  makespan=10.0, solo_bound=8.0, makespan_ratio=1.25, min_clearance=0.05,
                  fallback_steps=task.index, fallback_counts=json.dumps({"NONE": 10}),
                  steps=50, wall_s=0.0)
    return record


def _request(episodes: int) -> SweepRequest:
    return SweepRequest(("doorway", "merge"), episodes, 0, "smg-cbf", None, False, {}, None,
                        Sensing().to_dict())


def test_an_interrupted_sweep_resumes_without_repeating_or_losing_an_episode(tmp_path,
                                                                              monkeypatch):
    calls: list[tuple[str, int]] = []

    def fake(task: EpisodeTask) -> dict:
        calls.append(task.key)
        return _fake_record(task)

    monkeypatch.setattr(sweep_runner, "run_episode_task", fake)
    folder = SweepFolder(tmp_path / "sw")

    def interrupt_after_three(done, total, record):
        if record is not None and len(calls) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(_request(4), folder, None, interrupt_after_three)
    assert len(folder.done()) == 3
    keys = run_sweep(_request(4), folder, None)
    assert sorted(calls) == sorted(set(calls)) and len(calls) == 8
    assert set(keys) == folder.done() and len(keys) == 8
    run_sweep(_request(5), folder, None)  # more episodes later: only the new ones run
    assert len(calls) == 10 and len(folder.done()) == 10
    assert not list((tmp_path / "sw" / "episodes").glob(".*"))
    rows = folder.load(keys)
    assert [(r["family"], r["index"]) for r in rows] == keys


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in stderr, stderr
    return lines[0]


@pytest.mark.parametrize(("args", "field"), [
    (["--family", "doorway,nosuch", "--episodes", "2"], "--family"),
    (["--family", "doorway", "--episodes", "0"], "--episodes"),
    (["--family", "doorway", "--episodes", "2", "--noise-pos", "-0.01"], "--noise-pos"),
    (["--family", "doorway", "--episodes", "2", "--noise-heading", "-1"], "--noise-heading"),
    (["--family", "doorway", "--episodes", "2", "--delay", "-1"], "--delay"),
    (["--family", "doorway", "--episodes", "2", "--controller", "nosuch"], "controller"),
    (["--family", "doorway", "--episodes", "2", "--workers", "-1"], "--workers"),
])
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, args, field):
    out = tmp_path / "sw"
    res = smg("sweep", *args, "--out", str(out))
    assert res.exit_code == 2
    assert field in _one_error_line(res.stderr)
    assert list(tmp_path.iterdir()) == []


def test_an_unreachable_scheduler_is_one_line_exit_2_and_nothing_written(tmp_path,
                                                                         monkeypatch):
    from mpc_smg import dask_pool

    monkeypatch.setattr(dask_pool, "CONNECT_TIMEOUT_S", 1)
    res = smg("sweep", "--family", "doorway", "--episodes", "1", "--scheduler",
              f"tcp://127.0.0.1:{_free_port()}", "--out", str(tmp_path / "sw"))
    assert res.exit_code == 2
    assert "--scheduler" in _one_error_line(res.stderr)
    assert list(tmp_path.iterdir()) == []


def test_a_sweep_writes_rows_summary_and_figures_and_refuses_another_config(tmp_path):
    """The quick form of docs/sweeps.md's first command (one real episode, in this process)."""
    out = tmp_path / "sw"
    res = smg("sweep", "--family", "doorway", "--episodes", "1", "--workers", "0",
              "--out", str(out))
    assert res.exit_code == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    for group in (summary["all"], summary["families"]["doorway"], summary["robots"]["2"]):
        assert group["episodes"] == 1
        for outcome in ("success", "collision", "deadlock", "timeout"):
            assert {f"{outcome}_rate", f"{outcome}_rate_low", f"{outcome}_rate_high"} <= set(group)
    assert summary["all"]["success_rate"] == 1.0
    assert summary["all"]["makespan_ratio"]["median"] >= 1.0
    for name in ("episodes.parquet", "summary.md", "sweep.json", "figures/rates.png",
                 "figures/makespan_ratio.png", "figures/clearance.png"):
        assert (out / name).is_file(), name
    import pyarrow.parquet as pq

    row = pq.read_table(out / "episodes.parquet").to_pylist()[0]
    assert json.loads(row["scenario"]) == sample("doorway", 0, 0).model_dump(mode="json")
    res = smg("sweep", "--family", "doorway", "--episodes", "1", "--workers", "0",
              "--noise-pos", "0.01", "--out", str(out))
    assert res.exit_code == 2 and "sensing" in _one_error_line(res.stderr)
