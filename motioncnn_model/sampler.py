"""Batches of dataset positions: deterministic, epoch-aware, split across ranks.

:class:`EpochBatchSampler` draws a ``(seed, epoch)``-seeded order (random for stores,
scene-grouped for shards), splits it across ranks and cuts it into batches; ``set_epoch``
resumes at any batch and :meth:`EpochBatchSampler.windows` gives a loader worker's windows.

Specification: docs/model.md, "The loader" (its paragraph "The sampler") and "Order and
shuffling".
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
from torch.utils.data import Sampler

from motioncnn_model.config import DEFAULT_WINDOW

__all__ = ["EpochBatchSampler"]


class EpochBatchSampler(Sampler):
    """Deterministic batches of dataset positions, epoch-aware and rank-split.

    Epoch ``e`` uses the permutation of ``numpy.random.default_rng([seed, e])`` (or the
    identity without ``shuffle``); with ``groups`` the scene-grouped order of the module
    doc (``window`` global batches per shuffle window). With ``drop_last`` (training)
    each rank takes the same number of whole batches (the tail is dropped), without it
    (evaluation) every sample goes to exactly one rank and the last batch may be short.
    Iterating yields the batches of the current epoch from ``start`` (:meth:`set_epoch`).
    """

    def __init__(
        self,
        n: int,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        drop_last: bool = True,
        rank: int = 0,
        world_size: int = 1,
        groups: np.ndarray | None = None,
        window: int = DEFAULT_WINDOW,
    ) -> None:
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"bad rank {rank} of world size {world_size}")
        if window < 1:
            raise ValueError("window must be >= 1")
        self.n = int(n)
        self.batch_size = int(batch_size)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.drop_last = drop_last
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.groups = None if groups is None else np.asarray(groups, np.int64).reshape(-1)
        if self.groups is not None and len(self.groups) != self.n:
            raise ValueError(f"{len(self.groups)} groups for {self.n} samples")
        #: Global batches per window (1 in the random order: a batch is its own window).
        self.window = int(window) if self.groups is not None else 1
        self.epoch = 0
        self.start = 0

    # -- the orders

    def order(self, epoch: int) -> np.ndarray:
        """This rank's sample positions for ``epoch``, in order."""
        if self.groups is not None:
            return np.concatenate([np.zeros(0, np.int64), *self.batches(epoch)])
        if self.shuffle:
            perm = np.random.default_rng([self.seed, int(epoch)]).permutation(self.n)
        else:
            perm = np.arange(self.n)
        mine = perm[self.rank :: self.world_size]
        if self.drop_last:
            per_rank = self.n // self.world_size
            mine = mine[: per_rank - per_rank % self.batch_size]
        return mine

    def grouped_order(self, epoch: int) -> np.ndarray:
        """The scene-grouped order of all samples for ``epoch`` (every rank's): scenes
        permuted, samples shuffled within windows, each global batch sorted by scene."""
        assert self.groups is not None
        n, g = self.n, self.batch_size * self.world_size
        if not self.shuffle:  # dataset order: already scene after scene
            return np.arange(n, dtype=np.int64)
        rng = np.random.default_rng([self.seed, int(epoch), 0x5CE9E])
        scenes, scene_of = np.unique(self.groups, return_inverse=True)
        rank_of_scene = np.empty(len(scenes), np.int64)
        rank_of_scene[rng.permutation(len(scenes))] = np.arange(len(scenes))
        scene_rank = rank_of_scene[scene_of]  # the place of each sample's scene
        listed = np.lexsort((np.arange(n), scene_rank))  # scene after scene
        key = rng.random(n)
        slot = np.arange(n) // (self.window * g)
        shuffled = listed[np.lexsort((key[listed], slot))]  # within windows
        batch = np.arange(n) // g
        return shuffled[np.lexsort((shuffled, scene_rank[shuffled], batch))]  # by scene

    def batches(self, epoch: int) -> list[np.ndarray]:
        """This rank's batches for ``epoch``."""
        b = self.batch_size
        if self.groups is None:
            mine = self.order(epoch)
            return [mine[i : i + b] for i in range(0, len(mine), b)]
        order = self.grouped_order(epoch)
        g = b * self.world_size
        out = []
        for k in range(self.batches_per_epoch()):
            lo = k * g + self.rank * b
            out.append(order[lo : min(lo + b, (k + 1) * g, self.n)])
        return out

    def batches_per_epoch(self) -> int:
        """Number of batches of one epoch on this rank."""
        if self.drop_last:
            return (self.n // self.world_size) // self.batch_size
        if self.groups is None:
            mine = len(range(self.rank, self.n, self.world_size))
            return -(-mine // self.batch_size)
        g = self.batch_size * self.world_size
        return self.n // g + (1 if self.n % g > self.rank * self.batch_size else 0)

    def windows(self, epoch: int, start: int = 0) -> list[list[np.ndarray]]:
        """This rank's batches for ``epoch`` from batch ``start``, in windows of
        :attr:`window` consecutive batches (counted from the epoch's first batch, so the
        first window of a resumed epoch may be short): what one loader worker renders
        at once."""
        batches = self.batches(epoch)
        out: list[list[np.ndarray]] = []
        for k in range(start, len(batches)):
            if not out or k % self.window == 0:
                out.append([])
            out[-1].append(batches[k])
        return out

    # -- position in the epoch

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Iterate epoch ``epoch`` from its batch ``start`` next."""
        self.epoch = int(epoch)
        self.start = int(start)

    def __iter__(self) -> Iterator[list[int]]:
        for batch in self.batches(self.epoch)[self.start :]:
            yield batch.tolist()

    def __len__(self) -> int:
        return max(self.batches_per_epoch() - self.start, 0)

    def state_dict(self) -> dict[str, int]:
        """Epoch and start batch (what :meth:`set_epoch` takes)."""
        return {"epoch": self.epoch, "start": self.start, "seed": self.seed}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Restore :meth:`state_dict` (the seed must match)."""
        if int(state.get("seed", self.seed)) != self.seed:
            raise ValueError(f"sampler seed {state['seed']} saved, {self.seed} now")
        self.set_epoch(int(state["epoch"]), int(state["start"]))
