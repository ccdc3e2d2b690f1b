"""Training on several processes: torchrun's process group and the collectives of a run.

:func:`distributed` initialises the default process group from the environment torchrun
sets (``nccl`` on CUDA, ``gloo`` on a CPU; each rank on ``cuda:LOCAL_RANK``) and
destroys it on exit and on errors. :class:`RankGroup` is one process's place in the run
(rank, world size) and the few collectives a :class:`~motioncnn_model.train.Trainer`
needs; on a single process each is the identity or does nothing. Launch a DDP run with
``torchrun --nproc_per_node N -m rasterkit_cli.motioncnn train --ddp ...`` (or
``torchrun --nproc_per_node N --no-python motioncnn train --ddp ...``).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

import torch
import torch.distributed as dist

from motioncnn_model.loader import resolve_device

__all__ = [
    "NO_TORCHRUN",
    "TORCHRUN_ENV",
    "RankGroup",
    "ddp_active",
    "distributed",
    "launched_by_torchrun",
]

#: The variables torchrun (``torch.distributed.run``) sets in every process it starts.
TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")

#: How to launch a DDP run (``{missing}``: what is not set), for error messages.
NO_TORCHRUN = (
    "DDP needs the environment torchrun sets up ({missing} not set): launch with "
    "`torchrun --nproc_per_node N -m rasterkit_cli.motioncnn train --ddp ...` or "
    "`torchrun --nproc_per_node N --no-python motioncnn train --ddp ...`"
)


def launched_by_torchrun() -> bool:
    """Whether this process was started by torchrun (all of :data:`TORCHRUN_ENV` set)."""
    return all(k in os.environ for k in TORCHRUN_ENV)


def ddp_active() -> bool:
    """Whether a default process group is initialised (a DDP run)."""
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
    if ddp_active():
        dev = resolve_device(device)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        yield dev
        return
    if not dist.is_available():
        raise RuntimeError("this torch build has no torch.distributed")
    missing = [k for k in TORCHRUN_ENV if k not in os.environ]
    if missing:
        raise RuntimeError(NO_TORCHRUN.format(missing=", ".join(missing)))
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


class RankGroup:
    """This process's rank among the run's processes, and the run's collectives.

    Inside :func:`distributed` (an initialised process group) rank and world size come
    from the group, and every collective must be called on every rank in the same
    order. Outside it the run is one process: the collectives return their input or do
    nothing.

    Args:
        rank, world_size: default from the process group, else the ``RANK`` /
            ``WORLD_SIZE`` environment; more than one rank needs a process group.
    """

    def __init__(self, rank: int | None = None, world_size: int | None = None) -> None:
        self.distributed = ddp_active()
        if self.distributed:
            env_rank, env_world = dist.get_rank(), dist.get_world_size()
        else:
            env_rank = int(os.environ.get("RANK", "0"))
            env_world = int(os.environ.get("WORLD_SIZE", "1"))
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
                "inside motioncnn_model.distributed.distributed() (motioncnn train --ddp, "
                "under torchrun)"
            )
        self.is_main = self.rank == 0
        self.device = torch.device("cpu")
        self._control_group: Any = None

    def use_device(self, device: torch.device) -> torch.device:
        """Set and return this rank's device: ``device``, except that under DDP on CUDA
        each rank uses ``cuda:LOCAL_RANK`` (another index is an error)."""
        if self.distributed and device.type == "cuda":
            local = int(os.environ.get("LOCAL_RANK", torch.cuda.current_device()))
            if device.index is None:
                device = torch.device("cuda", local)
            elif device.index != local and self.world_size > 1:
                raise ValueError(
                    f"under DDP each rank uses cuda:LOCAL_RANK (this one cuda:{local}), not "
                    f"{device}; give --device cuda (or auto)"
                )
        self.device = device
        return device

    def open_control_group(self) -> None:
        """Create the CPU group of the stop agreement and the RNG gather (a collective).

        Stop requests are agreed on after every step with a CPU all-reduce, which must
        not wait for the GPU: a gloo group beside an nccl one (the default group itself
        when it is gloo)."""
        if self.distributed and dist.get_backend() != "gloo":
            self._control_group = dist.new_group(backend="gloo")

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

    def any(self, flag: bool) -> bool:
        """Whether ``flag`` is set on any rank (a CPU all-reduce under DDP)."""
        if not self.distributed:
            return flag
        value = torch.tensor([int(flag)], dtype=torch.int32)
        dist.all_reduce(value, op=dist.ReduceOp.MAX, group=self._control_group)
        return bool(value.item())

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj``, in rank order (on every rank)."""
        if not self.distributed:
            return [obj]
        objects: list[Any] = [None] * self.world_size
        dist.all_gather_object(objects, obj, group=self._control_group)
        return objects

    def broadcast_buffers(self, module: torch.nn.Module) -> None:
        """Give every rank rank 0's buffers of ``module`` (batch-norm statistics), as DDP
        does at the start of each training forward."""
        if not self.distributed:
            return
        for buf in module.buffers():
            dist.broadcast(buf, 0)
