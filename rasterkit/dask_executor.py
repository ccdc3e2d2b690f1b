"""Run shard tasks on a Dask cluster (``rasterkit convert --scheduler ...``).

:class:`DaskExecutor` is an :class:`~rasterkit.executors.Executor` that submits the
conversion's per-shard task as one Dask task per input shard; workers write their store
parts themselves, so the output must be reachable by every worker. Dask is optional:
``pip install 'rasterkit[dask]'``.

Specification: docs/scaling.md, "How the Dask executor works" (and "What survives what").
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import json
import os
import queue as queue_mod
import re
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from rasterkit.errors import RasterkitError
from rasterkit.executors import (
    STOP_GRACE_SECONDS,
    Executor,
    ProgressFn,
    StopRequest,
    TaskFn,
    TaskStopped,
    check_coordinator,
    ignore_stop_signals,
    task_guard,
)

__all__ = ["DaskExecutor", "DaskNotInstalledError", "SchedulerUnreachableError"]

#: Longest wait (s) for a progress event before checking for finished tasks again.
POLL_SECONDS = 0.1

_LOCAL_RE = re.compile(r"^local:(\d+)$")


class DaskNotInstalledError(RasterkitError, ImportError):
    """``dask.distributed`` is needed (``--scheduler``) but not installed."""


def _import_distributed() -> ModuleType:
    """The ``distributed`` module, or a :class:`DaskNotInstalledError` saying what to install."""
    try:
        import distributed
    except ImportError as exc:
        raise DaskNotInstalledError(
            "running on a Dask cluster needs dask.distributed, which is not installed: "
            "pip install 'rasterkit[dask]'"
        ) from exc
    return distributed


# ------------------------------------------------------------------ worker side


def _plain(value: Any) -> Any:
    """``value`` with numpy scalars made Python scalars (event messages go by msgpack)."""
    item = getattr(value, "item", None)
    return item() if callable(item) and not isinstance(value, (str, bytes)) else value


def _is_count(value: Any) -> bool:
    """Whether an event value is a count to add up (a number, not a flag)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class _TopicReporter:
    """The ``report`` callable of one task attempt on a worker.

    Sends each event to the client as a Dask event on ``topic`` and keeps the sums
    of its counts (and its other fields, e.g. ``part``), returned with the result.
    """

    def __init__(self, topic: str, index: int, attempt: str) -> None:
        self.topic = topic
        self.index = index
        self.attempt = attempt
        self.totals: Counter = Counter()
        self.labels: dict[str, Any] = {}

    def __call__(self, event: dict) -> None:
        event = {str(k): _plain(v) for k, v in event.items()}
        for k, v in event.items():
            if _is_count(v):
                self.totals[k] += v
            else:
                self.labels.setdefault(k, v)
        msg = {"index": self.index, "attempt": self.attempt, "event": event}
        with contextlib.suppress(ValueError):  # not on a worker (called directly): no relay
            from distributed import get_worker

            get_worker().log_event(self.topic, msg)
        check_coordinator()  # cancelled (the run stopped, or its client went away): stop


@dataclass
class _Attempt:
    """What one successful task attempt sends back: its outcome and its progress sums.

    ``failure`` is set (and ``result`` None) for a deterministic input error, which
    is returned rather than raised so that Dask does not retry it.
    """

    index: int
    attempt: str
    result: Any = None
    failure: BaseException | None = None
    totals: dict[str, float] = field(default_factory=dict)
    labels: dict[str, Any] = field(default_factory=dict)


class WorkerSetupError(RasterkitError):
    """The cluster's workers could not prepare for the run (e.g. rasterkit missing)."""


class SchedulerUnreachableError(RasterkitError):
    """The Dask scheduler of ``--scheduler`` / ``--scheduler-file`` cannot be reached."""


def _check_address(address: str) -> None:
    """Raise ``ValueError`` if ``address`` is not a Dask address (``tcp://HOST:PORT``,
    ``HOST:PORT``, another scheme Dask knows)."""
    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        scheme, location = parse_address(address)
        if scheme in ("tcp", "tls"):
            parse_host_port(location)
    except ValueError as exc:
        message = f"bad scheduler address {address!r}: {exc} (give tcp://HOST:PORT)"
        raise ValueError(message) from None


def _file_address(path: str) -> str:
    """The address in a scheduler file (``dask scheduler --scheduler-file PATH``)."""
    with open(path) as f:
        return str(json.load(f)["address"])


async def _identify_scheduler(address: str, timeout: float) -> None:
    """Connect to ``address`` and ask who answers (Dask's ``identity`` call, the
    handshake alone): raise unless a Dask scheduler does, within ``timeout`` seconds.
    (A bare connection, not a ``Client``: a client that fails half-way blocks the
    interpreter's exit for a minute.)"""
    from distributed.comm import connect

    not_dask = ValueError("what answers there is not a Dask scheduler")
    try:
        comm = await connect(address, timeout=timeout)
    except OSError:  # refused, unreachable, timed out: their own words
        raise
    except Exception as exc:  # the handshake read garbage (MemoryError included)
        raise not_dask from exc
    try:
        await comm.write({"op": "identity", "reply": True})
        reply = await asyncio.wait_for(comm.read(), timeout)
    finally:
        await comm.close()
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        raise not_dask


def _connect_timeout() -> float:
    """Dask's connect timeout in seconds (``distributed.comm.timeouts.connect``)."""
    import dask.config
    from dask.utils import parse_timedelta

    return float(parse_timedelta(dask.config.get("distributed.comm.timeouts.connect")))


def _prepare_worker(names: tuple[str, ...], ours: bool) -> None:
    """Import ``names`` on a worker (the executor's ``preload``). ``ours``: the worker
    process belongs to a ``local:N`` cluster of this run, so it ignores SIGINT and
    SIGTERM, as local worker processes do (a Ctrl-C to the process group must not kill
    it: the coordinator stops the run and closes the cluster)."""
    if ours:
        with contextlib.suppress(ValueError):  # not the process's main thread
            ignore_stop_signals()
    for name in names:
        importlib.import_module(name)


def _cancelled_check() -> Callable[[], bool]:
    """A check that says whether the Dask task running in this thread was cancelled: its
    run was stopped, or its client (the coordinator) went away, and the scheduler
    released it. Always False outside a Dask worker."""
    try:
        from distributed import get_worker

        worker = get_worker()
        key = worker.get_current_task()
    except (ImportError, ValueError):
        return lambda: False

    def cancelled() -> bool:
        try:
            ts = worker.state.tasks.get(key)
        except AttributeError:  # another version of distributed: cannot tell
            return False
        return ts is None or ts.state == "cancelled"

    return cancelled


#: On a worker: the runs whose coordinator asked them to stop (:func:`_stop_run`).
_STOPPED_RUNS: set[str] = set()


def _stop_run(run_id: str, stopped: bool = True) -> None:
    """On a worker: mark run ``run_id`` stopped (or forget it): its attempts that start
    end at once, running ones at their next report or before they commit."""
    if stopped:
        _STOPPED_RUNS.add(run_id)
    else:
        _STOPPED_RUNS.discard(run_id)


def _run_attempt(fn: TaskFn, task: Any, topic: str, index: int, run_id: str) -> _Attempt:
    """One attempt of ``fn(task, report)`` on a Dask worker (a module-level function,
    so that it pickles by reference). An attempt of a stopped run, or a cancelled one,
    stops at its next report or before it commits
    (:func:`~rasterkit.executors.check_coordinator`), at once if it had not started."""
    reporter = _TopicReporter(topic, index, uuid.uuid4().hex)
    out = _Attempt(index=index, attempt=reporter.attempt)
    cancelled = _cancelled_check()
    try:
        if run_id in _STOPPED_RUNS:
            raise TaskStopped
        with task_guard(lambda: run_id in _STOPPED_RUNS or cancelled()):
            out.result = fn(task, reporter)
    except RasterkitError as exc:
        out.failure = exc
    except TaskStopped as exc:  # nobody waits for this result any more
        out.failure = exc
    out.totals = dict(reporter.totals)
    out.labels = dict(reporter.labels)
    return out


def _running_attempts(run_id: str, dask_worker: Any = None) -> list[str]:
    """The keys of this run's tasks still executing on ``dask_worker`` (cancelled ones
    included: a thread cannot be stopped, the task ends at its next report)."""
    states = ("executing", "cancelled", "long-running")
    try:
        tasks = dask_worker.state.tasks.values()
    except AttributeError:  # another version of distributed: cannot tell
        return []
    return [
        str(ts.key) for ts in tasks if ts.state in states and str(ts.key).endswith(f"-{run_id}")
    ]


def _wait_for_cancelled(client: Any, run_id: str, urgent: bool) -> None:
    """Wait (up to :data:`~rasterkit.executors.STOP_GRACE_SECONDS`, not at all if
    ``urgent``) until the cancelled tasks of run ``run_id`` that were executing have
    ended, so that they remove what they wrote before the cluster goes away."""
    deadline = time.monotonic() + (0.0 if urgent else STOP_GRACE_SECONDS)
    while time.monotonic() < deadline:
        try:
            running = client.run(_running_attempts, run_id)
        except Exception:  # the cluster is going away: nothing more to wait for
            return
        if not any(running.values()):
            return
        time.sleep(POLL_SECONDS)


# ------------------------------------------------------------------ client side


class _ProgressRelay:
    """Forwards worker events to ``on_progress`` so that each task counts once.

    Counts are summed per attempt. When a task's events (or result) come from a new
    attempt, the counts of the earlier attempt are taken back; when a task finishes,
    its counts not yet forwarded are sent; events of a finished or superseded
    attempt that arrive late are dropped.
    """

    def __init__(self, on_progress: ProgressFn) -> None:
        self.on_progress = on_progress
        self.current: dict[int, str] = {}
        self.sums: dict[str, Counter] = {}
        self.labels: dict[str, dict[str, Any]] = {}
        self.closed: set[str] = set()

    def _switch(self, index: int, attempt: str) -> None:
        old = self.current.get(index)
        if old is not None and old != attempt:
            self.closed.add(old)
            sums = self.sums.pop(old, Counter())
            if any(sums.values()):
                back = {k: -v for k, v in sums.items() if v}
                self.on_progress({**self.labels.get(old, {}), **back, "retry": True})
        self.current[index] = attempt

    def event(self, msg: dict) -> None:
        """A worker event ``{"index", "attempt", "event"}`` (from the Dask topic)."""
        attempt = msg["attempt"]
        if attempt in self.closed:
            return
        self._switch(int(msg["index"]), attempt)
        event = dict(msg["event"])
        sums = self.sums.setdefault(attempt, Counter())
        for k, v in event.items():
            if _is_count(v):
                sums[k] += v
            else:
                self.labels.setdefault(attempt, {}).setdefault(k, v)
        self.on_progress(event)

    def finished(self, attempt: _Attempt) -> None:
        """The task attempt ``attempt`` returned: send its counts not yet forwarded."""
        self._switch(attempt.index, attempt.attempt)
        seen = self.sums.pop(attempt.attempt, Counter())
        rest = {k: v - seen.get(k, 0) for k, v in attempt.totals.items()}
        if any(rest.values()):
            self.on_progress({**attempt.labels, **rest})
        self.closed.add(attempt.attempt)


class DaskExecutor(Executor):
    """Runs shard tasks on a Dask cluster.

    Give exactly one of: ``scheduler``, the address of a running scheduler
    (``tcp://HOST:PORT``, any Dask address) or ``local:N``; ``scheduler_file``, the
    JSON file a scheduler wrote (``dask scheduler --scheduler-file PATH``); or
    ``local_workers=N``. ``local:N`` / ``local_workers`` start a
    ``distributed.LocalCluster`` of N single-threaded worker processes for the run
    and close it afterwards. ``retries``: how often Dask reruns a task that raised
    an unexpected exception. ``preload``: modules every worker present at the start
    of a run imports before the tasks are submitted (by default the conversion code
    and its compiled kernels; workers that join later import them with their first
    task). Raises :class:`DaskNotInstalledError` if Dask is not installed,
    ``ValueError`` on a bad address.
    """

    def __init__(
        self,
        scheduler: str | None = None,
        *,
        scheduler_file: str | os.PathLike[str] | None = None,
        local_workers: int | None = None,
        retries: int = 2,
        preload: tuple[str, ...] = ("rasterkit._preload",),
    ) -> None:
        _import_distributed()
        if scheduler is not None:
            scheduler = scheduler.strip()
            m = _LOCAL_RE.match(scheduler)
            if m:
                if local_workers is not None:
                    raise ValueError("give local:N or local_workers, not both")
                local_workers, scheduler = int(m.group(1)), None
            elif scheduler.startswith("local"):
                raise ValueError(f"bad scheduler {scheduler!r}: use local:N, e.g. local:4")
            elif not scheduler:
                raise ValueError("empty scheduler address")
            else:
                _check_address(scheduler)
        given = [x is not None for x in (scheduler, scheduler_file, local_workers)]
        if sum(given) != 1:
            raise ValueError(
                "give exactly one of a scheduler address (tcp://HOST:PORT or local:N), "
                "a scheduler file, or local_workers"
            )
        if local_workers is not None and local_workers < 1:
            raise ValueError("a local Dask cluster needs at least 1 worker")
        if retries < 0:
            raise ValueError("retries must be >= 0")
        self.scheduler = scheduler
        self.scheduler_file = os.fspath(scheduler_file) if scheduler_file is not None else None
        self.local_workers = local_workers
        self.retries = retries
        self.preload = tuple(preload)

    @property
    def remote(self) -> bool:
        """Whether workers may run on other machines (a scheduler we did not start)."""
        return self.local_workers is None

    def preflight(self, stop: StopRequest | None = None) -> None:
        """Check that the scheduler is there before the conversion touches its output:
        its scheduler file exists (waiting up to Dask's connect timeout for one that
        is starting) and it answers within that timeout. Raises
        :class:`SchedulerUnreachableError`; returns as soon as ``stop`` is set (Ctrl-C
        is not held up by a scheduler that does not answer). A local cluster is
        started by the run itself: nothing to check."""
        if self.local_workers is not None:
            return
        timeout = _connect_timeout()
        deadline = time.monotonic() + timeout
        if self.scheduler_file is not None:
            while not os.path.exists(self.scheduler_file):
                if stop is not None and stop.is_set():
                    return
                if time.monotonic() > deadline:
                    raise SchedulerUnreachableError(
                        f"the scheduler file {self.scheduler_file} does not exist (waited "
                        f"{timeout:g} s): start the scheduler with `dask scheduler "
                        f"--scheduler-file {self.scheduler_file}`, or give its address "
                        "with --scheduler"
                    )
                time.sleep(POLL_SECONDS)
        failure: list[BaseException] = []

        def connect() -> None:
            try:
                asyncio.run(_identify_scheduler(self._address(), timeout))
            except Exception as exc:
                failure.append(exc)

        probe = threading.Thread(target=connect, name="rasterkit-dask-preflight", daemon=True)
        probe.start()
        while probe.is_alive():
            if stop is not None and stop.is_set():
                return
            probe.join(POLL_SECONDS)
        if failure:
            where = self.scheduler or f"of the scheduler file {self.scheduler_file}"
            raise SchedulerUnreachableError(
                f"cannot reach the Dask scheduler {where}: {failure[0]} (is it running, "
                "and is the address its tcp://HOST:PORT?)"
            ) from failure[0]

    def _address(self) -> str:
        """The scheduler's address: given, or read from the scheduler file (retried
        briefly, as Dask does: a scheduler that is starting may not have flushed it)."""
        if self.scheduler is not None:
            return self.scheduler
        for _ in range(9):
            with contextlib.suppress(ValueError, KeyError):
                return _file_address(str(self.scheduler_file))
            time.sleep(POLL_SECONDS)
        return _file_address(str(self.scheduler_file))

    @contextlib.contextmanager
    def _client(self) -> Iterator[Any]:
        """A Dask client for one run (and the local cluster it started, if any)."""
        distributed = _import_distributed()
        with contextlib.ExitStack() as stack:
            if self.local_workers is not None:
                cluster = stack.enter_context(
                    distributed.LocalCluster(
                        n_workers=self.local_workers,
                        threads_per_worker=1,
                        processes=True,
                        # no dashboard, and its HTTP server on a free port
                        dashboard_address=None,
                        scheduler_kwargs={"dashboard_address": ":0"},
                    )
                )
                client = distributed.Client(cluster, set_as_default=False)
            elif self.scheduler_file is not None:
                client = distributed.Client(
                    scheduler_file=self.scheduler_file, set_as_default=False
                )
            else:
                client = distributed.Client(self.scheduler, set_as_default=False)
            stack.enter_context(client)
            yield client

    def run(
        self,
        fn: TaskFn,
        tasks: Iterable[Any],
        on_progress: ProgressFn,
        stop: StopRequest | None = None,
    ) -> Iterator[tuple[Any, Any]]:
        """Submit ``fn(task, report)`` per task; yield ``(task, outcome)`` as each ends.

        The outcome is the task's result, or the exception it raised (after Dask's
        retries), or ``KilledWorker`` if its workers kept dying. Once ``stop`` is set
        the remaining tasks are cancelled and the run ends; a cancelled task that is
        running stops at its next report and does not commit.
        """
        tasks = list(tasks)
        if not tasks:
            return
        distributed = _import_distributed()
        run_id = uuid.uuid4().hex[:8]
        topic = f"rasterkit-progress-{run_id}"
        inbox: queue_mod.SimpleQueue = queue_mod.SimpleQueue()
        relay = _ProgressRelay(on_progress)

        def drain(timeout: float | None = None) -> None:
            try:
                _, msg = inbox.get(timeout=timeout) if timeout else inbox.get_nowait()
                relay.event(msg)
                while True:
                    _, msg = inbox.get_nowait()
                    relay.event(msg)
            except queue_mod.Empty:
                return

        with self._client() as client:
            if self.preload or not self.remote:
                try:
                    client.run(_prepare_worker, self.preload, not self.remote)
                except Exception as exc:
                    raise WorkerSetupError(
                        f"Dask workers could not import {', '.join(self.preload)}: {exc} "
                        "(every worker needs rasterkit installed, the same version as here)"
                    ) from exc
            client.subscribe_topic(topic, inbox.put)
            futures: dict[Any, Any] = {}
            try:
                for i, task in enumerate(tasks):
                    name = getattr(task, "part", i)
                    fut = client.submit(
                        _run_attempt,
                        fn,
                        task,
                        topic,
                        i,
                        run_id,
                        key=f"rasterkit-shard-{name}-{run_id}",
                        pure=False,
                        retries=self.retries,
                    )
                    futures[fut.key] = (fut, task)
                done = distributed.as_completed([f for f, _ in futures.values()], loop=client.loop)
                stop_since: float | None = None
                while not done.is_empty():
                    if stop is not None and stop.is_set() and stop_since is None:
                        stop_since = time.monotonic()
                        with contextlib.suppress(Exception):  # the cluster is going away
                            client.run(_stop_run, run_id)
                    if stop_since is not None and (
                        stop.urgent or time.monotonic() - stop_since > STOP_GRACE_SECONDS
                    ):
                        return  # the remaining futures are cancelled below
                    drain(POLL_SECONDS)
                    if not done.has_ready():
                        continue
                    for fut in done.next_batch(block=False):
                        _, task = futures.pop(fut.key)
                        drain()
                        outcome = self._outcome(fut, relay)
                        if not isinstance(outcome, TaskStopped):  # stopped: wrote nothing
                            yield task, outcome
            finally:
                if futures:
                    client.cancel([f for f, _ in futures.values()])
                    _wait_for_cancelled(client, run_id, urgent=stop is not None and stop.urgent)
                with contextlib.suppress(Exception):
                    client.unsubscribe_topic(topic)
                if stop is not None and stop.is_set():
                    with contextlib.suppress(Exception):
                        client.run(_stop_run, run_id, False)

    @staticmethod
    def _outcome(fut: Any, relay: _ProgressRelay) -> Any:
        """The result of a finished future, or the exception that ended it."""
        if fut.status == "finished":
            try:
                attempt: _Attempt = fut.result()
            except Exception as exc:  # e.g. the result cannot be unpickled here
                return exc
            relay.finished(attempt)
            return attempt.failure if attempt.failure is not None else attempt.result
        if fut.status == "error":
            return fut.exception()
        return RuntimeError(f"Dask task {fut.key} ended as {fut.status!r}")
