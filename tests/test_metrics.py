"""Metrics on hand-built rollouts whose every value is known in advance."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from mpc_smg.metrics import (
    DEADLOCK_DISTANCE,
    DEADLOCK_WINDOW,
    EpisodeMetrics,
    compute_metrics,
    polyline_distances,
)
from mpc_smg.scenario import Scenario, scenario_from_dict
from mpc_smg.sim import Rollout

DT = 0.2


def _agent(
    start: tuple[float, float], goal: tuple[float, float], radius: float = 0.1, v: float = 0.0
) -> dict[str, Any]:
    return {
        "start": {"x": start[0], "y": start[1], "theta": 0.0, "v": v},
        "goal": list(goal),
        "radius": radius,
    }


def _circle(center: tuple[float, float], radius: float) -> dict[str, Any]:
    return {"circle": {"center": list(center), "radius": radius}}


def _segment(start: tuple[float, float], end: tuple[float, float]) -> dict[str, Any]:
    return {"segment": {"start": list(start), "end": list(end)}}


def _scenario(
    agents: list[dict[str, Any]],
    obstacles: list[dict[str, Any]] | None = None,
    duration: float = 6.0,
) -> Scenario:
    return scenario_from_dict(
        {
            "name": "metrics-test",
            "dt": DT,
            "duration": duration,
            "agents": agents,
            "obstacles": obstacles or [],
        }
    )


def _rollout(
    scenario: Scenario,
    pos: Any,
    speed: Any,
    solve_times: Any = None,
    fallback: Any = None,
    setup_times: Any = None,
) -> Rollout:
    """A rollout with positions (T+1, n, 2) and speeds (T+1, n); headings are irrelevant."""
    pos = np.asarray(pos, dtype=float)
    speed = np.asarray(speed, dtype=float)
    n_states, n = speed.shape
    T = n_states - 1
    states = np.concatenate([pos, np.zeros((n_states, n, 1)), speed[..., None]], axis=2)
    return Rollout(
        scenario=scenario,
        controller="hand-built",
        states=states,
        controls=np.zeros((T, n, 2)),
        solve_times=np.full((T, n), 1e-3) if solve_times is None else np.asarray(solve_times),
        fallback=np.zeros((T, n), int) if fallback is None else np.asarray(fallback, int),
        solver_status=np.full((T, n), "ok", dtype=object),
        setup_times=np.zeros(n) if setup_times is None else np.asarray(setup_times, float),
        preferred_paths=[
            np.array([scenario.initial_states()[i, :2], a.goal])
            for i, a in enumerate(scenario.agents)
        ],
    )


def _line(xs: Any, y: float) -> np.ndarray:
    """Positions (len(xs), 2) along a horizontal line."""
    xs = np.asarray(xs, dtype=float)
    return np.stack([xs, np.full_like(xs, y)], axis=1)


def _outcome(m: EpisodeMetrics) -> tuple[bool, bool, bool, bool]:
    return m.success, m.collision, m.deadlock, m.timeout


# Outcomes --------------------------------------------------------------------------------


def _success_rollout() -> Rollout:
    """Robot 0 arrives at step 5 (at step 4 it is at rest but 0.06 m short); robot 1 sits on its
    goal from step 4 but too fast until step 6. The rollout ends early, as simulate() does."""
    sc = _scenario([_agent((0, 0), (1, 0), v=0.3), _agent((0, 1), (1, 1), v=0.3)])
    x0 = [0.0, 0.3, 0.6, 0.8, 0.94, 1.0, 1.0, 1.0]
    x1 = [0.0, 0.3, 0.6, 0.9, 1.0, 1.0, 1.0, 1.0]
    v0 = [0.3, 0.3, 0.3, 0.2, 0.0, 0.0, 0.0, 0.0]
    v1 = [0.3, 0.3, 0.3, 0.2, 0.06, 0.06, 0.04, 0.0]
    pos = np.stack([_line(x0, 0.0), _line(x1, 1.0)], axis=1)
    return _rollout(sc, pos, np.stack([v0, v1], axis=1))


def test_success_reached_times_and_exact_makespan() -> None:
    roll = _success_rollout()
    assert roll.n_steps < roll.scenario.n_steps
    m = compute_metrics(roll, None)
    assert _outcome(m) == (True, False, False, False)
    assert [a.reached_time for a in m.per_agent] == pytest.approx([5 * DT, 6 * DT])
    assert m.makespan == pytest.approx(6 * DT)


def _head_on(gap: float, stay: int = 20) -> Rollout:
    """Two robots of radius 0.1 meet head-on with centres ``gap`` apart, then stay there."""
    sc = _scenario([_agent((0, 0), (2, 0)), _agent((1, 0), (-1, 0))])
    meet = (1.0 - gap) / 2
    x0 = [0.0, 0.1, 0.2] + [meet] * (stay + 1)
    x1 = [1.0, 0.9, 0.8] + [1.0 - meet] * (stay + 1)
    pos = np.stack([_line(x0, 0.0), _line(x1, 0.0)], axis=1)
    speed = np.zeros((len(x0), 2))
    speed[:3] = 0.3
    return _rollout(sc, pos, speed)


def test_robot_robot_overlap_is_a_collision_not_a_deadlock() -> None:
    m = compute_metrics(_head_on(gap=0.19), None)
    assert _outcome(m) == (False, True, False, False)
    assert [a.collided for a in m.per_agent] == [True, True]
    assert [a.deadlocked for a in m.per_agent] == [False, False]
    assert [a.min_clearance for a in m.per_agent] == pytest.approx([-0.01, -0.01])
    assert m.makespan is None


def test_robot_robot_near_miss_is_not_a_collision() -> None:
    m = compute_metrics(_head_on(gap=0.21, stay=2), None)
    assert not m.collision
    assert [a.collided for a in m.per_agent] == [False, False]
    assert [a.min_clearance for a in m.per_agent] == pytest.approx([0.01, 0.01])


@pytest.mark.parametrize("gap", [0.25, 3.0])
def test_clearance_is_exact_and_touching_is_not_a_collision(gap: float) -> None:
    """Radii 0.125 + 0.125 and centres ``gap`` apart, all exact in binary: a clearance of
    exactly 0 is contact, not overlap; a far pair is exactly ``gap - 0.25`` apart."""
    sc = _scenario([_agent((0, 0), (0, 1), 0.125), _agent((gap, 0), (gap, 1), 0.125)])
    pos = np.array([[[0.0, 0.0], [gap, 0.0]]] * 3)
    m = compute_metrics(_rollout(sc, pos, np.zeros((3, 2))), None)
    assert not m.collision
    assert [a.min_clearance for a in m.per_agent] == [gap - 0.25] * 2


def test_robot_grazing_a_circle_obstacle_collides() -> None:
    """Robot 0 passes 0.19 m from the centre of a circle of radius 0.1 (overlap 0.01 m) and
    still arrives; robot 1 passes 0.21 m from it on the other side."""
    sc = _scenario(
        [_agent((0, 0.19), (2, 0.19)), _agent((0, -0.21), (2, -0.21))], [_circle((1.0, 0.0), 0.1)]
    )
    xs = np.linspace(0.0, 2.0, 21)
    pos = np.stack([_line(xs, 0.19), _line(xs, -0.21)], axis=1)
    speed = np.full((21, 2), 0.3)
    speed[-1] = 0.0
    m = compute_metrics(_rollout(sc, pos, speed), None)
    assert _outcome(m) == (False, True, False, False)
    assert [a.collided for a in m.per_agent] == [True, False]
    assert [a.min_clearance for a in m.per_agent] == pytest.approx([-0.01, 0.01])
    assert m.per_agent[0].reached_time == pytest.approx(20 * DT)


def test_robot_touching_a_segment_wall_collides_but_passing_its_end_does_not() -> None:
    """The wall runs from (1, 0.15) to (1, 2). Robot 0 drives up to 0.05 m from its face;
    robot 1 passes 0.15 m below its end (0 m from the infinite line through it)."""
    sc = _scenario(
        [_agent((0.5, 1.0), (0.5, 1.5)), _agent((0.0, 0.0), (2.0, 0.0))],
        [_segment((1.0, 0.15), (1.0, 2.0))],
    )
    n_states = 21
    x0 = np.minimum(np.linspace(0.5, 1.5, n_states), 0.95)
    pos = np.stack([_line(x0, 1.0), _line(np.linspace(0.0, 2.0, n_states), 0.0)], axis=1)
    speed = np.full((n_states, 2), 0.25)
    m = compute_metrics(_rollout(sc, pos, speed), None)
    assert m.collision
    assert [a.collided for a in m.per_agent] == [True, False]
    assert [a.min_clearance for a in m.per_agent] == pytest.approx([-0.05, 0.05])


def _stopping_robot(stop_step: int, jitter: float = 0.0) -> Rollout:
    """One robot at 0.1 m/s (0.02 m per step) that stops at ``stop_step`` of a 30-step
    episode, 1.6 m or more short of its goal, then wobbles by ``jitter`` in place."""
    sc = _scenario([_agent((0, 0), (2, 0), v=0.1)], duration=6.0)
    t = np.arange(sc.n_steps + 1)
    x = 0.02 * np.minimum(t, stop_step) + jitter * (t > stop_step) * (-1.0) ** t
    speed = np.where(t < stop_step, 0.1, 0.0)
    return _rollout(sc, _line(x, 0.0)[:, None, :], speed[:, None])


def test_deadlock_constants() -> None:
    assert DEADLOCK_DISTANCE == 0.05
    assert DEADLOCK_WINDOW == 3.0


@pytest.mark.parametrize(
    ("stop_step", "deadlocked"),
    [
        (14, True),  # still for the whole 3 s window
        (15, True),  # still from the window's first state: a 4 s window would see 0.1 m
        (17, True),  # 0.04 m into the window
        (18, False),  # 0.06 m into the window; a 2 s window would see no motion at all
    ],
)
def test_deadlock_is_under_5cm_over_the_last_3s(stop_step: int, deadlocked: bool) -> None:
    m = compute_metrics(_stopping_robot(stop_step), None)
    assert m.per_agent[0].deadlocked is deadlocked
    assert _outcome(m) == (False, False, deadlocked, not deadlocked)


def test_jitter_in_place_is_still_a_deadlock() -> None:
    """0.04 m back and forth at every step: a long path, but never 0.05 m from where it was."""
    m = compute_metrics(_stopping_robot(10, jitter=0.02), None)
    assert m.deadlock and not m.timeout


def test_one_stuck_robot_makes_the_episode_a_deadlock() -> None:
    sc = _scenario([_agent((0, 0), (0.2, 0), v=0.1), _agent((0, 1), (2, 1), v=0.1)])
    t = np.arange(sc.n_steps + 1)
    x0 = 0.02 * np.minimum(t, 10)  # reaches (0.2, 0) at step 10
    x1 = 0.02 * np.minimum(t, 5)  # stops at x = 0.1, far from its goal
    pos = np.stack([_line(x0, 0.0), _line(x1, 1.0)], axis=1)
    speed = np.stack([np.where(t < 10, 0.1, 0.0), np.where(t < 5, 0.1, 0.0)], axis=1)
    m = compute_metrics(_rollout(sc, pos, speed), None)
    assert _outcome(m) == (False, False, True, False)
    assert [a.deadlocked for a in m.per_agent] == [False, True]
    assert m.per_agent[0].reached_time == pytest.approx(10 * DT)


def _moving_robot() -> Rollout:
    """One robot at a steady 0.1 m/s for the whole 6 s episode: 0.6 m of a 2 m trip."""
    sc = _scenario([_agent((0, 0), (2, 0), v=0.1)], duration=6.0)
    t = np.arange(sc.n_steps + 1)
    return _rollout(sc, _line(0.02 * t, 0.0)[:, None, :], np.full((len(t), 1), 0.1))


def test_timeout_when_still_moving_at_the_end() -> None:
    m = compute_metrics(_moving_robot(), None)
    assert _outcome(m) == (False, False, False, True)
    assert m.makespan is None
    assert m.per_agent[0].reached_time is None
    assert not m.per_agent[0].deadlocked


# Values ----------------------------------------------------------------------------------


def test_delta_v_counts_steps_up_to_and_including_arrival() -> None:
    """Robot 0 arrives at step 4 (|dv| 0.05, 0, 0.15, 0.1: mean 0.075; the jump after arrival
    is ignored); robot 1 never arrives, so all its steps count (0.1, 0, 0.2, 0, 0: 0.06)."""
    sc = _scenario([_agent((0, 0), (0.5, 0), v=0.3), _agent((0, 1), (2, 1))])
    v0 = [0.3, 0.25, 0.25, 0.1, 0.0, 0.2]
    v1 = [0.0, 0.1, 0.1, 0.3, 0.3, 0.3]
    x0 = [0.0, 0.1, 0.2, 0.3, 0.5, 0.6]
    x1 = [0.0, 0.02, 0.04, 0.1, 0.16, 0.22]
    pos = np.stack([_line(x0, 0.0), _line(x1, 1.0)], axis=1)
    m = compute_metrics(_rollout(sc, pos, np.stack([v0, v1], axis=1)), None)
    assert m.per_agent[0].reached_time == pytest.approx(4 * DT)
    assert [a.delta_v for a in m.per_agent] == pytest.approx([0.075, 0.06])
    assert m.delta_v == pytest.approx(0.0675)


def _offset_paths_rollout() -> tuple[Rollout, list[np.ndarray]]:
    """Robot 0 runs 0.1 m inside an L-shaped desired path and arrives at step 6, then drifts
    0.5 m off it; robot 1 runs 0.3 m beside a straight one and never arrives."""
    sc = _scenario([_agent((0, 0.1), (0.9, 1.0)), _agent((0, 2.3), (3, 2.3))])
    p0 = np.array(
        [
            [0.0, 0.1],
            [0.3, 0.1],
            [0.6, 0.1],
            [0.9, 0.1],
            [0.9, 0.4],
            [0.9, 0.7],
            [0.9, 1.0],
            [0.5, 1.0],
            [0.5, 1.0],
        ]
    )
    p1 = _line(0.1 * np.arange(9), 2.3)
    v0 = [0.3] * 6 + [0.0, 0.2, 0.2]
    roll = _rollout(sc, np.stack([p0, p1], axis=1), np.stack([v0, [0.3] * 9], axis=1))
    paths = [np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), np.array([[0.0, 2.0], [2.0, 2.0]])]
    return roll, paths


def test_delta_path_of_a_constant_offset_is_that_offset() -> None:
    roll, paths = _offset_paths_rollout()
    m = compute_metrics(roll, paths)
    assert m.per_agent[0].reached_time == pytest.approx(6 * DT)
    assert [a.delta_path for a in m.per_agent] == pytest.approx([0.1, 0.3])
    assert m.delta_path == pytest.approx(0.2)


def test_delta_path_undefined_without_desired_paths() -> None:
    roll, _ = _offset_paths_rollout()
    m = compute_metrics(roll, None)
    assert m.delta_path is None
    assert [a.delta_path for a in m.per_agent] == [None, None]


def test_desired_paths_must_match_the_robots() -> None:
    roll, paths = _offset_paths_rollout()
    with pytest.raises(ValueError, match="desired_paths"):
        compute_metrics(roll, paths[:1])


def test_polyline_distance_is_to_segments_not_vertices() -> None:
    path = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    pts = np.array([[1.0, 0.5], [3.0, 1.0], [-1.0, 0.0], [2.0, 3.0]])
    assert polyline_distances(pts, path) == pytest.approx([0.5, 1.0, 1.0, 1.0])
    assert polyline_distances(pts[:1], path[:1]) == pytest.approx([np.hypot(1.0, 0.5)])


def test_cycle_time_fallbacks_and_setup_time() -> None:
    sc = _scenario([_agent((0, 0), (2, 0), v=0.1), _agent((0, 1), (2, 1), v=0.1)])
    T = 10
    xs = 0.02 * np.arange(T + 1)
    pos = np.stack([_line(xs, 0.0), _line(xs, 1.0)], axis=1)
    speed = np.full((T + 1, 2), 0.1)
    times_ms = np.random.default_rng(0).permutation(np.arange(1.0, 21.0)).reshape(T, 2)
    fallback = np.zeros((T, 2), int)
    fallback[2, 0], fallback[5, 0], fallback[7, 1] = 1, 2, 1
    m = compute_metrics(
        _rollout(
            sc, pos, speed, solve_times=times_ms / 1e3, fallback=fallback, setup_times=[0.5, 2.0]
        ),
        None,
    )
    assert m.cycle_time_ms["median"] == pytest.approx(10.5)
    assert m.cycle_time_ms["p95"] == pytest.approx(19.05)  # linear interpolation: 1 + 0.95 * 19
    assert m.fallback_steps == 3
    assert [a.fallback_steps for a in m.per_agent] == [2, 1]
    assert m.fallback_counts == {"NONE": 2 * T - 3, "RELAXED_NLP": 2, "LIVENESS_SATURATED": 1}
    assert m.setup_time_s == pytest.approx(2.0)


def test_min_clearance_to_robots_and_obstacles() -> None:
    """Robots of radii 0.1 and 0.15 cross 0.5 m apart (clearance 0.25); robot 0 also passes
    0.45 m from the centre of a circle of radius 0.2 (clearance 0.15), robot 1 0.95 m (0.6)."""
    sc = _scenario(
        [_agent((-0.5, 0.0), (0.5, 0.0)), _agent((0.5, 0.5), (-0.5, 0.5), 0.15)],
        [_circle((0.0, -0.45), 0.2)],
    )
    xs = np.linspace(-0.5, 0.5, 11)
    pos = np.stack([_line(xs, 0.0), _line(xs[::-1], 0.5)], axis=1)
    m = compute_metrics(_rollout(sc, pos, np.full((11, 2), 0.25)), None)
    assert [a.min_clearance for a in m.per_agent] == pytest.approx([0.15, 0.25])
    assert not m.collision


def test_min_clearance_undefined_with_nothing_around() -> None:
    m = compute_metrics(_moving_robot(), None)
    assert m.per_agent[0].min_clearance is None
    assert m.to_json_dict()["per_agent"][0]["min_clearance"] is None


# JSON ------------------------------------------------------------------------------------

_KEYS = [
    "success",
    "collision",
    "deadlock",
    "timeout",
    "makespan",
    "delta_v",
    "delta_path",
    "cycle_time_ms",
    "setup_time_s",
    "fallback_steps",
    "fallback_counts",
    "per_agent",
]
_AGENT_KEYS = ["reached_time", "collided", "min_clearance", "fallback_steps"]


def _plain(value: Any) -> bool:
    """Only JSON's own Python types, recursively (numpy scalars are not)."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    if isinstance(value, list):
        return all(_plain(v) for v in value)
    return value is None or type(value) in (bool, int, float, str)


@pytest.mark.parametrize("case", ["success", "timeout", "collision"])
def test_json_dict_keys_and_serialisability(case: str) -> None:
    roll, paths = {
        "success": (_success_rollout(), None),
        "timeout": _offset_paths_rollout(),
        "collision": (_head_on(gap=0.19), None),
    }[case]
    d = compute_metrics(roll, paths).to_json_dict()
    assert list(d) == _KEYS
    assert set(d["cycle_time_ms"]) == {"median", "p95"}
    assert all(list(a)[:4] == _AGENT_KEYS for a in d["per_agent"])
    assert _plain(d)
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    if case == "success":
        assert d["makespan"] == pytest.approx(6 * DT)
    else:
        assert d["makespan"] is None
