"""Trials of one shared study, run to an exact budget by any number of processes and machines.

**Why not ``study.optimize``.** Optuna's loop checks a budget (``MaxTrialsCallback``) only when
a trial *ends*. Processes that each start a trial while the study has ``budget - 1`` complete
ones all finish it: two ``smg tune --trials 12`` processes on one PostgreSQL study ended with 13
COMPLETE trials. Counting in the storage before ``ask`` narrows the window but cannot close it:
two processes can count at the same moment.

**Admission.** Here a trial runs only once it is *admitted*:

1. Before asking, a process waits while the COMPLETE and RUNNING trials already fill the budget
   (a running trial of another process may still fail, and then it is needed), or while the
   baseline runs elsewhere. Each wait first fails the stale trials of dead processes (heartbeat),
   so a killed process holds its place for at most the grace period. It stops once the budget is
   complete.
2. After asking, the trial is RUNNING in the storage, where every process sees it. The process
   counts again: if the *other* COMPLETE and RUNNING trials fill the budget, or the baseline
   runs or waits elsewhere, this trial is not run. A queued trial (a retry) goes back to the
   queue; a new one is closed FAIL with the user attribute ``not_run``. After a random pause the
   process starts again at 1. A baseline queued twice (processes that open a new study together
   may each queue one) runs once: a second one goes back to the queue while the first runs, and
   is closed once it has completed.

This is exact whatever the interleaving, if the storage shows committed writes (the default of
every SQL database): of the admitted trials, take the one admitted last; every other admitted
trial was RUNNING or COMPLETE when it counted, so with ``budget`` others it was not admitted.
So no more than ``budget`` trials complete. The count is conservative (it includes trials that
are about to be turned away, and dead ones until their heartbeat goes stale): a trial turned
away needlessly costs a pause, never a trial. A queued trial turned away because the baseline
comes first is closed rather than put back: put back, the queue would hand it out again before
the baseline, forever.

**Close-out.** When the budget is complete, the process waits until no trial is RUNNING (a
trial asked in a race is turned away within a moment; a dead process's is failed as below), and
queued trials that nobody needs any more (the retry of a killed trial whose place another trial
took) are closed FAIL with ``not_run``: a finished study holds no RUNNING or WAITING trial. A
rerun of a configuration that is already complete does the same (:func:`close_out`), so the
trials of a run killed at its very end are cleaned up too.

**Heartbeat and dead processes.** Each trial records the ``worker`` (``host:pid``) that asked
it. Its heartbeat is recorded as soon as it exists and then every ``heartbeat_interval`` seconds
by a thread, through the storage's public :meth:`~optuna.storages.RDBStorage.record_heartbeat`;
a killed process's trial goes silent and the next waiting or starting process fails it
(:func:`optuna.storages.fail_stale_trials`), which queues its parameters once more
(:class:`~optuna.storages.RetryHeartbeatStaleTrialCallback`). A trial of a process of *this*
host that no longer exists is failed (and retried) the same way at once, without waiting for
the grace period: a rerun right after ``kill -9`` of ``smg tune --workers 2`` neither waits for
nor counts the dead processes' trials. A trial whose process died between asking it and
recording its first heartbeat is invisible to Optuna's check; it is failed once it has gone
unclaimed for the grace period.
"""

from __future__ import annotations

import copy
import gc
import logging
import os
import random
import socket
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from contextlib import suppress
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import optuna
from optuna.exceptions import ExperimentalWarning, UpdateFinishedTrialError
from optuna.storages import RDBStorage
from optuna.trial import FrozenTrial, TrialState

from mpc_smg.runio import process_alive
from tuning.errors import TuningError
from tuning.objective import BASELINE_ATTR

__all__ = ["NOT_RUN_ATTR", "POLL_INTERVAL", "WORKER_ATTR", "Budget", "close_out", "run_to_budget"]

NOT_RUN_ATTR = "not_run"
"""User attribute of a trial closed without running: why (``budget``, ``baseline first``,
``baseline twice``)."""
WORKER_ATTR = "worker"
"""User attribute of every trial: ``host:pid`` of the process that asked it."""
WORKER_TRIAL_ATTR = "worker_trial"
"""User attribute: the id of the trial whose ``worker`` it is (see :func:`_claimed`)."""
POLL_INTERVAL = 1.0
"""s between two looks at the study while waiting for other processes' trials."""
MAX_FAILURES = 3
"""Trials in a row of one process that may fail (raise) before it gives up."""

_PUT_BACK = ("budget", "baseline running")
"""Reasons after which a queued trial goes back to the queue; after the others it is closed."""
_log = logging.getLogger("tuning")
ObjectiveFunc = Callable[[optuna.Trial], float | Sequence[float]]


@dataclass(frozen=True)
class Budget:
    """What a process needs to take part in one study."""

    name: str
    """Study name, for messages."""
    trials: int
    """COMPLETE trials the study must end with."""


def _is_baseline(t: FrozenTrial) -> bool:
    return bool(t.user_attrs.get(BASELINE_ATTR))


def _queued(t: FrozenTrial) -> bool:
    """A trial that came out of the queue: enqueued (the baseline) or a stale trial's retry."""
    return "fixed_params" in t.system_attrs or "failed_trial" in t.system_attrs


def _this_worker() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _claimed(t: FrozenTrial) -> bool:
    """The trial's ``worker`` is the process that asked *this* trial (a retry carries the user
    attributes of the trial it retries, the dead worker's among them, until it is claimed)."""
    return t.user_attrs.get(WORKER_TRIAL_ATTR) == t._trial_id


def _dead_here(t: FrozenTrial) -> bool:
    """The trial's process ran on this host and no longer exists."""
    host, _, pid = str(t.user_attrs.get(WORKER_ATTR, "")).rpartition(":")
    return (_claimed(t) and host == socket.gethostname() and pid.isdigit()
            and not process_alive(int(pid)))


def _never_claimed(t: FrozenTrial, grace: float | None) -> bool:
    """Asked by a process that died before it recorded a heartbeat or who it is (Optuna's
    heartbeat check never sees such a trial): unclaimed for longer than the grace period."""
    return (not _claimed(t) and grace is not None and t.datetime_start is not None
            and (datetime.now() - t.datetime_start).total_seconds() > grace)


def _fail_stale(study: optuna.Study, storage: RDBStorage) -> None:
    """Fail (and queue once more) the RUNNING trials of dead processes: silent ones past the
    grace period (Optuna), this host's whose process is gone (at once), and those never
    claimed by any process (past the grace period)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)
    retry = storage.get_heartbeat_stale_trial_callback()
    grace = storage.grace_period if storage.get_heartbeat_interval() is not None else None
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if not (_dead_here(t) or _never_claimed(t, grace)):
            continue
        try:
            failed = storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
        except UpdateFinishedTrialError:  # another process got there first
            continue
        if failed and retry is not None:
            retry(study, copy.deepcopy(storage.get_trial(t._trial_id)))


def _baseline_pending(trials: Sequence[FrozenTrial], states: tuple[TrialState, ...]) -> bool:
    """No baseline has completed, and one is in ``states``."""
    baselines = [t for t in trials if _is_baseline(t)]
    return (not any(t.state == TrialState.COMPLETE for t in baselines)
            and any(t.state in states for t in baselines))


class _Heartbeat:
    """Records a trial's heartbeat now and then every ``interval`` s until stopped."""

    def __init__(self, storage: RDBStorage, trial_id: int) -> None:
        self.storage, self.trial_id = storage, trial_id
        self.interval = storage.get_heartbeat_interval()
        self.stop_event = threading.Event()
        self.thread: threading.Thread | None = None
        if self.interval is not None:
            storage.record_heartbeat(trial_id)
            self.thread = threading.Thread(target=self._beat, daemon=True,
                                           name=f"heartbeat-{trial_id}")
            self.thread.start()

    def _beat(self) -> None:
        assert self.interval is not None
        while not self.stop_event.wait(self.interval):
            try:
                self.storage.record_heartbeat(self.trial_id)
            except Exception:  # a lost connection: the next beat tries again
                _log.debug("heartbeat of trial %s failed", self.trial_id, exc_info=True)

    def stop(self) -> None:
        self.stop_event.set()
        if self.thread is not None:
            self.thread.join()


def _close(storage: RDBStorage, trial_id: int, reason: str) -> None:
    """Close an unfinished trial FAIL without running it (someone else may just have)."""
    with suppress(UpdateFinishedTrialError):
        storage.set_trial_user_attr(trial_id, NOT_RUN_ATTR, reason)
        storage.set_trial_state_values(trial_id, TrialState.FAIL)


def _close_queue(study: optuna.Study, storage: RDBStorage) -> None:
    for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
        _close(storage, t._trial_id, "budget")


def close_out(study: optuna.Study, storage: RDBStorage) -> None:
    """Once the budget is complete: wait until no trial is RUNNING (dead processes' trials are
    failed as they are found) and close the queued trials nobody needs."""
    while True:
        _fail_stale(study, storage)
        _close_queue(study, storage)
        if not study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            return
        time.sleep(POLL_INTERVAL)


def _wait_for_room(study: optuna.Study, storage: RDBStorage, budget: Budget,
                   on_change: Callable[[optuna.Study], None] | None) -> bool:
    """Wait until a trial may start (True) or the budget is complete (False)."""
    seen = -1
    while True:
        _fail_stale(study, storage)
        trials = study.get_trials(deepcopy=False)
        complete = sum(t.state == TrialState.COMPLETE for t in trials)
        if complete != seen and seen >= 0 and on_change is not None:
            on_change(study)
        seen = complete
        if complete >= budget.trials:
            return False
        running = sum(t.state == TrialState.RUNNING for t in trials)
        if (complete + running < budget.trials
                and not _baseline_pending(trials, (TrialState.RUNNING,))):
            return True
        time.sleep(POLL_INTERVAL)


def _admit(study: optuna.Study, trial: optuna.Trial, budget: Budget) -> str | None:
    """None if ``trial`` (RUNNING, heartbeat recorded) may run, else why not."""
    trials = study.get_trials(deepcopy=False)
    me = next(t for t in trials if t._trial_id == trial._trial_id)
    others = [t for t in trials if t._trial_id != trial._trial_id]
    taken = sum(t.state in (TrialState.COMPLETE, TrialState.RUNNING) for t in others)
    if taken >= budget.trials:
        return "budget"
    if _is_baseline(me):  # queued twice by processes that started together: run one
        states = {t.state for t in others if _is_baseline(t)}
        if TrialState.COMPLETE in states:
            return "baseline twice"
        if TrialState.RUNNING in states:
            return "baseline running"
    elif _baseline_pending(others, (TrialState.RUNNING, TrialState.WAITING)):
        return "baseline first"
    return None


def _turn_away(study: optuna.Study, storage: RDBStorage, trial: optuna.Trial,
               reason: str) -> None:
    me = storage.get_trial(trial._trial_id)
    if reason in _PUT_BACK and _queued(me):
        with suppress(UpdateFinishedTrialError):  # back in the queue (RUNNING -> WAITING)
            storage.set_trial_state_values(trial._trial_id, TrialState.WAITING)
    else:
        _close(storage, trial._trial_id, reason)


def _run(study: optuna.Study, trial: optuna.Trial, objective: ObjectiveFunc) -> TrialState:
    """Run an admitted trial and tell the study; Ctrl-C marks it FAIL and is re-raised."""
    try:
        values: Any = objective(trial)
    except KeyboardInterrupt:
        study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        raise
    except Exception as exc:
        _log.warning("study %s: trial %d failed: %r", study.study_name, trial.number, exc)
        study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        return TrialState.FAIL
    frozen = study.tell(trial, values, skip_if_finished=True)  # NaN: FAIL, with a warning
    return frozen.state


def run_to_budget(study: optuna.Study, storage: RDBStorage, budget: Budget,
                  objective: Callable[[], ObjectiveFunc],
                  on_trial: Callable[[optuna.Study], None] | None = None) -> int:
    """Take part in ``study`` until it has ``budget.trials`` COMPLETE trials.

    ``storage`` is the study's storage; ``objective()`` builds the objective of the next trial
    (so it sees the study as it is then, e.g. a baseline that has just completed);
    ``on_trial(study)`` is called after each trial of this process and whenever the complete
    count changes while it waits. Returns the number of trials this process ran.
    Raises :class:`TuningError` after :data:`MAX_FAILURES` failed trials in a row.
    """
    ran = failures = 0
    while _wait_for_room(study, storage, budget, on_trial):
        with warnings.catch_warnings():
            # Optuna warns that heartbeats are meant for Study.optimize: this loop sends them
            warnings.filterwarnings("ignore", "Heartbeat of storage", UserWarning)
            trial = study.ask()
        heartbeat = _Heartbeat(storage, trial._trial_id)
        try:
            trial.set_user_attr(WORKER_ATTR, _this_worker())
            trial.set_user_attr(WORKER_TRIAL_ATTR, trial._trial_id)
            reason = _admit(study, trial, budget)
            if reason is not None:
                _turn_away(study, storage, trial, reason)
            else:
                state = _run(study, trial, objective())
        except BaseException:
            study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
            raise
        finally:
            heartbeat.stop()
        if reason is not None:
            time.sleep(random.uniform(0.1, 1.0))  # processes turning each other away desync
            continue
        ran += 1
        gc.collect()
        if on_trial is not None:
            on_trial(study)
        failures = failures + 1 if state == TrialState.FAIL else 0
        if failures >= MAX_FAILURES:
            raise TuningError(f"study {budget.name}: {failures} trials in a row failed (see "
                              f"the warnings above); fix the cause and run the same command "
                              f"again to resume")
    close_out(study, storage)
    return ran
