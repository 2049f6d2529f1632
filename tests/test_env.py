"""The PettingZoo environment: PettingZoo's own API and seed checks, the observation's slots,
the reward, termination and truncation, the parked robots, render and the rollout."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from mpc_smg.env import (
    OWN_SIZE,
    SLOT_SIZE,
    ObservationSpec,
    RewardWeights,
    StartNoise,
    parallel_env,
)
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import scenario_from_dict

ROOT = Path(__file__).resolve().parents[1]


def _scene(agents: list[dict], duration: float = 4.0, obstacles: list | None = None):
    return scenario_from_dict({"name": "probe", "duration": duration, "agents": agents,
                               "obstacles": obstacles or []})


@pytest.mark.parametrize("scenario", ["doorway", "intersection"])
def test_pettingzoo_parallel_api(scenario):
    parallel_api_test(parallel_env(scenario), num_cycles=100)


def test_pettingzoo_seed_test():
    parallel_seed_test(lambda: parallel_env(["doorway", "intersection"]))


def test_scenes_of_one_environment_need_the_same_robots():
    from mpc_smg.errors import ScenarioError

    with pytest.raises(ScenarioError, match="same number of robots"):
        parallel_env(["doorway", "doorway-3"])


def test_observation_has_fixed_size_and_masks_what_is_not_sensed():
    spec = ObservationSpec(sensing_radius=1.0, robot_slots=2, wall_slots=3)
    scen = _scene([{"start": {"x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.0}, "goal": [3.0, 0.0]},
                   {"start": {"x": 0.5, "y": 0.0, "theta": 3.14159, "v": 0.0},
                    "goal": [-3.0, 0.0]}],
                  obstacles=[{"circle": {"center": [0.0, 0.6], "radius": 0.1}},
                             {"circle": {"center": [0.0, 5.0], "radius": 0.1}}])
    env = parallel_env(scen, spec=spec, start_noise=StartNoise(0.0, 0.0))
    obs, _ = env.reset(seed=0)
    o = obs["robot_0"]
    assert o.shape == (spec.size,) == (OWN_SIZE + SLOT_SIZE * 5,)
    slots = o[OWN_SIZE:].reshape(5, SLOT_SIZE)
    # the other robot, 0.5 m ahead in the body frame, gap 0.5 - 0.2
    np.testing.assert_allclose(slots[0], [0.5, 0.0, 0.0, 0.0, 0.3, 1.0], atol=1e-6)
    assert not slots[1].any()  # one robot only: padded
    # the near circle: its surface 0.5 m to the left, gap 0.5 - 0.1; the far one is not sensed
    np.testing.assert_allclose(slots[2], [0.0, 0.5, 0.0, 0.0, 0.4, 1.0], atol=1e-6)
    assert not slots[3:].any()


def test_contact_terminates_every_agent_and_is_in_the_rollout():
    scen = _scene([{"start": {"x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.3}, "goal": [3.0, 0.0]},
                   {"start": {"x": 0.45, "y": 0.0, "theta": 3.14159, "v": 0.3},
                    "goal": [-3.0, 0.0]}])
    env = parallel_env(scen, start_noise=StartNoise(0.0, 0.0))
    env.reset(seed=0)
    while env.agents:
        _, rewards, terms, truncs, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert all(terms.values()) and not any(truncs.values())
    assert all(info["contact"] for info in infos.values())
    assert all(r < -RewardWeights().collision + 2 for r in rewards.values())
    assert compute_metrics(env.rollout(), None).collision


def test_arrived_robot_stays_parked_until_truncation():
    scen = _scene([{"start": {"x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.0}, "goal": [0.0, 0.0]},
                   {"start": {"x": 0.0, "y": 2.0, "theta": 0.0, "v": 0.0}, "goal": [3.0, 2.0]}],
                  duration=1.0)
    env = parallel_env(scen, start_noise=StartNoise(0.0, 0.0), reward=RewardWeights(effort=0))
    env.reset(seed=0)
    full = {a: env.action_space(a).high for a in env.agents}  # drive at full turn and thrust
    _, rewards, terms, truncs, infos = env.step(full)
    assert infos["robot_0"]["arrived"] and env.agents == env.possible_agents
    assert rewards["robot_0"] == pytest.approx(RewardWeights().goal)
    for _ in range(scen.n_steps - 1):
        _, rewards, terms, truncs, _ = env.step(full)
        assert rewards["robot_0"] == 0.0
    assert all(truncs.values()) and not any(terms.values()) and env.agents == []
    states = env.rollout().states
    # parked: it braked from the first step's 0.02 m/s and stayed within the goal tolerance
    assert np.abs(states[:, 0, :2]).max() < 0.01 and states[-1, 0, 3] == 0.0
    assert states[-1, 1, 0] > 0.0  # the other one drove


def test_progress_reward_for_driving_along_the_path():
    scen = _scene([{"start": {"x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.3}, "goal": [3.0, 0.0]}])
    env = parallel_env(scen, start_noise=StartNoise(0.0, 0.0),
                       reward=RewardWeights(effort=0.0))
    env.reset(seed=0)
    _, rewards, *_ = env.step({"robot_0": np.zeros(2)})
    assert rewards["robot_0"] == pytest.approx(1.0)  # a full v_max dt of progress


def test_render_is_the_trajectory_figure():
    env = parallel_env("doorway", render_mode="rgb_array")
    env.reset(seed=3)
    env.step({a: env.action_space(a).sample() for a in env.agents})
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert parallel_env("doorway").render() is None


def test_the_environment_imports_no_deep_learning_framework():
    for path in (ROOT / "mpc_smg" / "env").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("torch", "baselines") for n in names), path


def test_the_docs_example_runs():
    """docs/baselines.md's Python example, as written there."""
    text = (ROOT / "docs" / "baselines.md").read_text(encoding="utf-8")
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    scope: dict = {}
    exec(compile(code, "docs/baselines.md", "exec"), scope)
    assert scope["rollout"].n_steps > 0 and scope["env"].agents == []
