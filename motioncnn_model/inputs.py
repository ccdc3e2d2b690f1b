"""Opening training and prediction inputs: converted stores or TFRecord shards.

:func:`open_dataset` is the one place that tells the two apart (a directory with a
``zarr.json`` is a store, anything else names TFRecord shards: files, globs,
directories of shards, fsspec URLs; :func:`rasterkit.inputs.classify_inputs`) and
returns the matching :class:`~motioncnn_model.dataset.SampleDataset`: a
:class:`~motioncnn_model.dataset.StoreDataset` over the stores, or a
:class:`~motioncnn_model.shard_dataset.ShardDataset` whose samples the loader
rasterizes with the conversion's ``options``. Stores are the default and the fastest
path; shards spare the conversion.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

from motioncnn_model.dataset import SampleDataset, StoreDataset
from motioncnn_model.shard_dataset import ShardDataset
from rasterkit.inputs import Inputs, classify_inputs
from rasterkit.reading import ConvertOptions
from rasterkit.shard_index import ShardIndex
from rasterkit.shard_samples import ShardSamples
from rasterkit.store import Store

__all__ = ["InputLike", "open_dataset"]

#: What :func:`open_dataset` takes: paths/URLs/globs, opened stores or shards, a dataset.
InputLike = (
    str
    | os.PathLike[str]
    | Store
    | ShardSamples
    | SampleDataset
    | Inputs
    | Sequence[str | os.PathLike[str]]
)


def open_dataset(
    inputs: Any,
    options: ConvertOptions | None = None,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    workers: int = 1,
    on_shard: Callable[[ShardIndex], None] | None = None,
) -> SampleDataset:
    """The dataset of ``inputs``: store paths or URLs (concatenated in the order given),
    or TFRecord shard paths, globs, directories and URLs (read in sorted order, as
    ``rasterkit convert`` reads them); also an opened :class:`~rasterkit.store.Store` or
    :class:`~rasterkit.shard_samples.ShardSamples`, or a dataset (returned as is).

    ``options`` (the conversion's: spec, selection, record limit, WOMD version,
    bad-record policy; default the default preset) say how shards become samples; shards
    not indexed yet are parsed on up to ``workers`` processes (``cache_dir``, ``on_shard``:
    see :func:`rasterkit.shard_samples.open_shards`). Stores mixed with shards are a
    ValueError.
    """
    if isinstance(inputs, SampleDataset):
        return inputs
    if isinstance(inputs, ShardSamples):
        return ShardDataset(inputs)
    found = inputs if isinstance(inputs, Inputs) else classify_inputs(inputs)
    if found.stores:
        return StoreDataset(found.items)
    return ShardDataset.open(
        found.items, options, cache_dir=cache_dir, workers=workers, on_shard=on_shard
    )
