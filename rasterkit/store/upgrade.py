"""Bringing a store of format 1 up to format 2 in place (``rasterkit upgrade``).

:func:`upgrade_store` rewrites each part's small fields as the two record arrays and
keeps the rasters and ground truth; a killed upgrade is continued by running it again.

Specification: docs/store-format.md, "Format 1 and `rasterkit upgrade`".
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import numpy as np
import zarr

from rasterkit.errors import StoreError
from rasterkit.store.format import (
    COMPLETE_KEY,
    FORMAT_NAME,
    FORMAT_VERSION,
    N_AGENT_SLOTS,
    PART_ARRAYS,
    PARTS_GROUP,
    SCHEMA,
    SMALL_SAMPLE_FIELDS,
    SMALL_SCENE_FIELDS,
    PartInfo,
    committed_parts,
    part_meta_key,
)
from rasterkit.store.location import Location
from rasterkit.store.lock import StoreLock
from rasterkit.store.part_writer import add_record_arrays, group_meta, utc_now
from rasterkit.store.verify import MANIFEST_KEY, build_manifest, manifest_entry, read_manifest
from rasterkit.store.writer import write_root_attrs

__all__ = ["upgrade_store"]

#: The format this module upgrades from.
FROM_VERSION = 1


def upgrade_store(
    url: str, *, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """Upgrade the format-1 store at ``url`` to format 2 in place (module docstring).

    Holds the store's lock meanwhile (a conversion into it is refused, and it refuses
    to run beside one). ``progress(done, total)`` is called with parts done. Returns
    ``{"parts", "upgraded", "skipped"}``. Raises :class:`StoreError` where ``url`` is
    no rasterkit store, or one of another version than 1 or 2 (a store of format 2 is
    left as it is).
    """
    loc = Location(url)
    with StoreLock(url, command="rasterkit upgrade"):
        meta = _root_meta(loc)
        attrs = meta["attributes"]
        if attrs.get("format_version") == FORMAT_VERSION:
            return {"parts": len(attrs.get("parts", [])), "upgraded": 0, "skipped": 0}
        c, h, w = (int(v) for v in attrs["raster_shape"])
        dims = {"C": c, "H": h, "W": w, "A": int(attrs.get("n_agent_slots", N_AGENT_SLOTS))}
        parts = committed_parts(loc)
        done = skipped = 0
        for k, info in enumerate(parts):
            if _upgrade_part(loc, info, dims):
                done += 1
            else:
                skipped += 1
            if progress is not None:
                progress(k + 1, len(parts))
        attrs["format_version"] = FORMAT_VERSION
        attrs["upgraded"] = {"from": FROM_VERSION, "at": utc_now()}
        write_root_attrs(loc, attrs)
    return {"parts": len(parts), "upgraded": done, "skipped": skipped}


def _root_meta(loc: Location) -> dict[str, Any]:
    """The root group's metadata, checked to be a rasterkit store of format 1 or 2."""
    try:
        meta = loc.read_json("zarr.json")
    except FileNotFoundError:
        raise StoreError(f"{loc.url}: no rasterkit store there (no zarr.json)") from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"{loc.url}: unreadable root metadata: {exc}") from exc
    attrs = meta.get("attributes") or {}
    if attrs.get("format") != FORMAT_NAME:
        raise StoreError(f"{loc.url}: not a rasterkit store")
    version = attrs.get("format_version")
    if version not in (FROM_VERSION, FORMAT_VERSION):
        raise StoreError(
            f"{loc.url}: store format version {version!r}; `rasterkit upgrade` upgrades "
            f"version {FROM_VERSION} to {FORMAT_VERSION}"
        )
    return meta


def _upgrade_part(loc: Location, info: PartInfo, dims: dict[str, int]) -> bool:
    """Rewrite one part's small fields as record arrays; False if it was done already."""
    prefix = f"{PARTS_GROUP}/{info.name}"
    part_meta = loc.read_json(part_meta_key(info.name))
    part_attrs = dict(part_meta.get("attributes") or {})
    old_arrays = [f"{prefix}/{k}" for k in (*SMALL_SAMPLE_FIELDS, *SMALL_SCENE_FIELDS)]
    if "records" in part_attrs:
        for key in old_arrays:
            loc.remove(key)
        return False
    store = loc.zarr_store(read_only=True)
    fields = {}
    for name in (*SMALL_SAMPLE_FIELDS, *SMALL_SCENE_FIELDS):
        where = f"{loc.url}: {prefix}/{name}"
        try:
            arr = zarr.open_array(store, path=f"{prefix}/{name}", mode="r")
            value = np.asarray(arr[...])
        except Exception as exc:
            raise StoreError(f"{where} is unreadable ({type(exc).__name__}: {exc})") from exc
        if SCHEMA[name].dtype == "str":
            value = np.array([str(v) for v in value.tolist()], dtype=str)
        n = info.n_samples if SCHEMA[name].level == "sample" else info.n_scenes
        if len(value) != n:
            raise StoreError(f"{where}: {len(value)} items where the part has {n}")
        fields[name] = value
    files: dict[str, Any] = {}
    group = zarr.create_group(store=zarr.storage.MemoryStore(files))
    layouts = add_record_arrays(
        group,
        {k: fields[k] for k in SMALL_SAMPLE_FIELDS},
        {k: fields[k] for k in SMALL_SCENE_FIELDS},
        dims,
    )
    new = {k: v.to_bytes() for k, v in files.items() if k != "zarr.json"}
    part_attrs["records"] = layouts
    part_attrs[MANIFEST_KEY] = build_manifest(_manifest(loc, prefix, part_attrs, new))
    loc.write_many({f"{prefix}/{k}": v for k, v in new.items()})
    loc.write(part_meta_key(info.name), group_meta(part_attrs))  # the part is format 2 now
    for key in (*old_arrays, f"{prefix}/{COMPLETE_KEY}"):
        with contextlib.suppress(FileNotFoundError):
            loc.remove(key)
    return True


def _manifest(
    loc: Location, prefix: str, part_attrs: dict[str, Any], new: dict[str, bytes]
) -> dict[str, str]:
    """The format-2 manifest of a part: the kept files' entries (from the old manifest,
    or computed from their bytes where the part had none) and the new files'."""
    old = read_manifest(part_attrs) or {}
    kept = [k for k in loc.file_sizes(prefix) if k.split("/", 1)[0] in PART_ARRAYS]
    kept = [k for k in kept if k.split("/", 1)[0] not in ("samples", "scenes")]
    entries = {}
    for key in kept:
        if key in old:
            size, crc = old[key]
            entries[key] = f"{size} {crc}"
        else:
            entries[key] = manifest_entry(loc.read(f"{prefix}/{key}"))
    entries.update({k: manifest_entry(v) for k, v in new.items()})
    return entries
