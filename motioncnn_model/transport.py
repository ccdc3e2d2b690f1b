"""How rasters travel from the loader's workers to the main process.

A :class:`~motioncnn_model.loader.BatchLoader`'s DataLoader runs a :class:`WorkerSource`
over :class:`WorkItems`, in one of three transports: ``compressed``, ``packed``
(:func:`pack_masks`, :func:`unpack_masks`, :func:`unpack_masks_torch`) or ``raw``
(shared memory, :class:`SharedRing`).

Specification: docs/model.md, "The loader".
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from motioncnn_model.dataset import RasterSource
from motioncnn_model.sampler import EpochBatchSampler
from rasterkit.errors import RasterkitError

__all__ = [
    "SharedRing",
    "WorkItems",
    "WorkerSource",
    "pack_masks",
    "unpack_masks",
    "unpack_masks_torch",
]


def pack_masks(raster: np.ndarray, scratch: np.ndarray | None = None) -> dict[str, Any]:
    """Bit-pack the channels of ``raster`` (B, C, H, W) uint8 that hold only 0 and 255
    in this batch; the others stay dense. Lossless: :func:`unpack_masks` inverts it.
    ``scratch`` (same size, uint8) avoids allocating a temporary."""
    b, c, h, w = raster.shape
    flat = raster.reshape(b, c, h * w)
    if b:
        tmp = scratch.reshape(-1)[: flat.size].reshape(flat.shape) if scratch is not None else None
        # v - 1 (mod 256) is >= 254 exactly for v in {0, 255}.
        low = np.subtract(flat, np.uint8(1), out=tmp).min(axis=2).min(axis=0)
    else:
        low = np.zeros(c, np.uint8)
    binary = low >= 254
    bits_ch = np.nonzero(binary)[0]
    dense_ch = np.nonzero(~binary)[0]
    bits = np.empty((b, len(bits_ch), -(-h * w // 8)), np.uint8)
    for n, ch in enumerate(bits_ch.tolist()):
        bits[:, n] = np.packbits(flat[:, ch], axis=-1)
    return {
        "shape": (b, c, h, w),
        "bits_ch": bits_ch,
        "dense_ch": dense_ch,
        "bits": torch.from_numpy(bits),
        "dense": torch.from_numpy(np.ascontiguousarray(raster[:, dense_ch])),
    }


def unpack_masks(
    packed: Mapping[str, Any], device: torch.device | str = "cpu", out: np.ndarray | None = None
) -> torch.Tensor:
    """The uint8 (B, C, H, W) raster of :func:`pack_masks` output, built on ``device``
    (on a GPU the unpacking runs there; pinned inputs are copied asynchronously). On the
    CPU it is written into ``out`` if given."""
    device = torch.device(device)
    b, c, h, w = packed["shape"]
    bits_ch, dense_ch = packed["bits_ch"], packed["dense_ch"]
    if device.type == "cpu":
        if out is None:
            out = np.empty((b, c, h, w), np.uint8)
        if len(dense_ch):
            out[:, dense_ch] = packed["dense"].numpy()
        if len(bits_ch):
            u = np.unpackbits(packed["bits"].numpy(), axis=-1, count=h * w)
            np.negative(u, out=u)  # 1 -> 255
            out[:, bits_ch] = u.reshape(b, len(bits_ch), h, w)
        return torch.from_numpy(out)
    return unpack_masks_torch(packed, device)


def unpack_masks_torch(packed: Mapping[str, Any], device: torch.device) -> torch.Tensor:
    """:func:`unpack_masks` with torch ops on ``device`` (the GPU path)."""
    b, c, h, w = packed["shape"]
    bits_ch, dense_ch = packed["bits_ch"], packed["dense_ch"]
    nb = device.type == "cuda"
    out_t = torch.empty((b, c, h, w), dtype=torch.uint8, device=device)
    if len(dense_ch):
        index = torch.as_tensor(dense_ch, device=device)
        out_t[:, index] = packed["dense"].to(device, non_blocking=nb)
    if len(bits_ch):
        bits = packed["bits"].to(device, non_blocking=nb)
        shifts = torch.arange(7, -1, -1, dtype=torch.uint8, device=device)
        u = (bits.unsqueeze(-1) >> shifts).bitwise_and_(1).mul_(255)
        u = u.reshape(b, len(bits_ch), -1)[..., : h * w].reshape(b, len(bits_ch), h, w)
        out_t[:, torch.as_tensor(bits_ch, device=device)] = u
    return out_t


class WorkItems(Sampler):
    """What the DataLoader hands its workers: ``(epoch, [batch, ...])``, one window of
    the sampler's current epoch at a time, from its start batch."""

    def __init__(self, sampler: EpochBatchSampler) -> None:
        self.sampler = sampler

    def __iter__(self) -> Iterator[tuple[int, list[list[int]]]]:
        s = self.sampler
        for window in s.windows(s.epoch, s.start):
            yield s.epoch, [b.tolist() for b in window]

    def __len__(self) -> int:
        return len(self.sampler.windows(self.sampler.epoch, self.sampler.start))


class WorkerSource(Dataset):
    """What the DataLoader (and its workers) run: one work item (a window of batches of
    dataset positions) -> one raster payload per batch for the main process."""

    def __init__(
        self,
        rasters: RasterSource,
        indices: np.ndarray,
        transport: str,
        ring: SharedRing | None = None,
    ):
        self.rasters = rasters
        self.indices = indices
        self.transport = transport
        self.ring = ring  # the raw transport's buffers
        self._buffers: tuple[np.ndarray, np.ndarray] | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_buffers": None}

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, item: tuple[int, list[list[int]]]) -> list[dict[str, Any]]:
        epoch, batches = item
        gidx = [self.indices[np.asarray(b, dtype=np.int64)] for b in batches]
        try:
            return self._payloads(epoch, gidx)
        except RasterkitError as exc:  # bad input (e.g. a corrupt shard record): say so
            return [{"kind": "error", "index": gidx[0], "error": exc}]

    def _payloads(self, epoch: int, gidx: list[np.ndarray]) -> list[dict[str, Any]]:
        if self.transport == "compressed":
            return [
                {"kind": "compressed", "index": g, **self.rasters.fetch_compressed(g)} for g in gidx
            ]
        # All batches of the window are read in one call (a shard source parses each
        # scene once), into one array: a ring buffer for raw (the main process releases
        # it), else reused buffers (only the packed copy leaves).
        every = np.concatenate(gidx)
        shape = (len(every), *self.rasters.shape)
        if self.transport == "raw":
            assert self.ring is not None
            shared, token = self.ring.take(len(every))
            raster = shared.numpy()
        else:
            if self._buffers is None or self._buffers[0].shape[0] < shape[0]:
                self._buffers = (np.empty(shape, np.uint8), np.empty(shape, np.uint8))
            raster = self._buffers[0][: shape[0]]
        targets = self.rasters.read(every, raster, epoch)
        out, lo = [], 0
        for g in gidx:
            hi = lo + len(g)
            payload: dict[str, Any] = {"kind": self.transport, "index": g}
            if targets is not None:
                payload["targets"] = {k: v[lo:hi] for k, v in targets.items()}
            if self.transport == "raw":
                payload["raster"] = shared[lo:hi]
            else:
                payload.update(pack_masks(raster[lo:hi], self._buffers[1][lo:hi]))
            out.append(payload)
            lo = hi
        if self.transport == "raw":
            out[-1]["release"] = token  # after the window's last batch is copied
        return out


class SharedRing:
    """A few reused raster buffers per worker for the ``raw`` transport, and the marks
    by which the main process says which of them it is done with.

    A worker :meth:`take`-s the next of its ``slots`` buffers (``capacity`` rasters of
    ``shape``), reusing it if the main process :meth:`release`-d what was last sent in
    it, else making a new one (never waiting: a buffer the main process still holds, or
    one whose payload was dropped, is simply replaced). In a worker the buffers are
    shared memory; in the main process itself (no workers) plain memory. The marks are
    one shared int64 tensor, made before the workers start; the buffers are made in
    each process.
    """

    def __init__(self, workers: int, slots: int, capacity: int, shape: tuple[int, ...]):
        self.slots, self.capacity, self.shape = int(slots), int(capacity), tuple(shape)
        self.released = torch.full((max(1, workers), self.slots), -1, dtype=torch.int64)
        if workers:
            self.released.share_memory_()
        self._reset()

    def _reset(self) -> None:
        self._ring: list[tuple[torch.Tensor, int] | None] = [None] * self.slots
        self._sent = 0
        self._kept: dict[tuple[int, int], Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {
            k: v
            for k, v in self.__dict__.items()
            if k in ("slots", "capacity", "shape", "released")
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reset()

    def take(self, n: int) -> tuple[torch.Tensor, tuple[int, int, int]]:
        """A buffer for ``n`` rasters and the token to :meth:`release` it with."""
        info = torch.utils.data.get_worker_info()
        worker = 0 if info is None else info.id
        slot = self._sent % self.slots
        self._sent += 1
        held = self._ring[slot]
        fits = held is not None and held[0].shape[0] >= n
        if fits and int(self.released[worker, slot]) == held[1]:
            buf = held[0]
        else:
            buf = _new_buffer((max(n, self.capacity), *self.shape), shared=info is not None)
        self._ring[slot] = (buf, self._sent)
        return buf[:n], (worker, slot, self._sent)

    def release(self, token: tuple[int, int, int], raster: torch.Tensor) -> None:
        """The main process is done with the buffer ``raster`` came in: the worker may
        draw into it again. Its memory stays mapped here, so that it is not mapped
        again when it comes back."""
        worker, slot, sent = token
        self._kept[(worker, slot)] = raster.untyped_storage()
        self.released[worker, slot] = sent


def _new_buffer(shape: tuple[int, ...], shared: bool) -> torch.Tensor:
    """A new uint8 tensor: in shared memory from the start in a worker (as torch's
    ``default_collate`` makes its batches: sending it sends a handle, no copy), else
    numpy memory (which asks for huge pages)."""
    if not shared:
        return torch.from_numpy(np.empty(shape, np.uint8))
    empty = torch.empty(0, dtype=torch.uint8)
    storage = empty._typed_storage()._new_shared(math.prod(shape), device="cpu")
    return empty.new(storage).resize_(shape)
