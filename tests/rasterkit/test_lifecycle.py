"""A conversion's life and death: its workers end with it (kill -9), one conversion per
store (the lock), a clean stop on SIGINT at any moment, OS errors on the output in one
line. Real ``rasterkit convert`` processes where it matters."""

from __future__ import annotations

import errno
import logging
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import rasterkit.convert as rk_convert
import rasterkit.executors as rk_executors
import rasterkit.store.lock as rk_lock
from rasterkit.convert import ConversionInterrupted, ConvertOptions, convert, convert_shard
from rasterkit.executors import (
    CoordinatorGone,
    ProcessExecutor,
    SerialExecutor,
    StopRequest,
    WorkerDied,
)
from rasterkit.presets import get_preset
from rasterkit.store import open_store
from rasterkit.store.format import committed_parts, read_root_attrs
from rasterkit.store.location import LocalLocation, Location
from rasterkit.store.lock import StoreLock, StoreLockedError, lock_path, read_lock
from rasterkit.womd import write_example_dataset
from rasterkit_cli.rasterkit import main as cli

REPO = Path(__file__).resolve().parents[2]
INTERRUPTED = "interrupted; {} parts committed, resume with --resume"
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

#: Records per synthetic shard: more than rasterkit.convert.PROGRESS_EVERY, so that a
#: task reports (and can be stopped) before it commits.
RECORDS = 12
N_SHARDS = 6


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> list[str]:
    d = tmp_path_factory.mktemp("womd")
    return write_example_dataset(d, n_shards=N_SHARDS, scenarios_per_shard=RECORDS, seed=3)


@pytest.fixture(scope="module")
def few_shards(tmp_path_factory) -> list[str]:
    """Two small shards, for the tests that only need a conversion to start."""
    d = tmp_path_factory.mktemp("womd-few")
    return write_example_dataset(d, n_shards=2, scenarios_per_shard=2, seed=4)


def _options() -> ConvertOptions:
    return ConvertOptions(spec=get_preset("motioncnn"))


@pytest.fixture(scope="module")
def clean(shards, tmp_path_factory) -> Path:
    """The store of an uninterrupted run."""
    out = tmp_path_factory.mktemp("clean") / "clean.zarr"
    convert(shards, str(out), _options())
    return out


def _assert_same_store(a_path: Path, b_path: Path) -> None:
    a, b = open_store(str(a_path)), open_store(str(b_path))
    assert a.parts == b.parts and len(a) == len(b) > 0
    fa, fb = a.sample_fields, b.sample_fields
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    for i in range(len(a)):
        np.testing.assert_array_equal(a.get_raster(i), b.get_raster(i))
    assert a.attrs["sources"] == b.attrs["sources"]
    assert a.attrs["totals"] == b.attrs["totals"] and b.attrs["finalized"]


def _committed(out: Path) -> list[str]:
    """Parts committed on storage (their zarr.json says complete, under the final name)."""
    return sorted(p.name for p in committed_parts(Location(str(out))))


def _recorded(out: Path) -> list[str]:
    """Parts the store's root attributes record (what the coordinator learnt of)."""
    if not (out / "zarr.json").exists():
        return []
    return sorted(p["name"] for p in read_root_attrs(Location(str(out)))["parts"])


def _leftovers(out: Path) -> list[str]:
    """Anything under parts/ that is not a committed part: tmp or half-written parts."""
    parts = out / "parts"
    if not parts.is_dir():
        return []
    committed = set(_committed(out))
    return sorted(n for n in os.listdir(parts) if n != "zarr.json" and n not in committed)


def _wait_for(condition: Callable[[], bool], timeout: float = 120.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return False


def _start(args: list[str], tag: str = "", **kw) -> subprocess.Popen:
    """A real ``rasterkit convert`` process, marked by ``RASTERKIT_TEST_TAG``."""
    cmd = [sys.executable, "-m", "rasterkit_cli.rasterkit", "convert", *args]
    env = {**os.environ, "RASTERKIT_TEST_TAG": tag}
    return subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.PIPE, text=True, **kw)


def _tagged(tag: str) -> list[tuple[int, str]]:
    """The live (not zombie) processes whose environment carries ``tag``: the
    conversion and everything it started (forkserver, workers, resource tracker)."""
    found = []
    needle = f"RASTERKIT_TEST_TAG={tag}".encode()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            env = Path(f"/proc/{entry}/environ").read_bytes()
            state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if needle in env.split(b"\0") and state != "Z":
            found.append((int(entry), cmdline.decode(errors="replace")[:100]))
    return found


# ------------------------------------------------------------ coordinator dies


@linux_only
@pytest.mark.slow
def test_kill_minus_nine_of_the_coordinator_alone_ends_its_workers(shards, clean, tmp_path):
    out = tmp_path / "killed.zarr"
    tag = uuid.uuid4().hex
    proc = _start([*shards, str(out), "-j", "2", "-q"], tag)
    assert _wait_for(lambda: bool(_committed(out)) or proc.poll() is not None)
    helpers = [p for p in _tagged(tag) if p[0] != proc.pid]
    os.kill(proc.pid, signal.SIGKILL)  # the coordinator only, not its process group
    t_kill = time.time()
    proc.wait()
    assert any("forkserver" in cmd for _, cmd in helpers), helpers
    assert len(helpers) >= 3, helpers  # forkserver, workers, resource tracker
    assert _wait_for(lambda: not _tagged(tag), timeout=5), _tagged(tag)
    done = _committed(out)
    time.sleep(2)
    assert _committed(out) == done and 0 < len(done) < N_SHARDS
    for name in done:  # nothing was committed after the kill
        assert (out / "parts" / name / "zarr.json").stat().st_mtime <= t_kill + 0.5
    # The lock died with the run: a resume goes ahead at once.
    summary = convert(shards, str(out), _options(), resume=True, workers=2)
    assert summary.shards_resumed == len(done)
    _assert_same_store(clean, out)
    assert _leftovers(out) == [] and not Path(lock_path(str(out))).exists()


@pytest.mark.slow
def test_worker_whose_coordinator_is_gone_does_not_commit(shards, tmp_path, monkeypatch):
    out = tmp_path / "orphan.zarr"
    sources = [shards[0]]
    writer = rk_convert._open_output(str(out), sources, _options(), overwrite=False, resume=False)
    summary = rk_convert.ConvertSummary(store=writer.url)
    (task,) = rk_convert._pending_tasks(sources, writer, _options(), summary)

    class Lifeline:  # as if the coordinator's end of the pipe had closed
        def poll(self, timeout: float | None) -> bool:
            return True

    monkeypatch.setattr(rk_executors, "_lifeline", Lifeline())
    with pytest.raises(CoordinatorGone):
        convert_shard(task)
    assert _committed(out) == [] and _leftovers(out) == []


def _die_on(task: str, report: Callable[[dict], None]) -> str:
    """A task for a worker process: ``die`` ends the process, anything else returns."""
    if task == "die":
        os._exit(3)
    report({"task": task})
    return task


@pytest.mark.slow
def test_a_worker_that_dies_fails_its_task_and_is_replaced():
    events: list[dict] = []
    outcomes = dict(ProcessExecutor(2).run(_die_on, ["a", "die", "b", "c", "d"], events.append))
    assert isinstance(outcomes.pop("die"), WorkerDied)
    assert outcomes == {k: k for k in "abcd"}
    assert sorted(e["task"] for e in events) == list("abcd")


# ------------------------------------------------------------------ the lock


def test_lock_refuses_a_second_holder_and_names_the_first(tmp_path):
    store = tmp_path / "s.zarr"
    with StoreLock(store, command="rasterkit convert a b s.zarr") as first:
        assert first.kernel and read_lock(store).pid == os.getpid()
        with pytest.raises(StoreLockedError) as err:
            StoreLock(store).acquire()
        message = str(err.value)
        assert f"pid {os.getpid()} on {socket.gethostname()}" in message
        assert "rasterkit convert a b s.zarr" in message and first.info.started in message
        assert err.value.holder == first.info
    assert not Path(lock_path(store)).exists()
    with StoreLock(store):  # free again
        pass


def test_lock_left_by_a_dead_run_is_taken_over(tmp_path, caplog):
    store = tmp_path / "s.zarr"
    dead = rk_lock.LockInfo.current("rasterkit convert old")
    Path(lock_path(store)).write_bytes(dead.to_bytes())  # no process holds it
    with caplog.at_level(logging.WARNING, logger="rasterkit.store.lock"), StoreLock(store) as lock:
        assert lock.taken_over == dead
    assert "not running any more" in caplog.text and "rasterkit convert old" in caplog.text


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.parametrize("where", ["local-without-flock", "memory", "latency"])
def test_lock_without_flock_uses_the_pid_and_the_heartbeat(where, tmp_path, monkeypatch):
    if where == "memory":
        store = f"memory://lock-test-{uuid.uuid4().hex}/s.zarr"
    elif where == "latency":  # an object store: exclusive create, every request counted
        store = f"latency://{tmp_path}/s.zarr"
    else:
        monkeypatch.setattr(rk_lock, "fcntl", None)
        store = str(tmp_path / "s.zarr")
    loc = Location(store)
    path = lock_path(store)

    def put(info: rk_lock.LockInfo) -> None:
        if loc.local:
            Path(path).write_bytes(info.to_bytes())
        else:
            loc.fs.pipe_file(path, info.to_bytes())

    with StoreLock(store) as lock:
        assert not lock.kernel
        with pytest.raises(StoreLockedError, match="remove the lock"):
            StoreLock(store).acquire()
    assert read_lock(store) is None
    here = rk_lock.LockInfo.current("old run")
    old = "2000-01-01T00:00:00+00:00"
    cases = [
        (rk_lock.LockInfo(**{**here.__dict__, "pid": _dead_pid()}), True),  # dead, here
        (rk_lock.LockInfo(**{**here.__dict__, "host": "elsewhere", "refreshed": old}), True),
        (rk_lock.LockInfo(**{**here.__dict__, "host": "elsewhere"}), False),  # fresh
    ]
    for info, stale in cases:
        put(info)
        if stale:
            with StoreLock(store) as lock:
                assert lock.taken_over == info
        else:
            with pytest.raises(StoreLockedError, match="elsewhere"):
                StoreLock(store).acquire()
    if not loc.local:
        loc.fs.rm(path)


@pytest.mark.parametrize("exclusive", [True, False])
def test_object_store_lock_race_is_lost_by_the_second(exclusive, monkeypatch):
    """Two runs that both found no lock (started at the same moment): with an exclusive
    create the second is refused by the file system itself; without one (a file system
    that cannot), the read-back still refuses the run whose lock was overwritten."""
    import fsspec.implementations.memory as fs_memory

    store = f"memory://lock-race-{uuid.uuid4().hex}/s.zarr"
    fs = Location(store).fs
    real_exists = type(fs).exists

    def exists(self, path, **kw):  # the lock's own check finds nothing; the fs knows
        if sys._getframe(1).f_globals["__name__"] == rk_lock.__name__:
            return False
        return real_exists(self, path, **kw)

    monkeypatch.setattr(type(fs), "exists", exists)
    if exclusive:
        with StoreLock(store, command="first") as first:
            with pytest.raises(StoreLockedError, match="first"):
                StoreLock(store, command="second").acquire()
            assert read_lock(store).token == first.info.token
        return

    real_open = fs_memory.MemoryFileSystem._open

    def no_exclusive_create(self, path, mode="rb", **kw):
        if mode == "xb":
            raise NotImplementedError("File mode not supported")
        return real_open(self, path, mode, **kw)

    monkeypatch.setattr(fs_memory.MemoryFileSystem, "_open", no_exclusive_create)
    pipe = fs_memory.MemoryFileSystem.pipe_file
    first_info = rk_lock.LockInfo.current("first")

    def overtaken_pipe(self, path, value, **kw):  # the first run writes right after us
        pipe(self, path, value, **kw)
        pipe(self, path, first_info.to_bytes(), **kw)

    monkeypatch.setattr(fs_memory.MemoryFileSystem, "pipe_file", overtaken_pipe)
    with pytest.raises(StoreLockedError, match="first"):
        StoreLock(store, command="second").acquire()


@pytest.mark.slow
def test_second_conversion_into_a_running_ones_output_is_refused(shards, clean, tmp_path):
    out = tmp_path / "busy.zarr"
    first = _start([*shards, str(out), "-j", "1", "-q"])
    assert _wait_for(lambda: bool(_committed(out)) or first.poll() is not None)
    assert first.poll() is None, "the first run ended before the second could start"
    runner = CliRunner()
    for extra in (["--resume"], ["--overwrite"], []):
        r = runner.invoke(cli, ["convert", *shards, str(out), "-j", "1", "-q", *extra])
        assert r.exit_code == 1, (extra, r.output)
        assert "is being written by another conversion" in r.output
        assert f"pid {first.pid} on {socket.gethostname()}, started " in r.output
        assert "rasterkit convert" in r.output and "Traceback" not in r.output
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    _assert_same_store(clean, out)
    assert not Path(lock_path(str(out))).exists()


# ------------------------------------------------------------------- SIGINT


def _at(moment: str, out: Path, proc: subprocess.Popen) -> None:
    """Wait for ``moment``: seconds after the start, the store created (workers are
    starting), or a part committed (mid-run)."""
    if moment == "workers starting":
        assert _wait_for(lambda: (out / "zarr.json").exists() or proc.poll() is not None)
    elif moment == "mid-run":
        assert _wait_for(lambda: bool(_committed(out)) or proc.poll() is not None)
        time.sleep(0.2)
    else:
        time.sleep(float(moment))


@pytest.mark.slow
@pytest.mark.parametrize(
    "moment, group, signum",
    [
        ("0.2", False, signal.SIGINT),
        ("1.0", False, signal.SIGINT),
        ("workers starting", False, signal.SIGINT),
        ("workers starting", True, signal.SIGINT),
        ("mid-run", False, signal.SIGINT),
        ("mid-run", True, signal.SIGINT),
        ("workers starting", True, signal.SIGTERM),
        ("mid-run", False, signal.SIGTERM),
        ("mid-run", True, signal.SIGTERM),
    ],
)
def test_sigint_or_sigterm_at_any_moment_stops_cleanly_and_resumes(
    moment, group, signum, shards, clean, tmp_path
):
    """SIGINT or SIGTERM to the conversion (or to its whole process group, as Ctrl-C and
    some schedulers do): one line, exit code 128 + the signal, no traceback from any
    process, nothing half-written, and a resume gives the uninterrupted store."""
    out = tmp_path / "int.zarr"
    proc = _start([*shards, str(out), "-j", "2", "-q"], start_new_session=group)
    _at(moment, out, proc)
    assert proc.poll() is None, "the run ended before the signal"
    if group:
        os.killpg(proc.pid, signum)
    else:
        os.kill(proc.pid, signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err
    committed = _committed(out)
    line = INTERRUPTED.format(len(committed))
    if signum == signal.SIGTERM:
        line = line.replace("interrupted", "stopped by SIGTERM")
    assert err.splitlines() == [line]
    assert _leftovers(out) == [] and not Path(lock_path(str(out))).exists()
    assert _recorded(out) == committed  # a part that was committed was also recorded
    if moment == "mid-run":
        assert 0 < len(committed) < N_SHARDS
    summary = convert(shards, str(out), _options(), resume=True)
    assert summary.shards_resumed == len(committed)
    _assert_same_store(clean, out)


_FORKSERVER_UNDER_CTRL_C = """
import os, signal, time
from pathlib import Path
import rasterkit.executors as ex

seen = []
signal.signal(signal.SIGINT, lambda *_: seen.append("SIGINT"))
spawn = ex.mp_forkserver.ensure_running

def spawn_under_ctrl_c():
    os.kill(os.getpid(), signal.SIGINT)
    print("while spawning:", seen)
    spawn()

ex.mp_forkserver.ensure_running = spawn_under_ctrl_c
ex._start_forkserver([])
time.sleep(0.05)
print("afterwards:", seen)
print("blocked here:", signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, set()))
bits = (1 << (signal.SIGINT - 1)) | (1 << (signal.SIGTERM - 1))
status = Path(f"/proc/{ex.mp_forkserver._forkserver._forkserver_pid}/status")
for _ in range(6000):  # the server ignores them once it has imported rasterkit
    fields = dict(line.split(":\\t", 1) for line in status.read_text().splitlines())
    if int(fields["SigIgn"], 16) & bits == bits and not int(fields["SigBlk"], 16) & bits:
        break
    time.sleep(0.01)
print("server ignores:", int(fields["SigIgn"], 16) & bits == bits)
print("server blocks:", bool(int(fields["SigBlk"], 16) & bits))
"""


@linux_only
def test_sigint_while_the_forkserver_starts_reaches_the_handler_afterwards():
    """A Ctrl-C in the moment the forkserver is spawned is not lost (it stays pending and
    reaches the coordinator's handler once the server is spawned), and the server, which
    inherits it blocked, ends up ignoring SIGINT and SIGTERM with neither blocked."""
    run = subprocess.run(
        [sys.executable, "-c", _FORKSERVER_UNDER_CTRL_C],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines() == [
        "while spawning: []",
        "afterwards: ['SIGINT']",
        "blocked here: False",
        "server ignores: True",
        "server blocks: False",
    ]


@pytest.mark.slow
@pytest.mark.parametrize("when", ["after a shard", "before finalize", "during finalize"])
def test_stop_request_in_process_leaves_a_resumable_store(
    when, shards, clean, tmp_path, monkeypatch
):
    out = tmp_path / "stopped.zarr"
    stop = StopRequest()

    def on_shard(result, summary) -> None:
        last = summary.shards_done == len(shards)
        if when == "after a shard" or (when == "before finalize" and last):
            stop.set()

    if when == "during finalize":
        finalize = rk_convert.StoreWriter.finalize

        def stopping_finalize(self):
            stop.set()
            return finalize(self)

        monkeypatch.setattr(rk_convert.StoreWriter, "finalize", stopping_finalize)
    with pytest.raises(ConversionInterrupted) as err:
        convert(shards, str(out), _options(), stop=stop, on_shard=on_shard)
    committed = _committed(out)
    assert err.value.committed == len(committed) and err.value.shards == len(shards)
    assert _leftovers(out) == []
    expect = {"after a shard": 1, "before finalize": len(shards), "during finalize": len(shards)}
    assert len(committed) == expect[when]
    monkeypatch.undo()
    convert(shards, str(out), _options(), resume=True)
    _assert_same_store(clean, out)


@pytest.mark.slow
def test_stop_request_ends_running_worker_tasks_without_committing(shards, clean, tmp_path):
    out = tmp_path / "stopped.zarr"
    stop = StopRequest()
    records = []

    def on_progress(event: dict) -> None:
        records.append(event)
        if not stop.is_set():  # at the first report: the tasks are mid-part
            stop.set()

    with pytest.raises(ConversionInterrupted) as err:
        convert(shards, str(out), _options(), workers=2, stop=stop, on_progress=on_progress)
    assert records and err.value.committed == len(_committed(out)) < len(shards)
    assert _leftovers(out) == [] and _recorded(out) == _committed(out)
    convert(shards, str(out), _options(), resume=True, workers=2)
    _assert_same_store(clean, out)


def test_serial_executor_stops_at_the_next_report():
    stop = StopRequest()
    calls = []

    def task(t: int, report: Callable[[dict], None]) -> int:
        calls.append(t)
        report({"t": t})
        return t

    out = list(SerialExecutor().run(task, [1, 2, 3], lambda e: stop.set(), stop=stop))
    assert out == [] and calls == [1]  # stopped inside the first task, no other started


# --------------------------------------------------------------- OS errors


def _one_error_line(result) -> str:
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1, result.output
    assert len(lines) == 1 and lines[0].startswith("Error: cannot write "), lines
    assert "Errno" not in lines[0] and "Traceback" not in result.output
    return lines[0]


def test_a_file_in_the_way_of_the_output_is_one_line(few_shards, tmp_path):
    runner = CliRunner()
    blocker = tmp_path / "file"
    blocker.write_text("not a store")
    for output in (blocker, blocker / "out.zarr"):
        r = runner.invoke(cli, ["convert", few_shards[0], str(output), "-j", "1", "-q"])
        line = _one_error_line(r)
        assert f"{blocker} is a file, not a directory" in line and str(output) in line
    assert blocker.read_text() == "not a store"


def test_a_read_only_output_directory_is_one_line(few_shards, tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        if os.access(parent, os.W_OK):
            pytest.skip("this user may write into read-only directories (root)")
        out = parent / "out.zarr"
        r = CliRunner().invoke(cli, ["convert", few_shards[0], str(out), "-j", "1", "-q"])
        line = _one_error_line(r)
        assert "permission denied" in line and str(out) in line
    finally:
        parent.chmod(0o755)


def test_disk_full_stops_the_run_in_one_line(few_shards, tmp_path, monkeypatch):
    write = LocalLocation.write
    parts_written = []

    def full_disk(self, key: str, data: bytes) -> None:
        if key.startswith("parts/"):
            parts_written.append(key)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self.path(key))
        write(self, key, data)

    monkeypatch.setattr(LocalLocation, "write", full_disk)
    out = tmp_path / "full.zarr"
    r = CliRunner().invoke(cli, ["convert", *few_shards, str(out), "-j", "1", "-q"])
    line = _one_error_line(r)
    assert "no space left on the device" in line and "rerun with --resume" in line
    assert len({k.split("/")[1] for k in parts_written}) == 1  # stopped at the first shard
    assert not Path(lock_path(str(out))).exists()


def test_os_errors_on_the_output_are_named_in_words(tmp_path):
    from rasterkit_cli.rasterkit import _os_error_message

    out = str(tmp_path / "out.zarr")
    lock = f"{out}.lock"
    cases = [
        (PermissionError(errno.EACCES, "Permission denied", lock), "permission denied"),
        (OSError(errno.EROFS, "Read-only file system", lock), "the file system is read-only"),
        (OSError(errno.ENOSPC, "No space left on device", out), "no space left on the device"),
    ]
    for exc, cause in cases:
        assert _os_error_message(exc, out).startswith(f"cannot write {out}: {cause} (")
    elsewhere = PermissionError(errno.EACCES, "Permission denied", "/etc/womd/a.tfrecord")
    assert _os_error_message(elsewhere, out) == "/etc/womd/a.tfrecord: Permission denied"


@pytest.mark.slow
@pytest.mark.parametrize(
    "signum, group",
    [(signal.SIGINT, False), (signal.SIGINT, True), (signal.SIGTERM, True)],
)
def test_sigint_or_sigterm_during_a_dask_run_stops_cleanly(signum, group, shards, clean, tmp_path):
    """To the command, or to its process group (the local cluster's worker processes
    too: they ignore it, and Dask does not restart them with warnings)."""
    pytest.importorskip("distributed")
    out = tmp_path / "dask.zarr"
    proc = _start([*shards, str(out), "--scheduler", "local:2", "-q"], start_new_session=group)
    _at("mid-run", out, proc)
    assert proc.poll() is None, "the run ended before the signal"
    if group:
        os.killpg(proc.pid, signum)
    else:
        os.kill(proc.pid, signum)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 128 + signum, err
    line = INTERRUPTED.format(len(_committed(out)))
    if signum == signal.SIGTERM:
        line = line.replace("interrupted", "stopped by SIGTERM")
    assert err.splitlines() == [line]
    assert _recorded(out) == _committed(out)
    assert _leftovers(out) == []
    convert(shards, str(out), _options(), resume=True)
    _assert_same_store(clean, out)
