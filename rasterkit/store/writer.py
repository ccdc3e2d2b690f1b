"""Writing a store: the coordinator's :class:`StoreWriter` and the workers' parts.

:func:`create_store` (the coordinator) makes the root group, or resumes a store
(checking that the new conversion matches it, removing stale parts and recording
committed parts the root attributes missed), and returns a :class:`StoreWriter`.
Workers call :func:`write_part` (or :class:`PartWriter` to stream a large part shard
by shard) with the store's URL; the coordinator then calls
:meth:`StoreWriter.record_part` and finally :meth:`StoreWriter.finalize`.

A part is committed by its group's ``zarr.json`` (attribute ``complete: true``):
on local file systems the part is written in a ``.tmp-...`` directory that is
renamed into place; where the location cannot rename (object stores), every other
file of the part is written first and the group's ``zarr.json`` last.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import json
import os
import uuid
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import google_crc32c
import numpy as np
import zarr

from rasterkit.errors import RasterkitWarning, StoreError, StoreExistsError
from rasterkit.store.format import (
    DEFAULT_RASTER_CODEC,
    DEFAULT_SHARD_SAMPLES,
    FORMAT_NAME,
    FORMAT_VERSION,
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
    committed_parts,
    pack_records,
    part_info,
    part_meta_key,
    raster_array,
    read_root_attrs,
    record_layout,
    resolve_codec,
    validate_fields,
    zarr_compressors,
)
from rasterkit.store.location import Location
from rasterkit.store.verify import MANIFEST_KEY, build_manifest, manifest_entry, read_manifest

__all__ = ["DuplicateScenarioWarning", "PartWriter", "StoreWriter", "create_store", "write_part"]


def _rasterkit_version() -> str:
    try:
        from importlib.metadata import version

        return version("rasterkit")
    except Exception:
        return "0.1.0+source"


def utc_now() -> str:
    """The time now, UTC, ISO 8601 to the second (the stores' time attributes)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _jsonable(value: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what} must be JSON-serialisable: {exc}") from exc


def group_meta(attrs: Mapping[str, Any]) -> bytes:
    """The ``zarr.json`` of a zarr v3 group with ``attrs``, as zarr-python writes it."""
    doc = {"attributes": _jsonable(dict(attrs), "group attributes"), "zarr_format": 3}
    return json.dumps({**doc, "node_type": "group"}, indent=2).encode()


def write_root_attrs(loc: Location, attrs: Mapping[str, Any]) -> None:
    """Replace the root group's attributes (only the coordinator calls this): one
    write of the root ``zarr.json``."""
    loc.write("zarr.json", group_meta(attrs))


def _stale_parts(loc: Location) -> list[str]:
    """Keys under parts/ that are not committed parts: tmp parts and uncommitted parts."""
    committed = {p.name for p in committed_parts(loc)}
    return [
        f"{PARTS_GROUP}/{n}"
        for n in loc.listdir(PARTS_GROUP)
        if n != "zarr.json" and n not in committed and not n.endswith(".partial")
    ]


# --------------------------------------------------------------------- coordinator


class StoreWriter:
    """The coordinator's handle on a store being written (see :func:`create_store`).

    It owns the root attributes; workers write parts with :func:`write_part` and the
    coordinator records them here. Holds no open files.
    """

    def __init__(self, loc: Location, attrs: dict[str, Any]):
        self._loc = loc
        self._attrs = attrs

    @property
    def url(self) -> str:
        """The store's path or URL, to hand to worker processes."""
        return self._loc.url

    @property
    def attrs(self) -> dict[str, Any]:
        """A copy of the root attributes as last written."""
        return copy.deepcopy(self._attrs)

    def completed_parts(self) -> set[str]:
        """Names of the parts committed on storage (the ones resume must not redo)."""
        return {p.name for p in committed_parts(self._loc)}

    def write_part(
        self,
        part_name: str,
        samples: Mapping[str, Any],
        scenes: Mapping[str, Any],
        attrs: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Write and commit one part in this process (same as :func:`write_part`)."""
        return write_part(self.url, part_name, samples, scenes, attrs)

    def record_part(self, part_name: str, source_info: Mapping[str, Any] | None = None) -> None:
        """Add a committed part and its source's provenance to the root attributes.

        ``source_info`` (JSON-able: path, size bytes, records, samples, skipped...)
        is stored in ``sources`` with ``part`` set to ``part_name``; recording a part
        again replaces its entries. Raises :class:`StoreError` if the part is not
        committed.
        """
        entry = _part_entry(self._loc, part_name)
        if entry is None:
            raise StoreError(f"{self.url}: part {part_name!r} is not committed")
        parts = [p for p in self._attrs.get("parts", []) if p["name"] != part_name]
        parts.append(entry)
        self._attrs["parts"] = sorted(parts, key=lambda p: p["name"])
        if source_info is not None:
            source = _jsonable(dict(source_info), "source_info")
            source["part"] = part_name
            sources = [s for s in self._attrs.get("sources", []) if s.get("part") != part_name]
            sources.append(source)
            self._attrs["sources"] = sorted(sources, key=lambda s: s["part"])
        self._attrs["modified"] = utc_now()
        write_root_attrs(self._loc, self._attrs)

    def finalize(self) -> dict[str, Any]:
        """Mark the conversion finished: totals and a ``finalized`` time in the root
        attributes. Returns the totals. Resuming a finalized store is allowed.

        Stale temporary and uncommitted parts (left by a worker that died mid-part
        and whose task was rerun elsewhere) are removed first; call this only once
        no part writer of the store is still running."""
        for key in _stale_parts(self._loc):
            self._loc.remove(key)
        parts = self._attrs.get("parts", [])
        totals = {
            "parts": len(parts),
            "samples": sum(p["samples"] for p in parts),
            "scenes": sum(p["scenes"] for p in parts),
        }
        self._attrs["totals"] = totals
        self._attrs["finalized"] = utc_now()
        write_root_attrs(self._loc, self._attrs)
        _warn_duplicate_scenarios(self._loc.url)
        return dict(totals)


class DuplicateScenarioWarning(RasterkitWarning):
    """A finished store holds one scenario in more than one scene (the same scenes
    converted twice): its samples would be trained on twice and cannot be predicted
    or evaluated apart."""


def _warn_duplicate_scenarios(url: str) -> None:
    """Warn (:class:`DuplicateScenarioWarning`) naming the scenarios that the finished
    store at ``url`` holds more than once, and their parts."""
    from rasterkit.store.reader import open_store

    try:
        dups = open_store(url).duplicate_scenarios()
    except StoreError:  # damaged: its next open says so, in words
        return
    if dups:
        shown = "; ".join(f"{sid} in parts {', '.join(p)}" for sid, p in list(dups.items())[:5])
        more = f"; and {len(dups) - 5} more" if len(dups) > 5 else ""
        warnings.warn(
            DuplicateScenarioWarning(
                f"{url}: {len(dups)} scenarios appear in more than one scene: {shown}{more} "
                "(the same input converted twice?); predict, evaluate and submit refuse "
                "such a store"
            ),
            stacklevel=3,
        )


def create_store(
    path_or_url: str | os.PathLike[str],
    *,
    raster_spec: Mapping[str, Any],
    channel_names: Sequence[str],
    options: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    resume: bool = False,
    raster_codec: str | Mapping[str, Any] = DEFAULT_RASTER_CODEC,
    shard_samples: int = DEFAULT_SHARD_SAMPLES,
    raster_shape: Sequence[int] | None = None,
    may_enable: Sequence[str] = (),
) -> StoreWriter:
    """Create (or resume) a store and return the coordinator's :class:`StoreWriter`.

    An existing store is left alone unless ``overwrite`` (delete and recreate; only
    a rasterkit store or an empty directory is deleted) or ``resume`` (keep its
    committed parts, remove stale temporary and uncommitted parts, record committed
    parts the root attributes missed). Resuming checks that the stored raster spec,
    channel names, raster codec and shard size equal the new ones and raises
    :class:`StoreError` otherwise, and so do the ``options``, but for the keys in
    ``may_enable``, which a resume may turn from false to true (the stored options
    then say true). ``raster_shape`` (C, H, W) defaults to the number of channel names
    and the spec's ``geometry.image_size`` (width, height).
    """
    if overwrite and resume:
        raise StoreError("pass overwrite=True or resume=True, not both")
    loc = Location(path_or_url)
    spec = _jsonable(dict(raster_spec), "raster_spec")
    names = [str(c) for c in channel_names]
    spec_names = spec.get("channel_names")
    if spec_names is not None and list(spec_names) != names:
        raise StoreError(
            f"channel_names ({len(names)}) differ from the raster spec's channel_names "
            f"({len(spec_names)})"
        )
    shape = _raster_dims(spec, names, raster_shape)
    codec = resolve_codec(raster_codec)
    if shard_samples < 1:
        raise StoreError(f"shard_samples must be >= 1, got {shard_samples}")
    exists = loc.exists("zarr.json")
    if exists and resume:
        new_options = None if options is None else _jsonable(dict(options), "options")
        return _resume(
            loc, spec, names, shape, codec, int(shard_samples), new_options, set(may_enable)
        )
    if exists and not overwrite:
        raise StoreExistsError(
            f"{loc.url} already exists; pass overwrite=True to replace it or resume=True "
            "to continue it",
            loc.url,
        )
    if overwrite:
        _remove_existing(loc)
    elif loc.holds_other_files():
        raise StoreError(f"{loc.url} is a non-empty directory that is not a rasterkit store")

    attrs = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "rasterkit_version": _rasterkit_version(),
        "zarr_version": zarr.__version__,
        "created": utc_now(),
        "raster": spec,
        "channel_names": names,
        "raster_shape": shape,
        "raster_codec": codec,
        "shard_samples": int(shard_samples),
        "n_agent_slots": N_AGENT_SLOTS,
        "schema": {k: f.to_dict() for k, f in SCHEMA.items()},
        "parts": [],
        "sources": [],
        "options": _jsonable(dict(options or {}), "options"),
    }
    loc.write_many({f"{PARTS_GROUP}/zarr.json": group_meta({})})
    write_root_attrs(loc, attrs)
    return StoreWriter(loc, attrs)


def _raster_dims(
    raster_spec: Mapping[str, Any],
    channel_names: Sequence[str],
    raster_shape: Sequence[int] | None,
) -> list[int]:
    """[C, H, W]: C from the channel names, H x W from ``raster_shape`` or the spec's
    ``geometry.image_size`` (width, height); both, if given, must agree."""
    c = len(channel_names)
    geometry = raster_spec.get("geometry")
    size = geometry.get("image_size") if isinstance(geometry, Mapping) else None
    if size is None:
        size = raster_spec.get("image_size")
    from_spec = None
    if size is not None:
        if isinstance(size, (int, np.integer)):
            from_spec = [c, int(size), int(size)]
        else:
            width, height = (int(v) for v in size)
            from_spec = [c, height, width]
    if raster_shape is not None:
        shape = [int(v) for v in raster_shape]
        if len(shape) != 3 or shape[0] != c:
            raise StoreError(
                f"raster_shape {tuple(shape)} must be (C, H, W) with C = {c} channel names"
            )
        if from_spec is not None and from_spec != shape:
            raise StoreError(
                f"raster_shape {tuple(shape)} disagrees with the spec's image_size "
                f"(width, height) {tuple(size)} -> (C, H, W) {tuple(from_spec)}"
            )
        return shape
    if from_spec is None:
        raise StoreError(
            "cannot tell the raster size: the raster spec has no geometry.image_size "
            "(width, height); pass raster_shape=(C, H, W)"
        )
    return from_spec


def _remove_existing(loc: Location) -> None:
    if loc.exists("zarr.json"):
        try:
            read_root_attrs(loc)
        except StoreError as exc:
            if "format version" not in str(exc):
                raise StoreError(
                    f"refusing to overwrite {loc.url}: it is not a rasterkit store ({exc})"
                ) from None
        loc.remove("")
    elif loc.holds_other_files():
        raise StoreError(f"refusing to overwrite {loc.url}: non-empty and not a rasterkit store")


# -------------------------------------------------------------------------- resume


def _resume(
    loc: Location,
    spec: dict[str, Any],
    names: list[str],
    shape: list[int],
    codec: dict[str, Any],
    shard_samples: int,
    options: dict[str, Any] | None,
    may_enable: set[str],
) -> StoreWriter:
    """Continue the existing store at ``loc``: check it matches (before anything is
    changed: a refused resume leaves the store as it was), drop stale parts, record
    committed parts the root attributes missed and the options enabled now."""
    attrs = read_root_attrs(loc)
    old = attrs.get("options") or {}
    enabled = {k: options[k] for k in may_enable if options and options.get(k) and not old.get(k)}
    checked = None if options is None else {**options, **{k: old.get(k) for k in enabled}}
    _check_resume(loc, attrs, spec, names, shape, codec, shard_samples, checked)
    attrs["options"] = {**old, **enabled}
    for key in _stale_parts(loc):
        loc.remove(key)
    _reconcile_parts(loc, attrs)
    attrs["modified"] = utc_now()
    attrs.pop("finalized", None)
    write_root_attrs(loc, attrs)
    return StoreWriter(loc, attrs)


def _check_resume(
    loc: Location,
    attrs: Mapping[str, Any],
    spec: Mapping[str, Any],
    names: list[str],
    shape: list[int],
    codec: Mapping[str, Any],
    shard_samples: int,
    options: Mapping[str, Any] | None,
) -> None:
    """Raise :class:`StoreError` unless the store at ``loc`` was written with this
    spec, layout and (when given) these conversion options."""
    stored = attrs.get("raster")
    if stored != spec:
        keys = sorted(set(stored or {}) | set(spec))
        diff = [k for k in keys if (stored or {}).get(k) != spec.get(k)]
        raise StoreError(
            f"cannot resume {loc.url}: its raster spec differs from the new one "
            f"(keys {', '.join(diff)}; stored preset {(stored or {}).get('preset')!r}, "
            f"new {spec.get('preset')!r}); use overwrite=True or another output"
        )
    checks = [
        ("channel names", attrs.get("channel_names"), names),
        ("raster shape", attrs.get("raster_shape"), shape),
        ("raster codec", attrs.get("raster_codec"), dict(codec)),
        ("shard size", attrs.get("shard_samples"), shard_samples),
    ]
    for what, old, new in checks:
        if old != new:
            raise StoreError(f"cannot resume {loc.url}: {what} {old!r} stored, {new!r} given")
    if options is not None:
        old = attrs.get("options") or {}
        diffs = [k for k in sorted(set(old) | set(options)) if old.get(k) != options.get(k)]
        if diffs:
            raise StoreError(
                f"{loc.url}: cannot resume with different options ({', '.join(diffs)}); "
                "use the original inputs and options, or --overwrite"
            )


def _part_entry(loc: Location, name: str) -> dict[str, Any] | None:
    """The root's ``parts`` entry of committed part ``name`` (None if it is not
    committed): its counts, and the bytes and files it holds (from its manifest), so
    that ``rasterkit info`` need not list the store."""
    try:
        blob = loc.read(part_meta_key(name))
    except (FileNotFoundError, NotADirectoryError):
        return None
    info = part_info(name, blob)
    if info is None:
        return None
    try:
        files = read_manifest(json.loads(blob)["attributes"]) or {}
    except ValueError:
        files = {}
    return {
        "name": name,
        "samples": info.n_samples,
        "scenes": info.n_scenes,
        "bytes": len(blob) + sum(size for size, _ in files.values()),
        "files": 1 + len(files),
    }


def _reconcile_parts(loc: Location, attrs: dict[str, Any]) -> None:
    """Make the root ``parts`` list equal the committed parts on storage."""
    committed = committed_parts(loc)
    names = {p.name for p in committed}
    old = {p["name"]: p for p in attrs.get("parts", [])}
    known = set(old)
    entries = []
    for p in committed:
        entry = old.get(p.name)
        if entry is None or (entry["samples"], entry["scenes"]) != (p.n_samples, p.n_scenes):
            entry = _part_entry(loc, p.name)
        if entry is not None:
            entries.append(entry)
    attrs["parts"] = entries
    attrs["sources"] = [s for s in attrs.get("sources", []) if s.get("part") in names]
    have_source = {s.get("part") for s in attrs["sources"]}
    for p in committed:
        if p.name in known and p.name in have_source:
            continue
        try:
            meta = loc.read_json(part_meta_key(p.name))
        except (FileNotFoundError, ValueError):
            continue
        part_attrs = (meta.get("attributes") or {}).get("attrs") or {}
        source = part_attrs.get("source_info", part_attrs.get("source"))
        if isinstance(source, str):
            source = {"path": source}
        if isinstance(source, Mapping) and p.name not in have_source:
            attrs["sources"].append({**source, "part": p.name})
    attrs["sources"].sort(key=lambda s: s["part"])


# -------------------------------------------------------------------------- parts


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
        self._attrs = _jsonable(dict(attrs or {}), "part attrs")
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
            self._attrs.update(_jsonable(dict(attrs), "part attrs"))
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
                "rasterkit_version": _rasterkit_version(),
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
