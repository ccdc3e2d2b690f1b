"""TFRecord framing: resolve inputs, stream records, count them, index and read them at
random (:func:`record_offsets`, :func:`read_record_at`), write shards.

Sources are local paths or fsspec URLs; a bad CRC or a truncated record raises
:class:`~rasterkit.errors.CorruptRecordError` naming the source and record index.
Specification (the framing, sources, CRC checks): docs/womd-input.md, "TFRecord
framing".
"""

from __future__ import annotations

import contextlib
import fnmatch
import glob
import hashlib
import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import google_crc32c

from rasterkit.errors import AccessError, CorruptRecordError, RasterkitError

#: File names a directory input contributes (WOMD shards: ``training.tfrecord-00000-of-01000``).
SHARD_PATTERN = "*.tfrecord*"

_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_GLOB_CHARS = frozenset("*?[")
_READ_BUFFER = 1 << 20
_READ_CHUNK = 1 << 26


class NoInputError(RasterkitError, FileNotFoundError):
    """An input path, glob, directory or URL that matches no file."""


class DuplicateInputError(RasterkitError, ValueError):
    """A shard given twice: by two inputs (or one input twice), or as two files of the
    same content (a copy); its scenes would be converted, trained on and predicted
    twice."""


#: Bytes of a shard's start and end that, with its size, tell copies apart.
_DIGEST_BYTES = 1 << 16


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """The TFRecord masked CRC-32C of ``data``."""
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def is_url(source: str | os.PathLike[str]) -> bool:
    """Whether ``source`` names an fsspec URL (``proto://...``) rather than a local path."""
    return "://" in str(source)


def _has_glob(path: str) -> bool:
    return any(c in _GLOB_CHARS for c in path)


def _is_shard_name(name: str) -> bool:
    return not name.startswith(".") and fnmatch.fnmatch(name, SHARD_PATTERN)


def _local_dir_shards(directory: str) -> list[str]:
    with os.scandir(directory) as entries:
        names = [e.name for e in entries if e.is_file() and _is_shard_name(e.name)]
    return [os.path.join(directory, name) for name in sorted(names)]


def _resolve_local(item: str) -> list[str]:
    item = os.path.expanduser(item)
    if _has_glob(item):
        out: list[str] = []
        for match in sorted(glob.glob(item)):
            if os.path.isdir(match):
                out.extend(_local_dir_shards(match))
            elif os.path.isfile(match):
                out.append(match)
        return [os.path.abspath(p) for p in out]
    if os.path.isdir(item):
        return [os.path.abspath(p) for p in _local_dir_shards(item)]
    if os.path.isfile(item):
        return [os.path.abspath(item)]
    return []


def _resolve_url(item: str) -> list[str]:
    import fsspec

    try:
        fs, path = fsspec.core.url_to_fs(item)
        return _expand_url(fs, path)
    except FileNotFoundError:
        return []
    except (ImportError, ValueError) as exc:  # e.g. gcsfs not installed, bad URL
        raise AccessError(f"cannot open {item}: {exc}") from None
    except Exception as exc:  # permissions, credentials, network: never "no match"
        protocol = item.split("://", 1)[0]
        raise AccessError(
            f"cannot access {item}: {type(exc).__name__}: {exc} "
            f"(check your credentials for {protocol}://)"
        ) from None


def _expand_url(fs: Any, path: str) -> list[str]:
    if _has_glob(path):
        matches = sorted(fs.glob(path))
    else:
        fs.info(path)  # FileNotFoundError if absent; other errors say why
        matches = [path]
    out: list[str] = []
    for match in matches:
        if fs.isdir(match):
            files = fs.ls(match, detail=True)
            names = sorted(
                f["name"]
                for f in files
                if f.get("type") == "file"
                and _is_shard_name(f["name"].rstrip("/").rsplit("/", 1)[-1])
            )
            out.extend(names)
        else:
            out.append(match)
    return [fs.unstrip_protocol(p) for p in out]


def _nothing_found(item: str) -> str:
    """Why the input ``item`` gave no shard, in the words a user needs."""
    local = None if is_url(item) or _has_glob(item) else os.path.expanduser(item)
    if local is not None and not os.path.exists(local):
        return f"{item}: no such file or directory"
    if local is not None and os.path.isdir(local):
        return (
            f"{item} is a directory without TFRecord shards (*.tfrecord*) and not a "
            "rasterkit store (no zarr.json)"
        )
    return f"no TFRecord shard matches {item!r}"


def resolve_inputs(inputs: Iterable[str | os.PathLike[str]] | str | os.PathLike[str]) -> list[str]:
    """Expand inputs into a sorted, de-duplicated list of shard paths or URLs.

    Each input may be a file, a directory (its ``*.tfrecord*`` files, not recursive,
    hidden files skipped), a glob, or an fsspec URL of any of those. Local paths come
    back absolute, URLs with their protocol. Raises :class:`NoInputError` naming any
    input that matches nothing (a typo in one of several inputs is never ignored).
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    origin: dict[str, str] = {}  # shard -> the input that gave it
    for raw in inputs:
        item = os.fspath(raw)
        found = _resolve_url(item) if is_url(item) else _resolve_local(item)
        if not found:
            raise NoInputError(_nothing_found(item))
        for shard in found:
            if shard in origin:
                by = (
                    f"by {item!r} twice"
                    if origin[shard] == item
                    else (f"by {origin[shard]!r} and by {item!r}")
                )
                raise DuplicateInputError(f"{shard} is given twice ({by}); give each shard once")
            origin[shard] = item
    shards = sorted(origin)
    _refuse_copies(shards)
    return shards


def _refuse_copies(shards: list[str]) -> None:
    """Raise :class:`DuplicateInputError` naming two shards of the same content. Cheap
    for distinct shards: sizes first; the first and last 64 KiB only where sizes agree;
    the whole bytes only where those agree too (a copy, or a copy damaged inside)."""
    by_size: dict[int, list[str]] = {}
    for shard, size in zip(shards, _sizes(shards)):
        if size is not None:
            by_size.setdefault(size, []).append(shard)
    for size, same in by_size.items():
        if len(same) < 2:
            continue
        seen: dict[bytes, list[str]] = {}
        digests: dict[str, bytes] = {}
        for shard in same:
            candidates = seen.setdefault(_ends(shard, size), [])
            for other in candidates:
                for s in (other, shard):
                    if s not in digests:
                        digests[s] = _digest(s)
                if digests[other] == digests[shard]:
                    raise DuplicateInputError(
                        f"{other} and {shard} hold the same shard ({size} bytes, byte for "
                        "byte): a copy given twice; give it once"
                    )
            candidates.append(shard)


def _sizes(shards: list[str]) -> list[int | None]:
    """Each shard's size in bytes (None where it cannot be told): ``stat`` locally,
    one batched call per file system elsewhere."""
    sizes: dict[str, int | None] = {}
    remote: dict[str, list[str]] = {}
    for shard in shards:
        if is_url(shard):
            remote.setdefault(shard.split("://", 1)[0], []).append(shard)
        else:
            sizes[shard] = os.path.getsize(shard)
    for group in remote.values():
        import fsspec

        fs, _ = fsspec.core.url_to_fs(group[0])
        try:
            got = [int(n) for n in fs.sizes([fs._strip_protocol(p) for p in group])]
        except (OSError, ValueError, TypeError):
            got = [None] * len(group)
        sizes.update(zip(group, got))
    return [sizes[shard] for shard in shards]


def _digest(shard: str) -> bytes:
    """The sha256 of all of ``shard``'s bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open_source(shard) as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.digest()


def _ends(shard: str, size: int) -> bytes:
    """The first and last :data:`_DIGEST_BYTES` bytes of ``shard`` (its whole bytes if it
    is shorter than twice that)."""
    with open_source(shard) as f:
        if size <= 2 * _DIGEST_BYTES:
            return f.read()
        head = f.read(_DIGEST_BYTES)
        f.seek(size - _DIGEST_BYTES)
        return head + f.read(_DIGEST_BYTES)


def open_source(source: str | os.PathLike[str], mode: str = "rb") -> IO[bytes]:
    """Open a local path (buffered) or an fsspec URL as a binary file."""
    source = os.fspath(source)
    if is_url(source):
        import fsspec

        return fsspec.open(source, mode).open()
    if "w" in mode:
        return open(source, mode)
    return open(source, mode, buffering=_READ_BUFFER)


def _read_exact(f: IO[bytes], n: int) -> bytes:
    """``n`` bytes, or fewer at end of file; large reads go in chunks, so a corrupt
    length never makes us allocate more than the file holds."""
    if n <= _READ_CHUNK:
        data = f.read(n)
        if len(data) == n or not data:
            return data
        parts, got = [data], len(data)
    else:
        parts, got = [], 0
    while got < n:  # short reads (network streams) or chunked large reads
        more = f.read(min(n - got, _READ_CHUNK))
        if not more:
            break
        parts.append(more)
        got += len(more)
    return b"".join(parts)


def _record_length(header: bytes, name: str, index: int, check_crc: bool = True) -> int:
    """The payload length a 12-byte record header gives; raises
    :class:`CorruptRecordError` for a short header or (``check_crc``) a bad length CRC.
    At the first record that means the file is not a TFRecord file at all, most likely."""
    hint = " - is it a TFRecord file?" if index == 0 else ""
    if len(header) < 12:
        raise CorruptRecordError(
            f"truncated record header ({len(header)} of 12 bytes){hint}", name, index
        )
    length, length_crc = _HEADER.unpack(header)
    if check_crc and masked_crc32c(header[:8]) != length_crc:
        raise CorruptRecordError(f"bad length CRC (corrupt record header){hint}", name, index)
    return int(length)


def _read_frame(f: IO[bytes], name: str, index: int, check_crc: bool) -> bytes | None:
    """The payload of the record that starts at ``f``'s position, or None at the end of
    the file; raises :class:`CorruptRecordError` (naming ``name`` and ``index``) on a
    truncated record or a bad CRC."""
    header = _read_exact(f, 12)
    if not header:
        return None
    length = _record_length(header, name, index, check_crc)
    payload = _read_exact(f, length)
    if len(payload) < length:
        raise CorruptRecordError(
            f"truncated record payload ({len(payload)} of {length} bytes)", name, index
        )
    footer = _read_exact(f, 4)
    if len(footer) < 4:
        raise CorruptRecordError("truncated record (payload CRC missing)", name, index)
    if check_crc and masked_crc32c(payload) != _FOOTER.unpack(footer)[0]:
        raise CorruptRecordError("bad payload CRC (corrupt record data)", name, index)
    return payload


def _read_frames(f: IO[bytes], name: str, check_crc: bool) -> Iterator[tuple[int, bytes]]:
    index = 0
    while (payload := _read_frame(f, name, index, check_crc)) is not None:
        yield index, payload
        index += 1


def read_record_at(
    f: IO[bytes], offset: int, name: str, index: int, *, check_crc: bool = True
) -> bytes:
    """The payload of record ``index`` of an open shard, which starts at byte ``offset``
    (from :func:`record_offsets`): one seek and one read, CRCs checked. Raises
    :class:`~rasterkit.errors.CorruptRecordError` naming ``name`` and ``index``."""
    f.seek(offset)
    payload = _read_frame(f, name, index, check_crc)
    if payload is None:
        raise CorruptRecordError(f"no record at byte {offset} (end of file)", name, index)
    return payload


def iter_records(
    source: str | os.PathLike[str], *, check_crc: bool = True
) -> Iterator[tuple[int, bytes]]:
    """Stream ``(index, payload)`` of every record of one shard, in file order.

    Raises :class:`~rasterkit.errors.CorruptRecordError` (with the source and record
    index) on a bad CRC or a truncated record; ``check_crc=False`` skips CRC checks
    but still detects truncation.
    """
    name = os.fspath(source)
    with open_source(name) as f:
        yield from _read_frames(f, name, check_crc)


def iter_inputs(
    inputs: Iterable[str | os.PathLike[str]] | str | os.PathLike[str], *, check_crc: bool = True
) -> Iterator[tuple[str, int, bytes]]:
    """Stream ``(source, index, payload)`` over every shard of :func:`resolve_inputs`."""
    for source in resolve_inputs(inputs):
        for index, payload in iter_records(source, check_crc=check_crc):
            yield source, index, payload


def count_records(source: str | os.PathLike[str], *, check_crc: bool = False) -> int:
    """Number of records of one shard.

    Reads only the record headers (verifying their length CRCs) and seeks over the
    payloads, so it is cheap; ``check_crc=True`` reads and verifies the payloads too.
    A truncated shard raises :class:`~rasterkit.errors.CorruptRecordError`.
    """
    name = os.fspath(source)
    if check_crc:
        return sum(1 for _ in iter_records(name, check_crc=True))
    return len(record_offsets(name)) - 1


def record_offsets(source: str | os.PathLike[str]) -> list[int]:
    """The byte offset where each record of one shard starts, then the file size: record
    ``i`` spans ``offsets[i]:offsets[i + 1]`` (``len(offsets) - 1`` records).

    The cheap pass over the framing that random access needs: reads each 12-byte
    header (checking its length CRC) and seeks over the payload; payloads are neither
    read nor parsed. A truncated shard or a bad header raises
    :class:`~rasterkit.errors.CorruptRecordError` naming the record.
    """
    name = os.fspath(source)
    with open_source(name) as f:
        size = f.seek(0, os.SEEK_END)
        f.seek(0)
        offsets = [0]
        offset = 0
        while offset < size:
            index = len(offsets) - 1
            length = _record_length(_read_exact(f, 12), name, index)
            end = offset + 12 + length + 4
            if end > size:
                raise CorruptRecordError(
                    f"truncated record ({size - offset} of {end - offset} bytes)", name, index
                )
            f.seek(end)
            offset = end
            offsets.append(end)
        return offsets


def frame_record(payload: bytes | bytearray | memoryview) -> bytes:
    """One record framed as TFRecord bytes (header, payload, payload CRC)."""
    length = struct.pack("<Q", len(payload))
    return b"".join(
        (
            length,
            _FOOTER.pack(masked_crc32c(length)),
            bytes(payload),
            _FOOTER.pack(masked_crc32c(payload)),
        )
    )


class TFRecordWriter:
    """Writes one TFRecord shard to a local path or an fsspec URL; use as a context manager.

    A local shard is written to the hidden ``.<name>.partial`` next to it and renamed
    into place on a clean close, so a crash never leaves a truncated shard under the
    final name (hidden files are not shard inputs).
    """

    def __init__(self, destination: str | os.PathLike[str]):
        self.destination = os.fspath(destination)
        self._target = self.destination
        if not is_url(self.destination):
            Path(self.destination).parent.mkdir(parents=True, exist_ok=True)
            head, tail = os.path.split(self.destination)
            self._target = os.path.join(head, f".{tail}.partial")
        self._file: IO[bytes] | None = open_source(self._target, "wb")
        self.count = 0

    def write(self, payload: bytes | bytearray | memoryview) -> None:
        """Append one record."""
        if self._file is None:
            raise ValueError(f"TFRecordWriter for {self.destination} is closed")
        length = struct.pack("<Q", len(payload))
        self._file.write(length)
        self._file.write(_FOOTER.pack(masked_crc32c(length)))
        self._file.write(payload)
        self._file.write(_FOOTER.pack(masked_crc32c(payload)))
        self.count += 1

    def close(self) -> None:
        """Flush and close the shard (moving a local shard into place)."""
        if self._file is not None:
            self._file.close()
            self._file = None
            if self._target != self.destination:
                os.replace(self._target, self.destination)

    def abort(self) -> None:
        """Close without publishing: a local partial shard is deleted."""
        if self._file is not None:
            self._file.close()
            self._file = None
            if self._target != self.destination:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(self._target)

    def __enter__(self) -> TFRecordWriter:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_records(
    destination: str | os.PathLike[str], payloads: Iterable[bytes | bytearray | memoryview]
) -> str:
    """Write ``payloads`` as one TFRecord shard; returns the destination."""
    with TFRecordWriter(destination) as writer:
        for payload in payloads:
            writer.write(payload)
    return os.fspath(destination)
