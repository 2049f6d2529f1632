"""Built-in scenarios and perturbation suites.

Every built-in is a YAML file shipped next to this module; the file is the single source of truth
(its first comment line is its description), and the Python builders only load it and apply
:meth:`~mpc_smg.scenario.Scenario.with_overrides`. Suites are families of perturbed built-ins that
the robustness report and the tuner sweep over.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from importlib import resources
from itertools import product
from pathlib import Path
from types import MappingProxyType
from typing import Any

from mpc_smg.errors import ScenarioError
from mpc_smg.scenario import Scenario, load_scenario

__all__ = [
    "BUILTIN",
    "SUITES",
    "doorway",
    "doorway_3",
    "get_scenario",
    "get_suite",
    "intersection",
    "intersection_4",
    "list_scenarios",
    "list_suites",
]

_PACKAGE = resources.files(__name__)


def _description(text: str) -> str:
    """The file's first line, a ``# ...`` comment, is the one-line description."""
    first = text.lstrip().splitlines()[0] if text.strip() else ""
    return first.removeprefix("#").strip() if first.startswith("#") else ""


BUILTIN: MappingProxyType[str, str] = MappingProxyType(dict(sorted(
    (entry.name.removesuffix(".yaml"), _description(entry.read_text(encoding="utf-8")))
    for entry in _PACKAGE.iterdir() if entry.name.endswith(".yaml")
)))
"""Built-in scenario name -> description, one per ``*.yaml`` file of this package."""


def list_scenarios() -> list[tuple[str, str]]:
    """``(name, description)`` of every built-in scenario, sorted by name."""
    return list(BUILTIN.items())


def _load_builtin(name: str) -> Scenario:
    with resources.as_file(_PACKAGE.joinpath(f"{name}.yaml")) as path:
        return load_scenario(path)


def get_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in by name, else a YAML file by path; anything else names the valid choices."""
    text = str(name_or_path)
    if text in BUILTIN:
        return _load_builtin(text)
    path = Path(text)
    if path.suffix.lower() in (".yaml", ".yml") or path.exists() or len(path.parts) > 1:
        return load_scenario(path)
    raise ScenarioError(
        f"{text!r}: unknown built-in scenario; valid names: {', '.join(BUILTIN)} "
        f"(or give the path of a YAML file)")


def doorway(**overrides: Any) -> Scenario:
    """The paper's doorway (two robots, 0.3 m gap), with top-level fields overridden."""
    return _load_builtin("doorway").with_overrides(**overrides)


def intersection(**overrides: Any) -> Scenario:
    """The paper's intersection (two robots from rest), with top-level fields overridden."""
    return _load_builtin("intersection").with_overrides(**overrides)


def doorway_3(**overrides: Any) -> Scenario:
    """Three robots from one side through the doorway, with top-level fields overridden."""
    return _load_builtin("doorway-3").with_overrides(**overrides)


def intersection_4(**overrides: Any) -> Scenario:
    """Two robots queued on each arm of a longer intersection, with fields overridden."""
    return _load_builtin("intersection-4").with_overrides(**overrides)


# Perturbation suites ---------------------------------------------------------------------------
_DOORWAY_X0 = (-1.0, -0.5)
_DOORWAY_Y0_GOAL_Y = ((0.5, 0.15), (0.5, 0.30), (0.5, 0.45), (0.4, 0.15), (0.4, 0.35),
                      (0.3, 0.15), (0.3, 0.25))
_DOORWAY_GOAL_X = 2.0
_DOORWAY_V0 = 0.3
_INTERSECTION_DISTANCES = (0.8, 1.0, 1.2)


def _doorway_28() -> list[tuple[str, Scenario]]:
    """DESIGN.md's doorway robustness suite: robot 2 is robot 1 mirrored about ``y = 0``."""
    base = doorway()
    via = [list(p) for p in base.agents[0].via]
    suite = []
    for x0, (y0, goal_y), facing in product(_DOORWAY_X0, _DOORWAY_Y0_GOAL_Y, (True, False)):
        label = f"x{x0}_y{y0}_g{goal_y:.2f}_{'facing' if facing else 'heading0'}"
        goal_1 = (_DOORWAY_GOAL_X, -goal_y)
        theta_1 = math.atan2(goal_1[1] - y0, goal_1[0] - x0) if facing else 0.0
        agents = [
            {"start": {"x": x0, "y": sign * y0, "theta": sign * theta_1, "v": _DOORWAY_V0},
             "goal": [_DOORWAY_GOAL_X, -sign * goal_y], "radius": base.agents[i].radius,
             "via": via}
            for i, sign in enumerate((1.0, -1.0))
        ]
        suite.append((label, base.with_overrides(name=f"doorway-28_{label}", agents=agents)))
    return suite


def _intersection_9() -> list[tuple[str, Scenario]]:
    """Start and goal distances from the centre, both robots from rest, on the canonical map."""
    base = intersection()
    suite = []
    for ds, dg in product(_INTERSECTION_DISTANCES, repeat=2):
        label = f"ds{ds}_dg{dg}"
        agents = [
            {"start": {"x": 0.0, "y": -ds, "theta": math.pi / 2, "v": 0.0}, "goal": [0.0, dg],
             "radius": base.agents[0].radius},
            {"start": {"x": -ds, "y": 0.0, "theta": 0.0, "v": 0.0}, "goal": [dg, 0.0],
             "radius": base.agents[1].radius},
        ]
        suite.append((label, base.with_overrides(name=f"intersection-9_{label}", agents=agents)))
    return suite


_DOORWAY_28 = ("doorway: 2 start x, 7 (start y, goal y) pairs, facing the goal or heading 0; "
               "robot 2 mirrors robot 1 about y = 0")
_INTERSECTION_9 = ("intersection: start and goal distance from the centre in {0.8, 1.0, 1.2} m, "
                   "from rest")
SUITES: MappingProxyType[str, tuple[str, Callable[[], list[tuple[str, Scenario]]]]] = (
    MappingProxyType({"doorway-28": (_DOORWAY_28, _doorway_28),
                      "intersection-9": (_INTERSECTION_9, _intersection_9)}))
"""Suite name -> (description, builder of its ``(label, scenario)`` list)."""


def list_suites() -> list[tuple[str, str]]:
    """``(name, description)`` of every perturbation suite."""
    return [(name, desc) for name, (desc, _) in SUITES.items()]


def get_suite(name: str) -> list[tuple[str, Scenario]]:
    """Every ``(config label, scenario)`` of a suite, each validated."""
    if name not in SUITES:
        raise ScenarioError(f"{name!r}: unknown suite; valid names: {', '.join(SUITES)}")
    return SUITES[name][1]()
