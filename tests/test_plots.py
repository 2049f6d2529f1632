"""Every figure function writes a complete image file and nothing else, from a hand-made rollout."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from matplotlib.animation import PillowWriter
from matplotlib.figure import Figure
from PIL import Image

from mpc_smg.reports.plots import (
    animate,
    plot_barrier_values,
    plot_speed_profiles,
    plot_trajectories,
)
from mpc_smg.scenario import scenario_from_dict
from mpc_smg.sim import Rollout

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GIF_MAGIC = (b"GIF87a", b"GIF89a")


def _rollout(n_steps: int = 6) -> Rollout:
    """Two robots driving right past a circle and under a wall, one fallback step."""
    scenario = scenario_from_dict({
        "name": "tiny",
        "obstacles": [{"circle": {"center": [0.5, 0.6], "radius": 0.1}},
                      {"segment": {"start": [0.0, -0.6], "end": [1.0, -0.6]}}],
        "agents": [{"start": {"x": 0.0, "y": 0.2, "theta": 0.0, "v": 0.2}, "goal": [1.0, 0.2]},
                   {"start": {"x": 0.0, "y": -0.2, "theta": 0.0, "v": 0.2},
                    "goal": [1.0, -0.2]}],
    })
    n = scenario.n_agents
    states = np.zeros((n_steps + 1, n, 4))
    t = np.arange(n_steps + 1) * scenario.dt
    for i, y in enumerate((0.2, -0.2)):
        states[:, i] = np.stack([0.2 * t, np.full_like(t, y), np.zeros_like(t),
                                 np.full_like(t, 0.2)], axis=1)
    fallback = np.zeros((n_steps, n), dtype=int)
    fallback[2, 1] = 2
    return Rollout(
        scenario=scenario, controller="hand", states=states, controls=np.zeros((n_steps, n, 2)),
        solve_times=np.full((n_steps, n), 1e-3), fallback=fallback,
        solver_status=np.full((n_steps, n), "ok", dtype=object), setup_times=np.zeros(n),
        preferred_paths=[np.array([[0.0, y], [1.0, y]]) for y in (0.2, -0.2)],
    )


def _assert_only(folder: Path, name: str, magic: tuple[bytes, ...]) -> None:
    """The final file exists, starts like its format, and no temporary file is left over."""
    assert [p.name for p in folder.iterdir()] == [name]
    data = (folder / name).read_bytes()
    assert len(data) > 100 and data.startswith(magic)


@pytest.mark.parametrize("plot", [plot_trajectories, plot_speed_profiles, plot_barrier_values])
def test_figures_write_png(tmp_path: Path, plot: Callable[[Rollout, Path], Path]) -> None:
    target = tmp_path / "figure.png"
    assert plot(_rollout(), target) == target
    _assert_only(tmp_path, "figure.png", (PNG_MAGIC,))


def test_trajectories_with_desired_paths(tmp_path: Path) -> None:
    desired = [np.array([[0.0, 0.2], [0.5, 0.25], [1.0, 0.2]]),
               np.array([[0.0, -0.2], [1.0, -0.2]])]
    target = tmp_path / "sub" / "traj.png"
    assert plot_trajectories(_rollout(), target, desired_paths=desired) == target
    _assert_only(tmp_path / "sub", "traj.png", (PNG_MAGIC,))


def test_figures_overwrite_an_existing_file(tmp_path: Path) -> None:
    target = tmp_path / "speed.png"
    target.write_bytes(b"stale")
    plot_speed_profiles(_rollout(), target)
    _assert_only(tmp_path, "speed.png", (PNG_MAGIC,))


def test_animation_writes_gif(tmp_path: Path) -> None:
    target = tmp_path / "run.gif"
    assert animate(_rollout(), target, fps=5) == target
    _assert_only(tmp_path, "run.gif", GIF_MAGIC)


def test_long_animation_is_subsampled(tmp_path: Path) -> None:
    target = tmp_path / "long.gif"
    animate(_rollout(n_steps=40), target, max_frames=8)
    with Image.open(target) as gif:
        assert gif.n_frames == 8


def test_interrupted_write_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A failure halfway through writing removes the temporary file and keeps the old one."""
    target = tmp_path / "traj.png"
    target.write_bytes(b"previous")

    def half_write(self: Figure, fname: Path, **kwargs: object) -> None:
        Path(fname).write_bytes(PNG_MAGIC)
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", half_write)
    with pytest.raises(OSError, match="disk full"):
        plot_trajectories(_rollout(), target)
    assert [p.name for p in tmp_path.iterdir()] == ["traj.png"]
    assert target.read_bytes() == b"previous"


def test_interrupted_animation_leaves_no_file(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    grab = PillowWriter.grab_frame
    calls = []

    def grab_then_fail(self: PillowWriter, **kwargs: object) -> None:
        calls.append(1)
        if len(calls) > 2:
            raise KeyboardInterrupt
        grab(self, **kwargs)

    monkeypatch.setattr(PillowWriter, "grab_frame", grab_then_fail)
    with pytest.raises(KeyboardInterrupt):
        animate(_rollout(), tmp_path / "run.gif")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="fps"):
        animate(_rollout(), tmp_path / "run.gif", fps=0)
    with pytest.raises(ValueError, match="max_frames"):
        animate(_rollout(), tmp_path / "run.gif", max_frames=1)
    assert list(tmp_path.iterdir()) == []


def _drawn(monkeypatch: pytest.MonkeyPatch) -> list[Figure]:
    """The figures the plot functions save, kept for inspection."""
    import mpc_smg.reports.plots as plots

    figures: list[Figure] = []
    real = plots.save_png

    def keep(fig: Figure, path: Path) -> Path:
        figures.append(fig)
        return real(fig, path)

    monkeypatch.setattr(plots, "save_png", keep)
    return figures


def test_a_stopped_robot_gets_no_pile_of_time_labels(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    rollout = _rollout(40)
    rollout.states[5:, 1, :2] = rollout.states[5, 1, :2]  # robot 1 stops at 1.0 s
    rollout.states[5:, 1, 3] = 0.0
    figures = _drawn(monkeypatch)
    plot_trajectories(rollout, tmp_path / "t.png", title="tiny: hand, run 0 of 3")
    ax = figures[0].axes[0]
    labels = {text.get_color(): [] for text in ax.texts}
    for text in ax.texts:
        labels[text.get_color()].append(text.get_text())
    assert labels["C0"] == ["0.0 s", "2.0 s", "4.0 s", "6.0 s"]  # the moving robot
    assert labels["C1"] == ["0.0 s"]  # then still: its final disc marks the rest
    assert ax.get_title() == "tiny: hand, run 0 of 3"


def test_robots_at_the_same_speed_stay_visible(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    figures = _drawn(monkeypatch)
    plot_speed_profiles(_rollout(), tmp_path / "s.png")  # both robots at 0.2 m/s throughout
    lines = [ln for ln in figures[0].axes[0].lines if ln.get_label().startswith("robot")]
    assert len({(ln.get_linestyle(), ln.get_linewidth()) for ln in lines}) == len(lines) == 2
    assert lines[0].get_linewidth() > lines[1].get_linewidth()  # the one below shows around
    assert figures[0].axes[0].get_title() == "tiny: hand"
