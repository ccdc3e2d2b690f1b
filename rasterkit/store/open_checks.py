"""What a store must hold, checked when it is opened and when a part is first read.

:func:`open_parts` compares a finalized store's recorded parts with one listing of
``parts/`` (an unfinalized one opens with an :class:`UnfinalizedStoreWarning`);
:func:`check_marker` checks a part's commit marker at its first read. Both raise
:class:`DamagedStoreError`. The full byte check is
:func:`rasterkit.store.verify.verify_store`.

Specification: docs/store-format.md, "Damage: what open, reads and verify check".
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rasterkit.errors import RasterkitWarning, StoreError
from rasterkit.store.format import (
    DEFAULT_SHARD_SAMPLES,
    PART_ARRAYS,
    PARTS_GROUP,
    TMP_PREFIX,
    PartInfo,
    committed_part,
    committed_parts,
    part_meta_key,
)
from rasterkit.store.location import Location

__all__ = [
    "DamagedStoreError",
    "PartMismatch",
    "UnfinalizedStoreWarning",
    "check_marker",
    "chunk_keys",
    "compare_parts",
    "expected_files",
    "lost_files",
    "missing_file",
    "open_parts",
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


def chunk_keys(array: str, length: int, shard_samples: int = DEFAULT_SHARD_SAMPLES) -> list[str]:
    """The chunk (or shard) keys of ``array`` of a part (:data:`PART_ARRAYS`), relative
    to the array, for ``length`` items (samples or scenes), as rasterkit writes them:
    the raster in shards of ``shard_samples`` samples, every other array in one chunk
    (or one shard) per part, none for an empty array."""
    if length <= 0:
        return []
    zeros = "/".join("0" * (PART_ARRAYS[array][1] - 1))
    if array == "raster":
        n_shards = -(-length // shard_samples)
        return [f"c/{s}/{zeros}" for s in range(n_shards)]
    return [f"c/0/{zeros}"]


def expected_files(info: PartInfo, shard_samples: int) -> list[str]:
    """Every file of part ``info`` but its group ``zarr.json``, relative to the part:
    each array's ``zarr.json`` and chunks (see :func:`chunk_keys`), by array."""
    keys = []
    for array, (level, _ndim) in PART_ARRAYS.items():
        length = info.n_samples if level == "sample" else info.n_scenes
        keys.append(f"{array}/zarr.json")
        keys.extend(f"{array}/{k}" for k in chunk_keys(array, length, shard_samples))
    return keys


def missing_file(prefix: str, key: str) -> str:
    """A missing file of a part (``prefix``) in words: its array and chunk key."""
    array, _, rest = key.partition("/")
    what = "metadata zarr.json" if rest == "zarr.json" else f"chunk {rest}"
    return (
        f"array {array}: {what} is missing ({prefix}/{key}; zarr would read it as its fill value)"
    )


def lost_files(loc: Location, part: str, keys: Sequence[str]) -> DamagedStoreError:
    """The error that files ``keys`` (relative to the part) of part ``part`` are
    missing: each array and chunk in words, and how to repair the part."""
    prefix = f"{PARTS_GROUP}/{part}"
    shown = "; ".join(missing_file(prefix, k) for k in keys[:_SHOWN])
    more = f"; and {len(keys) - _SHOWN} more" if len(keys) > _SHOWN else ""
    return DamagedStoreError(
        f"{loc.url}: damaged: part {part}: {shown}{more}; `rasterkit verify {loc.url}` "
        f"lists every problem; delete {prefix} and rerun the conversion with --resume "
        "to rewrite the part"
    )


def check_marker(loc: Location, info: PartInfo, blob: bytes | BaseException) -> dict[str, Any]:
    """The attributes of part ``info``'s commit marker (its group ``zarr.json``, read as
    ``blob`` or the error reading it raised), checked to say complete with the counts
    the root recorded; :class:`DamagedStoreError` naming the repair otherwise."""
    key = part_meta_key(info.name)
    if isinstance(blob, (FileNotFoundError, NotADirectoryError)):
        why = marker_state(loc, info.name, None)
    elif isinstance(blob, BaseException):
        raise DamagedStoreError(f"{loc.url}: {key} cannot be read: {blob}")
    else:
        why = marker_state(loc, info.name, blob)
    if why is None:
        attrs = json.loads(blob)["attributes"]
        got = (int(attrs["n_samples"]), int(attrs["n_scenes"]))
        if got == (info.n_samples, info.n_scenes):
            return dict(attrs)
        message = (
            f"part {info.name} holds {counted(got[0], 'sample')}, {counted(got[1], 'scene')}; "
            f"the root records {counted(info.n_samples, 'sample')}, "
            f"{counted(info.n_scenes, 'scene')}"
        )
    else:
        message = (
            f"part {info.name} ({counted(info.n_samples, 'sample')}, "
            f"{counted(info.n_scenes, 'scene')}) is recorded but not on storage: {why}"
        )
    raise DamagedStoreError(f"{loc.url}: damaged: {message}; {REPAIR.replace('STORE', loc.url)}")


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
    try:
        blob = loc.read(part_meta_key(name))
    except (FileNotFoundError, NotADirectoryError):
        blob = None
    return marker_state(loc, name, blob) or f"its {PARTS_GROUP}/{name}/zarr.json says it is"


def marker_state(loc: Location, name: str, blob: bytes | None) -> str | None:
    """Why part ``name``, whose commit marker holds ``blob`` (None: absent), is not a
    committed part, in words; None if it is one."""
    key = f"{PARTS_GROUP}/{name}"
    if blob is None:
        if not loc.exists(key):
            return f"no {key} directory"
        return f"its {key}/zarr.json (the commit marker) is missing"
    try:
        meta = json.loads(blob)
        attrs = meta.get("attributes") or {}
        complete = attrs.get("complete")
    except (ValueError, AttributeError):
        return f"its {key}/zarr.json is unreadable (truncated or corrupt)"
    if complete is not True:
        return f"its {key}/zarr.json does not say complete (never committed)"
    try:
        int(attrs["n_samples"]), int(attrs["n_scenes"])
    except (KeyError, TypeError, ValueError):
        return f"its {key}/zarr.json lacks n_samples or n_scenes"
    return None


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
        out.append(_unrecorded(on_storage[name]))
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


def open_parts(loc: Location, attrs: Mapping[str, Any]) -> list[PartInfo]:
    """The open check, and the parts a reader reads.

    A **finalized** store's parts are the root's ``parts`` list; they are checked
    against one listing of ``parts/`` (a recorded part without a directory, a
    committed part the root did not record) and the ``totals``, without reading any
    part (each part's commit marker is checked at its first read, by
    :func:`check_marker`). A mismatch raises :class:`DamagedStoreError` naming the
    parts and the repair. A store **not finalized** (a conversion is running or was
    interrupted, so parts legitimately appear) is read by its committed parts on
    storage (one marker read per part) with an :class:`UnfinalizedStoreWarning`.
    """
    if not attrs.get("finalized"):
        committed = committed_parts(loc)
        message = (
            f"{loc.url} is not finalized (a conversion is running or was interrupted; "
            f"`rasterkit convert ... --resume` finishes it): reading its "
            f"{counted(len(committed), 'committed part')}"
        )
        mismatches = compare_parts(loc, attrs, committed)
        if mismatches:
            message += f"; {_joined(mismatches)}"
        warnings.warn(UnfinalizedStoreWarning(message), stacklevel=4)
        return committed
    recorded = recorded_parts(attrs)
    present = {n for n in loc.listdir(PARTS_GROUP) if _is_part_entry(n)}
    mismatches = []
    for name, (n, s) in sorted(recorded.items()):
        if name not in present:
            mismatches.append(
                PartMismatch(
                    name,
                    f"part {name} ({counted(n, 'sample')}, {counted(s, 'scene')}) is recorded "
                    f"but not on storage: no {PARTS_GROUP}/{name} directory",
                )
            )
    for name in sorted(present - set(recorded)):
        info = committed_part(loc, name)  # only where the listing shows an extra entry
        if info is not None:
            mismatches.append(_unrecorded(info))
    mismatches.extend(_totals_mismatch(attrs, recorded))
    if mismatches:
        raise DamagedStoreError(
            f"{loc.url}: damaged: {_joined(mismatches)}; {REPAIR.replace('STORE', loc.url)}"
        )
    return [PartInfo(name, n, s) for name, (n, s) in sorted(recorded.items())]


def _is_part_entry(name: str) -> bool:
    """Whether ``name`` under ``parts/`` may be a part (not hidden, not a file of the
    group or a half-written file)."""
    return not name.startswith(".") and name != "zarr.json" and not name.endswith(".partial")


def _unrecorded(info: PartInfo) -> PartMismatch:
    """A committed part the root attributes did not record."""
    return PartMismatch(
        info.name,
        f"part {info.name} ({counted(info.n_samples, 'sample')}) is on storage but not "
        "recorded in the root attributes",
    )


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
