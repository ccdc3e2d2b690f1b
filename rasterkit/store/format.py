"""The on-disk format of a rasterkit store: schema, codecs, names and the commit rule.

Everything that fixes what the bytes of a store are lives here, so that the writer
(:mod:`rasterkit.store.writer`) and the reader (:mod:`rasterkit.store.reader`)
cannot disagree: the declared fields of a part (:data:`SCHEMA`), the raster codecs
(:data:`RASTER_CODECS`) with their zarr and numcodecs forms, the names of groups
and parts, and which parts count as committed (:func:`committed_parts`).
docs/store-format.md describes the same format for readers of other languages.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numcodecs.zstd
import numpy as np
import zarr

from rasterkit.errors import StoreError
from rasterkit.store.codecs import CODECS, Codec
from rasterkit.store.location import Location

__all__ = [
    "COMPLETE_KEY",
    "DEFAULT_RASTER_CODEC",
    "DEFAULT_SHARD_SAMPLES",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "N_AGENT_SLOTS",
    "PARTS_GROUP",
    "RASTER_CODECS",
    "SCENE_CHUNK",
    "SCHEMA",
    "TMP_PREFIX",
    "FieldSpec",
    "PartInfo",
    "chunk_encoder",
    "committed_part",
    "committed_parts",
    "part_name",
    "read_root_attrs",
    "resolve_codec",
    "validate_fields",
    "zarr_compressors",
]

FORMAT_NAME = "rasterkit.store"
FORMAT_VERSION = 2
#: Format versions this rasterkit refuses, with how to bring such a store up to date.
OLD_FORMATS = {
    1: "format 1 keeps each small field in an array of its own (about 40 files a part, "
    "one request each on an object store); run `rasterkit upgrade STORE`, which "
    "rewrites the small fields in place and keeps the rasters (or convert the inputs "
    "again)",
}

PARTS_GROUP = "parts"
#: The commit-marker file that rasterkit wrote beside a part's ``zarr.json`` before
#: the part group's own ``zarr.json`` became the marker. Parts that have one still
#: read (their ``zarr.json`` says ``complete: true`` as well); new parts have none.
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
#: The compressor of every array but the raster.
SMALL_ARRAY_CODEC = {"name": "zstd", "level": 3}
#: Decodes a chunk of the record arrays (zarr's bytes codec + zstd: the raw bytes).
SMALL_DECODER = numcodecs.zstd.Zstd()

PART_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
#: A shard index entry (offset and size) of this value marks an empty inner chunk.
MAX_U64 = 2**64 - 1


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
#: Per-sample fields other than the raster: one chunk per part, read whole.
SMALL_SAMPLE_FIELDS: tuple[str, ...] = tuple(k for k in SAMPLE_FIELDS if k != "raster")
#: Per-scene fields stored sharded, :data:`SCENE_CHUNK` scenes per inner chunk.
SHARDED_SCENE_FIELDS = ("gt_trajectory", "gt_valid")
#: Per-scene fields stored as one chunk per part.
SMALL_SCENE_FIELDS: tuple[str, ...] = tuple(
    k for k in SCENE_FIELDS if k not in SHARDED_SCENE_FIELDS
)

#: The arrays of a part: array -> (level, number of dimensions). ``samples`` and
#: ``scenes`` hold the small fields of a level packed into one record per item (see
#: :func:`record_dtype`), so a part's small fields are two objects, read at once.
PART_ARRAYS: dict[str, tuple[str, int]] = {
    "raster": ("sample", 4),
    "samples": ("sample", 2),
    "scenes": ("scene", 2),
    "gt_trajectory": ("scene", 4),
    "gt_valid": ("scene", 3),
}
#: The record array of each level and the fields packed in it.
RECORD_ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "sample": ("samples", SMALL_SAMPLE_FIELDS),
    "scene": ("scenes", SMALL_SCENE_FIELDS),
}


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
        arr = _field_array(name, SCHEMA[name], data[name])
        want = SCHEMA[name].item_shape(dims)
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


def _field_array(name: str, spec: FieldSpec, value: Any) -> np.ndarray:
    """``value`` as the array field ``name`` stores, or :class:`StoreError` on a wrong type."""
    if spec.dtype == "str":
        return _as_str_array(name, value)
    if not isinstance(value, np.ndarray):
        raise StoreError(
            f"field {name!r}: expected a numpy array of {spec.dtype}, got {type(value).__name__}"
        )
    if value.dtype != np.dtype(spec.dtype):
        raise StoreError(
            f"field {name!r}: dtype {value.dtype} where the schema says {spec.dtype} "
            "(no implicit casting)"
        )
    return value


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


# --------------------------------------------------------------------------- codecs


def resolve_codec(codec: str | Mapping[str, Any]) -> dict[str, Any]:
    """The raster codec config stored in the root attributes, from a preset name of
    :data:`RASTER_CODECS` (recorded as ``preset``) or a config dict."""
    if isinstance(codec, str):
        if codec not in RASTER_CODECS:
            raise StoreError(f"unknown raster codec {codec!r} (known: {', '.join(RASTER_CODECS)})")
        out = dict(RASTER_CODECS[codec])
        out["preset"] = codec
        return out
    out = dict(codec)
    if out.get("name") not in CODECS:
        raise StoreError(
            f"raster codec must be one of {', '.join(CODECS)}, got {out.get('name')!r}"
        )
    return out


def zarr_compressors(codec: Mapping[str, Any]) -> list[Any] | None:
    """The zarr compressors of a codec config (None for ``none``)."""
    return _codec(codec).zarr(codec)


def chunk_encoder(codec: Mapping[str, Any]) -> Callable[[np.ndarray], bytes]:
    """bytes of one inner chunk, as zarr's sharding codec encodes it with ``codec``."""
    return _codec(codec).encoder(codec)


def _codec(codec: Mapping[str, Any]) -> Codec:
    """The registered :class:`~rasterkit.store.codecs.Codec` of a codec config."""
    name = codec.get("name")
    if name not in CODECS:
        raise StoreError(f"unknown raster codec {name!r} (known: {', '.join(CODECS)})")
    return CODECS[name]


# -------------------------------------------------------------------- records

#: The ``description`` attribute of the record arrays, for readers of other languages.
RECORD_DESCRIPTION = (
    "one packed little-endian record per item, fields in the order of the 'fields' "
    "attribute ([name, numpy dtype, shape]; text is NUL-padded UTF-8); numpy: "
    "numpy.frombuffer(a[:].tobytes(), numpy.dtype([(n, d, tuple(s)) for n, d, s in fields]))"
)


def record_dtype(level: str, dims: Mapping[str, int], str_width: int = 1) -> np.dtype:
    """The packed record of one item (sample or scene) in the level's record array
    (:data:`RECORD_ARRAYS`): the level's small fields in schema order, little endian,
    no padding; text as UTF-8 bytes of ``str_width`` (NUL padded)."""
    _array, names = RECORD_ARRAYS[level]
    fields = []
    for name in names:
        spec = SCHEMA[name]
        dtype = (
            f"S{max(1, str_width)}"
            if spec.dtype == "str"
            else np.dtype(spec.dtype).newbyteorder("<")
        )
        fields.append((name, dtype, spec.item_shape(dims)))
    return np.dtype(fields)


def record_layout(dtype: np.dtype) -> list[list[Any]]:
    """The JSON form of a record dtype: ``[[name, numpy dtype string, shape], ...]``
    (``numpy.dtype([(n, d, tuple(s)) for n, d, s in layout])`` rebuilds it)."""
    assert dtype.fields is not None
    out = []
    for name in dtype.names or ():
        sub = dtype.fields[name][0]
        base, shape = sub.subdtype if sub.subdtype else (sub, ())
        out.append([name, base.str, list(shape)])
    return out


def layout_dtype(layout: Any, level: str, dims: Mapping[str, int]) -> np.dtype:
    """The record dtype that a stored layout describes, checked to hold exactly the
    level's fields with the schema's dtypes and shapes; ValueError otherwise."""
    try:
        dtype = np.dtype([(str(n), str(d), tuple(int(v) for v in s)) for n, d, s in layout])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"malformed record layout ({exc})") from None
    width = 1
    if "scenario_id" in (dtype.names or ()):
        width = dtype.fields["scenario_id"][0].itemsize
    if dtype != record_dtype(level, dims, width):
        raise ValueError(f"record layout {layout} is not the {level} fields of the schema")
    return dtype


def pack_records(
    arrays: Mapping[str, np.ndarray], level: str, dims: Mapping[str, int]
) -> tuple[np.ndarray, np.dtype]:
    """The level's small fields of ``n`` items as an (n, record bytes) uint8 array,
    and the record dtype (text as wide as its longest item)."""
    _array, names = RECORD_ARRAYS[level]
    n = len(arrays[names[0]])
    width = 1
    encoded = {}
    for name in names:
        if SCHEMA[name].dtype == "str":
            items = [str(v).encode("utf-8") for v in arrays[name]]
            if any(b"\0" in b for b in items):
                raise StoreError(f"field {name!r}: text with a NUL character cannot be stored")
            width = max([width, *map(len, items)])
            encoded[name] = np.array(items, dtype=f"S{width}") if items else np.zeros(0, "S1")
    dtype = record_dtype(level, dims, width)
    records = np.zeros(n, dtype=dtype)
    for name in names:
        records[name] = encoded.get(name, arrays[name])
    return records.view(np.uint8).reshape(n, dtype.itemsize), dtype


def unpack_records(raw: bytes | np.ndarray, dtype: np.dtype) -> dict[str, np.ndarray]:
    """The fields of a record array's bytes, each a contiguous array (text as numpy
    ``str``); ValueError if the bytes are not whole records."""
    buf = np.frombuffer(raw, dtype=np.uint8)
    if buf.size % dtype.itemsize:
        raise ValueError(f"{buf.size} bytes are not whole records of {dtype.itemsize} bytes")
    records = buf.view(dtype)
    out = {}
    for name in dtype.names or ():
        column = records[name]
        if column.dtype.kind == "S":
            out[name] = np.char.decode(column, "utf-8") if len(column) else np.zeros(0, "U1")
        else:
            out[name] = column.astype(np.dtype(SCHEMA[name].dtype))  # a native, contiguous copy
    return out


def raster_array(
    group: Any, n: int, dims: Mapping[str, int], shard: int, codec: Mapping[str, Any]
) -> Any:
    """Create the (n, C, H, W) raster array of a part in zarr ``group`` (metadata only):
    the one definition of its chunking and codecs, used by the writer and, through
    :func:`raster_meta`, by the reader."""
    c, h, w = dims["C"], dims["H"], dims["W"]
    return group.create_array(
        "raster",
        shape=(n, c, h, w),
        dtype="uint8",
        chunks=(1, c, h, w),
        shards=(shard, c, h, w),
        compressors=zarr_compressors(codec),
        fill_value=0,
        config={"write_empty_chunks": True},
        dimension_names=("sample", "channel", "y", "x"),
    )


def raster_meta(
    n: int, dims: Mapping[str, int], shard: int, codec: Mapping[str, Any]
) -> dict[str, Any]:
    """The ``zarr.json`` of a part's raster array of ``n`` samples, as the writer
    writes it (built in memory; no I/O)."""
    key = (dims["C"], dims["H"], dims["W"], int(shard), json.dumps(dict(codec), sort_keys=True))
    meta = _RASTER_META.get(key)
    if meta is None:
        files: dict[str, Any] = {}
        raster_array(
            zarr.create_group(store=zarr.storage.MemoryStore(files)), 0, dims, shard, codec
        )
        meta = json.loads(files["raster/zarr.json"].to_bytes())
        _RASTER_META[key] = meta
    return {**meta, "shape": [int(n), *meta["shape"][1:]]}


_RASTER_META: dict[tuple[Any, ...], dict[str, Any]] = {}


# -------------------------------------------------------------- root and parts


def read_root_attrs(loc: Location) -> dict[str, Any]:
    """The root group's attributes, checked to be a rasterkit store of a known version."""
    try:
        meta = loc.read_json("zarr.json")
    except FileNotFoundError:
        if not loc.exists(""):
            raise StoreError(f"{loc.url}: no such store (nothing at that path)") from None
        raise StoreError(f"{loc.url}: not a rasterkit store (no zarr.json)") from None
    except NotADirectoryError:
        raise StoreError(
            f"{loc.url}: a file, not a rasterkit store (a directory holding zarr.json)"
        ) from None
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
    if version in OLD_FORMATS:
        how = OLD_FORMATS[version].replace("STORE", loc.url)
        raise StoreError(f"{loc.url}: store format version {version}: {how}")
    if version != FORMAT_VERSION:
        raise StoreError(
            f"{loc.url}: store format version {version!r}; this rasterkit reads "
            f"version {FORMAT_VERSION}"
        )
    return attrs


@dataclass(frozen=True)
class PartInfo:
    """A committed part: its name and sizes, as its group metadata states them."""

    name: str
    n_samples: int
    n_scenes: int


def part_meta_key(name: str) -> str:
    """The key of part ``name``'s group metadata: the part's commit marker."""
    return f"{PARTS_GROUP}/{name}/zarr.json"


def part_info(name: str, blob: bytes) -> PartInfo | None:
    """The part, if ``blob`` (its group ``zarr.json``) says it is complete."""
    try:
        meta = json.loads(blob)
        attrs = meta.get("attributes") or {}
        if meta.get("node_type") != "group" or attrs.get("complete") is not True:
            return None
        return PartInfo(name, int(attrs["n_samples"]), int(attrs["n_scenes"]))
    except (ValueError, TypeError, KeyError, AttributeError):
        return None


def committed_part(loc: Location, name: str) -> PartInfo | None:
    """Part ``name`` if it is committed (its group metadata exists and says
    ``complete: true``), else None."""
    try:
        return part_info(name, loc.read(part_meta_key(name)))
    except (FileNotFoundError, NotADirectoryError):
        return None


def committed_parts(loc: Location) -> list[PartInfo]:
    """Committed parts (a name not starting with '.' and a group ``zarr.json`` with
    ``complete: true``), by name. One read per part, one batched ``cat`` on fsspec."""
    names = [n for n in loc.listdir(PARTS_GROUP) if not n.startswith(".") and n != "zarr.json"]
    infos = []
    for name, blob in zip(names, loc.read_each([part_meta_key(n) for n in names])):
        if isinstance(blob, (FileNotFoundError, NotADirectoryError)):
            continue  # not (or no longer) a part
        if isinstance(blob, BaseException):
            raise blob
        infos.append(part_info(name, blob))
    return sorted((p for p in infos if p is not None), key=lambda p: p.name)
