"""What a store must hold, checked when it is opened and when a part is first read.

Two checks keep a damaged store from reading as a smaller or zero-filled one:

* **At open** (:func:`check_parts`), the committed parts on storage are compared with
  the list the root attributes recorded (``parts``: name, samples, scenes) and, in a
  finalized store, with its ``totals``. A finalized store whose parts differ fails to
  open with :class:`DamagedStoreError` naming the parts and the repair; a store that
  is not finalized (a conversion is running or was interrupted, so parts legitimately
  appear) opens with its committed parts and an :class:`UnfinalizedStoreWarning`.
  This costs nothing beyond the reads open does anyway (one ``zarr.json`` per part),
  except on the error path.
* **At a part's first read** (:func:`check_part_files`), every file the writer wrote
  for the part (:func:`expected_files`: each array's ``zarr.json`` and every chunk,
  the writer writes them all with ``write_empty_chunks``) must be present, so that a
  missing chunk is an error naming the array, part and chunk, never zarr's fill
  value. One ``stat`` per file on local storage, one listing per part on fsspec.

The full check of every byte against the per-part manifest is
:func:`rasterkit.store.verify.verify_store` (``rasterkit verify``).
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rasterkit.errors import RasterkitWarning, StoreError
from rasterkit.store.format import (
    PARTS_GROUP,
    SCHEMA,
    TMP_PREFIX,
    PartInfo,
    part_meta_key,
)
from rasterkit.store.location import Location

__all__ = [
    "DamagedStoreError",
    "PartMismatch",
    "UnfinalizedStoreWarning",
    "check_part_files",
    "check_parts",
    "chunk_keys",
    "compare_parts",
    "expected_files",
    "part_state",
    "recorded_parts",
]

#: How to repair a store whose parts are missing or differ, for error messages.
REPAIR = (
    "to repair, rerun the conversion with --resume (`rasterkit convert INPUTS... STORE "
    "--resume` rewrites missing parts and records the parts on storage; delete a damaged "
    "part's directory first to have it rewritten); `rasterkit verify STORE` checks every file"
)
#: At most this many problems are spelled out in one message.
_SHOWN = 5


class DamagedStoreError(StoreError):
    """A store whose files or metadata were lost or changed after they were written:
    a part missing or other than recorded, a chunk missing, bytes that do not decode."""


class UnfinalizedStoreWarning(RasterkitWarning):
    """A store opened before its conversion finished: a conversion is running or was
    interrupted, so its parts may still change; only committed parts are read."""


# ------------------------------------------------------------- expected files


def chunk_keys(field: str, length: int, shard_samples: int) -> list[str]:
    """The chunk (or shard) keys of array ``field`` of a part, relative to the array,
    for ``length`` items (samples or scenes), as rasterkit writes them: the raster in
    shards of ``shard_samples`` samples, every other array in one chunk (or one shard)
    per part, none for an empty array."""
    if length <= 0:
        return []
    zeros = "/".join("0" * len(SCHEMA[field].shape))
    if field == "raster":
        n_shards = -(-length // shard_samples)
        return [f"c/{s}/{zeros}" for s in range(n_shards)]
    return [f"c/0/{zeros}" if zeros else "c/0"]


def expected_files(info: PartInfo, shard_samples: int) -> list[str]:
    """Every file of part ``info`` but its group ``zarr.json``, relative to the part:
    each array's ``zarr.json`` and chunks (see :func:`chunk_keys`), by array."""
    keys = []
    for field, spec in SCHEMA.items():
        length = info.n_samples if spec.level == "sample" else info.n_scenes
        keys.append(f"{field}/zarr.json")
        keys.extend(f"{field}/{k}" for k in chunk_keys(field, length, shard_samples))
    return keys


def check_part_files(loc: Location, info: PartInfo, shard_samples: int) -> None:
    """Raise :class:`DamagedStoreError` naming the array, part and key of every file of
    part ``info`` that :func:`expected_files` lists and storage lacks.

    Local storage: one ``stat`` per file. fsspec: one listing of the part.
    """
    prefix = f"{PARTS_GROUP}/{info.name}"
    keys = expected_files(info, shard_samples)
    if loc.local:
        missing = [k for k in keys if not os.path.isfile(loc.path(f"{prefix}/{k}"))]
    else:
        present = loc.file_sizes(prefix)
        missing = [k for k in keys if k not in present]
    if missing:
        shown = "; ".join(_missing_file(prefix, k) for k in missing[:_SHOWN])
        more = f"; and {len(missing) - _SHOWN} more" if len(missing) > _SHOWN else ""
        raise DamagedStoreError(
            f"{loc.url}: damaged: part {info.name}: {shown}{more} (zarr would read it as "
            f"its fill value); `rasterkit verify {loc.url}` lists every problem; delete "
            f"{prefix} and rerun the conversion with --resume to rewrite the part"
        )


def _missing_file(prefix: str, key: str) -> str:
    """A missing file of a part (``prefix``) in words: its array and chunk key."""
    array, _, rest = key.partition("/")
    what = "metadata zarr.json" if rest == "zarr.json" else f"chunk {rest}"
    return f"array {array}: {what} is missing ({prefix}/{key})"


# ------------------------------------------------------ parts against the root


@dataclass(frozen=True)
class PartMismatch:
    """One way the parts on storage differ from what the root attributes recorded.
    ``part`` is None for a problem of the root attributes themselves."""

    part: str | None
    message: str


def recorded_parts(attrs: Mapping[str, Any]) -> dict[str, tuple[int, int]]:
    """The root attributes' ``parts`` list as {name: (samples, scenes)}; raises
    :class:`DamagedStoreError` if it is not a list of such entries."""
    out: dict[str, tuple[int, int]] = {}
    entries = attrs.get("parts", [])
    try:
        for p in entries:
            out[str(p["name"])] = (int(p["samples"]), int(p["scenes"]))
    except (TypeError, KeyError, ValueError):
        raise DamagedStoreError(
            "the root attributes' parts list is not a list of {name, samples, scenes}"
        ) from None
    return out


def part_state(loc: Location, name: str) -> str:
    """Why part ``name`` is not committed, in words (for messages)."""
    key = f"{PARTS_GROUP}/{name}"
    try:
        blob = loc.read(part_meta_key(name))
    except (FileNotFoundError, NotADirectoryError):
        if not loc.exists(key):
            return f"no {key} directory"
        return f"its {key}/zarr.json (the commit marker) is missing"
    try:
        meta = json.loads(blob)
        complete = (meta.get("attributes") or {}).get("complete")
    except (ValueError, AttributeError):
        return f"its {key}/zarr.json is unreadable (truncated or corrupt)"
    if complete is not True:
        return f"its {key}/zarr.json does not say complete (never committed)"
    return f"its {key}/zarr.json lacks n_samples or n_scenes"


def compare_parts(
    loc: Location, attrs: Mapping[str, Any], committed: Sequence[PartInfo]
) -> list[PartMismatch]:
    """How the ``committed`` parts differ from the root attributes' ``parts`` list (and,
    once finalized, from its ``totals``): recorded parts missing on storage (with why,
    see :func:`part_state`), committed parts not recorded, other counts."""
    try:
        recorded = recorded_parts(attrs)
    except DamagedStoreError as exc:
        return [PartMismatch(None, str(exc))]
    on_storage = {p.name: p for p in committed}
    out = []
    for name, (n, s) in sorted(recorded.items()):
        info = on_storage.get(name)
        if info is None:
            out.append(
                PartMismatch(
                    name,
                    f"part {name} ({counted(n, 'sample')}, {counted(s, 'scene')}) is "
                    "recorded but not on storage: "
                    f"{part_state(loc, name)}",
                )
            )
        elif (info.n_samples, info.n_scenes) != (n, s):
            out.append(
                PartMismatch(
                    name,
                    f"part {name} holds {counted(info.n_samples, 'sample')}, "
                    f"{counted(info.n_scenes, 'scene')}; the root records "
                    f"{counted(n, 'sample')}, {counted(s, 'scene')}",
                )
            )
    for name in sorted(set(on_storage) - set(recorded)):
        info = on_storage[name]
        out.append(
            PartMismatch(
                name,
                f"part {name} ({counted(info.n_samples, 'sample')}) is on storage but not "
                "recorded "
                "in the root attributes",
            )
        )
    if attrs.get("finalized"):
        out.extend(_totals_mismatch(attrs, recorded))
    return out


def _totals_mismatch(
    attrs: Mapping[str, Any], recorded: Mapping[str, tuple[int, int]]
) -> list[PartMismatch]:
    """The root's ``totals`` against the sums of its ``parts`` list."""
    want = {
        "parts": len(recorded),
        "samples": sum(n for n, _ in recorded.values()),
        "scenes": sum(s for _, s in recorded.values()),
    }
    totals = attrs.get("totals")
    if not isinstance(totals, Mapping) or any(totals.get(k) != v for k, v in want.items()):
        return [
            PartMismatch(
                None,
                f"the root's totals {json.dumps(totals)} disagree with its parts list "
                f"({want['parts']} parts, {want['samples']} samples, {want['scenes']} scenes)",
            )
        ]
    return []


def check_parts(loc: Location, attrs: Mapping[str, Any], committed: Sequence[PartInfo]) -> None:
    """The open check: raise :class:`DamagedStoreError` if the store is finalized and its
    committed parts differ from the root attributes (:func:`compare_parts`); warn
    (:class:`UnfinalizedStoreWarning`) if it is not finalized."""
    mismatches = compare_parts(loc, attrs, committed)
    if attrs.get("finalized"):
        if mismatches:
            raise DamagedStoreError(
                f"{loc.url}: damaged: {_joined(mismatches)}; {REPAIR.replace('STORE', loc.url)}"
            )
        return
    message = (
        f"{loc.url} is not finalized (a conversion is running or was interrupted; "
        f"`rasterkit convert ... --resume` finishes it): reading its "
        f"{counted(len(committed), 'committed part')}"
    )
    if mismatches:
        message += f"; {_joined(mismatches)}"
    warnings.warn(UnfinalizedStoreWarning(message), stacklevel=4)


def counted(n: int, what: str) -> str:
    """``n`` and ``what``, plural unless ``n`` is 1: "1 scene", "4 scenes"."""
    return f"{n} {what}{'' if n == 1 else 's'}"


def _joined(mismatches: Sequence[PartMismatch]) -> str:
    """The first few mismatches in one line."""
    text = "; ".join(m.message for m in mismatches[:_SHOWN])
    if len(mismatches) > _SHOWN:
        text += f"; and {len(mismatches) - _SHOWN} more"
    return text


def stray_entries(loc: Location, committed: Sequence[PartInfo]) -> list[str]:
    """Names under ``parts/`` that are neither committed parts nor the group's
    ``zarr.json``: temporary and uncommitted parts (resume and finalize remove them)."""
    names = {p.name for p in committed}
    return [
        n
        for n in loc.listdir(PARTS_GROUP)
        if n != "zarr.json" and n not in names and not n.endswith(".partial")
    ]


def is_temporary(name: str) -> bool:
    """Whether ``name`` under ``parts/`` is a part being written (never read)."""
    return name.startswith(TMP_PREFIX)
