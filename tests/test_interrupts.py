"""Real signals sent to a real ``smg`` process: the first SIGINT or SIGTERM stops it, with exit
status 130 or 143, and nothing half-written is left; a staging folder left by a process killed
outright is removed by the next command writing to the same place."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _cli import smg

from mpc_smg.runio import STAGING
from mpc_smg.scenarios import doorway


def _staging(out: Path) -> list[Path]:
    return [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_the_first_signal_stops_a_long_run_and_leaves_nothing(
        tmp_path: Path, sig: signal.Signals, status: int) -> None:
    scenario = tmp_path / "long.yaml"  # 2000 steps: minutes, were it not stopped
    scenario.write_text(doorway(duration=400.0, name="long").to_yaml(), encoding="utf-8")
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "mpc_smg.cli", "run", str(scenario),
                             "--out", str(out)], text=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not _staging(out):  # the run folder is being assembled
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    time.sleep(3.0)  # into the solver calls of the episode
    proc.send_signal(sig)  # once
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == status, stderr
    assert stderr.strip().splitlines()[-1] == (f"interrupted ({sig.name}); nothing half-written "
                                               f"is left")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.yaml"]


def test_a_staging_folder_of_a_killed_process_is_swept(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # its pid names no process any more
    out = tmp_path / "run"
    stale = tmp_path / (STAGING.format(name="run", host=socket.gethostname(), pid=dead.pid)
                        + "abc123")
    stale.mkdir()
    (stale / "rollout.npz").write_bytes(b"half")
    alive = tmp_path / (STAGING.format(name="run", host=socket.gethostname(), pid=1) + "x")
    alive.mkdir()  # a live process's (pid 1 always exists): kept
    other_host = tmp_path / (STAGING.format(name="run", host="elsewhere", pid=dead.pid) + "y")
    other_host.mkdir()  # another machine's, on a shared folder: kept
    scen = tmp_path / "solo.yaml"
    scen.write_text("duration: 1\nagents:\n  - {start: {x: 0, y: 0}, goal: [0.1, 0]}\n",
                    encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    res = smg("run", "solo.yaml", "--out", str(out))
    assert res.exit_code == 0, res.stderr
    assert not stale.exists() and alive.exists() and other_host.exists()
    assert (out / "metrics.json").is_file()


def test_an_interruption_a_library_turned_into_its_own_error_still_stops_with_the_signal(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """CasADi turns a signal that lands inside a solver's call into a ``RuntimeError`` saying
    KeyboardInterrupt: the command still ends as interrupted, not with a traceback."""
    import os

    import typer

    from mpc_smg import interrupts
    from mpc_smg.cli_support import SmgGroup

    monkeypatch.setattr(interrupts, "_received", None)  # and back after: the signal stays here

    app = typer.Typer(cls=SmgGroup, add_completion=False)

    @app.command()
    def solve() -> None:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5.0)  # the handler raises here
        except KeyboardInterrupt as exc:
            raise RuntimeError("Error in Function::call: KeyboardInterrupt") from exc

    @app.command()
    def fail() -> None:
        raise RuntimeError("a plain error")

    with pytest.raises(SystemExit) as stopped:
        typer.main.get_command(app).main(["solve"], prog_name="smg")
    assert stopped.value.code == 143
    with pytest.raises(RuntimeError, match="a plain error"):  # no signal: the error as it is
        typer.main.get_command(app).main(["fail"], prog_name="smg")
