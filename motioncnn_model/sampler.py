"""Batches of dataset positions: deterministic, epoch-aware, split across ranks.

:class:`EpochBatchSampler` draws a permutation seeded by ``(seed, epoch)``, splits it
across ``world_size`` ranks like ``DistributedSampler`` (rank ``r`` takes every
``world_size``-th sample) and cuts it into batches. ``set_epoch(epoch, start=k)``
resumes at batch ``k`` of an epoch, so training continues exactly where a checkpoint
was.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
from torch.utils.data import Sampler

__all__ = ["EpochBatchSampler"]


class EpochBatchSampler(Sampler):
    """Deterministic batches of dataset positions, epoch-aware and rank-split.

    Epoch ``e`` uses the permutation of ``numpy.random.default_rng([seed, e])`` (or the
    identity without ``shuffle``). Rank ``r`` of ``world_size`` takes every
    ``world_size``-th sample of it starting at ``r``; with ``drop_last`` (training) each
    rank takes the same number of whole batches (the tail is dropped), without it
    (evaluation) every sample goes to exactly one rank and the last batch may be short.
    Iterating yields the batches of the current epoch from ``start``
    (:meth:`set_epoch`).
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
    ) -> None:
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"bad rank {rank} of world size {world_size}")
        self.n = int(n)
        self.batch_size = int(batch_size)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.drop_last = drop_last
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.epoch = 0
        self.start = 0

    def order(self, epoch: int) -> np.ndarray:
        """This rank's sample positions for ``epoch``, in order."""
        if self.shuffle:
            perm = np.random.default_rng([self.seed, int(epoch)]).permutation(self.n)
        else:
            perm = np.arange(self.n)
        mine = perm[self.rank :: self.world_size]
        if self.drop_last:
            per_rank = self.n // self.world_size
            mine = mine[: per_rank - per_rank % self.batch_size]
        return mine

    def batches(self, epoch: int) -> list[np.ndarray]:
        """This rank's batches for ``epoch``."""
        mine = self.order(epoch)
        b = self.batch_size
        return [mine[i : i + b] for i in range(0, len(mine), b)]

    def batches_per_epoch(self) -> int:
        """Number of batches of one epoch on this rank."""
        if self.drop_last:
            return (self.n // self.world_size) // self.batch_size
        mine = len(range(self.rank, self.n, self.world_size))
        return -(-mine // self.batch_size)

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
