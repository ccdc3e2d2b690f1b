"""One writer per store: the lock a conversion holds on its output while it runs.

The lock file is ``OUTPUT.zarr.lock`` beside the store (``.rasterkit.lock`` inside a
store at a bucket's root); a second conversion is refused with :class:`StoreLockedError`.
``flock`` on local paths; elsewhere an exclusive create, a heartbeat every
:data:`HEARTBEAT_SECONDS` and takeover after :data:`STALE_SECONDS`.

Specification: docs/store-format.md, "The writer's lock".
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import logging
import os
import shlex
import socket
import sys
import threading
import uuid
from dataclasses import asdict, dataclass, replace
from typing import Any

from rasterkit.errors import StoreError
from rasterkit.store.location import Location

try:
    import fcntl
except ImportError:  # pragma: no cover - not on Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["LockInfo", "StoreLock", "StoreLockedError", "lock_path", "read_lock"]

log = logging.getLogger("rasterkit.store.lock")

#: Seconds between rewrites of a lock that the kernel does not hold (object stores).
HEARTBEAT_SECONDS = 30.0
#: Seconds without a rewrite after which such a lock is stale.
STALE_SECONDS = 300.0

#: At most this many characters of the holder's command line appear in messages.
_COMMAND_SHOWN = 160
#: flock errors that mean "this file system cannot lock": fall back to O_EXCL.
_NO_FLOCK = {errno.ENOLCK, errno.EINVAL, getattr(errno, "EOPNOTSUPP", -1), errno.ENOTSUP}


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.timezone.utc)


def _iso(t: _dt.datetime) -> str:
    return t.isoformat(timespec="seconds")


@dataclass(frozen=True)
class LockInfo:
    """Who holds a store's lock: what the lock file says."""

    host: str
    pid: int
    started: str
    command: str
    token: str
    refreshed: str | None = None

    @classmethod
    def current(cls, command: str | None = None) -> LockInfo:
        """This process, as a new lock's holder (``command`` defaults to ``sys.argv``)."""
        return cls(
            host=socket.gethostname(),
            pid=os.getpid(),
            started=_iso(_now()),
            command=command if command is not None else shlex.join(sys.argv or ["python"]),
            token=uuid.uuid4().hex,
        )

    @classmethod
    def parse(cls, data: bytes | str) -> LockInfo | None:
        """The lock described by ``data``; None if it is empty or not a lock."""
        try:
            d = json.loads(data)
            return cls(
                host=str(d["host"]),
                pid=int(d["pid"]),
                started=str(d["started"]),
                command=str(d.get("command", "")),
                token=str(d.get("token", "")),
                refreshed=d.get("refreshed"),
            )
        except (ValueError, TypeError, KeyError):
            return None

    def to_bytes(self) -> bytes:
        """The lock file's content."""
        return (json.dumps(asdict(self), indent=1) + "\n").encode()

    def describe(self) -> str:
        """One line: pid, host, start time, command (its end cut if long)."""
        command = self.command
        if len(command) > _COMMAND_SHOWN:
            command = command[: _COMMAND_SHOWN - 4].rstrip() + " ..."
        return f"pid {self.pid} on {self.host}, started {self.started}: {command}"

    def alive(self) -> bool | None:
        """Whether the holder still runs: known only on its own host (None elsewhere)."""
        if self.host != socket.gethostname():
            return None
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # another user's process
            return True
        return True

    def stale(self, now: _dt.datetime | None = None) -> bool:
        """Whether a lock the kernel does not hold is left over: its holder is a dead
        process on this host, or it was not refreshed for :data:`STALE_SECONDS`."""
        alive = self.alive()
        if alive is not None:
            return not alive
        try:
            last = _dt.datetime.fromisoformat(self.refreshed or self.started)
        except ValueError:
            return True
        return ((now or _now()) - last).total_seconds() > STALE_SECONDS


class StoreLockedError(StoreError):
    """The store is being written by another conversion (``holder``, if known)."""

    def __init__(self, store: str, holder: LockInfo | None, path: str, kernel: bool) -> None:
        self.store = store
        self.holder = holder
        self.path = path
        who = holder.describe() if holder is not None else "one that is starting"
        message = (
            f"{store} is being written by another conversion ({who}); wait for it to "
            "finish or stop it, then rerun"
        )
        if not kernel:
            message += f" (if it is not running any more, remove the lock {path})"
        super().__init__(message)


class _LockFile:
    """The lock's file, read and written the way its storage allows (see the module):
    :class:`_LocalLockFile` on a local file system (it can be ``flock``-ed),
    :class:`_FsspecLockFile` elsewhere. :func:`_lock_file` picks the one."""

    @property
    def can_flock(self) -> bool:
        """Whether the kernel can hold this file's lock (``flock``)."""
        return False

    def __init__(self, path: str) -> None:
        self.path = path

    def read(self) -> bytes:
        """The file's bytes; FileNotFoundError if there is none."""
        raise NotImplementedError

    def create(self, data: bytes) -> bool:
        """Write ``data`` unless the file exists; whether it was written."""
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        """Replace the file's content with ``data``."""
        raise NotImplementedError

    def remove(self) -> None:
        """Remove the file (FileNotFoundError if it is gone)."""
        raise NotImplementedError


class _LocalLockFile(_LockFile):
    @property
    def can_flock(self) -> bool:
        return fcntl is not None

    def read(self) -> bytes:
        with open(self.path, "rb") as f:
            return f.read()

    def create(self, data: bytes) -> bool:
        os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        try:
            os.write(fd, data)
        finally:
            os.close(fd)
        return True

    def write(self, data: bytes) -> None:
        tmp = f"{self.path}.{uuid.uuid4().hex[:8]}.partial"
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, self.path)

    def remove(self) -> None:
        os.remove(self.path)


class _FsspecLockFile(_LockFile):
    def __init__(self, path: str, fs: Any) -> None:
        super().__init__(path)
        self.fs = fs

    def read(self) -> bytes:
        return self.fs.cat_file(self.path)

    def create(self, data: bytes) -> bool:
        """Atomic where the file system creates exclusively (``mode="xb"``: memory, and
        conditional writes on s3fs, gcsfs, adlfs); elsewhere "absent, then written". The
        caller reads it back: a run whose token is not there lost a race (or an
        exclusive create that was not one)."""
        if self.fs.exists(self.path):
            return False
        try:
            with self.fs.open(self.path, "xb") as f:
                f.write(data)
        except FileExistsError:
            return False
        except (NotImplementedError, ValueError, TypeError):  # no exclusive create here
            self.fs.pipe_file(self.path, data)
        return True

    def write(self, data: bytes) -> None:
        self.fs.pipe_file(self.path, data)

    def remove(self) -> None:
        self.fs.rm(self.path)


def _lock_file(store_url: str | os.PathLike[str]) -> _LockFile:
    """The lock file of the store at ``store_url``: beside the store (``OUTPUT.lock``),
    or the key ``.rasterkit.lock`` inside a store at the root of a bucket."""
    loc = Location(store_url)
    if loc.local:
        return _LocalLockFile(loc.root.rstrip(os.sep) + ".lock")
    root = loc.root.rstrip("/")
    at_bucket_root = "/" not in root.strip("/")
    return _FsspecLockFile(f"{root}/.rasterkit.lock" if at_bucket_root else root + ".lock", loc.fs)


def lock_path(store_url: str | os.PathLike[str]) -> str:
    """Where the lock of the store at ``store_url`` lives: a local path, or a path on
    the store's fsspec file system."""
    return _lock_file(store_url).path


def read_lock(store_url: str | os.PathLike[str]) -> LockInfo | None:
    """What the lock file of the store says; None if there is none. (On a local path, a
    file left by a run that was killed still reads; :class:`StoreLock` knows better.)"""
    try:
        return LockInfo.parse(_lock_file(store_url).read())
    except FileNotFoundError:
        return None


def _read_fd(fd: int) -> bytes:
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while chunk := os.read(fd, 65536):
        chunks.append(chunk)
    return b"".join(chunks)


def _same_file(fd: int, path: str) -> bool:
    """Whether ``path`` still names the file open as ``fd`` (a releasing run may have
    removed it after we opened it)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    own = os.fstat(fd)
    return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


class _NoFlock(Exception):
    """The file system cannot ``flock``."""


class StoreLock:
    """The lock of the store at ``store_url`` for this process (see the module).

    Use as a context manager, or :meth:`acquire` / :meth:`release`. :meth:`acquire`
    raises :class:`StoreLockedError` if another conversion holds it, ``OSError`` if the
    lock cannot be written (e.g. the output's directory is read-only). ``taken_over`` is
    the left-over lock of a dead run that this one replaced, if any.
    """

    def __init__(self, store_url: str | os.PathLike[str], *, command: str | None = None):
        self.store = os.fspath(store_url)
        self.info = LockInfo.current(command)
        self._file = _lock_file(store_url)
        self.path = self._file.path
        self.taken_over: LockInfo | None = None
        self.kernel = False  # whether the kernel holds it (flock)
        self._fd: int | None = None
        self._held = False
        self._stop_beat = threading.Event()
        self._beat: threading.Thread | None = None

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def acquire(self) -> StoreLock:
        """Take the lock (see the class)."""
        if self._held:
            return self
        try:
            if not self._file.can_flock:
                raise _NoFlock
            os.makedirs(os.path.dirname(self.path) or ".", exist_ok=True)
            self._acquire_flock()
        except _NoFlock:
            self._acquire_exclusive()
        self._held = True
        if self.taken_over is not None:
            log.warning(
                "%s: taking over the lock of a conversion that is not running any more (%s)",
                self.store,
                self.taken_over.describe(),
            )
        if not self.kernel:
            self._start_heartbeat()
        return self

    def _acquire_flock(self) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = LockInfo.parse(_read_fd(fd))
                os.close(fd)
                raise StoreLockedError(self.store, holder, self.path, kernel=True) from None
            except OSError as exc:
                os.close(fd)
                if exc.errno in _NO_FLOCK:
                    raise _NoFlock from exc
                raise
            if not _same_file(fd, self.path):
                os.close(fd)
                continue
            self.taken_over = LockInfo.parse(_read_fd(fd))  # left by a run that died
            os.ftruncate(fd, 0)
            os.pwrite(fd, self.info.to_bytes(), 0)
            os.fsync(fd)
            self._fd = fd
            self.kernel = True
            return

    def _acquire_exclusive(self) -> None:
        """Create the lock file unless a live lock exists; a stale one is replaced. The
        file is read back after it is created: a run whose token is not there lost a
        race."""
        for _ in range(3):
            if self._file.create(self.info.to_bytes()):
                back = LockInfo.parse(self._file.read())
                if back is None or back.token != self.info.token:  # another run wrote it
                    raise StoreLockedError(self.store, back, self.path, kernel=False)
                return
            holder = self._read_existing()
            if holder is not None and not holder.stale():
                raise StoreLockedError(self.store, holder, self.path, kernel=False)
            self.taken_over = holder
            self._remove_file()
        raise StoreLockedError(self.store, None, self.path, kernel=False)

    def _read_existing(self) -> LockInfo | None:
        with contextlib.suppress(FileNotFoundError):
            return LockInfo.parse(self._file.read())
        return None

    def _remove_file(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self._file.remove()

    def _start_heartbeat(self) -> None:
        self._stop_beat.clear()
        self._beat = threading.Thread(
            target=self._heartbeat, name="rasterkit-store-lock", daemon=True
        )
        self._beat.start()

    def _heartbeat(self) -> None:
        """Rewrite the lock every :data:`HEARTBEAT_SECONDS` while it is held."""
        while not self._stop_beat.wait(HEARTBEAT_SECONDS):
            try:
                self._file.write(replace(self.info, refreshed=_iso(_now())).to_bytes())
            except OSError as exc:
                log.warning("%s: could not refresh the lock %s: %s", self.store, self.path, exc)

    def _still_ours(self) -> bool:
        try:
            holder = self._read_existing()
        except OSError:
            return False
        return holder is not None and holder.token == self.info.token

    def release(self) -> None:
        """Give the lock up and remove its file (only if it is still this one's)."""
        if not self._held:
            return
        self._held = False
        self._stop_beat.set()
        if self._beat is not None:
            self._beat.join()
            self._beat = None
        if self._fd is not None:
            fd, self._fd = self._fd, None
            with contextlib.suppress(OSError):
                if _same_file(fd, self.path):
                    os.remove(self.path)  # before unlocking: a waiter then retries
            os.close(fd)
        elif self._still_ours():
            with contextlib.suppress(OSError):
                self._remove_file()
