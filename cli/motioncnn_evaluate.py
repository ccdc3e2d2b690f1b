"""The ``motioncnn evaluate`` command: the WOMD motion metrics of predictions on a store
(or on the TFRecord shards it would be converted from)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from motioncnn_model.evaluate import evaluation, report_table, save_report
from motioncnn_model.predictions import PredictionMismatchError
from rasterkit_cli.common import CONTEXT
from rasterkit_cli.motioncnn_inputs import (
    checkpoint_shard_options,
    convert_options,
    load_checkpoint_model,
    load_predictions,
    open_inputs,
    predictions_option,
    read_inputs,
    store_option,
)
from rasterkit_cli.options import device_option, out_option

__all__ = ["evaluate_command"]


@click.command("evaluate", context_settings=CONTEXT)
@store_option
@predictions_option(required=False)
@click.option(
    "--checkpoint",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Instead of --predictions: run this model checkpoint on the store first.",
)
@device_option("Device for --checkpoint.")
@out_option("Also write the metrics as a JSON report to this file.", required=False)
@click.option(
    "--batch-scenarios",
    type=click.IntRange(min=1),
    default=256,
    show_default=True,
    help="Scenarios per metrics batch (bounds memory; the result does not depend on it).",
)
@checkpoint_shard_options
@click.pass_context
def evaluate_command(
    ctx: click.Context,
    store_path: tuple[str, ...],
    predictions_path: Path | None,
    checkpoint: Path | None,
    device: str,
    out: Path | None,
    batch_scenarios: int,
    **read_options: Any,
) -> None:
    """Compute the WOMD motion metrics (minADE, minFDE, miss rate, overlap rate, mAP,
    soft mAP per type and horizon, plus averages) of predictions on a store, print them
    as a table and optionally save them as JSON.

    Predictions are matched to the store's samples by (scenario_id, object_id); every
    sample must have exactly one prediction. --store may name the TFRecord shards
    instead (read with --select etc.; with --checkpoint drawn with its run's spec unless
    --preset/--layers/--param say otherwise).
    """
    if (predictions_path is None) == (checkpoint is None):
        raise click.UsageError("give exactly one of --predictions and --checkpoint")
    loaded = load_checkpoint_model(checkpoint, device)
    inputs = read_inputs(store_path)
    store = open_inputs(inputs, convert_options(ctx, read_options, inputs, loaded and loaded[1]))
    preds = load_predictions(store, predictions_path, loaded)
    try:
        acc = evaluation(store, preds, batch_scenarios=batch_scenarios)
    except PredictionMismatchError as exc:
        raise click.ClickException(str(exc)) from exc
    results, counts = acc.result(), acc.counts()
    click.echo(report_table(results, counts))
    if out is not None:
        info = {
            "store": ", ".join(store_path),
            "predictions": os.fspath(predictions_path or checkpoint),
            "num_predictions": len(preds),
            "num_modes": preds.num_modes,
            "num_scenarios": len(set(preds.scenario_id.tolist())),
            "counts": counts,  # the objects behind each cell (0: the op's 0.0, n/a)
        }
        save_report(results, out, info)
        click.echo(f"report written to {out}", err=True)
