"""Training MotionCNN: the paper's recipe, resumable to the bit, ready for DDP.

Defaults (the paper / the authors' code): backbone ``xception71``, batch 48, AdamW with
lr 1e-3 and weight decay 1e-2, ``CosineAnnealingWarmRestarts(T_0=11350, T_mult=1,
eta_min=1e-5)`` stepped every iteration, 340,500 iterations (their 60 "epochs" of 1/8
of the training set), the loss of :func:`motioncnn_model.loss.mixture_nll` with the
authors' unnormalised sum. On CUDA: bf16 autocast and channels-last (both on by
default there), optional ``torch.compile``; on a CPU everything runs in float32.

A run directory holds::

    config.json     every option, the resolved values (steps, device, ...), versions,
                    and the provenance (root attributes) of every store used
    metrics.jsonl   one JSON object per line: {"kind": "train", "step", "loss", "lr",
                    "samples_per_s", ...} every ``log_every`` steps, {"kind": "val",
                    "step", "loss", "min_ade", "min_fde", "n"} at each validation
    last.pt         the latest checkpoint (see motioncnn_model.checkpoint)
    best.pt         the checkpoint with the lowest validation loss so far
    tb/             TensorBoard events, if tensorboard is installed

Checkpoints are written atomically (a kill at any moment leaves the previous one
intact), every ``checkpoint_every`` steps, after each validation, at the end, and on
SIGTERM or Ctrl-C. ``resume=True`` restores model, optimizer, scheduler, the sampler's
epoch and batch, and the torch/numpy/python RNG states: N steps in one go and N/2 + N/2
with a restart in between give the same weights. Metrics lines logged after the
checkpoint by a killed run are dropped on resume.

DDP (``torchrun --nproc_per_node N -m motioncnn_model.train ...`` or ``torchrun
--nproc_per_node N --no-python motioncnn train --ddp ...``): :func:`distributed`
initialises the default process group from torchrun's environment (``nccl`` on CUDA,
``gloo`` on a CPU; each rank on ``cuda:LOCAL_RANK``) and destroys it on exit and on
errors; a :class:`Trainer` created inside it trains a
:class:`~torch.nn.parallel.DistributedDataParallel` model:

* ``batch_size`` is **per rank** (the torch convention): the global batch is
  ``batch_size x world_size``. Every rank reads the stores itself; the sampler gives
  rank ``r`` every ``world_size``-th sample of the epoch's permutation, so the global
  batch ``k`` is exactly the single-process batch ``k`` of ``batch_size x world_size``
  samples (and gradients are averaged, so the step is the same up to rounding).
* Only rank 0 writes (config.json, metrics.jsonl, TensorBoard, checkpoints) and shows
  progress. The logged training loss is the mean over all ranks.
* Validation is split across ranks (every sample exactly once) with rank 0's buffers
  (e.g. batch-norm statistics) broadcast first, and the sums are all-reduced: every rank
  gets the metrics of the model that rank 0 saves.
* Each rank draws from its own RNG streams (seeded by ``(seed, rank)`` after the model
  is built). A checkpoint holds every rank's RNG state (``rng_ranks``, gathered to
  rank 0; ``rng`` is rank 0's) and ``world_size``; on resume each rank restores its own,
  and a checkpoint only resumes with the same world size. Checkpoint writes are
  synchronised: the gather before, a barrier after.
* SIGTERM (what torchrun forwards when it is stopped) and, under DDP, SIGINT request a
  stop; the ranks agree on it after every step (a one-element all-reduce on a gloo
  group), so they all stop, and save, at the same step. torchrun signals each rank's
  whole process group, so the loaders' worker processes start sessions of their own
  (they would die of the signal, and the rank with them, before the step ended).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import platform
import random
import signal
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from motioncnn_model.checkpoint import (
    CHECKPOINT_FORMAT,
    atomic_link,
    atomic_save,
    atomic_write_bytes,
    load_checkpoint,
    rng_state,
    set_rng_state,
)
from motioncnn_model.dataset import MotionDataset
from motioncnn_model.loader import BatchLoader, resolve_device
from motioncnn_model.loss import mixture_nll
from motioncnn_model.model import MotionCNN, import_timm
from motioncnn_model.sampler import EpochBatchSampler

__all__ = [
    "DEFAULT_STEPS",
    "FIXED_ON_RESUME",
    "TORCHRUN_ENV",
    "TrainConfig",
    "Trainer",
    "distributed",
    "evaluate",
    "launched_by_torchrun",
    "main",
    "train",
]

#: The paper's schedule length: 60 epochs of 5,675 iterations (1/8 of WOMD, batch 48).
DEFAULT_STEPS = 340_500
N_FUTURE = 80

#: Options that must not change when a run is resumed (they define what is trained).
FIXED_ON_RESUME = (
    "train",
    "train_fraction",
    "backbone",
    "n_modes",
    "batch_size",
    "lr",
    "weight_decay",
    "t0",
    "t_mult",
    "eta_min",
    "seed",
    "loss_normalize",
    "transpose_hw",
    "mirror_p",
    "grad_clip",
)


@dataclass
class TrainConfig:
    """Every option of a training run (the CLI's options, one to one).

    ``steps`` wins over ``epochs``; with neither, :data:`DEFAULT_STEPS`. ``amp`` and
    ``channels_last`` default to on for CUDA, off otherwise. ``val_every`` /
    ``checkpoint_every`` of 0 mean only at the end. ``val_limit`` validates on a fixed
    random subset of that many samples; ``train_fraction`` trains on a fixed random
    fraction of the training stores.
    """

    train: list[str]
    out: str
    val: list[str] = field(default_factory=list)
    backbone: str = "xception71"
    pretrained: bool = False
    weights: str | None = None
    n_modes: int = 6
    batch_size: int = 48
    lr: float = 1e-3
    weight_decay: float = 1e-2
    t0: int = 11_350
    t_mult: int = 1
    eta_min: float = 1e-5
    steps: int | None = None
    epochs: float | None = None
    val_every: int = 2000
    val_limit: int | None = None
    val_batch_size: int | None = None
    train_fraction: float | None = None
    checkpoint_every: int = 1000
    log_every: int = 50
    workers: int = 4
    transport: str = "auto"
    seed: int = 0
    device: str = "auto"
    amp: bool | None = None
    channels_last: bool | None = None
    compile: bool = False
    loss_normalize: str = "none"
    transpose_hw: bool = False
    mirror_p: float = 0.0
    grad_clip: float | None = None
    tensorboard: bool = True
    progress: bool | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-able options."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Options from :meth:`to_dict` output (unknown keys are ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "torch": torch.__version__}
    out["numpy"] = np.__version__
    try:
        out["timm"] = import_timm().__version__
    except Exception:  # pragma: no cover - reported, not needed
        out["timm"] = "unavailable"
    try:
        from importlib.metadata import version

        out["rasterkit"] = version("rasterkit")
    except Exception:
        out["rasterkit"] = "source"
    return out


def _dist_env() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


#: The variables torchrun (``torch.distributed.run``) sets in every process it starts.
TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")

_NO_TORCHRUN = (
    "DDP needs the environment torchrun sets up ({missing} not set): launch with "
    "`torchrun --nproc_per_node N -m motioncnn_model.train ...` or "
    "`torchrun --nproc_per_node N --no-python motioncnn train --ddp ...`"
)


def launched_by_torchrun() -> bool:
    """Whether this process was started by torchrun (all of :data:`TORCHRUN_ENV` set)."""
    return all(k in os.environ for k in TORCHRUN_ENV)


def _ddp_active() -> bool:
    return dist.is_available() and dist.is_initialized()


@contextlib.contextmanager
def distributed(
    device: str | torch.device = "auto", *, backend: str | None = None
) -> Iterator[torch.device]:
    """Run the block in torchrun's process group; yields this rank's device.

    Initialises the default process group from the environment torchrun sets
    (:data:`TORCHRUN_ENV`, ``init_method="env://"``) with ``backend`` (default ``nccl``
    when ``device`` resolves to CUDA, else ``gloo``); on CUDA the rank's device is
    ``cuda:LOCAL_RANK`` and is made the current one. The group is destroyed when the
    block ends, also on errors. If a process group is already initialised it is used
    as it is (and left alone). Raises :class:`RuntimeError` outside torchrun.
    """
    if _ddp_active():
        dev = resolve_device(device)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        yield dev
        return
    if not dist.is_available():
        raise RuntimeError("this torch build has no torch.distributed")
    missing = [k for k in TORCHRUN_ENV if k not in os.environ]
    if missing:
        raise RuntimeError(_NO_TORCHRUN.format(missing=", ".join(missing)))
    local_rank = int(os.environ["LOCAL_RANK"])
    dev = resolve_device(device)
    kw: dict[str, Any] = {}
    if dev.type == "cuda":
        if dev.index is None:
            dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
        kw["device_id"] = dev
    if backend is None:
        backend = "nccl" if dev.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, init_method="env://", **kw)
    try:
        yield dev
    finally:
        dist.destroy_process_group()


class _MetricsLog:
    """metrics.jsonl (rank 0 only): one flushed JSON line per record. On resume the
    lines past the checkpoint's step are dropped first; a fresh run (e.g. after one
    killed before its first checkpoint) starts the file anew."""

    def __init__(self, path: Path, enabled: bool, resume_step: int | None) -> None:
        self.path = path
        self.file = None
        if not enabled:
            return
        if resume_step is not None and path.exists():
            kept = []
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue  # a line cut by a kill
                if int(rec.get("step", 0)) <= resume_step:
                    kept.append(json.dumps(rec))
            atomic_write_bytes(("\n".join(kept) + "\n" if kept else "").encode(), path)
        mode = "a" if resume_step is not None else "w"
        self.file = open(path, mode, encoding="utf-8")  # noqa: SIM115 - closed in close()

    def write(self, record: Mapping[str, Any]) -> None:
        if self.file is not None:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


class _Progress:
    """A tqdm bar on a terminal, plain lines on stderr otherwise (rank 0 only)."""

    def __init__(self, total: int, initial: int, enabled: bool, tty: bool | None) -> None:
        self.enabled = enabled
        self.bar = None
        tty = sys.stderr.isatty() if tty is None else tty
        if enabled and tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)

    def step(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def report(self, text: str, postfix: Mapping[str, str]) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_postfix(postfix, refresh=False)
        else:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def note(self, text: str) -> None:
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@torch.no_grad()
def evaluate(
    model: torch.nn.Module,
    loader: BatchLoader,
    *,
    amp: bool = False,
    loss_normalize: str = "none",
) -> dict[str, torch.Tensor]:
    """Sums over ``loader``: ``loss`` (the training loss per sample), ``ade`` (minADE
    over valid steps), ``fde`` (minFDE at the last valid step), and the counts ``n`` and
    ``n_valid`` (samples with a valid future). Tensors on the loader's device, so that
    ranks can sum them before dividing."""
    was_training = model.training
    model.eval()
    dev = loader.device
    sums = {k: torch.zeros((), dtype=torch.float64, device=dev) for k in ("loss", "ade", "fde")}
    n = torch.zeros((), dtype=torch.float64, device=dev)
    n_valid = torch.zeros((), dtype=torch.float64, device=dev)
    loader.sampler.set_epoch(0, 0)
    for batch in loader:
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=amp):
            logits, traj = model(batch["raster"])
        logits, traj = logits.float(), traj.float()
        gt, valid = batch["future_xy"], batch["future_valid"]
        nll = mixture_nll(logits, traj, gt, valid, normalize=loss_normalize, reduction="none")
        sums["loss"] += nll.sum().double()
        n += nll.shape[0]
        dist = torch.linalg.vector_norm(traj - gt[:, None], dim=-1)  # (B, K, T)
        count = valid.sum(-1)
        has = count > 0
        ade = (dist * valid[:, None]).sum(-1) / count.clamp(min=1)[:, None]
        steps = torch.arange(valid.shape[1], device=dev)
        last = torch.where(valid, steps, -1).amax(-1).clamp(min=0)
        fde = dist.gather(2, last[:, None, None].expand(-1, dist.shape[1], 1))[..., 0]
        sums["ade"] += ade.amin(-1)[has].sum().double()
        sums["fde"] += fde.amin(-1)[has].sum().double()
        n_valid += has.sum()
    model.train(was_training)
    return {**sums, "n": n, "n_valid": n_valid}


class Trainer:
    """One training run (see the module doc). ``fit()`` runs it to the end.

    Inside :func:`distributed` (an initialised process group) the run is DDP: rank and
    world size come from the process group, and every rank must create the trainer and
    call ``fit()``. Outside it the run is a single process.

    Args:
        config: the options (``batch_size`` is per rank).
        resume: continue from ``config.out/last.pt`` (error if absent).
        rank, world_size: default from the process group, else the ``RANK``/
            ``WORLD_SIZE`` environment; more than one rank needs a process group.
    """

    def __init__(
        self,
        config: TrainConfig,
        *,
        resume: bool = False,
        rank: int | None = None,
        world_size: int | None = None,
    ) -> None:
        self.distributed = _ddp_active()
        if self.distributed:
            env_rank, env_world = dist.get_rank(), dist.get_world_size()
        else:
            env_rank, env_world = _dist_env()
        self.rank = env_rank if rank is None else int(rank)
        self.world_size = env_world if world_size is None else int(world_size)
        if self.distributed and (self.rank, self.world_size) != (env_rank, env_world):
            raise ValueError(
                f"rank {self.rank} of {self.world_size} given, but the process group says "
                f"{env_rank} of {env_world}"
            )
        if self.world_size > 1 and not self.distributed:
            raise ValueError(
                f"world size {self.world_size} but no process group: create the trainer "
                "inside motioncnn_model.train.distributed() (motioncnn train --ddp, under "
                "torchrun)"
            )
        self.is_main = self.rank == 0
        self.config = config
        self.out = Path(config.out)
        self.device = self._rank_device(resolve_device(config.device))
        cuda = self.device.type == "cuda"
        if cuda:
            torch.backends.cudnn.benchmark = True  # fixed input size
        self.amp = cuda if config.amp is None else bool(config.amp)
        self.channels_last = cuda if config.channels_last is None else bool(config.channels_last)
        if not config.train:
            raise ValueError("no training store given")
        if config.loss_normalize not in ("none", "valid_steps"):
            raise ValueError("loss_normalize must be 'none' or 'valid_steps'")

        ckpt = None
        if resume:
            path = self.out / "last.pt"
            if not path.exists():
                raise FileNotFoundError(f"nothing to resume: {path} does not exist")
            ckpt = load_checkpoint(path)
            _check_resume(ckpt["config"], config)
        elif (self.out / "last.pt").exists():
            raise FileExistsError(
                f"{self.out} already holds a run (last.pt); resume it or use another directory"
            )

        _seed_everything(config.seed)
        train_ds = MotionDataset(config.train)
        if config.train_fraction is not None:
            train_ds = train_ds.subsample(config.train_fraction, seed=config.seed)
        self.train_set = train_ds
        self.val_set: MotionDataset | None = None
        if config.val:
            val_ds = MotionDataset(config.val)
            if config.val_limit is not None and config.val_limit < len(val_ds):
                val_ds = val_ds.subsample(n=config.val_limit, seed=config.seed)
            if val_ds.raster_shape != train_ds.raster_shape:
                raise ValueError("validation and training rasters differ in shape")
            self.val_set = val_ds

        in_channels = train_ds.raster_shape[0]
        model = MotionCNN(
            config.backbone,
            in_channels,
            n_modes=config.n_modes,
            n_steps=N_FUTURE,
            pretrained=config.pretrained and ckpt is None,
            weights=config.weights if ckpt is None else None,
        )
        model.to(self.device)
        if self.channels_last:
            model.to(memory_format=torch.channels_last)
        self.model = model
        self._control_group: Any = None
        if self.distributed:
            # Same initial weights on every rank (DDP broadcasts rank 0's anyway), then
            # independent RNG streams per rank (dropout and the like).
            _seed_everything(_rank_seed(config.seed, self.rank))
            # Stop requests are agreed on after every step with a CPU all-reduce, which
            # must not wait for the GPU: a gloo group beside an nccl one.
            gloo = dist.get_backend() == "gloo"
            self._control_group = None if gloo else dist.new_group(backend="gloo")
        self.train_model = self.wrap_model(model)
        self.optimizer = torch.optim.AdamW(
            model.parameters(), lr=config.lr, weight_decay=config.weight_decay
        )
        self.scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
            self.optimizer, T_0=config.t0, T_mult=config.t_mult, eta_min=config.eta_min
        )
        self.sampler = EpochBatchSampler(
            len(train_ds),
            config.batch_size,
            shuffle=True,
            seed=config.seed,
            drop_last=True,
            rank=self.rank,
            world_size=self.world_size,
        )
        self.batches_per_epoch = self.sampler.batches_per_epoch()
        if self.batches_per_epoch < 1:
            raise ValueError(
                f"{len(train_ds)} training samples make no batch of {config.batch_size} "
                f"per rank ({self.world_size} ranks)"
            )
        loader_kw: dict[str, Any] = {
            "device": self.device,
            "num_workers": config.workers,
            "transport": config.transport,
            "transpose_hw": config.transpose_hw,
            "channels_last": self.channels_last,
        }
        self.loader = BatchLoader(
            train_ds, self.sampler, mirror_p=config.mirror_p, seed=config.seed, **loader_kw
        )
        self.val_loader: BatchLoader | None = None
        if self.val_set is not None:
            val_sampler = EpochBatchSampler(
                len(self.val_set),
                config.val_batch_size or config.batch_size,
                shuffle=False,
                drop_last=False,
                rank=self.rank,
                world_size=self.world_size,
            )
            self.val_loader = BatchLoader(self.val_set, val_sampler, **loader_kw)

        if config.steps is not None:
            self.total_steps = int(config.steps)
        elif config.epochs is not None:
            self.total_steps = math.ceil(config.epochs * self.batches_per_epoch)
        else:
            self.total_steps = DEFAULT_STEPS

        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.best = math.inf
        self.resumed_from: int | None = None
        if ckpt is not None:
            self._restore(ckpt)
        self._stop = False  # agreed by all ranks (see _sync_stop)
        self._stop_requested = False  # set by the signal handlers, on this rank
        self._saved_step = self.step

    # -- distribution

    def _rank_device(self, device: torch.device) -> torch.device:
        """Under DDP on CUDA each rank uses ``cuda:LOCAL_RANK``."""
        if not self.distributed or device.type != "cuda":
            return device
        local = int(os.environ.get("LOCAL_RANK", torch.cuda.current_device()))
        if device.index is None:
            return torch.device("cuda", local)
        if device.index != local and self.world_size > 1:
            raise ValueError(
                f"under DDP each rank uses cuda:LOCAL_RANK (this one cuda:{local}), not "
                f"{device}; give --device cuda (or auto)"
            )
        return device

    def wrap_model(self, model: torch.nn.Module) -> torch.nn.Module:
        """The module the training step calls: DDP-wrapped under a process group,
        compiled if asked (the DDP module, as torch recommends)."""
        wrapped = model
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            wrapped = DistributedDataParallel(model, device_ids=ids)
        if self.config.compile:
            return torch.compile(wrapped)  # type: ignore[return-value]
        return wrapped

    def all_reduce(self, tensor: torch.Tensor) -> torch.Tensor:
        """Sum ``tensor`` over ranks (a new tensor; identity on one process)."""
        if not self.distributed:
            return tensor
        out = tensor.clone()
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out

    def barrier(self) -> None:
        """Wait for every rank (nothing on one process)."""
        if not self.distributed:
            return
        if dist.get_backend() == "nccl":
            dist.barrier(device_ids=[self.device.index])
        else:
            dist.barrier()

    def _sync_stop(self) -> None:
        """``_stop`` := whether any rank was asked to stop (a collective under DDP)."""
        if not self.distributed:
            self._stop = self._stop_requested
            return
        flag = torch.tensor([int(self._stop_requested)], dtype=torch.int32)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX, group=self._control_group)
        self._stop = bool(flag.item())

    def _gather_rng(self) -> list[dict[str, Any]]:
        """Every rank's RNG state, in rank order (a collective under DDP)."""
        mine = rng_state()
        if not self.distributed:
            return [mine]
        states: list[Any] = [None] * self.world_size
        dist.all_gather_object(states, mine, group=self._control_group)
        return states

    def _sync_buffers(self) -> None:
        """Give every rank rank 0's buffers (batch-norm statistics), as DDP does at the
        start of each training forward, so that all ranks validate the saved model."""
        if not self.distributed:
            return
        for buf in self.model.buffers():
            dist.broadcast(buf, 0)

    # -- state

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint of the current state (see motioncnn_model.checkpoint, plus
        ``world_size`` and ``rng_ranks``, every rank's RNG state). Under DDP this is a
        collective: call it on every rank."""
        rngs = self._gather_rng()
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.model.state_dict(),
            "model_config": self.model.config,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "sampler": {
                "epoch": self.epoch,
                "start": self.batch_in_epoch,
                "seed": self.config.seed,
            },
            "step": self.step,
            "best": self.best,
            "rng": rngs[0],
            "rng_ranks": rngs,
            "world_size": self.world_size,
            "config": self.config.to_dict(),
        }

    def _restore(self, ckpt: Mapping[str, Any]) -> None:
        saved_world = int(ckpt.get("world_size", 1))
        if saved_world != self.world_size:
            raise ValueError(
                f"the checkpoint was written by a run of {saved_world} process(es), this "
                f"one has {self.world_size}: resume with the same number (the global batch "
                "and the position in the epoch depend on it)"
            )
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.sampler.load_state_dict(ckpt["sampler"])
        self.epoch = int(ckpt["sampler"]["epoch"])
        self.batch_in_epoch = int(ckpt["sampler"]["start"])
        self.step = int(ckpt["step"])
        self.best = float(ckpt["best"])
        self.resumed_from = self.step
        states = ckpt.get("rng_ranks") or [ckpt["rng"]]
        set_rng_state(states[self.rank])

    def save(self, best: bool = False) -> None:
        """Write last.pt (and best.pt) atomically. Under DDP a collective: every rank's
        RNG state is gathered, rank 0 writes, and all wait for the write (barrier)."""
        state = self.state_dict()
        if self.is_main:
            last = self.out / "last.pt"
            atomic_save(state, last)
            if best:
                atomic_link(last, self.out / "best.pt")
        del state
        self.barrier()
        self._saved_step = self.step

    # -- steps

    def train_step(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """One optimisation step on ``batch``; returns the (detached) loss."""
        self.train_model.train()
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            logits, traj = self.train_model(batch["raster"])
        loss = mixture_nll(
            logits.float(),
            traj.float(),
            batch["future_xy"],
            batch["future_valid"],
            normalize=self.config.loss_normalize,  # type: ignore[arg-type]
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        return loss.detach()

    def validate(self) -> dict[str, float] | None:
        """Validation loss, minADE, minFDE over the validation set (None without one)."""
        if self.val_loader is None:
            return None
        self._sync_buffers()
        sums = evaluate(
            self.model, self.val_loader, amp=self.amp, loss_normalize=self.config.loss_normalize
        )
        sums = {k: self.all_reduce(v) for k, v in sums.items()}
        n, nv = float(sums["n"]), float(sums["n_valid"])
        return {
            "loss": float(sums["loss"]) / max(n, 1.0),
            "min_ade": float(sums["ade"]) / max(nv, 1.0),
            "min_fde": float(sums["fde"]) / max(nv, 1.0),
            "n": int(n),
        }

    # -- the run

    def _write_config(self) -> None:
        if not self.is_main:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        doc = {
            "options": self.config.to_dict(),
            "resolved": {
                "total_steps": self.total_steps,
                "batches_per_epoch": self.batches_per_epoch,
                "device": str(self.device),
                "amp": "bf16" if self.amp else None,
                "channels_last": self.channels_last,
                "in_channels": self.train_set.raster_shape[0],
                "raster_shape": list(self.train_set.raster_shape),
                "n_train": len(self.train_set),
                "n_val": len(self.val_set) if self.val_set is not None else 0,
                "world_size": self.world_size,
                "model": self.model.config,
                "parameters": sum(p.numel() for p in self.model.parameters()),
                "resumed_from_step": self.resumed_from,
            },
            "versions": _versions(),
            "stores": {
                "train": self.train_set.provenance(),
                "val": self.val_set.provenance() if self.val_set is not None else [],
            },
        }
        atomic_write_bytes(
            json.dumps(doc, indent=2, default=str).encode(), self.out / "config.json"
        )

    def _request_stop(self, *_: Any) -> None:
        self._stop_requested = True

    def fit(self) -> dict[str, Any]:
        """Train to ``total_steps`` (or until SIGTERM); returns a summary dict."""
        cfg = self.config
        self._write_config()
        metrics = _MetricsLog(self.out / "metrics.jsonl", self.is_main, self.resumed_from)
        tb = _tensorboard(self.out / "tb") if (self.is_main and cfg.tensorboard) else None
        progress = _Progress(self.total_steps, self.step, self.is_main, cfg.progress)
        if self.resumed_from is not None:
            metrics.write({"kind": "resume", "step": self.step, "time": time.time()})
            progress.note(f"resumed at step {self.step} (epoch {self.epoch})")
        # SIGTERM asks for a stop at the end of the step (with a checkpoint). Under DDP
        # so does SIGINT: a KeyboardInterrupt at an arbitrary point on each rank could
        # leave the ranks in different collectives, so the stop is agreed on instead.
        old_handlers: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            signums = [signal.SIGTERM] + ([signal.SIGINT] if self.distributed else [])
            for signum in signums:
                old_handlers[signum] = signal.signal(signum, self._request_stop)
        self._saved_step = self.step
        last_val: dict[str, float] | None = None
        window_loss = torch.zeros((), device=self.device)
        window_steps, window_samples = 0, 0
        window_t = time.perf_counter()
        status = "finished"
        try:
            while self.step < self.total_steps and not self._stop:
                self.sampler.set_epoch(self.epoch, self.batch_in_epoch)
                for batch in self.loader:
                    loss = self.train_step(batch)
                    self.step += 1
                    self.batch_in_epoch += 1
                    window_loss += loss
                    window_steps += 1
                    window_samples += int(batch["index"].shape[0])
                    progress.step()
                    if self.step % max(cfg.log_every, 1) == 0 or self.step == self.total_steps:
                        mean = float(self.all_reduce(window_loss)) / (
                            window_steps * self.world_size
                        )
                        dt = time.perf_counter() - window_t
                        rate = window_samples * self.world_size / max(dt, 1e-9)
                        lr = self.scheduler.get_last_lr()[0]
                        rec = {
                            "kind": "train",
                            "step": self.step,
                            "epoch": self.epoch,
                            "loss": mean,
                            "lr": lr,
                            "samples_per_s": rate,
                            "time": time.time(),
                        }
                        metrics.write(rec)
                        if tb is not None:
                            tb.add_scalar("train/loss", mean, self.step)
                            tb.add_scalar("train/lr", lr, self.step)
                            tb.add_scalar("train/samples_per_s", rate, self.step)
                        progress.report(
                            f"step {self.step}/{self.total_steps} epoch {self.epoch} "
                            f"loss {mean:.4g} lr {lr:.3g} {rate:.0f} samples/s",
                            {"loss": f"{mean:.4g}", "samples/s": f"{rate:.0f}"},
                        )
                        window_loss.zero_()
                        window_steps, window_samples = 0, 0
                        window_t = time.perf_counter()
                    done = self.step >= self.total_steps
                    if cfg.val_every and self.step % cfg.val_every == 0 and not done:
                        last_val = self._validate_and_save(metrics, tb, progress)
                    elif cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                        self.save()
                    self._sync_stop()
                    if done or self._stop:
                        break
                else:
                    self.epoch += 1
                    self.batch_in_epoch = 0
            if self._stop and self.step < self.total_steps:
                status = "stopped"
                self.save()
                progress.note(f"stopped at step {self.step}; checkpoint saved")
            else:
                last_val = self._validate_and_save(metrics, tb, progress)
        except KeyboardInterrupt:
            status = "interrupted"
            # (Under DDP SIGINT is a stop request; an interrupt that still gets here may
            # have left the ranks out of step, so no collective save is attempted.)
            if not self.distributed:
                if self.step != self._saved_step:
                    self.save()
                progress.note(f"interrupted at step {self.step}; checkpoint saved")
            raise
        finally:
            for signum, handler in old_handlers.items():
                signal.signal(signum, handler)
            progress.close()
            metrics.close()
            if tb is not None:
                tb.close()
            self.loader.close()
            if self.val_loader is not None:
                self.val_loader.close()
        return {
            "status": status,
            "step": self.step,
            "epoch": self.epoch,
            "best_val_loss": self.best if math.isfinite(self.best) else None,
            "last_val": last_val,
            "out": str(self.out),
        }

    def _validate_and_save(
        self, metrics: _MetricsLog, tb: Any, progress: _Progress
    ) -> dict[str, float] | None:
        val = self.validate()
        improved = False
        if val is not None:
            metrics.write({"kind": "val", "step": self.step, **val, "time": time.time()})
            if tb is not None:
                for k in ("loss", "min_ade", "min_fde"):
                    tb.add_scalar(f"val/{k}", val[k], self.step)
            progress.note(
                f"validation at step {self.step}: loss {val['loss']:.4g} "
                f"minADE {val['min_ade']:.3f} minFDE {val['min_fde']:.3f} ({val['n']} samples)"
            )
            if val["loss"] < self.best:
                self.best = val["loss"]
                improved = True
        self.save(best=improved)
        return val


def _tensorboard(path: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:
        return None
    return SummaryWriter(str(path))


def _rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s RNG streams under DDP."""
    return int(np.random.SeedSequence([int(seed) % 2**32, int(rank)]).generate_state(1)[0])


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may use it
    torch.manual_seed(seed)


def _check_resume(saved: Mapping[str, Any], config: TrainConfig) -> None:
    now = config.to_dict()
    diffs = [k for k in FIXED_ON_RESUME if _norm(saved.get(k)) != _norm(now.get(k))]
    if diffs:
        detail = ", ".join(f"{k}: {saved.get(k)!r} -> {now.get(k)!r}" for k in diffs)
        raise ValueError(f"cannot resume with different options ({detail})")


def _norm(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [os.path.abspath(v) if isinstance(v, str) else v for v in value]
    return value


def train(config: TrainConfig, *, resume: bool = False) -> dict[str, Any]:
    """Run :class:`Trainer` ``(config, resume=resume).fit()``."""
    return Trainer(config, resume=resume).fit()


def merge_resume_options(saved: Mapping[str, Any], given: Mapping[str, Any]) -> TrainConfig:
    """The config of a resumed run: the saved options with ``given`` ones on top."""
    base = dict(saved)
    base.update(given)
    return TrainConfig.from_dict(base)


def stores_of(paths: Sequence[str]) -> list[str]:
    """Absolute store paths (URLs kept), for configs that survive a change of cwd."""
    return [p if "://" in p else os.path.abspath(p) for p in paths]


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m motioncnn_model.train`` / ``torchrun ... -m motioncnn_model.train``:
    the ``motioncnn train`` command (same options, same code), with ``--ddp`` implied
    when torchrun started the process."""
    from rasterkit_cli.motioncnn import train as train_command

    args = list(sys.argv[1:] if argv is None else argv)
    if launched_by_torchrun() and "--ddp" not in args:
        args.append("--ddp")
    train_command.main(args=args, prog_name="python -m motioncnn_model.train")


if __name__ == "__main__":  # pragma: no cover - exercised through torchrun in tests
    main()
