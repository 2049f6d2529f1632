"""The ``smg`` command: outputs of a good run, and one line plus exit status 2 for bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

RUN_KEYS = {"success", "collision", "deadlock", "timeout", "makespan", "delta_v", "delta_path",
            "cycle_time_ms", "setup_time_s", "fallback_steps", "fallback_counts", "per_agent"}
AGENT_KEYS = {"reached_time", "collided", "min_clearance", "fallback_steps"}


def smg(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mpc_smg.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def test_run_writes_a_complete_run_folder(tmp_path):
    out = tmp_path / "run"
    res = smg("run", "doorway", "--out", str(out), "--animate")
    assert res.returncode == 0, res.stderr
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


@pytest.mark.parametrize("name", sorted(BAD_SCENARIOS))
def test_bad_scenario_file_exits_2_with_one_line_and_no_folder(tmp_path, name):
    bad = tmp_path / name
    bad.write_text(BAD_SCENARIOS[name])
    out = tmp_path / "out"
    res = smg("run", str(bad), "--out", str(out))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.stderr
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_unknown_scenario_backend_controller_and_params(tmp_path):
    cases = [
        (["run", "no-such-scenario"], "no-such-scenario"),
        (["run", "doorway", "--backend", "nope"], "nope"),
        (["run", "doorway", "--controller", "nope"], "nope"),
    ]
    bad_params = tmp_path / "p.yaml"
    bad_params.write_text("horizon: 10\nq_positon: 3\n")
    cases.append((["run", "doorway", "--params", str(bad_params)], "q_positon"))
    for args, word in cases:
        res = smg(*args, "--out", str(tmp_path / "out"))
        assert res.returncode == 2, args
        assert word in res.stderr and len(res.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "out").exists()


def test_params_file_is_read(tmp_path):
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"kind": "mpc-cbf", "horizon": 8}))
    scen = tmp_path / "solo.yaml"
    scen.write_text("duration: 4\nagents:\n  - {start: {x: 0, y: 0, v: 0}, goal: [0.3, 0]}\n")
    res = smg("run", str(scen), "--params", str(params), "--out", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["success"]


def test_scenarios_lists_builtins():
    res = smg("scenarios")
    assert res.returncode == 0
    for name in ("doorway", "intersection", "doorway-3", "intersection-4", "doorway-28"):
        assert name in res.stdout


@pytest.mark.parametrize("seeds", ["a,b", ","])
def test_retrain_with_bad_seeds_exits_2_with_one_line_and_writes_nothing(tmp_path, seeds):
    res = smg("retrain", "--seeds", seeds, "--work", str(tmp_path / "work"),
              "--out", str(tmp_path / "out"))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --seeds: "), res.stderr
    assert list(tmp_path.iterdir()) == []
