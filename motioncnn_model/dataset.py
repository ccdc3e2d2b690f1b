"""The datasets: samples by global index, from stores or from TFRecord shards.

:class:`SampleDataset` is the one interface the trainer, the predictor and the loader
use; :class:`StoreDataset` is its store-backed kind (one or several stores, concatenated)
and :class:`StoreRasters` what travels to loader workers.
(:class:`~motioncnn_model.shard_dataset.ShardDataset` is the shard-backed kind;
:func:`motioncnn_model.inputs.open_dataset` opens either from paths.)

Specification: docs/model.md, "The loader" (its paragraph "The dataset interface").
"""

from __future__ import annotations

import itertools
import os
import pickle
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, Protocol

import numpy as np
import torch
from torch.utils.data import Dataset

from rasterkit.store import CompressedRasters, Store, open_store

__all__ = [
    "META_FIELDS",
    "RasterSource",
    "SampleDataset",
    "StoreDataset",
    "StoreRasters",
    "as_stores",
]

StoreLike = str | os.PathLike[str] | Store
#: Per-sample metadata kept by the dataset (besides the targets).
META_FIELDS = ("object_id", "scenario_id", "agent_type", "current_xy", "yaw")
_TARGET_FIELDS = ("future_xy", "future_valid")


def as_stores(stores: StoreLike | Sequence[StoreLike]) -> list[Store]:
    """Open every path or URL in ``stores`` (a Store is kept as it is)."""
    if isinstance(stores, (str, os.PathLike, Store)):
        stores = [stores]
    return [s if isinstance(s, Store) else open_store(s) for s in stores]


class RasterSource(Protocol):
    """What a loader's workers read rasters with (:attr:`SampleDataset.rasters`):
    picklable, cheap to send, opening its files lazily in each process. A source whose
    :meth:`compressed_supported` is True also offers ``fetch_compressed`` and
    ``decode_compressed`` (:class:`StoreRasters`)."""

    shape: tuple[int, int, int]

    def read(self, gidx: np.ndarray, out: np.ndarray, epoch: int = 0) -> dict | None:
        """The rasters of global indices ``gidx`` into ``out`` (B, C, H, W) uint8. A
        source that rasterizes can move the agent frames per ``epoch``
        (:meth:`augmented`); it then returns the targets seen from them (the
        :data:`rasterkit.shard_samples.FRAME_FIELDS`, by row), else None."""

    def augmented(self, augment: Any) -> RasterSource:
        """This source drawing from frames moved by ``augment`` (a
        :class:`~motioncnn_model.augment.FrameAugment`); ValueError where the rasters
        are stored and cannot be drawn again."""

    def compressed_supported(self) -> bool:
        """Whether rasters can travel as compressed chunks (:class:`StoreRasters`)."""

    def auto_transport(self, num_workers: int) -> str:
        """The transport a loader with ``num_workers`` workers uses by default."""


class StoreRasters:
    """Rasters of concatenated stores by global index. Holds only the stores and their
    offsets (cheap to pickle, no caches), so it is what travels to loader workers."""

    def __init__(self, stores: list[Store], offsets: np.ndarray, shape: tuple[int, int, int]):
        self.stores = stores
        self.offsets = offsets
        self.shape = shape
        self._compressed: list[CompressedRasters | None] | None = None

    def locate(self, gidx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(store number, index within the store) of each global index."""
        k = np.searchsorted(self.offsets, gidx, side="right") - 1
        return k, gidx - self.offsets[k]

    def read(self, gidx: np.ndarray, out: np.ndarray, epoch: int = 0) -> None:
        """Decode the rasters of ``gidx`` into ``out`` (B, C, H, W) uint8 (``epoch``
        changes nothing: stored rasters are what they are)."""
        ks, local = self.locate(gidx)
        stores = np.unique(ks).tolist()
        if len(stores) == 1:  # decoded in place
            self.stores[stores[0]].get_rasters(local.tolist(), out[: len(gidx)])
            return
        for k in stores:
            rows = np.nonzero(ks == k)[0]
            out[rows] = self.stores[k].get_rasters(local[rows].tolist())

    def augmented(self, augment: Any) -> StoreRasters:
        """Stored rasters cannot be drawn from moved frames: always a ValueError."""
        raise ValueError(
            "rotation and shift augmentation (--aug-rotate, --aug-shift) redraw the raster "
            "from a moved agent frame: they need TFRecord shard input, not stores"
        )

    # -- compressed chunks

    def _chunks(self) -> list[CompressedRasters | None]:
        if self._compressed is None:
            self._compressed = [s.compressed_rasters() for s in self.stores]
        return self._compressed

    def compressed_supported(self) -> bool:
        """Whether the rasters can travel as compressed chunks: every store hands them
        out (local or not: the workers read a batch's chunks at once)."""
        return all(c is not None for c in self._chunks())

    def auto_transport(self, num_workers: int) -> str:
        """Compressed chunks where the stores hand them out, else packed batches from
        workers (raw without workers)."""
        if self.compressed_supported():
            return "compressed"
        return "packed" if num_workers else "raw"

    def fetch_compressed(self, gidx: np.ndarray) -> dict[str, Any]:
        """The compressed chunks of ``gidx``, not decoded: ``store`` (store number of
        each), ``sizes`` (bytes of each chunk, -1 for an empty one) and ``data`` (the
        chunks, concatenated). Needs :meth:`compressed_supported`."""
        chunks = self._chunks()
        ks, local = self.locate(gidx)
        blobs: list[bytes | None] = [None] * len(gidx)
        for k in np.unique(ks).tolist():
            source = chunks[k]
            if source is None:
                raise ValueError(f"{self.stores[k].url} cannot hand out compressed rasters")
            rows = np.nonzero(ks == k)[0]
            for row, blob in zip(rows.tolist(), source.read_many(local[rows].tolist())):
                blobs[row] = blob
        sizes = np.array([-1 if b is None else len(b) for b in blobs], np.int64)
        data = b"".join(b or b"" for b in blobs)
        return {"store": ks.astype(np.int32), "sizes": sizes, "data": data}

    def decode_compressed(
        self,
        chunks: Mapping[str, Any],
        out: np.ndarray,
        pool: ThreadPoolExecutor | None = None,
        n_threads: int = 1,
    ) -> None:
        """Decode what :meth:`fetch_compressed` returned into ``out`` (B, C, H, W), in
        ``n_threads`` slices on ``pool`` if given."""
        sizes = chunks["sizes"]
        ends = np.cumsum(np.maximum(sizes, 0))
        starts = ends - np.maximum(sizes, 0)
        data = chunks["data"]
        sources = self._chunks()
        ks = chunks["store"].tolist()

        def run(lo: int, hi: int) -> None:
            for n in range(lo, hi):
                blob = None if sizes[n] < 0 else data[starts[n] : ends[n]]
                source = sources[ks[n]]
                assert source is not None
                source.decode(blob, out[n])

        b = len(sizes)
        if pool is None or n_threads < 2 or b < 4:
            run(0, b)
            return
        n_split = min(n_threads, b)
        cuts = np.linspace(0, b, n_split + 1).astype(int)
        for f in [pool.submit(run, int(lo), int(hi)) for lo, hi in itertools.pairwise(cuts)]:
            f.result()


class SampleDataset(Dataset, ABC):
    """Samples by position, over a fixed list of global indices (see the module doc).

    A subclass sets :attr:`indices` (the global indices it exposes, in order),
    :attr:`total` (the number of global indices) and :attr:`rasters`, and implements
    :attr:`raster_shape`, :attr:`channel_names`, :attr:`raster_spec`, :attr:`fields`,
    :meth:`provenance`, :meth:`sample_groups` and :meth:`_with_indices`.
    """

    indices: np.ndarray
    total: int
    #: The rasters of every sample by global index (what a loader's workers read).
    rasters: RasterSource

    # -- what a subclass says

    @property
    @abstractmethod
    def raster_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of every raster."""

    @property
    @abstractmethod
    def channel_names(self) -> list[str]:
        """Raster channel names."""

    @property
    @abstractmethod
    def raster_spec(self) -> dict[str, Any]:
        """The raster spec dict (geometry, layers, channel names) the rasters follow."""

    @property
    @abstractmethod
    def fields(self) -> dict[str, np.ndarray]:
        """Targets (``future_xy``, ``future_valid``) and :data:`META_FIELDS` of *all*
        samples, by global index."""

    @abstractmethod
    def provenance(self) -> list[dict[str, Any]]:
        """Where the samples come from and how they were made (for run configs): per
        source ``url``, ``n_samples`` and ``attrs`` (a store's root attributes)."""

    @abstractmethod
    def sample_groups(self) -> np.ndarray | None:
        """The scene of each position where reading samples of a scene together is
        cheaper (a sampler then keeps them together), else None."""

    @abstractmethod
    def _with_indices(self, indices: np.ndarray) -> SampleDataset:
        """The same samples, exposing ``indices`` (global) instead."""

    def _check_indices(self, indices: Sequence[int] | np.ndarray | None) -> np.ndarray:
        """``indices`` (default all ``total``) as int64, checked in range."""
        if indices is None:
            return np.arange(self.total, dtype=np.int64)
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.total):
            raise IndexError(f"indices out of range for {self.total} samples")
        return idx

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def summary_lines(self) -> list[str]:
        """Lines worth showing when a run opens the dataset (e.g. what indexing shards
        found and cost); none by default."""
        return []

    def metadata(
        self, positions: Sequence[int] | np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """:data:`META_FIELDS` and ``index`` of the samples at ``positions`` (default all)."""
        gidx = self.indices if positions is None else self.indices[np.asarray(positions)]
        f = self.fields
        out = {k: f[k][gidx] for k in META_FIELDS}
        out["index"] = gidx.copy()
        return out

    # -- reading

    def read_batch(
        self, positions: Sequence[int] | np.ndarray, out: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Samples at ``positions`` as numpy: ``raster`` (B, C, H, W) uint8 (into ``out``
        if given), ``future_xy``, ``future_valid``, ``index`` (global)."""
        pos = np.asarray(positions, dtype=np.int64).reshape(-1)
        gidx = self.indices[pos]
        if out is None:
            out = np.empty((len(gidx), *self.raster_shape), np.uint8)
        self.rasters.read(gidx, out)
        f = self.fields
        return {
            "raster": out,
            "future_xy": f["future_xy"][gidx],
            "future_valid": f["future_valid"][gidx],
            "index": gidx,
        }

    def __getitem__(self, position: int) -> dict[str, Any]:
        b = self.read_batch([int(position)])
        return {
            "raster": torch.from_numpy(b["raster"][0]),
            "future_xy": torch.from_numpy(b["future_xy"][0]),
            "future_valid": torch.from_numpy(b["future_valid"][0]),
            "index": int(b["index"][0]),
        }

    def __getitems__(self, positions: Sequence[int]) -> list[dict[str, Any]]:
        """Batch-level read for a plain ``DataLoader(batch_size=...)`` (one call per
        batch instead of one per sample); returns the samples for its collate_fn."""
        b = self.read_batch(positions)
        raster = torch.from_numpy(b["raster"])
        xy, valid = torch.from_numpy(b["future_xy"]), torch.from_numpy(b["future_valid"])
        return [
            {"raster": raster[n], "future_xy": xy[n], "future_valid": valid[n], "index": int(g)}
            for n, g in enumerate(b["index"].tolist())
        ]

    # -- subsets

    def subset(self, positions: Sequence[int] | np.ndarray) -> SampleDataset:
        """The samples at ``positions`` of this dataset, in that order."""
        pos = np.asarray(positions, dtype=np.int64).reshape(-1)
        if pos.size and (pos.min() < -len(self) or pos.max() >= len(self)):
            raise IndexError(f"positions out of range for {len(self)} samples")
        return self._with_indices(self.indices[pos])

    def subsample(
        self, fraction: float | None = None, *, n: int | None = None, seed: int = 0
    ) -> SampleDataset:
        """A deterministic random subset of ``fraction`` of the samples (or ``n`` of them),
        kept in dataset order."""
        if (fraction is None) == (n is None):
            raise ValueError("give exactly one of fraction and n")
        if fraction is not None:
            if not 0.0 <= fraction <= 1.0:
                raise ValueError("fraction must be in [0, 1]")
            n = round(fraction * len(self))
        assert n is not None
        n = min(max(int(n), 0), len(self))
        pick = np.random.default_rng([int(seed), 0x5EED]).choice(len(self), n, replace=False)
        return self.subset(np.sort(pick))

    def split(
        self,
        fractions: Sequence[float],
        *,
        seed: int = 0,
        by: Literal["sample", "scenario"] = "sample",
    ) -> list[SampleDataset]:
        """Disjoint random subsets with about the given fractions (summing to at most 1;
        leftover samples are in no subset), each in dataset order. ``by="scenario"``
        splits whole scenarios (no scenario on two sides; fractions then count
        scenarios). Deterministic for a seed."""
        fr = np.asarray(fractions, dtype=np.float64)
        if fr.ndim != 1 or (fr < 0).any() or fr.sum() > 1.0 + 1e-9:
            raise ValueError("fractions must be non-negative and sum to at most 1")
        rng = np.random.default_rng([int(seed), 0x5B17])
        if by == "sample":
            group = np.arange(len(self))
        elif by == "scenario":
            sid = self.fields["scenario_id"][self.indices]
            _, group = np.unique(sid, return_inverse=True)
        else:
            raise ValueError("by must be 'sample' or 'scenario'")
        n_groups = int(group.max()) + 1 if len(group) else 0
        order = rng.permutation(n_groups)
        cuts = np.floor(np.cumsum(np.concatenate([[0.0], fr])) * n_groups + 1e-9).astype(int)
        side = np.full(n_groups, -1, dtype=np.int64)
        for s, (lo, hi) in enumerate(itertools.pairwise(cuts)):
            side[order[lo:hi]] = s
        sample_side = side[group]
        return [self.subset(np.nonzero(sample_side == s)[0]) for s in range(len(fr))]


class StoreDataset(SampleDataset):
    """Samples of one or several rasterkit stores, concatenated (see the module doc).

    Args:
        stores: store paths/URLs or opened :class:`~rasterkit.store.Store` objects.
        indices: global indices (over the concatenated stores) this dataset exposes, in
            order; default all.

    Targets and metadata (``future_xy``, ``future_valid`` and :data:`META_FIELDS`,
    about 0.7 KB per sample) are read once per store on first use and shared by
    subsets; rasters are read on demand.
    """

    def __init__(
        self,
        stores: StoreLike | Sequence[StoreLike],
        indices: Sequence[int] | np.ndarray | None = None,
        *,
        _fields: dict[str, np.ndarray] | None = None,
    ) -> None:
        self.stores = as_stores(stores)
        if not self.stores:
            raise ValueError("at least one store is needed")
        shapes = {s.raster_shape for s in self.stores}
        if len(shapes) != 1:
            raise ValueError(f"stores have different raster shapes: {sorted(shapes)}")
        names = {tuple(s.channel_names) for s in self.stores}
        if len(names) != 1:
            raise ValueError("stores have different raster channels; they cannot be mixed")
        sizes = [len(s) for s in self.stores]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.total = int(self.offsets[-1])
        self.indices = self._check_indices(indices)
        self._fields = _fields
        self.rasters = StoreRasters(self.stores, self.offsets, self.raster_shape)

    # -- description

    @property
    def raster_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of every raster."""
        return self.stores[0].raster_shape

    @property
    def channel_names(self) -> list[str]:
        """Raster channel names."""
        return self.stores[0].channel_names

    @property
    def raster_spec(self) -> dict[str, Any]:
        """The raster spec the (first) store was converted with."""
        return self.stores[0].raster_spec

    def __repr__(self) -> str:
        return f"<StoreDataset {len(self)} of {self.total} samples in {len(self.stores)} stores>"

    def provenance(self) -> list[dict[str, Any]]:
        """Per store: url, number of samples and the store's root attributes (what it
        was converted from and how), for run configs."""
        out = []
        for s in self.stores:
            attrs = s.attrs
            attrs.pop("schema", None)
            out.append({"url": s.url, "kind": "store", "n_samples": len(s), "attrs": attrs})
        return out

    def sample_groups(self) -> None:
        """None: a store reads any sample as fast as any other, so there is no grouping."""
        return None

    def _with_indices(self, indices: np.ndarray) -> StoreDataset:
        return StoreDataset(self.stores, indices, _fields=self._fields)

    # -- fields

    @property
    def fields(self) -> dict[str, np.ndarray]:
        """Targets and :data:`META_FIELDS` of *all* samples, by global index."""
        if self._fields is None:
            parts: dict[str, list[np.ndarray]] = {k: [] for k in (*_TARGET_FIELDS, *META_FIELDS)}
            for s in self.stores:
                # A pickled copy has no caches, so the store's own cache of every small
                # field is not kept alive beside ours.
                fresh = pickle.loads(pickle.dumps(s))
                sf = fresh.sample_fields
                for k in parts:
                    parts[k].append(sf[k])
                del fresh, sf
            self._fields = {k: np.concatenate(v) for k, v in parts.items()}
        return self._fields


def __getattr__(name: str) -> Any:
    """``MotionDataset``, the earlier name of :class:`StoreDataset`: still importable,
    with a :class:`DeprecationWarning`."""
    if name == "MotionDataset":
        import warnings

        warnings.warn(
            "motioncnn_model.dataset.MotionDataset is now StoreDataset (beside ShardDataset)",
            DeprecationWarning,
            stacklevel=2,
        )
        return StoreDataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
