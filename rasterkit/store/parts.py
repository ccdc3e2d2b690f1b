"""Reading one committed part: its arrays, small fields, scenes and rasters.

:class:`PartReader` is the per-part handle the reader (:class:`~rasterkit.store.Store`)
keeps: the part's zarr arrays, opened once, its small per-sample and per-scene fields,
read whole on first use, and its :class:`PartRasters`, which read rasters straight
from the shard files where the direct decoder (:mod:`rasterkit.store.shards`)
handles the array (zarr indexing otherwise), with a cache of parsed shard indices and
the store-wide :class:`OpenFiles` cache of file descriptors. Handles belong to one
process; the reader makes new ones after a fork.

Before its first read a part checks that every file the writer wrote for it is
there (:func:`~rasterkit.store.checks.check_part_files`), and every array it opens
must have the part's length; whatever fails to open or decode raises
:class:`~rasterkit.store.checks.DamagedStoreError` naming the part, the array and,
for rasters, the shard: reads never return zarr's fill value for a lost chunk.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import zarr

from rasterkit.errors import StoreError
from rasterkit.store.checks import DamagedStoreError, check_part_files
from rasterkit.store.format import (
    MAX_U64,
    PARTS_GROUP,
    SCHEMA,
    SHARDED_SCENE_FIELDS,
    SMALL_SAMPLE_FIELDS,
    SMALL_SCENE_FIELDS,
    PartInfo,
)
from rasterkit.store.location import Location
from rasterkit.store.shards import ShardedRaster, Unsupported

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
    """The raster array of one committed part, read.

    ``direct`` asks for the direct shard decoder; :attr:`shards` is its layout, or
    None where the decoder does not handle the array (or ``direct`` is off) and
    rasters are read by zarr indexing from the array ``zarr_array()`` returns.
    ``shape`` is the (N, C, H, W) the part must have; an array of another shape, a
    metadata file that does not parse and a chunk that does not decode raise
    :class:`DamagedStoreError`.
    """

    def __init__(
        self,
        loc: Location,
        files: OpenFiles,
        prefix: str,
        direct: bool,
        zarr_array: Callable[[], Any],
        shape: tuple[int, ...] | None = None,
    ):
        self._loc = loc
        self._files = files
        self._prefix = prefix
        self._zarr_array = zarr_array
        self._indices: dict[int, np.ndarray] = {}
        self.shards: ShardedRaster | None = None
        if direct:
            where = f"{loc.url}: {prefix}/zarr.json"
            try:
                self.shards = ShardedRaster(loc.read_json(prefix + "/zarr.json"), prefix)
            except Unsupported:
                pass
            except Exception as exc:
                raise damaged(f"{where} is unreadable", exc) from exc
            got = None if self.shards is None else (self.shards.n, *self.shards.item_shape)
            if shape is not None and got is not None and tuple(got) != tuple(shape):
                raise DamagedStoreError(
                    f"{where}: shape {tuple(got)}, where the part and the root attributes "
                    f"say {tuple(shape)}"
                )

    def read(self, local: Sequence[int], out: np.ndarray) -> None:
        """Decode samples ``local`` (indices within the part) into ``out[0..]``."""
        shards = self.shards
        if shards is None:
            arr = self._zarr_array()
            for k, j in enumerate(local):
                try:
                    out[k] = arr[j]
                except Exception as exc:
                    raise damaged(f"{self._where(j)} does not decode", exc) from exc
            return
        ranges = [self._chunk_range(j) for j in local]
        for k, r in enumerate(ranges):
            if r is None:
                out[k] = shards.fill_value
        wanted = [(k, r) for k, r in enumerate(ranges) if r is not None]
        if self._loc.local:
            for k, (key, offset, nbytes) in wanted:
                self._decode(local[k], self._pread(key, nbytes, offset), out[k])
        elif wanted:
            paths = [self._loc.path(r[0]) for _, r in wanted]
            starts = [r[1] for _, r in wanted]
            ends = [r[1] + r[2] for _, r in wanted]
            blobs = self._loc.fs.cat_ranges(paths, starts, ends)
            for (k, _), blob in zip(wanted, blobs):
                if isinstance(blob, BaseException):
                    raise damaged(f"{self._where(local[k])} cannot be read", blob)
                self._decode(local[k], bytes(blob), out[k])

    def _where(self, j: int) -> str:
        """Where sample ``j`` lies, for messages: the store, the array, the shard."""
        if self.shards is None:
            return f"{self._loc.url}: {self._prefix} sample {j}"
        shard = j // self.shards.per_shard
        return f"{self._loc.url}: {self.shards.shard_key(shard)} (sample {j})"

    def _decode(self, j: int, blob: bytes, out: np.ndarray) -> None:
        """Decode sample ``j``'s chunk ``blob`` into ``out``, or say where it failed."""
        assert self.shards is not None
        try:
            self.shards.decode_into(blob, out)
        except Exception as exc:
            raise damaged(f"{self._where(j)} does not decode", exc) from exc

    def _pread(self, key: str, nbytes: int, offset: int) -> bytes:
        """``nbytes`` bytes of shard ``key`` at ``offset``, all of them or an error."""
        try:
            blob = self._files.pread(key, nbytes, offset)
        except OSError as exc:
            raise damaged(f"{self._loc.url}: {key} cannot be read", exc) from exc
        if len(blob) != nbytes:
            raise DamagedStoreError(
                f"{self._loc.url}: {key}: {len(blob)} bytes at offset {offset} where the "
                f"shard index says {nbytes} (truncated shard)"
            )
        return blob

    def read_chunk(self, j: int) -> bytes | None:
        """The compressed inner chunk of sample ``j`` as stored (None where it is empty);
        needs :attr:`shards`."""
        if self.shards is None:
            raise StoreError(f"{self._loc.url}: {self._prefix} has no direct chunk access")
        r = self._chunk_range(j)
        if r is None:
            return None
        key, offset, nbytes = r
        if self._loc.local:
            return self._pread(key, nbytes, offset)
        try:
            return bytes(self._loc.fs.cat_file(self._loc.path(key), offset, offset + nbytes))
        except Exception as exc:
            raise damaged(f"{self._where(j)} cannot be read", exc) from exc

    def _chunk_range(self, j: int) -> tuple[str, int, int] | None:
        """(shard key, offset, nbytes) of sample ``j``'s inner chunk; None if empty."""
        assert self.shards is not None
        shard, k = divmod(j, self.shards.per_shard)
        try:
            offset, nbytes = self._shard_index(shard)[k]
        except Exception as exc:
            raise damaged(f"{self._where(j)}: its shard index is unreadable", exc) from exc
        if offset == MAX_U64 and nbytes == MAX_U64:
            return None
        return self.shards.shard_key(shard), int(offset), int(nbytes)

    def _shard_index(self, shard: int) -> np.ndarray:
        """The parsed index of shard ``shard`` (read once, then cached)."""
        idx = self._indices.get(shard)
        if idx is not None:
            return idx
        layout = self.shards
        assert layout is not None
        key, size = layout.shard_key(shard), layout.index_size
        if self._loc.local:
            blob = self._files.pread(key, size, -size if layout.index_at_end else 0)
        else:
            path = self._loc.path(key)
            if layout.index_at_end:
                blob = self._loc.fs.cat_file(path, start=-size)
            else:
                blob = self._loc.fs.cat_file(path, start=0, end=size)
        idx = layout.parse_index(bytes(blob))
        self._indices[shard] = idx
        return idx


class PartReader:
    """One committed part, read: its arrays, its small fields (read whole on first use
    and cached), blocks of its sharded per-scene arrays, and its :attr:`rasters`.

    ``shard_samples`` (the root's) and ``raster_shape`` (C, H, W) say which files and
    shapes the part must have; with ``check_files`` the first read checks that its
    files are present (:func:`~rasterkit.store.checks.check_part_files`).
    """

    def __init__(
        self,
        loc: Location,
        files: OpenFiles,
        info: PartInfo,
        direct: bool,
        shard_samples: int,
        raster_shape: tuple[int, int, int] | None = None,
        *,
        check_files: bool = True,
    ):
        self.info = info
        self._loc = loc
        self._files = files
        self._direct = direct
        self._shard_samples = shard_samples
        self._raster_shape = raster_shape
        self._unchecked = check_files
        self._prefix = f"{PARTS_GROUP}/{info.name}"
        self._zstore: Any = None
        self._arrays: dict[str, Any] = {}
        self._fields: dict[str, np.ndarray] | None = None
        self._scenes: dict[str, np.ndarray] | None = None
        self._rasters: PartRasters | None = None

    @property
    def url(self) -> str:
        """The store's path or URL."""
        return self._loc.url

    def _check_files(self) -> None:
        """Check once that the part's files are all there (before anything is read)."""
        if self._unchecked:
            check_part_files(self._loc, self.info, self._shard_samples)
            self._unchecked = False

    def _length(self, name: str) -> int:
        """The length array ``name`` must have: the part's samples or scenes."""
        level = SCHEMA[name].level
        return self.info.n_samples if level == "sample" else self.info.n_scenes

    @property
    def rasters(self) -> PartRasters:
        """The part's raster reader (its metadata read on first use)."""
        if self._rasters is None:
            self._check_files()
            shape = None
            if self._raster_shape is not None:
                shape = (self.info.n_samples, *self._raster_shape)
            self._rasters = PartRasters(
                self._loc,
                self._files,
                f"{self._prefix}/raster",
                self._direct,
                lambda: self.array("raster"),
                shape,
            )
        return self._rasters

    def array(self, name: str) -> Any:
        """The part's zarr array ``name`` (opened once; its length checked)."""
        arr = self._arrays.get(name)
        if arr is None:
            self._check_files()
            where = f"{self._loc.url}: {self._prefix}/{name}"
            if self._zstore is None:
                self._zstore = self._loc.zarr_store(read_only=True)
            try:
                arr = zarr.open_array(self._zstore, path=f"{self._prefix}/{name}", mode="r")
            except Exception as exc:
                raise damaged(f"{where}/zarr.json is unreadable", exc) from exc
            want = self._length(name)
            if not arr.shape or arr.shape[0] != want:
                raise DamagedStoreError(
                    f"{where}: shape {arr.shape}, where the part's zarr.json says {want} "
                    f"{SCHEMA[name].level}s"
                )
            self._arrays[name] = arr
        return arr

    def read(self, name: str, selection: Any = Ellipsis) -> np.ndarray:
        """``array(name)[selection]`` as numpy; :class:`DamagedStoreError` naming the
        array and part if it does not decode."""
        arr = self.array(name)
        try:
            return np.asarray(arr[selection])
        except Exception as exc:
            raise damaged(f"{self._loc.url}: {self._prefix}/{name} does not decode", exc) from exc

    def fields(self) -> dict[str, np.ndarray]:
        """Every per-sample field but the raster, over the part."""
        if self._fields is None:
            self._fields = {k: self.read(k) for k in SMALL_SAMPLE_FIELDS}
        return self._fields

    def share_fields(self, fields: dict[str, np.ndarray]) -> None:
        """Use ``fields`` (views of the store-wide arrays, equal to :meth:`fields`)
        instead of the part's own copy."""
        self._fields = fields

    def scenes(self) -> dict[str, np.ndarray]:
        """The per-scene fields stored as one chunk (all but the sharded ground truth),
        strings as a numpy ``str`` array."""
        if self._scenes is None:
            scenes = {}
            for k in SMALL_SCENE_FIELDS:
                v = self.read(k)
                if SCHEMA[k].dtype == "str":
                    v = np.array(v.tolist(), dtype=str) if v.size else np.zeros((0,), dtype="U1")
                scenes[k] = v
            self._scenes = scenes
        return self._scenes

    def scene_block(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Scenes ``start:stop`` of the sharded per-scene arrays (``gt_trajectory``,
        ``gt_valid``)."""
        return {k: self.read(k, slice(start, stop)) for k in SHARDED_SCENE_FIELDS}
