"""Training data straight from TFRecord shards: samples rasterized inside the loader.

:class:`ShardDataset` is the :class:`~motioncnn_model.dataset.SampleDataset` of WOMD
shards (indexed by :mod:`rasterkit.shard_index`, drawn by
:class:`rasterkit.shard_samples.ShardSamples`); :class:`ShardRasters` is what travels to
the loader's workers.

Specification: docs/model.md, "Training from TFRecord shards".
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from motioncnn_model.augment import FrameAugment
from motioncnn_model.dataset import SampleDataset
from rasterkit.layers.draw import warm_up
from rasterkit.reading import ConvertOptions
from rasterkit.shard_index import ShardIndex
from rasterkit.shard_samples import ShardSamples, open_shards

__all__ = ["ShardDataset", "ShardRasters"]


class ShardRasters:
    """The rasters of :class:`~rasterkit.shard_samples.ShardSamples` by global index,
    drawn where they are read (in the loader's workers). Picklable; every process opens
    the shard files and builds its rasterizer on first use."""

    def __init__(self, shards: ShardSamples, augment: FrameAugment | None = None) -> None:
        self.shards = shards
        self.augment = augment if augment is not None and augment.enabled else None
        self.shape = shards.raster_shape

    def read(self, gidx: np.ndarray, out: np.ndarray, epoch: int = 0) -> dict | None:
        """Rasterize samples ``gidx`` into ``out`` (B, C, H, W), each record parsed once.
        With augmentation, from the frames moved for ``epoch``; the targets seen from
        them (:data:`rasterkit.shard_samples.FRAME_FIELDS`) are returned by row."""
        if self.augment is None:
            self.shards.render(gidx, out)
            return None
        augment = self.augment

        def adjust(index: np.ndarray, frames: list) -> list:
            return augment.moved_frames(epoch, index, frames)

        return self.shards.render(gidx, out, adjust)

    def augmented(self, augment: FrameAugment) -> ShardRasters:
        """These rasters drawn from frames moved by ``augment``."""
        return ShardRasters(self.shards, augment)

    def compressed_supported(self) -> bool:
        """False: the rasters are drawn, not stored; nothing compressed to hand out."""
        return False

    def auto_transport(self, num_workers: int) -> str:
        """Raw batches: rasterizing leaves the rasters in a worker's (shared) memory
        already, and bit-packing them would cost about as much as drawing them
        (measured, docs/performance.md)."""
        return "raw"

    def fetch_compressed(self, gidx: np.ndarray) -> dict[str, Any]:
        """Not available for shard input (see :meth:`compressed_supported`)."""
        raise ValueError("TFRecord shard input has no compressed rasters; use 'packed' or 'raw'")


class ShardDataset(SampleDataset):
    """The samples of TFRecord shards, rasterized in the loader (see the module doc).

    Args:
        shards: the indexed shards (:func:`rasterkit.shard_samples.open_shards`); open
            from paths with :meth:`open`.
        indices: global indices (over all shards' samples) this dataset exposes, in
            order; default all.
    """

    def __init__(
        self, shards: ShardSamples, indices: Sequence[int] | np.ndarray | None = None
    ) -> None:
        self.shards = shards
        self.total = len(shards)
        self.indices = self._check_indices(indices)
        self.rasters = ShardRasters(shards)

    @classmethod
    def open(
        cls,
        inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
        options: ConvertOptions | None = None,
        *,
        cache_dir: str | os.PathLike[str] | None = None,
        workers: int = 1,
        on_shard: Callable[[ShardIndex], None] | None = None,
    ) -> ShardDataset:
        """Index the shards of ``inputs`` (paths, globs, directories, fsspec URLs) for
        ``options`` (the conversion's: spec, selection, limit, WOMD version, bad-record
        policy; default the default preset) on up to ``workers`` processes, and load the
        drawing kernels here, so that forked loader workers inherit them."""
        shards = open_shards(
            inputs, options, cache_dir=cache_dir, workers=workers, on_shard=on_shard
        )
        warm_up()
        return cls(shards)

    @property
    def raster_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of every raster."""
        return self.shards.raster_shape

    @property
    def channel_names(self) -> list[str]:
        """Raster channel names."""
        return self.shards.channel_names

    @property
    def raster_spec(self) -> dict[str, Any]:
        """The spec the rasters are drawn with (as a converted store records it)."""
        return self.shards.raster_spec

    @property
    def fields(self) -> dict[str, np.ndarray]:
        """Every sample's small fields from the index (targets and metadata included)."""
        return self.shards.sample_fields

    def __repr__(self) -> str:
        return f"<ShardDataset {len(self)} of {self.total} samples in {self.shards.url}>"

    def summary_lines(self) -> list[str]:
        """What indexing the shards found (samples, records, skips) and cost."""
        return self.shards.summary_lines()

    def provenance(self) -> list[dict[str, Any]]:
        """The shards as one source: ``attrs`` are what a store converted from them
        records (spec, channels, options, every shard with its records and skips)."""
        return [
            {
                "url": self.shards.url,
                "kind": "shards",
                "n_samples": self.total,
                "attrs": self.shards.attrs,
            }
        ]

    def sample_groups(self) -> np.ndarray:
        """The global scene index of each position's sample: a scene is parsed once
        for all of its targets that a loader worker draws together."""
        return self.fields["global_scene_index"][self.indices]

    def _with_indices(self, indices: np.ndarray) -> ShardDataset:
        return ShardDataset(self.shards, indices)
