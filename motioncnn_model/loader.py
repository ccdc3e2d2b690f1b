"""The batch loader: batches of a dataset delivered on the training device.

:class:`BatchLoader` iterates an :class:`~motioncnn_model.sampler.EpochBatchSampler`'s
batches of a :class:`~motioncnn_model.dataset.SampleDataset` (stores, or TFRecord shards
rasterized by the workers) and yields them on the target device, with the input
transpose and augmentation of the run. What a batch holds, how rasters travel
(``transport``), the authors' transpose and the augmentation are specified in
docs/model.md ("The loader", "Augmentation that a store cannot give"); the transports
are profiled with ``benchmarks/loader.py`` (figures in docs/performance.md).
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import DataLoader

from motioncnn_model.augment import MIRROR_STREAM, FrameAugment, uniform
from motioncnn_model.dataset import SampleDataset
from motioncnn_model.sampler import EpochBatchSampler
from motioncnn_model.transport import (
    SharedRing,
    WorkerSource,
    WorkItems,
    pack_masks,
    unpack_masks,
)

__all__ = ["TRANSPORTS", "BatchLoader", "pack_masks", "resolve_device", "unpack_masks"]

TRANSPORTS = ("auto", "compressed", "packed", "raw")
#: The per-sample fields a batch carries besides the raster (the frame's own where it moved).
_FRAME_KEYS = ("future_xy", "future_valid", "current_xy", "yaw")
Transport = Literal["auto", "compressed", "packed", "raw"]


def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """``"auto"`` (or None): CUDA if available, else CPU; anything else as given, checked:
    a ``ValueError`` says why a name is not a device or a CUDA device is not here."""
    if device is None or (isinstance(device, str) and device == "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r}: give cpu, cuda, cuda:N or auto") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
            raise ValueError(
                f"device {device!r}: no CUDA GPU is available (torch {torch.__version__}, "
                f"{build}); use --device cpu or auto"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA GPU(s)"
            )
    return dev


class _HostBuffers:
    """Reused host raster buffers (fresh 60 MB arrays cost as much in page faults as
    decoding into them). ``acquire`` blocks while ``cap`` buffers are in use."""

    def __init__(self, shape: tuple[int, ...], cap: int) -> None:
        self.shape = shape
        self.cap = cap
        self._all: list[np.ndarray] = []
        self._free: queue.SimpleQueue[np.ndarray] = queue.SimpleQueue()

    def reset(self) -> None:
        """Mark every buffer free (a new iteration: earlier batches are superseded)."""
        self._free = queue.SimpleQueue()
        for buf in self._all:
            self._free.put(buf)

    def acquire(self, stop: threading.Event | None = None) -> np.ndarray:
        while True:
            try:
                return self._free.get_nowait()
            except queue.Empty:
                pass
            if len(self._all) < self.cap:
                buf = np.empty(self.shape, np.uint8)
                self._all.append(buf)
                return buf
            try:
                return self._free.get(timeout=0.05)
            except queue.Empty:
                if stop is not None and stop.is_set():
                    raise _Stopped from None

    def release(self, buf: np.ndarray | None) -> None:
        if buf is not None:
            self._free.put(buf)


class _Stopped(Exception):
    pass


def _identity(x: Any) -> Any:
    return x


def _worker_init(_: int) -> None:
    """A loader worker: one thread, and a session of its own.

    torchrun stops its workers with ``os.killpg`` (SIGTERM, SIGINT), and a terminal's
    Ctrl-C or ``kill -TERM -PGID`` also reach the whole process group: a DataLoader
    worker would die of such a signal at once, and the trainer, which stops at the end
    of the step and saves, would fail on the dead worker instead. Outside the group the
    workers only hear from the trainer, which shuts them down when it stops (and they
    exit by themselves if it dies).
    """
    torch.set_num_threads(1)
    with contextlib.suppress(OSError):
        os.setsid()


class _End:
    pass


class _Failed:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


class BatchLoader:
    """Batches of ``sampler`` from ``dataset``, delivered on ``device`` (see docs/model.md).

    Args:
        dataset: the samples.
        sampler: batches of positions; iterating the loader runs the sampler's current
            epoch from its start batch (``sampler.set_epoch(epoch, start)``).
        device: where batches go (``"auto"``: CUDA if available).
        num_workers: DataLoader worker processes (0: read in this process).
        transport: ``"auto"`` (the rasters' choice: for stores compressed chunks where
            every store supports it, else packed; for shards raw), ``"compressed"``,
            ``"packed"`` or ``"raw"`` (docs/model.md, "The loader").
        decode_threads: threads decoding compressed chunks in this process
            (default ``min(4, CPUs)``).
        prefetch: batches prepared ahead (per worker, and in this process).
        pin_memory: page-locked host buffers (default: on for CUDA).
        normalize: deliver ``raster`` as float32 ``/ 255`` (default) or as uint8.
        transpose_hw: deliver (C, W, H) like the authors' code (default off).
        channels_last: channels-last memory format for the float raster (GPU).
        mirror_p: probability of the mirror augmentation (default 0: off).
        rotate_deg, shift_m: the largest turn (degrees) and shift (metres per axis) of
            each sample's agent frame (default 0: off; shard input only).
        seed: seed of the augmentation draws.
        background: prepare host batches in a background thread (default on).
        reuse_buffers: decode into a few reused host buffers instead of fresh ones
            (fresh 60 MB buffers cost as much in page faults as the decoding). Default:
            on wherever the delivered batch does not alias the buffer (GPU, or float
            output). With ``normalize=False`` on the CPU, ``True`` makes each yielded
            raster valid only until the next batch is requested.
        timeout: DataLoader timeout (s) for a worker batch; 0 waits forever.
        multiprocessing_context: e.g. ``"spawn"``; default the platform's.

    Yields dicts: ``raster`` (B, C, H, W), ``future_xy`` (B, 80, 2), ``future_valid``
    (B, 80) on the device; ``index`` (B,) int64 global indices, ``current_xy`` (B, 2) and
    ``yaw`` (B,) float32 (each sample's agent frame: ``world = R(yaw) local +
    current_xy``) on the CPU.
    """

    def __init__(
        self,
        dataset: SampleDataset,
        sampler: EpochBatchSampler,
        *,
        device: str | torch.device = "auto",
        num_workers: int = 0,
        transport: Transport = "auto",
        decode_threads: int | None = None,
        prefetch: int = 2,
        pin_memory: bool | None = None,
        normalize: bool = True,
        transpose_hw: bool = False,
        channels_last: bool = False,
        mirror_p: float = 0.0,
        rotate_deg: float = 0.0,
        shift_m: float = 0.0,
        seed: int = 0,
        background: bool = True,
        reuse_buffers: bool | None = None,
        timeout: float = 0,
        multiprocessing_context: str | None = None,
    ) -> None:
        if transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}, got {transport!r}")
        if not 0.0 <= mirror_p <= 1.0:
            raise ValueError("mirror_p must be in [0, 1]")
        self.dataset = dataset
        self.sampler = sampler
        self.device = resolve_device(device)
        self.num_workers = int(num_workers)
        if transport == "auto":
            transport = dataset.rasters.auto_transport(self.num_workers)  # type: ignore[assignment]
        elif transport == "compressed" and not dataset.rasters.compressed_supported():
            raise ValueError("these rasters cannot travel as compressed chunks; use 'packed'")
        self.transport: str = transport
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        self.decode_threads = max(1, int(decode_threads or min(4, cpus)))
        self.prefetch = max(1, int(prefetch))
        self.pin_memory = self.device.type == "cuda" if pin_memory is None else bool(pin_memory)
        self.normalize = normalize
        self.transpose_hw = transpose_hw
        self.channels_last = channels_last
        self.mirror_p = float(mirror_p)
        self.seed = int(seed)
        self.background = background
        if self.mirror_p > 0:
            _check_mirror(dataset)
        dataset.fields  # noqa: B018 - load targets before workers fork (shared copy-on-write)
        augment = FrameAugment(rotate_deg, shift_m, self.seed)
        self._loader = self._data_loader(augment, timeout, multiprocessing_context)
        self._pool: ThreadPoolExecutor | None = None
        aliased = self.device.type == "cpu" and not normalize
        if reuse_buffers is None:
            reuse_buffers = not aliased
        # Pinned host memory comes from torch's caching host allocator (already reused,
        # and safe with asynchronous copies); other host buffers from this pool.
        self._deferred_release = aliased
        self._buffers: _HostBuffers | None = None
        if reuse_buffers and not self.pin_memory:
            shape = (sampler.batch_size, *dataset.raster_shape)
            self._buffers = _HostBuffers(shape, self.prefetch + 2)

    def _data_loader(
        self, augment: FrameAugment, timeout: float, context: str | None
    ) -> DataLoader:
        """The DataLoader whose workers turn work items (windows of the sampler's
        batches) into raster payloads, drawing from moved frames if ``augment`` is on."""
        rasters = self.dataset.rasters
        if augment.enabled:
            rasters = rasters.augmented(augment)
        workers = self.num_workers
        # A worker holds a window of batches per work item: prefetch about `prefetch`
        # batches per worker, in whole windows.
        items = max(1, -(-self.prefetch // self.sampler.window))
        self._ring: SharedRing | None = None
        if self.transport == "raw":  # per worker: its items in flight, one in this process
            window = self.sampler.window * self.sampler.batch_size
            self._ring = SharedRing(workers, items + 1, window, self.dataset.raster_shape)
        self._source = WorkerSource(rasters, self.dataset.indices, self.transport, self._ring)
        return DataLoader(
            self._source,
            sampler=WorkItems(self.sampler),
            batch_size=None,
            num_workers=workers,
            collate_fn=_identity,
            pin_memory=False,
            prefetch_factor=items if workers else None,
            persistent_workers=workers > 0,
            timeout=timeout,
            worker_init_fn=_worker_init if workers else None,
            multiprocessing_context=context if workers else None,
        )

    def __len__(self) -> int:
        return len(self.sampler)

    def __repr__(self) -> str:
        return (
            f"<BatchLoader {len(self)} batches to {self.device}, {self.num_workers} workers, "
            f"transport {self.transport}>"
        )

    def close(self) -> None:
        """Stop the decode threads and worker processes (iterating again restarts them)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        it = getattr(self._loader, "_iterator", None)
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()
        self._loader._iterator = None

    # -- host side

    def _host_raster(self, b: int, stop: threading.Event | None) -> tuple[Any, np.ndarray]:
        """A (pooled or pinned) host buffer for ``b`` rasters: (handle, numpy view)."""
        shape = (b, *self.dataset.raster_shape)
        if self._buffers is not None and b <= self._buffers.shape[0]:
            buf = self._buffers.acquire(stop)
            return buf, buf[:b]
        t = torch.empty(shape, dtype=torch.uint8, pin_memory=self.pin_memory)
        return None, t.numpy()

    def _host(self, payload: dict[str, Any], stop: threading.Event | None = None) -> dict[str, Any]:
        """Payload from the DataLoader -> host tensors ready for the device."""
        if payload["kind"] == "error":  # a worker's input error, raised as it was
            raise payload["error"]
        gidx = payload["index"]
        f = self.dataset.fields
        # Targets seen from moved frames (augmentation) come with the payload.
        t = payload.get("targets") or {k: f[k][gidx] for k in _FRAME_KEYS}
        out: dict[str, Any] = {
            "index": torch.from_numpy(np.asarray(gidx, dtype=np.int64)),
            **{k: torch.from_numpy(np.ascontiguousarray(t[k])) for k in _FRAME_KEYS},
            "buffer": None,
        }
        kind = payload["kind"]
        if kind == "compressed":
            handle, view = self._host_raster(len(gidx), stop)
            if self._pool is None and self.decode_threads > 1:
                self._pool = ThreadPoolExecutor(self.decode_threads, "motioncnn-decode")
            self.dataset.rasters.decode_compressed(payload, view, self._pool, self.decode_threads)
            out["raster"], out["buffer"] = torch.from_numpy(view), handle
        elif kind == "packed" and self.device.type == "cpu":
            handle, view = self._host_raster(len(gidx), stop)
            out["raster"], out["buffer"] = unpack_masks(payload, "cpu", out=view), handle
        elif kind == "packed":
            packed = dict(payload)
            if self.pin_memory:
                packed["bits"] = packed["bits"].pin_memory()
                packed["dense"] = packed["dense"].pin_memory()
            out["packed"] = packed
        else:  # raw, in a ring buffer of the worker's: copied here, then released
            handle, view = self._host_raster(len(gidx), stop)
            view[...] = payload["raster"].numpy()
            out["raster"], out["buffer"] = torch.from_numpy(view), handle
            if "release" in payload and self._ring is not None:
                self._ring.release(payload["release"], payload["raster"])
        if self.pin_memory:
            out["future_xy"] = out["future_xy"].pin_memory()
            out["future_valid"] = out["future_valid"].pin_memory()
        return out

    # -- device side

    def _finish(self, host: dict[str, Any]) -> dict[str, Any]:
        dev = self.device
        nb = dev.type == "cuda" and self.pin_memory
        if "packed" in host:
            raster = unpack_masks(host["packed"], dev)
        else:
            raster = host["raster"].to(dev, non_blocking=nb)
        xy = host["future_xy"].to(dev, non_blocking=nb)
        valid = host["future_valid"].to(dev, non_blocking=nb)
        if self.mirror_p > 0:
            raster, xy = self._mirror(raster, xy, host["index"])
        if self.transpose_hw:
            raster = raster.transpose(-1, -2)
        if self.normalize:
            fmt = torch.channels_last if self.channels_last else torch.contiguous_format
            raster = raster.to(dtype=torch.float32, memory_format=fmt).div_(255.0)
        elif self.channels_last:
            raster = raster.contiguous(memory_format=torch.channels_last)
        if self._buffers is not None and not self._deferred_release:
            # the device copy (synchronous from pageable memory) or the float
            # conversion no longer needs the host buffer
            self._buffers.release(host["buffer"])
        return {
            "raster": raster,
            "future_xy": xy,
            "future_valid": valid,
            "index": host["index"],
            "current_xy": host["current_xy"],
            "yaw": host["yaw"],
        }

    def _mirror(
        self, raster: torch.Tensor, xy: torch.Tensor, index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        coin = uniform(self.seed, self.sampler.epoch, index.numpy(), MIRROR_STREAM)
        flip = torch.from_numpy(coin < self.mirror_p).to(raster.device)
        raster = torch.where(flip[:, None, None, None], raster.flip(-2), raster)
        sign = torch.where(flip, -1.0, 1.0).to(xy.dtype)
        xy = torch.stack([xy[..., 0], xy[..., 1] * sign[:, None]], dim=-1)
        return raster, xy

    # -- iteration

    def __iter__(self) -> Iterator[dict[str, Any]]:
        if self._buffers is not None:
            self._buffers.reset()
        it = iter(self._loader)
        held: list[Any] = []  # the buffer of the batch the consumer holds (deferred release)

        def deliver(host: dict[str, Any]) -> dict[str, Any]:
            if self._deferred_release and self._buffers is not None:
                for buf in held:
                    self._buffers.release(buf)
                held[:] = [host["buffer"]]
            return self._finish(host)

        if not self.background:
            for payloads in it:
                for payload in payloads:
                    yield deliver(self._host(payload))
            return
        q: queue.Queue[Any] = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()

        def put(item: Any) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.05)
                    return True
                except queue.Full:
                    continue
            return False

        def produce() -> None:
            try:
                for payloads in it:
                    for payload in payloads:
                        if stop.is_set() or not put(self._host(payload, stop)):
                            return
                put(_End())
            except _Stopped:
                return
            except BaseException as exc:
                put(_Failed(exc))

        thread = threading.Thread(target=produce, name="motioncnn-loader", daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if isinstance(item, _End):
                    return
                if isinstance(item, _Failed):
                    raise item.exc
                yield deliver(item)
        finally:
            stop.set()
            thread.join()


def _check_mirror(dataset: SampleDataset) -> None:
    spec = dataset.raster_spec
    geometry = spec.get("geometry") or {}
    _, h, _ = dataset.raster_shape
    row = (geometry.get("target_pixel") or [None, None])[1]
    if row is None or abs(2 * float(row) - h) > 1e-6:
        raise ValueError(
            f"mirror augmentation needs the target on the middle row (row {h / 2}); "
            f"this store's target row is {row}"
        )
