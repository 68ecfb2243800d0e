"""The ``concurrent.futures`` executors a campaign runs on: in this process, a local
process pool, or a Dask scheduler; chosen from ``--workers`` / ``--scheduler``."""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any

from hil.montecarlo.trials import worker_init
from protocol.configtools import ConfigError


class InlineExecutor(Executor):
    """Runs each call at ``submit`` in this process (``--workers 0``): for debugging."""

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        f: Future[Any] = Future()
        f.set_running_or_notify_cancel()
        try:
            f.set_result(fn(*args, **kwargs))
        except BaseException as exc:
            if isinstance(exc, KeyboardInterrupt):
                raise
            f.set_exception(exc)
        return f


def process_pool(workers: int) -> Executor:
    """A local process pool of ``workers`` fresh (spawned) processes, one BLAS thread each."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=worker_init,
        initargs=(os.getpid(),),
    )


def dask_executor(address: str) -> tuple[Executor, Callable[[], None]]:
    """A ``concurrent.futures`` executor on the Dask scheduler at ``address``, and its closer.

    Dask is an optional extra (``pip install 'dualcan[dask]'``), imported only here.
    The workers must be able to import dualcan (the same version).
    """
    try:
        from distributed import Client
    except ImportError:
        raise ConfigError(
            "--scheduler: Dask is not installed; install the extra: pip install 'dualcan[dask]'"
        ) from None
    try:
        client = Client(address, timeout="20s")  # type: ignore[no-untyped-call]
    except (OSError, TimeoutError) as exc:
        raise ConfigError(f"--scheduler: cannot connect to {address}: {exc}") from None
    return client.get_executor(pure=False), client.close  # type: ignore[no-untyped-call]


def shutdown_executor(ex: Executor, cancel: bool) -> None:
    try:
        ex.shutdown(wait=not cancel, cancel_futures=cancel)
    except TypeError:  # Dask's ClientExecutor has no cancel_futures
        ex.shutdown(wait=not cancel)


def cores() -> int:
    """Cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def make_executor(
    workers: int | None, scheduler: str | None
) -> tuple[Executor, Callable[[], None] | None, str]:
    """(executor, closer or None, description) for ``--workers`` / ``--scheduler``."""
    if scheduler:
        ex, close = dask_executor(scheduler)
        return ex, close, f"dask scheduler {scheduler}"
    workers = workers if workers is not None else cores()
    if workers < 0:
        raise ConfigError(f"--workers: expected an integer >= 0, got {workers}")
    if workers == 0:
        return InlineExecutor(), None, "in process"
    return process_pool(workers), None, f"process pool, {workers} worker(s)"
