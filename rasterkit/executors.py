"""Where shard tasks run: the executor seam of the conversion.

:class:`Executor` is the interface (``fn(task, report)`` over tasks, ``(task, outcome)``
pairs in completion order); the local executors live here, the Dask one in
:mod:`rasterkit.dask_executor`. :class:`StopRequest`, :func:`stop_on_signals`,
:class:`TaskStopped` and :func:`check_coordinator` stop a run early.

Specification: docs/scaling.md, "The executor interface".
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import multiprocessing.forkserver as mp_forkserver
import multiprocessing.resource_tracker as mp_resource_tracker
import os
import signal
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

TaskFn = Callable[[Any, Callable[[dict], None]], Any]
ProgressFn = Callable[[dict], None]

#: Seconds a stopped run gives its running tasks to reach their next report (and so
#: remove what they wrote) before their processes are killed.
STOP_GRACE_SECONDS = 30.0
#: Longest wait (s) for a worker message before the coordinator looks at its stop
#: request again.
POLL_SECONDS = 0.2
#: Workers that die before their first task, in a row, before the run gives up.
MAX_STARTUP_DEATHS = 3

_STOP = "stop"  # coordinator -> a busy worker: stop at the next report
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_FORKSERVER_ENV = "RASTERKIT_FORKSERVER_PARENT"
#: The signals that stop a run cleanly: Ctrl-C, and what ``kill`` and schedulers
#: (Slurm, Kubernetes, torchrun) send.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TaskStopped(BaseException):
    """Raised inside a task that must end now without committing: its run was asked to
    stop. A ``BaseException`` (like ``KeyboardInterrupt``), so that a task's ``except
    Exception`` does not swallow it."""


class CoordinatorGone(TaskStopped):
    """Raised inside a task whose coordinator is gone: nobody would record its part."""


class WorkerDied(RuntimeError):
    """A local worker process ended while it ran a task (killed, out of memory, crashed)."""


class StopRequest:
    """Asks a running conversion to stop early; set by :func:`stop_on_signals` or a caller.

    ``requests`` counts the requests (a second one is :attr:`urgent`); ``signum`` is the
    signal of the first one, if a signal made it.
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        self.requests = 0
        self.signum: int | None = None

    def set(self, signum: int | None = None) -> None:
        """Ask the run to stop (again: at once)."""
        self.requests += 1
        if self.signum is None:
            self.signum = signum
        self._event.set()

    def is_set(self) -> bool:
        """Whether a stop was requested."""
        return self._event.is_set()

    @property
    def urgent(self) -> bool:
        """Whether running tasks should be ended at once rather than at their next report."""
        return self.requests >= 2


@contextlib.contextmanager
def stop_on_signals(stop: StopRequest | None = None) -> Iterator[StopRequest]:
    """While active, SIGINT (Ctrl-C) and SIGTERM set ``stop`` (a new one by default)
    instead of raising ``KeyboardInterrupt`` or ending the process, so that the conversion
    stops at a point of its choosing and nothing is left half-written. The previous
    handlers come back on exit.

    Signal handlers belong to the main thread; in any other thread ``stop`` is yielded
    and the signals keep their handlers.
    """
    stop = stop if stop is not None else StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: Any) -> None:
        stop.set(signum)

    previous = {signum: signal.signal(signum, handler) for signum in STOP_SIGNALS}
    try:
        yield stop
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old if old is not None else signal.SIG_DFL)


class Executor(ABC):
    """Runs shard tasks and reports their outcomes as they finish."""

    def preflight(self, stop: StopRequest | None = None) -> None:  # noqa: B027 (optional)
        """Check that tasks can run here at all (e.g. a cluster is reachable), before a
        conversion locks or writes its output; raise a
        :class:`~rasterkit.errors.RasterkitError` saying why not. Returns early once
        ``stop`` is set. Local executors have nothing to check."""

    @abstractmethod
    def run(
        self,
        fn: TaskFn,
        tasks: Iterable[Any],
        on_progress: ProgressFn,
        stop: StopRequest | None = None,
    ) -> Iterator[tuple[Any, Any]]:
        """Yield ``(task, result_or_exception)`` for every task, as each finishes; once
        ``stop`` is set, start no task and stop the running ones (see the module)."""


class _StopCheckingReport:
    """The ``report`` of a task run in this process: forwards the event, then raises
    :class:`TaskStopped` if the run was asked to stop."""

    def __init__(self, on_progress: ProgressFn, stop: StopRequest) -> None:
        self.on_progress = on_progress
        self.stop = stop

    def __call__(self, event: dict) -> None:
        self.on_progress(event)
        if self.stop.is_set():
            raise TaskStopped


class SerialExecutor(Executor):
    """Runs every task in this process, one after the other (``--workers 1``)."""

    def run(
        self,
        fn: TaskFn,
        tasks: Iterable[Any],
        on_progress: ProgressFn,
        stop: StopRequest | None = None,
    ) -> Iterator[tuple[Any, Any]]:
        report = on_progress if stop is None else _StopCheckingReport(on_progress, stop)
        for task in tasks:
            if stop is not None and stop.is_set():
                return
            try:
                outcome = fn(task, report)
            except TaskStopped:
                return
            except Exception as exc:
                outcome = exc
            yield task, outcome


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


# ------------------------------------------------------------------- worker side

#: In a local worker process: the read end of its lifeline (None elsewhere).
_lifeline: Any = None
#: Per thread: a check that says whether the task running in it was given up by its
#: coordinator (set by executors whose workers run tasks in threads, e.g. Dask).
_task_guard = threading.local()


def set_parent_death_signal(signum: int = signal.SIGKILL) -> bool:
    """Have the Linux kernel send ``signum`` to this process when its parent exits
    (``prctl(PR_SET_PDEATHSIG)``). False where that is not available.

    The "parent" is the thread that forked this process: it must live as long as the
    parent process does.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


@contextlib.contextmanager
def task_guard(given_up: Callable[[], bool]) -> Iterator[None]:
    """While active in this thread, :func:`coordinator_gone` is also true when
    ``given_up()`` is (e.g. a Dask task cancelled because its client went away)."""
    previous = getattr(_task_guard, "check", None)
    _task_guard.check = given_up
    try:
        yield
    finally:
        _task_guard.check = previous


def coordinator_gone() -> bool:
    """Whether the coordinator of the task running here is gone: the lifeline of a local
    worker process reached EOF, or the task's guard (:func:`task_guard`) says so.
    False where neither applies (e.g. in the coordinator itself)."""
    check = getattr(_task_guard, "check", None)
    if check is not None and check():
        return True
    lifeline = _lifeline
    if lifeline is None:
        return False
    try:
        return bool(lifeline.poll(0))  # nobody writes to it: readable only at EOF
    except (OSError, ValueError):
        return True


def check_coordinator() -> None:
    """Raise :class:`CoordinatorGone` if :func:`coordinator_gone`: a task calls this right
    before it commits its output."""
    if coordinator_gone():
        raise CoordinatorGone("the coordinator of this task is gone; its output is not committed")


def _watch_lifeline(lifeline: Any) -> None:
    """Exit this worker process as soon as its coordinator is gone (the lifeline's EOF)."""
    with contextlib.suppress(OSError, ValueError, EOFError):
        lifeline.poll(None)
    os._exit(1)


def _hold_lifeline(lifeline: Any) -> None:
    """Tie this worker process's life to its coordinator's (see the module)."""
    global _lifeline
    _lifeline = lifeline
    set_parent_death_signal(signal.SIGKILL)  # the forkserver, which exits with the coordinator
    if coordinator_gone():  # it died before this process could notice
        os._exit(1)
    threading.Thread(
        target=_watch_lifeline, args=(lifeline,), name="rasterkit-lifeline", daemon=True
    ).start()


class _PipeReporter:
    """The ``report`` of a task in a worker process: sends the event to the coordinator,
    then raises :class:`TaskStopped` if the coordinator asked this task to stop."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.shutdown = False  # the coordinator also said: no more tasks

    def __call__(self, event: dict) -> None:
        self.conn.send(("progress", event))
        if self.conn.poll(0):  # only a stop or a shutdown comes while a task runs
            self.shutdown = self.conn.recv() is None
            raise TaskStopped
        check_coordinator()


def _run_in_worker(fn: TaskFn, task: Any, reporter: _PipeReporter) -> tuple[str, Any]:
    """``fn(task, reporter)`` as the message that tells the coordinator how it ended."""
    try:
        return "done", fn(task, reporter)
    except TaskStopped:
        return "stopped", None
    except BaseException as exc:
        return "error", exc


def ignore_stop_signals() -> None:
    """Ignore :data:`STOP_SIGNALS` in this process (a worker): its coordinator decides
    when it stops. Only from the main thread (``ValueError`` elsewhere)."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


def _worker_main(conn: Any, lifeline: Any) -> None:
    """A local worker process: run the tasks the coordinator sends until it says stop."""
    ignore_stop_signals()
    _hold_lifeline(lifeline)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        if message == _STOP:  # for a task that had ended already
            continue
        fn, task = message
        reporter = _PipeReporter(conn)
        reply = _run_in_worker(fn, task, reporter)
        try:
            conn.send(reply)
        except (OSError, ValueError):
            return
        except Exception as exc:  # the result or exception does not pickle
            conn.send(("error", RuntimeError(f"{reply[1]!r} cannot be sent back: {exc}")))
        if reporter.shutdown:
            return


# -------------------------------------------------------------- coordinator side


def _forkserver_lifeline() -> None:
    """In the forkserver started by :func:`_start_forkserver` (which imports this module
    first): ignore the stop signals, and die with the coordinator if asked, even while
    preloading.

    The server starts with them blocked (see :func:`_start_forkserver`): they are
    ignored here before they are unblocked, so a Ctrl-C that came meanwhile is dropped,
    and the workers the server forks ignore them from their first instruction."""
    parent, _, die = os.environ.get(_FORKSERVER_ENV, "").partition(":")
    if not parent or parent != str(os.getppid()):
        return
    del os.environ[_FORKSERVER_ENV]
    ignore_stop_signals()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    if die == "1" and set_parent_death_signal(signal.SIGKILL) and os.getppid() != int(parent):
        os._exit(1)


_forkserver_lifeline()


def _start_forkserver(preload: list[str]) -> Any:
    """The forkserver context, its server started (unless running already) such that it
    and every worker it forks ignore the stop signals and, when started from the main
    thread, die with this process (the death signal follows the thread that spawned the
    server).

    The stop signals are blocked in this thread while the server is spawned: the server
    inherits them blocked across exec, so a Ctrl-C in its first tenth of a second (before
    :func:`_forkserver_lifeline` ignores it) cannot print its traceback; here a signal
    meanwhile stays pending and reaches this process's handler once unblocked. (The
    resource tracker is started first: its own start unblocks SIGINT and SIGTERM.) The server learns
    this process's id by an environment variable, set only meanwhile;
    :func:`_forkserver_lifeline` acts on it.
    """
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, *preload])
    main = threading.current_thread() is threading.main_thread()
    mp_resource_tracker.ensure_running()
    os.environ[_FORKSERVER_ENV] = f"{os.getpid()}:{int(main)}"
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        mp_forkserver.ensure_running()
    finally:
        os.environ.pop(_FORKSERVER_ENV, None)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, set(STOP_SIGNALS) - blocked)
    return ctx


def _send(conn: Any, message: Any) -> bool:
    """Send ``message``; False if the worker is gone."""
    try:
        conn.send(message)
        return True
    except (OSError, ValueError):
        return False


def _how_it_ended(process: Any) -> str:
    code = process.exitcode
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            name = signal.Signals(-code).name
            return f"was killed by {name}" + (" (out of memory?)" if name == "SIGKILL" else "")
    return f"exited with code {code}"


_IDLE = object()


@dataclass(eq=False)
class _Worker:
    """A worker process, its end of their pipe, and the task it runs (or ``_IDLE``)."""

    process: Any
    conn: Any
    task: Any = _IDLE
    stopping: bool = False

    @property
    def busy(self) -> bool:
        return self.task is not _IDLE

    def release(self) -> Any:
        task, self.task, self.stopping = self.task, _IDLE, False
        return task


class _Pool:
    """The worker processes of one :meth:`ProcessExecutor.run`, and their lifeline."""

    def __init__(self, ctx: Any, fn: TaskFn) -> None:
        self._ctx = ctx
        self._fn = fn
        self._lifeline_r, self._lifeline_w = ctx.Pipe(duplex=False)
        self.workers: list[_Worker] = []
        self._started = 0

    def start(self) -> None:
        """Start one more worker process."""
        conn, child = self._ctx.Pipe()
        self._started += 1
        process = self._ctx.Process(
            target=_worker_main,
            args=(child, self._lifeline_r),
            name=f"rasterkit-worker-{self._started}",
            daemon=True,
        )
        try:
            process.start()
        finally:
            child.close()
        self.workers.append(_Worker(process, conn))

    def assign(self, worker: _Worker, task: Any) -> bool:
        """Send ``task`` to the idle ``worker``; False if the worker is gone."""
        if not _send(worker.conn, (self._fn, task)):
            return False
        worker.task = task
        return True

    def request_stop(self) -> None:
        """Ask every busy worker to stop its task at its next report."""
        for worker in self.workers:
            if worker.busy and not worker.stopping:
                worker.stopping = _send(worker.conn, _STOP)

    def kill_busy(self) -> None:
        """End the busy workers at once (what their tasks wrote stays, uncommitted)."""
        for worker in self.workers:
            if worker.busy:
                worker.process.kill()

    def wait(self, timeout: float) -> list[tuple[str, Any, Any]]:
        """Wait up to ``timeout`` s for the workers; their messages as ``(kind, task,
        payload)``: ``progress`` (an event), ``done`` (a result), ``error`` (an
        exception), ``stopped``, ``died`` (a :class:`WorkerDied`; task ``_IDLE`` if the
        worker had none)."""
        handles = {w.conn: w for w in self.workers}
        handles.update({w.process.sentinel: w for w in self.workers})
        out: list[tuple[str, Any, Any]] = []
        ended: list[_Worker] = []
        for handle in mp_connection.wait(list(handles), timeout):
            worker = handles[handle]
            if worker in ended:
                continue
            try:
                while worker.conn.poll():
                    kind, payload = worker.conn.recv()
                    task = worker.task if kind == "progress" else worker.release()
                    out.append((kind, task, payload))
            except (EOFError, OSError):
                ended.append(worker)
                continue
            if handle is worker.process.sentinel:
                ended.append(worker)
        for worker in ended:
            out.append(("died", worker.task, self._bury(worker)))
        return out

    def _bury(self, worker: _Worker) -> WorkerDied:
        """Forget an ended worker; the error its task ends with."""
        self.workers.remove(worker)
        worker.process.join(5)
        if worker.process.exitcode is None:
            worker.process.kill()
            worker.process.join()
        worker.conn.close()
        return WorkerDied(
            f"worker process {worker.process.pid} {_how_it_ended(worker.process)} while "
            "running this task"
        )

    def close(self, grace: float) -> None:
        """Stop every worker: busy ones at their next report, within ``grace`` seconds,
        or killed; then close the lifeline."""
        for worker in self.workers:
            if worker.busy and not worker.stopping:
                _send(worker.conn, _STOP)
            _send(worker.conn, None)
        deadline = time.monotonic() + grace
        for worker in self.workers:
            worker.process.join(max(0.0, deadline - time.monotonic()))
            if worker.process.exitcode is None:
                worker.process.kill()
                worker.process.join()
            worker.conn.close()
        self.workers.clear()
        self._lifeline_w.close()
        self._lifeline_r.close()


class ProcessExecutor(Executor):
    """Runs tasks on ``workers`` local processes.

    Workers fork from a forkserver (no forked zarr threads) that first imports the
    ``preload`` modules; by default the conversion code and its compiled kernels,
    so workers start ready to run. A worker that dies fails its task with
    :class:`WorkerDied` and is replaced. See the module for stopping and lifetimes.
    """

    def __init__(self, workers: int, preload: tuple[str, ...] = ("rasterkit._preload",)) -> None:
        if workers < 1:
            raise ValueError("workers must be >= 1")
        self.workers = workers
        self.preload = preload

    def run(
        self,
        fn: TaskFn,
        tasks: Iterable[Any],
        on_progress: ProgressFn,
        stop: StopRequest | None = None,
    ) -> Iterator[tuple[Any, Any]]:
        pending = deque(tasks)
        if not pending:
            return
        stop = stop if stop is not None else StopRequest()
        single_thread_environment()  # inherited by the forkserver and its workers
        pool = _Pool(_start_forkserver(list(self.preload)), fn)
        size = min(self.workers, len(pending))
        try:
            for _ in range(size):
                if stop.is_set():
                    break
                pool.start()
            yield from self._drive(pool, size, pending, on_progress, stop)
        finally:
            pool.close(grace=0.0 if stop.urgent else STOP_GRACE_SECONDS)

    @staticmethod
    def _drive(
        pool: _Pool, size: int, pending: deque, on_progress: ProgressFn, stop: StopRequest
    ) -> Iterator[tuple[Any, Any]]:
        """Hand out tasks, forward progress, yield outcomes; replace dead workers."""
        stop_since: float | None = None
        startup_deaths = 0
        while True:
            if stop.is_set():
                if stop_since is None:
                    pool.request_stop()
                    stop_since = time.monotonic()
                if stop.urgent or time.monotonic() - stop_since > STOP_GRACE_SECONDS:
                    pool.kill_busy()
            else:
                for worker in pool.workers:
                    if pending and not worker.busy and pool.assign(worker, pending[0]):
                        pending.popleft()
            if not any(w.busy for w in pool.workers) and (stop.is_set() or not pending):
                return
            for kind, task, payload in pool.wait(POLL_SECONDS):
                if kind == "progress":
                    on_progress(payload)
                elif kind in ("done", "error"):
                    startup_deaths = 0
                    yield task, payload
                elif kind == "died" and not stop.is_set():
                    if task is not _IDLE:
                        yield task, payload
                    else:
                        startup_deaths += 1
            if stop.is_set() or not pending:
                continue
            if startup_deaths >= MAX_STARTUP_DEATHS:
                while pending:
                    yield pending.popleft(), WorkerDied("worker processes die at start-up")
                continue
            while len(pool.workers) < size and sum(not w.busy for w in pool.workers) < len(pending):
                pool.start()  # replace the workers that died


def local_executor(workers: int) -> Executor:
    """The default executor for ``workers`` local processes."""
    return SerialExecutor() if workers <= 1 else ProcessExecutor(workers)
