"""The oracle of one scenario, end to end, and its cached form for tables and suites."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from mpc_smg.cache import cache_get, cache_key, cache_put
from mpc_smg.metrics import compute_metrics
from mpc_smg.oracle.result import OracleResult, Status
from mpc_smg.oracle.search import (
    Attempt,
    Found,
    OracleSettings,
    first_step_conflict,
    least_speed_change,
    min_time,
    straight_line_bounds,
)
from mpc_smg.reference import desired_paths, solo_scenario
from mpc_smg.scenario import Scenario

__all__ = ["CACHE_KIND", "ORACLE_VERSION", "oracle_cache_key", "oracle_row", "solve_oracle"]

ORACLE_VERSION = 1
"""Bump when a change of the formulation or the search can change a cached result."""
CACHE_KIND = "oracle"


def solve_oracle(scenario: Scenario, margin: float = 0.0,
                 settings: OracleSettings | None = None,
                 desired: list[np.ndarray] | None = None,
                 on_attempt: Callable[[Attempt], None] | None = None) -> OracleResult:
    """Search T*, the solo times and the least-speed-change plan; re-simulate and measure.

    ``desired``: the desired paths for ``delta_path`` (default: :func:`mpc_smg.reference.
    desired_paths`, the same reference every controller is measured against).
    """
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"margin: must be a finite number >= 0, got {margin!r}")
    settings = settings or OracleSettings()
    t0 = time.perf_counter()
    attempts: list[Attempt] = []

    def log(attempt: Attempt) -> None:
        attempts.append(attempt)
        if on_attempt is not None:
            on_attempt(attempt)

    def finish(status: Status, reason: str, **figures: object) -> OracleResult:
        blank: dict[str, object] = dict(
            T_star_s=None, T_star_is_upper_bound=None, lower_bound_s=None,
            solo_times_s=(None,) * scenario.n_agents,
            solo_is_upper_bound=(None,) * scenario.n_agents, interaction_cost_s=None,
            smooth_reach_s=None, delta_v=None, delta_path=None, makespan_s=None,
            min_clearance_m=None, smooth_min_clearance_m=None, winner="")
        blank.update(figures)
        return OracleResult(scenario=scenario.name, margin=float(margin), status=status,
                            reason=reason, n_solves=len(attempts),
                            wall_time_s=time.perf_counter() - t0, **blank)  # type: ignore[arg-type]

    dt, cap = scenario.dt, scenario.n_steps
    bounds = straight_line_bounds(scenario, cap)
    for i, bound in enumerate(bounds):
        if bound is None:
            return finish("infeasible", f"robot {i} cannot reach its goal within the duration "
                          f"{scenario.duration:g} s even on its straight line (1-D bound)")
    steps_lb = [int(b) for b in bounds if b is not None]
    lower = max(steps_lb)
    lower_s = _seconds(lower, dt)
    conflict = first_step_conflict(scenario, margin)
    if conflict is not None:
        return finish("infeasible", conflict, lower_bound_s=lower_s)
    paths = scenario.preferred_paths()  # a robot without one: ScenarioError (bad input)

    solo: list[Found] = []
    for i in range(scenario.n_agents):
        found = min_time(solo_scenario(scenario, i), margin, [paths[i]], steps_lb[i],
                         cap, settings, log)
        if found is None:
            return finish("unsolved", f"robot {i} alone: no plan found within the duration",
                          lower_bound_s=lower_s)
        solo.append(found)
    solo_s = tuple(_makespan(f) for f in solo)
    solo_upper = tuple(round(t / dt) > b for t, b in zip(solo_s, steps_lb, strict=True))
    start = max(f.n_reach for f in solo)
    fastest = solo[0] if scenario.n_agents == 1 else min_time(scenario, margin, paths, start,
                                                             cap, settings, log)
    if fastest is None:
        return finish("unsolved", f"no joint plan found from {start * dt:.1f} s up to the "
                      f"duration {scenario.duration:g} s", lower_bound_s=lower_s,
                      solo_times_s=solo_s, solo_is_upper_bound=solo_upper)
    t_star = _makespan(fastest)
    figures: dict[str, object] = dict(
        T_star_s=t_star, T_star_is_upper_bound=round(t_star / dt) > lower,
        lower_bound_s=lower_s, solo_times_s=solo_s, solo_is_upper_bound=solo_upper,
        interaction_cost_s=round(t_star - max(solo_s), 9),
        min_clearance_m=_clearance(fastest), winner=fastest.label,
        time_states=fastest.rollout.states, time_controls=fastest.rollout.controls)
    smooth = least_speed_change(scenario, margin, paths, fastest, settings, log)
    reason = ""
    if smooth is None:
        reason = "no least-speed-change plan found at T* + extra time"
    else:
        metrics = compute_metrics(smooth.rollout,
                                  desired if desired is not None else desired_paths(scenario))
        figures.update(smooth_reach_s=_seconds(smooth.n_reach, dt), delta_v=metrics.delta_v,
                       delta_path=metrics.delta_path, makespan_s=_round(metrics.makespan),
                       smooth_min_clearance_m=_clearance(smooth),
                       smooth_states=smooth.rollout.states,
                       smooth_controls=smooth.rollout.controls)
    return finish("solved", reason, **figures)


def _seconds(steps: int, dt: float) -> float:
    """Times are whole steps; drop the float noise of ``k * dt`` (56 * 0.2 = 11.200000000000001)."""
    return round(steps * dt, 9)


def _round(t: float | None) -> float | None:
    return None if t is None else round(t, 9)


def _makespan(found: Found) -> float:
    metrics = compute_metrics(found.rollout, None)
    if metrics.makespan is None:  # _accept only keeps successful re-simulations
        raise RuntimeError("an accepted plan lost its makespan")
    return round(metrics.makespan, 9)


def _clearance(found: Found) -> float | None:
    gaps = [a.min_clearance for a in compute_metrics(found.rollout, None).per_agent
            if a.min_clearance is not None]
    return min(gaps) if gaps else None


def oracle_cache_key(scenario: Scenario, margin: float, settings: OracleSettings) -> str:
    """sha256 of the scenario's canonical JSON, the margin, the settings and the code version."""
    return cache_key(CACHE_KIND, ORACLE_VERSION, scenario.model_dump(mode="json"),
                     float(margin), settings.to_json_dict())


def oracle_row(scenario: Scenario, margin: float = 0.0,
               on_attempt: Callable[[Attempt], None] | None = None) -> OracleResult:
    """:func:`solve_oracle` with default settings, cached by the scenario's content.

    The cache lives in ``$SMG_CACHE_DIR/oracle`` (default ``~/.cache/mpc-smg/oracle``); files are
    written atomically, so tables and suites share one computation per scenario.
    ``on_attempt`` sees every solve of a computation (nothing on a cache hit).
    """
    settings = OracleSettings()
    key = oracle_cache_key(scenario, margin, settings)
    hit = cache_get(CACHE_KIND, key)
    if isinstance(hit, dict):
        try:
            return OracleResult.from_json_dict(hit)
        except (TypeError, KeyError, ValueError):
            pass  # a damaged entry is recomputed and overwritten
    result = solve_oracle(scenario, margin, settings, on_attempt=on_attempt)
    cache_put(CACHE_KIND, key, result.to_json_dict())
    return result
