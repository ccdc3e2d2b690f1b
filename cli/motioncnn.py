"""The ``motioncnn`` command: train MotionCNN on rasterkit stores (or on TFRecord shards
rasterized in the loader) and predict with it.

The group :func:`main` holds ``train`` and ``predict`` (here) and ``evaluate``,
``submit`` and ``visualize`` (one module each: ``motioncnn_evaluate``,
``motioncnn_submit``, ``motioncnn_visualize``). The options of ``train`` are generated
from :class:`motioncnn_model.config.TrainConfig`, its groups flattened into one flag per
option (see :mod:`rasterkit_cli.options`), so a new training option is one field there.
torch and timm are imported inside the commands, so ``motioncnn --help`` stays fast.
``python -m rasterkit_cli.motioncnn`` runs the group (also under torchrun:
``torchrun ... -m rasterkit_cli.motioncnn train --ddp``).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

import click

from motioncnn_model.config import TrainConfig
from rasterkit.options import from_values
from rasterkit_cli.common import CONTEXT, one_line_warnings
from rasterkit_cli.motioncnn_evaluate import evaluate_command
from rasterkit_cli.motioncnn_inputs import (
    checkpoint_shard_options,
    convert_options,
    read_inputs,
)
from rasterkit_cli.motioncnn_submit import submit_command
from rasterkit_cli.motioncnn_visualize import visualize_command
from rasterkit_cli.options import (
    batch_size_option,
    config_options,
    config_values,
    device_option,
    given_on_command_line,
    missing_required,
    out_option,
    workers_option,
)

#: How to launch a DDP run, for the usage errors of ``train --ddp``.
TORCHRUN_COMMANDS = (
    "`torchrun --nproc_per_node N -m rasterkit_cli.motioncnn train --ddp ...` or "
    "`torchrun --nproc_per_node N --no-python motioncnn train --ddp ...`"
)


@click.group(context_settings=CONTEXT)
@click.version_option(package_name="rasterkit")
def main() -> None:
    """Train and run MotionCNN (Konev, Brodt, Sanakoyeu 2021) on rasterkit stores."""
    one_line_warnings()


def _fail(exc: BaseException) -> None:
    raise click.ClickException(str(exc)) from exc


def _expected_errors() -> tuple[type[BaseException], ...]:
    """Errors reported as a one-line message rather than a traceback."""
    from rasterkit.errors import RasterkitError

    return (ValueError, OSError, RasterkitError)


# ------------------------------------------------------------------------------ train


def _check_launch(ddp: bool) -> None:
    """``--ddp`` only under torchrun, and several processes only with ``--ddp``."""
    from motioncnn_model.distributed import launched_by_torchrun

    if ddp and not launched_by_torchrun():
        raise click.UsageError(
            f"--ddp needs the processes and environment torchrun sets up: launch with "
            f"{TORCHRUN_COMMANDS}"
        )
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if not ddp and world > 1:
        raise click.UsageError(
            f"started as one of {world} processes (WORLD_SIZE={world}) without --ddp: add "
            "--ddp (each process would train alone)"
        )


def _train_config(
    ctx: click.Context, values: dict[str, Any], resume: bool, asked_to_resume: bool
) -> TrainConfig:
    """The run's options from the command's flat ``values`` (one per option): for a
    resumed run the saved ones with those given on the command line on top, else the
    command's values (defaults included). ``asked_to_resume``: --resume was given (and
    --out holds no run when not ``resume``)."""
    if resume:
        saved = json.loads((Path(values["out"]) / "config.json").read_text())["options"]
        explicit = given_on_command_line(ctx, values)
        return from_values(
            TrainConfig, {k: values[k] for k in explicit}, base=TrainConfig.from_dict(saved)
        )
    missing = missing_required(TrainConfig, values)
    if missing and asked_to_resume:
        raise click.UsageError(
            f"{', '.join(missing)} is required: {values['out']} holds no run to resume, so "
            "--resume starts one"
        )
    if missing:
        raise click.UsageError(f"{', '.join(missing)} is required (unless resuming a run)")
    return from_values(TrainConfig, values)


@main.command(context_settings=CONTEXT)
@config_options(TrainConfig, required={"out"})
@click.option("--resume", is_flag=True, help="Continue the run in --out (start it if empty).")
@click.option("--ddp", is_flag=True,
              help="DistributedDataParallel over the processes torchrun started "
                   "(--batch-size is per process).")  # fmt: skip
@click.pass_context
def train(ctx: click.Context, resume: bool, ddp: bool, **options: Any) -> None:
    """Train MotionCNN on --train stores, validating on --val stores.

    --train and --val also take TFRecord shards (paths, globs, directories, URLs): their
    samples are then rasterized in the loader with the conversion's --preset, --layers,
    --param and --select (indexed once, cached in ~/.cache/rasterkit or
    $RASTERKIT_CACHE_DIR), and --aug-rotate/--aug-shift can redraw them from moved agent
    frames.

    Defaults are the paper's: xception71, batch 48, AdamW lr 1e-3 wd 1e-2, cosine warm
    restarts (T_0 11350 iterations, eta_min 1e-5) stepped per iteration. Writes
    config.json, metrics.jsonl, last.pt (and best.pt with --val) to --out. With
    --resume, options not given are taken from the run's config; those that define the
    run must not change.

    On several GPUs: torchrun --nproc_per_node N -m rasterkit_cli.motioncnn train --ddp
    [OPTIONS] (or torchrun --nproc_per_node N --no-python motioncnn train --ddp
    [OPTIONS]). The global batch is then --batch-size x N; only rank 0 writes.
    """
    from motioncnn_model.distributed import distributed
    from motioncnn_model.train import Trainer

    _check_launch(ddp)
    values = config_values(TrainConfig, options)
    asked_to_resume = resume
    resume = resume and (Path(options["out"]) / "last.pt").exists()
    trainer = None
    try:
        config = _train_config(ctx, values, resume, asked_to_resume)
        session = distributed(config.runtime.device) if ddp else contextlib.nullcontext()
        with session:
            trainer = Trainer(config, resume=resume)
            summary = trainer.fit()
    except KeyboardInterrupt:  # Ctrl-C: one line, exit 130 (as rasterkit convert)
        if trainer is None:
            click.echo("interrupted before training started", err=True)
        elif trainer.is_main:
            click.echo(
                f"interrupted at step {trainer.position.step}; checkpoint of step "
                f"{trainer.position.saved_step} saved, resume with --resume",
                err=True,
            )
        raise click.exceptions.Exit(128 + signal.SIGINT) from None
    except _expected_errors() as exc:
        _fail(exc)
    if trainer.is_main:
        click.echo(json.dumps(summary))
    if summary["status"] == "stopped":  # SIGTERM (or, under DDP, SIGINT): 128 + signal
        raise click.exceptions.Exit(128 + (summary["signal"] or signal.SIGTERM))


# ---------------------------------------------------------------------------- predict


@main.command(context_settings=CONTEXT)
@click.option("--store", "stores", multiple=True, required=True,
              help="Store, or TFRecord shards (paths, globs, directories, URLs; "
                   "repeatable).")  # fmt: skip
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False),
              help="A training checkpoint (last.pt, or best.pt of a run with --val).")  # fmt: skip
@out_option("Output .npz.")
@batch_size_option(64)
@workers_option(2)
@device_option()
@click.option("--amp/--no-amp", default=None, help="bf16 autocast [on for CUDA].")
@checkpoint_shard_options
@click.pass_context
def predict(
    ctx: click.Context,
    stores: tuple[str, ...],
    checkpoint: str,
    out: Path,
    batch_size: int,
    workers: int,
    device: str,
    amp: bool | None,
    **read_options: Any,
) -> None:
    """Predict every sample of --store with --checkpoint; write arrays to --out (.npz).

    Keys: confidences (N, K) softmax, trajectories (N, K, 80, 2) agent frame,
    trajectories_world (N, K, 80, 2), object_id, scenario_id, agent_type, current_xy,
    yaw, index. Load with numpy.load(OUT).

    From TFRecord shards the samples are rasterized as the checkpoint's run drew them
    (its --preset, --layers, --param unless given here) and selected with --select.
    """
    from motioncnn_model.checkpoint import load_model
    from motioncnn_model.loader import resolve_device
    from motioncnn_model.predict import predict as run_predict
    from motioncnn_model.predictions import save_predictions

    inputs = read_inputs(stores)
    try:
        dev = resolve_device(device)
        model, config = load_model(checkpoint, dev)
        preds = run_predict(
            model,
            inputs,
            batch_size,
            dev,
            num_workers=workers,
            amp=amp,
            transpose_hw=config.model.transpose_hw,
            shard_options=convert_options(ctx, read_options, inputs, config),
        )
        save_predictions(preds, out)
    except _expected_errors() as exc:
        _fail(exc)
    click.echo(f"{len(preds['index'])} predictions written to {out}", err=True)


for _command in (evaluate_command, submit_command, visualize_command):
    main.add_command(_command)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
