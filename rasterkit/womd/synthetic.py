"""Synthetic WOMD-schema tf.Example shards, for tests and demos without the real data.

The scenarios come from :func:`~rasterkit.womd.synthetic_scene.make_features` (what
they contain: see :mod:`rasterkit.womd.synthetic_scene`); this module encodes them as
tf.Example records and writes them as TFRecord shards named like WOMD's, and writes
damaged copies of shards for tests of the error paths. Everything is deterministic
from the seed.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping

import numpy as np

from rasterkit.womd.example_pb import Example
from rasterkit.womd.synthetic_scene import make_features
from rasterkit.womd.tfrecord import TFRecordWriter, frame_record, iter_records

__all__ = [
    "corrupt_shard",
    "encode_example",
    "make_example",
    "make_features",
    "write_example_dataset",
    "write_shard",
]


def encode_example(features: Mapping[str, np.ndarray | Iterable]) -> bytes:
    """Serialize ``{name: values}`` as a tf.Example (deterministically, keys sorted).

    Floating arrays become float lists, integer/bool arrays int64 lists, bytes/str
    values bytes lists; arrays are flattened in C order.
    """
    example = Example()
    fmap = example.features.feature
    for name, values in features.items():
        array = np.asarray(values)
        flat = array.reshape(-1)
        if array.dtype.kind == "f":
            fmap[name].float_list.value.extend(flat.astype(np.float32).tolist())
        elif array.dtype.kind in "iub":
            fmap[name].int64_list.value.extend(flat.astype(np.int64).tolist())
        elif array.dtype.kind in "OSU":
            fmap[name].bytes_list.value.extend(
                v.encode() if isinstance(v, str) else bytes(v) for v in flat.tolist()
            )
        else:
            raise TypeError(f"feature {name}: cannot encode dtype {array.dtype}")
    return example.SerializeToString(deterministic=True)


def make_example(
    rng: np.random.Generator | int | None = None,
    *,
    drop: Iterable[str] = (),
    overrides: Mapping[str, np.ndarray | Iterable] | None = None,
    **options: object,
) -> bytes:
    """One synthetic scenario as serialized tf.Example bytes.

    ``options`` are those of :func:`make_features`. For tests of the error paths,
    ``drop`` removes features and ``overrides`` replaces (or adds) feature values
    before encoding.
    """
    features: dict[str, np.ndarray | Iterable] = dict(make_features(rng, **options))  # type: ignore[arg-type]
    for name in drop:
        features.pop(name)
    if overrides:
        features.update(overrides)
    return encode_example(features)


def write_shard(
    path: str | os.PathLike[str],
    n_scenarios: int,
    seed: int | np.random.SeedSequence = 0,
    *,
    scenario_ids: Iterable[str] | None = None,
    **options: object,
) -> str:
    """Write a shard of ``n_scenarios`` synthetic scenarios; returns its path.

    Deterministic in ``seed``; scenario ids are unique within the shard (or taken
    from ``scenario_ids``). ``options`` go to :func:`make_features`.
    """
    return write_synthetic_shard(path, n_scenarios, seed, make_example, scenario_ids, options)


def write_synthetic_shard(
    path: str | os.PathLike[str],
    n_scenarios: int,
    seed: int | np.random.SeedSequence,
    make_record: Callable[..., bytes],
    scenario_ids: Iterable[str] | None,
    options: Mapping[str, object],
) -> str:
    """Write ``n_scenarios`` records made by ``make_record(rng, scenario_id=..., **options)``
    from one random stream seeded by ``seed``: the shard writer of both record formats,
    so that a tf.Example and a Scenario shard of the same arguments hold the same scenes."""
    rng = np.random.default_rng(seed)
    ids = list(scenario_ids) if scenario_ids is not None else _unique_ids(rng, n_scenarios)
    if len(ids) != n_scenarios:
        raise ValueError(f"{len(ids)} scenario ids for {n_scenarios} scenarios")
    with TFRecordWriter(path) as writer:
        for sid in ids:
            writer.write(make_record(rng, scenario_id=sid, **options))
    return os.fspath(path)


def _unique_ids(rng: np.random.Generator, n: int, taken: set[str] | None = None) -> list[str]:
    taken = set() if taken is None else taken
    out: list[str] = []
    while len(out) < n:
        sid = rng.bytes(8).hex()
        if sid not in taken:
            taken.add(sid)
            out.append(sid)
    return out


def write_example_dataset(
    directory: str | os.PathLike[str],
    n_shards: int,
    scenarios_per_shard: int,
    seed: int = 0,
    *,
    split: str = "training",
    **options: object,
) -> list[str]:
    """Write ``n_shards`` WOMD-named shards (``training.tfrecord-00000-of-00002``...).

    Scenario ids are unique across the whole dataset. Returns the shard paths in order.
    """
    root = os.fspath(directory)
    seeds = np.random.SeedSequence(seed).spawn(n_shards + 1)
    ids = _unique_ids(np.random.default_rng(seeds[0]), n_shards * scenarios_per_shard)
    paths = []
    for k in range(n_shards):
        path = os.path.join(root, f"{split}.tfrecord-{k:05d}-of-{n_shards:05d}")
        chunk = ids[k * scenarios_per_shard : (k + 1) * scenarios_per_shard]
        paths.append(
            write_shard(path, scenarios_per_shard, seeds[k + 1], scenario_ids=chunk, **options)
        )
    return paths


def corrupt_shard(
    source: str | os.PathLike[str],
    destination: str | os.PathLike[str],
    mode: str,
    record: int = 0,
) -> str:
    """Write a damaged copy of a shard, for tests of the error paths.

    ``mode``: ``"payload"`` flips a byte in the payload of record ``record`` (bad
    payload CRC), ``"header"`` flips a byte of its length (bad length CRC),
    ``"truncate_header"`` cuts the file inside that record's header,
    ``"truncate_payload"`` cuts it in the middle of that record's payload.
    """
    records = [payload for _, payload in iter_records(source)]
    if not 0 <= record < len(records):
        raise ValueError(f"record {record} not in 0..{len(records) - 1}")
    framed = [frame_record(p) for p in records]
    offset = sum(len(f) for f in framed[:record])
    data = bytearray(b"".join(framed))
    length = len(records[record])
    if mode == "payload":
        data[offset + 12 + length // 2] ^= 0xFF
    elif mode == "header":
        data[offset + 1] ^= 0x01
    elif mode == "truncate_header":
        data = data[: offset + 7]
    elif mode == "truncate_payload":
        data = data[: offset + 12 + length // 2]
    else:
        raise ValueError(f"unknown corruption mode {mode!r}")
    with open(destination, "wb") as f:
        f.write(bytes(data))
    return os.fspath(destination)
