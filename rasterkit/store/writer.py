"""Writing a store, the coordinator's side: creating or resuming it, recording parts,
finalizing.

:func:`create_store` makes the root group, or resumes a store (checking that the new
conversion matches it, removing stale parts and recording committed parts the root
attributes missed), and returns a :class:`StoreWriter`. Workers write parts with
:func:`rasterkit.store.part_writer.write_part`; the coordinator then calls
:meth:`StoreWriter.record_part` and finally :meth:`StoreWriter.finalize`.
Specification: docs/store-format.md.
"""

from __future__ import annotations

import copy
import json
import os
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import zarr

from rasterkit.errors import RasterkitWarning, StoreError, StoreExistsError
from rasterkit.store.format import (
    DEFAULT_RASTER_CODEC,
    DEFAULT_SHARD_SAMPLES,
    FORMAT_NAME,
    FORMAT_VERSION,
    N_AGENT_SLOTS,
    PARTS_GROUP,
    SCHEMA,
    committed_parts,
    part_info,
    part_meta_key,
    read_root_attrs,
    resolve_codec,
)
from rasterkit.store.location import Location
from rasterkit.store.part_writer import group_meta, jsonable, rasterkit_version, utc_now, write_part
from rasterkit.store.verify import read_manifest

__all__ = ["DuplicateScenarioWarning", "StoreWriter", "create_store"]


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
            source = jsonable(dict(source_info), "source_info")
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
    spec = jsonable(dict(raster_spec), "raster_spec")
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
        new_options = None if options is None else jsonable(dict(options), "options")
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
        "rasterkit_version": rasterkit_version(),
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
        "options": jsonable(dict(options or {}), "options"),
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
