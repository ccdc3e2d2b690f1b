"""The ``motioncnn`` command: train MotionCNN on rasterkit stores and predict with it.

Each subcommand is one function registered on the :func:`main` group; options that
several commands share (device, workers, batch size) are decorators in this module, so
a new command (``evaluate``, ``submit``, ``visualize``) is a function with
``@main.command()`` and the decorators it needs. torch and timm are imported inside the
commands, so ``motioncnn --help`` stays fast.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click
from click.core import ParameterSource

from rasterkit_cli.common import CONTEXT
from rasterkit_cli.motioncnn_tools import COMMANDS

F = TypeVar("F", bound=Callable[..., Any])


@click.group(context_settings=CONTEXT)
@click.version_option(package_name="rasterkit")
def main() -> None:
    """Train and run MotionCNN (Konev, Brodt, Sanakoyeu 2021) on rasterkit stores."""


# --------------------------------------------------------------------- shared options


def device_option(f: F) -> F:
    """``--device`` (auto: CUDA when available)."""
    return click.option(
        "--device", default="auto", show_default=True, help="cpu, cuda, cuda:1, ... or auto."
    )(f)


def workers_option(default: int) -> Callable[[F], F]:
    """``--workers`` (DataLoader worker processes)."""

    def deco(f: F) -> F:
        return click.option(
            "--workers",
            type=click.IntRange(min=0),
            default=default,
            show_default=True,
            help="Loader worker processes (0: read in the main process).",
        )(f)

    return deco


def batch_size_option(default: int) -> Callable[[F], F]:
    """``--batch-size``."""

    def deco(f: F) -> F:
        return click.option(
            "--batch-size", type=click.IntRange(min=1), default=default, show_default=True
        )(f)

    return deco


def _fail(exc: BaseException) -> None:
    raise click.ClickException(str(exc)) from exc


def _expected_errors() -> tuple[type[BaseException], ...]:
    """Errors reported as a one-line message rather than a traceback."""
    from rasterkit.errors import RasterkitError

    return (ValueError, OSError, RasterkitError)


# ------------------------------------------------------------------------------ train


@main.command(context_settings=CONTEXT)
@click.option("--train", "train_stores", multiple=True, help="Training store (repeatable).")
@click.option("--val", "val_stores", multiple=True, help="Validation store (repeatable).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run directory.")
@click.option("--resume", is_flag=True, help="Continue the run in --out (start it if empty).")
@click.option("--backbone", default="xception71", show_default=True, help="timm model name.")
@click.option("--weights", type=click.Path(dir_okay=False), help="Local backbone weights.")
@click.option("--pretrained", is_flag=True, help="Download timm's ImageNet weights.")
@batch_size_option(48)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--weight-decay", type=float, default=1e-2, show_default=True)
@click.option("--t0", type=click.IntRange(min=1), default=11350, show_default=True,
              help="CosineAnnealingWarmRestarts T_0 (iterations).")  # fmt: skip
@click.option("--t-mult", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--eta-min", type=float, default=1e-5, show_default=True)
@click.option("--steps", type=click.IntRange(min=0), help="Iterations [340500, the paper's].")
@click.option("--epochs", type=float, help="Epochs instead of --steps.")
@click.option("--val-every", type=click.IntRange(min=0), default=2000, show_default=True,
              help="Validate every M steps (0: only at the end).")  # fmt: skip
@click.option("--val-limit", type=click.IntRange(min=1), help="Validate on N samples.")
@click.option("--train-fraction", type=click.FloatRange(0, 1), help="Train on a fraction.")
@click.option("--checkpoint-every", type=click.IntRange(min=0), default=1000, show_default=True)
@click.option("--log-every", type=click.IntRange(min=1), default=50, show_default=True)
@workers_option(4)
@click.option("--transport", type=click.Choice(["auto", "compressed", "packed", "raw"]),
              default="auto", show_default=True, help="How rasters leave the workers.")  # fmt: skip
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
@click.option("--amp/--no-amp", default=None, help="bf16 autocast [on for CUDA].")
@click.option("--channels-last/--no-channels-last", default=None, help="[on for CUDA].")
@click.option("--compile", "compile_", is_flag=True, help="torch.compile the model.")
@click.option("--loss-normalize", type=click.Choice(["none", "valid_steps"]), default="none",
              show_default=True, help="none: the authors' sum over valid steps.")  # fmt: skip
@click.option("--transpose-hw", is_flag=True, help="Feed (C, W, H) like the authors' code.")
@click.option("--mirror-p", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Mirror augmentation probability.")  # fmt: skip
@click.option("--grad-clip", type=float, help="Clip the gradient norm.")
@click.option("--no-tensorboard", is_flag=True, help="No TensorBoard events.")
@click.option("--ddp", is_flag=True,
              help="DistributedDataParallel over the processes torchrun started "
                   "(--batch-size is per process).")  # fmt: skip
@click.pass_context
def train(ctx: click.Context, **kw: Any) -> None:
    """Train MotionCNN on --train stores, validating on --val stores.

    Defaults are the paper's: xception71, batch 48, AdamW lr 1e-3 wd 1e-2, cosine warm
    restarts (T_0 11350 iterations, eta_min 1e-5) stepped per iteration. Writes
    config.json, metrics.jsonl, last.pt and best.pt to --out. With --resume, options not
    given are taken from the run's config; those that define the run must not change.

    On several GPUs: torchrun --nproc_per_node N -m motioncnn_model.train [OPTIONS] (or
    torchrun --nproc_per_node N --no-python motioncnn train --ddp [OPTIONS]). The global
    batch is then --batch-size x N; only rank 0 writes.
    """
    import contextlib

    from motioncnn_model.train import (
        TrainConfig,
        Trainer,
        distributed,
        launched_by_torchrun,
        merge_resume_options,
        stores_of,
    )

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if kw["ddp"] and not launched_by_torchrun():
        raise click.UsageError(
            "--ddp needs the processes and environment torchrun sets up: launch with "
            "`torchrun --nproc_per_node N -m motioncnn_model.train ...` or "
            "`torchrun --nproc_per_node N --no-python motioncnn train --ddp ...`"
        )
    if not kw["ddp"] and world > 1:
        raise click.UsageError(
            f"started as one of {world} processes (WORLD_SIZE={world}) without --ddp: add "
            "--ddp, or run `torchrun ... -m motioncnn_model.train`, which implies it"
        )

    given = {
        "train": stores_of(kw["train_stores"]) if kw["train_stores"] else None,
        "val": stores_of(kw["val_stores"]) if kw["val_stores"] else None,
        "out": os.path.abspath(kw["out"]),
        "backbone": kw["backbone"],
        "weights": os.path.abspath(kw["weights"]) if kw["weights"] else None,
        "pretrained": kw["pretrained"],
        "batch_size": kw["batch_size"],
        "lr": kw["lr"],
        "weight_decay": kw["weight_decay"],
        "t0": kw["t0"],
        "t_mult": kw["t_mult"],
        "eta_min": kw["eta_min"],
        "steps": kw["steps"],
        "epochs": kw["epochs"],
        "val_every": kw["val_every"],
        "val_limit": kw["val_limit"],
        "train_fraction": kw["train_fraction"],
        "checkpoint_every": kw["checkpoint_every"],
        "log_every": kw["log_every"],
        "workers": kw["workers"],
        "transport": kw["transport"],
        "seed": kw["seed"],
        "device": kw["device"],
        "amp": kw["amp"],
        "channels_last": kw["channels_last"],
        "compile": kw["compile_"],
        "loss_normalize": kw["loss_normalize"],
        "transpose_hw": kw["transpose_hw"],
        "mirror_p": kw["mirror_p"],
        "grad_clip": kw["grad_clip"],
        "tensorboard": not kw["no_tensorboard"],
    }
    params = {
        "train": "train_stores",
        "val": "val_stores",
        "compile": "compile_",
        "tensorboard": "no_tensorboard",
    }
    explicit = {
        k
        for k in given
        if ctx.get_parameter_source(params.get(k, k)) == ParameterSource.COMMANDLINE
    }
    last = Path(kw["out"]) / "last.pt"
    resume = bool(kw["resume"]) and last.exists()
    try:
        if resume:
            saved = json.loads((Path(kw["out"]) / "config.json").read_text())["options"]
            config = merge_resume_options(saved, {k: given[k] for k in explicit})
        else:
            if not given["train"]:
                raise click.UsageError("--train is required (unless resuming a run)")
            given["val"] = given["val"] or []
            config = TrainConfig(**given)
        session = distributed(config.device) if kw["ddp"] else contextlib.nullcontext()
        with session:
            trainer = Trainer(config, resume=resume)
            summary = trainer.fit()
    except _expected_errors() as exc:
        _fail(exc)
    if trainer.is_main:
        click.echo(json.dumps(summary))


# ---------------------------------------------------------------------------- predict


@main.command(context_settings=CONTEXT)
@click.option("--store", "stores", multiple=True, required=True, help="Store (repeatable).")
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Output .npz.")
@batch_size_option(64)
@workers_option(2)
@device_option
@click.option("--amp/--no-amp", default=None, help="bf16 autocast [on for CUDA].")
def predict(
    stores: tuple[str, ...],
    checkpoint: str,
    out: str,
    batch_size: int,
    workers: int,
    device: str,
    amp: bool | None,
) -> None:
    """Predict every sample of --store with --checkpoint; write arrays to --out (.npz).

    Keys: confidences (N, K) softmax, trajectories (N, K, 80, 2) agent frame,
    trajectories_world (N, K, 80, 2), object_id, scenario_id, agent_type, current_xy,
    yaw, index. Load with numpy.load(OUT).
    """
    from motioncnn_model.checkpoint import load_model
    from motioncnn_model.loader import resolve_device
    from motioncnn_model.predict import predict as run_predict
    from motioncnn_model.predict import save_predictions

    try:
        dev = resolve_device(device)
        model, config = load_model(checkpoint, dev)
        preds = run_predict(
            model,
            list(stores),
            batch_size,
            dev,
            num_workers=workers,
            amp=amp,
            transpose_hw=bool(config.get("transpose_hw", False)),
        )
        save_predictions(preds, out)
    except _expected_errors() as exc:
        _fail(exc)
    click.echo(f"{len(preds['index'])} predictions written to {out}", err=True)


for _command in COMMANDS:
    main.add_command(_command)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
