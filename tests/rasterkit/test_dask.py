"""Conversion on a Dask cluster: same store as a local run, a worker killed mid-shard,
errors, progress, the CLI's --scheduler."""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import rasterkit.convert as rk_convert
from rasterkit.convert import (
    ConversionInterrupted,
    ConvertOptions,
    ShardError,
    convert,
    convert_shard,
)
from rasterkit.dask_executor import (
    DaskExecutor,
    DaskNotInstalledError,
    WorkerSetupError,
    _Attempt,
    _ProgressRelay,
)
from rasterkit.executors import StopRequest
from rasterkit.presets import get_preset
from rasterkit.store import TMP_PREFIX, UnfinalizedStoreWarning, open_store
from rasterkit.store.format import committed_parts
from rasterkit.store.location import Location
from rasterkit.womd import corrupt_shard, write_example_dataset
from rasterkit_cli.rasterkit import main as cli

try:
    import distributed
except ImportError:  # pragma: no cover - depends on the environment
    distributed = None

needs_dask = pytest.mark.skipif(
    distributed is None, reason="dask.distributed is not installed (pip install 'rasterkit[dask]')"
)

#: Small raster shards, so that a part has shard files on disk before it commits.
SHARD_SAMPLES = 2


def _options() -> ConvertOptions:
    return ConvertOptions(spec=get_preset("motioncnn"), shard_samples=SHARD_SAMPLES)


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> list[str]:
    d = tmp_path_factory.mktemp("womd")
    return write_example_dataset(d, n_shards=3, scenarios_per_shard=2, seed=11)


@pytest.fixture(scope="module")
def reference(shards, tmp_path_factory) -> Path:
    """The store of an uninterrupted single-machine run (local executor)."""
    out = tmp_path_factory.mktemp("ref") / "local.zarr"
    convert(shards, str(out), _options(), workers=1)
    return out


@pytest.fixture(scope="module")
def cluster():
    """A real LocalCluster of two single-threaded worker processes."""
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        scheduler_kwargs={"dashboard_address": ":0"},
    ) as c:
        yield c


def _assert_same_store(a_path, b_path) -> None:
    """Sample for sample, every field, raster, scene and the sources' provenance
    (as in tests/test_convert.py)."""
    a, b = open_store(str(a_path)), open_store(str(b_path))
    assert len(a) == len(b) > 0
    assert a.parts == b.parts
    fa, fb = a.sample_fields, b.sample_fields
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    for i in range(len(a)):
        np.testing.assert_array_equal(a.get_raster(i), b.get_raster(i))
    assert a.n_scenes == b.n_scenes
    for s in range(a.n_scenes):
        sa, sb = a.get_scene(s), b.get_scene(s)
        for k in sa:
            np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)
    assert a.attrs["raster"] == b.attrs["raster"]
    assert a.attrs["sources"] == b.attrs["sources"]
    assert a.attrs["totals"] == b.attrs["totals"]


def _leftovers(store: Path) -> list[str]:
    """Temporary or uncommitted parts under ``store``/parts."""
    committed = {p.name for p in committed_parts(Location(str(store)))}
    return [n for n in os.listdir(store / "parts") if n != "zarr.json" and n not in committed]


class _Events:
    """Collects progress events and their totals."""

    def __init__(self) -> None:
        self.events: list[dict] = []

    def __call__(self, event: dict) -> None:
        self.events.append(event)

    def total(self, key: str) -> int:
        return sum(e.get(key, 0) for e in self.events)


# --------------------------------------------------------------- worker-side hooks


def _convert_shard_killed_once(task, report, *, marker: str, part: str):
    """``convert_shard``, except that the first attempt of ``part`` SIGKILLs its own
    worker process once a raster shard of its tmp part is on disk. The marker file
    (written just before the kill) makes the rerun proceed and records what the
    killed attempt left and what readers saw at that moment."""
    if task.part != part or os.path.exists(marker):
        if task.part == part:
            Path(marker + ".rerun").write_text(str(os.getpid()))
        return convert_shard(task, report)
    original = rk_convert.PartWriter

    class KillingPartWriter(original):
        def append(self, samples, scenes=None) -> None:
            super().append(samples, scenes)
            parts = Path(task.store_url) / "parts"
            tmp = sorted(parts.glob(f"{TMP_PREFIX}{part}-*"))
            written = [str(f) for d in tmp for f in (d / "raster").rglob("*") if f.is_file()]
            if not written:
                return
            info = {
                "pid": os.getpid(),
                "tmp": [str(d) for d in tmp],
                "written": written,
                "visible_parts": open_store(task.store_url).parts,
            }
            Path(marker).write_text(json.dumps(info))
            os.kill(os.getpid(), signal.SIGKILL)

    rk_convert.PartWriter = KillingPartWriter
    try:
        return convert_shard(task, report)
    finally:
        rk_convert.PartWriter = original


def _convert_shard_failing_once(task, report, *, marker: str, part: str):
    """``convert_shard``, except that the first attempt of ``part`` raises an
    OSError (a transient failure, which Dask retries)."""
    if task.part == part and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        raise OSError("transient: the bucket went away")
    return convert_shard(task, report)


# --------------------------------------------------------------------- cluster


@pytest.mark.slow
@needs_dask
def test_cluster_store_equals_local_store(shards, reference, cluster, tmp_path):
    scheduler_file = tmp_path / "scheduler.json"
    with distributed.Client(cluster, set_as_default=False) as client:
        client.write_scheduler_file(str(scheduler_file))
    out = tmp_path / "dask.zarr"
    events = _Events()
    summary = convert(
        shards,
        str(out),
        _options(),
        executor=DaskExecutor(scheduler_file=scheduler_file),
        on_progress=events,
    )
    assert summary.shards_done == 3 and not summary.failures
    _assert_same_store(reference, out)
    assert events.total("records") == summary.records == 6
    assert events.total("samples") == summary.samples == len(open_store(str(reference)))
    assert _leftovers(out) == []


@pytest.mark.slow
@needs_dask
def test_worker_killed_mid_shard_is_rerun_and_store_equals_uninterrupted(
    shards, reference, cluster, tmp_path, monkeypatch
):
    marker = tmp_path / "killed.json"
    hook = functools.partial(_convert_shard_killed_once, marker=str(marker), part="00001")
    monkeypatch.setattr(rk_convert, "convert_shard", hook)
    out = tmp_path / "killed.zarr"
    events = _Events()
    summary = convert(
        shards,
        str(out),
        _options(),
        executor=DaskExecutor(cluster.scheduler_address),
        on_progress=events,
    )
    killed = json.loads(marker.read_text())
    assert int(Path(f"{marker}.rerun").read_text()) != killed["pid"]  # another process
    # The killed attempt had written raster shards of its tmp part, and readers did
    # not see the part.
    assert killed["written"] and "00001" not in killed["visible_parts"]
    assert summary.shards_done == 3 and not summary.failures
    _assert_same_store(reference, out)
    assert events.total("records") == 6
    assert events.total("samples") == len(open_store(str(reference)))
    # The tmp part of the dead worker is gone.
    assert not any(Path(p).exists() for p in killed["tmp"])
    assert _leftovers(out) == []


@pytest.mark.slow
@needs_dask
def test_workers_import_the_preload_before_any_task(shards, cluster, tmp_path):
    # A preload that cannot be imported fails the run before a task or a part exists.
    executor = DaskExecutor(cluster.scheduler_address, preload=("rasterkit_no_such_module",))
    out = tmp_path / "never.zarr"
    with pytest.raises(WorkerSetupError, match="could not import rasterkit_no_such_module"):
        convert(shards[:1], str(out), _options(), executor=executor)
    assert not (out / "parts" / "00000").exists() and _leftovers(out) == []


@pytest.mark.slow
@needs_dask
def test_transient_error_retried_input_error_reported(shards, cluster, tmp_path, monkeypatch):
    marker = tmp_path / "failed"
    hook = functools.partial(_convert_shard_failing_once, marker=str(marker), part="00000")
    monkeypatch.setattr(rk_convert, "convert_shard", hook)
    executor = DaskExecutor(cluster.scheduler_address, retries=1)
    summary = convert(shards[:1], str(tmp_path / "retried.zarr"), _options(), executor=executor)
    assert marker.exists() and summary.shards_done == 1 and summary.records == 2

    monkeypatch.setattr(rk_convert, "convert_shard", convert_shard)
    bad = corrupt_shard(shards[1], tmp_path / "bad.tfrecord", mode="payload", record=1)
    out = tmp_path / "bad.zarr"
    with pytest.raises(ShardError) as err:
        convert([shards[0], bad], str(out), _options(), executor=executor)
    assert bad in str(err.value) and "record 1" in str(err.value)
    with pytest.warns(UnfinalizedStoreWarning, match="its 1 committed part"):
        store = open_store(str(out))  # the good shard is committed, nothing of the bad one
    assert len(store.parts) == 1
    assert [s["path"] for s in store.attrs["sources"]] == [shards[0]]
    assert _leftovers(out) == []


@pytest.mark.slow
@needs_dask
def test_cli_scheduler_local_writes_file_url_without_dask_info_lines(shards, reference, tmp_path):
    """The command as a user runs it (its own process, so its own logging set-up): the
    store equals the local one, and the output has the progress and the summary but
    none of distributed's INFO lines (cluster start-up, connections, shutdown)."""
    out = tmp_path / "cli.zarr"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rasterkit_cli.rasterkit",
            "convert",
            *shards,
            f"file://{out}",
            "--scheduler",
            "local:2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    lines = (proc.stdout + proc.stderr).splitlines()
    assert any("samples written" in line for line in lines), lines
    assert sum(line.startswith("[") for line in lines) == len(shards)  # one per shard
    assert [line for line in lines if re.search(r"\bINFO\b", line)] == []
    _assert_same_store(reference, out)
    assert _leftovers(out) == []


@needs_dask
def test_dask_logs_are_quiet_below_warning_while_the_cli_runs():
    from rasterkit_cli.rasterkit import _quiet_dask_logs

    logger = logging.getLogger("distributed.scheduler")
    before = logging.getLogger("distributed").level
    logging.getLogger("distributed").setLevel(logging.INFO)  # what importing it does
    try:
        with _quiet_dask_logs():
            assert not logger.isEnabledFor(logging.INFO)
            assert logger.isEnabledFor(logging.WARNING) and logger.isEnabledFor(logging.ERROR)
        assert logger.isEnabledFor(logging.INFO)  # restored
    finally:
        logging.getLogger("distributed").setLevel(before)


# ------------------------------------------------------------------------ fast


@needs_dask
def test_addresses_are_checked():
    assert DaskExecutor("local:3").local_workers == 3
    assert not DaskExecutor("local:1").remote
    assert DaskExecutor("tcp://10.0.0.1:8786").remote
    assert DaskExecutor(scheduler_file="/shared/scheduler.json").remote
    for bad in ("local:0", "local", "local:x", "", "bogus", "tcp://host"):
        with pytest.raises(ValueError):
            DaskExecutor(bad)
    with pytest.raises(ValueError, match="exactly one"):
        DaskExecutor()
    with pytest.raises(ValueError, match="exactly one"):
        DaskExecutor("tcp://h:1", scheduler_file="s.json")


@pytest.mark.slow
@needs_dask
def test_an_absent_scheduler_is_one_line_and_leaves_no_output(tmp_path):
    """A scheduler that does not answer, or a scheduler file that never appears: one
    line naming it, within Dask's connect timeout, and no store or lock is created."""
    import dask.config

    out = tmp_path / "x.zarr"
    runner = CliRunner()
    not_dask = socket.create_server(("127.0.0.1", 0))  # answers, but not as Dask does

    def answer_garbage() -> None:
        with contextlib.suppress(OSError):
            while True:
                conn, _ = not_dask.accept()
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n" * 64)
                conn.close()

    threading.Thread(target=answer_garbage, daemon=True).start()
    garbage = f"tcp://127.0.0.1:{not_dask.getsockname()[1]}"
    cases = [
        (["--scheduler", "tcp://127.0.0.1:1"], "cannot reach the Dask scheduler tcp://127.0.0.1:1"),
        (["--scheduler-file", str(tmp_path / "no.json")], "scheduler file " + str(tmp_path)),
        (["--scheduler", garbage], "what answers there is not a Dask scheduler"),
    ]
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        for extra, message in cases:
            result = runner.invoke(cli, ["convert", "--example", str(out), "-q", *extra])
            lines = result.output.strip().splitlines()
            assert result.exit_code == 1 and len(lines) == 1, result.output
            assert lines[0].startswith("Error: ") and message in lines[0]
            assert not out.exists() and not Path(f"{out}.lock").exists()
    not_dask.close()


@needs_dask
def test_a_stop_while_waiting_for_the_scheduler_interrupts_at_once(shards, tmp_path):
    stop = StopRequest()
    executor = DaskExecutor(scheduler_file=tmp_path / "starting.json")
    threading.Timer(0.3, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(ConversionInterrupted):
        convert(shards[:1], str(tmp_path / "x.zarr"), _options(), executor=executor, stop=stop)
    assert time.monotonic() - t0 < 10  # Dask's connect timeout is 30 s
    assert not (tmp_path / "x.zarr").exists()


def test_missing_dask_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(DaskNotInstalledError, match=r"pip install 'rasterkit\[dask\]'"):
        DaskExecutor("local:2")
    result = CliRunner().invoke(
        cli, ["convert", "--example", str(tmp_path / "x.zarr"), "--scheduler", "local:2"]
    )
    assert result.exit_code != 0 and "pip install 'rasterkit[dask]'" in result.output
    assert not (tmp_path / "x.zarr").exists()


@needs_dask
def test_cli_scheduler_usage_errors(tmp_path):
    runner = CliRunner()
    out = str(tmp_path / "x.zarr")
    cases = [
        (["--scheduler", "local:2", "--scheduler-file", "s.json"], "exclude"),
        (["--scheduler", "local:2", "-j", "2"], "--workers"),
    ]
    for extra, message in cases:
        result = runner.invoke(cli, ["convert", "--example", out, *extra])
        assert result.exit_code == 2 and message in result.output
    result = runner.invoke(
        cli, ["convert", "--example", "memory://x.zarr", "--scheduler", "local:2"]
    )
    assert result.exit_code == 2 and "memory://" in result.output


def test_progress_counts_each_task_once_across_retries():
    events = _Events()
    relay = _ProgressRelay(events)

    def msg(attempt: str, records: int, samples: int) -> dict:
        event = {"part": "00000", "records": records, "samples": samples}
        return {"index": 0, "attempt": attempt, "event": event}

    relay.event(msg("a", 8, 40))  # first attempt, then its worker dies
    relay.event(msg("b", 8, 40))  # the rerun: attempt a's counts are taken back
    relay.event(msg("a", 8, 40))  # late event of the dead attempt: dropped
    assert (events.total("records"), events.total("samples")) == (8, 40)
    assert any(e.get("retry") for e in events.events)
    # b finishes with 10 records / 50 samples, of which 8 / 40 were reported
    relay.finished(_Attempt(index=0, attempt="b", totals={"records": 10, "samples": 50}))
    relay.event(msg("b", 2, 10))  # arrives after the result: dropped
    assert (events.total("records"), events.total("samples")) == (10, 50)
    # a task whose events never arrived still counts at completion
    relay.finished(
        _Attempt(index=1, attempt="c", totals={"records": 3, "samples": 7}, labels={"part": "1"})
    )
    assert (events.total("records"), events.total("samples")) == (13, 57)
    assert events.events[-1]["part"] == "1"
