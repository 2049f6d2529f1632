"""`smg dataset` on a real Dask cluster: a scheduler and two workers started as their own
processes (``dask scheduler``, ``dask worker``) on 127.0.0.1, one worker killed with SIGKILL in
the middle of the run. The dataset must equal a local run of the same command: the same shards,
no episode missing or twice, the same data.

Marker ``integration``: not in the default run; ``.ci/run`` runs it after the default tests
(``python -m pytest -m integration``). About a minute on the 2-core machine.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

N_EPISODES = 10
"""Perturbations (about 1 s of one core each): enough for a kill in the middle."""
SEED = "3"
THREADS_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""What the local cluster gives its workers (so do the docs' remote workers)."""


def _dask_cli() -> str:
    exe = Path(sys.executable).with_name("dask")
    if not exe.is_file():
        pytest.skip(f"no `dask` command next to {sys.executable} (install dask[distributed])")
    return str(exe)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[tuple[str, dict[str, subprocess.Popen[bytes]]]]:
    """``(scheduler address, {worker name: process})``: a scheduler and two single-threaded
    workers without nannies (a killed worker stays dead, like a lost machine)."""
    from dask.distributed import Client

    dask = _dask_cli()
    address = f"tcp://127.0.0.1:{_free_port()}"
    logs = tmp_path / "dask-logs"
    logs.mkdir()
    env = {**os.environ, **THREADS_ENV}
    procs: list[subprocess.Popen[bytes]] = []
    workers: dict[str, subprocess.Popen[bytes]] = {}
    try:
        procs.append(subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
             "--no-dashboard"], stdout=subprocess.DEVNULL,
            stderr=(logs / "scheduler.log").open("wb"), env=env))
        for name in ("w0", "w1"):
            home = tmp_path / f"dask-{name}"  # its own working folder, like another machine's
            home.mkdir()
            workers[name] = subprocess.Popen(
                [dask, "worker", address, "--name", name, "--nthreads", "1", "--no-nanny",
                 "--host", "127.0.0.1", "--no-dashboard",
                 "--local-directory", str(home)], cwd=home,
                stdout=subprocess.DEVNULL, stderr=(logs / f"{name}.log").open("wb"), env=env)
            procs.append(workers[name])
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
        yield address, workers
    finally:
        for p in reversed(procs):
            _stop(p)


def _dataset(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mpc_smg.cli", "dataset", "--random", str(N_EPISODES),
            "--seed", SEED, "--out", str(out), *extra]


def _shards(folder: Path) -> dict[str, tuple[object, dict[str, object]]]:
    """``shard name -> (the table without its metadata, its metadata less wall times)``."""
    import pyarrow.parquet as pq

    found = {}
    for path in sorted(folder.glob("ep-*.parquet")):
        table = pq.read_table(path)
        meta = json.loads(table.schema.metadata[b"distill"])
        for wall_time in ("seconds", "cycle_time_ms", "setup_time_s"):
            meta.pop(wall_time, None)
            meta["metrics"].pop(wall_time, None)
        found[path.name] = (table.replace_schema_metadata(None), meta)
    return found


def _processing(address: str) -> dict[str, int]:
    """Tasks each worker (by name) is running or holds, as the scheduler sees it."""
    from dask.distributed import Client

    with Client(address, timeout=30) as client:
        names = {a: w["name"] for a, w in client.scheduler_info()["workers"].items()}
        return {names[a]: len(keys) for a, keys in client.processing().items() if a in names}


def test_dataset_on_a_scheduler_survives_a_killed_worker_and_equals_a_local_run(
        tmp_path: Path, cluster: tuple[str, dict[str, subprocess.Popen[bytes]]]) -> None:
    address, workers = cluster
    client_home = tmp_path / "client"
    client_home.mkdir()
    local, remote = tmp_path / "local", client_home / "remote"
    res = subprocess.run(_dataset(local), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr

    # a relative --out: a worker that wrote files itself would write them in its own folder
    run = subprocess.Popen(_dataset(Path("remote"), "--scheduler", address), cwd=client_home,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while True:  # the middle of the run: shards written, more to come, w1 busy with one
        assert run.poll() is None, run.communicate()
        assert time.monotonic() < deadline, "the run never reached its middle"
        done = len(list(remote.glob("ep-*"))) if remote.is_dir() else 0
        if 2 <= done <= N_EPISODES - 3 and _processing(address).get("w1", 0) > 0:
            break
        time.sleep(0.2)
    workers["w1"].send_signal(signal.SIGKILL)
    workers["w1"].wait()
    _, stderr = run.communicate(timeout=600)
    assert run.returncode == 0, stderr
    assert workers["w0"].poll() is None  # the survivor did the rest

    manifest = json.loads((remote / "manifest.json").read_text())
    assert manifest["perturbations"] == manifest["finished"] == N_EPISODES
    ours, theirs = _shards(remote), _shards(local)
    assert sorted(ours) == sorted(theirs)  # the same shards: none missing, none extra
    assert not list(remote.glob(".*tmp*"))  # no half shard left behind
    assert not [p for w in workers for p in (tmp_path / f"dask-{w}").rglob("*ep-*")]
    episodes = []
    for name, (table, meta) in ours.items():
        ids = set(table.column("episode").to_pylist())
        assert ids == {meta["index"]}, name  # one episode per shard, its own
        episodes.append(meta["index"])
        assert table.equals(theirs[name][0]), f"{name}: data differ from the local run"
        assert meta == theirs[name][1], f"{name}: metadata differ from the local run"
    assert len(episodes) == len(set(episodes))  # no episode twice
    failed = {p.name for p in remote.glob("*.failed.json")}
    assert failed == {p.name for p in local.glob("*.failed.json")}
    assert len(episodes) + len(failed) == N_EPISODES  # none missing


SWEEP_EPISODES = 6
_WALL_COLUMNS = ("wall_s", "cycle_ms_median", "cycle_ms_p95")


def _sweep(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "mpc_smg.cli", "sweep", "--family", "doorway", "--episodes",
            str(SWEEP_EPISODES), "--seed", SEED, "--out", str(out), *extra]


def _rows(folder: Path) -> list[dict[str, object]]:
    import pyarrow.parquet as pq

    rows = pq.read_table(folder / "episodes.parquet").to_pylist()
    return [{k: v for k, v in row.items() if k not in _WALL_COLUMNS} for row in rows]


def test_sweep_on_a_scheduler_survives_a_killed_worker_and_equals_a_local_run(
        tmp_path: Path, cluster: tuple[str, dict[str, subprocess.Popen[bytes]]]) -> None:
    address, workers = cluster
    local, remote = tmp_path / "local", tmp_path / "remote"
    res = subprocess.run(_sweep(local, "--workers", "2"), capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    run = subprocess.Popen(_sweep(remote, "--scheduler", address), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while True:  # the middle of the run: rows written, more to come, w1 busy with one
        assert run.poll() is None, run.communicate()
        assert time.monotonic() < deadline, "the run never reached its middle"
        parts = remote / "episodes"
        done = len(list(parts.glob("*.parquet"))) if parts.is_dir() else 0
        if 1 <= done <= SWEEP_EPISODES - 2 and _processing(address).get("w1", 0) > 0:
            break
        time.sleep(0.2)
    workers["w1"].send_signal(signal.SIGKILL)
    workers["w1"].wait()
    _, stderr = run.communicate(timeout=600)
    assert run.returncode == 0, stderr
    assert _rows(remote) == _rows(local)  # every episode once, the same results
    assert json.loads((remote / "summary.json").read_text())["all"]["episodes"] == SWEEP_EPISODES
