"""Writing one part of a store: what a worker does, in any process or machine.

:func:`write_part` writes and commits a whole part; :class:`PartWriter` streams a large
part shard by shard. A part is committed by its group's ``zarr.json`` (attribute
``complete: true``): on local file systems the part is written in a ``.tmp-...``
directory that is renamed into place; where the location cannot rename (object
stores), every other file of the part is written first and the group's ``zarr.json``
last. Specification: docs/store-format.md.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import uuid
from collections.abc import Mapping
from typing import Any

import google_crc32c
import numpy as np
import zarr

from rasterkit.errors import StoreError
from rasterkit.store.format import (
    MAX_U64,
    N_AGENT_SLOTS,
    PART_NAME_RE,
    PARTS_GROUP,
    RECORD_ARRAYS,
    RECORD_DESCRIPTION,
    SCENE_CHUNK,
    SCENE_FIELDS,
    SCHEMA,
    SHARDED_SCENE_FIELDS,
    SMALL_ARRAY_CODEC,
    SMALL_SAMPLE_FIELDS,
    TMP_PREFIX,
    chunk_encoder,
    committed_part,
    pack_records,
    part_meta_key,
    raster_array,
    read_root_attrs,
    record_layout,
    validate_fields,
    zarr_compressors,
)
from rasterkit.store.location import Location
from rasterkit.store.verify import MANIFEST_KEY, build_manifest, manifest_entry

__all__ = [
    "PartWriter",
    "add_record_arrays",
    "group_meta",
    "jsonable",
    "rasterkit_version",
    "utc_now",
    "write_part",
]


def rasterkit_version() -> str:
    """The installed rasterkit's version (recorded in the stores it writes)."""
    try:
        from importlib.metadata import version

        return version("rasterkit")
    except Exception:
        return "0.1.0+source"


def utc_now() -> str:
    """The time now, UTC, ISO 8601 to the second (the stores' time attributes)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def jsonable(value: Any, what: str) -> Any:
    """``value`` as JSON gives it back (tuples become lists); a StoreError naming
    ``what`` if it is not JSON-serialisable."""
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what} must be JSON-serialisable: {exc}") from exc


def group_meta(attrs: Mapping[str, Any]) -> bytes:
    """The ``zarr.json`` of a zarr v3 group with ``attrs``, as zarr-python writes it."""
    doc = {"attributes": jsonable(dict(attrs), "group attributes"), "zarr_format": 3}
    return json.dumps({**doc, "node_type": "group"}, indent=2).encode()


class PartWriter:
    """Writes one part, shard by shard, and commits it atomically.

    For a part too large to hold in memory at once: :meth:`append` batches of
    samples (and the scenes they refer to) in order; full raster shards are written
    as soon as they fill (whole-shard writes only), the small per-sample and
    per-scene arrays are kept in memory and written at :meth:`commit`. Nothing is
    visible to readers before :meth:`commit` returns; :meth:`abort` (or leaving a
    ``with`` block by an exception) removes what was written. ``scene_index`` values
    are indices into all scenes appended to this part so far.
    """

    def __init__(
        self,
        url: str | os.PathLike[str],
        part_name: str,
        attrs: Mapping[str, Any] | None = None,
        *,
        overwrite: bool = False,
    ):
        if not isinstance(part_name, str) or not PART_NAME_RE.match(part_name):
            raise StoreError(
                f"bad part name {part_name!r}: use letters, digits, '_', '-', '.' "
                "(not starting with '.')"
            )
        self._loc = Location(url)
        root = read_root_attrs(self._loc)
        self.name = part_name
        self._overwrite = overwrite
        self._attrs = jsonable(dict(attrs or {}), "part attrs")
        c, h, w = (int(v) for v in root["raster_shape"])
        self._dims = {"C": c, "H": h, "W": w, "A": int(root.get("n_agent_slots", N_AGENT_SLOTS))}
        self._codec = root["raster_codec"]
        self._shard = int(root["shard_samples"])
        self._final_key = f"{PARTS_GROUP}/{part_name}"
        if self._loc.can_rename:
            self._key = f"{PARTS_GROUP}/{TMP_PREFIX}{part_name}-{uuid.uuid4().hex[:8]}"
        else:
            self._key = self._final_key
        self._started = False
        self._encoder = chunk_encoder(self._codec)
        self._chunks: list[bytes] = []
        self._n_shards = 0
        #: "<size> <crc32c>" of every raster shard written, by key within the part.
        self._shard_entries: dict[str, str] = {}
        self._small: dict[str, list[np.ndarray]] = {k: [] for k in SMALL_SAMPLE_FIELDS}
        self._scenes: dict[str, list[np.ndarray]] = {k: [] for k in SCENE_FIELDS}
        self.n_samples = 0
        self.n_scenes = 0
        self._written = 0  # bytes of the raster shards written so far
        self._done = False

    def __enter__(self) -> PartWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._done:
            self.commit()

    def _start(self) -> None:
        """Before the first write: refuse to replace a committed part unless
        ``overwrite``; in place (no rename), hide the old part (its commit marker
        first) and clear it. Nothing is written here: until the commit marker is, the
        part's files are not a part (resume and finalize remove them)."""
        if self._started:
            return
        loc = self._loc
        old = committed_part(loc, self.name)
        if old is not None and not self._overwrite:
            raise StoreError(f"{loc.url}: part {self.name!r} is already committed")
        if not loc.can_rename:
            if old is not None:
                loc.remove(part_meta_key(self.name))
            loc.remove(self._final_key)
        self._started = True

    def append(self, samples: Mapping[str, Any], scenes: Mapping[str, Any] | None = None) -> None:
        """Add a batch of samples (all sample fields) and optionally new scenes.

        Both are validated against :data:`SCHEMA` before anything is written.
        """
        if self._done:
            raise StoreError(f"part {self.name!r} is already committed or aborted")
        arrays, n = validate_fields(samples, "sample", self._dims)
        scene_arrays, s = (
            validate_fields(scenes, "scene", self._dims) if scenes is not None else ({}, 0)
        )
        _check_scene_index(arrays["scene_index"], self.n_scenes + s, f" in part {self.name!r}")
        for k in SMALL_SAMPLE_FIELDS:
            self._small[k].append(np.array(arrays[k], copy=True))
        for k, v in scene_arrays.items():
            self._scenes[k].append(np.array(v, copy=True))
        self.n_samples += n
        self.n_scenes += s
        self._push_raster(arrays["raster"])

    def _push_raster(self, raster: np.ndarray) -> None:
        """Encode each sample into its inner chunk now; write each shard once it fills.

        Only compressed chunks are held (about 14 KB a sample, not 1.25 MB), and each
        shard file is written exactly once, whole. The bytes are those zarr's sharding
        codec writes for the same array (``tests/rasterkit/test_store.py`` checks it).
        """
        self._start()
        encode = self._encoder
        for sample in raster:
            self._chunks.append(encode(np.ascontiguousarray(sample)))
            if len(self._chunks) == self._shard:
                self._flush_shard()

    def _flush_shard(self) -> None:
        if not self._chunks:
            return
        index = np.full((self._shard, 2), MAX_U64, dtype="<u8")
        sizes = np.fromiter((len(c) for c in self._chunks), dtype=np.uint64)
        index[: len(sizes), 0] = np.concatenate(([0], np.cumsum(sizes)[:-1]))
        index[: len(sizes), 1] = sizes
        blob = index.tobytes()
        crc = google_crc32c.value(blob).to_bytes(4, "little")
        key = f"raster/c/{self._n_shards}/0/0/0"
        data = b"".join([*self._chunks, blob, crc])
        self._shard_entries[key] = manifest_entry(data)
        self._written += len(data)
        self._loc.write(f"{self._key}/{key}", data)
        self._n_shards += 1
        self._chunks = []

    def commit(self, attrs: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Write the rest, then make the part visible. Returns a summary dict
        (part, samples, scenes, shards, bytes, files).

        ``attrs`` are merged into the part's attributes first: the place for what is
        known only at the end, e.g. ``{"source_info": {...}}`` (the provenance that
        :meth:`StoreWriter.record_part` would store), which resume uses for parts that
        were committed but never recorded.
        """
        if self._done:
            raise StoreError(f"part {self.name!r} is already committed or aborted")
        if attrs:
            self._attrs.update(jsonable(dict(attrs), "part attrs"))
        try:
            self._start()
            self._flush_shard()
            files = self._metadata_and_small_arrays()
            marker = files.pop("zarr.json")  # says complete: the commit marker
            self._loc.write_many({f"{self._key}/{k}": v for k, v in files.items()})
            self._loc.write(f"{self._key}/zarr.json", marker)
            if self._key != self._final_key:
                self._rename_into_place()
        except BaseException:
            self.abort()
            raise
        self._done = True
        return {
            "part": self.name,
            "samples": self.n_samples,
            "scenes": self.n_scenes,
            "shards": self._n_shards,
            "bytes": self._written + sum(map(len, files.values())) + len(marker),
            "files": self._n_shards + len(files) + 1,
        }

    def _metadata_and_small_arrays(self) -> dict[str, bytes]:
        """Every file of the part but the raster shards, by key (``zarr.json`` is the
        part group's, with ``complete: true`` and the part's manifest).

        zarr builds them in memory (the part group with its final attributes, the
        raster array's metadata, the two record arrays of the small fields, the
        sharded ground truth); they are then written in one batch. The manifest
        (size and crc32c of every other file of the part, see
        :mod:`rasterkit.store.verify`) is computed from these bytes and the shards'.
        """
        files: dict[str, Any] = {}
        small, scenes = self._gathered(self._small), self._gathered(self._scenes)
        group = zarr.create_group(
            store=zarr.storage.MemoryStore(files),
            attributes={
                "complete": True,
                "part": self.name,
                "n_samples": self.n_samples,
                "n_scenes": self.n_scenes,
                "written": utc_now(),
                "rasterkit_version": rasterkit_version(),
                "attrs": self._attrs,
            },
        )
        raster_array(group, self.n_samples, self._dims, self._shard, self._codec)
        group.attrs["records"] = add_record_arrays(group, small, scenes, self._dims)
        small_codec = zarr_compressors(SMALL_ARRAY_CODEC)
        for k in SHARDED_SCENE_FIELDS:
            data = scenes[k]
            n_shard = max(SCENE_CHUNK, -(-data.shape[0] // SCENE_CHUNK) * SCENE_CHUNK)
            arr = group.create_array(
                k,
                shape=data.shape,
                dtype=data.dtype,
                chunks=(SCENE_CHUNK, *data.shape[1:]),
                shards=(n_shard, *data.shape[1:]),
                compressors=small_codec,
                config={"write_empty_chunks": True},
            )
            if data.shape[0]:
                arr[:] = data
        entries = {k: manifest_entry(v.to_bytes()) for k, v in files.items() if k != "zarr.json"}
        group.attrs.update({MANIFEST_KEY: build_manifest({**self._shard_entries, **entries})})
        return {k: v.to_bytes() for k, v in files.items()}

    def _gathered(self, batches: Mapping[str, list[np.ndarray]]) -> dict[str, np.ndarray]:
        """Each field's appended batches as one array."""
        return {
            k: _concat(v, SCHEMA[k].item_shape(self._dims), SCHEMA[k].dtype)
            for k, v in batches.items()
        }

    def _rename_into_place(self) -> None:
        loc = self._loc
        try:
            loc.rename(self._key, self._final_key)
            return
        except OSError:
            if not loc.exists(self._final_key):
                raise
        # The destination exists (committed earlier, or a leftover directory).
        if committed_part(loc, self.name) is not None and not self._overwrite:
            raise StoreError(f"{loc.url}: part {self.name!r} is already committed")
        old = f"{PARTS_GROUP}/{TMP_PREFIX}old-{self.name}-{uuid.uuid4().hex[:8]}"
        loc.rename(self._final_key, old)
        loc.rename(self._key, self._final_key)
        loc.remove(old)

    def abort(self) -> None:
        """Remove whatever this writer wrote; the part stays invisible."""
        self._done = True
        self._chunks = []
        if self._started:
            with contextlib.suppress(OSError):
                self._loc.remove(self._key)


def add_record_arrays(
    group: Any,
    samples: Mapping[str, np.ndarray],
    scenes: Mapping[str, np.ndarray],
    dims: Mapping[str, int],
) -> dict[str, list[list[Any]]]:
    """Create a part's two record arrays (:data:`RECORD_ARRAYS`: the small per-sample
    and per-scene fields, one packed record an item) in zarr ``group``, with their
    data; returns their layouts (the part's ``records`` attribute)."""
    layouts = {}
    small_codec = zarr_compressors(SMALL_ARRAY_CODEC)
    for level, fields in (("sample", samples), ("scene", scenes)):
        array = RECORD_ARRAYS[level][0]
        data, dtype = pack_records(fields, level, dims)
        layouts[array] = record_layout(dtype)
        arr = group.create_array(
            array,
            shape=data.shape,
            dtype="uint8",
            chunks=(max(1, data.shape[0]), data.shape[1]),
            compressors=small_codec,
            config={"write_empty_chunks": True},
            dimension_names=(level, "byte"),
            attributes={"fields": layouts[array], "description": RECORD_DESCRIPTION},
        )
        if data.shape[0]:
            arr[:] = data
    return layouts


def _concat(chunks: list[np.ndarray], item_shape: tuple[int, ...], dtype: str) -> np.ndarray:
    if chunks:
        return np.concatenate(chunks) if len(chunks) > 1 else chunks[0]
    return np.zeros((0, *item_shape), dtype="U1" if dtype == "str" else dtype)


def _check_scene_index(scene_index: np.ndarray, n_scenes: int, where: str = "") -> None:
    """Raise :class:`StoreError` unless every value indexes one of ``n_scenes`` scenes."""
    if len(scene_index) and (int(scene_index.min()) < 0 or int(scene_index.max()) >= n_scenes):
        raise StoreError(
            f"scene_index out of range: values {int(scene_index.min())}.."
            f"{int(scene_index.max())} with {n_scenes} scenes{where}"
        )


def write_part(
    url: str | os.PathLike[str],
    part_name: str,
    samples: Mapping[str, Any],
    scenes: Mapping[str, Any],
    attrs: Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Write and commit one part of the store at ``url`` (for a worker process).

    ``samples`` and ``scenes`` map every field of :data:`SCHEMA` at that level to an
    array of exactly the declared dtype and shape; they are validated before
    anything is written. ``attrs`` (JSON-able, e.g. ``{"source_info": {...}}``) are
    stored with the part. The part becomes visible to readers only once complete.
    Returns a summary dict: part, samples, scenes, shards, bytes, files. Takes only
    plain arguments, so it can run in another process or machine.
    """
    writer = PartWriter(url, part_name, attrs, overwrite=overwrite)
    arrays, _n = validate_fields(samples, "sample", writer._dims)
    scene_arrays, s = validate_fields(scenes, "scene", writer._dims)
    _check_scene_index(arrays["scene_index"], s)
    try:
        writer.append(arrays, scene_arrays)
        return writer.commit()
    except BaseException:
        writer.abort()
        raise
