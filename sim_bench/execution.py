"""Where simulation tasks run: in this process, in a spawned process pool, or on Dask.

Batches run in spawned processes (each with one BLAS thread) or on a Dask
cluster; results come back to this process, which alone writes files.

A run that stops on an exception (Ctrl-C, or SIGTERM turned into the same
``KeyboardInterrupt`` by :func:`sim_bench.interrupts.sigterm_as_interrupt`)
terminates its workers rather than waiting for their tasks, and a worker
whose parent has died (``kill -9``) exits by itself
(:func:`exit_with_parent`): no run leaves processes behind.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Final, Protocol, TypeVar

from pydantic import BaseModel, ConfigDict, Field

from sim_bench.planning import DatasetError

T = TypeVar("T")

# Variables read by OpenBLAS, MKL and OpenMP when they load: a worker that
# starts with them set uses one thread, so N workers use N cores, not N^2.
BLAS_THREAD_VARS: Final = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


# How often a worker checks that its parent is alive, s.
PARENT_POLL_S: Final = 0.5
# How long terminated workers may take to exit before they are killed, s.
TERMINATE_WAIT_S: Final = 5.0


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class ExecutionConfig(BaseModel):
    """Where tasks run.

    Attributes
    ----------
    workers
        Local worker processes (spawned, one BLAS thread each).
    scheduler
        Address of a Dask distributed scheduler (``tcp://host:port``); when
        set, tasks run on that cluster and ``workers`` is ignored.
    in_process
        Run tasks one after the other in this process (tests, debugging).
    connect_timeout_s
        How long to try to reach the scheduler, s.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    workers: int = Field(default_factory=usable_cores, ge=1)
    scheduler: str | None = None
    in_process: bool = False
    connect_timeout_s: float = Field(default=10.0, gt=0)


@contextmanager
def single_thread_blas_env() -> Iterator[None]:
    """Set the BLAS thread variables to 1 while child processes are spawned.

    Spawned children inherit the environment, and BLAS reads it when numpy
    is first imported there, before any initializer could run.
    """
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARS}
    os.environ.update(dict.fromkeys(BLAS_THREAD_VARS, "1"))
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def exit_with_parent(parent_pid: int) -> None:
    """Exit this (worker) process as soon as the process ``parent_pid`` is no longer its parent.

    The pool's initializer: a parent killed by SIGKILL cannot stop its
    workers, which would otherwise wait for tasks forever. A daemon thread
    polls ``os.getppid()`` every ``PARENT_POLL_S`` s; the orphan is adopted
    by another process, and then exits (code 1) without cleanup, as the
    parent would have terminated it.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _terminate_pool(pool: Any) -> None:
    """Stop a ``ProcessPoolExecutor`` now: cancel its queue, terminate and reap its workers.

    ``shutdown(wait=True)`` would wait for the tasks that are running, which
    can take minutes, and a worker that missed the signal (SIGTERM reaches
    only the parent) would run them to the end.
    """
    # Python 3.14 has pool.terminate_workers(); before it the processes are only
    # reachable through this attribute (pid -> multiprocessing.Process)
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    deadline = time.monotonic() + TERMINATE_WAIT_S
    for proc in processes:
        proc.join(max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()
            proc.join(1.0)


def _call(task: Callable[[], T]) -> T:
    return task()


class Executor:
    """Runs picklable zero-argument tasks and yields ``(key, result)`` as they finish.

    Open it (``with Executor(cfg) as ex``) before touching the output
    directory: connecting to a Dask scheduler can fail, and then nothing
    should have been written.
    """

    def __init__(self, config: ExecutionConfig) -> None:
        self.config = config
        self._client: Any = None
        self._pool: Any = None

    def __enter__(self) -> Executor:
        if self.config.scheduler is not None:
            self._client = _dask_client(self.config.scheduler, self.config.connect_timeout_s)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            if exc_type is None:
                pool.shutdown(wait=True, cancel_futures=True)
            else:
                # interrupted or failed: the running tasks' results would be lost anyway
                _terminate_pool(pool)
        if self._client is not None:
            self._client.close()
            self._client = None

    def run(self, tasks: Sequence[tuple[int, Callable[[], T]]]) -> Iterator[tuple[int, T]]:
        """Run ``tasks``; results are yielded in completion order."""
        if not tasks:
            return
        if self._client is not None:
            yield from self._run_dask(tasks)
        elif self.config.in_process:
            for key, task in tasks:
                yield key, task()
        else:
            yield from self._run_pool(tasks)

    def _run_pool(self, tasks: Sequence[tuple[int, Callable[[], T]]]) -> Iterator[tuple[int, T]]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with single_thread_blas_env():
            if self._pool is None:
                # 'spawn': a fresh interpreter per worker, safe with threads and
                # BLAS state in this process (fork is not). The pool lives as
                # long as the Executor, so workers stay warm between runs.
                ctx = multiprocessing.get_context("spawn")
                self._pool = ProcessPoolExecutor(
                    max_workers=self.config.workers,
                    mp_context=ctx,
                    initializer=exit_with_parent,
                    initargs=(os.getpid(),),
                )
            # With 'spawn' the pool starts all its workers at the first submit.
            futures = {self._pool.submit(_call, task): key for key, task in tasks}
        try:
            for fut in as_completed(futures):
                yield futures.pop(fut), fut.result()
        finally:
            for fut in futures:
                fut.cancel()

    def _run_dask(self, tasks: Sequence[tuple[int, Callable[[], T]]]) -> Iterator[tuple[int, T]]:
        from distributed import as_completed

        futures = {self._client.submit(_call, task, pure=False): key for key, task in tasks}
        try:
            for fut in as_completed(list(futures)):
                result = fut.result()
                key = futures.pop(fut)
                fut.release()
                yield key, result
        finally:
            for fut in futures:
                fut.cancel()


def _dask_client(address: str, timeout_s: float) -> Any:
    """Connect to the Dask scheduler at ``address`` (optional extra ``cluster``)."""
    try:
        from distributed import Client
    except ImportError:
        raise DatasetError(
            "--scheduler needs Dask distributed: pip install 'focusloop[cluster]'"
        ) from None
    try:
        return Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise DatasetError(f"--scheduler {address}: cannot connect ({exc})") from None


def execution_config(*, workers: int | None, scheduler: str | None) -> ExecutionConfig:
    """Where to run, from ``--workers`` (default: all cores) and ``--scheduler``."""
    if workers is not None and workers < 1:
        raise DatasetError(f"--workers must be >= 1, got {workers}")
    if workers is None:
        return ExecutionConfig(scheduler=scheduler)
    return ExecutionConfig(workers=workers, scheduler=scheduler)


class ProgressBar(Protocol):
    """What the writers use of a tqdm bar: a context manager that counts."""

    def update(self, n: float = 1) -> object:
        """Count ``n`` more done."""
        ...

    def __enter__(self) -> ProgressBar: ...

    def __exit__(self, *exc_info: object) -> object: ...


def progress_bar(total: int, initial: int, desc: str, unit: str, enabled: bool) -> ProgressBar:
    """A tqdm bar on stderr (so stdout stays clean for JSON output)."""
    from tqdm import tqdm

    return tqdm(
        total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr, disable=not enabled
    )
