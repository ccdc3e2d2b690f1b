"""What kind of file a path holds, in words, for errors about a file of the wrong kind
(``motioncnn predict --checkpoint metrics.json``): one line saying what the file is and
what was expected, instead of a loader's own paragraph."""

from __future__ import annotations

import os
import zipfile

__all__ = ["file_kind"]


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
