"""Reading one committed part: its small fields, scenes and rasters.

:class:`PartReader` is the per-part handle the reader (:class:`~rasterkit.store.Store`)
keeps; its :class:`PartRasters` reads rasters straight from the shard files with the
direct decoder (:mod:`rasterkit.store.chunks`), local files through the store-wide
:class:`OpenFiles` cache of descriptors. Whatever is missing or does not decode raises
:class:`~rasterkit.store.open_checks.DamagedStoreError`.

Specification: docs/store-format.md, "Reading" and "Damage: what open, reads and verify
check".
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import zarr

from rasterkit.errors import StoreError
from rasterkit.store.chunks import ShardedRaster
from rasterkit.store.format import (
    MAX_U64,
    PART_ARRAYS,
    PARTS_GROUP,
    RECORD_ARRAYS,
    SHARDED_SCENE_FIELDS,
    SMALL_DECODER,
    PartInfo,
    layout_dtype,
    part_meta_key,
    unpack_records,
)
from rasterkit.store.location import Location, Range
from rasterkit.store.open_checks import DamagedStoreError, check_marker, chunk_keys, lost_files

__all__ = ["OpenFiles", "PartRasters", "PartReader"]


class OpenFiles(OrderedDict[str, int]):
    """Read-only file descriptors of a local store's files by key, least recently used
    first; at most ``size`` stay open. Reads are positional (``os.pread``) and take a
    lock, so threads may share it."""

    def __init__(self, loc: Location, size: int = 64):
        super().__init__()
        self._loc = loc
        self._size = size
        self._lock = threading.Lock()

    def _fd(self, key: str) -> int:
        fd = self.get(key)
        if fd is not None:
            self.move_to_end(key)
            return fd
        fd = os.open(self._loc.path(key), os.O_RDONLY)
        self[key] = fd
        while len(self) > self._size:
            _, old = self.popitem(last=False)
            os.close(old)
        return fd

    def pread(self, key: str, nbytes: int, offset: int) -> bytes:
        """``nbytes`` bytes of file ``key`` from ``offset``; a negative ``offset``
        counts from the end of the file."""
        with self._lock:
            fd = self._fd(key)
            if offset < 0:
                size = os.fstat(fd).st_size
                if size + offset < 0:
                    raise StoreError(
                        f"{key}: {size} bytes, shorter than the {-offset} bytes read from "
                        "its end (truncated)"
                    )
                offset += size
            return os.pread(fd, nbytes, offset)

    def close(self) -> None:
        """Close every descriptor (reading again re-opens them)."""
        with self._lock:
            for fd in self.values():
                with contextlib.suppress(OSError):
                    os.close(fd)
            self.clear()


def damaged(where: str, exc: BaseException) -> DamagedStoreError:
    """A :class:`DamagedStoreError` saying what at ``where`` failed, from ``exc``."""
    if isinstance(exc, DamagedStoreError):
        return exc
    reason = str(exc) if isinstance(exc, StoreError) else f"{type(exc).__name__}: {exc}"
    return DamagedStoreError(f"{where}: {reason}")


class PartRasters:
    """The raster array of one committed part: where each sample's inner chunk lies
    and how it decodes.

    :attr:`shards` is the direct decoder's layout (from ``meta``, the array's
    ``zarr.json``), or None (``meta`` None) where rasters are read through zarr from
    the array ``zarr_array()`` returns. With the layout, the store reads rasters in
    batches: :meth:`index_range` of each shard whose index is not known yet, given
    back to :meth:`set_index`, then :meth:`chunk_range` of each sample, whose bytes
    :meth:`decode` decodes. A shard index or chunk that is missing, short or does
    not decode raises :class:`DamagedStoreError` naming the shard.
    """

    def __init__(
        self,
        loc: Location,
        files: OpenFiles,
        prefix: str,
        meta: Mapping[str, Any] | None,
        zarr_array: Callable[[], Any],
    ):
        self._loc = loc
        self._files = files
        self._prefix = prefix
        self._zarr_array = zarr_array
        self._indices: dict[int, np.ndarray] = {}
        #: The direct decoder's layout (from ``meta``), or None: read through zarr.
        self.shards = None if meta is None else ShardedRaster(meta, prefix)

    def read_zarr(self, local: Sequence[int], out: np.ndarray) -> None:
        """Samples ``local`` through zarr indexing (``direct`` off)."""
        arr = self._zarr_array()
        for k, j in enumerate(local):
            try:
                out[k] = arr[j]
            except Exception as exc:
                raise damaged(f"{self._where(j)} does not decode", exc) from exc

    def _where(self, j: int) -> str:
        """Where sample ``j`` lies, for messages: the store, the array, the shard."""
        if self.shards is None:
            return f"{self._loc.url}: {self._prefix} sample {j}"
        shard = j // self.shards.per_shard
        return f"{self._loc.url}: {self.shards.shard_key(shard)} (sample {j})"

    def decode(self, j: int, blob: bytes | None, out: np.ndarray) -> None:
        """Decode sample ``j``'s chunk ``blob`` (None: empty, the fill value) into
        ``out``, or say where it failed."""
        assert self.shards is not None
        if blob is None:
            out[...] = self.shards.fill_value
            return
        try:
            self.shards.decode_into(blob, out)
        except Exception as exc:
            raise damaged(f"{self._where(j)} does not decode", exc) from exc

    def _unreadable(self, where: str, key: str, exc: BaseException) -> DamagedStoreError:
        """The error for shard file ``key`` that could not be read: missing, or ``exc``."""
        if isinstance(exc, (FileNotFoundError, NotADirectoryError)):
            _parts, part, within = key.split("/", 2)
            return lost_files(self._loc, part, [within])
        return damaged(f"{where} cannot be read", exc)

    def checked(self, j: int, r: Range, blob: Any) -> bytes:
        """``blob``, the bytes read for sample ``j``'s chunk ``r``, or the error that
        says why they are not all there."""
        if isinstance(blob, BaseException):
            raise self._unreadable(self._where(j), r[0], blob)
        if len(blob) != r[2]:
            raise DamagedStoreError(
                f"{self._loc.url}: {r[0]}: {len(blob)} bytes at offset {r[1]} where the "
                f"shard index says {r[2]} (truncated shard)"
            )
        return blob

    def missing_indices(self, local: Sequence[int]) -> list[int]:
        """The shards of samples ``local`` whose index is not read yet."""
        assert self.shards is not None
        per = self.shards.per_shard
        return sorted({j // per for j in local} - set(self._indices))

    def index_range(self, shard: int) -> Range:
        """Where shard ``shard``'s index lies (its last, or first, bytes)."""
        layout = self.shards
        assert layout is not None
        size = layout.index_size
        return layout.shard_key(shard), (-size if layout.index_at_end else 0), size

    def set_index(self, shard: int, blob: Any) -> None:
        """Parse and keep shard ``shard``'s index from the bytes read at
        :meth:`index_range` (or the error reading them raised)."""
        assert self.shards is not None
        where = f"{self._loc.url}: {self.shards.shard_key(shard)}"
        if isinstance(blob, BaseException):
            raise self._unreadable(where, self.shards.shard_key(shard), blob)
        try:
            self._indices[shard] = self.shards.parse_index(bytes(blob))
        except Exception as exc:
            raise damaged(f"{where}: its shard index is unreadable", exc) from exc

    def chunk_range(self, j: int) -> Range | None:
        """(shard key, offset, nbytes) of sample ``j``'s inner chunk; None if empty.
        Its shard's index must be known (:meth:`set_index`)."""
        assert self.shards is not None
        shard, k = divmod(j, self.shards.per_shard)
        offset, nbytes = self._indices[shard][k]
        if offset == MAX_U64 and nbytes == MAX_U64:
            return None
        return self.shards.shard_key(shard), int(offset), int(nbytes)


class PartReader:
    """One committed part, read: its small fields (the two record objects, fetched
    with the part's commit marker on first use and cached), blocks of its sharded
    per-scene ground truth, and its :attr:`rasters`.

    ``raster_meta`` is the ``zarr.json`` its raster array has (the reader derives it
    from the root attributes, so reading a raster costs no metadata request); with
    ``direct`` off, rasters are read through zarr from the array on storage.
    """

    def __init__(
        self,
        loc: Location,
        files: OpenFiles,
        info: PartInfo,
        direct: bool,
        raster_meta: dict[str, Any],
        dims: dict[str, int],
    ):
        self.info = info
        self._loc = loc
        self._files = files
        self._direct = direct
        self._raster_meta = raster_meta
        self._dims = dims
        self._prefix = f"{PARTS_GROUP}/{info.name}"
        self._zstore: Any = None
        self._fields: dict[str, np.ndarray] | None = None
        self._scenes: dict[str, np.ndarray] | None = None
        self._rasters: PartRasters | None = None
        #: Samples per raster shard (the raster array's chunk grid).
        self._shard_samples = int(raster_meta["chunk_grid"]["configuration"]["chunk_shape"][0])
        self._arrays: dict[str, Any] = {}  # zarr arrays opened (their chunks all there)

    @property
    def url(self) -> str:
        """The store's path or URL."""
        return self._loc.url

    @property
    def loaded(self) -> bool:
        """Whether the small fields are read."""
        return self._fields is not None

    def first_keys(self) -> list[str]:
        """The store keys a first read fetches (at once): the commit marker and the
        record chunks of the small fields (none for an empty level)."""
        keys = [part_meta_key(self.info.name)]
        for level, (array, _names) in RECORD_ARRAYS.items():
            if self._length(level):
                keys.append(f"{self._prefix}/{array}/{chunk_keys(array, 1)[0]}")
        return keys

    def _length(self, level: str) -> int:
        """The part's samples or scenes."""
        return self.info.n_samples if level == "sample" else self.info.n_scenes

    def load(self, blobs: Mapping[str, bytes | BaseException] | None = None) -> None:
        """Read the small fields from ``blobs`` (the :meth:`first_keys`, as fetched by
        the store for several parts at once) or from storage. The commit marker must
        say complete, with the counts the root recorded; :class:`DamagedStoreError`
        names what is missing, other or does not decode."""
        if self._fields is not None:
            return
        if blobs is None:
            keys = self.first_keys()
            blobs = dict(zip(keys, self._loc.read_each(keys)))
        meta = check_marker(self._loc, self.info, blobs[part_meta_key(self.info.name)])
        layouts = meta.get("records") or {}
        out: dict[str, dict[str, np.ndarray]] = {}
        for level, (array, names) in RECORD_ARRAYS.items():
            where = f"{self._loc.url}: {self._prefix}/{array}"
            try:
                dtype = layout_dtype(layouts.get(array), level, self._dims)
            except ValueError as exc:
                raise DamagedStoreError(f"{where}: the part's zarr.json: {exc}") from None
            n = self._length(level)
            if not n:
                out[level] = unpack_records(b"", dtype)
                continue
            chunk = f"{array}/{chunk_keys(array, 1)[0]}"
            blob = blobs.get(f"{self._prefix}/{chunk}", FileNotFoundError(chunk))
            if isinstance(blob, (FileNotFoundError, NotADirectoryError)):
                raise lost_files(self._loc, self.info.name, [chunk])
            if isinstance(blob, BaseException):
                raise damaged(f"{where} cannot be read", blob)
            try:
                raw = SMALL_DECODER.decode(blob)
                fields = unpack_records(raw, dtype)
                if len(fields[names[0]]) != n:
                    raise ValueError(f"{len(fields[names[0]])} records where the part has {n}")
            except Exception as exc:
                raise damaged(f"{where} does not decode", exc) from exc
            out[level] = fields
        self._scenes = out["scene"]
        self._fields = out["sample"]

    @property
    def rasters(self) -> PartRasters:
        """The part's raster reader (no request: its layout comes from the root)."""
        if self._rasters is None:
            meta = {
                **self._raster_meta,
                "shape": [self.info.n_samples, *self._raster_meta["shape"][1:]],
            }
            self._rasters = PartRasters(
                self._loc,
                self._files,
                f"{self._prefix}/raster",
                meta if self._direct else None,
                lambda: self.array("raster"),
            )
        return self._rasters

    def array(self, name: str) -> Any:
        """The part's zarr array ``name`` (the raster, or a sharded ground-truth array),
        its length checked and, on first use, the presence of its chunks (zarr would
        read a lost chunk as its fill value)."""
        arr = self._arrays.get(name)
        if arr is not None:
            return arr
        level = PART_ARRAYS[name][0]
        keys = [f"{name}/{c}" for c in chunk_keys(name, self._length(level), self._shard_samples)]
        missing = [k for k in keys if not self._loc.exists(f"{self._prefix}/{k}")]
        if missing:
            raise lost_files(self._loc, self.info.name, missing)
        where = f"{self._loc.url}: {self._prefix}/{name}"
        if self._zstore is None:
            self._zstore = self._loc.zarr_store(read_only=True)
        try:
            arr = zarr.open_array(self._zstore, path=f"{self._prefix}/{name}", mode="r")
        except Exception as exc:
            raise damaged(f"{where}/zarr.json is unreadable", exc) from exc
        want = self._length(level)
        if not arr.shape or arr.shape[0] != want:
            raise DamagedStoreError(
                f"{where}: shape {arr.shape}, where the part's zarr.json says {want} {level}s"
            )
        self._arrays[name] = arr
        return arr

    def fields(self) -> dict[str, np.ndarray]:
        """Every per-sample field but the raster, over the part."""
        self.load()
        assert self._fields is not None
        return self._fields

    def share_fields(self, fields: dict[str, np.ndarray]) -> None:
        """Use ``fields`` (views of the store-wide arrays, equal to :meth:`fields`)
        instead of the part's own copy."""
        self._fields = fields

    def scenes(self) -> dict[str, np.ndarray]:
        """The small per-scene fields (all but the sharded ground truth), strings as a
        numpy ``str`` array."""
        self.load()
        assert self._scenes is not None
        return self._scenes

    def scene_block(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Scenes ``start:stop`` of the sharded per-scene arrays (``gt_trajectory``,
        ``gt_valid``), read through zarr (:meth:`array`)."""
        out = {}
        for k in SHARDED_SCENE_FIELDS:
            try:
                out[k] = np.asarray(self.array(k)[start:stop])
            except DamagedStoreError:
                raise
            except Exception as exc:
                raise damaged(f"{self._loc.url}: {self._prefix}/{k} does not decode", exc) from exc
        return out
