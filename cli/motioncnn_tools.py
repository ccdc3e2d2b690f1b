"""The ``evaluate``, ``submit`` and ``visualize`` commands of the ``motioncnn`` tool.

Each is a standalone :func:`click.command` (add them to the ``motioncnn`` group with
``group.add_command``). They work on a predictions file (the ``.npz`` that
``motioncnn predict`` writes, or any model's predictions with the same keys) and the
converted store the predictions were made on.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from motioncnn_model.evaluate import (
    PredictionMismatchError,
    Predictions,
    evaluate,
    report_table,
    save_report,
)
from rasterkit_cli.common import CONTEXT

_store_option = click.option(
    "--store",
    "store_path",
    required=True,
    metavar="STORE",
    help="Converted rasterkit store (path or URL) the predictions were made on.",
)
_predictions_option = click.option(
    "--predictions",
    "predictions_path",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    metavar="PREDS",
    help="Predictions .npz (confidences, trajectories_world, object_id, scenario_id).",
)


def _open_store(path: str) -> Any:
    from rasterkit.store import open_store

    try:
        return open_store(path)
    except Exception as exc:
        raise click.ClickException(f"cannot open store {path}: {exc}") from exc


def _load_predictions(
    store: Any,
    predictions_path: Path | None,
    checkpoint: Path | None = None,
    device: str = "auto",
) -> Predictions:
    """The predictions to evaluate: read from ``--predictions``, or made by running
    ``--checkpoint`` on ``store`` (the one place where the source is chosen)."""
    if (predictions_path is None) == (checkpoint is None):
        raise click.UsageError("give exactly one of --predictions and --checkpoint")
    if checkpoint is not None:
        from motioncnn_model.checkpoint import load_model
        from motioncnn_model.loader import resolve_device
        from motioncnn_model.predict import predict

        dev = resolve_device(device)
        model, config = load_model(checkpoint, dev)
        raw = predict(model, store, device=dev, transpose_hw=bool(config.get("transpose_hw")))
        return Predictions.load(raw)
    try:
        return Predictions.load(predictions_path)
    except (OSError, ValueError) as exc:
        raise click.ClickException(f"invalid predictions {predictions_path}: {exc}") from exc


@click.command("evaluate", context_settings=CONTEXT)
@_store_option
@click.option(
    "--predictions",
    "predictions_path",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    metavar="PREDS",
    help="Predictions .npz (confidences, trajectories_world, object_id, scenario_id).",
)
@click.option(
    "--checkpoint",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Instead of --predictions: run this model checkpoint on the store first.",
)
@click.option("--device", default="auto", show_default=True, help="Device for --checkpoint.")
@click.option(
    "--out",
    "-o",
    "out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the metrics as a JSON report to this file.",
)
@click.option(
    "--batch-scenarios",
    type=click.IntRange(min=1),
    default=256,
    show_default=True,
    help="Scenarios per metrics batch (bounds memory; the result does not depend on it).",
)
def evaluate_command(
    store_path: str,
    predictions_path: Path | None,
    checkpoint: Path | None,
    device: str,
    out: Path | None,
    batch_scenarios: int,
) -> None:
    """Compute the WOMD motion metrics (minADE, minFDE, miss rate, overlap rate, mAP,
    soft mAP per type and horizon, plus averages) of predictions on a store, print them
    as a table and optionally save them as JSON.

    Predictions are matched to the store's samples by (scenario_id, object_id); every
    sample must have exactly one prediction.
    """
    store = _open_store(store_path)
    preds = _load_predictions(store, predictions_path, checkpoint, device)
    try:
        results = evaluate(store, preds, batch_scenarios=batch_scenarios)
    except PredictionMismatchError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(report_table(results))
    if out is not None:
        info = {
            "store": str(store_path),
            "predictions": os.fspath(predictions_path or checkpoint),
            "num_predictions": len(preds),
            "num_modes": preds.num_modes,
            "num_scenarios": len(set(preds.scenario_id.tolist())),
        }
        save_report(results, out, info)
        click.echo(f"report written to {out}", err=True)


def _split_authors(value: str) -> list[str]:
    authors = [a.strip() for a in value.split(",") if a.strip()]
    if not authors:
        raise click.BadParameter("give at least one author", param_hint="--authors")
    return authors


@click.command("submit", context_settings=CONTEXT)
@_store_option
@_predictions_option
@click.option(
    "--out",
    "-o",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Directory for the serialized submission shard(s) and the .tar.gz to upload.",
)
@click.option(
    "--account-name",
    required=True,
    help="The email registered at waymo.com/open.",
)
@click.option(
    "--method-name",
    required=True,
    help="Short, unique method name shown on the leaderboard.",
)
@click.option(
    "--authors",
    required=True,
    help="Comma-separated author names, e.g. 'A. Author,B. Author'.",
)
@click.option("--affiliation", required=True, help="The authors' affiliation.")
@click.option("--description", default="", help="A brief description of the method.")
@click.option("--method-link", default="", help="Link to a paper or page about the method.")
@click.option(
    "--num-model-parameters",
    default=None,
    help="Model size as an integer with a K/M/B/T suffix (e.g. 23M), or a plain count.",
)
@click.option(
    "--public-model-name",
    "public_model_names",
    multiple=True,
    help="A public pretrained model used (repeatable); sets uses_public_model_pretraining.",
)
@click.option(
    "--shards",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Number of serialized files to split the scenarios into.",
)
@click.option(
    "--name",
    default="submission",
    show_default=True,
    help="Base name of the output files (NAME.binproto-*, NAME.tar.gz).",
)
@click.option(
    "--allow-partial",
    is_flag=True,
    help="Do not require a prediction for every store sample (and none beyond them).",
)
def submit_command(
    store_path: str,
    predictions_path: Path,
    out_dir: Path,
    account_name: str,
    method_name: str,
    authors: str,
    affiliation: str,
    description: str,
    method_link: str,
    num_model_parameters: str | None,
    public_model_names: tuple[str, ...],
    shards: int,
    name: str,
    allow_partial: bool,
) -> None:
    """Write a Waymo motion-prediction challenge submission: serialized
    MotionChallengeSubmission file(s) and the .tar.gz to upload.

    Each object gets its modes sorted by confidence (best 6 kept), 16 world-frame points
    at 2 Hz each. The predictions are first checked against the store: one prediction for
    every sample, matched by (scenario_id, object_id).
    """
    from motioncnn_model.evaluate import plan_evaluation
    from motioncnn_model.submission import build_submission, write_submission

    store = _open_store(store_path)
    preds = _load_predictions(store, predictions_path)
    if not allow_partial:
        try:
            plan_evaluation(store, preds)
        except PredictionMismatchError as exc:
            raise click.ClickException(f"{exc} (use --allow-partial to submit anyway)") from exc
    try:
        msg = build_submission(
            preds,
            account_name=account_name,
            method_name=method_name,
            authors=_split_authors(authors),
            affiliation=affiliation,
            description=description,
            method_link=method_link,
            uses_public_model_pretraining=bool(public_model_names),
            public_model_names=public_model_names,
            num_model_parameters=num_model_parameters,
        )
        paths = write_submission(msg, out_dir, shards=shards, name=name)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    n_objects = sum(len(s.single_predictions.predictions) for s in msg.scenario_predictions)
    click.echo(
        f"{len(msg.scenario_predictions)} scenarios, {n_objects} objects; "
        f"{len(paths) - 1} serialized file(s) in {out_dir}"
    )
    click.echo(f"upload: {paths[-1]}")


@click.command("visualize", context_settings=CONTEXT)
@_store_option
@_predictions_option
@click.option(
    "--index",
    "-i",
    "indices",
    type=int,
    multiple=True,
    required=True,
    help="Store sample index to draw (repeat for a grid of several).",
)
@click.option(
    "--output",
    "-o",
    "output",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="PNG file to write.",
)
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
def visualize_command(
    store_path: str,
    predictions_path: Path,
    indices: tuple[int, ...],
    output: Path,
    columns: int | None,
    scale: int,
    no_ground_truth: bool,
) -> None:
    """Draw samples' rasters with their predicted modes (coloured by mode, confidences in
    the legend) and the ground truth, to a PNG."""
    from motioncnn_model.visualize import render_predictions

    store = _open_store(store_path)
    preds = _load_predictions(store, predictions_path)
    try:
        path = render_predictions(
            store,
            preds,
            list(indices),
            output,
            columns=columns,
            scale=scale,
            show_ground_truth=not no_ground_truth,
        )
    except (IndexError, KeyError) as exc:
        message = exc.args[0] if exc.args else str(exc)
        raise click.ClickException(str(message)) from exc
    click.echo(f"wrote {path}")


#: The commands to add to the ``motioncnn`` group.
COMMANDS = (evaluate_command, submit_command, visualize_command)
