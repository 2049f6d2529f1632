"""The ``smg`` command: outputs of a good run, one line plus exit status 2 for bad input, and
commands that load lazily (``smg --help`` imports no solver, torch or matplotlib)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from _cli import smg, smg_process

RUN_KEYS = {"success", "collision", "deadlock", "timeout", "makespan", "delta_v", "delta_path",
            "cycle_time_ms", "setup_time_s", "fallback_steps", "fallback_counts", "per_agent"}
AGENT_KEYS = {"reached_time", "collided", "min_clearance", "fallback_steps"}
HEAVY = ("casadi", "torch", "matplotlib", "do_mpc", "optuna", "dask", "pyarrow")
"""What no listing command may import."""


def test_run_writes_a_complete_run_folder(tmp_path):
    out = tmp_path / "run"
    res = smg("run", "doorway", "--out", str(out), "--animate")
    assert res.exit_code == 0, res.stderr
    for name in ("scenario.yaml", "rollout.npz", "metrics.json", "trajectories.png",
                 "speed_profiles.png", "barrier_values.png", "animation.gif", "step_info.json"):
        assert (out / name).stat().st_size > 0, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == RUN_KEYS
    assert set(metrics["per_agent"][0]) >= AGENT_KEYS
    assert metrics["deadlock"] and not metrics["collision"]
    assert set(metrics["cycle_time_ms"]) == {"median", "p95"}
    assert "deadlock" in res.stdout
    assert [p.name for p in tmp_path.iterdir()] == ["run"]


BAD_SCENARIOS = {
    "not_yaml.yaml": "a: [b\n",
    "unknown_field.yaml": "agents: []\ncolour: red\n",
    "bad_dt.yaml": "dt: 0\nagents:\n  - {start: {x: 0, y: 0}, goal: [1, 0]}\n",
    "no_robots.yaml": "agents: []\n",
}


def _one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in stderr, stderr
    return lines[0]


@pytest.mark.parametrize("name", sorted(BAD_SCENARIOS))
def test_bad_scenario_file_exits_2_with_one_line_and_no_folder(tmp_path, name):
    bad = tmp_path / name
    bad.write_text(BAD_SCENARIOS[name])
    out = tmp_path / "out"
    res = smg("run", str(bad), "--out", str(out))
    assert res.exit_code == 2
    _one_error_line(res.stderr)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_a_bad_input_is_exit_status_2_and_one_line_on_stderr_end_to_end(tmp_path):
    """The same contract through a real process: its exit status, its stderr, no folder."""
    bad = tmp_path / "bad_dt.yaml"
    bad.write_text(BAD_SCENARIOS["bad_dt.yaml"])
    res = smg_process("run", str(bad), "--out", str(tmp_path / "out"))
    assert res.returncode == 2 and res.stdout == ""
    assert "dt" in _one_error_line(res.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad_dt.yaml"]


def test_unknown_scenario_backend_controller_params_and_model(tmp_path):
    cases = [
        (["run", "no-such-scenario"], "no-such-scenario"),
        (["run", "doorway", "--backend", "nope"], "nope"),
        (["run", "doorway", "--controller", "nope"], "nope"),
        (["run", "doorway", "--model", str(tmp_path / "m.npz")], "mpc-cbf runs no model"),
    ]
    bad_params = tmp_path / "p.yaml"
    bad_params.write_text("horizon: 10\nq_positon: 3\n")
    cases.append((["run", "doorway", "--params", str(bad_params)], "q_positon"))
    for args, word in cases:
        res = smg(*args, "--out", str(tmp_path / "out"))
        assert res.exit_code == 2, args
        assert word in _one_error_line(res.stderr), args
        assert not (tmp_path / "out").exists()


def test_params_file_is_read(tmp_path):
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"kind": "mpc-cbf", "horizon": 8}))
    scen = tmp_path / "solo.yaml"
    scen.write_text("duration: 4\nagents:\n  - {start: {x: 0, y: 0, v: 0}, goal: [0.3, 0]}\n")
    res = smg("run", str(scen), "--params", str(params), "--out", str(tmp_path / "r"))
    assert res.exit_code == 0, res.stderr
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["success"]


def test_scenarios_lists_builtins():
    res = smg("scenarios")
    assert res.exit_code == 0
    for name in ("doorway", "intersection", "doorway-3", "intersection-4", "doorway-28"):
        assert name in res.stdout


@pytest.mark.parametrize("seeds", ["a,b", ","])
def test_retrain_with_bad_seeds_exits_2_with_one_line_and_writes_nothing(tmp_path, seeds):
    res = smg("retrain", "--seeds", seeds, "--work", str(tmp_path / "work"),
              "--out", str(tmp_path / "out"))
    assert res.exit_code == 2
    assert _one_error_line(res.stderr).startswith("error: --seeds: ")
    assert list(tmp_path.iterdir()) == []


def test_retrain_with_an_unknown_kind_exits_2_with_one_line_and_writes_nothing(tmp_path):
    res = smg("retrain", "--kinds", "livenet,foo", "--work", str(tmp_path / "work"),
              "--out", str(tmp_path / "out"))
    assert res.exit_code == 2
    assert _one_error_line(res.stderr).startswith("error: --kinds: unknown ['foo']")
    assert list(tmp_path.iterdir()) == []


def test_every_plugin_command_is_listed():
    """The commands of ``mpc_smg.commands`` entry points (ours, tuning's, distill's) are there."""
    res = smg("--help")
    assert res.exit_code == 0
    for name in ("scenarios", "run", "table", "suite", "oracle", "tune", "dataset", "train",
                 "retrain", "bench", "report"):
        assert f" {name} " in res.stdout, name
    assert " distilled " in smg("bench", "--help").stdout
    assert " solvers " in smg("report", "--help").stdout


@pytest.mark.parametrize("args", [["--help"], ["scenarios"], ["bench", "--help"],
                                  ["tune", "--help"]])
def test_listing_commands_import_no_solver_torch_or_matplotlib(args):
    """In a fresh interpreter: ``smg ARGS`` with every plugin's commands added."""
    code = textwrap.dedent(f"""
        import sys
        from typer.testing import CliRunner
        from mpc_smg.cli import smg_app
        res = CliRunner().invoke(smg_app(), {args!r}, prog_name="smg")
        assert res.exit_code == 0, res.output
        print(sorted(m for m in {HEAVY!r} if m in sys.modules))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
