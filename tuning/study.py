"""One Optuna study per configuration: storage, resume, local workers, and the result file.

* **Storage.** Any Optuna RDB URL. The default is an SQLite file inside ``--out`` (embedded,
  nothing to start); SQLite is opened in WAL mode with a long busy timeout, so local workers
  writing at once wait instead of failing. PostgreSQL or MySQL let machines share studies; a
  bare ``postgresql://`` or ``mysql://`` URL uses whichever driver is installed
  (:func:`with_installed_driver`).
* **Resume.** Every finished trial is committed when it ends. A study is created or loaded by
  name; only COMPLETE trials count toward ``trials``; a configuration that has them and its
  parameter file is skipped (``force`` starts it again). Every trial sends a heartbeat: a RUNNING
  trial whose process was killed goes silent and, after ``grace_period`` seconds, the next
  process that starts or waits for a trial (in any worker, on any machine) marks it FAIL and
  queues its parameters once more; a trial of a dead process of this host is failed at once
  (:mod:`tuning.runner`). Ctrl-C or SIGTERM marks the running trial FAIL at once. Nothing is ever
  counted twice.
* **Workers.** ``workers`` processes (this one and ``workers - 1`` spawned ones), and any other
  process or machine on the same storage, run trials until the study has exactly ``trials``
  COMPLETE ones (:mod:`tuning.runner` admits a trial only while the budget has room, counting
  the running trials of every process), so machines started with the same command stop
  together. Each has its own sampler seed, and TPE's constant liar keeps them from sampling next
  to each other's running trials.
* **Result.** The baseline is enqueued as trial 0 and runs alone before any other trial (in any
  process), so every later one is judged against it; :func:`tuning.objective.choose` picks the
  parameters, written with :func:`mpc_smg.control.controllers.save_params` (the format ``--params``
  reads) to ``<out>/params/<config>.json``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sqlite3
import time
import warnings
from collections.abc import Callable
from contextlib import closing, suppress
from dataclasses import dataclass, field
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import sqlalchemy.exc
from optuna.exceptions import DuplicatedStudyError, ExperimentalWarning
from optuna.samplers import TPESampler
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, TrialState
from sqlalchemy.engine import make_url

from mpc_smg import __version__, interrupts
from mpc_smg.control.controllers import save_params
from mpc_smg.reference import desired_paths
from mpc_smg.scenario import Scenario
from tuning.errors import TuningError
from tuning.objective import (
    BASELINE_ATTR,
    MULTI_OBJECTIVES,
    Choice,
    Evaluation,
    Objective,
    choose,
)
from tuning.runner import Budget, close_out, run_to_budget
from tuning.space import SearchSpace

__all__ = [
    "GRACE_PERIOD",
    "HEARTBEAT_INTERVAL",
    "Configuration",
    "StudyResult",
    "TuneSettings",
    "default_storage",
    "open_storage",
    "safe_url",
    "tune_configuration",
    "with_installed_driver",
]

HEARTBEAT_INTERVAL = 5
"""s between the heartbeats of a running trial."""
GRACE_PERIOD = 20
"""s of silence after which a RUNNING trial counts as abandoned by a dead worker."""
SQLITE_TIMEOUT = 60.0
"""s an SQLite writer waits for another one before failing."""
N_STARTUP = 5
"""Random trials before TPE models the study (the baseline counts as one)."""
FINGERPRINT_ATTR = "tuning"
"""Study user attribute: what the study tunes (scenario, space, objectives, toolbox version),
checked on resume."""


@dataclass(frozen=True)
class Configuration:
    """One perturbed scenario, tuned by its own study."""

    label: str
    """Name of the study (after the prefix) and of the parameter file."""
    scenario: Scenario


@dataclass(frozen=True)
class TuneSettings:
    """How to tune (the options of ``smg tune``)."""

    out: Path
    study: str
    """Study-name prefix; each configuration's study is ``<study>/<label>``."""
    trials: int = 40
    """COMPLETE trials per configuration, the baseline included."""
    storage: str | None = None
    """Optuna storage URL; None: ``sqlite:///<out>/studies.db``."""
    workers: int = 1
    multi: bool = False
    force: bool = False
    seed: int | None = None
    grace_period: int = GRACE_PERIOD

    @property
    def storage_url(self) -> str:
        return self.storage or default_storage(self.out)


@dataclass(frozen=True)
class StudyResult:
    """What one configuration's study holds after this run."""

    label: str
    study_name: str
    trials: list[FrozenTrial]
    """Every trial of the study, any state, by number."""
    choice: Choice | None
    params_path: Path | None
    """The written parameter file (None if no trial completed)."""
    skipped: bool
    """The configuration was already finished; nothing ran."""
    elapsed_s: float
    pareto: list[FrozenTrial] = field(default_factory=list)
    """Multi-objective mode: the feasible Pareto front."""

    @property
    def complete(self) -> list[FrozenTrial]:
        return [t for t in self.trials if t.state == TrialState.COMPLETE]

    @property
    def baseline(self) -> Evaluation | None:
        return next((Evaluation.from_trial(t) for t in self.complete
                     if t.user_attrs.get(BASELINE_ATTR)), None)


def default_storage(out: Path) -> str:
    return f"sqlite:///{(Path(out) / 'studies.db').resolve()}"


def safe_url(url: str) -> str:
    """``url`` with any password hidden, for messages and reports."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except sqlalchemy.exc.ArgumentError:
        return url


_DRIVERS = {"postgresql": ("psycopg", "psycopg2"), "mysql": ("mysqldb", "pymysql")}
"""DB-API drivers SQLAlchemy can use for a bare ``postgresql://`` or ``mysql://`` URL, in order
of preference."""


def with_installed_driver(url: str) -> str:
    """``url`` with an installed database driver, when its bare scheme's default is missing.

    SQLAlchemy maps a bare ``postgresql://`` to one driver (psycopg 3 from SQLAlchemy 2.1,
    psycopg2 before) and a bare ``mysql://`` to mysqlclient. Where that driver is not installed
    but another one is (psycopg2-binary, pymysql), the URL names it: ``postgresql+psycopg2://``.
    A URL that names its driver, or one whose default driver is installed, is returned as given.
    """
    try:
        parsed = make_url(url)
    except sqlalchemy.exc.ArgumentError:
        return url  # open_storage reports it
    if parsed.drivername not in _DRIVERS:
        return url
    for driver in (None, *_DRIVERS[parsed.drivername]):
        candidate = parsed if driver is None else parsed.set(
            drivername=f"{parsed.drivername}+{driver}")
        try:
            candidate.get_dialect().import_dbapi()
        except (ImportError, sqlalchemy.exc.NoSuchModuleError):
            continue
        return url if driver is None else candidate.render_as_string(hide_password=False)
    return url


def open_storage(url: str, grace_period: int = GRACE_PERIOD) -> RDBStorage:
    """An Optuna RDB storage with heartbeats; every failure is one :class:`TuningError`.

    A bare ``postgresql://`` or ``mysql://`` URL uses whichever driver is installed
    (:func:`with_installed_driver`).
    """
    shown = safe_url(url)
    url = with_installed_driver(url)
    engine_kwargs: dict[str, Any] = {}
    try:
        parsed = make_url(url)
        if parsed.get_backend_name() == "sqlite":
            path = Path(parsed.database or ":memory:")
            if str(path) == ":memory:":
                raise TuningError(f"--storage: {shown}: an in-memory database can be neither "
                                  f"shared nor resumed; give a file")
            if not path.parent.is_dir():
                raise TuningError(f"--storage: {shown}: folder {path.parent} does not exist")
            with closing(sqlite3.connect(path, timeout=SQLITE_TIMEOUT)) as con:
                con.execute("PRAGMA journal_mode=WAL")  # persistent: concurrent readers/writers
            engine_kwargs = {"connect_args": {"timeout": SQLITE_TIMEOUT}}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ExperimentalWarning)
            return RDBStorage(
                url, engine_kwargs=engine_kwargs, heartbeat_interval=HEARTBEAT_INTERVAL,
                grace_period=grace_period,
                heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=1))
    except ImportError as exc:
        raise TuningError(f"--storage: cannot open {shown}: {exc}; install the database "
                          f"driver: pip install 'mpc-smg[postgres]' (psycopg) for PostgreSQL, "
                          f"'mpc-smg[mysql]' (pymysql) for MySQL") from exc
    except (ValueError, RuntimeError, sqlite3.Error, sqlalchemy.exc.SQLAlchemyError) as exc:
        if isinstance(exc, TuningError):
            raise
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TuningError(f"--storage: cannot open {shown}: {reason}") from exc


@dataclass(frozen=True)
class _Plan:
    """Everything a worker process needs to run trials of one study (picklable)."""

    storage: str
    grace_period: int
    name: str
    space: SearchSpace
    scenario: Scenario
    desired_paths: list[np.ndarray]
    multi: bool
    trials: int
    seed: int | None


def _sampler(seed: int | None, worker: int, n_existing: int) -> TPESampler:
    """A sampler whose seed differs per worker and per resume, yet is reproducible.

    A resumed study with the same seed would otherwise replay the same random start-up points.
    """
    derived = (None if seed is None else
               int(np.random.SeedSequence([seed, worker, n_existing]).generate_state(1)[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ExperimentalWarning)
        return TPESampler(seed=derived, constant_liar=True, multivariate=True,
                          n_startup_trials=N_STARTUP)


def _complete(study: optuna.Study) -> int:
    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))


def _baseline(study: optuna.Study) -> Evaluation | None:
    """The evaluation of the study's complete baseline trial, if there is one."""
    return next((Evaluation.from_trial(t) for t in study.get_trials(
        deepcopy=False, states=(TrialState.COMPLETE,)) if t.user_attrs.get(BASELINE_ATTR)), None)


def _objective_factory(study: optuna.Study, plan: _Plan) -> Callable[[], Objective]:
    """The objective of the next trial, judged against the baseline as the study has it then."""
    return lambda: Objective(plan.space, plan.scenario, plan.desired_paths, plan.multi,
                             baseline=_baseline(study))


def _take_part(study: optuna.Study, storage: RDBStorage, plan: _Plan, worker: int,
               on_trial: Callable[[optuna.Study], None] | None = None) -> None:
    """Run trials of ``study`` until it has ``plan.trials`` complete ones (any process's)."""
    study.sampler = _sampler(plan.seed, worker, len(study.get_trials(deepcopy=False)))
    run_to_budget(study, storage, Budget(plan.name, plan.trials),
                  _objective_factory(study, plan), on_trial)


def _worker_main(plan: _Plan, worker: int) -> None:
    """Entry point of a spawned worker process."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    interrupts.install()  # SIGTERM too fails the running trial instead of leaving it RUNNING
    try:
        storage = open_storage(plan.storage, plan.grace_period)
        study = optuna.load_study(study_name=plan.name, storage=storage)
        _take_part(study, storage, plan, worker)
    except KeyboardInterrupt:
        raise SystemExit(130) from None


def _join(procs: list[BaseProcess], interrupted: bool) -> None:
    """Wait for the workers. After an interruption, a worker that a Ctrl-C at the terminal did
    not already stop gets its own SIGINT (its running trial is then FAILed, not left RUNNING);
    one that ignores it for a minute is terminated."""
    for p in procs:
        p.join(timeout=5 if interrupted else None)
    for p in procs:
        if p.is_alive() and p.pid is not None:
            os.kill(p.pid, signal.SIGINT)
            p.join(timeout=60)
        if p.is_alive():
            p.terminate()
            p.join()


def _run_trials(study: optuna.Study, storage: RDBStorage, plan: _Plan, workers: int,
                on_trial: Callable[[optuna.Study], None]) -> None:
    ctx = multiprocessing.get_context("spawn")  # never fork a process holding DB connections
    procs: list[BaseProcess] = [ctx.Process(target=_worker_main, args=(plan, i),
                                            name=f"tune-worker-{i}") for i in range(1, workers)]
    for p in procs:
        p.start()
    interrupted = True
    try:
        _take_part(study, storage, plan, 0, on_trial)
        interrupted = False
    finally:
        _join(procs, interrupted)
    failed = [p.name for p in procs if p.exitcode != 0]
    if failed:
        raise TuningError(f"study {plan.name}: worker(s) {', '.join(failed)} exited with an "
                          f"error; run the same command again to resume")
    on_trial(study)


def _fingerprint(plan: _Plan) -> dict[str, Any]:
    data = {"scenario": plan.scenario.model_dump(mode="json"), "space": plan.space.describe(),
            "objectives": list(MULTI_OBJECTIVES) if plan.multi else ["score"],
            "version": __version__}
    return json.loads(json.dumps(data))  # the form it has after a round trip through storage


def _open_study(storage: RDBStorage, plan: _Plan) -> optuna.Study:
    """Create or load the study, check it tunes the same thing, and enqueue the baseline."""
    directions = [StudyDirection.MINIMIZE] * (len(MULTI_OBJECTIVES) if plan.multi else 1)
    try:
        study = optuna.create_study(storage=storage, study_name=plan.name,
                                    directions=directions)
    except DuplicatedStudyError:
        study = optuna.load_study(study_name=plan.name, storage=storage)
    expected = _fingerprint(plan)
    stored = study.user_attrs.get(FINGERPRINT_ATTR)
    if stored is None:
        study.set_user_attr(FINGERPRINT_ATTR, expected)
    elif stored != expected:
        what = ", ".join(k for k in expected if stored.get(k) != expected[k])
        raise TuningError(f"study {plan.name}: it was tuned with a different {what}; pass "
                          f"--force to start it again, or --study NAME for a new one")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)
    baselines = [t for t in study.get_trials(deepcopy=False) if t.user_attrs.get(BASELINE_ATTR)]
    alive = any(t.state in (TrialState.COMPLETE, TrialState.RUNNING, TrialState.WAITING)
                for t in baselines)
    # anyone enqueues it while none is alive: also a process that loaded the study before its
    # creator enqueued one. Processes starting together may so queue two; tuning.runner runs
    # only one of them.
    if not alive:
        study.enqueue_trial(plan.space.baseline_values(), user_attrs={BASELINE_ATTR: True})
    return study


def tune_configuration(config: Configuration, space: SearchSpace, settings: TuneSettings,
                       storage: RDBStorage,
                       on_trial: Callable[[int, float | None], None] | None = None,
                       ) -> StudyResult:
    """Tune one configuration to ``settings.trials`` complete trials and write its result.

    ``on_trial(complete, best_score)`` is called after each trial of this process.
    """
    t0 = time.perf_counter()
    name = f"{settings.study}/{config.label}"
    params_path = settings.out / "params" / f"{config.label}.json"
    if settings.force:
        with suppress(KeyError):  # no such study: nothing to start again
            optuna.delete_study(study_name=name, storage=storage)
        params_path.unlink(missing_ok=True)
    plan = _Plan(storage=storage.url, grace_period=settings.grace_period, name=name,
                 space=space, scenario=config.scenario,
                 desired_paths=desired_paths(config.scenario), multi=settings.multi,
                 trials=settings.trials, seed=settings.seed)
    study = _open_study(storage, plan)
    skipped = _complete(study) >= settings.trials and params_path.exists()

    def report(s: optuna.Study) -> None:
        if on_trial is not None:
            best = choose(s.get_trials(deepcopy=False))
            on_trial(_complete(s), best.evaluation.score if best else None)

    report(study)
    if skipped:
        close_out(study, storage)  # a run killed at its very end may have left trials behind
    else:
        _run_trials(study, storage, plan, settings.workers, report)
    trials = study.get_trials(deepcopy=True)
    choice = choose(trials)
    written = None
    if choice is not None:
        params_path.parent.mkdir(parents=True, exist_ok=True)
        if not skipped:
            save_params(space.params(choice.trial.params), params_path)
        written = params_path
    pareto = study.best_trials if settings.multi else []
    return StudyResult(label=config.label, study_name=name, trials=trials, choice=choice,
                       params_path=written, skipped=skipped,
                       elapsed_s=time.perf_counter() - t0, pareto=pareto)
