"""Checksums of every file of a part, and the full check of a store (``rasterkit verify``).

The part manifest (size and crc32c of every other file of a part) is built at commit;
:func:`verify_store` reads every file of every committed part against it and returns a
:class:`VerifyReport`.

Specification: docs/store-format.md, "Checksums: the part manifest" and "Damage: what
open, reads and verify check".
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import google_crc32c

from rasterkit.errors import StoreError
from rasterkit.store.format import (
    COMPLETE_KEY,
    DEFAULT_SHARD_SAMPLES,
    PART_ARRAYS,
    PARTS_GROUP,
    PartInfo,
    committed_parts,
    part_meta_key,
    read_root_attrs,
)
from rasterkit.store.location import Location
from rasterkit.store.open_checks import (
    compare_parts,
    counted,
    expected_files,
    is_temporary,
    part_state,
    recorded_parts,
    stray_entries,
)

__all__ = [
    "CHECKSUM",
    "MANIFEST_KEY",
    "Finding",
    "VerifyReport",
    "build_manifest",
    "manifest_entry",
    "read_manifest",
    "verify_store",
]

#: The part attribute that holds the manifest.
MANIFEST_KEY = "manifest"
#: The checksum the manifest records.
CHECKSUM = "crc32c"
#: Bytes fetched in one batched read on fsspec.
_BATCH_BYTES = 64 * 2**20
#: Scenes of the sharded per-scene arrays decoded at once (bounds memory).
_SCENE_BATCH = 256

Progress = Callable[[int, int], None]


def manifest_entry(data: bytes) -> str:
    """The manifest's value for a file holding ``data``: ``"<size> <crc32c hex>"``."""
    return f"{len(data)} {google_crc32c.value(data):08x}"


def build_manifest(entries: Mapping[str, str]) -> dict[str, Any]:
    """The ``manifest`` attribute of a part from {key within the part: entry}."""
    return {"checksum": CHECKSUM, "files": {k: entries[k] for k in sorted(entries)}}


def read_manifest(part_attrs: Mapping[str, Any]) -> dict[str, tuple[int, str]] | None:
    """A part's manifest as {key within the part: (size, crc32c hex)}, None if the part
    has none (written before manifests); ValueError if it is malformed."""
    manifest = part_attrs.get(MANIFEST_KEY)
    if manifest is None:
        return None
    try:
        if manifest["checksum"] != CHECKSUM:
            raise ValueError(f"checksum {manifest['checksum']!r}, expected {CHECKSUM!r}")
        out = {}
        for key, entry in manifest["files"].items():
            size, crc = entry.split(" ")
            out[str(key)] = (int(size), crc)
        return out
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise ValueError(f"malformed manifest ({type(exc).__name__}: {exc})") from None


# ------------------------------------------------------------------- the report


@dataclass(frozen=True)
class Finding:
    """One problem (or note) of a store: ``key`` is the store key of the file or part
    it concerns ('' for the store as a whole)."""

    key: str
    message: str

    def __str__(self) -> str:
        return f"{self.key}: {self.message}" if self.key else self.message


@dataclass
class VerifyReport:
    """What :func:`verify_store` found. ``problems`` make the store damaged; ``notes``
    (leftover temporary parts, unexpected files, the state of an unfinished store)
    do not."""

    url: str
    finalized: bool = False
    parts: int = 0
    samples: int = 0
    files: int = 0
    nbytes: int = 0
    problems: list[Finding] = field(default_factory=list)
    notes: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether no problem was found."""
        return not self.problems

    def damaged_parts(self) -> list[str]:
        """Names of the parts with a problem."""
        names = set()
        for p in self.problems:
            bits = p.key.split("/")
            if len(bits) >= 2 and bits[0] == PARTS_GROUP and bits[1] != "zarr.json":
                names.add(bits[1])
        return sorted(names)

    def summary(self) -> str:
        """One line: the verdict, what was checked and how."""
        checked = (
            f"{counted(self.parts, 'part')}, {counted(self.samples, 'sample')}, "
            f"{counted(self.files, 'file')} ({self.nbytes / 1e6:.1f} MB) checked"
        )
        how = f"{CHECKSUM} of every file"
        state = "" if self.finalized else "; not finalized"
        if self.ok:
            return f"{self.url}: OK: {checked}; {how}{state}"
        where = self.damaged_parts()
        in_parts = ""
        if where:
            names = ", ".join(where[:5]) + (f" and {len(where) - 5} more" if len(where) > 5 else "")
            in_parts = f" in {'part' if len(where) == 1 else 'parts'} {names}"
        return (
            f"{self.url}: DAMAGED: {counted(len(self.problems), 'problem')}{in_parts}; "
            f"{checked}; {how}{state}"
        )

    def lines(self) -> list[str]:
        """Every problem, then every note (``note: ...``), then :meth:`summary`."""
        out = [str(p) for p in self.problems]
        out += [f"note: {n}" for n in self.notes]
        out.append(self.summary())
        return out

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-able data."""
        return {
            "store": self.url,
            "ok": self.ok,
            "finalized": self.finalized,
            "parts": self.parts,
            "samples": self.samples,
            "files": self.files,
            "bytes": self.nbytes,
            "problems": [{"key": p.key, "message": p.message} for p in self.problems],
            "notes": [{"key": n.key, "message": n.message} for n in self.notes],
        }


# ---------------------------------------------------------------- verification


@dataclass
class _PartPlan:
    """What to check of one committed part: its files (key within the part -> (size,
    crc32c) from the manifest)."""

    info: PartInfo
    prefix: str
    files: dict[str, tuple[int, str]]

    @property
    def nbytes(self) -> int:
        """Bytes of the files to read."""
        return sum(size for size, _ in self.files.values())


def verify_store(url: str, *, progress: Progress | None = None) -> VerifyReport:
    """Check every file of the store at ``url`` (see the module docstring).

    ``progress(done, total)`` is called with bytes checked so far after each file.
    Raises :class:`StoreError` only if ``url`` holds no store at all; everything else
    it finds is in the report.
    """
    loc = Location(url)
    report = VerifyReport(url)
    if not loc.exists("zarr.json"):
        read_root_attrs(loc)  # raises the StoreError that says what is there instead
    try:
        attrs = read_root_attrs(loc)
    except StoreError as exc:
        report.problems.append(Finding("zarr.json", str(exc)))
        return report
    report.finalized = bool(attrs.get("finalized"))
    committed = committed_parts(loc)
    _check_structure(loc, attrs, committed, report)
    shard_samples = int(attrs.get("shard_samples", DEFAULT_SHARD_SAMPLES))
    plans = [_plan_part(loc, info, shard_samples, report) for info in committed]
    total = sum(p.nbytes for p in plans)
    done = 0
    for plan in plans:
        report.parts += 1
        report.samples += plan.info.n_samples
        report.files += len(plan.files)
        done = _check_checksums(loc, plan, attrs, report, progress, done, total)
    report.nbytes = done
    return report


def _check_structure(
    loc: Location, attrs: Mapping[str, Any], committed: list[PartInfo], report: VerifyReport
) -> None:
    """The open check (problems once finalized, notes before), the ``parts`` group's
    metadata, and leftovers under ``parts/`` (notes)."""
    try:
        meta = loc.read_json(f"{PARTS_GROUP}/zarr.json")
        if meta.get("node_type") != "group":
            raise ValueError("not a group")
    except FileNotFoundError:
        report.problems.append(Finding(f"{PARTS_GROUP}/zarr.json", "missing"))
    except (ValueError, AttributeError) as exc:
        report.problems.append(Finding(f"{PARTS_GROUP}/zarr.json", f"unreadable ({exc})"))
    found = report.problems if report.finalized else report.notes
    for m in compare_parts(loc, attrs, committed):
        found.append(Finding(f"{PARTS_GROUP}/{m.part}" if m.part else "zarr.json", m.message))
    try:
        recorded = set(recorded_parts(attrs))
    except StoreError:
        recorded = set()
    for name in stray_entries(loc, committed):
        if name in recorded:
            continue  # reported above
        key = f"{PARTS_GROUP}/{name}"
        if is_temporary(name):
            report.notes.append(Finding(key, "a part being written, or left by a killed writer"))
        else:
            report.notes.append(Finding(key, f"not a committed part: {part_state(loc, name)}"))


def _plan_part(
    loc: Location, info: PartInfo, shard_samples: int, report: VerifyReport
) -> _PartPlan:
    """List part ``info`` (one listing), read its manifest, report missing files, files
    the manifest lacks and unexpected files; the files left to read."""
    prefix = f"{PARTS_GROUP}/{info.name}"
    present = loc.file_sizes(prefix)
    expected = expected_files(info, shard_samples)
    manifest: dict[str, tuple[int, str]] = {}
    try:
        part_attrs = loc.read_json(part_meta_key(info.name)).get("attributes") or {}
        found = read_manifest(part_attrs)
        if found is None:
            raise ValueError("missing (every part of this format has one)")
        manifest = found
    except (OSError, ValueError, AttributeError) as exc:
        report.problems.append(Finding(f"{prefix}/zarr.json", f"its manifest: {exc}"))
    listed = dict(manifest)
    for key in expected:
        if manifest and key not in manifest:
            report.problems.append(Finding(f"{prefix}/{key}", "not in the part's manifest"))
    for key in listed:
        if key not in present:
            report.problems.append(Finding(f"{prefix}/{key}", _missing(key)))
    for key in sorted(set(present) - set(listed) - {"zarr.json", COMPLETE_KEY}):
        report.notes.append(Finding(f"{prefix}/{key}", "unexpected file (rasterkit ignores it)"))
    files = {k: v for k, v in listed.items() if k in present}
    return _PartPlan(info, prefix, files)


def _missing(key: str) -> str:
    """A missing file (``key`` within its part) in words."""
    array, _, rest = key.partition("/")
    what = "metadata" if rest == "zarr.json" else "chunk"
    return f"missing ({what} of array {array})"


def _check_checksums(
    loc: Location,
    plan: _PartPlan,
    attrs: Mapping[str, Any],
    report: VerifyReport,
    progress: Progress | None,
    done: int,
    total: int,
) -> int:
    """Read every file of a part with a manifest; compare sizes and checksums, and
    each array's metadata with the part's counts. Returns bytes checked so far."""
    for key, blob in _read_files(loc, plan.prefix, plan.files):
        where = f"{plan.prefix}/{key}"
        size, crc = plan.files[key]
        if isinstance(blob, BaseException):
            report.problems.append(Finding(where, f"cannot be read: {blob}"))
        elif len(blob) != size:
            report.problems.append(
                Finding(where, f"{len(blob)} bytes, the manifest records {size} (truncated?)")
            )
        elif (got := f"{google_crc32c.value(blob):08x}") != crc:
            report.problems.append(
                Finding(where, f"checksum mismatch: crc32c {got}, the manifest records {crc}")
            )
        elif key.endswith("/zarr.json"):
            _check_array_meta(plan, key, blob, attrs, report)
        done += size
        if progress is not None:
            progress(done, total)
    return done


def _read_files(
    loc: Location, prefix: str, files: Mapping[str, tuple[int, str | None]]
) -> Iterator[tuple[str, bytes | BaseException]]:
    """(key, bytes or the error) of each file, read in batches of about
    :data:`_BATCH_BYTES` (one concurrent ``cat`` each on fsspec)."""
    batch: list[str] = []
    size = 0
    keys = list(files)
    for i, key in enumerate(keys):
        batch.append(key)
        size += files[key][0]
        if size >= _BATCH_BYTES or i == len(keys) - 1:
            yield from zip(batch, loc.read_each([f"{prefix}/{k}" for k in batch]))
            batch, size = [], 0


def _check_array_meta(
    plan: _PartPlan, key: str, blob: bytes, attrs: Mapping[str, Any], report: VerifyReport
) -> None:
    """An array's ``zarr.json`` against the part's counts and, for the raster, the
    root's ``raster_shape``."""
    name = key.split("/", 1)[0]
    if name not in PART_ARRAYS:
        return
    level = PART_ARRAYS[name][0]
    try:
        shape = [int(v) for v in json.loads(blob)["shape"]]
    except (ValueError, KeyError, TypeError) as exc:
        report.problems.append(Finding(f"{plan.prefix}/{key}", f"unreadable ({exc})"))
        return
    n = plan.info.n_samples if level == "sample" else plan.info.n_scenes
    want = [n, *attrs.get("raster_shape", [])] if name == "raster" else None
    if (want is not None and shape != want) or not shape or shape[0] != n:
        report.problems.append(
            Finding(
                f"{plan.prefix}/{key}",
                f"shape {shape}, where the part records {n} {level}s"
                + (f" and the root a raster shape of {attrs.get('raster_shape')}" if want else ""),
            )
        )
