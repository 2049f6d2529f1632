"""The shield behind a deliberately reckless network: whatever reference inputs and penalties a
network asks for, no robot touches a wall or another robot, from any start that keeps the
braking invariant (:mod:`mpc_smg.control.safety.invariant`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _distill_models import random_arrays

from distill.export import load_model, save_model
from distill.features import FeatureSpec
from distill.perturb import draw
from distill.qp_spec import QpSpec
from distill.runtime import LiveNetController
from mpc_smg.control.safety import SafetySpec, brake_safe_start
from mpc_smg.metrics import compute_metrics
from mpc_smg.scenario import Scenario, scenario_from_dict
from mpc_smg.sim import simulate

DURATION = 8.0
"""s per episode: long enough to meet at the door, the crossing or the robot ahead."""


def _reckless(path: Path, seed: int) -> Path:
    """Random weights whose outputs swing over the whole box (``u_ref``) and over penalties from
    the floor to ~50 /s, changing with every feature: random inputs, not a fixed policy."""
    spec = FeatureSpec()
    arrays = random_arrays(spec, 3, seed)
    arrays["heads.W2"] *= 6.0
    return save_model(path, "livenet", arrays, spec, QpSpec(), SafetySpec(),
                      ["ref", "obstacle", "liveness"], {"note": "reckless test network"})


def _queue(rng: np.random.Generator) -> Scenario:
    """Two or three robots in one lane at random gaps and speeds (often a follower faster than
    its leader), goals ahead of them; drawn again until every start is brake-safe (the
    invariant's premise: from a start that is not, no controller can avoid the robot ahead)."""
    while True:
        n = int(rng.integers(2, 4))
        xs = np.cumsum(rng.uniform(0.25, 0.9, n))
        agents = [{"start": {"x": float(x), "y": float(rng.normal(0.0, 0.03)), "theta": 0.0,
                             "v": float(rng.uniform(0.0, 0.3))},
                   "goal": [float(3.0 + x), float(rng.normal(0.0, 0.2))]} for x in xs]
        scen = scenario_from_dict({"name": "queue", "duration": DURATION, "agents": agents})
        if brake_safe_start(scen):
            return scen


def _scenes(rng: np.random.Generator, episodes: int) -> list[Scenario]:
    """Every fifth a queue, else the next brake-safe draw of the perturbation families (random
    doorways, crossings, doorways with a third robot, intersections with queues)."""
    out: list[Scenario] = []
    index = 0
    while len(out) < episodes:
        if len(out) % 5 == 4:
            out.append(_queue(rng))
            continue
        scen = draw(index, seed=3).scenario.model_copy(update={"duration": DURATION})
        index += 1
        if brake_safe_start(scen):
            out.append(scen)
    return out


@pytest.mark.parametrize("episodes", [
    100, pytest.param(500, id="500-slow", marks=pytest.mark.slow)])
def test_a_reckless_network_never_touches_anything(tmp_path: Path, episodes: int) -> None:
    rng = np.random.default_rng(0)
    models = [load_model(_reckless(tmp_path / f"r{k}.npz", k)) for k in range(5)]
    worst, outcomes, stages = np.inf, {}, set()
    for k, scen in enumerate(_scenes(rng, episodes)):
        model = models[k % len(models)]
        r = simulate(scen, [LiveNetController(model=model) for _ in scen.agents],
                     stop_when_done=False)
        m = compute_metrics(r, None)
        clear = min(a.min_clearance for a in m.per_agent if a.min_clearance is not None)
        assert not m.collision, (k, scen.name, clear)
        assert np.all(np.isfinite(r.controls))
        worst = min(worst, clear)
        outcomes[m.outcome] = outcomes.get(m.outcome, 0) + 1
        stages |= set(m.fallback_counts)
    assert worst >= 0.0
    assert {"LIVENESS_SATURATED", "BRAKE"} <= stages  # the shield's later stages were needed
    print(f"{episodes} reckless episodes: no contact, worst clearance {worst * 1e3:.1f} mm, "
          f"outcomes {outcomes}, stages used {sorted(stages)}")
