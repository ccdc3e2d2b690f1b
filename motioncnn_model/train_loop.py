"""The step loop of a training run: when to log, validate, checkpoint and stop.

:class:`TrainingLoop` drives a :class:`TrainingRun` (what
:class:`~motioncnn_model.train.Trainer` is: the model, the optimiser, the loaders) from
its :class:`LoopPosition` to ``total_steps``: a metrics line every ``log_every`` steps, a
validation (and checkpoint) every ``val_every`` steps, a checkpoint every
``checkpoint_every`` steps, the final validation and checkpoint at the end. SIGTERM
(and, under DDP, SIGINT) asks for a stop at the end of the step, agreed on by all
ranks, with a checkpoint; a KeyboardInterrupt on one process saves before it
propagates.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import torch

from motioncnn_model.run_log import RunLog

if TYPE_CHECKING:
    from motioncnn_model.config import TrainConfig
    from motioncnn_model.dataset import SampleDataset
    from motioncnn_model.distributed import RankGroup
    from motioncnn_model.loader import BatchLoader
    from motioncnn_model.sampler import EpochBatchSampler

__all__ = ["LoopPosition", "TrainingLoop", "TrainingRun"]


@dataclass
class LoopPosition:
    """Where a run is: steps done, the epoch and the batches done in it, the best
    validation loss so far, and the step of the last checkpoint written.

    A checkpoint stores it as ``sampler`` (``epoch``, ``start``: the batch in the epoch;
    and the sampler's ``seed``), ``step`` and ``best`` (:meth:`checkpoint_entries`).
    """

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    best: float = math.inf
    saved_step: int = 0

    def checkpoint_entries(self, seed: int) -> dict[str, Any]:
        """The checkpoint's entries of the position (``seed``: the sampler's)."""
        return {
            "sampler": {"epoch": self.epoch, "start": self.batch_in_epoch, "seed": seed},
            "step": self.step,
            "best": self.best,
        }

    @classmethod
    def from_checkpoint(cls, ckpt: Mapping[str, Any]) -> LoopPosition:
        """The position a checkpoint was written at (its step is the saved one)."""
        step = int(ckpt["step"])
        return cls(
            step=step,
            epoch=int(ckpt["sampler"]["epoch"]),
            batch_in_epoch=int(ckpt["sampler"]["start"]),
            best=float(ckpt["best"]),
            saved_step=step,
        )


class TrainingRun(Protocol):
    """What the loop drives: one run's parts, steps and checkpoints
    (:class:`~motioncnn_model.train.Trainer`). The loop changes only ``position``."""

    config: TrainConfig
    out: Path
    is_main: bool
    distributed: bool
    world_size: int
    ranks: RankGroup
    device: torch.device
    total_steps: int
    resumed_from: int | None
    position: LoopPosition
    train_set: SampleDataset
    val_set: SampleDataset | None
    sampler: EpochBatchSampler
    loader: BatchLoader
    val_loader: BatchLoader | None
    scheduler: torch.optim.lr_scheduler.LRScheduler

    def train_step(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """One optimisation step; the detached loss."""

    def validate(self) -> dict[str, float] | None:
        """The validation metrics (None without a validation set)."""

    def save(self, best: bool = False) -> None:
        """Write the checkpoint of the current position (a collective under DDP)."""


class _LossWindow:
    """The training losses since the last metrics line: summed on the device (no sync
    per step), with the steps, samples and start time of the window."""

    def __init__(self, device: torch.device) -> None:
        self.loss = torch.zeros((), device=device)
        self.reset()

    def add(self, loss: torch.Tensor, samples: int) -> None:
        """Count one step's (detached) ``loss`` over ``samples`` samples."""
        self.loss += loss
        self.steps += 1
        self.samples += samples

    def reset(self) -> None:
        """Start a new window now."""
        self.loss.zero_()
        self.steps, self.samples = 0, 0
        self.t0 = time.perf_counter()


class TrainingLoop:
    """One ``fit()`` of ``trainer``: :meth:`run` trains it to the end or to a stop."""

    def __init__(self, trainer: TrainingRun) -> None:
        self.trainer = trainer
        self.last_val: dict[str, float] | None = None
        self._stop = False  # agreed by all ranks (see _sync_stop)
        self._stop_requested = False  # set by the signal handlers, on this rank
        self._stop_signal: int | None = None  # the signal that asked, on this rank

    def run(self) -> dict[str, Any]:
        """Train to ``total_steps`` (or until a stop request); returns the summary:
        ``status`` (``"finished"`` or ``"stopped"``), ``signal`` (the number of the
        signal that stopped this rank, None if none did), ``step``, ``epoch``,
        ``best_val_loss``, ``last_val`` and ``out``. Closes the loaders at the end."""
        t = self.trainer
        pos = t.position
        log = RunLog(
            t.out,
            enabled=t.is_main,
            resume_step=t.resumed_from,
            tensorboard=t.config.runtime.tensorboard,
            progress=t.config.runtime.progress,
            total_steps=t.total_steps,
            step=pos.step,
        )
        if t.resumed_from is not None:
            log.resumed(pos.step, pos.epoch)
        for name, ds in (("train", t.train_set), ("val", t.val_set)):
            for line in ds.summary_lines() if ds is not None else []:
                log.note(f"{name}: {line}")
        old_handlers = self._install_stop_handlers()
        pos.saved_step = pos.step
        try:
            status = self._epochs(log)
        except KeyboardInterrupt:
            # (Under DDP SIGINT is a stop request; an interrupt that still gets here may
            # have left the ranks out of step, so no collective save is attempted.) The
            # caller says so: the command prints one line and exits 130.
            if not t.distributed and pos.step != pos.saved_step:
                t.save()
            raise
        finally:
            for signum, handler in old_handlers.items():
                signal.signal(signum, handler)
            log.close()
            t.loader.close()
            if t.val_loader is not None:
                t.val_loader.close()
        return {
            "status": status,
            "signal": self._stop_signal,
            "step": pos.step,
            "epoch": pos.epoch,
            "best_val_loss": pos.best if math.isfinite(pos.best) else None,
            "last_val": self.last_val,
            "out": str(t.out),
        }

    def _install_stop_handlers(self) -> dict[int, Any]:
        """Make SIGTERM ask for a stop at the end of the step (with a checkpoint); under
        DDP SIGINT too: a KeyboardInterrupt at an arbitrary point on each rank could
        leave the ranks in different collectives, so the stop is agreed on instead.
        Returns the previous handlers (none outside the main thread)."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        signums = [signal.SIGTERM] + ([signal.SIGINT] if self.trainer.distributed else [])
        return {signum: signal.signal(signum, self._request_stop) for signum in signums}

    def _request_stop(self, signum: int, _frame: Any) -> None:
        self._stop_requested = True
        self._stop_signal = signum

    def _sync_stop(self) -> None:
        """``_stop`` := whether any rank was asked to stop (a collective under DDP)."""
        self._stop = self.trainer.ranks.any(self._stop_requested)

    def _epochs(self, log: RunLog) -> str:
        """The epochs up to ``total_steps`` or a stop, then the final validation and
        checkpoint (or the stop's checkpoint); returns ``"finished"`` or ``"stopped"``."""
        t = self.trainer
        pos = t.position
        window = _LossWindow(t.device)
        while pos.step < t.total_steps and not self._stop:
            t.sampler.set_epoch(pos.epoch, pos.batch_in_epoch)
            if self._epoch(log, window):
                pos.epoch += 1
                pos.batch_in_epoch = 0
        if self._stop and pos.step < t.total_steps:
            t.save()
            log.note(f"stopped at step {pos.step}; checkpoint saved, resume with --resume")
            return "stopped"
        self.last_val = self._validate_and_save(log)
        return "finished"

    def _epoch(self, log: RunLog, window: _LossWindow) -> bool:
        """Steps through the rest of the epoch, with the metrics lines, validations and
        checkpoints due; True if the epoch ran out, False at the last step or a stop."""
        t = self.trainer
        cfg, pos = t.config.loop, t.position
        for batch in t.loader:
            loss = t.train_step(batch)
            pos.step += 1
            pos.batch_in_epoch += 1
            window.add(loss, int(batch["index"].shape[0]))
            log.step()
            if pos.step % max(cfg.log_every, 1) == 0 or pos.step == t.total_steps:
                self._log_train(log, window)
            done = pos.step >= t.total_steps
            if cfg.val_every and pos.step % cfg.val_every == 0 and not done:
                self.last_val = self._validate_and_save(log)
            elif cfg.checkpoint_every and pos.step % cfg.checkpoint_every == 0:
                t.save()
            self._sync_stop()
            if done or self._stop:
                return False
        return True

    def _log_train(self, log: RunLog, window: _LossWindow) -> None:
        """A training metrics line: the window's mean loss over all ranks, the learning
        rate and the samples/s of all ranks; then a new window."""
        t = self.trainer
        pos = t.position
        mean = float(t.ranks.all_reduce(window.loss)) / (window.steps * t.world_size)
        dt = time.perf_counter() - window.t0
        rate = window.samples * t.world_size / max(dt, 1e-9)
        log.train(pos.step, pos.epoch, mean, t.scheduler.get_last_lr()[0], rate)
        window.reset()

    def _validate_and_save(self, log: RunLog) -> dict[str, float] | None:
        """Validate (if there is a validation set), log it, and checkpoint (best.pt too
        when the validation loss improved)."""
        t = self.trainer
        pos = t.position
        val = t.validate()
        improved = False
        if val is not None:
            log.validation(pos.step, val)
            if val["loss"] < pos.best:
                pos.best = val["loss"]
                improved = True
        t.save(best=improved)
        return val
