"""`smg tune` on a real PostgreSQL server: two processes share one study, one is killed with
SIGKILL in the middle of a trial, the other finishes. The study must end with exactly the budget
of COMPLETE trials, the killed trial FAIL by its heartbeat, nothing RUNNING or WAITING, and no
parameter set run twice.

The server is Debian's PostgreSQL (``.ci/run`` installs it when missing), started by the test in
a throwaway data folder on 127.0.0.1 and a free port, as the ``postgres`` user when the test
runs as root (``initdb`` refuses root). The test skips, saying why, only where no PostgreSQL
server is installed. Marker ``integration``: run by ``.ci/run`` after the default tests.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from datetime import datetime, timedelta
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from mpc_smg.scenarios import get_suite
from tuning.runner import NOT_RUN_ATTR
from tuning.study import open_storage

pytestmark = pytest.mark.integration
optuna.logging.set_verbosity(optuna.logging.WARNING)

BUDGET = 8
"""COMPLETE trials of the study (about 1 s each on an idle core)."""
CONFIG = "x-0.5_y0.3_g0.15_facing"  # the defaults solve it with no fallback
STUDY = "pg"


def _bindir() -> Path | None:
    """Where ``initdb`` and ``pg_ctl`` are: on PATH, else Debian's newest version folder."""
    on_path = shutil.which("initdb")
    if on_path and shutil.which("pg_ctl"):
        return Path(on_path).resolve().parent
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                   key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0)
    return Path(found[-1]).parent if found else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    """A fresh PostgreSQL server with an empty database ``smg``; its URL."""
    bindir = _bindir()
    if bindir is None:
        pytest.skip("PostgreSQL is not installed (no initdb on PATH or in "
                    "/usr/lib/postgresql/*/bin); .ci/run installs Debian's postgresql package")
    user: str | None = None
    if os.geteuid() == 0:  # initdb and the server refuse to run as root
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no 'postgres' user to run the server as")
        user = "postgres"
    base = Path(tempfile.mkdtemp(prefix="smg-pg-"))
    if user is not None:
        shutil.chown(base, user)
    data, port = base / "data", _free_port()

    def pg(*args: str) -> None:
        res = subprocess.run(args, cwd=base, user=user, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, f"{args[0]}: {res.stdout}{res.stderr}"

    try:
        pg(str(bindir / "initdb"), "-D", str(data), "-U", "smg", "--auth=trust", "-E", "UTF8",
           "--locale=C")
        pg(str(bindir / "pg_ctl"), "-D", str(data), "-l", str(base / "server.log"), "-w",
           "-t", "60", "-o", f"-h 127.0.0.1 -p {port} -k {base}", "start")
        pg(str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "smg", "smg")
        yield f"postgresql://smg@127.0.0.1:{port}/smg"  # bare: the installed driver is used
    finally:
        if (data / "postmaster.pid").exists():
            subprocess.run([str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"],
                           cwd=base, user=user, capture_output=True, timeout=120)
        shutil.rmtree(base, ignore_errors=True)


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A doorway-28 configuration the defaults solve, cut to 13 s (short trials)."""
    scen = dict(get_suite("doorway-28"))[CONFIG].with_overrides(name="fast-doorway",
                                                               duration=13.0)
    path = tmp_path_factory.mktemp("scenario") / "fast-doorway.yaml"
    path.write_text(scen.to_yaml(), encoding="utf-8")
    return path


def _tune(scenario: Path, url: str, out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "mpc_smg.cli", "tune", str(scenario),
                             "--trials", str(BUDGET), "--study", STUDY, "--storage", url,
                             "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _trials(storage: optuna.storages.RDBStorage) -> list[optuna.trial.FrozenTrial]:
    try:
        return optuna.load_study(study_name=f"{STUDY}/fast-doorway",
                                 storage=storage).get_trials()
    except KeyError:  # not created yet
        return []


def test_two_tune_processes_end_at_the_budget_when_one_is_killed_mid_trial(
        postgres_url: str, scenario_file: Path, tmp_path: Path) -> None:
    storage = open_storage(postgres_url)  # one connection pool: the test polls fast
    a = _tune(scenario_file, postgres_url, tmp_path / "a")
    b = _tune(scenario_file, postgres_url, tmp_path / "b")
    try:
        deadline = time.monotonic() + 300
        victim = None
        while victim is None:  # a's trial just into its episode (>= 1 s), the study under way
            assert a.poll() is None and b.poll() is None, (a.poll(), b.poll())
            assert time.monotonic() < deadline, "no trial of the first process started"
            trials = _trials(storage)
            if sum(t.state == TrialState.COMPLETE for t in trials) >= 2:
                victim = next((t for t in trials if t.state == TrialState.RUNNING
                               and t.user_attrs.get("worker", "").endswith(f":{a.pid}")
                               and t.params and t.datetime_start is not None
                               and datetime.now() - t.datetime_start < timedelta(seconds=0.6)),
                              None)
            time.sleep(0.05)
        a.send_signal(signal.SIGKILL)
        a.communicate()
        assert {t.number: t.state for t in _trials(storage)}[victim.number] == \
            TrialState.RUNNING  # killed mid-trial
        _, stderr = b.communicate(timeout=600)
        assert b.returncode == 0, stderr
    finally:
        for p in (a, b):
            if p.poll() is None:
                p.kill()
                p.communicate()

    trials = _trials(storage)
    by_state: dict[TrialState, list[optuna.trial.FrozenTrial]] = {}
    for t in trials:
        by_state.setdefault(t.state, []).append(t)
    complete = by_state.get(TrialState.COMPLETE, [])
    assert len(complete) == BUDGET, {s.name: len(v) for s, v in by_state.items()}
    assert not by_state.get(TrialState.RUNNING) and not by_state.get(TrialState.WAITING)
    killed = trials[victim.number]
    assert killed.state == TrialState.FAIL and NOT_RUN_ATTR not in killed.user_attrs
    # failed by the heartbeat: its stale-trial callback queued it once more, with its parameters
    retries = [t for t in trials if t.system_attrs.get("failed_trial") == victim.number]
    assert len(retries) == 1 and victim.params.items() <= retries[0].params.items()
    assert retries[0].state == TrialState.COMPLETE or retries[0].user_attrs.get(NOT_RUN_ATTR)
    # every other FAIL is a trial turned away unrun (the budget was full at its start)
    assert all(t.user_attrs.get(NOT_RUN_ATTR) for t in by_state.get(TrialState.FAIL, [])
               if t.number != victim.number)
    # no parameter set ran to completion twice, the killed one included
    assert len({tuple(sorted(t.params.items())) for t in complete}) == BUDGET
    assert sum(t.params == victim.params for t in complete) <= 1
    assert sum(bool(t.user_attrs.get("baseline")) for t in complete) == 1
    assert (tmp_path / "b" / "params" / "fast-doorway.json").is_file()
    assert not (tmp_path / "a" / "params").exists()
