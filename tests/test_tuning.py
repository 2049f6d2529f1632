"""The tuner: search space, objective and choice, resumable studies, workers, and the CLI.

Studies run on one short doorway configuration (robots start at x = -0.5, 13 s) with a handful
of trials, so each trial is one short episode.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path

import optuna
import pytest
import yaml
from _cli import smg, smg_process
from optuna.distributions import FloatDistribution
from optuna.trial import TrialState, create_trial

from mpc_smg.control.controllers import (
    EXPERTS,
    SmgCbfParams,
    params_type,
    read_params_for,
    save_params,
)
from mpc_smg.errors import SmgError
from mpc_smg.scenarios import get_scenario, get_suite
from tuning import (
    PRESETS,
    SPECS,
    Configuration,
    TuneSettings,
    TuningError,
    build_space,
    choose,
    load_space,
    open_storage,
    tie_weight,
    tune_configuration,
    write_figures,
    write_summary,
)
from tuning.objective import BASELINE_ATTR

optuna.logging.set_verbosity(optuna.logging.WARNING)
FAST_CONFIG = "x-0.5_y0.3_g0.15_facing"
DEADLOCK_BASE = {"gamma_robot": 0.03}
"""Robot decay rate so small that the yielding pair never gets through the doorway."""


def popen(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "mpc_smg.cli", *args], text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


@pytest.fixture(scope="module")
def fast_scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A doorway-28 configuration the defaults solve in 11.0 s with no fallback (the tuner counts
    any fallback as infeasible), cut to 13 s, as a YAML file."""
    scen = dict(get_suite("doorway-28"))[FAST_CONFIG].with_overrides(name="fast-doorway",
                                                                      duration=13.0)
    path = tmp_path_factory.mktemp("scenario") / "fast-doorway.yaml"
    path.write_text(scen.to_yaml(), encoding="utf-8")
    return path


def _study(out: Path, name: str) -> optuna.Study:
    return optuna.load_study(study_name=name, storage=f"sqlite:///{out / 'studies.db'}")


def _param_sets(trials: list[optuna.trial.FrozenTrial]) -> set[tuple[tuple[str, float], ...]]:
    return {tuple(sorted(t.params.items())) for t in trials}


def _space_fixing_all_but(keep: set[str], tmp_path: Path, base: dict[str, float]) -> Path:
    defaults = SmgCbfParams.model_validate(base)
    data = {s.name: {"value": getattr(defaults, s.name)} for s in SPECS
            if s.name in SmgCbfParams.model_fields and s.strategy in (None, defaults.strategy)
            and s.name not in keep}
    path = tmp_path / "space.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


# Search space ----------------------------------------------------------------------------------
@pytest.mark.parametrize("controller", sorted(EXPERTS))
def test_bounds_are_valid_values_and_contain_the_defaults(controller: str) -> None:
    model = params_type(controller)
    space = build_space(controller)
    assert space.base == model()
    for dim in space.dimensions:
        assert dim.low <= getattr(model(), dim.name) <= dim.high, dim.name
        for end in (dim.low, dim.high):
            model(**{dim.name: int(end) if dim.integer else end})  # the model accepts both ends
    names = {d.name for d in space.dimensions}
    assert {"q_position", "horizon", "gamma_obstacle", "gamma_robot"} <= names
    assert ("time_margin" in names) == (controller == "smg-cbf")
    assert not names & {"liveness_threshold", "zeta", "slack_l1", "robot_buffer"}


def test_threshold_strategy_tunes_its_threshold_and_zeta() -> None:
    names = {d.name for d in build_space("smg-cbf", SmgCbfParams(strategy="threshold")).dimensions}
    assert {"liveness_threshold", "zeta"} <= names and "time_margin" not in names


def test_space_file_narrows_and_fixes(tmp_path: Path) -> None:
    path = tmp_path / "space.yaml"
    path.write_text("q_position: {low: 5.0, high: 50.0}\nhorizon: {value: 12}\n"
                    "time_margin: {high: 2.0}\n")
    space = load_space("smg-cbf", path)
    dims = {d.name: d for d in space.dimensions}
    assert (dims["q_position"].low, dims["q_position"].high, dims["q_position"].log) == (
        5.0, 50.0, True)
    assert (dims["time_margin"].low, dims["time_margin"].high) == (0.0, 2.0)
    assert "horizon" not in dims and space.base.horizon == 12  # type: ignore[attr-defined]
    assert space.baseline_values()["q_position"] == SmgCbfParams().q_position


BAD_SPACES = {
    "q_positon: {low: 1, high: 2}": "q_positon",                 # unknown name
    "zeta: {low: 2, high: 3}": "zeta",                           # not tuned under this strategy
    "gamma_robot: {low: 0.5, high: 0.5}": "empty range",
    "time_margin: {low: 3, high: 1}": "empty range",
    "q_position: {high: 1000}": "only narrow",
    "q_position: {lo: 1}": "q_position",
    "q_position: {low: 1, value: 3}": "q_position",
    "q_position: 3": "q_position",
    "horizon: {value: 1}": "horizon",                            # the controller rejects it
    "horizon: {low: 6.5}": "integer",
    "q_position: {low: 20}": "baseline value",                   # excludes the default 10
    "- q_position": "mapping",
}


@pytest.mark.parametrize("text", sorted(BAD_SPACES))
def test_bad_space_file_is_a_clear_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "space.yaml"
    path.write_text(text + "\n")
    with pytest.raises(SmgError, match=BAD_SPACES[text]):
        load_space("smg-cbf", path)


@pytest.mark.parametrize("controller", sorted(EXPERTS))
def test_interaction_preset_keeps_a_lone_robot_on_the_baseline_path(controller: str) -> None:
    space = load_space(controller, "interaction")
    names = {d.name for d in space.dimensions}
    assert "gamma_robot" in names and names <= PRESETS["interaction"]
    assert space.base == params_type(controller)()
    base = params_type(controller)(q_position=20.0)
    assert load_space(controller, "interaction", base).base == base


def test_unknown_controller_names_the_valid_ones() -> None:
    with pytest.raises(TuningError, match="smg-cbf"):
        build_space("nope")


def test_fixing_everything_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(TuningError, match="nothing is left"):
        load_space("smg-cbf", _space_fixing_all_but(set(), tmp_path, {}))


# Objective and choice ----------------------------------------------------------------------------
def test_tie_break_weight_bounds_the_speed_term_by_ten_micrometres() -> None:
    scen = get_scenario("doorway")
    largest_delta_v = scen.limits.a_max * scen.dt
    assert tie_weight(scen) * largest_delta_v == pytest.approx(1e-5)


def _trial(number: int, dp: float, dv: float, feasible: bool = True,
           baseline: bool = False) -> optuna.trial.FrozenTrial:
    eps = 0.0005
    trial = create_trial(
        params={"x": float(number)}, distributions={"x": FloatDistribution(0, 100)},
        value=dp + eps * dv,
        user_attrs={"outcome": "success" if feasible else "deadlock", "feasible": feasible,
                    "delta_path": dp, "delta_v": dv, "makespan": 10.0 if feasible else None,
                    "score": dp + eps * dv, **({BASELINE_ATTR: True} if baseline else {})},
        system_attrs={"constraints:unreached": 0.0 if feasible else 1.0})
    trial.number = number
    return trial


def test_choice_is_never_worse_than_a_feasible_baseline() -> None:
    base = _trial(0, 1e-3, 5e-3, baseline=True)
    lower_path_but_jerkier = _trial(1, 0.5e-3, 9e-3)
    infeasible_but_tiny = _trial(2, 1e-5, 1e-5, feasible=False)
    assert not choose([base, lower_path_but_jerkier, infeasible_but_tiny]).tuned  # type: ignore[union-attr]
    better_on_both = _trial(3, 0.9e-3, 4e-3)
    choice = choose([base, lower_path_but_jerkier, infeasible_but_tiny, better_on_both])
    assert choice is not None and choice.tuned and choice.trial.number == 3
    tie = _trial(4, 1e-3, 5e-3)
    assert not choose([base, tie]).tuned  # type: ignore[union-attr]


def test_choice_where_the_baseline_fails() -> None:
    base = _trial(0, 1e-4, 1e-3, feasible=False, baseline=True)
    worse_but_feasible = _trial(1, 2e-3, 8e-3)
    choice = choose([base, worse_but_feasible])
    assert choice is not None and choice.tuned and choice.evaluation.feasible
    only_failures = choose([base, _trial(2, 1e-5, 1e-5, feasible=False)])
    assert only_failures is not None and not only_failures.tuned
    assert not only_failures.evaluation.feasible
    assert choose([worse_but_feasible]).trial.number == 1  # type: ignore[union-attr]


# Storage ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(("url", "word"), [
    ("nope://x", "nope"), ("not a url", "cannot open"), ("sqlite:///:memory:", "in-memory"),
    ("sqlite:////no/such/folder/s.db", "does not exist"),
    ("postgresql://tuner:secret@localhost:1/smg", "cannot open"),
])
def test_bad_storage_is_one_clear_error(url: str, word: str) -> None:
    with pytest.raises(TuningError, match=word) as info:
        open_storage(url)
    assert "secret" not in str(info.value)


# Studies ---------------------------------------------------------------------------------------
def test_study_from_a_deadlocking_base_finds_a_feasible_set(tmp_path: Path,
                                                            fast_scenario: Path) -> None:
    """The baseline (trial 0) deadlocks; a handful of trials finds parameters that solve it."""
    base = tmp_path / "base.json"
    save_params(SmgCbfParams.model_validate(DEADLOCK_BASE), base)
    space = _space_fixing_all_but({"gamma_robot", "time_margin"}, tmp_path, DEADLOCK_BASE)
    out = tmp_path / "out"
    res = smg("tune", str(fast_scenario), "--trials", "5", "--seed", "0", "--base", str(base),
              "--space", str(space), "--out", str(out))
    assert res.exit_code == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    row = summary["configurations"][0]
    assert row["default"]["outcome"] == "deadlock" and not row["default"]["feasible"]
    assert row["tuned"]["feasible"] and row["tuned"]["outcome"] == "success"
    assert row["written"].startswith("trial ") and row["complete_trials"] == 5
    tuned = read_params_for("smg-cbf", out / row["params_file"])
    assert tuned.gamma_robot != DEADLOCK_BASE["gamma_robot"]  # type: ignore[attr-defined]
    assert tuned.horizon == SmgCbfParams().horizon  # type: ignore[attr-defined]  # fixed
    assert (out / "figures" / "fast-doorway-history.png").stat().st_size > 0
    assert "fast-doorway" in (out / "summary.md").read_text()
    trials = _study(out, row["study"]).get_trials()
    assert trials[0].user_attrs[BASELINE_ATTR] and trials[0].params == {
        "gamma_robot": DEADLOCK_BASE["gamma_robot"], "time_margin": SmgCbfParams().time_margin}
    for t in trials:
        assert t.user_attrs["feasible"] == all(v <= 0 for v in t.constraints.values())
        assert set(t.constraints) == {"unreached", "collided", "deadlocked", "fallback"}


def test_resume_counts_complete_trials_and_skips_finished_configurations(
        tmp_path: Path, fast_scenario: Path) -> None:
    config = Configuration("fast", get_scenario(fast_scenario))
    space = load_space("smg-cbf")
    settings = TuneSettings(out=tmp_path, study="resume", trials=3, seed=1)
    storage = open_storage(settings.storage_url)
    first = tune_configuration(config, space, settings, storage)
    assert len(first.complete) == 3 and not first.skipped and first.params_path is not None

    settings = TuneSettings(out=tmp_path, study="resume", trials=5, seed=1)
    second = tune_configuration(config, space, settings, storage)
    assert [t.number for t in second.trials] == [0, 1, 2, 3, 4]
    assert all(t.state == TrialState.COMPLETE for t in second.trials)
    assert len(_param_sets(second.trials)) == 5  # the resumed sampler does not replay
    assert sum(bool(t.user_attrs.get(BASELINE_ATTR)) for t in second.trials) == 1
    assert second.choice is not None and second.choice.evaluation.feasible

    again = tune_configuration(config, space, settings, storage)
    assert again.skipped and len(again.trials) == 5

    figures = write_figures(again, tmp_path / "figures")
    assert Path(figures["history"]).stat().st_size > 0  # type: ignore[arg-type]
    md, js = write_summary([again], tmp_path, {"target": "fast", "controller": "smg-cbf",
                                               "study": "resume", "storage": "s", "trials": 5,
                                               "multi": False})
    row = json.loads(js.read_text())["configurations"][0]
    assert row["complete_trials"] == 5 and row["params_file"] == "params/fast.json"
    assert row["default"]["outcome"] == "success" and "| fast | 5 |" in md.read_text()
    assert not [p for p in tmp_path.rglob("*.tmp*")]  # written atomically, nothing left over

    other = build_space("smg-cbf", SmgCbfParams(time_margin=1.5))
    with pytest.raises(TuningError, match="different space"):
        tune_configuration(config, other, settings, storage)

    forced = TuneSettings(out=tmp_path, study="resume", trials=1, seed=1, force=True)
    restart = tune_configuration(config, other, forced, storage)
    assert len(restart.trials) == 1 and restart.trials[0].user_attrs[BASELINE_ATTR]
    assert restart.trials[0].params["time_margin"] == 1.5


def _wait_for(out: Path, state: TrialState, proc: subprocess.Popen[str],
              timeout: float = 180.0, count: int = 1) -> None:
    """Poll the study file read-only (never creating it) until ``count`` trials are in
    ``state``."""
    db = out / "studies.db"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            with closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
                row = con.execute("SELECT COUNT(*) FROM trials WHERE state = ?",
                                  (state.name,)).fetchone()
                if row[0] >= count:
                    return
        except sqlite3.OperationalError:  # no file or no tables yet
            pass
        time.sleep(0.2)
    proc.kill()
    pytest.fail(f"no {state.name} trial within {timeout} s")


@pytest.mark.slow  # timing-based (signals, heartbeats): flaky on a loaded 2-core machine
def test_interrupted_and_killed_runs_lose_nothing_and_repeat_nothing(
        tmp_path: Path, fast_scenario: Path) -> None:
    out, name = tmp_path / "out", "smg-cbf-fast-doorway/fast-doorway"
    args = ("tune", str(fast_scenario), "--trials", "3", "--seed", "2", "--out", str(out))

    proc = popen(*args)  # Ctrl-C after the first complete trial
    _wait_for(out, TrialState.COMPLETE, proc)
    _wait_for(out, TrialState.RUNNING, proc)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "resume" in stderr
    trials = _study(out, name).get_trials()
    assert not [t for t in trials if t.state == TrialState.RUNNING]
    done = [t.number for t in trials if t.state == TrialState.COMPLETE]
    assert done and trials[-1].state == TrialState.FAIL  # the interrupted one

    proc = popen(*args)  # killed outright: its trial is left RUNNING
    _wait_for(out, TrialState.RUNNING, proc)
    time.sleep(1.0)  # into the episode, past the suggestions
    proc.kill()
    proc.communicate()
    running = _study(out, name).get_trials(states=(TrialState.RUNNING,))
    assert len(running) == 1
    time.sleep(2.5)  # the killed worker's heartbeat is now older than the grace period below

    settings = TuneSettings(out=out, study="smg-cbf-fast-doorway", trials=3, seed=2,
                            grace_period=1)
    result = tune_configuration(Configuration("fast-doorway", get_scenario(fast_scenario)),
                                load_space("smg-cbf"), settings,
                                open_storage(settings.storage_url, grace_period=1))
    states = {t.number: t.state for t in result.trials}
    assert states[running[0].number] == TrialState.FAIL
    assert TrialState.RUNNING not in states.values() and TrialState.WAITING not in states.values()
    assert len(result.complete) == 3 and set(done) <= {t.number for t in result.complete}
    retried = [t for t in result.trials if t.system_attrs.get("failed_trial") == running[0].number]
    # queued again with what the killed trial had suggested (all of it, unless killed sooner)
    assert len(retried) == 1 and running[0].params.items() <= retried[0].params.items()
    assert len(_param_sets(result.complete)) == 3


def test_a_rerun_right_after_kill_9_of_two_workers_leaves_no_orphans(
        tmp_path: Path, fast_scenario: Path) -> None:
    """SIGKILL of the process group of ``smg tune --workers 2`` while both workers run a trial,
    then the same command at once (well inside the 20 s heartbeat grace): the dead processes'
    trials are failed and retried, and the study ends with exactly the budget."""
    out, name = tmp_path / "out", "smg-cbf-fast-doorway/fast-doorway"
    args = ("tune", str(fast_scenario), "--trials", "3", "--workers", "2", "--seed", "6",
            "--out", str(out))
    proc = subprocess.Popen([sys.executable, "-m", "mpc_smg.cli", *args], text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)  # its own process group, workers included
    _wait_for(out, TrialState.COMPLETE, proc)  # the baseline, which runs alone
    _wait_for(out, TrialState.RUNNING, proc, count=2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    killed = {t.number for t in _study(out, name).get_trials(states=(TrialState.RUNNING,))}
    assert len(killed) == 2

    res = smg_process(*args)
    assert res.returncode == 0, res.stderr
    trials = _study(out, name).get_trials()
    states = [t.state for t in trials]
    assert TrialState.RUNNING not in states and TrialState.WAITING not in states
    assert states.count(TrialState.COMPLETE) == 3
    assert {t.number for t in trials if t.state == TrialState.FAIL} >= killed


def test_two_local_workers_share_one_study(tmp_path: Path, fast_scenario: Path) -> None:
    out = tmp_path / "out"
    res = smg_process("tune", str(fast_scenario), "--trials", "4", "--workers", "2", "--seed",
                      "3", "--out", str(out))  # worker processes: in a process of its own
    assert res.returncode == 0, res.stderr
    trials = _study(out, "smg-cbf-fast-doorway/fast-doorway").get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 4
    assert len({t.number for t in trials}) == 4 and len(_param_sets(trials)) == 4
    assert sum(bool(t.user_attrs.get(BASELINE_ATTR)) for t in trials) == 1
    assert len({t.user_attrs["worker"] for t in trials}) == 2
    assert (out / "params" / "fast-doorway.json").exists()


def test_multi_objective_mode_reports_a_feasible_pareto_front(tmp_path: Path,
                                                              fast_scenario: Path) -> None:
    settings = TuneSettings(out=tmp_path, study="multi", trials=3, multi=True, seed=4)
    result = tune_configuration(Configuration("fast", get_scenario(fast_scenario)),
                                load_space("smg-cbf"), settings,
                                open_storage(settings.storage_url))
    assert result.pareto and all(t.user_attrs["feasible"] for t in result.pareto)
    assert all(len(t.values) == 3 for t in result.complete)
    assert result.choice is not None and result.choice.evaluation.feasible


# CLI errors ------------------------------------------------------------------------------------
def test_bad_inputs_exit_2_with_one_line_and_write_nothing(tmp_path: Path,
                                                           fast_scenario: Path) -> None:
    bad_space = tmp_path / "space.yaml"
    bad_space.write_text("q_positon: {low: 1, high: 5}\n")
    scen = str(fast_scenario)
    cases = [
        ([scen, "--space", str(bad_space)], "q_positon"),
        ([scen, "--storage", "nope://x"], "--storage"),
        ([scen, "--trials", "0"], "--trials"),
        (["--suite", "no-such-suite"], "no-such-suite"),
        (["no-such-scenario"], "no-such-scenario"),
        ([scen, "--suite", "doorway-28"], "exactly one"),
    ]
    out = tmp_path / "out"
    for args, word in cases:
        res = smg("tune", *args, "--out", str(out))
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2, (args, res.stderr)
        assert len(lines) == 1 and lines[0].startswith("error: ") and word in lines[0], args
        assert not out.exists(), args
    assert sorted(p.name for p in tmp_path.iterdir()) == ["space.yaml"]


# The targets (long: one study of 40 trials per configuration) --------------------------
@pytest.mark.slow
@pytest.mark.parametrize("suite", ["doorway-28", "intersection-9"])
def test_tuned_parameters_solve_and_are_no_worse(tmp_path: Path, suite: str) -> None:
    configs = get_suite(suite)[:: max(1, len(get_suite(suite)) // 3)][:3]
    settings = TuneSettings(out=tmp_path, study="targets", trials=40, workers=2, seed=0)
    storage = open_storage(settings.storage_url)
    for label, scen in configs:
        result = tune_configuration(Configuration(label, scen), load_space("smg-cbf"),
                                    settings, storage)
        base, choice = result.baseline, result.choice
        assert choice is not None and choice.evaluation.outcome == "success", label
        if base is not None and base.feasible:
            assert choice.evaluation.delta_path <= base.delta_path
            assert choice.evaluation.delta_v <= base.delta_v
    assert os.listdir(tmp_path / "params")
