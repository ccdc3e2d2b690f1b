"""A test file system that behaves like an object store: every request waits a set
latency and is counted by kind.

:class:`LatencyFileSystem` (``latency://``) and :class:`MemoryLatencyFileSystem`
(``latency-memory://``) are for the tests and ``benchmarks/scale.py``; :data:`COUNTS`
holds the requests counted.

Specification: docs/performance.md, "The latency test file system".
"""

from __future__ import annotations

import io
import os
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from fsspec.implementations.local import LocalFileSystem
from fsspec.implementations.memory import MemoryFileSystem
from fsspec.spec import AbstractFileSystem

__all__ = [
    "COUNTS",
    "LatencyFileSystem",
    "MemoryLatencyFileSystem",
    "counts",
    "peak_in_flight",
    "reset_counts",
]

#: Requests made in this process, by kind.
COUNTS: Counter[str] = Counter()
_LOCK = threading.Lock()
_FLIGHT = {"now": 0, "peak": 0}


def counts() -> dict[str, int]:
    """The requests made in this process so far, by kind, with their ``total``."""
    with _LOCK:
        out = dict(COUNTS)
    out["total"] = sum(out.values())
    return out


def peak_in_flight() -> int:
    """The most requests that were waiting at once since the last :func:`reset_counts`
    (above 1 only where requests overlap, i.e. with a latency above 0)."""
    with _LOCK:
        return _FLIGHT["peak"]


def reset_counts() -> None:
    """Forget the requests counted so far (and the peak in flight)."""
    with _LOCK:
        COUNTS.clear()
        _FLIGHT["peak"] = _FLIGHT["now"]


class LatencyFileSystem(AbstractFileSystem):
    """An fsspec file system over the local disk whose requests wait
    :attr:`latency` seconds each and are counted (see the module docstring)."""

    protocol = "latency"
    root_marker = "/"
    #: Seconds each request waits (class-wide; tests and benchmarks set it).
    latency = float(os.environ.get("RASTERKIT_LATENCY_MS", "0") or 0) / 1000
    #: Requests in flight at most in one batched call.
    concurrency = 64
    _pool: ThreadPoolExecutor | None = None
    _pool_pid = 0

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._fs = self._backend()

    def _backend(self) -> AbstractFileSystem:
        return LocalFileSystem()

    # -- requests

    def _request(self, kind: str) -> None:
        with _LOCK:
            COUNTS[kind] += 1
            _FLIGHT["now"] += 1
            _FLIGHT["peak"] = max(_FLIGHT["peak"], _FLIGHT["now"])
        try:
            if self.latency > 0:
                time.sleep(self.latency)
        finally:
            with _LOCK:
                _FLIGHT["now"] -= 1

    @classmethod
    def _executor(cls) -> ThreadPoolExecutor:
        if cls._pool is None or cls._pool_pid != os.getpid():
            cls._pool = ThreadPoolExecutor(cls.concurrency, thread_name_prefix="latency-fs")
            cls._pool_pid = os.getpid()
        return cls._pool

    def _concurrently(self, calls: Iterable[Any]) -> list[Any]:
        """Run the zero-argument ``calls`` in the pool; each result or its exception."""

        def guarded(call: Any) -> Any:
            try:
                return call()
            except Exception as exc:
                return exc

        return list(self._executor().map(guarded, list(calls)))

    # -- listing and metadata

    def ls(self, path: str, detail: bool = True, **kwargs: Any) -> list[Any]:
        self._request("list")
        entries = self._fs.ls(self._strip_protocol(path), detail=True)
        entries = [e for e in entries if not self._hollow(e)]
        return entries if detail else [e["name"] for e in entries]

    def info(self, path: str, **kwargs: Any) -> dict[str, Any]:
        self._request("info")
        path = self._strip_protocol(path)
        if self._hollow(path):
            raise FileNotFoundError(path)
        return self._fs.info(path)

    def find(
        self,
        path: str,
        maxdepth: int | None = None,
        withdirs: bool = False,
        detail: bool = False,
        **kwargs: Any,
    ) -> Any:
        self._request("list")  # one recursive listing, as on a bucket
        found = self._fs.find(
            self._strip_protocol(path), maxdepth=maxdepth, withdirs=False, detail=True
        )
        return found if detail else sorted(found)

    def exists(self, path: str, **kwargs: Any) -> bool:
        try:
            self.info(path)
            return True
        except FileNotFoundError:
            return False

    # -- reads

    def cat_file(
        self, path: str, start: int | None = None, end: int | None = None, **kwargs: Any
    ) -> bytes:
        self._request("read")
        return self._fs.cat_file(self._strip_protocol(path), start=start, end=end)

    def cat(
        self, path: Any, recursive: bool = False, on_error: str = "raise", **kwargs: Any
    ) -> Any:
        if isinstance(path, str) and not recursive and not any(c in path for c in "*?["):
            return self.cat_file(path)
        paths = [path] if isinstance(path, str) else list(path)
        blobs = self._concurrently(lambda p=p: self.cat_file(p) for p in paths)
        out: dict[str, Any] = {}
        for p, blob in zip(paths, blobs):
            if isinstance(blob, Exception):
                if on_error == "raise":
                    raise blob
                if on_error == "omit":
                    continue
            out[p] = blob
        return out

    def cat_ranges(
        self,
        paths: list[str],
        starts: Any,
        ends: Any,
        max_gap: int | None = None,
        on_error: str = "return",
        **kwargs: Any,
    ) -> list[Any]:
        n = len(paths)
        starts = [starts] * n if isinstance(starts, int) or starts is None else list(starts)
        ends = [ends] * n if isinstance(ends, int) or ends is None else list(ends)
        blobs = self._concurrently(
            lambda p=p, s=s, e=e: self.cat_file(p, s, e) for p, s, e in zip(paths, starts, ends)
        )
        if on_error == "raise":
            for blob in blobs:
                if isinstance(blob, Exception):
                    raise blob
        return blobs

    # -- writes and deletes

    def pipe_file(self, path: str, value: bytes, mode: str = "overwrite", **kwargs: Any) -> None:
        path = self._strip_protocol(path)
        if mode == "create" and self._exists_unmetered(path):
            self._request("write")
            raise FileExistsError(path)
        self._request("write")
        self._put(path, bytes(value))

    def pipe(self, path: Any, value: Any = None, **kwargs: Any) -> None:
        items = path if isinstance(path, Mapping) else {path: value}
        errors = [
            e
            for e in self._concurrently(
                lambda p=p, v=v: self.pipe_file(p, v) for p, v in items.items()
            )
            if isinstance(e, Exception)
        ]
        if errors:
            raise errors[0]

    def rm_file(self, path: str) -> None:
        self._request("delete")
        self._fs.rm_file(self._strip_protocol(path))

    def rm(self, path: Any, recursive: bool = False, maxdepth: int | None = None) -> None:
        paths = [path] if isinstance(path, str) else list(path)
        files: list[str] = []
        for p in paths:
            p = self._strip_protocol(p)
            if recursive:
                self._request("list")
                files.extend(self._fs.find(p, withdirs=False))
            if self._exists_unmetered(p) and not self._fs.isdir(p):
                files.append(p)
        files = sorted(set(files))
        if not files and not any(self._exists_unmetered(self._strip_protocol(p)) for p in paths):
            raise FileNotFoundError(paths[0])
        for k in range(0, len(files), 1000):  # a bucket deletes up to 1000 keys a request
            self._request("delete")
            for f in files[k : k + 1000]:
                self._fs.rm_file(f)

    def mkdir(self, path: str, create_parents: bool = True, **kwargs: Any) -> None:
        """No request: a bucket has no directories."""

    def makedirs(self, path: str, exist_ok: bool = False) -> None:
        """No request: a bucket has no directories."""

    def _open(self, path: str, mode: str = "rb", **kwargs: Any) -> Any:
        path = self._strip_protocol(path)
        if "r" in mode:
            return io.BytesIO(self.cat_file(path))
        return _Upload(self, path, exclusive="x" in mode)

    # -- the backend, unmetered

    def _exists_unmetered(self, path: str) -> bool:
        return bool(self._fs.exists(path)) and not self._hollow(path)

    def _put(self, path: str, data: bytes) -> None:
        self._fs.makedirs(self._fs._parent(path), exist_ok=True)
        with self._fs.open(path, "wb") as f:
            f.write(data)

    def _hollow(self, entry: Any) -> bool:
        """Whether ``entry`` (an ``ls`` entry or a path) is a directory with no file
        under it: a bucket has no such thing (a prefix exists only through its keys)."""
        path = entry["name"] if isinstance(entry, dict) else entry
        if not self._fs.isdir(path):
            return False
        if isinstance(self._fs, LocalFileSystem):  # stop at the first file
            return not any(files for _root, _dirs, files in os.walk(path))
        return not self._fs.find(path)


class MemoryLatencyFileSystem(LatencyFileSystem):
    """:class:`LatencyFileSystem` over fsspec's memory file system (``latency-memory://``)."""

    protocol = "latency-memory"

    def _backend(self) -> AbstractFileSystem:
        return MemoryFileSystem()


class _Upload(io.BytesIO):
    """A file opened for writing: one request (the whole object) when closed; an
    ``exclusive`` one (mode ``xb``) is a conditional write that fails if the object
    exists, as on a bucket."""

    def __init__(self, fs: LatencyFileSystem, path: str, exclusive: bool = False):
        super().__init__()
        self._target = (fs, path, "create" if exclusive else "overwrite")

    def close(self) -> None:
        if not self.closed:
            fs, path, mode = self._target
            try:
                fs.pipe_file(path, self.getvalue(), mode=mode)
            finally:
                super().close()
