"""The rasterkit store: layout, writer and reader of converted rasters (zarr v3).

This module is the one place that knows the on-disk format (documented in
``docs/store-format.md``). A conversion produces one zarr v3 group::

    OUTPUT.zarr/
      zarr.json                 root group; attributes describe the whole store
      parts/
        zarr.json               group
        00017/                  one committed part per input shard (source index)
          zarr.json             group; attributes: complete, n_samples, n_scenes, attrs
          _COMPLETE             commit marker (JSON), written last
          raster/               (N, C, H, W) uint8, sharded, one sample per inner chunk
          future_xy/ ...        other per-sample arrays, one chunk each
          scenario_id/ ...      per-scene arrays
        .tmp-00018-1a2b3c4d/    a part being written (never read)

Writing: :func:`create_store` (the coordinator) makes the root group and returns a
:class:`StoreWriter`; workers call :func:`write_part` (or :class:`PartWriter` to
stream a large part shard by shard) with the store's URL; the coordinator then
calls :meth:`StoreWriter.record_part` and finally :meth:`StoreWriter.finalize`.
Reading: :func:`open_store` returns a :class:`Store`, a random-access sequence of
sample dicts with a fast raster path that decodes the zarr shards directly.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import json
import os
import re
import shutil
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import google_crc32c
import numcodecs
import numcodecs.blosc
import numcodecs.zstd
import numpy as np
import zarr
from zarr.codecs import BloscCodec, ZstdCodec

from rasterkit.errors import StoreError

__all__ = [
    "COMPLETE_KEY",
    "DEFAULT_RASTER_CODEC",
    "DEFAULT_SHARD_SAMPLES",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "RASTER_CODECS",
    "SCHEMA",
    "FieldSpec",
    "PartWriter",
    "Store",
    "StoreWriter",
    "create_store",
    "open_store",
    "part_name",
    "validate_fields",
    "write_part",
]

FORMAT_NAME = "rasterkit.store"
FORMAT_VERSION = 1

PARTS_GROUP = "parts"
COMPLETE_KEY = "_COMPLETE"
TMP_PREFIX = ".tmp-"

#: Agent slots per scene in the per-scene ground-truth arrays (WOMD tf.Example: 128).
N_AGENT_SLOTS = 128
#: Samples per raster shard (one file); see docs/store-format.md for the measurement.
DEFAULT_SHARD_SAMPLES = 256
#: Scenes per inner chunk of the sharded per-scene ground-truth arrays.
SCENE_CHUNK = 16

#: Named raster codecs (the inner-chunk compressor of the sharded raster array).
RASTER_CODECS: dict[str, dict[str, Any]] = {
    "zstd-1": {"name": "zstd", "level": 1},
    "zstd-3": {"name": "zstd", "level": 3},
    "blosc-zstd-bitshuffle": {
        "name": "blosc",
        "cname": "zstd",
        "clevel": 1,
        "shuffle": "bitshuffle",
        "blocksize": 262144,
    },
    "blosc-lz4-bitshuffle": {
        "name": "blosc",
        "cname": "lz4",
        "clevel": 5,
        "shuffle": "bitshuffle",
        "blocksize": 262144,
    },
    "none": {"name": "none"},
}
DEFAULT_RASTER_CODEC = "zstd-3"
_SMALL_ARRAY_CODEC = {"name": "zstd", "level": 3}

_PART_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_MAX_U64 = 2**64 - 1


# --------------------------------------------------------------------------- schema


@dataclass(frozen=True)
class FieldSpec:
    """One array of a part: dtype, per-item shape, level and meaning.

    ``shape`` is the shape of one item (one sample or one scene); entries may be
    the symbols ``"C"``, ``"H"``, ``"W"`` (from the raster spec) or ``"A"`` (agent
    slots). ``dtype`` is a numpy dtype string, or ``"str"`` for text.
    """

    dtype: str
    shape: tuple[int | str, ...]
    level: str  # "sample" or "scene"
    description: str

    def item_shape(self, dims: Mapping[str, int]) -> tuple[int, ...]:
        """The per-item shape with the symbols resolved from ``dims``."""
        return tuple(dims[s] if isinstance(s, str) else int(s) for s in self.shape)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form stored in the root attributes."""
        return {
            "dtype": self.dtype,
            "shape": list(self.shape),
            "level": self.level,
            "description": self.description,
        }


#: The declared content of every part. Writers must give exactly these fields with
#: exactly these dtypes and shapes (no casting); readers return them unchanged.
SCHEMA: dict[str, FieldSpec] = {
    # per sample (N)
    "raster": FieldSpec(
        "uint8",
        ("C", "H", "W"),
        "sample",
        "agent-centric raster, channels first (map channels background 255, masks 0/255)",
    ),
    "future_xy": FieldSpec(
        "float32", (80, 2), "sample", "future positions t=0.1..8.0 s, agent frame, metres"
    ),
    "future_valid": FieldSpec("bool", (80,), "sample", "validity of future_xy"),
    "history_xy": FieldSpec(
        "float32", (11, 2), "sample", "past and current positions t=-1.0..0 s, agent frame, metres"
    ),
    "history_valid": FieldSpec("bool", (11,), "sample", "validity of history_xy"),
    "current_xy": FieldSpec(
        "float32", (2,), "sample", "current position c in world metres (world = R(yaw) local + c)"
    ),
    "yaw": FieldSpec("float32", (), "sample", "current heading (rad, world frame)"),
    "velocity": FieldSpec("float32", (2,), "sample", "current velocity (m/s, world frame)"),
    "length": FieldSpec("float32", (), "sample", "current box length (m)"),
    "width": FieldSpec("float32", (), "sample", "current box width (m)"),
    "object_id": FieldSpec("int64", (), "sample", "WOMD state/id of the agent"),
    "agent_type": FieldSpec(
        "int8", (), "sample", "WOMD type: 0 unset, 1 vehicle, 2 pedestrian, 3 cyclist, 4 other"
    ),
    "scene_index": FieldSpec("int32", (), "sample", "index into this part's per-scene arrays"),
    "record_index": FieldSpec("int32", (), "sample", "record position in the source shard"),
    "agent_slot": FieldSpec("int16", (), "sample", "agent slot (0..A-1) in the scene"),
    # per scene (S)
    "scenario_id": FieldSpec("str", (), "scene", "WOMD scenario/id"),
    "gt_trajectory": FieldSpec(
        "float32",
        ("A", 91, 7),
        "scene",
        "all agents, all 91 steps: x, y, length, width, heading, velocity_x, velocity_y",
    ),
    "gt_valid": FieldSpec("bool", ("A", 91), "scene", "validity of gt_trajectory"),
    "gt_object_id": FieldSpec("int64", ("A",), "scene", "state/id per agent slot"),
    "gt_object_type": FieldSpec("int8", ("A",), "scene", "state/type per agent slot"),
}

SAMPLE_FIELDS: tuple[str, ...] = tuple(k for k, f in SCHEMA.items() if f.level == "sample")
SCENE_FIELDS: tuple[str, ...] = tuple(k for k, f in SCHEMA.items() if f.level == "scene")
_SMALL_SAMPLE_FIELDS: tuple[str, ...] = tuple(k for k in SAMPLE_FIELDS if k != "raster")
# How store[i] returns each small field: integer scalars as int, the rest as numpy.
_FIELD_KINDS: tuple[tuple[str, str], ...] = tuple(
    (k, "int" if not SCHEMA[k].shape and np.dtype(SCHEMA[k].dtype).kind in "iu" else "np")
    for k in _SMALL_SAMPLE_FIELDS
)
_SHARDED_SCENE_FIELDS = ("gt_trajectory", "gt_valid")
_SMALL_SCENE_FIELDS: tuple[str, ...] = tuple(
    k for k in SCENE_FIELDS if k not in _SHARDED_SCENE_FIELDS
)


def part_name(source_index: int, width: int = 5) -> str:
    """The part name of input shard number ``source_index`` (zero padded, e.g. ``00017``)."""
    if source_index < 0:
        raise ValueError(f"source index must be >= 0, got {source_index}")
    return f"{source_index:0{width}d}"


def validate_fields(
    data: Mapping[str, Any], level: str, dims: Mapping[str, int]
) -> tuple[dict[str, np.ndarray], int]:
    """Check ``data`` against :data:`SCHEMA` at ``level`` ("sample" or "scene").

    Returns the arrays (strings normalised to a numpy ``str`` array, nothing else
    copied or cast) and the common leading length. Raises :class:`StoreError`
    naming the field on a missing or unknown field, a wrong dtype, a wrong per-item
    shape or inconsistent lengths.
    """
    names = [k for k, f in SCHEMA.items() if f.level == level]
    missing = [k for k in names if k not in data]
    unknown = [k for k in data if k not in names]
    if missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing)}")
        if unknown:
            parts.append(f"unknown {', '.join(map(str, unknown))}")
        raise StoreError(f"{level} fields do not match the store schema: {'; '.join(parts)}")
    out: dict[str, np.ndarray] = {}
    length: int | None = None
    for name in names:
        spec = SCHEMA[name]
        value = data[name]
        if spec.dtype == "str":
            arr = _as_str_array(name, value)
        else:
            if not isinstance(value, np.ndarray):
                raise StoreError(
                    f"field {name!r}: expected a numpy array of {spec.dtype}, "
                    f"got {type(value).__name__}"
                )
            arr = value
            if arr.dtype != np.dtype(spec.dtype):
                raise StoreError(
                    f"field {name!r}: dtype {arr.dtype} where the schema says {spec.dtype} "
                    "(no implicit casting)"
                )
        want = spec.item_shape(dims)
        if arr.ndim != 1 + len(want) or tuple(arr.shape[1:]) != want:
            raise StoreError(
                f"field {name!r}: shape {tuple(arr.shape)} where the schema says "
                f"(n, {', '.join(map(str, want))})".replace(", )", ")")
            )
        if length is None:
            length = int(arr.shape[0])
        elif arr.shape[0] != length:
            raise StoreError(
                f"{level} fields have different lengths: {name!r} has {arr.shape[0]}, "
                f"{names[0]!r} has {length}"
            )
        out[name] = arr
    return out, int(length or 0)


def _as_str_array(name: str, value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        if value.size == 0 and value.ndim == 1:
            return np.zeros((0,), dtype="U1")
        if value.dtype.kind == "U":
            return value
        if value.dtype.kind in "OT":
            items = value.tolist()
        else:
            raise StoreError(f"field {name!r}: expected strings, got dtype {value.dtype}")
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        raise StoreError(f"field {name!r}: expected an array of str, got {type(value).__name__}")
    if not all(isinstance(s, str) for s in items):
        raise StoreError(f"field {name!r}: every item must be a str")
    return np.array(items, dtype=str) if items else np.zeros((0,), dtype="U1")


# ------------------------------------------------------------------------- location

#: Local paths are committed by renaming a temporary directory. Tests switch this
#: off to exercise the marker-only protocol used on object stores.
_RENAME_LOCAL = True


def _rasterkit_version() -> str:
    try:
        from importlib.metadata import version

        return version("rasterkit")
    except Exception:
        return "0.1.0+source"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class _Location:
    """Where a store lives: a local directory or an fsspec URL, with the file operations
    the writer and reader need. Holds no open handles until used; picklable."""

    def __init__(self, url: str | os.PathLike[str]):
        text = os.fspath(url)
        protocol = text.split("://", 1)[0] if "://" in text else "file"
        self.url = text
        self.local = protocol in ("file", "local")
        if self.local:
            path = text.split("://", 1)[1] if "://" in text else text
            self.root = os.path.abspath(os.path.expanduser(path))
        else:
            self.root = ""
        self.can_rename = self.local and _RENAME_LOCAL
        self._fs: Any = None
        if not self.local:
            self.root = self._fs_and_path()[1]

    def _fs_and_path(self) -> tuple[Any, str]:
        import fsspec

        fs, path = fsspec.core.url_to_fs(self.url)
        self._fs = fs
        return fs, path.rstrip("/")

    @property
    def fs(self) -> Any:
        """The fsspec filesystem (remote stores only)."""
        if self._fs is None:
            self._fs_and_path()
        return self._fs

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_fs"] = None
        return state

    def path(self, key: str) -> str:
        """The full path of ``key`` (a '/'-separated key relative to the store root)."""
        return f"{self.root}/{key}" if key else self.root

    def zarr_store(self, read_only: bool = False) -> Any:
        """A zarr store object rooted at the store."""
        if self.local:
            return zarr.storage.LocalStore(self.root, read_only=read_only)
        return zarr.storage.FsspecStore.from_url(self.url, read_only=read_only)

    def exists(self, key: str) -> bool:
        if self.local:
            return os.path.exists(self.path(key))
        return bool(self.fs.exists(self.path(key)))

    def read(self, key: str) -> bytes:
        if self.local:
            with open(self.path(key), "rb") as f:
                return f.read()
        return bytes(self.fs.cat_file(self.path(key)))

    def read_json(self, key: str) -> Any:
        return json.loads(self.read(key))

    def write_many(self, files: Mapping[str, bytes]) -> None:
        """Write several keys; one batched call on remote file systems."""
        if self.local:
            for key, data in files.items():
                self.write(key, data)
        elif files:
            self.fs.pipe({self.path(k): v for k, v in files.items()})

    def write(self, key: str, data: bytes) -> None:
        """Write ``data`` at ``key``; atomic on local paths (tmp file + rename)."""
        if self.local:
            path = self.path(key)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tmp = f"{path}.{uuid.uuid4().hex[:8]}.partial"
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        else:
            self.fs.pipe_file(self.path(key), data)

    def listdir(self, key: str) -> list[str]:
        """Names (not paths) directly under ``key``; empty if it does not exist."""
        if self.local:
            try:
                return sorted(os.listdir(self.path(key)))
            except FileNotFoundError:
                return []
        base = self.path(key).rstrip("/")
        try:
            entries = self.fs.ls(base, detail=False)
        except FileNotFoundError:
            return []
        names = set()
        for entry in entries:
            path = str(entry).rstrip("/")
            if path.lstrip("/") == base.lstrip("/"):
                continue
            names.add(path.rsplit("/", 1)[-1])
        return sorted(n for n in names if n)

    def remove(self, key: str) -> None:
        """Remove ``key`` and everything under it; no error if absent."""
        if self.local:
            path = self.path(key)
            if os.path.isdir(path):
                shutil.rmtree(path, ignore_errors=True)
            elif os.path.exists(path):
                os.remove(path)
            return
        path = self.path(key)
        if self.fs.exists(path):
            self.fs.rm(path, recursive=True)

    def rename(self, src: str, dst: str) -> None:
        os.replace(self.path(src), self.path(dst))

    def du(self, key: str = "") -> int:
        """Bytes stored under ``key``."""
        if self.local:
            total = 0
            for dirpath, _dirs, files in os.walk(self.path(key)):
                for name in files:
                    with contextlib.suppress(FileNotFoundError):
                        total += os.stat(os.path.join(dirpath, name)).st_size
            return total
        return int(self.fs.du(self.path(key), total=True))

    def count_files(self, key: str = "") -> int:
        """Number of files (objects) under ``key``."""
        if self.local:
            return sum(len(files) for _d, _s, files in os.walk(self.path(key)))
        return len(self.fs.find(self.path(key)))


# -------------------------------------------------------------- root attrs / parts


def _read_root_attrs(loc: _Location) -> dict[str, Any]:
    """The root group's attributes, checked to be a rasterkit store of a known version."""
    try:
        meta = loc.read_json("zarr.json")
    except FileNotFoundError:
        raise StoreError(f"{loc.url}: not a rasterkit store (no zarr.json)") from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"{loc.url}: unreadable root metadata: {exc}") from exc
    if meta.get("zarr_format") != 3 or meta.get("node_type") != "group":
        raise StoreError(f"{loc.url}: not a zarr v3 group")
    attrs = meta.get("attributes") or {}
    if attrs.get("format") != FORMAT_NAME:
        raise StoreError(
            f"{loc.url}: not a rasterkit store (format attribute {attrs.get('format')!r})"
        )
    version = attrs.get("format_version")
    if version != FORMAT_VERSION:
        raise StoreError(
            f"{loc.url}: store format version {version!r}; this rasterkit reads "
            f"version {FORMAT_VERSION}"
        )
    return attrs


def _write_root_attrs(loc: _Location, attrs: Mapping[str, Any]) -> None:
    """Replace the root group's attributes (only the coordinator calls this)."""
    root = zarr.open_group(loc.zarr_store(), mode="r+", path="")
    root.attrs.put(_jsonable(attrs, "root attributes"))


def _jsonable(value: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"{what} must be JSON-serialisable: {exc}") from exc


@dataclass(frozen=True)
class _PartInfo:
    name: str
    n_samples: int
    n_scenes: int


def _committed_parts(loc: _Location) -> list[_PartInfo]:
    """Committed parts (a name not starting with '.' and a commit marker), by name."""
    names = [n for n in loc.listdir(PARTS_GROUP) if not n.startswith(".") and n != "zarr.json"]
    infos: list[_PartInfo] = []
    if loc.local:
        for name in names:
            try:
                marker = json.loads(loc.read(f"{PARTS_GROUP}/{name}/{COMPLETE_KEY}"))
            except (FileNotFoundError, NotADirectoryError, ValueError):
                continue
            infos.append(_PartInfo(name, int(marker["n_samples"]), int(marker["n_scenes"])))
    elif names:
        paths = [loc.path(f"{PARTS_GROUP}/{n}/{COMPLETE_KEY}") for n in names]
        blobs = loc.fs.cat(paths, on_error="omit")
        for path, blob in blobs.items():
            name = str(path).rstrip("/").split("/")[-2]
            if name not in names or isinstance(blob, BaseException):
                continue
            try:
                marker = json.loads(blob)
            except ValueError:
                continue
            infos.append(_PartInfo(name, int(marker["n_samples"]), int(marker["n_scenes"])))
    return sorted(infos, key=lambda p: p.name)


def _stale_parts(loc: _Location) -> list[str]:
    """Keys under parts/ that are not committed parts: tmp parts and marker-less parts."""
    committed = {p.name for p in _committed_parts(loc)}
    return [
        f"{PARTS_GROUP}/{n}"
        for n in loc.listdir(PARTS_GROUP)
        if n != "zarr.json" and n not in committed and not n.endswith(".partial")
    ]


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


def _resolve_codec(codec: str | Mapping[str, Any]) -> dict[str, Any]:
    if isinstance(codec, str):
        if codec not in RASTER_CODECS:
            raise StoreError(f"unknown raster codec {codec!r} (known: {', '.join(RASTER_CODECS)})")
        out = dict(RASTER_CODECS[codec])
        out["preset"] = codec
        return out
    out = dict(codec)
    if out.get("name") not in ("zstd", "blosc", "none"):
        raise StoreError(f"raster codec must be zstd, blosc or none, got {out.get('name')!r}")
    return out


def _zarr_compressors(codec: Mapping[str, Any]) -> list[Any] | None:
    name = codec["name"]
    if name == "none":
        return None
    if name == "zstd":
        return [ZstdCodec(level=int(codec.get("level", 1)), checksum=False)]
    return [
        BloscCodec(
            cname=codec.get("cname", "zstd"),
            clevel=int(codec.get("clevel", 5)),
            shuffle=codec.get("shuffle", "bitshuffle"),
            typesize=1,
            blocksize=int(codec.get("blocksize", 0)),
        )
    ]


def _chunk_encoder(codec: Mapping[str, Any]) -> Callable[[np.ndarray], bytes]:
    """bytes of one inner chunk, as zarr's sharding codec encodes it with ``codec``."""
    name = codec["name"]
    if name == "none":
        return lambda a: a.tobytes()
    if name == "zstd":
        zstd = numcodecs.zstd.Zstd(level=int(codec.get("level", 1)), checksum=False)
        return lambda a: bytes(zstd.encode(a))
    if name == "blosc":
        blosc = numcodecs.blosc.Blosc(
            cname=codec.get("cname", "zstd"),
            clevel=int(codec.get("clevel", 5)),
            shuffle={"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}[
                codec.get("shuffle", "bitshuffle")
            ],
            blocksize=int(codec.get("blocksize", 0)),
        )
        return lambda a: bytes(blosc.encode(a))
    raise StoreError(f"unknown raster codec {name!r}")


# --------------------------------------------------------------------------- writer


class StoreWriter:
    """The coordinator's handle on a store being written (see :func:`create_store`).

    It owns the root attributes; workers write parts with :func:`write_part` and the
    coordinator records them here. Holds no open files.
    """

    def __init__(self, loc: _Location, attrs: dict[str, Any]):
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
        return {p.name for p in _committed_parts(self._loc)}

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
        try:
            marker = self._loc.read_json(f"{PARTS_GROUP}/{part_name}/{COMPLETE_KEY}")
        except (FileNotFoundError, NotADirectoryError):
            raise StoreError(f"{self.url}: part {part_name!r} is not committed") from None
        entry = {
            "name": part_name,
            "samples": int(marker["n_samples"]),
            "scenes": int(marker["n_scenes"]),
        }
        parts = [p for p in self._attrs.get("parts", []) if p["name"] != part_name]
        parts.append(entry)
        self._attrs["parts"] = sorted(parts, key=lambda p: p["name"])
        if source_info is not None:
            info = _jsonable(dict(source_info), "source_info")
            info["part"] = part_name
            sources = [s for s in self._attrs.get("sources", []) if s.get("part") != part_name]
            sources.append(info)
            self._attrs["sources"] = sorted(sources, key=lambda s: s["part"])
        self._attrs["modified"] = _now()
        _write_root_attrs(self._loc, self._attrs)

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
        self._attrs["finalized"] = _now()
        _write_root_attrs(self._loc, self._attrs)
        return dict(totals)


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
) -> StoreWriter:
    """Create (or resume) a store and return the coordinator's :class:`StoreWriter`.

    An existing store is left alone unless ``overwrite`` (delete and recreate; only
    a rasterkit store or an empty directory is deleted) or ``resume`` (keep its
    committed parts, remove stale temporary and uncommitted parts, record committed
    parts the root attributes missed). Resuming checks that the stored raster spec,
    channel names, raster codec and shard size equal the new ones and raises
    :class:`StoreError` otherwise. ``raster_shape`` (C, H, W) defaults to the number
    of channel names and the spec's ``geometry.image_size`` (width, height).
    """
    if overwrite and resume:
        raise StoreError("pass overwrite=True or resume=True, not both")
    loc = _Location(path_or_url)
    spec = _jsonable(dict(raster_spec), "raster_spec")
    names = [str(c) for c in channel_names]
    spec_names = spec.get("channel_names")
    if spec_names is not None and list(spec_names) != names:
        raise StoreError(
            f"channel_names ({len(names)}) differ from the raster spec's channel_names "
            f"({len(spec_names)})"
        )
    shape = _raster_dims(spec, names, raster_shape)
    codec = _resolve_codec(raster_codec)
    if shard_samples < 1:
        raise StoreError(f"shard_samples must be >= 1, got {shard_samples}")
    exists = loc.exists("zarr.json")

    if exists and resume:
        attrs = _read_root_attrs(loc)
        _check_resume(loc, attrs, spec, names, shape, codec, int(shard_samples))
        for key in _stale_parts(loc):
            loc.remove(key)
        _reconcile_parts(loc, attrs)
        attrs["modified"] = _now()
        attrs.pop("finalized", None)
        _write_root_attrs(loc, attrs)
        return StoreWriter(loc, attrs)

    if exists and not overwrite:
        raise StoreError(
            f"{loc.url} already exists; pass overwrite=True to replace it or resume=True "
            "to continue it"
        )
    if overwrite:
        _remove_existing(loc)
    elif loc.local and os.path.isdir(loc.root) and os.listdir(loc.root):
        raise StoreError(f"{loc.url} is a non-empty directory that is not a rasterkit store")

    attrs = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "rasterkit_version": _rasterkit_version(),
        "zarr_version": zarr.__version__,
        "created": _now(),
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
    zstore = loc.zarr_store()
    root = zarr.open_group(zstore, mode="w", attributes=attrs)
    root.create_group(PARTS_GROUP)
    return StoreWriter(loc, attrs)


def _remove_existing(loc: _Location) -> None:
    if loc.exists("zarr.json"):
        try:
            _read_root_attrs(loc)
        except StoreError as exc:
            if "format version" not in str(exc):
                raise StoreError(
                    f"refusing to overwrite {loc.url}: it is not a rasterkit store ({exc})"
                ) from None
        loc.remove("")
    elif loc.local and os.path.isdir(loc.root) and os.listdir(loc.root):
        raise StoreError(f"refusing to overwrite {loc.url}: non-empty and not a rasterkit store")


def _check_resume(
    loc: _Location,
    attrs: Mapping[str, Any],
    spec: Mapping[str, Any],
    names: list[str],
    shape: list[int],
    codec: Mapping[str, Any],
    shard_samples: int,
) -> None:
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


def _reconcile_parts(loc: _Location, attrs: dict[str, Any]) -> None:
    """Make the root ``parts`` list equal the committed parts on storage."""
    committed = _committed_parts(loc)
    names = {p.name for p in committed}
    known = {p["name"] for p in attrs.get("parts", [])}
    attrs["parts"] = [
        {"name": p.name, "samples": p.n_samples, "scenes": p.n_scenes} for p in committed
    ]
    attrs["sources"] = [s for s in attrs.get("sources", []) if s.get("part") in names]
    have_source = {s.get("part") for s in attrs["sources"]}
    for p in committed:
        if p.name in known and p.name in have_source:
            continue
        try:
            meta = loc.read_json(f"{PARTS_GROUP}/{p.name}/zarr.json")
        except (FileNotFoundError, ValueError):
            continue
        part_attrs = (meta.get("attributes") or {}).get("attrs") or {}
        source = part_attrs.get("source_info", part_attrs.get("source"))
        if isinstance(source, str):
            source = {"path": source}
        if isinstance(source, Mapping) and p.name not in have_source:
            attrs["sources"].append({**source, "part": p.name})
    attrs["sources"].sort(key=lambda s: s["part"])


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
        if not isinstance(part_name, str) or not _PART_NAME_RE.match(part_name):
            raise StoreError(
                f"bad part name {part_name!r}: use letters, digits, '_', '-', '.' "
                "(not starting with '.')"
            )
        self._loc = _Location(url)
        root = _read_root_attrs(self._loc)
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
        self._group: Any = None
        self._encoder = _chunk_encoder(self._codec)
        self._chunks: list[bytes] = []
        self._n_shards = 0
        self._small: dict[str, list[np.ndarray]] = {k: [] for k in _SMALL_SAMPLE_FIELDS}
        self._scenes: dict[str, list[np.ndarray]] = {k: [] for k in SCENE_FIELDS}
        self.n_samples = 0
        self.n_scenes = 0
        self._done = False

    def __enter__(self) -> PartWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._done:
            self.commit()

    def _ensure_group(self) -> None:
        if self._group is not None:
            return
        loc = self._loc
        committed = loc.exists(f"{self._final_key}/{COMPLETE_KEY}")
        if committed and not self._overwrite:
            raise StoreError(f"{loc.url}: part {self.name!r} is already committed")
        if not loc.can_rename:
            # In place: hide the old part first (marker), then clear it.
            loc.remove(f"{self._final_key}/{COMPLETE_KEY}")
            loc.remove(self._final_key)
        self._zstore = loc.zarr_store()
        self._group = zarr.create_group(
            store=self._zstore,
            path=self._key,
            attributes={"complete": False, "part": self.name},
            overwrite=True,
        )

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
        si = arrays["scene_index"]
        total_scenes = self.n_scenes + s
        if n and (int(si.min()) < 0 or int(si.max()) >= total_scenes):
            raise StoreError(
                f"scene_index out of range: values {int(si.min())}..{int(si.max())} with "
                f"{total_scenes} scenes in part {self.name!r}"
            )
        for k in _SMALL_SAMPLE_FIELDS:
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
        codec writes for the same array (``tests/test_store.py`` checks it).
        """
        self._ensure_group()
        encode = self._encoder
        for sample in raster:
            self._chunks.append(encode(np.ascontiguousarray(sample)))
            if len(self._chunks) == self._shard:
                self._flush_shard()

    def _flush_shard(self) -> None:
        if not self._chunks:
            return
        index = np.full((self._shard, 2), _MAX_U64, dtype="<u8")
        sizes = np.fromiter((len(c) for c in self._chunks), dtype=np.uint64)
        index[: len(sizes), 0] = np.concatenate(([0], np.cumsum(sizes)[:-1]))
        index[: len(sizes), 1] = sizes
        blob = index.tobytes()
        crc = google_crc32c.value(blob).to_bytes(4, "little")
        key = f"{self._key}/raster/c/{self._n_shards}/0/0/0"
        self._loc.write(key, b"".join([*self._chunks, blob, crc]))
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
            self._ensure_group()
            self._flush_shard()
            marker = {"n_samples": self.n_samples, "n_scenes": self.n_scenes, "written": _now()}
            files = self._metadata_and_small_arrays(marker["written"])
            self._loc.write_many({f"{self._key}/{k}": v for k, v in files.items()})
            self._loc.write(f"{self._key}/{COMPLETE_KEY}", json.dumps(marker).encode())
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
            "shards": -(-self.n_samples // self._shard),
            "bytes": self._loc.du(self._final_key),
            "files": self._loc.count_files(self._final_key),
        }

    def _metadata_and_small_arrays(self, written: str) -> dict[str, bytes]:
        """Every file of the part but the raster shards and the commit marker, by key.

        zarr builds them in memory (the part group with its final attributes, the
        raster array's metadata, every small array); they are then written in one
        batch, which costs a fraction of zarr's one round trip per file.
        """
        files: dict[str, Any] = {}
        group = zarr.create_group(
            store=zarr.storage.MemoryStore(files),
            attributes={
                "complete": True,
                "part": self.name,
                "n_samples": self.n_samples,
                "n_scenes": self.n_scenes,
                "written": written,
                "rasterkit_version": _rasterkit_version(),
                "attrs": self._attrs,
            },
        )
        c, h, w = self._dims["C"], self._dims["H"], self._dims["W"]
        group.create_array(  # metadata only: the shards are written already
            "raster",
            shape=(self.n_samples, c, h, w),
            dtype="uint8",
            chunks=(1, c, h, w),
            shards=(self._shard, c, h, w),
            compressors=_zarr_compressors(self._codec),
            fill_value=0,
            config={"write_empty_chunks": True},
            dimension_names=("sample", "channel", "y", "x"),
        )
        small_codec = _zarr_compressors(_SMALL_ARRAY_CODEC)
        for k in (*_SMALL_SAMPLE_FIELDS, *SCENE_FIELDS):
            spec = SCHEMA[k]
            parts = self._small[k] if k in self._small else self._scenes[k]
            data = _concat(parts, spec.item_shape(self._dims), spec.dtype)
            if k in _SHARDED_SCENE_FIELDS:
                n_shard = max(SCENE_CHUNK, -(-data.shape[0] // SCENE_CHUNK) * SCENE_CHUNK)
                chunking = {
                    "chunks": (SCENE_CHUNK, *data.shape[1:]),
                    "shards": (n_shard, *data.shape[1:]),
                }
            else:
                chunking = {"chunks": (max(1, data.shape[0]), *data.shape[1:])}
            arr = group.create_array(
                k,
                shape=data.shape,
                dtype=str if spec.dtype == "str" else data.dtype,
                compressors=small_codec,
                config={"write_empty_chunks": True},
                **chunking,
            )
            if data.shape[0]:
                arr[:] = data
        return {k: v.to_bytes() for k, v in files.items()}

    def _rename_into_place(self) -> None:
        loc = self._loc
        try:
            loc.rename(self._key, self._final_key)
            return
        except OSError:
            if not loc.exists(self._final_key):
                raise
        # The destination exists (committed earlier, or a leftover directory).
        if loc.exists(f"{self._final_key}/{COMPLETE_KEY}") and not self._overwrite:
            raise StoreError(f"{loc.url}: part {self.name!r} is already committed")
        old = f"{PARTS_GROUP}/{TMP_PREFIX}old-{self.name}-{uuid.uuid4().hex[:8]}"
        loc.rename(self._final_key, old)
        loc.rename(self._key, self._final_key)
        loc.remove(old)

    def abort(self) -> None:
        """Remove whatever this writer wrote; the part stays invisible."""
        self._done = True
        self._chunks = []
        if self._group is not None:
            with contextlib.suppress(OSError):
                self._loc.remove(self._key)


def _concat(chunks: list[np.ndarray], item_shape: tuple[int, ...], dtype: str) -> np.ndarray:
    if chunks:
        return np.concatenate(chunks) if len(chunks) > 1 else chunks[0]
    return np.zeros((0, *item_shape), dtype="U1" if dtype == "str" else dtype)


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
    arrays, n = validate_fields(samples, "sample", writer._dims)
    scene_arrays, s = validate_fields(scenes, "scene", writer._dims)
    si = arrays["scene_index"]
    if n and (int(si.min()) < 0 or int(si.max()) >= s):
        raise StoreError(
            f"scene_index out of range: values {int(si.min())}..{int(si.max())} with {s} scenes"
        )
    try:
        writer.append(arrays, scene_arrays)
        return writer.commit()
    except BaseException:
        writer.abort()
        raise


# --------------------------------------------------------------------------- reader


class _Unsupported(Exception):
    """A raster array whose codecs the fast path does not decode."""


def _make_decoder(
    codecs: list[Mapping[str, Any]],
) -> tuple[Callable[[bytes, np.ndarray], Any], bool]:
    """(decode(src, out), has_crc32c) for a sharding codec's inner codec list."""
    if not codecs or codecs[0].get("name") != "bytes":
        raise _Unsupported("inner codecs do not start with bytes")
    rest = list(codecs[1:])
    crc = False
    if rest and rest[-1].get("name") == "crc32c":
        crc = True
        rest = rest[:-1]
    if not rest:

        def copy_into(src: bytes, out: np.ndarray) -> None:
            out.reshape(-1)[:] = np.frombuffer(src, dtype=np.uint8)

        return copy_into, crc
    if len(rest) > 1:
        raise _Unsupported("more than one bytes-to-bytes codec")
    name = rest[0].get("name")
    if name == "zstd":
        return numcodecs.zstd.decompress, crc
    if name == "blosc":
        return numcodecs.blosc.decompress, crc
    if name == "gzip":
        gz = numcodecs.GZip()
        return (lambda src, out: gz.decode(src, out=out)), crc
    raise _Unsupported(f"codec {name!r}")


class _ShardedRaster:
    """Direct reader of one part's raster array: parses the zarr v3 sharding
    metadata, reads shard indices and decodes inner chunks with numcodecs."""

    def __init__(self, meta: Mapping[str, Any], prefix: str):
        if meta.get("data_type") != "uint8" or len(meta.get("shape", ())) != 4:
            raise _Unsupported("not a 4-d uint8 array")
        codecs = meta.get("codecs") or []
        if len(codecs) != 1 or codecs[0].get("name") != "sharding_indexed":
            raise _Unsupported("not a sharded array")
        cfg = codecs[0].get("configuration") or {}
        shape = [int(v) for v in meta["shape"]]
        grid = meta.get("chunk_grid") or {}
        if grid.get("name") != "regular":
            raise _Unsupported("irregular chunk grid")
        shard_shape = [int(v) for v in grid["configuration"]["chunk_shape"]]
        inner = [int(v) for v in cfg.get("chunk_shape", ())]
        if inner != [1, *shape[1:]] or shard_shape[1:] != shape[1:]:
            raise _Unsupported("inner chunk is not one whole sample")
        index_codecs = [c.get("name") for c in cfg.get("index_codecs", [])]
        if index_codecs not in (["bytes"], ["bytes", "crc32c"]):
            raise _Unsupported(f"index codecs {index_codecs}")
        endian = ((cfg["index_codecs"][0].get("configuration") or {}).get("endian")) or "little"
        self.index_dtype = np.dtype("<u8" if endian == "little" else ">u8")
        self.index_crc = index_codecs[-1] == "crc32c"
        self.index_at_end = cfg.get("index_location", "end") == "end"
        self.per_shard = shard_shape[0]
        self.index_size = 16 * self.per_shard + (4 if self.index_crc else 0)
        self.decode, self.chunk_crc = _make_decoder(list(cfg.get("codecs", [])))
        self.n = shape[0]
        self.item_shape = tuple(shape[1:])
        self.fill_value = int(meta.get("fill_value") or 0)
        enc = meta.get("chunk_key_encoding") or {"name": "default"}
        sep = (enc.get("configuration") or {}).get("separator")
        zeros = [0] * (len(shape) - 1)
        if enc.get("name") == "default":
            sep = sep or "/"
            self._key = lambda s: prefix + "/c" + sep + sep.join(map(str, [s, *zeros]))
        elif enc.get("name") == "v2":
            sep = sep or "."
            self._key = lambda s: prefix + "/" + sep.join(map(str, [s, *zeros]))
        else:
            raise _Unsupported(f"chunk key encoding {enc.get('name')!r}")

    def shard_key(self, shard: int) -> str:
        return self._key(shard)

    def parse_index(self, blob: bytes) -> np.ndarray:
        if len(blob) != self.index_size:
            raise StoreError(f"shard index of {len(blob)} bytes, expected {self.index_size}")
        body = blob[: 16 * self.per_shard]
        if self.index_crc:
            stored = int.from_bytes(blob[-4:], "little")
            if google_crc32c.value(body) != stored:
                raise StoreError("shard index checksum mismatch (corrupt shard)")
        return np.frombuffer(body, dtype=self.index_dtype).reshape(self.per_shard, 2).astype("<u8")

    def decode_into(self, blob: bytes, out: np.ndarray) -> None:
        if self.chunk_crc:
            if google_crc32c.value(blob[:-4]) != int.from_bytes(blob[-4:], "little"):
                raise StoreError("raster chunk checksum mismatch (corrupt shard)")
            blob = blob[:-4]
        self.decode(blob, out)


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

    def __init__(self, path_or_url: str | os.PathLike[str], *, fast: bool = True):
        self._loc = _Location(path_or_url)
        self._attrs = _read_root_attrs(self._loc)
        self._init(_committed_parts(self._loc), fast)

    def _init(self, parts: list[_PartInfo], fast: bool) -> None:
        self._parts = parts
        self._fast = fast
        self._part_index = {p.name: k for k, p in enumerate(parts)}
        sizes = np.array([p.n_samples for p in parts], dtype=np.int64)
        scene_sizes = np.array([p.n_scenes for p in parts], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._scene_starts = np.concatenate([[0], np.cumsum(scene_sizes)]).astype(np.int64)
        self._len = int(self._starts[-1])
        self._shape = self.raster_shape
        self._reset_handles()

    def _reset_handles(self) -> None:
        self._pid = os.getpid()
        self._lock = threading.Lock()
        self._zstore: Any = None
        self._arrays: dict[tuple[int, str], Any] = {}
        self._readers: dict[int, _ShardedRaster | None] = {}
        self._indices: dict[tuple[int, int], np.ndarray] = {}
        self._fds: OrderedDict[str, int] = OrderedDict()
        self._part_fields: dict[int, dict[str, np.ndarray]] = {}
        self._part_scenes: dict[int, dict[str, np.ndarray]] = {}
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
        self._init([_PartInfo(*p) for p in state["parts"]], state["fast"])

    def close(self) -> None:
        """Close open files (reading again re-opens them)."""
        with self._lock:
            for fd in self._fds.values():
                with contextlib.suppress(OSError):
                    os.close(fd)
            self._fds.clear()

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
        return int(self._scene_starts[-1])

    def __len__(self) -> int:
        return self._len

    def __repr__(self) -> str:
        return f"<rasterkit Store {self.url!r}: {self._len} samples in {len(self._parts)} parts>"

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(self._len):
            yield self[i]

    # -- indexing helpers

    def _norm(self, i: int) -> int:
        i = int(i)
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError(f"sample index out of range for a store of {self._len} samples")
        return i

    def locate(self, index: int) -> tuple[str, int]:
        """(part name, index within the part) of sample ``index``."""
        p, j = self._locate(self._norm(index))
        return self._parts[p].name, j

    def _locate(self, i: int) -> tuple[int, int]:
        p = int(np.searchsorted(self._starts, i, side="right")) - 1
        return p, i - int(self._starts[p])

    def _zarr_array(self, p: int, name: str) -> Any:
        key = (p, name)
        arr = self._arrays.get(key)
        if arr is None:
            if self._zstore is None:
                self._zstore = self._loc.zarr_store(read_only=True)
            path = f"{PARTS_GROUP}/{self._parts[p].name}/{name}"
            arr = zarr.open_array(self._zstore, path=path, mode="r")
            self._arrays[key] = arr
        return arr

    # -- small fields

    def _fields_of_part(self, p: int) -> dict[str, np.ndarray]:
        fields = self._part_fields.get(p)
        if fields is None:
            fields = {k: np.asarray(self._zarr_array(p, k)[...]) for k in _SMALL_SAMPLE_FIELDS}
            self._part_fields[p] = fields
        return fields

    def _scenes_of_part(self, p: int) -> dict[str, np.ndarray]:
        scenes = self._part_scenes.get(p)
        if scenes is None:
            scenes = {}
            for k in _SMALL_SCENE_FIELDS:
                v = np.asarray(self._zarr_array(p, k)[...])
                if SCHEMA[k].dtype == "str":
                    v = np.array(v.tolist(), dtype=str) if v.size else np.zeros((0,), dtype="U1")
                scenes[k] = v
            self._part_scenes[p] = scenes
        return scenes

    @property
    def sample_fields(self) -> dict[str, np.ndarray]:
        """Every per-sample field except the raster as full arrays over the store
        (cached; about 1 KB per sample), plus ``scenario_id``, ``part_index`` (into
        :attr:`parts`) and ``global_scene_index``. For metadata-only passes."""
        self._check_pid()
        if self._sample_fields is None:
            per_part = [self._fields_of_part(p) for p in range(len(self._parts))]
            out: dict[str, np.ndarray] = {}
            for k in _SMALL_SAMPLE_FIELDS:
                spec = SCHEMA[k]
                shape = spec.item_shape(self._dims())
                arrays = [f[k] for f in per_part]
                out[k] = np.concatenate(arrays) if arrays else np.zeros((0, *shape), spec.dtype)
            sizes = np.diff(self._starts)
            out["part_index"] = np.repeat(np.arange(len(self._parts), dtype=np.int32), sizes)
            offsets = np.repeat(self._scene_starts[:-1], sizes)
            out["global_scene_index"] = offsets + out["scene_index"].astype(np.int64)
            ids = [self._scenes_of_part(p)["scenario_id"] for p in range(len(self._parts))]
            all_ids = np.concatenate(ids) if ids else np.zeros((0,), dtype="U1")
            out["scenario_id"] = all_ids[out["global_scene_index"]]
            # Part caches become views into the global arrays (no double memory).
            for p in range(len(self._parts)):
                a, b = int(self._starts[p]), int(self._starts[p + 1])
                self._part_fields[p] = {k: out[k][a:b] for k in _SMALL_SAMPLE_FIELDS}
            self._sample_fields = out
        return self._sample_fields

    def _dims(self) -> dict[str, int]:
        c, h, w = self.raster_shape
        return {"C": c, "H": h, "W": w, "A": int(self._attrs.get("n_agent_slots", N_AGENT_SLOTS))}

    # -- rasters

    def _reader(self, p: int) -> _ShardedRaster | None:
        if p in self._readers:
            return self._readers[p]
        reader = None
        if self._fast:
            prefix = f"{PARTS_GROUP}/{self._parts[p].name}/raster"
            try:
                reader = _ShardedRaster(self._loc.read_json(prefix + "/zarr.json"), prefix)
            except _Unsupported:
                reader = None
        self._readers[p] = reader
        return reader

    def _fd(self, key: str) -> int:
        fd = self._fds.get(key)
        if fd is not None:
            self._fds.move_to_end(key)
            return fd
        fd = os.open(self._loc.path(key), os.O_RDONLY)
        self._fds[key] = fd
        while len(self._fds) > self._FD_CACHE_SIZE:
            _, old = self._fds.popitem(last=False)
            os.close(old)
        return fd

    def _shard_index(self, p: int, reader: _ShardedRaster, shard: int) -> np.ndarray:
        idx = self._indices.get((p, shard))
        if idx is not None:
            return idx
        key = reader.shard_key(shard)
        if self._loc.local:
            fd = self._fd(key)
            if reader.index_at_end:
                size = os.fstat(fd).st_size
                blob = os.pread(fd, reader.index_size, size - reader.index_size)
            else:
                blob = os.pread(fd, reader.index_size, 0)
        else:
            path = self._loc.path(key)
            if reader.index_at_end:
                blob = self._loc.fs.cat_file(path, start=-reader.index_size)
            else:
                blob = self._loc.fs.cat_file(path, start=0, end=reader.index_size)
        idx = reader.parse_index(bytes(blob))
        self._indices[(p, shard)] = idx
        return idx

    def _chunk_ranges(self, p: int, reader: _ShardedRaster, j: int) -> tuple[str, int, int] | None:
        shard, k = divmod(j, reader.per_shard)
        off, nbytes = self._shard_index(p, reader, shard)[k]
        if off == _MAX_U64 and nbytes == _MAX_U64:
            return None
        return reader.shard_key(shard), int(off), int(nbytes)

    def get_raster(self, index: int, out: np.ndarray | None = None) -> np.ndarray:
        """The raster (C, H, W) uint8 of sample ``index``, decoded into ``out`` if given."""
        self._check_pid()
        p, j = self._locate(self._norm(index))
        if out is None:
            out = np.empty(self.raster_shape, dtype=np.uint8)
        self._read_rasters(p, [j], out[None])
        return out

    def _read_rasters(self, p: int, local: Sequence[int], out: np.ndarray) -> None:
        """Decode samples ``local`` of part ``p`` into ``out[0..]``."""
        reader = self._reader(p)
        if reader is None:
            arr = self._zarr_array(p, "raster")
            for k, j in enumerate(local):
                out[k] = arr[j]
            return
        with self._lock:
            ranges = [self._chunk_ranges(p, reader, j) for j in local]
        if self._loc.local:
            for k, r in enumerate(ranges):
                if r is None:
                    out[k] = reader.fill_value
                    continue
                with self._lock:
                    blob = os.pread(self._fd(r[0]), r[2], r[1])
                reader.decode_into(blob, out[k])
            return
        wanted = [(k, r) for k, r in enumerate(ranges) if r is not None]
        for k, r in enumerate(ranges):
            if r is None:
                out[k] = reader.fill_value
        if wanted:
            fs = self._loc.fs
            paths = [self._loc.path(r[0]) for _, r in wanted]
            starts = [r[1] for _, r in wanted]
            ends = [r[1] + r[2] for _, r in wanted]
            blobs = fs.cat_ranges(paths, starts, ends)
            for (k, _), blob in zip(wanted, blobs):
                if isinstance(blob, BaseException):
                    raise StoreError(f"{self.url}: reading a raster failed: {blob}")
                reader.decode_into(bytes(blob), out[k])

    @property
    def is_local(self) -> bool:
        """Whether the store is on a local file system (not an fsspec URL)."""
        return bool(self._loc.local)

    def raster_chunks_supported(self) -> bool:
        """Whether every part's rasters can be read as raw chunks
        (:meth:`read_raster_chunk`), i.e. the direct shard decoder handles them."""
        return all(self.fast_path_active(p) for p in range(len(self.parts)))

    def read_raster_chunk(self, index: int) -> tuple[int, bytes | None]:
        """Sample ``index``'s raster as stored: ``(part number, compressed inner chunk)``,
        the chunk None where it is empty. No decoding: for loaders that move compressed
        bytes between processes and decode elsewhere (:meth:`decode_raster_chunk`)."""
        self._check_pid()
        p, j = self._locate(self._norm(index))
        reader = self._reader(p)
        if reader is None:
            raise StoreError(f"{self.url}: part {self.parts[p]} has no direct chunk access")
        with self._lock:
            r = self._chunk_ranges(p, reader, j)
            if r is None:
                return p, None
            if self._loc.local:
                return p, os.pread(self._fd(r[0]), r[2], r[1])
        return p, bytes(self._loc.fs.cat_file(self._loc.path(r[0]), r[1], r[1] + r[2]))

    def decode_raster_chunk(self, part: int, chunk: bytes | None, out: np.ndarray) -> None:
        """Decode a chunk of part number ``part`` (from :meth:`read_raster_chunk`) into
        ``out`` (C, H, W) uint8."""
        self._check_pid()
        reader = self._reader(part)
        if reader is None:
            raise StoreError(f"{self.url}: part {self.parts[part]} has no direct chunk access")
        if chunk is None:
            out[...] = reader.fill_value
        else:
            reader.decode_into(chunk, out)

    def fast_path_active(self, part: str | int = 0) -> bool:
        """Whether rasters of ``part`` (name or position) are read by the direct shard
        decoder rather than zarr indexing."""
        p = self._part_index[part] if isinstance(part, str) else int(part)
        return self._reader(p) is not None

    # -- samples

    def __getitem__(self, index: int) -> dict[str, Any]:
        if isinstance(index, slice):
            raise TypeError("use get_batch(range(...)) for several samples")
        self._check_pid()
        i = self._norm(index)
        p, j = self._locate(i)
        raster = np.empty(self._shape, dtype=np.uint8)
        self._read_rasters(p, [j], raster[None])
        fields = self._fields_of_part(p)
        out: dict[str, Any] = {"raster": raster}
        for k, kind in _FIELD_KINDS:
            v = fields[k][j]
            out[k] = v.item() if kind == "int" else v.copy()
        scene_index = int(out["scene_index"])
        out["scenario_id"] = str(self._scenes_of_part(p)["scenario_id"][scene_index])
        out["part"] = self._parts[p].name
        out["global_scene_index"] = int(self._scene_starts[p]) + scene_index
        out["index"] = i
        return out

    def get_batch(self, indices: Iterable[int]) -> dict[str, np.ndarray]:
        """Several samples stacked: ``raster`` (B, C, H, W) and every field of
        ``store[i]`` as an array with a leading batch axis (strings as str arrays)."""
        self._check_pid()
        idx = np.array([self._norm(i) for i in indices], dtype=np.int64)
        b = idx.shape[0]
        raster = np.empty((b, *self.raster_shape), dtype=np.uint8)
        part_of = np.searchsorted(self._starts, idx, side="right") - 1
        out: dict[str, Any] = {"raster": raster}
        per_field: dict[str, list[np.ndarray]] = {k: [] for k in _SMALL_SAMPLE_FIELDS}
        order = []
        scenario = np.empty(b, dtype=object)
        for p in np.unique(part_of):
            p = int(p)
            where = np.nonzero(part_of == p)[0]
            local = (idx[where] - self._starts[p]).astype(np.int64)
            block = np.empty((len(where), *self.raster_shape), dtype=np.uint8)
            self._read_rasters(p, local.tolist(), block)
            raster[where] = block
            fields = self._fields_of_part(p)
            for k in _SMALL_SAMPLE_FIELDS:
                per_field[k].append(fields[k][local])
            scenario[where] = self._scenes_of_part(p)["scenario_id"][fields["scene_index"][local]]
            order.append(where)
        inverse = np.empty(b, dtype=np.int64)
        if order:
            inverse[np.concatenate(order)] = np.arange(b)
        dims = self._dims()
        for k in _SMALL_SAMPLE_FIELDS:
            spec = SCHEMA[k]
            if per_field[k]:
                out[k] = np.concatenate(per_field[k])[inverse]
            else:
                out[k] = np.zeros((0, *spec.item_shape(dims)), dtype=spec.dtype)
        out["scenario_id"] = scenario.astype(str) if b else np.zeros((0,), dtype="U1")
        names = np.array([p.name for p in self._parts] or [""], dtype=str)
        out["part"] = names[part_of] if b else np.zeros((0,), dtype="U1")
        out["global_scene_index"] = (
            self._scene_starts[part_of] + out["scene_index"].astype(np.int64)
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
        if isinstance(key, tuple):
            name, s = key
            if name not in self._part_index:
                raise KeyError(f"no committed part {name!r}")
            p = self._part_index[name]
            s = int(s)
            n = self._parts[p].n_scenes
            if s < 0:
                s += n
            if not 0 <= s < n:
                raise IndexError(f"scene {key[1]} out of range for part {name!r} ({n} scenes)")
        else:
            g = int(key)
            total = self.n_scenes
            if g < 0:
                g += total
            if not 0 <= g < total:
                raise IndexError(f"scene index out of range for a store of {total} scenes")
            p = int(np.searchsorted(self._scene_starts, g, side="right")) - 1
            s = g - int(self._scene_starts[p])
        small = self._scenes_of_part(p)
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
        p, j = self._locate(self._norm(index))
        fields = self._fields_of_part(p)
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
        block = {k: np.asarray(self._zarr_array(p, k)[a:e]) for k in _SHARDED_SCENE_FIELDS}
        self._scene_blocks[key] = block
        while len(self._scene_blocks) > self._SCENE_CACHE_SIZE:
            self._scene_blocks.popitem(last=False)
        return block

    def part_attrs(self, part: str) -> dict[str, Any]:
        """The attributes of committed part ``part``: ``attrs`` (what the writer passed),
        ``n_samples``, ``n_scenes``, ``written``, ``complete``."""
        if part not in self._part_index:
            raise KeyError(f"no committed part {part!r}")
        meta = self._loc.read_json(f"{PARTS_GROUP}/{part}/zarr.json")
        return dict(meta.get("attributes") or {})

    # -- storage

    def nbytes_on_disk(self) -> int:
        """Bytes the store occupies on storage (all files under its root)."""
        return self._loc.du("")

    def n_files(self) -> int:
        """Number of files (objects) under the store's root."""
        return self._loc.count_files("")


def open_store(path_or_url: str | os.PathLike[str], *, fast: bool = True) -> Store:
    """Open a converted store for reading (local path, ``file://`` or any fsspec URL).

    Only committed parts are visible. ``fast=False`` reads rasters through zarr
    indexing instead of the direct shard decoder (for comparison).
    """
    return Store(path_or_url, fast=fast)
