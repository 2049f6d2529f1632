"""Dask for the long jobs (``smg sweep``, ``smg dataset``): a local cluster of single-threaded
worker processes, or an existing scheduler by address, and one task per item, yielded as each
finishes. Tasks carry plain data and return plain data; workers write no file."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from mpc_smg.errors import SmgError

__all__ = ["CONNECT_TIMEOUT_S", "SchedulerUnreachable", "dask_client", "run_tasks"]

T = TypeVar("T")
CONNECT_TIMEOUT_S = 10
"""s to wait for an existing scheduler before giving up."""


class SchedulerUnreachable(SmgError, OSError):
    """``--scheduler``: no Dask scheduler answered at the address."""


@contextmanager
def dask_client(scheduler: str | None, workers: int) -> Iterator[Any]:
    """A client of ``scheduler`` or, without one, of a local cluster of ``workers`` processes
    (one thread each; BLAS and OpenMP held to one thread). Closed, cluster and all, on exit."""
    from dask.distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.ERROR)
    cluster = None
    if scheduler is None:
        env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        # CRITICAL: a worker whose heartbeat outlives the scheduler at shutdown logs an ERROR
        # with a traceback; a task's own error still reaches us through its future.
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.CRITICAL, env=env)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise SchedulerUnreachable(f"--scheduler: no Dask scheduler answers at "
                                       f"{scheduler!r} ({type(exc).__name__}: {exc})") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_tasks(client: Any, fn: Callable[[T], Any], items: Sequence[T],
              key: Callable[[T], str]) -> Iterable[Any]:
    """``fn(item)`` for every item on ``client``'s workers, yielded as each finishes.
    ``key(item)``: the task's key, which should name its content (label and a hash), so that
    on a shared scheduler another run's task is never mistaken for this one."""
    from dask.distributed import as_completed

    futures = [client.submit(fn, item, key=key(item), pure=False) for item in items]
    try:
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.cancel([f for f in futures if not f.done()])
