"""Where shard tasks run: the executor seam of the conversion.

An executor runs a picklable, module-level function ``fn(task, report)`` over
tasks and yields ``(task, outcome)`` pairs as tasks finish, in completion order;
``outcome`` is the function's result or the exception it raised. ``report`` is a
callable the function may call with small progress dicts; the executor forwards
them to ``on_progress`` in the calling process. The conversion never depends on
where tasks run, so a cluster executor (Dask) slots in beside the local ones.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

TaskFn = Callable[[Any, Callable[[dict], None]], Any]
ProgressFn = Callable[[dict], None]


class Executor(ABC):
    """Runs shard tasks and reports their outcomes as they finish."""

    @abstractmethod
    def run(
        self, fn: TaskFn, tasks: Iterable[Any], on_progress: ProgressFn
    ) -> Iterator[tuple[Any, Any]]:
        """Yield ``(task, result_or_exception)`` for every task, as each finishes."""


class SerialExecutor(Executor):
    """Runs every task in this process, one after the other (``--workers 1``)."""

    def run(
        self, fn: TaskFn, tasks: Iterable[Any], on_progress: ProgressFn
    ) -> Iterator[tuple[Any, Any]]:
        for task in tasks:
            try:
                outcome = fn(task, on_progress)
            except Exception as exc:
                outcome = exc
            yield task, outcome


class _QueueReporter:
    """A picklable ``report`` callable that forwards progress through a queue."""

    def __init__(self, q: Any) -> None:
        self.q = q

    def __call__(self, event: dict) -> None:
        self.q.put(event)


#: Each worker is one core: keep numerical libraries from starting thread pools that
#: busy-wait on the other cores (OpenBLAS does, for the tiny matrix products here).
SINGLE_THREAD_ENV = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


def single_thread_environment() -> None:
    """Default the thread-pool variables of numerical libraries to 1 (user values win).

    Must run before numpy is imported in the process that should honour it; worker
    processes started afterwards inherit it.
    """
    for key, value in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(key, value)


def _call(fn: TaskFn, task: Any, q: Any) -> Any:
    return fn(task, _QueueReporter(q))


class ProcessExecutor(Executor):
    """Runs tasks on ``workers`` local processes.

    Workers fork from a forkserver (no forked zarr threads) that first imports the
    ``preload`` modules; by default the conversion code and its compiled kernels,
    so workers start ready to run.
    """

    def __init__(self, workers: int, preload: tuple[str, ...] = ("rasterkit._preload",)) -> None:
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = workers
        self.preload = preload

    def run(
        self, fn: TaskFn, tasks: Iterable[Any], on_progress: ProgressFn
    ) -> Iterator[tuple[Any, Any]]:
        tasks = list(tasks)
        if not tasks:
            return
        single_thread_environment()  # inherited by the forkserver and its workers
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(self.preload))
        with ctx.Manager() as manager:
            q = manager.Queue()
            pool = ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)), mp_context=ctx)
            try:
                pending: dict[Future, Any] = {pool.submit(_call, fn, t, q): t for t in tasks}
                while pending:
                    done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    _drain(q, on_progress)
                    for fut in done:
                        task = pending.pop(fut)
                        exc = fut.exception()
                        yield task, (exc if exc is not None else fut.result())
                _drain(q, on_progress)
            finally:
                pool.shutdown(wait=True, cancel_futures=True)


def _drain(q: Any, on_progress: ProgressFn) -> None:
    while True:
        try:
            event = q.get_nowait()
        except (queue_mod.Empty, EOFError, OSError):
            return
        on_progress(event)


def local_executor(workers: int) -> Executor:
    """The default executor for ``workers`` local processes."""
    return SerialExecutor() if workers <= 1 else ProcessExecutor(workers)
