"""The exact trial budget of a shared study (:mod:`tuning.runner`), in one process: the other
processes' trials are made by hand in the same storage, in the states a race leaves them in.
A trivial objective, so each test takes a second or two."""

from __future__ import annotations

import importlib.util
import sys
import threading
import time
import types
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

import tuning.runner as runner
from tuning.errors import TuningError
from tuning.objective import BASELINE_ATTR
from tuning.runner import NOT_RUN_ATTR, Budget, run_to_budget
from tuning.study import open_storage, with_installed_driver

optuna.logging.set_verbosity(optuna.logging.WARNING)


def _objective() -> runner.ObjectiveFunc:
    return lambda trial: trial.suggest_float("x", 0.0, 1.0)


pytestmark = pytest.mark.filterwarnings(  # the tests' own study.ask() of "other processes"
    "ignore:Heartbeat of storage is supposed to be used with Study.optimize")


def _study(tmp_path: Path, grace: int) -> tuple[optuna.Study, optuna.storages.RDBStorage]:
    storage = open_storage(f"sqlite:///{tmp_path / 'studies.db'}", grace_period=grace)
    return optuna.create_study(storage=storage, study_name="s"), storage


@pytest.fixture
def shared(tmp_path: Path) -> tuple[optuna.Study, optuna.storages.RDBStorage]:
    """A study on SQLite with heartbeats: a trial made by hand stays alive through a test."""
    return _study(tmp_path, grace=60)


def _elsewhere(study: optuna.Study, storage: optuna.storages.RDBStorage) -> optuna.Trial:
    """A trial another (live) process is running: RUNNING, with a fresh heartbeat."""
    trial = study.ask()
    storage.record_heartbeat(trial._trial_id)
    return trial


def _states(study: optuna.Study) -> list[TrialState]:
    return [t.state for t in study.get_trials()]


def test_runs_exactly_the_budget(shared: tuple[optuna.Study, optuna.storages.RDBStorage]
                                 ) -> None:
    study, storage = shared
    assert run_to_budget(study, storage, Budget("s", 3), _objective) == 3
    assert _states(study) == [TrialState.COMPLETE] * 3
    assert run_to_budget(study, storage, Budget("s", 3), _objective) == 0  # already there


@pytest.mark.parametrize("other_ends", [TrialState.COMPLETE, TrialState.FAIL])
def test_a_trial_running_elsewhere_holds_its_place_until_it_ends(
        shared: tuple[optuna.Study, optuna.storages.RDBStorage], other_ends: TrialState) -> None:
    """Budget 2, one complete, one running elsewhere: wait; start only if that one fails."""
    study, storage = shared
    study.tell(study.ask(), 0.5)
    other = _elsewhere(study, storage)
    ran: list[int] = []
    worker = threading.Thread(target=lambda: ran.append(
        run_to_budget(study, storage, Budget("s", 2), _objective)))
    worker.start()
    time.sleep(2.5 * runner.POLL_INTERVAL)
    assert worker.is_alive() and len(study.get_trials()) == 2  # waiting, nothing asked
    study.tell(other, 0.1 if other_ends == TrialState.COMPLETE else None, state=other_ends)
    worker.join(timeout=30)
    assert ran == [0 if other_ends == TrialState.COMPLETE else 1]
    assert _states(study).count(TrialState.COMPLETE) == 2


def test_a_trial_asked_in_a_race_is_turned_away_not_run(
        shared: tuple[optuna.Study, optuna.storages.RDBStorage],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Two processes counted 'room for one' at the same moment; the other one asked first."""
    study, storage = shared
    study.tell(study.ask(), 0.5)
    other = _elsewhere(study, storage)
    real_wait = runner._wait_for_room
    calls = []

    def racy_wait(*args: object) -> bool:
        calls.append(1)
        if len(calls) == 1:
            return True  # as if it had counted before the other trial existed
        if len(calls) == 2:
            study.tell(other, 0.2)
        return real_wait(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(runner, "_wait_for_room", racy_wait)
    assert run_to_budget(study, storage, Budget("s", 2), _objective) == 0
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.COMPLETE,
                                         TrialState.FAIL]
    assert trials[2].user_attrs[NOT_RUN_ATTR] == "budget" and not trials[2].params


def test_a_killed_process_trial_is_failed_by_heartbeat_and_retried_once(tmp_path: Path) -> None:
    study, storage = _study(tmp_path, grace=1)
    study.tell(study.ask(), 0.5)
    dead = _elsewhere(study, storage)
    dead.suggest_float("x", 0.0, 1.0)
    time.sleep(2.2)  # its heartbeat is now older than the grace period (1 s)
    assert run_to_budget(study, storage, Budget("s", 2), _objective) == 1
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL,
                                         TrialState.COMPLETE]
    assert trials[2].system_attrs["failed_trial"] == dead.number
    assert trials[2].params == trials[1].params


def test_queued_trials_left_at_the_budget_are_closed(
        shared: tuple[optuna.Study, optuna.storages.RDBStorage]) -> None:
    study, storage = shared
    study.tell(study.ask(), 0.5)
    study.enqueue_trial({"x": 0.25})
    assert run_to_budget(study, storage, Budget("s", 1), _objective) == 0
    last = study.get_trials()[-1]
    assert last.state == TrialState.FAIL and last.user_attrs[NOT_RUN_ATTR] == "budget"


def test_a_bare_url_names_an_installed_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    for url in ("sqlite:///x.db", "postgresql+psycopg2://h/db", "nope://x"):
        assert with_installed_driver(url) == url
    monkeypatch.setitem(sys.modules, "psycopg", None)  # as if only psycopg2 were installed
    if importlib.util.find_spec("psycopg2") is None:
        monkeypatch.setitem(sys.modules, "psycopg2", types.ModuleType("psycopg2"))
    assert (with_installed_driver("postgresql://u:p%40ss@h:5432/db")
            == "postgresql+psycopg2://u:p%40ss@h:5432/db")


def test_no_driver_is_one_error_naming_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    for module in ("psycopg", "psycopg2"):
        monkeypatch.setitem(sys.modules, module, None)
    assert with_installed_driver("postgresql://h/db") == "postgresql://h/db"
    with pytest.raises(TuningError, match=r"mpc-smg\[postgres\]"):
        open_storage("postgresql://h:1/db")


def test_a_process_whose_trials_keep_failing_gives_up(
        shared: tuple[optuna.Study, optuna.storages.RDBStorage]) -> None:
    study, storage = shared

    def broken() -> runner.ObjectiveFunc:
        def objective(trial: optuna.Trial) -> float:
            raise RuntimeError("broken")
        return objective

    with pytest.raises(TuningError, match="3 trials in a row failed"):
        run_to_budget(study, storage, Budget("s", 5), broken)
    assert _states(study) == [TrialState.FAIL] * 3


def test_a_baseline_queued_twice_runs_once_and_first(
        shared: tuple[optuna.Study, optuna.storages.RDBStorage]) -> None:
    """Two processes opened a new study together and each queued the baseline."""
    study, storage = shared
    for _ in range(2):
        study.enqueue_trial({"x": 0.5}, user_attrs={BASELINE_ATTR: True})
    assert run_to_budget(study, storage, Budget("s", 3), _objective) == 3
    trials = study.get_trials()
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(complete) == 3 and complete[0].user_attrs.get(BASELINE_ATTR)
    assert sum(bool(t.user_attrs.get(BASELINE_ATTR)) for t in complete) == 1
    assert trials[1].state == TrialState.FAIL
    assert trials[1].user_attrs[NOT_RUN_ATTR] == "baseline twice"


def test_other_trials_wait_for_a_baseline_running_elsewhere(
        shared: tuple[optuna.Study, optuna.storages.RDBStorage]) -> None:
    study, storage = shared
    study.enqueue_trial({"x": 0.5}, user_attrs={BASELINE_ATTR: True})
    baseline = _elsewhere(study, storage)  # popped by another process
    assert baseline.user_attrs.get(BASELINE_ATTR)
    worker = threading.Thread(target=run_to_budget,
                              args=(study, storage, Budget("s", 3), _objective))
    worker.start()
    time.sleep(2.5 * runner.POLL_INTERVAL)
    assert worker.is_alive() and len(study.get_trials()) == 1  # nothing asked meanwhile
    study.tell(baseline, 0.3)
    worker.join(timeout=30)
    assert _states(study) == [TrialState.COMPLETE] * 3


def test_a_second_baseline_taken_while_the_first_runs_goes_back_to_the_queue(
        shared: tuple[optuna.Study, optuna.storages.RDBStorage],
        monkeypatch: pytest.MonkeyPatch) -> None:
    study, storage = shared
    for _ in range(2):
        study.enqueue_trial({"x": 0.5}, user_attrs={BASELINE_ATTR: True})
    first = _elsewhere(study, storage)  # another process took the first one
    real_wait, seen = runner._wait_for_room, []

    def racy_wait(*args: object) -> bool:
        seen.append([t.state for t in study.get_trials()])
        if len(seen) == 1:
            return True  # counted before the other process took the first baseline
        if len(seen) == 2:
            study.tell(first, 0.3)
        return real_wait(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(runner, "_wait_for_room", racy_wait)
    assert run_to_budget(study, storage, Budget("s", 2), _objective) == 1
    assert seen[1] == [TrialState.RUNNING, TrialState.WAITING]  # put back, not closed
    trials = study.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL,
                                         TrialState.COMPLETE]
    assert trials[1].user_attrs[NOT_RUN_ATTR] == "baseline twice"
