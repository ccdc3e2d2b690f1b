"""The ``motioncnn submit`` command: a Waymo motion-prediction challenge submission."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from motioncnn_model.predictions import PredictionMismatchError
from rasterkit.sample_index import SampleSource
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

__all__ = ["submit_command"]


def _split_authors(value: str) -> list[str]:
    authors = [a.strip() for a in value.split(",") if a.strip()]
    if not authors:
        raise click.BadParameter("give at least one author", param_hint="--authors")
    return authors


def _warn_unless_tracks_to_predict(store: SampleSource, n_objects: int, n_scenarios: int) -> None:
    """The challenge scores the tracks to predict (at most 8 a scenario): say so where the
    samples were selected otherwise (``--select all`` or ``objects_of_interest``)."""
    selection = (store.attrs.get("options") or {}).get("selection", "tracks_to_predict")
    if selection != "tracks_to_predict":
        click.echo(
            f"warning: the samples were selected with --select {selection}: the submission "
            f"holds {n_objects} objects in {n_scenarios} scenarios, where the challenge wants "
            "each scenario's tracks to predict (at most 8); convert (or read the shards) "
            "with the default --select tracks_to_predict for a submission",
            err=True,
        )


@click.command("submit", context_settings=CONTEXT)
@store_option
@predictions_option()
@out_option(
    "Directory for the serialized submission shard(s) and the .tar.gz to upload.", kind="dir"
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
@shard_options
@click.pass_context
def submit_command(
    ctx: click.Context,
    store_path: tuple[str, ...],
    predictions_path: Path,
    out: Path,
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
    **read_options: Any,
) -> None:
    """Write a Waymo motion-prediction challenge submission: serialized
    MotionChallengeSubmission file(s) and the .tar.gz to upload.

    Each object gets its modes sorted by confidence (best 6 kept), 16 world-frame points
    at 2 Hz each. The predictions are first checked against the store: one prediction for
    every sample, matched by (scenario_id, object_id).
    """
    from motioncnn_model.evaluate import plan_evaluation
    from motioncnn_model.submission import build_submission, write_submission

    inputs = read_inputs(store_path)
    store = open_inputs(inputs, convert_options(ctx, read_options, inputs))
    preds = load_predictions(store, predictions_path)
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
        paths = write_submission(msg, out, shards=shards, name=name)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    n_objects = sum(len(s.single_predictions.predictions) for s in msg.scenario_predictions)
    click.echo(
        f"{len(msg.scenario_predictions)} scenarios, {n_objects} objects; "
        f"{len(paths) - 1} serialized file(s) in {out}"
    )
    _warn_unless_tracks_to_predict(store, n_objects, len(msg.scenario_predictions))
    click.echo(f"upload: {paths[-1]}")
