"""Reading a store: :func:`open_store` returns a :class:`Store`, a random-access
sequence of sample dicts over the committed parts, with the scenes' ground truth.

Each part is read through its :class:`~rasterkit.store.parts.PartReader` (rasters by
the direct shard decoder, or zarr). Loaders that move compressed rasters between
processes and decode them elsewhere use :meth:`Store.compressed_rasters`.

Opening checks the committed parts against the root attributes and each part checks
its files before its first read (:mod:`rasterkit.store.open_checks`): a damaged store
raises :class:`~rasterkit.store.open_checks.DamagedStoreError` instead of reading as a
smaller one or returning fill values.
"""

from __future__ import annotations

import copy
import os
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from rasterkit.errors import StoreError
from rasterkit.sample_index import PartIndex
from rasterkit.store.format import (
    DEFAULT_SHARD_SAMPLES,
    N_AGENT_SLOTS,
    SCENE_CHUNK,
    SCHEMA,
    SMALL_SAMPLE_FIELDS,
    PartInfo,
    part_meta_key,
    raster_meta,
    read_root_attrs,
)
from rasterkit.store.location import Location, whole
from rasterkit.store.open_checks import open_parts
from rasterkit.store.parts import OpenFiles, PartReader

__all__ = ["CompressedRasters", "Store", "open_store"]

# How store[i] returns each small field: integer scalars as int, the rest as numpy.
_FIELD_KINDS: tuple[tuple[str, str], ...] = tuple(
    (k, "int" if not SCHEMA[k].shape and np.dtype(SCHEMA[k].dtype).kind in "iu" else "np")
    for k in SMALL_SAMPLE_FIELDS
)


class Store:
    """A converted store, read-only: a random-access sequence of sample dicts.

    ``store[i]`` (negative ``i`` counts from the end) returns ``raster`` (C, H, W)
    uint8 and every other per-sample field of :data:`SCHEMA` (integer scalars as
    ``int``, float scalars as ``numpy.float32``), plus ``scenario_id`` (str),
    ``part`` (str), ``global_scene_index`` and ``index`` (int). Samples are ordered
    by part name (= source shard), then as written (record, agent slot).

    Open with :func:`open_store`. File handles are opened lazily; the object pickles
    without them (DataLoader workers re-open on first read).
    """

    _FD_CACHE_SIZE = 64
    _SCENE_CACHE_SIZE = 8
    #: Parts whose small fields are fetched in one batch (bounds memory in flight).
    _LOAD_BATCH = 256

    def __init__(self, path_or_url: str | os.PathLike[str], *, fast: bool = True):
        self._loc = Location(path_or_url)
        self._attrs = read_root_attrs(self._loc)
        self._init(open_parts(self._loc, self._attrs), fast)

    def _init(self, parts: list[PartInfo], fast: bool) -> None:
        self._parts = parts
        self._fast = fast
        self._index = PartIndex(
            [p.name for p in parts],
            [p.n_samples for p in parts],
            [p.n_scenes for p in parts],
            noun="a store",
        )
        self._len = self._index.n_samples
        self._shape = self.raster_shape
        shard = int(self._attrs.get("shard_samples", DEFAULT_SHARD_SAMPLES))
        self._dim_map = self._dims()
        self._raster_meta = raster_meta(0, self._dim_map, shard, self._attrs["raster_codec"])
        self._reset_handles()

    def _reset_handles(self) -> None:
        """Fresh per-process state: no descriptor, zarr object or cache is inherited."""
        self._pid = os.getpid()
        self._fds = OpenFiles(self._loc, self._FD_CACHE_SIZE)
        self._readers: dict[int, PartReader] = {}
        self._scene_blocks: OrderedDict[tuple[int, int], dict[str, np.ndarray]] = OrderedDict()
        self._sample_fields: dict[str, np.ndarray] | None = None

    # -- pickling / lifetime

    def __getstate__(self) -> dict[str, Any]:
        return {
            "loc": self._loc,
            "attrs": self._attrs,
            "parts": [(p.name, p.n_samples, p.n_scenes) for p in self._parts],
            "fast": self._fast,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._loc = state["loc"]
        self._attrs = state["attrs"]
        self._init([PartInfo(*p) for p in state["parts"]], state["fast"])

    def close(self) -> None:
        """Close open files (reading again re-opens them)."""
        self._fds.close()

    def __del__(self) -> None:
        try:
            if getattr(self, "_pid", None) == os.getpid():
                self.close()
        except Exception:
            pass

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _check_pid(self) -> None:
        if self._pid != os.getpid():  # forked: never share descriptors or zarr state
            self._reset_handles()

    # -- description

    @property
    def url(self) -> str:
        """The store's path or URL."""
        return self._loc.url

    @property
    def is_local(self) -> bool:
        """Whether the store is on a local file system (not an fsspec URL)."""
        return bool(self._loc.local)

    @property
    def attrs(self) -> dict[str, Any]:
        """The root attributes (a copy)."""
        return copy.deepcopy(self._attrs)

    @property
    def channel_names(self) -> list[str]:
        """Raster channel names, in channel order."""
        return list(self._attrs["channel_names"])

    @property
    def raster_spec(self) -> dict[str, Any]:
        """The raster spec dict the store was converted with."""
        return copy.deepcopy(self._attrs["raster"])

    @property
    def raster_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of one raster."""
        c, h, w = self._attrs["raster_shape"]
        return int(c), int(h), int(w)

    @property
    def parts(self) -> list[str]:
        """Names of the committed parts, in sample order."""
        return [p.name for p in self._parts]

    @property
    def n_scenes(self) -> int:
        """Number of scenes over all parts."""
        return self._index.n_scenes

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        return f"<rasterkit Store {self.url!r}: {self._len} samples in {len(self._parts)} parts>"

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(self._len):
            yield self[i]

    def part_attrs(self, part: str) -> dict[str, Any]:
        """The attributes of committed part ``part``: ``attrs`` (what the writer passed),
        ``n_samples``, ``n_scenes``, ``written``, ``complete``."""
        if part not in self._index.position:
            raise KeyError(f"no committed part {part!r}")
        meta = self._loc.read_json(part_meta_key(part))
        return dict(meta.get("attributes") or {})

    def nbytes_on_disk(self) -> int:
        """Bytes the store occupies on storage (all files under its root)."""
        return self._loc.du("")

    def recorded_size(self) -> tuple[int, int] | None:
        """(bytes, files) of the store's parts as recorded when each was committed (no
        listing: ``rasterkit info`` on a bucket costs no request for it), or None where
        the store is not finalized or its root predates these records."""
        entries = self._attrs.get("parts", []) if self._attrs.get("finalized") else None
        if entries is None or not all("bytes" in e and "files" in e for e in entries):
            return None
        return sum(int(e["bytes"]) for e in entries), sum(int(e["files"]) for e in entries)

    def n_files(self) -> int:
        """Number of files (objects) under the store's root."""
        return self._loc.count_files("")

    # -- indexing helpers

    def locate(self, index: int) -> tuple[str, int]:
        """(part name, index within the part) of sample ``index``."""
        p, j = self._index.locate(self._index.norm(index))
        return self._parts[p].name, j

    def _part(self, p: int) -> PartReader:
        """The reader of part number ``p`` (made on first use in this process)."""
        self._check_pid()
        reader = self._readers.get(p)
        if reader is None:
            reader = PartReader(
                self._loc, self._fds, self._parts[p], self._fast, self._raster_meta, self._dim_map
            )
            self._readers[p] = reader
        return reader

    def _load(self, ps: Iterable[int]) -> None:
        """Read the small fields of parts ``ps`` that are not read yet, in batches of
        :data:`_LOAD_BATCH` parts (one concurrent round on fsspec)."""
        todo = sorted({p for p in ps if not self._part(p).loaded})
        for k in range(0, len(todo), self._LOAD_BATCH):
            self._fetch(todo[k : k + self._LOAD_BATCH], [])

    def _fetch(self, load: Sequence[int], indices: Sequence[tuple[int, int]]) -> None:
        """One round of reads: the first read of parts ``load`` (commit marker and small
        fields) and the raster shard indices ``indices`` ((part, shard) pairs), all at
        once (local: one after another; fsspec: one concurrent ``cat_ranges``)."""
        keys = [key for p in load for key in self._part(p).first_keys()]
        ranges = [whole(key) for key in keys]
        ranges += [self._part(p).rasters.index_range(s) for p, s in indices]
        blobs = self._loc.read_ranges(ranges, self._fds)
        got = dict(zip(keys, blobs))
        for p in load:
            self._part(p).load(got)
        for (p, s), blob in zip(indices, blobs[len(keys) :]):
            self._part(p).rasters.set_index(s, blob)

    # -- small fields

    @property
    def sample_fields(self) -> dict[str, np.ndarray]:
        """Every per-sample field except the raster as full arrays over the store
        (cached; about 1 KB per sample), plus ``scenario_id``, ``part_index`` (into
        :attr:`parts`) and ``global_scene_index``. For metadata-only passes."""
        self._check_pid()
        if self._sample_fields is None:
            self._load(range(len(self._parts)))
            per_part = [self._part(p).fields() for p in range(len(self._parts))]
            out: dict[str, np.ndarray] = {}
            for k in SMALL_SAMPLE_FIELDS:
                spec = SCHEMA[k]
                shape = spec.item_shape(self._dims())
                arrays = [f[k] for f in per_part]
                out[k] = np.concatenate(arrays) if arrays else np.zeros((0, *shape), spec.dtype)
            ids = [self._part(p).scenes()["scenario_id"] for p in range(len(self._parts))]
            out.update(self._index.layout_fields(out["scene_index"], ids))
            # Part caches become views into the global arrays (no double memory).
            for p, views in enumerate(self._index.part_views(out, SMALL_SAMPLE_FIELDS)):
                self._part(p).share_fields(views)
            self._sample_fields = out
        return self._sample_fields

    def duplicate_scenarios(self) -> dict[str, list[str]]:
        """Scenario ids that more than one scene of the store holds, with the parts that
        hold them (a part twice where it holds one twice): the same scenes converted
        twice, e.g. a shard given under two names, or overlapping splits. One pass over
        the parts' small fields (batched)."""
        self._load(range(len(self._parts)))
        where: dict[str, list[str]] = {}
        for p, info in enumerate(self._parts):
            for sid in self._part(p).scenes()["scenario_id"].tolist():
                where.setdefault(sid, []).append(info.name)
        return {sid: parts for sid, parts in where.items() if len(parts) > 1}

    def _dims(self) -> dict[str, int]:
        c, h, w = self.raster_shape
        return {"C": c, "H": h, "W": w, "A": int(self._attrs.get("n_agent_slots", N_AGENT_SLOTS))}

    # -- rasters

    def get_raster(self, index: int, out: np.ndarray | None = None) -> np.ndarray:
        """The raster (C, H, W) uint8 of sample ``index``, decoded into ``out`` if given."""
        if out is None:
            out = np.empty(self.raster_shape, dtype=np.uint8)
        self.get_rasters([index], out[None])
        return out

    def get_rasters(self, indices: Sequence[int], out: np.ndarray | None = None) -> np.ndarray:
        """The rasters (B, C, H, W) uint8 of samples ``indices``, decoded into ``out`` if
        given. Their bytes are read at once (:meth:`read_chunks`)."""
        if out is None:
            out = np.empty((len(indices), *self.raster_shape), dtype=np.uint8)
        self._decode([self._index.locate(self._index.norm(i)) for i in indices], out)
        return out

    def _decode(
        self, located: Sequence[tuple[int, int]], out: np.ndarray, load: bool = False
    ) -> None:
        """Decode the rasters of (part, index in the part) pairs into ``out``; with
        ``load``, read their parts' small fields in the same round."""
        if not self._fast:
            if load:
                self._load(p for p, _ in located)
            for k, (p, j) in enumerate(located):
                self._part(p).rasters.read_zarr([j], out[k : k + 1])
            return
        for k, (blob, (p, j)) in enumerate(zip(self._read_chunks(located, load), located)):
            self._part(p).rasters.decode(j, blob, out[k])

    def read_chunks(self, indices: Sequence[int]) -> list[bytes | None]:
        """The compressed inner chunks of samples ``indices`` as stored (None for an
        empty chunk). The shard indices not yet known are read first, then every
        chunk, each step in one batch (local: positional reads; fsspec: one
        concurrent ``cat_ranges``): a batch costs one round trip, two while its shard
        indices are being learnt."""
        return self._read_chunks([self._index.locate(self._index.norm(i)) for i in indices])

    def _read_chunks(
        self, located: Sequence[tuple[int, int]], load: bool = False
    ) -> list[bytes | None]:
        """:meth:`read_chunks` of (part number, index in the part) pairs; with ``load``,
        the first read of their parts joins the round of the shard indices (a cold
        ``store[i]`` costs two round trips, not three)."""
        self._check_pid()
        by_part: dict[int, list[int]] = {}
        for p, j in located:
            by_part.setdefault(p, []).append(j)
        rasters = {p: self._part(p).rasters for p in by_part}
        if any(r.shards is None for r in rasters.values()):
            raise StoreError(f"{self.url}: rasters opened with fast=False have no chunk access")
        need = [(p, s) for p, local in by_part.items() for s in rasters[p].missing_indices(local)]
        cold = [p for p in by_part if load and not self._part(p).loaded]
        if need or cold:
            self._fetch(cold, need)
        wanted = []  # (position, range) of the chunks that are not empty
        for k, (p, j) in enumerate(located):
            r = rasters[p].chunk_range(j)
            if r is not None:
                wanted.append((k, r))
        out: list[bytes | None] = [None] * len(located)
        for (k, r), blob in zip(wanted, self._loc.read_ranges([r for _, r in wanted], self._fds)):
            p, j = located[k]
            out[k] = rasters[p].checked(j, r, blob)
        return out

    def compressed_rasters(self) -> CompressedRasters | None:
        """The rasters as stored, one compressed chunk per sample, for loaders that
        read them in one place and decode them in another (:class:`CompressedRasters`).

        None where rasters are read through zarr (``fast=False``) or the store has no
        parts: read with :meth:`get_raster` then.
        """
        if not self._fast or not self._parts:
            return None
        return CompressedRasters(self)

    # -- samples

    def __getitem__(self, index: int) -> dict[str, Any]:
        if isinstance(index, slice):
            raise TypeError("use get_batch(range(...)) for several samples")
        i = self._index.norm(index)
        p, j = self._index.locate(i)
        part = self._part(p)
        raster = np.empty(self._shape, dtype=np.uint8)
        self._decode([(p, j)], raster[None], load=True)  # with the part's first read
        fields = part.fields()
        out: dict[str, Any] = {"raster": raster}
        for k, kind in _FIELD_KINDS:
            v = fields[k][j]
            out[k] = v.item() if kind == "int" else v.copy()
        scene_index = int(out["scene_index"])
        out["scenario_id"] = str(part.scenes()["scenario_id"][scene_index])
        out["part"] = self._parts[p].name
        out["global_scene_index"] = self._index.global_scene(p, scene_index)
        out["index"] = i
        return out

    def get_batch(self, indices: Iterable[int]) -> dict[str, np.ndarray]:
        """Several samples stacked: ``raster`` (B, C, H, W) and every field of
        ``store[i]`` as an array with a leading batch axis (strings as str arrays)."""
        self._check_pid()
        idx = np.array([self._index.norm(i) for i in indices], dtype=np.int64)
        b = idx.shape[0]
        raster = np.empty((b, *self.raster_shape), dtype=np.uint8)
        part_of, local = self._index.locate_many(idx)
        self._decode(list(zip(part_of.tolist(), local.tolist())), raster, load=True)
        per_field: dict[str, list[np.ndarray]] = {k: [] for k in SMALL_SAMPLE_FIELDS}
        order = []
        scenario = np.empty(b, dtype=object)
        for p in np.unique(part_of).tolist():
            where = np.nonzero(part_of == p)[0]
            rows = local[where]
            fields = self._part(p).fields()
            for k in SMALL_SAMPLE_FIELDS:
                per_field[k].append(fields[k][rows])
            scenario[where] = self._part(p).scenes()["scenario_id"][fields["scene_index"][rows]]
            order.append(where)
        inverse = np.empty(b, dtype=np.int64)
        if order:
            inverse[np.concatenate(order)] = np.arange(b)
        out: dict[str, Any] = {"raster": raster}
        dims = self._dims()
        for k in SMALL_SAMPLE_FIELDS:
            spec = SCHEMA[k]
            if per_field[k]:
                out[k] = np.concatenate(per_field[k])[inverse]
            else:
                out[k] = np.zeros((0, *spec.item_shape(dims)), dtype=spec.dtype)
        out["scenario_id"] = scenario.astype(str) if b else np.zeros((0,), dtype="U1")
        names = np.array([p.name for p in self._parts] or [""], dtype=str)
        out["part"] = names[part_of] if b else np.zeros((0,), dtype="U1")
        out["global_scene_index"] = (
            self._index.scene_starts[part_of] + out["scene_index"].astype(np.int64)
            if b
            else np.zeros((0,), np.int64)
        )
        out["index"] = idx
        return out

    # -- scenes

    def get_scene(self, key: int | tuple[str, int]) -> dict[str, Any]:
        """One scene's ground truth: ``scenario_id``, ``gt_trajectory`` (A, 91, 7),
        ``gt_valid`` (A, 91), ``gt_object_id`` (A,), ``gt_object_type`` (A,), plus
        ``part`` and ``scene_index``. ``key`` is a global scene index (negative
        counts from the end) or ``(part name, scene index in the part)``."""
        self._check_pid()
        p, s = self._index.locate_scene(key)
        small = self._part(p).scenes()
        block = self._scene_block(p, s // SCENE_CHUNK)
        k = s % SCENE_CHUNK
        return {
            "scenario_id": str(small["scenario_id"][s]),
            "gt_trajectory": block["gt_trajectory"][k].copy(),
            "gt_valid": block["gt_valid"][k].copy(),
            "gt_object_id": small["gt_object_id"][s].copy(),
            "gt_object_type": small["gt_object_type"][s].copy(),
            "part": self._parts[p].name,
            "scene_index": s,
        }

    def get_sample_scene(self, index: int) -> dict[str, Any]:
        """The ground-truth scene of sample ``index`` (see :meth:`get_scene`), with the
        sample's ``agent_slot`` and ``object_id`` added."""
        self._check_pid()
        p, j = self._index.locate(self._index.norm(index))
        fields = self._part(p).fields()
        scene = self.get_scene((self._parts[p].name, int(fields["scene_index"][j])))
        scene["agent_slot"] = int(fields["agent_slot"][j])
        scene["object_id"] = int(fields["object_id"][j])
        return scene

    def _scene_block(self, p: int, b: int) -> dict[str, np.ndarray]:
        key = (p, b)
        block = self._scene_blocks.get(key)
        if block is not None:
            self._scene_blocks.move_to_end(key)
            return block
        a, e = b * SCENE_CHUNK, min((b + 1) * SCENE_CHUNK, self._parts[p].n_scenes)
        block = self._part(p).scene_block(a, e)
        self._scene_blocks[key] = block
        while len(self._scene_blocks) > self._SCENE_CACHE_SIZE:
            self._scene_blocks.popitem(last=False)
        return block


class CompressedRasters:
    """A store's rasters as stored: one compressed chunk (a few KB) per sample.

    For loaders that read rasters in one place and decode them in another, e.g. read
    in DataLoader worker processes and decode in the main process with a thread pool,
    so that only compressed bytes cross the process boundary. :meth:`read` returns
    sample ``index``'s chunk (one positional read on local storage), :meth:`decode`
    turns a chunk into the (C, H, W) uint8 raster; ``decode(read(i), out)`` fills
    ``out`` exactly as ``store.get_raster(i, out)`` does.

    Made by :meth:`Store.compressed_rasters`. Pickles as its store does (without open
    files), so it can be sent to worker processes; :meth:`decode` holds no lock and
    may run in several threads at once.
    """

    def __init__(self, store: Store):
        self._store = store

    @property
    def raster_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of a decoded raster."""
        return self._store.raster_shape

    def __len__(self) -> int:
        return len(self._store)

    def read(self, index: int) -> bytes | None:
        """The compressed chunk of sample ``index`` (negative counts from the end);
        None where the chunk is empty (it decodes to the array's fill value)."""
        return self._store.read_chunks([index])[0]

    def read_many(self, indices: Sequence[int]) -> list[bytes | None]:
        """The chunks of samples ``indices``, read at once (see
        :meth:`Store.read_chunks`)."""
        return self._store.read_chunks(indices)

    def decode(self, blob: bytes | None, out: np.ndarray) -> None:
        """Decode a chunk from :meth:`read` into ``out``, a (C, H, W) uint8 array."""
        shards = self._store._part(0).rasters.shards
        if shards is None:  # the parts' layout changed under the store
            raise StoreError(f"{self._store.url}: rasters no longer readable as chunks")
        if blob is None:
            out[...] = shards.fill_value
        else:
            shards.decode_into(blob, out)  # StoreError if it does not decode


def open_store(path_or_url: str | os.PathLike[str], *, fast: bool = True) -> Store:
    """Open a converted store for reading (local path, ``file://`` or any fsspec URL).

    Only committed parts are visible. A finalized store whose committed parts differ
    from the ``parts`` its root attributes recorded (a part missing, unrecorded or of
    other counts) or whose ``totals`` disagree raises
    :class:`~rasterkit.store.open_checks.DamagedStoreError` naming the parts and the
    repair; a store not finalized yet opens with its committed parts and an
    :class:`~rasterkit.store.open_checks.UnfinalizedStoreWarning`. A part whose files are
    missing, or that does not decode, raises ``DamagedStoreError`` when it is read.
    ``fast=False`` reads rasters through zarr indexing instead of the direct shard
    decoder (for comparison).
    """
    return Store(path_or_url, fast=fast)
