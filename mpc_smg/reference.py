"""Desired paths for ``delta_path``: each robot driven alone by MPC-CBF with default parameters.

DESIGN.md fixes this reference so every method is measured against the same path. The solo runs
are deterministic, so they are cached on disk by the scenario's content.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mpc_smg.cache import cache_get, cache_key, cache_put
from mpc_smg.control.controllers.mpc_cbf import MpcCbfController
from mpc_smg.control.controllers.params import MpcCbfParams
from mpc_smg.scenario import Scenario
from mpc_smg.sim import simulate

__all__ = ["REFERENCE_VERSION", "desired_paths", "solo_scenario"]

REFERENCE_VERSION = 2
"""Bump when the expert's behaviour changes without a change of its default parameters, so
cached desired paths are recomputed. The parameters themselves are part of the cache key."""


def solo_scenario(scenario: Scenario, index: int) -> Scenario:
    """The scenario with every robot but ``index`` removed."""
    data = scenario.model_dump(mode="json")
    data["agents"] = [data["agents"][index]]
    data["name"] = f"{scenario.name}-solo{index}"
    return Scenario.model_validate(data)


def desired_paths(scenario: Scenario, backend: str = "ipopt",
                  progress: Callable[[int, int], None] | None = None) -> list[np.ndarray]:
    """(T_i, 2) positions of each robot's solo MPC-CBF run, up to its arrival.

    IPOPT, not the default back-end, drives the reference: the yardstick must not move when the
    default back-end changes. ``progress(done, n_robots)`` is called after each robot."""
    out = []
    for i in range(scenario.n_agents):
        solo = solo_scenario(scenario, i)
        key = cache_key("desired-path", solo.model_dump(mode="json"), backend,
                        MpcCbfParams().model_dump(mode="json"), REFERENCE_VERSION)
        hit = cache_get("desired-paths", key)
        if hit is None:
            rollout = simulate(solo, [MpcCbfController(backend=backend)])
            hit = rollout.states[:, 0, :2].tolist()
            cache_put("desired-paths", key, hit)
        out.append(np.asarray(hit, dtype=float))
        if progress is not None:
            progress(i + 1, scenario.n_agents)
    return out
