"""The search space of the experts, in one typed place.

:data:`SPECS` lists every parameter the tuner may change, with its bounds, scale and type. The
bounds lie inside the fields' own validation ranges (:mod:`mpc_smg.control.controllers.params`), and
the controller's defaults lie inside the bounds, so the defaults are always a point of the space.

A space file (YAML) narrows or fixes entries; ``--space`` may also name a preset
(:data:`PRESETS`)::

    q_position: {low: 5.0, high: 50.0}   # narrow: both keys optional, inside the bounds
    horizon: {value: 12}                 # fix: not tuned, part of the baseline

Everything else is deliberately not tuned: the slack penalties of the decay rows are exact
penalties (unused while the problem is feasible), the clearance buffers trade safety for
progress, and the safety-filter gains only matter after a fallback, which the objective forbids.
Fix any of them in a ``--base`` parameter file instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import optuna
from pydantic import BaseModel

from mpc_smg.control.controllers import EXPERTS, params_type, parse_params
from mpc_smg.yamlio import read_yaml
from tuning.errors import TuningError

__all__ = ["PRESETS", "SPECS", "Dimension", "ParamSpec", "SearchSpace", "build_space", "load_space"]


@dataclass(frozen=True)
class ParamSpec:
    """One tunable parameter of an expert: its widest range and how to sample it."""

    name: str
    low: float
    high: float
    log: bool = False
    """Sample uniformly in ``log(value)``: for weights and rates spanning decades."""
    integer: bool = False
    strategy: str | None = None
    """Only tuned under this SMG-CBF liveness strategy (None: whenever the expert has the field)."""


SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("horizon", 6, 15, integer=True),
    ParamSpec("q_position", 1.0, 100.0, log=True),
    ParamSpec("q_speed", 0.1, 20.0, log=True),
    ParamSpec("q_heading", 0.01, 2.0, log=True),
    ParamSpec("q_terminal", 1.0, 200.0, log=True),
    ParamSpec("r_omega", 0.01, 1.0, log=True),
    ParamSpec("r_accel", 0.1, 10.0, log=True),
    ParamSpec("rd_omega", 0.1, 10.0, log=True),
    ParamSpec("rd_accel", 1.0, 100.0, log=True),
    ParamSpec("gamma_obstacle", 0.05, 1.0, log=True),
    ParamSpec("gamma_robot", 0.02, 1.0, log=True),
    ParamSpec("gamma_liveness", 0.05, 1.0, log=True),
    ParamSpec("slack_liveness", 10.0, 1000.0, log=True),
    ParamSpec("time_margin", 0.0, 4.0, strategy="time_to_conflict"),
    ParamSpec("liveness_threshold", 0.05, 1.5, strategy="threshold"),
    ParamSpec("zeta", 1.1, 10.0, log=True, strategy="threshold"),
)
"""Every tunable parameter of every expert (a controller tunes those of its own fields)."""

PRESETS: MappingProxyType[str, frozenset[str]] = MappingProxyType({
    "interaction": frozenset({"gamma_robot", "gamma_liveness", "slack_liveness", "time_margin",
                              "liveness_threshold", "zeta"}),
})
"""Named spaces (``--space NAME``): the parameters they tune; the rest stay at the baseline.

``interaction`` tunes only what acts when another robot is near. A robot alone then drives
exactly the baseline's path, which for the defaults is the desired path of ``delta_path`` (the
default MPC-CBF's solo run), so the tuner cannot buy liveness with tracking changes. Where the
defaults already succeed it finds improvements far more often than the full space."""


@dataclass(frozen=True)
class Dimension:
    """A free parameter of one study: a :class:`ParamSpec`, possibly narrowed."""

    name: str
    low: float
    high: float
    log: bool
    integer: bool

    def suggest(self, trial: optuna.Trial) -> float | int:
        if self.integer:
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)


@dataclass(frozen=True)
class SearchSpace:
    """What one study searches: the baseline parameters and the dimensions it may change.

    The baseline (the controller's defaults, or a ``--base`` file, with the space file's fixed
    values applied) is trial 0 of every study and the fallback answer of the tuner.
    """

    controller: str
    base: BaseModel
    dimensions: tuple[Dimension, ...]

    def params(self, values: Mapping[str, Any]) -> BaseModel:
        """The baseline with ``values`` applied, validated by the controller's own model."""
        return parse_params(type(self.base), {**self.base.model_dump(), **values})

    def suggest(self, trial: optuna.Trial) -> BaseModel:
        return self.params({d.name: d.suggest(trial) for d in self.dimensions})

    def baseline_values(self) -> dict[str, Any]:
        """The baseline's value of every dimension (what trial 0 is enqueued with)."""
        return {d.name: getattr(self.base, d.name) for d in self.dimensions}

    def describe(self) -> dict[str, Any]:
        """Plain JSON: stored with each study, so a resumed study is checked to be the same."""
        return {"controller": self.controller, "base": self.base.model_dump(mode="json"),
                "dimensions": [asdict(d) for d in self.dimensions]}


def _tunable(base: BaseModel) -> dict[str, ParamSpec]:
    strategy = getattr(base, "strategy", None)
    return {s.name: s for s in SPECS
            if s.name in type(base).model_fields and s.strategy in (None, strategy)}


def _number(value: Any, where: str, integer: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TuningError(f"{where}: expected a number, got {value!r}")
    if integer and not float(value).is_integer():
        raise TuningError(f"{where}: expected an integer, got {value!r}")
    return float(value)


def _dimension(spec: ParamSpec, entry: Mapping[str, Any], source: str) -> Dimension:
    where = f"{source}: {spec.name}"
    low = _number(entry.get("low", spec.low), f"{where}.low", spec.integer)
    high = _number(entry.get("high", spec.high), f"{where}.high", spec.integer)
    if low < spec.low or high > spec.high:
        raise TuningError(f"{where}: [{low:g}, {high:g}] leaves the bounds [{spec.low:g}, "
                          f"{spec.high:g}]; a space file may only narrow a range")
    if low >= high:
        raise TuningError(f"{where}: empty range [{low:g}, {high:g}] (low must be below high; "
                          f"use {{value: ...}} to fix the parameter)")
    return Dimension(spec.name, low, high, spec.log, spec.integer)


def _entries(data: Any, specs: Mapping[str, ParamSpec], label: str,
             source: str) -> dict[str, Mapping[str, Any]]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise TuningError(f"{source}: expected a mapping of parameter names to {{low, high}} or "
                          f"{{value}}, got {type(data).__name__}")
    known = {s.name for s in SPECS}
    for name, entry in data.items():
        if name not in specs:
            why = "not tuned for" if name in known else "unknown parameter of"
            raise TuningError(f"{source}: {name}: {why} {label}; tunable: {', '.join(specs)}")
        keys = set(entry) if isinstance(entry, Mapping) else set()
        if not isinstance(entry, Mapping) or not keys or not (
                keys <= {"low", "high"} or keys == {"value"}):
            raise TuningError(f"{source}: {name}: expected {{low: ..., high: ...}} (either key "
                              f"optional) or {{value: ...}}, got {entry!r}")
    return dict(data)


def build_space(controller: str, base: BaseModel | None = None, data: Any = None,
                source: str = "space") -> SearchSpace:
    """The search space of ``controller`` around ``base`` (default: its defaults).

    ``data`` is the parsed space file (see the module docstring). Errors name the parameter and
    the reason: an unknown or inactive name, a bad entry, an empty or widened range, a fixed
    value the controller rejects, or a range that excludes the baseline's value.
    """
    if controller not in EXPERTS:
        raise TuningError(f"--controller: unknown controller {controller!r}; choose one of "
                          f"{', '.join(EXPERTS)}")
    base = base if base is not None else params_type(controller)()
    specs = _tunable(base)
    strategy = getattr(base, "strategy", None)
    label = controller + (f" (strategy {strategy})" if strategy else "")
    entries = _entries(data, specs, label, source)
    fixed = {name: e["value"] for name, e in entries.items() if "value" in e}
    base = parse_params(type(base), {**base.model_dump(), **fixed}, source=source)
    dims = tuple(_dimension(spec, entries.get(name, {}), source)
                 for name, spec in specs.items() if name not in fixed)
    for dim in dims:
        value = getattr(base, dim.name)
        if not dim.low <= value <= dim.high:
            raise TuningError(
                f"{source}: {dim.name}: the baseline value {value:g} lies outside "
                f"[{dim.low:g}, {dim.high:g}]; the baseline is trial 0 of every study, so the "
                f"range must contain it (widen the range, fix the value, or change --base)")
    if not dims:
        raise TuningError(f"{source}: every parameter is fixed; nothing is left to tune")
    return SearchSpace(controller, base, dims)


def load_space(controller: str, path: str | Path | None = None,
               base: BaseModel | None = None) -> SearchSpace:
    """:func:`build_space` from a preset name (:data:`PRESETS`) or a YAML space file (None: the
    full space)."""
    if path is None:
        return build_space(controller, base)
    if str(path) in PRESETS:
        full, keep = build_space(controller, base), PRESETS[str(path)]
        fixed = {d.name: {"value": getattr(full.base, d.name)} for d in full.dimensions
                 if d.name not in keep}
        return build_space(controller, full.base, fixed, source=f"--space {path}")
    data = read_yaml(path, TuningError, label=f"--space: {path}")
    return build_space(controller, base, data, source=str(path))
