"""Where a store lives: a local directory or an fsspec URL.

:class:`Location` is the interface: the few file operations the writer and the
reader need (read, write, list, remove, rename, sizes). ``Location(url)`` makes the
implementation the URL needs: :class:`LocalLocation` (plain ``os`` calls on a local
path or ``file://`` URL) or :class:`FsspecLocation` (any other fsspec URL; batched
calls where fsspec has them). Both hold no open handles and pickle.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any

import zarr

__all__ = ["FsspecLocation", "LocalLocation", "Location", "Range", "whole"]

#: A byte range of a store file: (key, start, nbytes); a negative start counts from
#: the end of the file (the last ``-start`` bytes, ``nbytes`` of them); a start of
#: None is the whole file.
Range = tuple[str, "int | None", int]


def whole(key: str) -> Range:
    """The range of all of file ``key``."""
    return key, None, 0


#: Local paths are committed by renaming a temporary directory. Tests switch this
#: off to exercise the protocol used on object stores (commit marker written last).
_RENAME_LOCAL = True


def _is_local(url: str) -> bool:
    return ("://" not in url) or url.split("://", 1)[0] in ("file", "local")


class Location(ABC):
    """Where a store lives, with the file operations the writer and reader need.

    ``Location(url)`` returns a :class:`LocalLocation` or an :class:`FsspecLocation`.
    ``url`` is what was given; ``root`` the path of the store's root on its file
    system; ``local`` whether it is a local path; ``can_rename`` whether a part is
    committed by renaming its temporary directory (local paths).
    """

    url: str
    root: str
    local: bool = False

    def __new__(cls, url: str | os.PathLike[str] | None = None) -> Location:
        if cls is Location:  # the implementation the URL needs
            cls = LocalLocation if _is_local(os.fspath(url or "")) else FsspecLocation
        return super().__new__(cls)

    @property
    def can_rename(self) -> bool:
        """Whether a part is committed by renaming its temporary directory."""
        return False

    def path(self, key: str) -> str:
        """The full path of ``key`` (a '/'-separated key relative to the store root)."""
        return f"{self.root}/{key}" if key else self.root

    def read_json(self, key: str) -> Any:
        """The JSON document at ``key``."""
        return json.loads(self.read(key))

    def du(self, key: str = "") -> int:
        """Bytes stored under ``key`` (one listing on fsspec, a walk on local paths)."""
        return sum(self.file_sizes(key).values())

    def count_files(self, key: str = "") -> int:
        """Number of files (objects) under ``key`` (one listing on fsspec)."""
        return len(self.file_sizes(key))

    @abstractmethod
    def zarr_store(self, read_only: bool = False) -> Any:
        """A zarr store object rooted at the store."""

    @abstractmethod
    def holds_other_files(self) -> bool:
        """Whether the root is a directory with entries in it, which a new store must not
        be written into. Object stores have no directories: always False there (a
        prefix holds nothing until written, and no request is spent on asking)."""

    @abstractmethod
    def contains(self, name: str | os.PathLike[str]) -> bool:
        """Whether the file ``name`` (as an ``OSError`` names it) lies under the root."""

    @abstractmethod
    def exists(self, key: str) -> bool:
        """Whether ``key`` (a file or a directory) exists."""

    @abstractmethod
    def read(self, key: str) -> bytes:
        """The bytes at ``key`` (FileNotFoundError if absent)."""

    @abstractmethod
    def write(self, key: str, data: bytes) -> None:
        """Write ``data`` at ``key`` (whole; atomically on local paths)."""

    @abstractmethod
    def write_many(self, files: Mapping[str, bytes]) -> None:
        """Write several keys (one batched call on fsspec)."""

    @abstractmethod
    def listdir(self, key: str) -> list[str]:
        """Names (not paths) directly under ``key``; empty if it does not exist."""

    @abstractmethod
    def remove(self, key: str) -> None:
        """Remove ``key`` and everything under it; no error if absent."""

    @abstractmethod
    def rename(self, src: str, dst: str) -> None:
        """Rename ``src`` to ``dst`` (where :attr:`can_rename`)."""

    @abstractmethod
    def file_sizes(self, key: str) -> dict[str, int]:
        """Every file under ``key`` as {key relative to ``key``: size in bytes}; empty
        if ``key`` does not exist."""

    @abstractmethod
    def read_each(self, keys: list[str]) -> list[Any]:
        """The bytes of each key, or the exception reading it raised
        (FileNotFoundError where absent): one concurrent ``cat`` on fsspec."""

    @abstractmethod
    def read_ranges(self, ranges: Sequence[Range], files: Any = None) -> list[Any]:
        """The bytes of each :data:`Range`, or the exception reading it raised:
        positional reads through ``files`` (an ``OpenFiles`` descriptor cache) on local
        storage, one concurrent ``cat_ranges`` on fsspec (latency overlaps)."""


class LocalLocation(Location):
    """A store on a local file system (a path or a ``file://`` URL)."""

    local = True

    def __init__(self, url: str | os.PathLike[str]):
        text = os.fspath(url)
        self.url = text
        path = text.split("://", 1)[1] if "://" in text else text
        self.root = os.path.abspath(os.path.expanduser(path))

    @property
    def can_rename(self) -> bool:
        return _RENAME_LOCAL

    def zarr_store(self, read_only: bool = False) -> Any:
        return zarr.storage.LocalStore(self.root, read_only=read_only)

    def holds_other_files(self) -> bool:
        return os.path.isdir(self.root) and bool(os.listdir(self.root))

    def contains(self, name: str | os.PathLike[str]) -> bool:
        return os.path.abspath(os.fspath(name)).startswith(self.root)

    def exists(self, key: str) -> bool:
        return os.path.exists(self.path(key))

    def read(self, key: str) -> bytes:
        with open(self.path(key), "rb") as f:
            return f.read()

    def write(self, key: str, data: bytes) -> None:
        """Write ``data`` at ``key`` atomically (a temporary file renamed into place)."""
        path = self.path(key)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{uuid.uuid4().hex[:8]}.partial"
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)

    def write_many(self, files: Mapping[str, bytes]) -> None:
        for key, data in files.items():
            self.write(key, data)

    def listdir(self, key: str) -> list[str]:
        try:
            return sorted(os.listdir(self.path(key)))
        except FileNotFoundError:
            return []

    def remove(self, key: str) -> None:
        path = self.path(key)
        if os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)
        elif os.path.exists(path):
            os.remove(path)

    def rename(self, src: str, dst: str) -> None:
        """Rename ``src`` to ``dst`` (atomic within one file system)."""
        os.replace(self.path(src), self.path(dst))

    def file_sizes(self, key: str) -> dict[str, int]:
        """A directory walk."""
        out: dict[str, int] = {}
        base = self.path(key)
        for dirpath, _dirs, files in os.walk(base):
            rel = os.path.relpath(dirpath, base).replace(os.sep, "/")
            for name in files:
                with contextlib.suppress(FileNotFoundError):
                    size = os.stat(os.path.join(dirpath, name)).st_size
                    out[name if rel == "." else f"{rel}/{name}"] = size
        return out

    def read_each(self, keys: list[str]) -> list[Any]:
        out: list[Any] = []
        for key in keys:
            try:
                out.append(self.read(key))
            except OSError as exc:
                out.append(exc)
        return out

    def read_ranges(self, ranges: Sequence[Range], files: Any = None) -> list[Any]:
        out: list[Any] = []
        for key, start, nbytes in ranges:
            try:
                out.append(self.read(key) if start is None else files.pread(key, nbytes, start))
            except Exception as exc:
                out.append(exc)
        return out


class FsspecLocation(Location):
    """A store behind an fsspec URL (an object store, ``memory://``, ...): no rename,
    batched reads and writes where fsspec has them."""

    def __init__(self, url: str | os.PathLike[str]):
        self.url = os.fspath(url)
        self._fs: Any = None
        self.root = self._fs_and_path()[1]

    def _fs_and_path(self) -> tuple[Any, str]:
        import fsspec

        fs, path = fsspec.core.url_to_fs(self.url)
        self._fs = fs
        return fs, path.rstrip("/")

    @property
    def fs(self) -> Any:
        """The fsspec file system."""
        if self._fs is None:
            self._fs_and_path()
        return self._fs

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_fs"] = None
        return state

    def zarr_store(self, read_only: bool = False) -> Any:
        return zarr.storage.FsspecStore.from_url(self.url, read_only=read_only)

    def holds_other_files(self) -> bool:
        return False

    def contains(self, name: str | os.PathLike[str]) -> bool:
        return self.root in os.fspath(name)

    def exists(self, key: str) -> bool:
        return bool(self.fs.exists(self.path(key)))

    def read(self, key: str) -> bytes:
        return bytes(self.fs.cat_file(self.path(key)))

    def write(self, key: str, data: bytes) -> None:
        """One object PUT."""
        self.fs.pipe_file(self.path(key), data)

    def write_many(self, files: Mapping[str, bytes]) -> None:
        if files:
            self.fs.pipe({self.path(k): v for k, v in files.items()})

    def listdir(self, key: str) -> list[str]:
        base = self.path(key).rstrip("/")
        try:
            entries = self.fs.ls(base, detail=False)
        except FileNotFoundError:
            return []
        names = set()
        for entry in entries:
            path = str(entry).rstrip("/")
            if path.lstrip("/") == base.lstrip("/"):
                continue
            names.add(path.rsplit("/", 1)[-1])
        return sorted(n for n in names if n)

    def remove(self, key: str) -> None:
        path = self.path(key)
        if self.fs.exists(path):
            self.fs.rm(path, recursive=True)

    def rename(self, src: str, dst: str) -> None:
        raise NotImplementedError(f"{self.url}: an fsspec store is committed without rename")

    def file_sizes(self, key: str) -> dict[str, int]:
        """One listing (``find``)."""
        out: dict[str, int] = {}
        base = self.path(key).rstrip("/")
        try:
            found = self.fs.find(base, detail=True)
        except FileNotFoundError:
            return out
        strip = base.lstrip("/") + "/"
        for path, info in found.items():
            rel = str(path).lstrip("/")
            if rel.startswith(strip) and info.get("type", "file") == "file":
                out[rel[len(strip) :]] = int(info.get("size") or 0)
        return out

    def read_each(self, keys: list[str]) -> list[Any]:
        if not keys:
            return []
        paths = [self.path(k) for k in keys]
        try:
            blobs = self.fs.cat(paths, on_error="return")
        except FileNotFoundError:  # every path absent
            blobs = {}
        strip = self.fs._strip_protocol
        found = {strip(str(p)): b for p, b in blobs.items()}
        out: list[Any] = []
        for path in paths:
            blob = found.get(strip(path), FileNotFoundError(path))
            out.append(blob if isinstance(blob, BaseException) else bytes(blob))
        return out

    def read_ranges(self, ranges: Sequence[Range], files: Any = None) -> list[Any]:
        if not ranges:
            return []
        paths = [self.path(key) for key, _, _ in ranges]
        starts = [start for _, start, _ in ranges]
        ends = [None if s is None or s < 0 else s + n for _, s, n in ranges]
        try:
            blobs = self.fs.cat_ranges(paths, starts, ends, on_error="return")
        except Exception as exc:  # a file system that raises for the batch
            return [exc] * len(ranges)
        return [b if isinstance(b, BaseException) else bytes(b) for b in blobs]
