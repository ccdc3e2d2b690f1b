"""Training MotionCNN: the paper's recipe, resumable to the bit, ready for DDP.

:class:`Trainer` is one run (its model, optimiser, loaders and position); its step loop
is :class:`~motioncnn_model.train_loop.TrainingLoop`, its options a
:class:`~motioncnn_model.config.TrainConfig`. The recipe, the run directory, resume and
DDP are specified in docs/model.md ("Training", "Resume", "Training on several GPUs").
"""

from __future__ import annotations

import math
import random
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from motioncnn_model.checkpoint import (
    CHECKPOINT_FORMAT,
    atomic_save,
    load_checkpoint,
    load_weights,
    rng_state,
    set_rng_state,
)
from motioncnn_model.config import DEFAULT_STEPS, TrainConfig, check_resume
from motioncnn_model.dataset import SampleDataset
from motioncnn_model.distributed import RankGroup
from motioncnn_model.files import atomic_link
from motioncnn_model.inputs import open_dataset
from motioncnn_model.loader import BatchLoader, resolve_device
from motioncnn_model.loss import mixture_nll
from motioncnn_model.model import MotionCNN
from motioncnn_model.run_log import versions, write_json
from motioncnn_model.sampler import EpochBatchSampler
from motioncnn_model.train_loop import LoopPosition, TrainingLoop
from motioncnn_model.validation import validation_metrics, validation_sums
from rasterkit.inputs import classify_inputs

__all__ = [
    "N_FUTURE",
    "Trainer",
    "build_model",
    "build_optimizer",
    "build_scheduler",
    "total_steps",
]

#: Future steps a trajectory has (8 s at 10 Hz).
N_FUTURE = 80


# ------------------------------------------------------------------ the recipe's parts


def build_model(config: TrainConfig, in_channels: int) -> MotionCNN:
    """The network of ``config`` for ``in_channels`` raster channels (on the CPU),
    randomly initialised: a new run then loads its initial weights
    (:func:`~motioncnn_model.checkpoint.load_weights`), a resumed one its checkpoint's."""
    model = config.model
    return MotionCNN(model.backbone, in_channels, n_modes=model.n_modes, n_steps=N_FUTURE)


def build_optimizer(model: torch.nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    """AdamW with ``optim.lr`` and ``optim.weight_decay`` (the paper's optimiser)."""
    optim = config.optim
    return torch.optim.AdamW(model.parameters(), lr=optim.lr, weight_decay=optim.weight_decay)


def build_scheduler(
    optimizer: torch.optim.Optimizer, config: TrainConfig
) -> torch.optim.lr_scheduler.CosineAnnealingWarmRestarts:
    """Cosine annealing with warm restarts (``schedule.t0``, ``t_mult``, ``eta_min``),
    stepped every iteration."""
    schedule = config.schedule
    return torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
        optimizer, T_0=schedule.t0, T_mult=schedule.t_mult, eta_min=schedule.eta_min
    )


def total_steps(config: TrainConfig, batches_per_epoch: int) -> int:
    """The run's length in steps: ``schedule.steps``, else ``schedule.epochs`` of
    ``batches_per_epoch``, else :data:`~motioncnn_model.config.DEFAULT_STEPS`."""
    schedule = config.schedule
    if schedule.steps is not None:
        return int(schedule.steps)
    if schedule.epochs is not None:
        return math.ceil(schedule.epochs * batches_per_epoch)
    return DEFAULT_STEPS


def _open(config: TrainConfig, paths: list[str]) -> SampleDataset:
    """The dataset of ``paths``: stores, or TFRecord shards read with the run's shard
    options (refused with stores, which carry their own spec and selection)."""
    inputs = classify_inputs(paths)
    given = config.shard_options_given()
    if inputs.stores and given:
        raise ValueError(
            f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} to TFRecord "
            "shard input; the stores given carry the spec and selection they were "
            "converted with"
        )
    options = None if inputs.stores else config.data.convert_options()
    return open_dataset(inputs, options, workers=config.runtime.workers)


def _datasets(config: TrainConfig) -> tuple[SampleDataset, SampleDataset | None]:
    """The training set (``train_fraction`` of the stores or shards) and the validation
    set (``val_limit`` samples of its own; None without ``val`` inputs)."""
    data, seed = config.data, config.loop.seed
    train_ds = _open(config, data.train)
    if data.train_fraction is not None:
        train_ds = train_ds.subsample(data.train_fraction, seed=seed)
    if not data.val:
        return train_ds, None
    val_ds = _open(config, data.val)
    if data.val_limit is not None and data.val_limit < len(val_ds):
        val_ds = val_ds.subsample(n=data.val_limit, seed=seed)
    if val_ds.raster_shape != train_ds.raster_shape:
        raise ValueError("validation and training rasters differ in shape")
    return train_ds, val_ds


def _open_run(out: Path, config: TrainConfig, resume: bool) -> dict[str, Any] | None:
    """The checkpoint a resumed run continues from (its options checked against
    ``config``), or None for a new run, which must not overwrite an existing one."""
    path = out / "last.pt"
    if resume:
        if not path.exists():
            raise FileNotFoundError(f"nothing to resume: {path} does not exist")
        ckpt = load_checkpoint(path)
        check_resume(ckpt["config"], config)
        return ckpt
    if path.exists():
        raise FileExistsError(
            f"{out} already holds a run (last.pt); resume it or use another directory"
        )
    return None


def _rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s RNG streams under DDP."""
    return int(np.random.SeedSequence([int(seed) % 2**32, int(rank)]).generate_state(1)[0])


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may use it
    torch.manual_seed(seed)


# ------------------------------------------------------------------------ the trainer


class Trainer:
    """One training run (docs/model.md, "Training"). ``fit()`` runs it to the end.

    Inside :func:`~motioncnn_model.distributed.distributed` (an initialised process
    group) the run is DDP: rank and world size come from the process group, and every
    rank must create the trainer and call ``fit()``. Outside it the run is a single
    process.

    Args:
        config: the options (``optim.batch_size`` is per rank).
        resume: continue from ``runtime.out/last.pt`` (error if absent).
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
        self.ranks = RankGroup(rank, world_size)
        self.distributed = self.ranks.distributed
        self.rank, self.world_size = self.ranks.rank, self.ranks.world_size
        self.is_main = self.ranks.is_main
        self.config = config
        runtime = config.runtime
        self.out = Path(runtime.out)
        self.device = self.ranks.use_device(resolve_device(runtime.device))
        cuda = self.device.type == "cuda"
        if cuda:
            torch.backends.cudnn.benchmark = True  # fixed input size
        self.amp = cuda if runtime.amp is None else bool(runtime.amp)
        self.channels_last = cuda if runtime.channels_last is None else bool(runtime.channels_last)
        config.check()
        ckpt = _open_run(self.out, config, resume)

        _seed_everything(config.loop.seed)
        # Rank 0 indexes TFRecord shards first (into the cache), the others then read
        # its index instead of parsing every shard again.
        if not self.is_main:
            self.ranks.barrier()
        self.train_set, self.val_set = _datasets(config)
        if self.is_main:
            self.ranks.barrier()
        model = build_model(config, self.train_set.raster_shape[0])
        if ckpt is None:
            load_weights(model, config.model.weights, pretrained=config.model.pretrained)
        model.to(self.device)
        if self.channels_last:
            model.to(memory_format=torch.channels_last)
        self.model = model
        if self.distributed:
            # Same initial weights on every rank (DDP broadcasts rank 0's anyway), then
            # independent RNG streams per rank (dropout and the like).
            _seed_everything(_rank_seed(config.loop.seed, self.rank))
            self.ranks.open_control_group()
        self.train_model = self.wrap_model(model)
        self.optimizer = build_optimizer(model, config)
        self.scheduler = build_scheduler(self.optimizer, config)
        self._build_loaders()
        self.total_steps = total_steps(config, self.batches_per_epoch)

        #: Where the run is (restored from the checkpoint when resumed).
        self.position = LoopPosition()
        self.resumed_from: int | None = None
        if ckpt is not None:
            self._restore(ckpt)

    def _build_loaders(self) -> None:
        """The training sampler and loader, and the validation loader (if any)."""
        config = self.config
        batch_size, seed = config.optim.batch_size, config.loop.seed
        window = config.data.shuffle_window
        self.sampler = EpochBatchSampler(
            len(self.train_set),
            batch_size,
            shuffle=True,
            seed=seed,
            drop_last=True,
            rank=self.rank,
            world_size=self.world_size,
            groups=self.train_set.sample_groups(),
            window=window,
        )
        self.batches_per_epoch = self.sampler.batches_per_epoch()
        if self.batches_per_epoch < 1:
            raise ValueError(
                f"{len(self.train_set)} training samples make no batch of "
                f"{batch_size} per rank ({self.world_size} ranks)"
            )
        loader_kw: dict[str, Any] = {
            "device": self.device,
            "num_workers": config.runtime.workers,
            "transport": config.runtime.transport,
            "transpose_hw": config.model.transpose_hw,
            "channels_last": self.channels_last,
        }
        augment = config.augment
        self.loader = BatchLoader(
            self.train_set,
            self.sampler,
            mirror_p=augment.mirror_p,
            rotate_deg=augment.aug_rotate,
            shift_m=augment.aug_shift,
            seed=seed,
            **loader_kw,
        )
        self.val_loader: BatchLoader | None = None
        if self.val_set is not None:
            val_sampler = EpochBatchSampler(
                len(self.val_set),
                config.loop.val_batch_size or batch_size,
                shuffle=False,
                drop_last=False,
                rank=self.rank,
                world_size=self.world_size,
                groups=self.val_set.sample_groups(),
                window=window,
            )
            self.val_loader = BatchLoader(self.val_set, val_sampler, **loader_kw)

    def wrap_model(self, model: torch.nn.Module) -> torch.nn.Module:
        """The module the training step calls: DDP-wrapped under a process group,
        compiled if asked (the DDP module, as torch recommends)."""
        wrapped = model
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            wrapped = DistributedDataParallel(model, device_ids=ids)
        if self.config.runtime.compile:
            return torch.compile(wrapped)  # type: ignore[return-value]
        return wrapped

    # -- state

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint of the current state (see motioncnn_model.checkpoint, plus
        ``world_size`` and ``rng_ranks``, every rank's RNG state). Under DDP this is a
        collective: call it on every rank."""
        rngs = self.ranks.gather(rng_state())
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.model.state_dict(),
            "model_config": self.model.config,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            **self.position.checkpoint_entries(self.config.loop.seed),
            "rng": rngs[0],
            "rng_ranks": rngs,
            "world_size": self.world_size,
            "config": self.config.to_dict(),
            "channel_names": list(self.train_set.channel_names),
        }

    def _restore(self, ckpt: Mapping[str, Any]) -> None:
        """Continue from checkpoint ``ckpt`` (this rank's RNG state included)."""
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
        self.position = LoopPosition.from_checkpoint(ckpt)
        self.resumed_from = self.position.step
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
        self.ranks.barrier()
        self.position.saved_step = self.position.step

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
            normalize=self.config.optim.loss_normalize,  # type: ignore[arg-type]
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.optim.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        return loss.detach()

    def validate(self) -> dict[str, float] | None:
        """Validation loss, minADE, minFDE over the validation set (None without one)."""
        if self.val_loader is None:
            return None
        self.ranks.broadcast_buffers(self.model)  # all ranks validate the saved model
        sums = validation_sums(
            self.model,
            self.val_loader,
            amp=self.amp,
            loss_normalize=self.config.optim.loss_normalize,
        )
        return validation_metrics({k: self.ranks.all_reduce(v) for k, v in sums.items()})

    # -- the run

    def _write_config(self) -> None:
        """config.json: the options, the resolved values, versions, store provenance."""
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
                "raster_spec": self.train_set.raster_spec,
                "n_train": len(self.train_set),
                "n_val": len(self.val_set) if self.val_set is not None else 0,
                "world_size": self.world_size,
                "model": self.model.config,
                "parameters": sum(p.numel() for p in self.model.parameters()),
                "resumed_from_step": self.resumed_from,
            },
            "versions": versions(),
            "stores": {
                "train": self.train_set.provenance(),
                "val": self.val_set.provenance() if self.val_set is not None else [],
            },
        }
        write_json(doc, self.out / "config.json")

    def fit(self) -> dict[str, Any]:
        """Train to ``total_steps`` (or until SIGTERM); returns a summary dict (see
        :meth:`motioncnn_model.train_loop.TrainingLoop.run`)."""
        self._write_config()
        return TrainingLoop(self).run()


if __name__ == "__main__":  # the old entry point, now a pointer (tested)
    sys.exit(
        "motioncnn_model.train is a library module; train with `motioncnn train ...` or "
        "`python -m rasterkit_cli.motioncnn train ...` (under torchrun: "
        "`torchrun --nproc_per_node N -m rasterkit_cli.motioncnn train --ddp ...`)"
    )
