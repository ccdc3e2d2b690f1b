"""Conversion orchestration: WOMD shards -> one rasterkit store.

:func:`convert` is the coordinator (creates or resumes the store, runs the shards on an
:mod:`executor <rasterkit.executors>`, records each committed part with its provenance);
:func:`convert_shard` is one unit of work: one input shard into one store part,
committed atomically at the end. Options: :class:`ConvertOptions`.

Specification: docs/user-guide.md, "Interruptions and resume" and "Bad input"
(tf.Example or Scenario input: "tf.Example or Scenario shards").
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import resource
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import fsspec
import numpy as np

from rasterkit.errors import CorruptRecordError, RasterkitError, RecordError
from rasterkit.executors import (
    Executor,
    StopRequest,
    check_coordinator,
    local_executor,
    stop_on_signals,
)
from rasterkit.presets import RasterSpec
from rasterkit.rasterize import Rasterizer
from rasterkit.reading import ConvertOptions, read_scene
from rasterkit.samples import scene_arrays, scene_samples
from rasterkit.store import (
    PartWriter,
    StoreWriter,
    create_store,
)
from rasterkit.store import part_name as make_part_name
from rasterkit.store.format import committed_parts
from rasterkit.store.location import Location
from rasterkit.store.lock import StoreLock
from rasterkit.womd import iter_records, resolve_inputs
from rasterkit.womd.formats import ShardFormat

log = logging.getLogger("rasterkit.convert")

#: How often (records) a shard task reports progress.
PROGRESS_EVERY = 8


@dataclass(frozen=True)
class ShardTask:
    """One unit of work: convert ``source`` into part ``part`` of the store at ``store_url``.

    Holds only plain data (the spec as a dict, the other options as
    :meth:`ConvertOptions.store_options` gives them), so it can travel to any worker.
    """

    source: str
    source_index: int
    part: str
    store_url: str
    spec: dict
    options: dict

    def convert_options(self) -> ConvertOptions:
        """The conversion's options, rebuilt from the plain data."""
        return ConvertOptions(spec=RasterSpec.from_dict(self.spec), **self.options)


@dataclass
class ShardResult:
    """What one shard task did: counts, skip reasons, stage timings, memory."""

    source: str
    part: str
    records: int = 0
    scenes: int = 0
    samples: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    bytes_written: int = 0
    source_bytes: int | None = None
    peak_rss_mb: float = 0.0
    #: The shard's record format, where it is recorded (:meth:`ShardFormat.provenance`).
    input: dict[str, str] = field(default_factory=dict)
    #: Known defects repaired (:mod:`rasterkit.repair`), one entry per record and kind.
    repairs: list[dict[str, Any]] = field(default_factory=list)

    def source_info(self) -> dict[str, Any]:
        """The provenance recorded for this shard in the store's attributes (with
        ``repairs`` where a defect was repaired)."""
        info = {
            "path": self.source,
            "size": self.source_bytes,
            "records": self.records,
            "samples": self.samples,
            "skipped": self.skipped,
            **self.input,
        }
        if self.repairs:
            info["repairs"] = self.repairs
        return info


class ShardError(RasterkitError):
    """Shards that could not be converted; their parts were not written.

    ``resume_options`` are the options that continue the run (``--resume``, and
    ``--skip-bad-records`` where bad records failed shards and were not skipped)."""

    def __init__(self, message: str, resume_options: tuple[str, ...] = ("--resume",)):
        super().__init__(message)
        self.resume_options = resume_options


def _source_size(source: str) -> int | None:
    try:
        fs, path = fsspec.core.url_to_fs(source)
        return int(fs.size(path))
    except (OSError, ValueError):
        return None


class _ShardProgress:
    """Counts a shard task's records and samples and reports them every
    :data:`PROGRESS_EVERY` records (and once at the end)."""

    def __init__(self, part: str, report: Callable[[dict], None] | None) -> None:
        self.part = part
        self.report = report
        self.records = self.samples = 0

    def add(self, records: int = 0, samples: int = 0) -> None:
        self.records += records
        self.samples += samples

    def maybe_report(self) -> None:
        if self.records >= PROGRESS_EVERY:
            self.flush()

    def flush(self, final: bool = False) -> None:
        """Report the counts not reported yet (with ``final``, even if there are none)."""
        if self.report is not None and (final or self.records):
            self.report({"part": self.part, "records": self.records, "samples": self.samples})
            self.records = self.samples = 0


def convert_shard(task: ShardTask, report: Callable[[dict], None] | None = None) -> ShardResult:
    """Convert one input shard into its store part (runs in a worker).

    Raises :class:`~rasterkit.errors.RecordError` (naming the shard and record) for
    input that cannot be converted; the part is then not written.
    """
    options = task.convert_options()
    result = ShardResult(source=task.source, part=task.part)
    seconds: Counter = Counter()  # per stage
    progress = _ShardProgress(task.part, report)
    t_start = time.perf_counter()
    attrs = {"source": task.source, "source_index": task.source_index}
    with PartWriter(task.store_url, task.part, attrs, overwrite=True) as writer:
        skipped = _convert_records(task, options, writer, result, seconds, progress)
        result.skipped = dict(sorted(skipped.items()))
        result.source_bytes = _source_size(task.source)
        # The last report comes before the commit, never after it: a report is where a
        # stopped task ends, and a task that ended after committing would leave its
        # part committed but not recorded by the coordinator.
        progress.flush(final=True)
        t0 = time.perf_counter()
        check_coordinator()  # a worker whose coordinator is gone does not commit
        summary = writer.commit({"source_info": result.source_info()})
        seconds["write"] += time.perf_counter() - t0
    result.bytes_written = int(summary.get("bytes", 0))
    result.seconds = {
        **{stage: seconds[stage] for stage in ("read", "parse", "rasterize", "write")},
        "total": time.perf_counter() - t_start,
    }
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def _convert_records(
    task: ShardTask,
    options: ConvertOptions,
    writer: PartWriter,
    result: ShardResult,
    seconds: Counter,
    progress: _ShardProgress,
) -> Counter:
    """Read, parse and rasterize the shard's records into ``writer``; counts go to
    ``result``, stage times to ``seconds``. Returns the skip reasons, counted."""
    rasterizer = Rasterizer(options.spec)
    skipped: Counter = Counter()
    shard = ShardFormat(options.input_format, version=options.version, source=task.source)
    records = iter_records(task.source)
    while True:
        t0 = time.perf_counter()
        try:
            index, raw = next(records)
        except StopIteration:
            break
        t1 = time.perf_counter()
        seconds["read"] += t1 - t0
        if options.limit is not None and index >= options.limit:
            break
        result.records += 1
        progress.add(records=1)
        scene = read_scene(
            raw, task.source, index, options, skipped, result.warnings, shard, result.repairs
        )
        if scene is None:
            continue
        t2 = time.perf_counter()
        seconds["parse"] += t2 - t1
        samples, why = scene_samples(scene, rasterizer, options.selection)
        skipped.update(why)
        n = len(samples["raster"])
        t3 = time.perf_counter()
        seconds["rasterize"] += t3 - t2
        if n:
            samples["scene_index"] = np.full(n, writer.n_scenes, np.int32)
            samples["record_index"] = np.full(n, index, np.int32)
            writer.append(samples, scene_arrays(scene))
            result.scenes += 1
            result.samples += n
            progress.add(samples=n)
        seconds["write"] += time.perf_counter() - t3
        progress.maybe_report()
    result.input = shard.provenance()
    return skipped


@dataclass
class ConvertSummary:
    """The outcome of a conversion."""

    store: str
    shards: int = 0
    shards_done: int = 0
    shards_resumed: int = 0
    records: int = 0
    samples: int = 0
    skipped: Counter = field(default_factory=Counter)
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    stage_seconds: Counter = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)
    #: The exceptions behind :attr:`failures`, in the same order.
    errors: list[BaseException] = field(default_factory=list)
    results: list[ShardResult] = field(default_factory=list)

    #: Repairs spelled out in :meth:`lines` (the rest are counted).
    SHOWN_REPAIRS = 10

    def add(self, result: ShardResult) -> None:
        """Count in a converted shard."""
        self.shards_done += 1
        self.records += result.records
        self.samples += result.samples
        self.skipped.update(result.skipped)
        self.warnings.extend(result.warnings)
        self.stage_seconds.update(result.seconds)
        self.results.append(result)

    def lines(self) -> list[str]:
        """A human summary, one line each."""
        rate = self.samples / self.seconds if self.seconds > 0 else 0.0
        out = [
            f"store: {self.store}",
            f"shards: {self.shards_done} converted, {self.shards_resumed} already done"
            f" (of {self.shards})",
            f"samples written: {self.samples} from {self.records} records"
            f" in {self.seconds:.1f} s ({rate:.1f} samples/s)",
        ]
        if self.skipped:
            out.append(
                "skipped: " + ", ".join(f"{k}: {v}" for k, v in sorted(self.skipped.items()))
            )
        repairs = [(r.source, fix) for r in self.results for fix in r.repairs]
        for source, fix in repairs[: self.SHOWN_REPAIRS]:
            out.append(
                f"repaired: {fix['states']} {fix['kind']} in shard {source} record "
                f"{fix['record']} (agents {', '.join(map(str, fix['object_ids']))})"
            )
        if len(repairs) > self.SHOWN_REPAIRS:
            out.append(f"repaired: and {len(repairs) - self.SHOWN_REPAIRS} more (rasterkit info)")
        total = self.stage_seconds.get("total", 0.0)
        if total > 0:
            split = ", ".join(
                f"{k} {100 * v / total:.0f}%" for k, v in self.stage_seconds.items() if k != "total"
            )
            out.append(f"worker time: {split}")
        out.extend(f"FAILED: {f}" for f in self.failures)
        return out


class ConversionInterrupted(KeyboardInterrupt):
    """A conversion stopped early on request (``stop``; Ctrl-C or SIGTERM by default).

    The parts committed before the stop stay (``committed`` of ``shards``), tasks that
    were running removed what they had written, and nothing else was written; rerun
    with ``resume=True`` to finish. A ``KeyboardInterrupt``, so that code which handles
    Ctrl-C handles this too. ``signum`` is the signal that asked, if one did.
    """

    def __init__(self, store: str, committed: int, shards: int, signum: int | None = None):
        super().__init__(f"{store}: interrupted; {committed} of {shards} parts committed")
        self.store = store
        self.committed = committed
        self.shards = shards
        self.signum = signum


def convert(
    inputs: Sequence[str],
    output: str,
    options: ConvertOptions,
    *,
    executor: Executor | None = None,
    workers: int = 1,
    overwrite: bool = False,
    resume: bool = False,
    on_progress: Callable[[dict], None] | None = None,
    on_shard: Callable[[ShardResult | None, ConvertSummary], None] | None = None,
    stop: StopRequest | None = None,
    command: str | None = None,
) -> ConvertSummary:
    """Convert ``inputs`` (paths, globs, directories, URLs) into the store ``output``.

    Runs shard tasks on ``executor`` (default: ``workers`` local processes). With
    ``resume``, parts already committed are kept and not redone; the inputs and
    options must be those of the original run. Raises :class:`ShardError` after
    the other shards finish if any shard failed (committed parts stay, so the run
    can be resumed once the input is fixed or skipped).

    One conversion writes a store at a time: ``output`` is locked
    (:class:`~rasterkit.store.lock.StoreLock`, naming this run by ``command``,
    default ``sys.argv``) before anything is deleted or written, and a second
    conversion raises :class:`~rasterkit.store.lock.StoreLockedError`. ``stop`` ends
    the run early (by default Ctrl-C or SIGTERM does, while this runs in the main thread): no new
    shard starts, running shards are stopped without committing, and
    :class:`ConversionInterrupted` is raised. An OS error on the output (disk full,
    read-only, permission denied) stops the run the same way and is raised itself.
    """
    sources = resolve_inputs(list(inputs))
    with contextlib.ExitStack() as stack:
        if stop is None:
            stop = stack.enter_context(stop_on_signals())
        executor = executor or local_executor(workers)
        executor.preflight(stop)  # e.g. the cluster answers: before the output is touched
        _stop_point(stop, output, len(sources))
        stack.enter_context(StoreLock(output, command=command))
        writer = _open_output(output, sources, options, overwrite=overwrite, resume=resume)
        _stop_point(stop, output, len(sources))
        summary = ConvertSummary(store=writer.url, shards=len(sources))
        tasks = _pending_tasks(sources, writer, options, summary)
        log.info(
            "converting %d shards (%d already done) on %s",
            len(tasks),
            summary.shards_resumed,
            executor,
        )
        t0 = time.perf_counter()
        _run_tasks(executor, tasks, writer, summary, on_progress, on_shard, stop)
        summary.seconds = time.perf_counter() - t0
        _stop_point(stop, output, len(sources))
        if summary.failures:
            raise _shard_error(summary, len(tasks), options)
        writer.finalize()
        _stop_point(stop, output, len(sources))
    return summary


def _run_tasks(
    executor: Executor,
    tasks: list[ShardTask],
    writer: StoreWriter,
    summary: ConvertSummary,
    on_progress: Callable[[dict], None] | None,
    on_shard: Callable[[ShardResult | None, ConvertSummary], None] | None,
    stop: StopRequest,
) -> None:
    """Run ``tasks`` on ``executor``, recording each committed part in the store and in
    ``summary``. The first OS error on the output stops the run (through ``stop``) and
    is raised once the running tasks have ended."""
    output_error: OSError | None = None
    outcomes = executor.run(convert_shard, tasks, on_progress or _no_progress, stop=stop)
    for task, outcome in outcomes:
        result: ShardResult | None = None
        if isinstance(outcome, BaseException):
            if output_error is None and _is_output_error(outcome, writer.url):
                output_error = outcome
                stop.set()
            summary.failures.append(_describe_failure(task, outcome))
            summary.errors.append(outcome)
        else:
            result = outcome
            writer.record_part(task.part, result.source_info())
            summary.add(result)
        if on_shard is not None:
            on_shard(result, summary)
    if output_error is not None:
        raise output_error


def _no_progress(event: dict) -> None:
    pass


#: errno values of an OS error that is about the output, not one shard: every other
#: shard would fail the same way, so the run stops at the first.
_OUTPUT_ERRNOS = {
    errno.ENOSPC,
    errno.EROFS,
    errno.EACCES,
    errno.EPERM,
    getattr(errno, "EDQUOT", errno.ENOSPC),
}


def _is_output_error(exc: BaseException, store_url: str) -> bool:
    """Whether ``exc`` (a shard's failure) is an OS error on the store ``store_url``."""
    if not isinstance(exc, OSError) or exc.errno not in _OUTPUT_ERRNOS or not exc.filename:
        return False
    return Location(store_url).contains(exc.filename)


def _stop_point(stop: StopRequest, output: str, shards: int) -> None:
    """Raise :class:`ConversionInterrupted` if ``stop`` is set (called where the store
    is consistent), counting the parts committed on storage."""
    if not stop.is_set():
        return
    try:
        committed = len(committed_parts(Location(output)))
    except (OSError, RasterkitError, ValueError):
        committed = 0
    raise ConversionInterrupted(output, committed, shards, stop.signum)


def _open_output(
    output: str, sources: list[str], options: ConvertOptions, *, overwrite: bool, resume: bool
) -> StoreWriter:
    """Create the store ``output`` (or reopen it with ``resume``: the store checks that
    the spec and the options are the original run's), recording the spec and the
    options."""
    spec_dict = options.spec.to_dict()
    store_options = {**options.store_options(), "inputs": sources}
    writer = create_store(
        output,
        raster_spec=spec_dict,
        channel_names=spec_dict["channel_names"],
        options=store_options,
        overwrite=overwrite,
        resume=resume,
        raster_codec=options.raster_codec,
        shard_samples=options.shard_samples,
        raster_shape=(len(spec_dict["channel_names"]), *options.spec.geometry.image_size[::-1]),
        # skipping bad records in a resumed run changes no committed part (they had none)
        may_enable=("skip_bad_records",),
    )
    return writer


def _pending_tasks(
    sources: list[str], writer: StoreWriter, options: ConvertOptions, summary: ConvertSummary
) -> list[ShardTask]:
    """One task per source whose part the store does not have yet (the others are
    counted in ``summary`` as resumed)."""
    done = writer.completed_parts()
    width = max(5, len(str(len(sources) - 1)))
    spec_dict = options.spec.to_dict()
    task_options = options.store_options()
    tasks = []
    for i, source in enumerate(sources):
        name = make_part_name(i, width)
        if name in done:  # committed earlier; create_store(resume=True) recorded it
            summary.shards_resumed += 1
            continue
        tasks.append(ShardTask(source, i, name, writer.url, spec_dict, task_options))
    return tasks


def _shard_error(summary: ConvertSummary, n_tasks: int, options: ConvertOptions) -> ShardError:
    """The error that ends a run in which shards failed: each failed shard with its
    reason, what was committed, and what continues the run."""
    others = len(summary.failures) < n_tasks or summary.shards_resumed
    bad = sum(
        1
        for e in summary.errors
        if isinstance(e, RecordError) and not isinstance(e, CorruptRecordError)
    )
    if bad and not options.skip_bad_records:
        how = (
            f"{bad} of them for a bad record: rerun with --resume --skip-bad-records to "
            "skip such records (each counted in the summary), or fix the input and rerun "
            "with --resume"
        )
        resume: tuple[str, ...] = ("--resume", "--skip-bad-records")
    else:
        how = "fix the input (or leave the shard out), then rerun with --resume"
        resume = ("--resume",)
    return ShardError(
        f"{len(summary.failures)} of {n_tasks} shards failed:\n  "
        + "\n  ".join(summary.failures)
        + ("\nThe other shards are committed" if others else "\nNothing was committed")
        + f"; {how}.",
        resume,
    )


def _describe_failure(task: ShardTask, exc: BaseException) -> str:
    if isinstance(exc, RasterkitError):
        return str(exc)
    return f"{task.source}: {type(exc).__name__}: {exc}"


def default_workers() -> int:
    """Local worker count when none is given: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)
