"""Built-in scenarios, suites, builders and every way a scenario file can be wrong."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from mpc_smg.errors import ScenarioError
from mpc_smg.model.geometry import point_distances
from mpc_smg.scenario import CircleObstacle, Scenario, load_scenario, scenario_from_dict
from mpc_smg.scenarios import (
    BUILTIN,
    doorway,
    doorway_3,
    get_scenario,
    get_suite,
    intersection,
    intersection_4,
    list_scenarios,
    list_suites,
)

BUILTIN_NAMES = ("doorway", "doorway-3", "intersection", "intersection-4")


def _circles(scenario: Scenario) -> list[tuple[tuple[float, float], float]]:
    return [(ob.circle.center, ob.circle.radius) for ob in scenario.obstacles
            if isinstance(ob, CircleObstacle)]


def _clearance(scenario: Scenario, point: tuple[float, float]) -> float:
    """Distance from a point to the nearest obstacle surface."""
    return float(np.min(point_distances(np.array(point), scenario.capsules())))


# Built-ins -------------------------------------------------------------------------------------
def test_every_builtin_is_listed_with_a_description_and_its_own_name() -> None:
    assert [name for name, _ in list_scenarios()] == sorted(BUILTIN_NAMES)
    for name, description in list_scenarios():
        assert description, name
        assert get_scenario(name).name == name
    assert set(BUILTIN) == set(BUILTIN_NAMES)


def test_doorway_is_the_canonical_one() -> None:
    s = get_scenario("doorway")
    circles = _circles(s)
    assert len(circles) == len(s.obstacles) == 18
    expected = sorted((1.0, sign * (0.25 + 0.1 * k)) for k in range(9) for sign in (1, -1))
    got = sorted(center for center, _ in circles)
    np.testing.assert_allclose(got, expected, atol=1e-12, rtol=0)
    assert {radius for _, radius in circles} == {0.1}
    assert (s.dt, s.duration) == (0.2, 18.0)
    assert (s.limits.v_max, s.limits.a_max, s.limits.omega_max) == (0.3, 0.1, 0.5)
    assert (s.goal_tolerance.position, s.goal_tolerance.speed) == (0.05, 0.05)
    assert [(a.start.x, a.start.y, a.start.v) for a in s.agents] == [(-1.0, 0.5, 0.3),
                                                                     (-1.0, -0.5, 0.3)]
    assert [a.goal for a in s.agents] == [(2.0, -0.15), (2.0, 0.15)]
    assert all(a.radius == 0.1 and a.via == [(1.0, 0.0)] for a in s.agents)
    assert all(a.start.theta == "facing_goal" for a in s.agents)


def test_doorway_gap_is_0_3_m_free_and_fits_one_robot() -> None:
    s = doorway()
    assert _clearance(s, (1.0, 0.0)) == pytest.approx(0.15, abs=1e-12)
    assert _clearance(s, (1.0, 0.15)) == pytest.approx(0.0, abs=1e-12)
    assert _clearance(s, (1.0, -0.15)) == pytest.approx(0.0, abs=1e-12)
    # The rest of the column is solid: every point of the wall line is inside some circle.
    wall = np.concatenate([np.linspace(0.16, 1.15, 100), -np.linspace(0.16, 1.15, 100)])
    assert all(_clearance(s, (1.0, y)) < 0 for y in wall)
    radius = s.agents[0].radius
    assert 2 * radius < 0.3 < 4 * radius  # one robot at a time


def test_intersection_is_the_canonical_one_with_corners_once() -> None:
    s = get_scenario("intersection")
    centers = [center for center, _ in _circles(s)]
    assert len(centers) == len(set(centers)) == len(s.obstacles) == 60
    steps = [round(0.1 * k, 10) for k in range(3, 11)]
    expected = ({(sx * 0.3, sy * y) for sx in (1, -1) for sy in (1, -1) for y in steps}
                | {(sx * x, sy * 0.3) for sx in (1, -1) for sy in (1, -1) for x in steps})
    assert len(expected) == 60
    assert {(round(x, 10), round(y, 10)) for x, y in centers} == expected
    assert _clearance(s, (0.0, -0.8)) == pytest.approx(0.2)  # corridor 0.4 m free
    assert [(a.start.x, a.start.y, a.start.v, a.goal) for a in s.agents] == [
        (0.0, -1.0, 0.0, (0.0, 1.0)), (-1.0, 0.0, 0.0, (1.0, 0.0))]
    assert [a.start.theta for a in s.agents] == [math.pi / 2, 0.0]
    assert all(a.via == [] for a in s.agents)
    assert s.duration == 18.0


def test_doorway_3_has_three_robots_from_one_side_through_the_gap() -> None:
    s = doorway_3()
    assert s.n_agents == 3 and s.duration == 30.0
    assert sorted(center for center, _ in _circles(s)) == sorted(
        center for center, _ in _circles(doorway()))
    assert all(a.start.x < 1.0 < a.goal[0] and a.via == [(1.0, 0.0)] for a in s.agents)
    assert all(_clearance(s, (a.start.x, a.start.y)) > a.radius for a in s.agents)


def test_intersection_4_queues_two_robots_per_arm_inside_the_corridors() -> None:
    s = intersection_4()
    assert s.n_agents == 4 and s.duration == 30.0
    centers = [center for center, _ in _circles(s)]
    assert len(centers) == len(set(centers))
    assert max(abs(c) for center in centers for c in center) == pytest.approx(1.8)
    x = s.initial_states()
    a_arm, b_arm = x[:2], x[2:]
    assert np.allclose(a_arm[:, 0], 0.0) and np.allclose(a_arm[:, 2], math.pi / 2)
    assert np.allclose(b_arm[:, 1], 0.0) and np.allclose(b_arm[:, 2], 0.0)
    for arm in (a_arm, b_arm):
        assert np.linalg.norm(arm[0, :2] - arm[1, :2]) == pytest.approx(0.5)
    goals = s.goals()
    # The leader of each queue takes the farther goal, so it never blocks its follower.
    assert goals[0, 1] - goals[1, 1] == pytest.approx(0.5)
    assert goals[2, 0] - goals[3, 0] == pytest.approx(0.5)
    # Every start lies between the walls, not past their end.
    assert all(abs(p) <= 1.8 for p in x[:, :2].ravel())


def test_initial_states_resolve_facing_goal() -> None:
    x = doorway().initial_states()
    assert x.shape == (2, 4)
    assert x[0, 2] == pytest.approx(math.atan2(-0.15 - 0.5, 2.0 + 1.0))
    assert x[1, 2] == pytest.approx(math.atan2(0.15 + 0.5, 2.0 + 1.0))
    np.testing.assert_array_equal(x[:, 3], [0.3, 0.3])


def test_get_scenario_reads_a_yaml_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text(doorway(name="mine").to_yaml(), encoding="utf-8")
    assert get_scenario(str(path)) == doorway(name="mine")
    assert get_scenario(path) == doorway(name="mine")


# Builders --------------------------------------------------------------------------------------
def test_builder_overrides_one_field_and_keeps_the_rest() -> None:
    s = doorway(duration=20)
    assert s.duration == 20.0
    assert s.model_dump(exclude={"duration"}) == doorway().model_dump(exclude={"duration"})


def test_builder_merges_nested_limits() -> None:
    s = intersection(limits={"v_max": 0.2})
    assert (s.limits.v_max, s.limits.a_max, s.limits.omega_max) == (0.2, 0.1, 0.5)
    s = doorway(limits={"a_max": 0.2})
    assert (s.limits.v_max, s.limits.a_max, s.limits.omega_max) == (0.3, 0.2, 0.5)


def test_builder_overrides_are_validated() -> None:
    # The doorway robots start at 0.3 m/s, so a lower v_max makes them invalid.
    with pytest.raises(ScenarioError, match=r"agents\[0\]\.start\.v: .*outside the limits"):
        doorway(limits={"v_max": 0.2})
    with pytest.raises(ScenarioError, match=r"colour: unknown field"):
        doorway_3(colour="red")
    with pytest.raises(ScenarioError, match=r"dt: must be > 0"):
        intersection_4(dt=0)


# Suites ----------------------------------------------------------------------------------------
def test_suites_are_listed() -> None:
    assert [name for name, _ in list_suites()] == ["doorway-28", "intersection-9"]
    assert all(description for _, description in list_suites())


def test_doorway_28_is_the_design_grid_mirrored_about_y0() -> None:
    suite = get_suite("doorway-28")
    labels = [label for label, _ in suite]
    assert len(suite) == len(set(labels)) == 28
    assert "x-1.0_y0.5_g0.15_facing" in labels
    assert len({s.model_dump_json(exclude={"name"}) for _, s in suite}) == 28
    configs = set()
    canonical = doorway()
    for label, s in suite:
        assert isinstance(s, Scenario) and label in s.name
        assert s.obstacles == canonical.obstacles and s.limits == canonical.limits
        assert (s.dt, s.duration) == (canonical.dt, canonical.duration)
        x = s.initial_states()
        (g1x, g1y), (g2x, g2y) = s.goals()
        # Robot 2 is robot 1 mirrored about y = 0 (position, heading, goal).
        np.testing.assert_allclose(x[1], x[0] * [1, -1, -1, 1], atol=1e-15)
        assert (g2x, g2y) == (g1x, -g1y) == (2.0, -g1y)
        assert all(a.via == [(1.0, 0.0)] for a in s.agents)
        np.testing.assert_array_equal(x[:, 3], [0.3, 0.3])
        if label.endswith("_facing"):
            heading = "facing"
            assert x[0, 2] == pytest.approx(math.atan2(g1y - x[0, 1], g1x - x[0, 0]))
        else:
            heading = "zero"
            assert x[0, 2] == 0.0
        configs.add((x[0, 0], x[0, 1], -g1y, heading))
    expected = {(x0, y0, gy, h) for x0 in (-1.0, -0.5)
                for y0, gy in ((0.5, 0.15), (0.5, 0.30), (0.5, 0.45), (0.4, 0.15), (0.4, 0.35),
                               (0.3, 0.15), (0.3, 0.25))
                for h in ("facing", "zero")}
    assert configs == expected


def test_intersection_9_is_the_start_goal_distance_grid() -> None:
    suite = get_suite("intersection-9")
    assert len({label for label, _ in suite}) == 9
    canonical = intersection()
    configs = set()
    for _, s in suite:
        assert s.obstacles == canonical.obstacles
        x = s.initial_states()
        goals = s.goals()
        ds, dg = -x[0, 1], goals[0, 1]
        np.testing.assert_allclose(x, [[0.0, -ds, math.pi / 2, 0.0], [-ds, 0.0, 0.0, 0.0]])
        np.testing.assert_allclose(goals, [[0.0, dg], [dg, 0.0]])
        configs.add((ds, dg))
    assert configs == {(a, b) for a in (0.8, 1.0, 1.2) for b in (0.8, 1.0, 1.2)}


def test_unknown_suite_names_the_valid_ones() -> None:
    with pytest.raises(ScenarioError, match=r"'doorway-29'.*doorway-28, intersection-9"):
        get_suite("doorway-29")


# YAML round trip -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BUILTIN_NAMES)
def test_yaml_round_trip(name: str, tmp_path: Path) -> None:
    s = get_scenario(name)
    path = tmp_path / f"{name}.yaml"
    path.write_text(s.to_yaml(), encoding="utf-8")
    assert load_scenario(path) == s


def test_yaml_round_trip_of_a_suite_member(tmp_path: Path) -> None:
    _, s = get_suite("doorway-28")[5]
    path = tmp_path / "member.yaml"
    path.write_text(s.to_yaml(), encoding="utf-8")
    assert load_scenario(path) == s
    np.testing.assert_array_equal(load_scenario(path).initial_states(), s.initial_states())


# Bad inputs: every one is a ScenarioError naming the field and the reason -----------------------
VALID: dict[str, Any] = {
    "name": "probe",
    "obstacles": [{"circle": {"center": [1.0, 0.25], "radius": 0.1}},
                  {"segment": {"start": [1.0, 0.15], "end": [1.0, 2.0]}}],
    "agents": [
        {"start": {"x": -1.0, "y": 0.5, "theta": "facing_goal", "v": 0.3}, "goal": [2.0, -0.15]},
        {"start": {"x": -1.0, "y": -0.5, "theta": 0.0, "v": 0.0}, "goal": [2.0, 0.15]},
    ],
}


def _set(path: str, value: Any) -> dict[str, Any]:
    """A copy of VALID with one dotted field set (``None`` value deletes the field)."""
    data = copy.deepcopy(VALID)
    *parents, leaf = path.split(".")
    node: Any = data
    for key in parents:
        node = node[int(key)] if key.isdigit() else node[key]
    if value is None:
        del node[int(leaf) if leaf.isdigit() else leaf]
    elif leaf.isdigit():
        node[int(leaf)] = value
    else:
        node[leaf] = value
    return data


def test_the_probe_scenario_is_valid(tmp_path: Path) -> None:
    path = tmp_path / "probe.yaml"
    path.write_text(yaml.safe_dump(VALID), encoding="utf-8")
    assert load_scenario(path).n_agents == 2


BAD_FIELDS = [
    # (id, data, field named in the message, reason in the message)
    ("unknown-top", _set("colour", "red"), "colour", "unknown field"),
    ("unknown-agent", _set("agents.0.speed", 0.1), "agents[0].speed", "unknown field"),
    ("unknown-start", _set("agents.1.start.z", 0.0), "agents[1].start.z", "unknown field"),
    ("unknown-limit", _set("limits", {"v_maximum": 0.3}), "limits.v_maximum", "unknown field"),
    ("unknown-obstacle", _set("obstacles.0", {"box": {"center": [0, 0]}}), "obstacles[0].box",
     "unknown field"),
    ("typo-circle", _set("obstacles.0.circle.centre", [1.0, 0.25]), "obstacles[0].circle.centre",
     "unknown field"),
    ("type-dt", _set("dt", "fast"), "dt", "wrong type"),
    ("type-x", _set("agents.0.start.x", "left"), "agents[0].start.x", "wrong type"),
    ("type-theta", _set("agents.0.start.theta", "north"), "agents[0].start.theta", "wrong type"),
    ("type-goal", _set("agents.0.goal", "home"), "agents[0].goal", "wrong type"),
    ("type-agents", _set("agents", {"a": 1}), "agents", "wrong type"),
    ("type-obstacle", _set("obstacles.1", "wall"), "obstacles[1]", "wrong type"),
    ("type-name", _set("name", 3), "name", "wrong type"),
    ("missing-agents", _set("agents", None), "agents", "missing field"),
    ("missing-goal", _set("agents.0.goal", None), "agents[0].goal", "missing field"),
    ("missing-x", _set("agents.1.start.x", None), "agents[1].start.x", "missing field"),
    ("missing-circle-radius", _set("obstacles.0.circle.radius", None),
     "obstacles[0].circle.radius", "missing field"),
    ("missing-segment-end", _set("obstacles.1.segment.end", None), "obstacles[1].segment.end",
     "missing field"),
    ("nan-x", _set("agents.0.start.x", math.nan), "agents[0].start.x", "finite"),
    ("nan-goal", _set("agents.1.goal", [math.nan, 0.0]), "agents[1].goal[0]", "finite"),
    ("inf-dt", _set("dt", math.inf), "dt", "finite"),
    ("inf-vmax", _set("limits", {"v_max": -math.inf}), "limits.v_max", "finite"),
    ("nan-radius", _set("obstacles.0.circle.radius", math.nan), "obstacles[0].circle.radius",
     "finite"),
    ("nan-via", _set("agents.0.via", [[math.nan, 0.0]]), "agents[0].via[0][0]", "finite"),
    ("dt-zero", _set("dt", 0), "dt", "must be > 0"),
    ("dt-negative", _set("dt", -0.2), "dt", "must be > 0"),
    ("duration-zero", _set("duration", 0.0), "duration", "must be > 0"),
    ("tolerance-zero", _set("goal_tolerance", {"position": 0}), "goal_tolerance.position",
     "must be > 0"),
    ("agent-radius-zero", _set("agents.0.radius", 0), "agents[0].radius", "must be > 0"),
    ("agent-radius-negative", _set("agents.1.radius", -0.1), "agents[1].radius", "must be > 0"),
    ("obstacle-radius-zero", _set("obstacles.0.circle.radius", 0.0),
     "obstacles[0].circle.radius", "must be > 0"),
    ("obstacle-radius-negative", _set("obstacles.0.circle.radius", -0.1),
     "obstacles[0].circle.radius", "must be > 0"),
    ("segment-a-point", _set("obstacles.1.segment.end", [1.0, 0.15]), "obstacles[1].segment",
     "start and end coincide"),
    ("speed-above-vmax", _set("agents.0.start.v", 0.31), "agents[0].start.v",
     "outside the limits [0, 0.3]"),
    ("speed-above-lower-vmax", _set("limits", {"v_max": 0.2}), "agents[0].start.v",
     "outside the limits [0, 0.2]"),
    ("speed-negative", _set("agents.1.start.v", -0.1), "agents[1].start.v", "must be >= 0"),
    ("overlap-at-start", _set("agents.1.start", {"x": -1.0, "y": 0.35}), "agents[1].start",
     "robots 0 and 1 overlap at the start"),
    ("start-in-obstacle", _set("agents.0.start", {"x": 1.0, "y": 0.3}), "agents[0].start",
     "inside obstacle 0"),
    ("start-on-wall", _set("agents.1.start", {"x": 1.05, "y": 1.0}), "agents[1].start",
     "inside obstacle 1"),
    ("goal-in-obstacle", _set("agents.1.goal", [1.0, 0.2]), "agents[1].goal",
     "inside obstacle 0"),
    ("no-robots", _set("agents", []), "agents", "the robot list is empty"),
]


@pytest.mark.parametrize(("data", "field", "reason"),
                         [case[1:] for case in BAD_FIELDS], ids=[case[0] for case in BAD_FIELDS])
def test_bad_field_in_a_file(data: dict[str, Any], field: str, reason: str,
                             tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {field}: "), message
    assert reason in message, message


@pytest.mark.parametrize(("data", "field", "reason"),
                         [case[1:] for case in BAD_FIELDS], ids=[case[0] for case in BAD_FIELDS])
def test_bad_field_in_a_dict(data: dict[str, Any], field: str, reason: str) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert str(info.value).startswith(f"scenario: {field}: ") and reason in str(info.value)


@pytest.mark.parametrize(("literal", "shown"), [(".nan", "nan"), (".inf", "inf"),
                                                 ("-.inf", "-inf"), (".NaN", "nan")])
def test_non_finite_yaml_literals(literal: str, shown: str, tmp_path: Path) -> None:
    path = tmp_path / "nonfinite.yaml"
    path.write_text(f"dt: {literal}\n" + yaml.safe_dump({"agents": VALID["agents"]}),
                    encoding="utf-8")
    with pytest.raises(ScenarioError, match=rf": dt: must be a finite number, got {shown}$"):
        load_scenario(path)


@pytest.mark.parametrize(("content", "reason"), [
    (b"a: [b\n", r"not a valid YAML file \(line 2\): expected ',' or ']'"),
    (b"agents: {start: [}\n", "not a valid YAML file"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe\xfd", r"not a valid YAML file \(not UTF-8 text\)"),
    (b"\x00\x01\x02garbage", "not a valid YAML file"),
    (b"- 1\n- 2\n", "expected a mapping of scenario fields, got list"),
    (b"just a sentence\n", "expected a mapping of scenario fields, got str"),
    (b"", "expected a mapping of scenario fields, got NoneType"),
])
def test_file_that_is_not_a_scenario_mapping(content: bytes, reason: str,
                                             tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_bytes(content)
    with pytest.raises(ScenarioError, match=reason) as info:
        load_scenario(path)
    assert str(info.value).startswith(str(path))


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.yaml"
    for load in (load_scenario, get_scenario):
        with pytest.raises(ScenarioError, match=r"absent\.yaml: cannot read the file \(No such"):
            load(path)


def test_a_directory_is_not_a_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read the file"):
        load_scenario(tmp_path)


def test_unknown_builtin_names_the_valid_ones() -> None:
    with pytest.raises(ScenarioError) as info:
        get_scenario("doorwya")
    message = str(info.value)
    assert "'doorwya': unknown built-in scenario" in message
    assert "doorway, doorway-3, intersection, intersection-4" in message
