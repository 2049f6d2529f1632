"""Figures of one rollout: trajectories, speed profiles, clearances and an animation.

Each figure is a plain :class:`~matplotlib.figure.Figure` drawn on its own Agg canvas, never
through pyplot: the functions work headless, leave no figure open in a global registry, and do not
switch the backend of a caller's session (a notebook keeps its own). Every file is written under a
temporary name in the target folder and renamed, so an interrupted run leaves no half file.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Literal

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon

from mpc_smg.model.geometry import Capsules, point_distances
from mpc_smg.sim import Rollout

__all__ = [
    "animate",
    "new_figure",
    "plot_barrier_values",
    "plot_speed_profiles",
    "plot_trajectories",
    "save_png",
]

SNAPSHOTS = 5
"""Robot discs drawn along each trajectory (including start and end) to show timing."""
_OBSTACLE_COLOR = "0.35"
_DPI = 120
_GIF_DPI = 80


def _colors(n: int) -> list[str]:
    return [f"C{i % 10}" for i in range(n)]


def new_figure(width: float, height: float,
                layout: Literal["constrained"] | None = "constrained") -> Figure:
    fig = Figure(figsize=(width, height), layout=layout)
    FigureCanvasAgg(fig)
    return fig


@contextmanager
def _atomic_path(path: Path, suffix: str) -> Iterator[Path]:
    """A temporary name next to ``path`` that replaces it on success and vanishes on failure.

    ``suffix`` ends the temporary name because Pillow picks the image format from it. The file
    is left for the writer to create (not ``mkstemp``) so it gets the usual permissions.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_png(fig: Figure, path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    with _atomic_path(path, ".tmp.png") as tmp:
        fig.savefig(tmp, format="png", dpi=_DPI)
    return path


def _capsule_outline(start: np.ndarray, end: np.ndarray, radius: float) -> np.ndarray:
    """Polygon (k, 2) of a capsule: a half circle around each end, joined by straight sides.

    With ``start == end`` the two halves make a full circle.
    """
    dx, dy = end - start
    axis = np.arctan2(dy, dx)
    half = np.linspace(-np.pi / 2, np.pi / 2, 24)
    arc_end = end + radius * np.stack([np.cos(axis + half), np.sin(axis + half)], axis=1)
    arc_start = start + radius * np.stack([np.cos(axis + np.pi + half),
                                           np.sin(axis + np.pi + half)], axis=1)
    return np.concatenate([arc_end, arc_start])


def _draw_obstacles(ax: Axes, caps: Capsules) -> None:
    """Obstacles to scale (a circle is a capsule of zero length); walls as thick lines."""
    for start, end, radius in zip(caps.start, caps.end, caps.radius, strict=True):
        if radius > 0:
            ax.add_patch(Polygon(_capsule_outline(start, end, radius), closed=True,
                                 color=_OBSTACLE_COLOR))
        else:
            ax.plot([start[0], end[0]], [start[1], end[1]], color=_OBSTACLE_COLOR, lw=3,
                    solid_capstyle="round")


def _snapshot_indices(n_states: int, count: int) -> np.ndarray:
    return np.unique(np.linspace(0, n_states - 1, min(count, n_states)).round().astype(int))


def _moved_snapshots(pos: np.ndarray, snapshots: np.ndarray, spacing: float) -> list[int]:
    """The snapshots before the last (the final disc is drawn apart) at least ``spacing`` away
    from the previous one kept and from the final position."""
    kept: list[int] = []
    for k in snapshots[:-1]:
        far_from_last = not kept or np.linalg.norm(pos[k] - pos[kept[-1]]) >= spacing
        if far_from_last and np.linalg.norm(pos[k] - pos[-1]) >= spacing:
            kept.append(int(k))
    return kept


def _title(rollout: Rollout, title: str | None) -> str:
    """``title``, by default ``SCENARIO: CONTROLLER``: a figure says what it shows."""
    return title or f"{rollout.scenario.name}: {rollout.controller}"


def plot_trajectories(rollout: Rollout, path: str | os.PathLike[str],
                      desired_paths: Sequence[np.ndarray] | None = None,
                      title: str | None = None) -> Path:
    """Paths driven, preferred and desired, with robot discs at a few times and fallback steps.

    ``desired_paths[i]`` (m, 2) is robot ``i``'s reference for ``delta_path`` (its solo
    MPC-CBF run), drawn dotted. Steps where a robot's controller fell back are marked ``x``.
    A robot that has not moved a radius since its last drawn snapshot gets no new one, so the
    time labels of a stopped robot do not pile up.
    """
    scenario = rollout.scenario
    states, radii, goals = rollout.states, scenario.radii(), scenario.goals()
    fig = new_figure(7.0, 5.5)
    ax = fig.add_subplot()
    _draw_obstacles(ax, scenario.capsules())
    snapshots = _snapshot_indices(states.shape[0], SNAPSHOTS)
    handles: list[Line2D] = []
    for i, color in enumerate(_colors(scenario.n_agents)):
        pos = states[:, i, :2]
        (line,) = ax.plot(pos[:, 0], pos[:, 1], color=color, lw=1.5, label=f"robot {i}")
        handles.append(line)
        ax.plot(*pos[0], "o", color=color, mfc="white", ms=7)
        ax.plot(*goals[i], "*", color=color, ms=13)
        for k in _moved_snapshots(pos, snapshots, radii[i]):
            ax.add_patch(Circle(tuple(pos[k]), radii[i], color=color, alpha=0.15))
            ax.annotate(f"{rollout.times[k]:.1f} s", tuple(pos[k]), xytext=(0, 9),
                        textcoords="offset points", fontsize=7, color=color, ha="center")
        ax.add_patch(Circle(tuple(pos[-1]), radii[i], facecolor=color, edgecolor="k",
                            alpha=0.6))
        if i < len(rollout.preferred_paths):
            pref = np.asarray(rollout.preferred_paths[i])
            ax.plot(pref[:, 0], pref[:, 1], "--", color=color, lw=1, alpha=0.7)
        if desired_paths is not None and i < len(desired_paths):
            des = np.asarray(desired_paths[i])
            ax.plot(des[:, 0], des[:, 1], ":", color=color, lw=1.5)
        fell_back = np.flatnonzero(rollout.fallback[:, i] != 0)
        if fell_back.size:
            ax.plot(pos[fell_back, 0], pos[fell_back, 1], "x", color=color, ms=6, mew=1.5)
    handles += [Line2D([], [], color="0.3", lw=0, marker="o", mfc="white", label="start"),
                Line2D([], [], color="0.3", lw=0, marker="*", ms=10, label="goal"),
                Line2D([], [], color="0.3", ls="--", label="preferred path")]
    if desired_paths is not None:
        handles.append(Line2D([], [], ls=":", color="0.3", lw=1.5, label="desired path"))
    if np.any(rollout.fallback != 0):
        handles.append(Line2D([], [], color="0.3", lw=0, marker="x", mew=1.5, label="fallback"))
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(_title(rollout, title))
    ax.legend(handles=handles, fontsize=7, loc="best")
    return save_png(fig, path)


_DASHES = ("-", "--", "-.", ":")


def plot_speed_profiles(rollout: Rollout, path: str | os.PathLike[str],
                        title: str | None = None) -> Path:
    """Speed of every robot over time against ``v_max`` (who slows down to yield, and when).

    Each robot has its own dash pattern and a thinner line than the one drawn before it, so
    robots driving at the same speed stay visible one on top of the other.
    """
    scenario = rollout.scenario
    fig = new_figure(7.0, 3.5)
    ax = fig.add_subplot()
    for i, color in enumerate(_colors(scenario.n_agents)):
        ax.plot(rollout.times, rollout.states[:, i, 3], color=color, label=f"robot {i}",
                ls=_DASHES[i % len(_DASHES)], lw=max(1.0, 3.0 - 0.6 * i))
    ax.axhline(scenario.limits.v_max, color="k", ls="--", lw=1, label="$v_{max}$")
    ax.set_ylim(bottom=min(0.0, float(rollout.states[:, :, 3].min())) - 0.01)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_title(_title(rollout, title))
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    return save_png(fig, path)


def _clearances(rollout: Rollout) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per state and robot (T+1, n): least surface-to-surface gap to an obstacle, to a robot.

    ``None`` where there is nothing to measure against (no obstacles; a single robot).
    """
    scenario = rollout.scenario
    pos, radii, caps = rollout.states[:, :, :2], scenario.radii(), scenario.capsules()
    to_obstacles = None
    if len(caps):
        to_obstacles = np.stack([point_distances(pos[:, i], caps).min(axis=1) - radii[i]
                                 for i in range(scenario.n_agents)], axis=1)
    to_robots = None
    if scenario.n_agents > 1:
        gaps = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
        gaps -= radii[:, None] + radii[None, :]
        gaps[:, np.arange(scenario.n_agents), np.arange(scenario.n_agents)] = np.inf
        to_robots = gaps.min(axis=2)
    return to_obstacles, to_robots


def plot_barrier_values(rollout: Rollout, path: str | os.PathLike[str],
                        title: str | None = None) -> Path:
    """Per robot, the least clearance to obstacles and to other robots; below 0 is a collision."""
    scenario = rollout.scenario
    n = scenario.n_agents
    to_obstacles, to_robots = _clearances(rollout)
    fig = new_figure(7.0, 1.0 + 2.0 * n)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for i, ax in enumerate(axes):
        if to_obstacles is not None:
            ax.plot(rollout.times, to_obstacles[:, i], color="C0", label="to obstacles")
        if to_robots is not None:
            ax.plot(rollout.times, to_robots[:, i], color="C1", label="to robots")
        ax.axhline(0.0, color="r", lw=1, ls="--", label="contact")
        ax.set_ylabel(f"robot {i}\nclearance [m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(_title(rollout, title))
    return save_png(fig, path)


def _view_bounds(rollout: Rollout, margin: float = 0.2) -> tuple[float, float, float, float]:
    """A fixed window holding every state, goal and obstacle, so the animation does not jump."""
    scenario = rollout.scenario
    caps = scenario.capsules()
    pts = [rollout.states[:, :, :2].reshape(-1, 2), scenario.goals()]
    pad = float(scenario.radii().max())
    if len(caps):
        reach = caps.radius[:, None]
        pts += [caps.start - reach, caps.start + reach, caps.end - reach, caps.end + reach]
    allpts = np.concatenate(pts)
    lo, hi = allpts.min(axis=0) - pad - margin, allpts.max(axis=0) + pad + margin
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def animate(rollout: Rollout, path: str | os.PathLike[str], fps: int = 10,
            max_frames: int = 100) -> Path:
    """GIF of the robots moving as discs with their trails.

    Longer rollouts are subsampled to ``max_frames`` evenly spaced states (first and last
    included) to keep the file small; at the default 10 fps a frame then spans several steps.
    """
    if fps <= 0:
        raise ValueError(f"fps: must be > 0, got {fps}")
    if max_frames < 2:
        raise ValueError(f"max_frames: must be >= 2, got {max_frames}")
    scenario = rollout.scenario
    states, radii = rollout.states, scenario.radii()
    frames = _snapshot_indices(states.shape[0], max_frames)
    fig = new_figure(5.0, 4.0, layout=None)
    ax = fig.add_subplot()
    _draw_obstacles(ax, scenario.capsules())
    x0, x1, y0, y1 = _view_bounds(rollout)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    discs: list[Circle] = []
    trails: list[Line2D] = []
    for i, color in enumerate(_colors(scenario.n_agents)):
        ax.plot(*scenario.goals()[i], "*", color=color, ms=10)
        (trail,) = ax.plot([], [], color=color, lw=1)
        trails.append(trail)
        disc = Circle(tuple(states[0, i, :2]), radii[i], color=color, alpha=0.8)
        ax.add_patch(disc)
        discs.append(disc)
    clock = ax.set_title("", fontsize=9)
    # Fixed margins: a layout engine would make every frame draw twice.
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.08, top=0.92)
    path = Path(path)
    with _atomic_path(path, ".tmp.gif") as tmp:
        writer = PillowWriter(fps=fps)
        with writer.saving(fig, str(tmp), dpi=_GIF_DPI):
            for k in frames:
                for i, (disc, trail) in enumerate(zip(discs, trails, strict=True)):
                    disc.set_center(tuple(states[k, i, :2]))
                    trail.set_data(states[: k + 1, i, 0], states[: k + 1, i, 1])
                clock.set_text(f"{scenario.name}: {rollout.controller}, "
                               f"t = {rollout.times[k]:.1f} s")
                writer.grab_frame()
    return path
