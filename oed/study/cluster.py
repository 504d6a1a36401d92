"""The Dask cluster a study (or any command that fans out work) runs on.

    with client(workers=2) as c:                    # a local cluster of 2 worker processes
        ...
    with client(scheduler="tcp://host:8786") as c:  # an existing scheduler and its workers
        ...

Local workers are processes of one thread each, with BLAS and OpenMP
single-threaded (`WORKER_ENV`), started with SIGINT ignored: Ctrl-C on a
terminal reaches the whole process group, and only the client should answer
it (keep what finished, close the cluster).
"""

from __future__ import annotations

import logging
import os
import signal
from contextlib import contextmanager
from typing import Iterator

from oed.core.validate import integer
from oed.errors import InputError
from oed.io.interrupt import sigint_handled_by

WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CONNECT_TIMEOUT = "10s"  # to reach a --scheduler


def default_workers() -> int:
    """One worker per core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover (not Linux)
        return os.cpu_count() or 1


def check_options(workers: int | None, scheduler: str | None) -> None:
    """--workers and --scheduler as a command line gives them; InputError naming the option."""
    if workers is not None:
        integer(workers, "--workers", low=1)
    if workers is not None and scheduler:
        raise InputError("--workers", "sizes the local cluster; with --scheduler the cluster has its own workers")


@contextmanager
def client(workers: int | None = None, scheduler: str | None = None) -> Iterator:
    """A `distributed.Client` of the Dask scheduler at `scheduler`, or of a local cluster of `workers`
    processes (default: one per core this process may use)."""
    from distributed import Client, LocalCluster  # deferred: Dask takes about a second to import

    check_options(workers, scheduler)
    if scheduler:
        try:
            connected = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError("--scheduler", f"cannot reach a Dask scheduler at {scheduler} ({exc})") from None
        with connected:
            yield connected
        return
    with _workers_ignore_ctrl_c():
        # logs at ERROR: a task cancelled on Ctrl-C is no warning; failures are reported per task
        cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
                               dashboard_address=None, env=dict(WORKER_ENV), silence_logs=logging.ERROR)
    with cluster, Client(cluster) as local:
        yield local


def on_dask_worker() -> bool:
    """Whether this code runs inside a task on a Dask worker."""
    try:
        from distributed import get_worker  # deferred: Dask takes about a second to import
        get_worker()
    except (ImportError, ValueError):
        return False
    return True


@contextmanager
def task_client(wanted: bool = True) -> Iterator:
    """Inside a task on a Dask worker (and `wanted`): a client of the same cluster, for the task to fan its own
    work out on, the task's thread seceded from the worker's pool meanwhile (so the work it submits can run on
    this worker's thread too; `distributed.worker_client`). Otherwise None: the work runs in this thread."""
    if not (wanted and on_dask_worker()):
        yield None
        return
    from distributed import worker_client

    with worker_client() as inner:
        yield inner


@contextmanager
def waiting_outside_the_pool(lock) -> Iterator:
    """`lock` held inside the block; a task on a Dask worker that must wait for it (another task of the process,
    seceded while its own work runs on the cluster, holds it) waits seceded, without a thread of the pool."""
    if not lock.acquire(blocking=False):
        if on_dask_worker():
            from distributed import rejoin, secede

            secede()
            lock.acquire()
            rejoin()
        else:
            lock.acquire()
    try:
        yield
    finally:
        lock.release()


def _workers_ignore_ctrl_c():
    """Worker processes started inside inherit SIGINT ignored (the module docstring says why)."""
    return sigint_handled_by(signal.SIG_IGN)
