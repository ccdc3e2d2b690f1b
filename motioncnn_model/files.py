"""Files the model package writes and reads: atomic, durable writes (checkpoints, run
logs, predictions), and what kind of file a path holds, in words, for errors about a
file of the wrong kind (``motioncnn predict --checkpoint metrics.json``: one line
saying what the file is and what was expected, instead of a loader's own paragraph)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable
from typing import IO, Any

__all__ = ["atomic_link", "atomic_write", "atomic_write_bytes", "file_kind"]


def _fsync_dir(directory: str) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _tmp_in(path: str) -> tuple[int, str]:
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    return tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any]) -> None:
    """Run ``write(file)`` on a temporary file beside ``path``, fsync it, and rename it
    into place (the directory is fsynced too): readers see the old or the new file."""
    path = os.fspath(path)
    fd, tmp = _tmp_in(path)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(os.path.dirname(os.path.abspath(path)))


def atomic_write_bytes(data: bytes, path: str | os.PathLike[str]) -> None:
    """Write ``data`` to ``path`` atomically and durably."""
    atomic_write(path, lambda f: f.write(data))


def atomic_link(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Make ``dst`` a complete copy of ``src`` atomically: a hard link to the same file
    (``src`` later replaced by :func:`atomic_save` leaves ``dst`` untouched), or a copy
    where links are not supported."""
    src, dst = os.fspath(src), os.fspath(dst)
    directory = os.path.dirname(os.path.abspath(dst))
    tmp = os.path.join(directory, f".{os.path.basename(dst)}.{os.getpid()}.link.tmp")
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    os.replace(tmp, dst)
    _fsync_dir(directory)


def file_kind(path: str | os.PathLike[str]) -> str:
    """The kind of the file at ``path`` from its first bytes: ``"a JSON file"``, ``"a
    NumPy .npz archive"``, ``"a PyTorch file"``, ``"a directory"``, ...; ``"a file"``
    where it is none of those it knows."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return "a directory"
    try:
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError:
        return "an unreadable file"
    text = head.lstrip()
    if not head:
        return "an empty file"
    if text[:1] in (b"{", b"["):
        return "a JSON file"
    if head.startswith(b"PK\x03\x04"):
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            return "a damaged zip archive"
        if names and all(n.endswith(".npy") for n in names):
            return "a NumPy .npz archive"
        if any(n.endswith("data.pkl") for n in names):
            return "a PyTorch file"
        return "a zip archive"
    if head.startswith(b"\x93NUMPY"):
        return "a NumPy .npy array"
    if head.startswith(b"\x1f\x8b"):
        return "a gzip file (a .tar.gz?)"
    if head.startswith(b"\x80"):
        return "a pickle"
    try:
        head.decode("utf-8")
        return "a text file"
    except UnicodeDecodeError:
        return "a binary file"
