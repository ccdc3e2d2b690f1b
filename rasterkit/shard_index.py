"""The index of a TFRecord shard for random access: its record offsets and its samples.

:func:`index_shards` (one shard: :func:`index_shard`) builds each shard's
:class:`ShardIndex`: the record offsets (one pass over the framing) and every sample's
small fields (one parsing pass with the conversion's code, no rasterizing), cached under
:func:`cache_root`, keyed by the shard's path, size and modification time.

Specification: docs/model.md, "The index".
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import fsspec
import numpy as np

from rasterkit.errors import RasterkitError
from rasterkit.executors import local_executor
from rasterkit.presets import RasterSpec
from rasterkit.rasterize import Rasterizer
from rasterkit.reading import ConvertOptions, read_scene
from rasterkit.samples import sample_arrays, select_agents
from rasterkit.store.format import SCHEMA, SMALL_SAMPLE_FIELDS
from rasterkit.womd.formats import ShardFormat
from rasterkit.womd.tfrecord import is_url, iter_records, record_offsets

__all__ = [
    "CACHE_ENV",
    "INDEX_FORMAT",
    "Fingerprint",
    "ShardIndex",
    "ShardIndexError",
    "cache_root",
    "cached_index",
    "fingerprint",
    "index_shard",
    "index_shards",
]

#: Version of the cached index files; a change makes every cached index stale.
INDEX_FORMAT = 1
#: The environment variable that names the index cache directory ("" or "none": no cache).
CACHE_ENV = "RASTERKIT_CACHE_DIR"
_NO_CACHE = ("", "none", "off")


class ShardIndexError(RasterkitError):
    """Shards that could not be indexed (each named with its record and reason)."""


def cache_root(cache_dir: str | os.PathLike[str] | None = None) -> Path | None:
    """The directory of cached shard indexes: ``cache_dir`` if given, else
    ``$RASTERKIT_CACHE_DIR``, else ``$XDG_CACHE_HOME/rasterkit`` (``~/.cache/rasterkit``),
    each with ``shard-index/`` below it. None (no cache) for ``""`` or ``"none"``."""
    if cache_dir is None:
        cache_dir = os.environ.get(CACHE_ENV)
    if cache_dir is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        cache_dir = os.path.join(base, "rasterkit")
    if str(cache_dir).strip().lower() in _NO_CACHE:
        return None
    return Path(cache_dir).expanduser() / "shard-index"


@dataclass(frozen=True)
class Fingerprint:
    """What identifies one version of a shard: its path or URL, size and modification
    time (for URLs whatever the file system reports: mtime, ETag, generation...)."""

    source: str
    size: int
    mtime: str

    def key(self) -> str:
        """The shard's cache directory name."""
        text = json.dumps(asdict(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:32]


def fingerprint(source: str) -> Fingerprint:
    """The :class:`Fingerprint` of ``source`` now (one ``stat`` or ``info`` call)."""
    if not is_url(source):
        st = os.stat(source)
        return Fingerprint(source, int(st.st_size), str(st.st_mtime_ns))
    fs, path = fsspec.core.url_to_fs(source)
    info = fs.info(path)
    stamp = [
        str(info[k])
        for k in ("mtime", "LastModified", "last_modified", "updated", "ETag", "etag", "generation")
        if info.get(k) is not None
    ]
    return Fingerprint(source, int(info.get("size") or 0), "|".join(stamp))


@dataclass
class ShardIndex:
    """The index of one shard for one set of options (see the module doc).

    ``offsets`` (R + 1,) int64: where each record starts, then the file size.
    ``fields``: every sample's small fields, keyed as in a store part
    (:data:`~rasterkit.store.format.SMALL_SAMPLE_FIELDS`, ``scene_index`` counting the
    shard's scenes that have samples). ``scenario_id`` and ``scene_record`` (the record
    index) per such scene. ``records``: records read (``limit`` applied). ``format``: the
    shard's record format as the parsing pass found it (None if no record parsed).
    """

    source: str
    fingerprint: Fingerprint
    offsets: np.ndarray
    records: int
    fields: dict[str, np.ndarray]
    scenario_id: np.ndarray
    scene_record: np.ndarray
    format: str | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    #: Seconds spent on the framing and parsing passes here (0 where they were cached).
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        """Samples of the shard."""
        return len(self.fields["agent_slot"])

    @property
    def n_scenes(self) -> int:
        """Scenes of the shard that have samples."""
        return len(self.scenario_id)

    def source_info(self) -> dict[str, Any]:
        """The shard's provenance, as a store records it for its source."""
        return {
            "path": self.source,
            "size": self.fingerprint.size,
            "records": self.records,
            "samples": self.n_samples,
            "skipped": dict(self.skipped),
        }


def samples_key(options: ConvertOptions) -> dict[str, Any]:
    """What a shard's samples depend on: the options that pick records and agents, the
    geometry (its rotation source moves the agent frames), the index format and the
    rasterkit version (whose parsing code made them)."""
    try:
        version = metadata.version("rasterkit")
    except metadata.PackageNotFoundError:  # pragma: no cover - not installed
        version = "unknown"
    return {
        "format": INDEX_FORMAT,
        "rasterkit": version,
        "selection": options.selection,
        "limit": options.limit,
        "version": options.version,
        "input_format": options.input_format,
        "skip_bad_records": options.skip_bad_records,
        "scene_limits": options.scene_limits,  # which records pass validate_scene
        "geometry": options.spec.geometry.to_dict(),
    }


# ------------------------------------------------------------------------- the passes


def _parse_pass(source: str, options: ConvertOptions) -> dict[str, Any]:
    """Read and parse every record (``limit`` applied) and select its samples as the
    conversion does, without rasterizing: the fields of :class:`ShardIndex`."""
    rasterizer = Rasterizer(options.spec)
    skipped: Counter = Counter()
    warnings: list[str] = []
    parts: dict[str, list[np.ndarray]] = {k: [] for k in SMALL_SAMPLE_FIELDS}
    scenario_id: list[str] = []
    scene_record: list[int] = []
    records = 0
    shard = ShardFormat(options.input_format, version=options.version, source=source)
    for index, raw in iter_records(source):
        if options.limit is not None and index >= options.limit:
            break
        records += 1
        scene = read_scene(raw, source, index, options, skipped, warnings, shard)
        if scene is None:
            continue
        chosen = select_agents(scene, options.selection)
        skipped.update(chosen.skipped)
        n = len(chosen.agents)
        if not n:
            continue
        frames = rasterizer.frames(scene, chosen.agents)
        arrays = sample_arrays(scene, frames, np.empty((n, 0, 0, 0), np.uint8))
        arrays["scene_index"] = np.full(n, len(scenario_id), np.int32)
        arrays["record_index"] = np.full(n, index, np.int32)
        for k in SMALL_SAMPLE_FIELDS:
            parts[k].append(arrays[k])
        scenario_id.append(scene.scenario_id)
        scene_record.append(index)
    fields = {
        k: np.concatenate(v) if v else np.zeros((0, *_item_shape(k)), SCHEMA[k].dtype)
        for k, v in parts.items()
    }
    return {
        "records": records,
        "fields": fields,
        "scenario_id": np.array(scenario_id, dtype=str) if scenario_id else np.zeros(0, "U1"),
        "scene_record": np.array(scene_record, np.int32),
        "format": shard.format,
        "skipped": dict(sorted(skipped.items())),
        "warnings": warnings,
    }


def _item_shape(name: str) -> tuple[int, ...]:
    """The per-sample shape of a small field (they have no symbolic dimensions)."""
    return tuple(int(s) for s in SCHEMA[name].shape)


def _cache_files(
    source: str, options: ConvertOptions, cache_dir: str | os.PathLike[str] | None
) -> tuple[Fingerprint, Path | None, str, dict[str, Any]]:
    """The shard's fingerprint, its cache directory (None: no cache), the file name of
    its parsing pass for ``options`` and that pass's key."""
    fp = fingerprint(source)
    root = cache_root(cache_dir)
    key = samples_key(options)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return fp, (root / fp.key() if root is not None else None), f"samples-{digest}.npz", key


def cached_index(
    source: str, options: ConvertOptions, cache_dir: str | os.PathLike[str] | None = None
) -> ShardIndex | None:
    """The cached :class:`ShardIndex` of ``source`` for ``options``, or None where the
    cache lacks it (or the shard changed since)."""
    fp, where, name, _ = _cache_files(source, options, cache_dir)
    offsets = _load_array(where, "offsets.npy")
    samples = _load_samples(where, name) if offsets is not None else None
    if offsets is None or samples is None:
        return None
    return _checked(ShardIndex(source=source, fingerprint=fp, offsets=offsets, **samples), options)


def index_shard(
    source: str, options: ConvertOptions, cache_dir: str | os.PathLike[str] | None = None
) -> ShardIndex:
    """The :class:`ShardIndex` of ``source`` for ``options``: from the cache
    (:func:`cache_root`) where it is there and the shard is unchanged, else made by the
    framing and parsing passes (whichever is not cached) and cached.

    Raises :class:`~rasterkit.errors.RecordError` (naming the shard and record) for a
    shard the conversion would fail on: broken framing, or a bad record without
    ``skip_bad_records``.
    """
    fp, where, name, key = _cache_files(source, options, cache_dir)
    seconds = {"framing": 0.0, "parsing": 0.0}
    offsets = _load_array(where, "offsets.npy")
    if offsets is None:
        t0 = time.perf_counter()
        offsets = np.array(record_offsets(source), np.int64)
        seconds["framing"] = time.perf_counter() - t0
        _save(where, "offsets.npy", lambda f: np.save(f, offsets), fp)
    samples = _load_samples(where, name)
    if samples is None:
        t0 = time.perf_counter()
        samples = _parse_pass(source, options)
        seconds["parsing"] = time.perf_counter() - t0
        _save(where, name, lambda f: _write_samples(f, samples, key), fp)
    index = ShardIndex(source=source, fingerprint=fp, offsets=offsets, seconds=seconds, **samples)
    return _checked(index, options)


def _checked(index: ShardIndex, options: ConvertOptions) -> ShardIndex:
    """``index``, after checking that its framing and parsing passes agree."""
    expected = len(index.offsets) - 1
    if options.limit is not None:
        expected = min(expected, options.limit)
    if index.records != expected:
        raise ShardIndexError(
            f"{index.source}: {index.records} records parsed but {expected} framed "
            "(the shard changed while it was indexed?)"
        )
    return index


# ------------------------------------------------------------------------- the cache


def _load_array(where: Path | None, name: str) -> np.ndarray | None:
    if where is None:
        return None
    try:
        return np.load(where / name, allow_pickle=False)
    except (OSError, ValueError):
        return None


def _load_samples(where: Path | None, name: str) -> dict[str, Any] | None:
    """A cached parsing pass (None where there is none or it does not read)."""
    if where is None:
        return None
    try:
        with np.load(where / name, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            fields = {k: data[f"field.{k}"] for k in SMALL_SAMPLE_FIELDS}
            return {
                "records": int(meta["records"]),
                "fields": fields,
                "scenario_id": data["scenario_id"],
                "scene_record": data["scene_record"],
                "format": meta.get("format"),
                "skipped": meta["skipped"],
                "warnings": meta["warnings"],
            }
    except (OSError, ValueError, KeyError):
        return None


def _write_samples(f: Any, samples: Mapping[str, Any], key: Mapping[str, Any]) -> None:
    meta = {k: samples[k] for k in ("records", "format", "skipped", "warnings")}
    arrays = {f"field.{k}": v for k, v in samples["fields"].items()}
    np.savez(
        f,
        meta=np.array(json.dumps({**meta, "key": key})),
        scenario_id=samples["scenario_id"],
        scene_record=samples["scene_record"],
        **arrays,
    )


def _save(where: Path | None, name: str, write: Callable[[Any], None], fp: Fingerprint) -> None:
    """Write one cache file atomically (a temporary file renamed into place); a cache
    that cannot be written is skipped silently (the index is then made again)."""
    if where is None:
        return
    tmp = where / f".tmp-{os.getpid()}-{name}"
    try:
        where.mkdir(parents=True, exist_ok=True)
        source_json = where / "source.json"
        if not source_json.exists():
            source_json.write_text(json.dumps(asdict(fp), indent=1) + "\n")
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, where / name)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()


# --------------------------------------------------------------- many shards at once


@dataclass(frozen=True)
class _IndexTask:
    """One shard to index in a worker process (plain data only)."""

    source: str
    spec: dict
    options: dict
    cache_dir: str | None

    def run(self) -> ShardIndex:
        options = ConvertOptions(spec=RasterSpec.from_dict(self.spec), **self.options)
        return index_shard(self.source, options, self.cache_dir)


def _run_task(task: _IndexTask, report: Callable[[dict], None]) -> ShardIndex:
    return task.run()


def index_shards(
    sources: Sequence[str],
    options: ConvertOptions,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    workers: int = 1,
    on_shard: Callable[[ShardIndex], None] | None = None,
) -> list[ShardIndex]:
    """The :class:`ShardIndex` of every shard, in the order given: the shards whose
    parsing pass is not cached are indexed on up to ``workers`` processes (the
    conversion's local executor). ``on_shard`` is called for each as it is ready.

    Raises :class:`ShardIndexError` listing every shard that could not be indexed
    (after the others are done, so their indexes are cached).
    """
    results: dict[str, ShardIndex] = {}
    for source in sources:
        cached = cached_index(source, options, cache_dir)
        if cached is not None:
            results[source] = cached
            if on_shard is not None:
                on_shard(cached)
    cache = None if cache_dir is None else os.fspath(cache_dir)
    spec, task_options = options.spec.to_dict(), options.store_options()
    tasks = [_IndexTask(s, spec, task_options, cache) for s in sources if s not in results]
    failures: list[str] = []
    executor = local_executor(max(1, min(workers, len(tasks))))
    for task, outcome in executor.run(_run_task, tasks, lambda e: None):
        if isinstance(outcome, BaseException):
            failures.append(
                str(outcome)
                if isinstance(outcome, RasterkitError)
                else f"{task.source}: {type(outcome).__name__}: {outcome}"
            )
            continue
        results[task.source] = outcome
        if on_shard is not None:
            on_shard(outcome)
    if failures:
        raise ShardIndexError(
            f"{len(failures)} of {len(sources)} shards could not be indexed:\n  "
            + "\n  ".join(failures)
        )
    return [results[s] for s in sources]
