"""The ``motioncnn visualize`` command: rasters with their predicted modes, as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from rasterkit_cli.common import CONTEXT
from rasterkit_cli.motioncnn_inputs import (
    convert_options,
    load_predictions,
    open_inputs,
    predictions_option,
    read_inputs,
    shard_options,
    store_option,
)
from rasterkit_cli.options import out_option

__all__ = ["visualize_command"]


@click.command("visualize", context_settings=CONTEXT)
@store_option
@predictions_option()
@click.option(
    "--index",
    "-i",
    "indices",
    type=int,
    multiple=True,
    required=True,
    help="Store sample index to draw (repeat for a grid of several).",
)
@out_option("PNG file to write.")
@click.option(
    "--columns",
    type=click.IntRange(min=1),
    default=None,
    help="Columns of the grid (default: about square).",
)
@click.option(
    "--scale",
    type=click.IntRange(min=1, max=8),
    default=3,
    show_default=True,
    help="Enlargement of the raster.",
)
@click.option(
    "--no-ground-truth",
    is_flag=True,
    help="Do not draw the ground-truth future.",
)
@shard_options
@click.pass_context
def visualize_command(
    ctx: click.Context,
    store_path: tuple[str, ...],
    predictions_path: Path,
    indices: tuple[int, ...],
    out: Path,
    columns: int | None,
    scale: int,
    no_ground_truth: bool,
    **read_options: Any,
) -> None:
    """Draw samples' rasters with their predicted modes (coloured by mode, confidences in
    the legend) and the ground truth, to a PNG."""
    from motioncnn_model.visualize import render_predictions

    inputs = read_inputs(store_path)
    store = open_inputs(inputs, convert_options(ctx, read_options, inputs))
    preds = load_predictions(store, predictions_path)
    try:
        path = render_predictions(
            store,
            preds,
            list(indices),
            out,
            columns=columns,
            scale=scale,
            show_ground_truth=not no_ground_truth,
        )
    except (IndexError, KeyError) as exc:
        message = exc.args[0] if exc.args else str(exc)
        raise click.ClickException(str(message)) from exc
    click.echo(f"wrote {path}")
