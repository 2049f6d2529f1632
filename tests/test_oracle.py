"""The centralized optimum: exact solo bounds, T* of small and canonical cases, honesty of the
status, the cache and the command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import typer
from scipy.optimize import linprog
from typer.testing import CliRunner

from mpc_smg.oracle import OracleResult, OracleSettings, min_steps_1d, oracle_row, solve_oracle
from mpc_smg.oracle.nlp import GOAL_EPS
from mpc_smg.oracle_cli import register
from mpc_smg.scenario import Scenario, scenario_from_dict
from mpc_smg.sim import robot_setups

FAST = OracleSettings(gaps_s=(1.0,), n_random=0)
"""Fewer guesses per step count: enough for two robots, and it keeps the default tests short."""

LIMITS = {"v_max": 0.3, "a_max": 0.1, "omega_max": 0.5}
TOL = {"position": 0.05, "speed": 0.05}


def _wall(x: float, ys: list[float]) -> list[dict[str, object]]:
    return [{"circle": {"center": [x, y], "radius": 0.1}} for y in ys]


def _doorway_circles() -> list[dict[str, object]]:
    ys = [s * (0.25 + 0.1 * k) for s in (1, -1) for k in range(9)]
    return _wall(1.0, ys)


def canonical_doorway() -> Scenario:
    """DESIGN.md's doorway, built here so the test does not depend on the built-in files."""
    return scenario_from_dict({
        "name": "doorway", "dt": 0.2, "duration": 18.0, "limits": LIMITS, "goal_tolerance": TOL,
        "obstacles": _doorway_circles(),
        "agents": [{"start": {"x": -1.0, "y": s * 0.5, "theta": "facing_goal", "v": 0.3},
                    "goal": [2.0, -s * 0.15], "radius": 0.1, "via": [[1.0, 0.0]]}
                   for s in (1, -1)]})


def canonical_intersection() -> Scenario:
    arm = [round(0.3 + 0.1 * k, 10) for k in range(8)]
    obstacles = []
    for c in (0.3, -0.3):
        obstacles += _wall(c, [s * a for s in (1, -1) for a in arm])
        obstacles += [{"circle": {"center": [s * a, c], "radius": 0.1}}
                      for s in (1, -1) for a in arm[1:]]
    return scenario_from_dict({
        "name": "intersection", "dt": 0.2, "duration": 18.0, "limits": LIMITS,
        "goal_tolerance": TOL, "obstacles": obstacles,
        "agents": [{"start": {"x": 0.0, "y": -1.0, "theta": math.pi / 2, "v": 0.0},
                    "goal": [0.0, 1.0], "radius": 0.1},
                   {"start": {"x": -1.0, "y": 0.0, "theta": 0.0, "v": 0.0},
                    "goal": [1.0, 0.0], "radius": 0.1}]})


def short_doorway() -> Scenario:
    """The canonical door, the robots 0.6 m in front of it: the same conflict, half the steps."""
    return canonical_doorway().with_overrides(name="short-doorway", duration=8.0, agents=[
        {"start": {"x": 0.4, "y": s * 0.3, "theta": "facing_goal", "v": 0.3},
         "goal": [1.6, -s * 0.1], "radius": 0.1, "via": [[1.0, 0.0]]} for s in (1, -1)])


def solo(v0: float, duration: float = 10.0) -> Scenario:
    return scenario_from_dict({
        "name": "solo", "dt": 0.2, "duration": duration, "limits": LIMITS, "goal_tolerance": TOL,
        "agents": [{"start": {"x": 0.0, "y": 0.0, "theta": "facing_goal", "v": v0},
                    "goal": [1.5, 0.4], "radius": 0.1}]})


def preferred(scenario: Scenario) -> list[np.ndarray]:
    """Desired paths for delta_path without the solo MPC-CBF runs (not under test here)."""
    return [s.preferred_path for s in robot_setups(scenario)]


def _steps(seconds: float | None, dt: float = 0.2) -> int:
    assert seconds is not None
    return round(seconds / dt)


# The 1-D bound -------------------------------------------------------------------------------
def _lp_min_steps(distance: float, v0: float, reach: float, v_stop: float) -> int:
    """The same bound by brute force: the smallest T whose speed LP can cover the distance."""
    dt, v_max, dv = 0.2, 0.3, 0.02
    for n in range(1, 200):
        # variables v_1..v_n; maximise dt * (v_0 + ... + v_{n-1})
        c = -dt * np.concatenate([np.ones(n - 1), [0.0]])
        diff = np.eye(n) - np.eye(n, k=-1)
        rhs = np.concatenate([[dv + v0], np.full(n - 1, dv)])
        lhs_lo = np.concatenate([[dv - v0], np.full(n - 1, dv)])
        bounds = [(0.0, v_max)] * (n - 1) + [(0.0, v_stop)]
        res = linprog(c, A_ub=np.vstack([diff, -diff]), b_ub=np.concatenate([rhs, lhs_lo]),
                      bounds=bounds, method="highs")
        if res.status == 0 and dt * v0 - res.fun >= distance - reach - 1e-12:
            return n
    raise AssertionError("no bound found")


@pytest.mark.parametrize(("distance", "v0"), [(1.55, 0.0), (1.55, 0.3), (0.4, 0.3), (3.0, 0.1)])
def test_1d_bound_matches_a_linear_programme(distance: float, v0: float) -> None:
    reach, v_stop = 0.05 - GOAL_EPS, 0.05 - GOAL_EPS
    assert min_steps_1d(distance, v0, 0.2, 0.3, 0.1, v_stop, reach, 500) == _lp_min_steps(
        distance, v0, reach, v_stop)


def test_1d_bound_none_beyond_the_cap() -> None:
    assert min_steps_1d(10.0, 0.0, 0.2, 0.3, 0.1, 0.049, 0.049, 50) is None


# One robot ------------------------------------------------------------------------------------
@pytest.mark.parametrize("v0", [0.0, 0.3])
def test_solo_minimum_time_equals_the_1d_bound(v0: float) -> None:
    scenario = solo(v0)
    bound = min_steps_1d(float(np.hypot(1.5, 0.4)), v0, 0.2, 0.3, 0.1, 0.05 - GOAL_EPS,
                         0.05 - GOAL_EPS, scenario.n_steps)
    result = solve_oracle(scenario, settings=FAST, desired=preferred(scenario))
    assert result.status == "solved"
    assert bound is not None
    assert _steps(result.T_star_s) == bound
    assert _steps(result.solo_times_s[0]) == bound
    assert _steps(result.lower_bound_s) == bound
    assert result.T_star_is_upper_bound is False
    assert result.solo_is_upper_bound == (False,)
    assert result.interaction_cost_s == 0.0
    assert result.makespan_s == pytest.approx(result.T_star_s + 1.0)
    states = result.time_states
    assert states is not None
    assert np.all(states[:, 0, 3] <= 0.3 + 1e-12)
    assert np.all(np.abs(np.diff(states[:, 0, 3])) <= 0.02 + 1e-9)


def test_unreachable_goal_is_infeasible_not_a_number() -> None:
    result = solve_oracle(solo(0.0, duration=3.0), settings=FAST)
    assert result.status == "infeasible"
    assert "1-D bound" in result.reason
    assert result.T_star_s is None and result.delta_v is None and result.makespan_s is None
    assert result.time_states is None


def test_driving_into_a_wall_within_one_step_is_infeasible() -> None:
    scenario = scenario_from_dict({
        "name": "wall", "dt": 0.2, "duration": 10.0, "limits": LIMITS, "goal_tolerance": TOL,
        "obstacles": [{"segment": {"start": [0.15, -1.0], "end": [0.15, 1.0]}}],
        "agents": [{"start": {"x": 0.0, "y": 0.0, "theta": 0.0, "v": 0.3},
                    "goal": [-1.0, 0.0], "radius": 0.1}]})
    result = solve_oracle(scenario, settings=FAST)
    assert result.status == "infeasible"
    assert "first step" in result.reason
    assert result.T_star_s is None


# Two robots -----------------------------------------------------------------------------------
def test_short_doorway_costs_an_interaction_and_says_upper_bound() -> None:
    scenario = short_doorway()
    result = solve_oracle(scenario, settings=FAST, desired=preferred(scenario))
    assert result.status == "solved"
    assert result.solo_times_s == (5.2, 5.2)
    assert result.solo_is_upper_bound == (False, False)
    assert result.T_star_s == pytest.approx(5.8)
    assert result.interaction_cost_s == pytest.approx(0.6)
    assert result.T_star_is_upper_bound is True
    assert result.min_clearance_m is not None and result.min_clearance_m >= 0.0
    assert result.makespan_s == pytest.approx(6.8)
    assert result.delta_v is not None and result.delta_path is not None


def test_canonical_intersection_passes_together_at_the_solo_time() -> None:
    scenario = canonical_intersection()
    result = solve_oracle(scenario, settings=FAST, desired=preferred(scenario))
    assert result.status == "solved"
    assert result.T_star_s == pytest.approx(9.2)
    assert result.solo_times_s == (9.2, 9.2)
    assert result.T_star_is_upper_bound is False  # T* equals the 1-D bound: proven
    assert result.interaction_cost_s == 0.0
    assert result.min_clearance_m == pytest.approx(0.0, abs=1e-4)  # they touch
    assert result.delta_v == pytest.approx(0.0084, abs=5e-4)


def test_canonical_intersection_with_a_centimetre_margin() -> None:
    scenario = canonical_intersection()
    result = solve_oracle(scenario, margin=0.01, settings=FAST, desired=preferred(scenario))
    assert result.T_star_s == pytest.approx(9.2)
    assert result.min_clearance_m is not None and result.min_clearance_m >= 0.01 - 1e-6


@pytest.mark.slow
def test_canonical_doorway() -> None:
    scenario = canonical_doorway()
    result = solve_oracle(scenario, desired=preferred(scenario))
    assert result.status == "solved"
    assert result.solo_times_s == (11.2, 11.2)
    assert result.T_star_s == pytest.approx(11.8)
    assert result.T_star_is_upper_bound is True
    assert result.interaction_cost_s == pytest.approx(0.6)
    assert result.delta_v == pytest.approx(0.0040, abs=3e-4)


# Results, cache and command -------------------------------------------------------------------
def test_json_round_trip() -> None:
    scenario = solo(0.3)
    result = solve_oracle(scenario, settings=FAST, desired=preferred(scenario))
    text = json.dumps(result.to_json_dict())
    again = OracleResult.from_json_dict(json.loads(text))
    assert again.to_json_dict() == result.to_json_dict()
    assert isinstance(again.time_states, np.ndarray)


@pytest.fixture
def no_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """Desired paths without the solo MPC-CBF runs, wherever the oracle asks for them."""
    monkeypatch.setattr("mpc_smg.oracle.row.desired_paths", preferred)
    monkeypatch.setattr("mpc_smg.reference.desired_paths", preferred)


def test_cache_hit_returns_the_same_result_without_solving(
        tmp_path, monkeypatch: pytest.MonkeyPatch, no_reference: None) -> None:
    monkeypatch.setenv("SMG_CACHE_DIR", str(tmp_path))
    scenario = solo(0.3)
    first = oracle_row(scenario)
    assert len(list((tmp_path / "oracle").glob("*.json"))) == 1

    def boom(*args: object, **kwargs: object) -> OracleResult:
        raise AssertionError("recomputed despite the cache")

    monkeypatch.setattr("mpc_smg.oracle.row.solve_oracle", boom)
    second = oracle_row(scenario)
    assert second.to_json_dict() == first.to_json_dict()
    with pytest.raises(AssertionError, match="recomputed"):
        oracle_row(scenario, margin=0.01)  # another margin is another key


def _cli() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Test host."""

    register(app)
    return app


def test_command_writes_a_run_folder(tmp_path, monkeypatch: pytest.MonkeyPatch,
                                     no_reference: None) -> None:
    monkeypatch.setenv("SMG_CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / "solo.yaml"
    path.write_text(solo(0.3).to_yaml(), encoding="utf-8")
    out = tmp_path / "run"
    res = CliRunner().invoke(_cli(), ["oracle", str(path), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "proven minimum" in res.output
    figures = json.loads((out / "oracle.json").read_text())
    assert figures["status"] == "solved"
    with np.load(out / "plans.npz") as plans:
        assert plans["time_states"].shape[1:] == (1, 4)
    assert (out / "trajectories.png").stat().st_size > 0


@pytest.mark.parametrize("args", [["oracle", "no-such-scenario"],
                                  ["oracle", "missing.yaml"],
                                  ["oracle", "intersection", "--margin", "-0.1"]])
def test_bad_input_is_one_line_and_status_2(tmp_path, args: list[str]) -> None:
    out = tmp_path / "run"
    res = CliRunner().invoke(_cli(), [*args, "--out", str(out)])
    assert res.exit_code == 2
    assert res.output.strip().startswith("error:")
    assert len(res.output.strip().splitlines()) == 1
    assert not out.exists()
