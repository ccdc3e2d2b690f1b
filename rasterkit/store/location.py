"""Where a store lives: a local directory or an fsspec URL.

:class:`Location` gives the writer and the reader the few file operations they need
(read, write, list, remove, rename, sizes) with one code path per kind of storage:
plain ``os`` calls on local paths, fsspec (batched where it can) elsewhere.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Mapping
from typing import Any

import zarr

__all__ = ["Location"]

#: Local paths are committed by renaming a temporary directory. Tests switch this
#: off to exercise the protocol used on object stores (commit marker written last).
_RENAME_LOCAL = True


class Location:
    """Where a store lives: a local directory or an fsspec URL, with the file operations
    the writer and reader need. Holds no open handles until used; picklable."""

    def __init__(self, url: str | os.PathLike[str]):
        text = os.fspath(url)
        protocol = text.split("://", 1)[0] if "://" in text else "file"
        self.url = text
        self.local = protocol in ("file", "local")
        if self.local:
            path = text.split("://", 1)[1] if "://" in text else text
            self.root = os.path.abspath(os.path.expanduser(path))
        else:
            self.root = ""
        #: Whether a part is committed by renaming its temporary directory.
        self.can_rename = self.local and _RENAME_LOCAL
        self._fs: Any = None
        if not self.local:
            self.root = self._fs_and_path()[1]

    def _fs_and_path(self) -> tuple[Any, str]:
        import fsspec

        fs, path = fsspec.core.url_to_fs(self.url)
        self._fs = fs
        return fs, path.rstrip("/")

    @property
    def fs(self) -> Any:
        """The fsspec filesystem (remote stores only)."""
        if self._fs is None:
            self._fs_and_path()
        return self._fs

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_fs"] = None
        return state

    def path(self, key: str) -> str:
        """The full path of ``key`` (a '/'-separated key relative to the store root)."""
        return f"{self.root}/{key}" if key else self.root

    def zarr_store(self, read_only: bool = False) -> Any:
        """A zarr store object rooted at the store."""
        if self.local:
            return zarr.storage.LocalStore(self.root, read_only=read_only)
        return zarr.storage.FsspecStore.from_url(self.url, read_only=read_only)

    def exists(self, key: str) -> bool:
        """Whether ``key`` (a file or a directory) exists."""
        if self.local:
            return os.path.exists(self.path(key))
        return bool(self.fs.exists(self.path(key)))

    def read(self, key: str) -> bytes:
        """The bytes at ``key`` (FileNotFoundError if absent)."""
        if self.local:
            with open(self.path(key), "rb") as f:
                return f.read()
        return bytes(self.fs.cat_file(self.path(key)))

    def read_json(self, key: str) -> Any:
        """The JSON document at ``key``."""
        return json.loads(self.read(key))

    def write_many(self, files: Mapping[str, bytes]) -> None:
        """Write several keys; one batched call on remote file systems."""
        if self.local:
            for key, data in files.items():
                self.write(key, data)
        elif files:
            self.fs.pipe({self.path(k): v for k, v in files.items()})

    def write(self, key: str, data: bytes) -> None:
        """Write ``data`` at ``key``; atomic on local paths (tmp file + rename)."""
        if self.local:
            path = self.path(key)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tmp = f"{path}.{uuid.uuid4().hex[:8]}.partial"
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        else:
            self.fs.pipe_file(self.path(key), data)

    def listdir(self, key: str) -> list[str]:
        """Names (not paths) directly under ``key``; empty if it does not exist."""
        if self.local:
            try:
                return sorted(os.listdir(self.path(key)))
            except FileNotFoundError:
                return []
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
        """Remove ``key`` and everything under it; no error if absent."""
        if self.local:
            path = self.path(key)
            if os.path.isdir(path):
                shutil.rmtree(path, ignore_errors=True)
            elif os.path.exists(path):
                os.remove(path)
            return
        path = self.path(key)
        if self.fs.exists(path):
            self.fs.rm(path, recursive=True)

    def rename(self, src: str, dst: str) -> None:
        """Rename ``src`` to ``dst`` (local paths only: atomic within one file system)."""
        os.replace(self.path(src), self.path(dst))

    def du(self, key: str = "") -> int:
        """Bytes stored under ``key`` (one listing on fsspec, a walk on local paths)."""
        return sum(self.file_sizes(key).values())

    def file_sizes(self, key: str) -> dict[str, int]:
        """Every file under ``key`` as {key relative to ``key``: size in bytes}; one
        listing (``find``) on fsspec, a directory walk on local paths. Empty if
        ``key`` does not exist."""
        out: dict[str, int] = {}
        if self.local:
            base = self.path(key)
            for dirpath, _dirs, files in os.walk(base):
                rel = os.path.relpath(dirpath, base).replace(os.sep, "/")
                for name in files:
                    with contextlib.suppress(FileNotFoundError):
                        size = os.stat(os.path.join(dirpath, name)).st_size
                        out[name if rel == "." else f"{rel}/{name}"] = size
            return out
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

    def count_files(self, key: str = "") -> int:
        """Number of files (objects) under ``key`` (one listing on fsspec)."""
        return len(self.file_sizes(key))
