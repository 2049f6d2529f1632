"""The paper's metrics, computed from a :class:`~mpc_smg.sim.Rollout` by one definition.

Every report, study and test reads its numbers from :func:`compute_metrics`, so "success",
"deadlock" or "delta_v" mean the same thing everywhere. The definitions (DESIGN.md, "Metrics")
are written out with formulas in ``docs/metrics.md``.

An episode has exactly one outcome: ``success`` (every robot reached its goal, no collision),
``collision``, ``deadlock`` (no collision, some unfinished robot stuck) or ``timeout`` (no
collision, some robot unfinished, none stuck).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_smg.control.safety.shield import Fallback
from mpc_smg.model.geometry import Capsules, point_distances
from mpc_smg.sim import Rollout

__all__ = [
    "DEADLOCK_DISTANCE",
    "DEADLOCK_WINDOW",
    "AgentMetrics",
    "EpisodeMetrics",
    "clearances",
    "compute_metrics",
    "polyline_distances",
]

DEADLOCK_DISTANCE = 0.05
"""m. An unfinished robot whose positions over the last :data:`DEADLOCK_WINDOW` all lie closer
than this to the window's first position is stuck (DESIGN.md). The largest distance, not the
path length, so jitter in place does not count as progress."""

DEADLOCK_WINDOW = 3.0
"""s. The tail of the episode over which a stuck robot has not moved (DESIGN.md). A full brake
from 0.3 m/s at 0.1 m/s^2 takes this long and covers 0.45 m, so a robot that is merely braking
to yield is not counted as stuck."""


@dataclass(frozen=True)
class AgentMetrics:
    """One robot's share of an episode."""

    reached_time: float | None
    """s; time of the first state within the goal tolerance, None if never reached."""
    collided: bool
    """The robot overlapped another robot or an obstacle at some state."""
    min_clearance: float | None
    """m; smallest surface-to-surface distance to any other robot or obstacle over all states
    (negative: overlap). None when there is nothing to collide with."""
    fallback_steps: int
    """Steps at which the robot's controller fell back (safety filter or brake)."""
    deadlocked: bool
    """Unfinished, stuck over the last :data:`DEADLOCK_WINDOW`, and no collision in the episode."""
    delta_v: float | None
    """m/s; mean ``|v_t - v_{t-1}|`` up to and including arrival; None with no step to count."""
    delta_path: float | None
    """m; mean distance of the positions up to arrival to the desired path; None without one."""


@dataclass(frozen=True)
class EpisodeMetrics:
    """The paper's table row for one episode, plus the per-robot details."""

    success: bool
    collision: bool
    deadlock: bool
    timeout: bool
    makespan: float | None
    """s; the last robot's reached time, only on success."""
    delta_v: float | None
    """m/s; :attr:`AgentMetrics.delta_v` averaged over the robots that have one."""
    delta_path: float | None
    """m; :attr:`AgentMetrics.delta_path` averaged over the robots; None without desired paths."""
    cycle_time_ms: dict[str, float | None]
    """``{"median", "p95"}`` of every controller call (one robot, one step), ms."""
    setup_time_s: float
    """s; the largest controller set-up time over the robots. Each robot builds its own
    controller (decentralised), so the fleet is ready when the slowest one is: the max, not the
    sum."""
    fallback_steps: int
    """Robot-steps with a fallback action (any non-zero code), summed over the robots."""
    per_agent: list[AgentMetrics]
    fallback_counts: dict[str, int] = field(default_factory=dict)
    """Robot-steps by shield stage (:class:`mpc_smg.control.safety.Fallback` name), non-zero counts
    only, the controller's own answers (``NONE``) included."""

    @property
    def outcome(self) -> str:
        """The episode's one outcome: success, collision, deadlock or timeout."""
        return next(k for k in ("success", "collision", "deadlock", "timeout") if getattr(self, k))

    def to_json_dict(self) -> dict[str, Any]:
        """Plain Python values only (no numpy scalars, no NaN or inf), ready for ``json.dump``."""
        return {
            "success": self.success,
            "collision": self.collision,
            "deadlock": self.deadlock,
            "timeout": self.timeout,
            "makespan": _json_float(self.makespan),
            "delta_v": _json_float(self.delta_v),
            "delta_path": _json_float(self.delta_path),
            "cycle_time_ms": {k: _json_float(v) for k, v in self.cycle_time_ms.items()},
            "setup_time_s": _json_float(self.setup_time_s),
            "fallback_steps": int(self.fallback_steps),
            "fallback_counts": dict(self.fallback_counts),
            "per_agent": [
                {
                    "reached_time": _json_float(a.reached_time),
                    "collided": bool(a.collided),
                    "min_clearance": _json_float(a.min_clearance),
                    "fallback_steps": int(a.fallback_steps),
                    "deadlocked": bool(a.deadlocked),
                    "delta_v": _json_float(a.delta_v),
                    "delta_path": _json_float(a.delta_path),
                }
                for a in self.per_agent
            ],
        }


def _json_float(x: float | None) -> float | None:
    """JSON has no NaN or inf: a non-finite number becomes None."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def _mean_or_none(values: list[float | None]) -> float | None:
    defined = [v for v in values if v is not None]
    return float(np.mean(defined)) if defined else None


def polyline_distances(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` (m, 2) to the polyline ``path`` (k, 2), k >= 1: (m,).

    The path's segments are zero-radius capsules, so this is the same distance function as
    for walls (:func:`~mpc_smg.model.geometry.point_distances`).
    """
    path = np.asarray(path, dtype=float)
    if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] == 0:
        raise ValueError(f"path: expected a (k, 2) polyline with k >= 1, got shape {path.shape}")
    starts = path[:-1] if len(path) > 1 else path
    ends = path[1:] if len(path) > 1 else path
    caps = Capsules(starts, ends, np.zeros(len(starts)))
    return point_distances(np.asarray(points, dtype=float), caps).min(axis=1)


def clearances(positions: np.ndarray, radii: np.ndarray, caps: Capsules) -> np.ndarray:
    """(k, n) smallest surface-to-surface distance of each robot in each of ``k`` snapshots
    ``positions`` (k, n, 2) (inf if alone in an empty map). Negative means overlap, so ``< 0``
    is exactly DESIGN.md's collision (the one contact test: metrics and :mod:`mpc_smg.env`)."""
    pos = np.asarray(positions, dtype=float)
    n_states, n = pos.shape[:2]
    centre = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
    robot_gap = centre - (radii[:, None] + radii[None, :])
    robot_gap[:, np.arange(n), np.arange(n)] = np.inf
    clear = robot_gap.min(axis=2) if n > 1 else np.full((n_states, n), np.inf)
    if len(caps):
        wall_gap = point_distances(pos.reshape(-1, 2), caps).reshape(n_states, n, len(caps))
        clear = np.minimum(clear, wall_gap.min(axis=2) - radii[None, :])
    return clear


def _clearances(rollout: Rollout) -> np.ndarray:
    """(T+1, n) :func:`clearances` of every state of the rollout."""
    return clearances(rollout.states[:, :, :2], rollout.scenario.radii(),
                      rollout.scenario.capsules())


def _reached_steps(rollout: Rollout) -> np.ndarray:
    """(n,) first state index within the goal tolerance, -1 if never."""
    tol = rollout.scenario.goal_tolerance
    dist = np.linalg.norm(rollout.states[:, :, :2] - rollout.scenario.goals()[None], axis=-1)
    inside = (dist < tol.position) & (rollout.states[:, :, 3] < tol.speed)
    return np.where(inside.any(axis=0), inside.argmax(axis=0), -1)


def _stuck(rollout: Rollout) -> np.ndarray:
    """(n,) the robot stayed within DEADLOCK_DISTANCE of the window's first position over the
    last DEADLOCK_WINDOW (the whole episode if it is shorter)."""
    pos = rollout.states[:, :, :2]
    k = round(DEADLOCK_WINDOW / rollout.scenario.dt)
    window = pos[max(0, pos.shape[0] - 1 - k) :]
    moved = np.linalg.norm(window - window[0], axis=-1).max(axis=0)
    return moved < DEADLOCK_DISTANCE


def compute_metrics(rollout: Rollout, desired_paths: list[np.ndarray] | None) -> EpisodeMetrics:
    """All metrics of one episode.

    ``desired_paths[i]`` is robot ``i``'s reference polyline (m, 2) for ``delta_path`` (by
    DESIGN.md, its solo MPC-CBF run: :mod:`mpc_smg.reference`); None leaves ``delta_path``
    undefined.
    """
    scenario = rollout.scenario
    n = scenario.n_agents
    if desired_paths is not None and len(desired_paths) != n:
        raise ValueError(
            f"desired_paths: expected {n} paths (one per robot), got {len(desired_paths)}"
        )
    clear = _clearances(rollout)
    min_clear = clear.min(axis=0)
    collided = min_clear < 0
    collision = bool(collided.any())
    reached_at = _reached_steps(rollout)
    reached = reached_at >= 0
    deadlocked = ~reached & _stuck(rollout) & (not collision)
    last = rollout.states.shape[0] - 1
    speeds = rollout.states[:, :, 3]
    fallback_per_agent = np.count_nonzero(rollout.fallback != 0, axis=0)

    agents = []
    for i in range(n):
        end = int(reached_at[i]) if reached[i] else last
        dv = np.abs(np.diff(speeds[: end + 1, i]))
        delta_path = None
        if desired_paths is not None:
            pts = rollout.states[: end + 1, i, :2]
            delta_path = float(polyline_distances(pts, desired_paths[i]).mean())
        agents.append(
            AgentMetrics(
                reached_time=float(reached_at[i] * scenario.dt) if reached[i] else None,
                collided=bool(collided[i]),
                min_clearance=float(min_clear[i]) if np.isfinite(min_clear[i]) else None,
                fallback_steps=int(fallback_per_agent[i]),
                deadlocked=bool(deadlocked[i]),
                delta_v=float(dv.mean()) if dv.size else None,
                delta_path=delta_path,
            )
        )

    success = bool(reached.all()) and not collision
    deadlock = bool(deadlocked.any())
    times_ms = np.asarray(rollout.solve_times, dtype=float).ravel() * 1e3
    return EpisodeMetrics(
        success=success,
        collision=collision,
        deadlock=deadlock,
        timeout=not collision and not bool(reached.all()) and not deadlock,
        makespan=float(reached_at.max() * scenario.dt) if success else None,
        delta_v=_mean_or_none([a.delta_v for a in agents]),
        delta_path=_mean_or_none([a.delta_path for a in agents]),
        cycle_time_ms={
            "median": float(np.median(times_ms)) if times_ms.size else None,
            "p95": float(np.percentile(times_ms, 95)) if times_ms.size else None,
        },
        setup_time_s=float(np.max(rollout.setup_times)),
        fallback_steps=int(fallback_per_agent.sum()),
        per_agent=agents,
        fallback_counts={Fallback(int(code)).name: int(count) for code, count in
                         zip(*np.unique(rollout.fallback, return_counts=True), strict=True)},
    )
