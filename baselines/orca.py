r"""ORCA (van den Berg et al. 2011, "Reciprocal n-Body Collision Avoidance") as the classic,
non-learned baseline: the reference RVO2 library through its ``pyrvo`` binding.

Per robot and step (:meth:`OrcaController.act`), decentralised: an RVO2 simulator that holds the
static map (each obstacle as a convex polygon that contains it, computed once at reset) gets this
robot and the robots it observes, each with its observed position, velocity and radius; this
robot prefers the velocity along its preferred path
(:func:`baselines.nominal.path_target_velocity`), the others are assumed to keep theirs.
RVO2's linear programs give this robot's new velocity, which the unicycle follows by heading
tracking (:func:`baselines.nominal.track_velocity`).

ORCA assumes holonomic robots that take their new velocity at once; a unicycle with bounded
turn rate and acceleration only tracks it, so ORCA's guarantee does not carry over. A contact
is recorded by the simulator like any other.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from baselines.errors import BaselineError
from baselines.nominal import path_target_velocity, track_velocity
from mpc_smg.control.controllers.base import Observation, RobotSetup, StepInfo
from mpc_smg.env.observation import ObservationSpec, Observer
from mpc_smg.model.dynamics import clip_control
from mpc_smg.model.geometry import Capsules, merge_circle_chains

__all__ = ["OrcaController", "OrcaParams", "capsule_polygon"]


class OrcaParams(BaseModel):
    """ORCA's settings (a ``--params`` file); RVO2's names in parentheses."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["orca"] = "orca"
    time_horizon: float = Field(2.0, gt=0)
    """s: reciprocal avoidance of robots over this horizon (``timeHorizon``)."""
    time_horizon_obstacles: float = Field(1.0, gt=0)
    """s: avoidance of static obstacles over this horizon (``timeHorizonObst``)."""
    neighbor_distance: float = Field(1.0, gt=0)
    """m: robots and obstacles farther than this are ignored (``neighborDist``)."""
    max_neighbors: int = Field(10, ge=1)
    lookahead: float = Field(0.3, gt=0)
    """m along the preferred path: the point the preferred velocity aims at."""
    polygon_sides: int = Field(8, ge=2)
    """Polygon vertices per half circle of an obstacle's outline."""


def capsule_polygon(start: np.ndarray, end: np.ndarray, radius: float, sides: int
                    ) -> list[list[float]]:
    """A counter-clockwise convex polygon containing the capsule (every edge at distance
    ``>= radius`` from the core); a wall (radius 0) is its two end points."""
    if radius <= 0:
        return [list(map(float, start)), list(map(float, end))]
    d = np.asarray(end, float) - np.asarray(start, float)
    axis = math.atan2(d[1], d[0]) if np.hypot(*d) > 0 else 0.0
    step = math.pi / sides
    rho = radius / math.cos(step / 2)
    pts = []
    for centre, base in ((end, axis - math.pi / 2), (start, axis + math.pi / 2)):
        for k in range(sides):
            ang = base + (k + 0.5) * step
            pts.append([float(centre[0] + rho * math.cos(ang)),
                        float(centre[1] + rho * math.sin(ang))])
    return pts


class OrcaController:
    """ORCA for one robot (the Controller protocol of :mod:`mpc_smg.control.controllers`)."""

    name = "orca"

    def __init__(self, params: OrcaParams | None = None) -> None:
        try:
            import pyrvo
        except ModuleNotFoundError as exc:
            raise BaselineError(f"orca: needs the pyrvo package ({exc}); pip install -e .") \
                from exc
        self._pyrvo = pyrvo
        self.params = params or OrcaParams()
        self.observer: Observer | None = None

    def reset(self, setup: RobotSetup) -> None:
        p = self.params
        self.setup = setup
        self.observer = Observer(ObservationSpec(sensing_radius=p.neighbor_distance,
                                                 lookahead=p.lookahead), setup)
        walls: Capsules = merge_circle_chains(setup.obstacles)
        self.polygons = [capsule_polygon(start, end, float(radius), p.polygon_sides)
                         for start, end, radius in zip(walls.start, walls.end, walls.radius,
                                                       strict=True)]

    def _simulator(self) -> Any:
        """A fresh RVO2 simulator with the map. Made at every step: reusing one across steps
        (``clear_agents``) made the answers depend on what the process had run before."""
        p, setup = self.params, self.setup
        sim = self._pyrvo.RVOSimulator(setup.dt, p.neighbor_distance, p.max_neighbors,
                                       p.time_horizon, p.time_horizon_obstacles, setup.radius,
                                       setup.limits.v_max)
        for polygon in self.polygons:
            sim.add_obstacle(polygon)
        sim.process_obstacles()
        return sim

    def act(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        if self.observer is None:
            raise RuntimeError(f"{self.name}: act() before reset()")
        state = np.asarray(obs.state, dtype=float)
        lim, dt = self.setup.limits, self.setup.dt
        self.observer.progress(state[:2])
        preferred = path_target_velocity(state, self.observer)
        sim = self._simulator()
        me = sim.add_agent([float(state[0]), float(state[1])])
        sim.set_agent_velocity(me, [float(state[3] * math.cos(state[2])),
                                    float(state[3] * math.sin(state[2]))])
        sim.set_agent_pref_velocity(me, [float(preferred[0]), float(preferred[1])])
        for x, y, theta, v, r in np.asarray(obs.others, dtype=float).reshape(-1, 5):
            j = sim.add_agent([float(x), float(y)])
            vel = [float(v * math.cos(theta)), float(v * math.sin(theta))]
            sim.set_agent_radius(j, float(r))
            sim.set_agent_velocity(j, vel)
            sim.set_agent_pref_velocity(j, vel)
        sim.do_step()
        new = sim.get_agent_velocity(me)
        velocity = np.array([new.x, new.y])
        u = track_velocity(state, velocity, dt, lim)
        u = clip_control(u, state[3], dt, lim.a_max, lim.omega_max, lim.v_max)
        return u, StepInfo(extras={"orca_speed": float(np.hypot(*velocity))})
