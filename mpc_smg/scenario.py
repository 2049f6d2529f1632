"""Scenario, agent and obstacle models; YAML loading and validation.

Every model forbids unknown fields and rejects non-finite numbers, so a typo in a file is an
error, never a silent default. :func:`load_scenario` turns every problem into one
:class:`~mpc_smg.errors.ScenarioError` whose message names the file, the field and the reason.

A scenario must also stay within limits that keep one episode tractable (:data:`MAX_AGENTS`,
:data:`MAX_STEPS`, :data:`MAX_COORDINATE`, :data:`MAX_EXTENT`; docs/scenario-format.md says why).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mpc_smg.errors import ScenarioError
from mpc_smg.model.geometry import Capsules, point_distances
from mpc_smg.model.paths import preferred_path
from mpc_smg.yamlio import read_yaml

__all__ = [
    "MAX_AGENTS",
    "MAX_COORDINATE",
    "MAX_EXTENT",
    "MAX_STEPS",
    "Agent",
    "Circle",
    "CircleObstacle",
    "GoalTolerance",
    "Limits",
    "Scenario",
    "Segment",
    "SegmentObstacle",
    "Start",
    "load_scenario",
    "scenario_from_dict",
]

MAX_AGENTS = 16
"""Robots per scenario. Each robot solves its own problem every step and sees every other robot,
so a step costs about ``n**2``; 16 robots already take minutes per episode with the experts."""
MAX_STEPS = 10_000
"""Control steps per episode (``duration / dt``): 2000 s at the default 0.2 s."""
MAX_COORDINATE = 1000.0
"""m; the largest ``|x|`` or ``|y|`` of any point. Far from the origin, a step of a few
millimetres is lost in the rounding of the position (and 1e300 overflows to NaN)."""
MAX_EXTENT = 20.0
"""m; the whole scene (obstacles, starts, goals, waypoints, with their radii) fits in a square
of this side. A preferred path is searched on a 1 cm grid over its leg: 20 m takes a few
seconds, and the memory grows with the square of the extent."""

FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
Point = tuple[FiniteFloat, FiniteFloat]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


class Limits(_Strict):
    """Actuator and speed limits (the paper's values by default)."""

    v_max: PositiveFloat = 0.3
    """Largest forward speed, m/s; the smallest is 0 (robots never reverse)."""
    a_max: PositiveFloat = 0.1
    """Largest |acceleration|, m/s^2."""
    omega_max: PositiveFloat = 0.5
    """Largest |turn rate|, rad/s."""


class GoalTolerance(_Strict):
    """A robot has reached its goal when both distances are below these values."""

    position: PositiveFloat = 0.05
    """m."""
    speed: PositiveFloat = 0.05
    """m/s."""


class Circle(_Strict):
    center: Point
    radius: PositiveFloat


class Segment(_Strict):
    start: Point
    end: Point

    @model_validator(mode="after")
    def _not_a_point(self) -> Segment:
        if self.start == self.end:
            raise ValueError("segment start and end coincide")
        return self


class CircleObstacle(_Strict):
    circle: Circle


class SegmentObstacle(_Strict):
    segment: Segment


Obstacle = CircleObstacle | SegmentObstacle


class Start(_Strict):
    x: FiniteFloat
    y: FiniteFloat
    theta: FiniteFloat | Literal["facing_goal"] = "facing_goal"
    """rad, or ``facing_goal``: the heading from the start to the goal."""
    v: NonNegativeFloat = 0.0
    """m/s."""


class Agent(_Strict):
    start: Start
    goal: Point
    radius: PositiveFloat = 0.1
    via: list[Point] = Field(default_factory=list)
    """Optional waypoints of the preferred path, in order."""


class Scenario(_Strict):
    """One social mini-game: a static map, robots with starts and goals, and the clock."""

    name: str = "scenario"
    dt: PositiveFloat = 0.2
    """Simulation and control period, s."""
    duration: PositiveFloat = 18.0
    """Episode length, s."""
    limits: Limits = Field(default_factory=Limits)
    goal_tolerance: GoalTolerance = Field(default_factory=GoalTolerance)
    obstacles: list[Obstacle] = Field(default_factory=list)
    agents: list[Agent]

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        if not self.agents:
            raise ValueError("agents: the robot list is empty")
        if len(self.agents) > MAX_AGENTS:
            raise ValueError(f"agents: {len(self.agents)} robots; at most {MAX_AGENTS}")
        steps = self.duration / self.dt
        if steps < 1 - 1e-9:
            raise ValueError(f"duration: {self.duration:g} s is shorter than one step "
                             f"(dt {self.dt:g} s)")
        if steps > MAX_STEPS:
            raise ValueError(f"duration: {self.duration:g} s is {steps:.3g} steps of "
                             f"{self.dt:g} s; at most {MAX_STEPS} steps")
        self._check_extent()
        caps = self.capsules()
        for i, agent in enumerate(self.agents):
            if agent.start.v > self.limits.v_max:
                raise ValueError(
                    f"agents[{i}].start.v: start speed {agent.start.v} is outside the limits "
                    f"[0, {self.limits.v_max}]")
            for label, point in (("start", (agent.start.x, agent.start.y)), ("goal", agent.goal)):
                if len(caps):
                    gap = point_distances(np.array(point), caps) - agent.radius
                    k = int(np.argmin(gap))
                    if gap[k] < 0:
                        raise ValueError(
                            f"agents[{i}].{label}: {label} {tuple(point)} is inside obstacle "
                            f"{k} (clearance {gap[k]:.3f} m)")
        for i in range(len(self.agents)):
            for j in range(i + 1, len(self.agents)):
                a, b = self.agents[i], self.agents[j]
                dist = math.hypot(a.start.x - b.start.x, a.start.y - b.start.y)
                if dist < a.radius + b.radius:
                    raise ValueError(
                        f"agents[{j}].start: robots {i} and {j} overlap at the start "
                        f"(centres {dist:.3f} m apart, radii sum {a.radius + b.radius:.3f} m)")
        return self

    def _boxes(self) -> list[tuple[str, tuple[float, float, float, float]]]:
        """Every placed thing by field name, as ``(xmin, ymin, xmax, ymax)`` with its radius."""
        out: list[tuple[str, tuple[float, float, float, float]]] = []

        def add(field: str, points: list[tuple[float, float]], r: float = 0.0) -> None:
            xs, ys = [p[0] for p in points], [p[1] for p in points]
            out.append((field, (min(xs) - r, min(ys) - r, max(xs) + r, max(ys) + r)))

        for k, ob in enumerate(self.obstacles):
            if isinstance(ob, CircleObstacle):
                add(f"obstacles[{k}].circle", [ob.circle.center], ob.circle.radius)
            else:
                add(f"obstacles[{k}].segment", [ob.segment.start, ob.segment.end])
        for i, a in enumerate(self.agents):
            add(f"agents[{i}].start", [(a.start.x, a.start.y)], a.radius)
            add(f"agents[{i}].goal", [a.goal], a.radius)
            for j, p in enumerate(a.via):
                add(f"agents[{i}].via[{j}]", [p])
        return out

    def _check_extent(self) -> None:
        boxes = self._boxes()
        for field, box in boxes:
            if max(abs(v) for v in box) > MAX_COORDINATE:
                raise ValueError(f"{field}: a coordinate is beyond {MAX_COORDINATE:g} m of the "
                                 f"origin")
        corners = np.array([b for _, b in boxes])
        lo, hi = corners[:, :2].min(axis=0), corners[:, 2:].max(axis=0)
        if np.all(hi - lo <= MAX_EXTENT):
            return
        centre = np.median((corners[:, :2] + corners[:, 2:]) / 2, axis=0)
        reach = np.maximum(np.abs(corners[:, :2] - centre), np.abs(corners[:, 2:] - centre))
        far = boxes[int(np.argmax(reach.max(axis=1)))][0]
        raise ValueError(f"{far}: the scene spans {hi[0] - lo[0]:.3g} m x {hi[1] - lo[1]:.3g} m; "
                         f"it must fit in a {MAX_EXTENT:g} m square")

    # Derived numeric views -------------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def n_steps(self) -> int:
        """Number of control steps in one episode."""
        return round(self.duration / self.dt)

    def capsules(self) -> Capsules:
        """Every static obstacle as a capsule (circles: zero-length core; walls: zero radius)."""
        if not self.obstacles:
            return Capsules.empty()
        starts, ends, radii = [], [], []
        for ob in self.obstacles:
            if isinstance(ob, CircleObstacle):
                starts.append(ob.circle.center)
                ends.append(ob.circle.center)
                radii.append(ob.circle.radius)
            else:
                starts.append(ob.segment.start)
                ends.append(ob.segment.end)
                radii.append(0.0)
        return Capsules(np.array(starts, float), np.array(ends, float), np.array(radii, float))

    def initial_states(self) -> np.ndarray:
        """Start states (n, 4) with ``facing_goal`` resolved."""
        rows = []
        for agent in self.agents:
            s = agent.start
            theta = (math.atan2(agent.goal[1] - s.y, agent.goal[0] - s.x)
                     if s.theta == "facing_goal" else float(s.theta))
            rows.append((s.x, s.y, theta, s.v))
        return np.array(rows, dtype=float)

    def preferred_paths(self) -> list[np.ndarray]:
        """Each robot's preferred path (:func:`mpc_smg.model.paths.preferred_path`); a robot
        with none raises a ScenarioError that names it."""
        caps, starts = self.capsules(), self.initial_states()
        paths = []
        for i, agent in enumerate(self.agents):
            try:
                paths.append(preferred_path(starts[i, :2], np.array(agent.goal), agent.radius,
                                            caps, via=[np.array(p) for p in agent.via]))
            except ScenarioError as exc:
                raise ScenarioError(f"agents[{i}]: {exc}") from None
        return paths

    def goals(self) -> np.ndarray:
        return np.array([a.goal for a in self.agents], dtype=float)

    def radii(self) -> np.ndarray:
        return np.array([a.radius for a in self.agents], dtype=float)

    def resolved(self) -> Scenario:
        """A copy with every ``facing_goal`` heading replaced by its value in rad."""
        data = self.model_dump(mode="json")
        for agent, state in zip(data["agents"], self.initial_states(), strict=True):
            agent["start"]["theta"] = float(state[2])
        return scenario_from_dict(data)

    def with_overrides(self, **overrides: Any) -> Scenario:
        """A validated copy with top-level fields replaced (nested dicts are merged)."""
        return scenario_from_dict(_deep_merge(self.model_dump(mode="json"), overrides))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


def _deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _field_path(loc: tuple[Any, ...]) -> str:
    """Pydantic location -> ``agents[0].start.v``, dropping union-branch tags."""
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif item in ("CircleObstacle", "SegmentObstacle", "float", "literal['facing_goal']"):
            continue
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts) or "scenario"


def _describe(err: Mapping[str, Any]) -> str:
    kind = err["type"]
    if kind == "extra_forbidden":
        return "unknown field"
    if kind == "missing":
        return "missing field"
    if kind == "finite_number":
        return f"must be a finite number, got {err.get('input')!r}"
    if kind in ("greater_than", "greater_than_equal"):
        bound = err.get("ctx", {}).get("gt", err.get("ctx", {}).get("ge"))
        op = ">" if kind == "greater_than" else ">="
        return f"must be {op} {bound}, got {err.get('input')!r}"
    if kind.endswith("_type") or kind.endswith("_parsing") or kind == "literal_error":
        return f"wrong type: {err['msg'].lower()}, got {err.get('input')!r}"
    return str(err["msg"])


_RANK = {"value_error": 3, "extra_forbidden": 2, "missing": 0}


def _specificity(err: Any) -> tuple[int, int]:
    return len(err["loc"]), _RANK.get(err["type"], 1)


def scenario_from_dict(data: Any, source: str = "scenario") -> Scenario:
    """Validate a plain mapping into a :class:`Scenario` or raise one clear ScenarioError."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: expected a mapping of scenario fields, "
                            f"got {type(data).__name__}")
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        # A union (circle | segment) reports every branch; the most specific one is the deepest,
        # and at equal depth a branch's own reason beats "unknown field" beats "missing field".
        err = max(errors, key=_specificity) if errors else None
        if err is None:
            raise ScenarioError(f"{source}: invalid scenario") from exc
        if err["type"] == "value_error":
            msg = str(err["msg"]).removeprefix("Value error, ")
            loc = _field_path(err["loc"])
            text = msg if loc == "scenario" else f"{loc}: {msg}"
            raise ScenarioError(f"{source}: {text}") from exc
        field, reason = _field_path(err["loc"]), _describe(err)
        if field.endswith(".theta"):
            reason += " (a heading in rad, or 'facing_goal')"
        raise ScenarioError(f"{source}: {field}: {reason}") from exc


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file (:func:`mpc_smg.yamlio.read_yaml`: duplicate keys
    are refused, ``1e-1`` is a number), including that every robot has a preferred path."""
    scenario = scenario_from_dict(read_yaml(path, ScenarioError), source=str(path))
    try:
        scenario.preferred_paths()
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    return scenario
