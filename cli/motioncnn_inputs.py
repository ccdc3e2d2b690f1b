"""The inputs of the ``motioncnn`` commands that read samples and predictions.

``--store`` (a store, or TFRecord shards), the conversion's options for shards
(:data:`shard_options`) and ``--predictions`` are declared here once, with the functions
that open them; :func:`load_predictions` is also where ``evaluate --checkpoint`` predicts
first.

Specification: docs/model.md, "Training from TFRecord shards" and "The predictions file".
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import click

from motioncnn_model.config import DataConfig, TrainConfig
from motioncnn_model.predictions import Predictions
from rasterkit.inputs import Inputs
from rasterkit.options import declared_options
from rasterkit.reading import ConvertOptions
from rasterkit.sample_index import SampleSource
from rasterkit_cli.options import config_options, given_on_command_line

__all__ = [
    "SPEC_FIELDS",
    "checkpoint_shard_options",
    "convert_options",
    "load_checkpoint_model",
    "load_predictions",
    "open_inputs",
    "predictions_option",
    "read_inputs",
    "shard_options",
    "store_option",
]

F = TypeVar("F", bound=Callable[..., Any])

#: The options that make the raster spec (a checkpoint's run recorded them).
SPEC_FIELDS = ("preset", "layers", "params")

#: ``--store``, passed as ``store_path`` (a tuple: one store, or TFRecord shards).
store_option: Callable[[F], F] = click.option(
    "--store",
    "store_path",
    required=True,
    multiple=True,
    metavar="STORE",
    help="Converted rasterkit store (path or URL) the predictions were made on, or the "
    "TFRecord shards themselves (paths, globs, directories, URLs; repeatable).",
)


#: The options of reading TFRecord shards, as the training options offer them.
READ_FIELDS = (
    *SPEC_FIELDS,
    "selection",
    "limit",
    "version",
    "input_format",
    "skip_bad_records",
    "scene_limits",
)

#: The conversion's options for TFRecord shard input (``--preset``, ``--layers``,
#: ``--param``, ``--select``, ``--limit``, ``--womd-version``, ``--input-format``,
#: ``--skip-bad-records``, ``--scene-limit``), as :class:`~motioncnn_model.config.TrainConfig`
#: offers them (declared once, in :class:`~rasterkit.presets.SpecOptions` and
#: :class:`~rasterkit.reading.ConvertOptions`).
shard_options: Callable[[F], F] = config_options(TrainConfig, only=READ_FIELDS)

#: :data:`shard_options` for commands that read shards for a checkpoint's model: the
#: spec options not given are the checkpoint run's (:func:`convert_options`).
checkpoint_shard_options: Callable[[F], F] = config_options(
    TrainConfig,
    only=READ_FIELDS,
    shown_defaults={
        "preset": "the checkpoint run's, else motioncnn",
        "layers": "the checkpoint run's",
        "params": "the checkpoint run's",
    },
)


def read_inputs(paths: Sequence[str]) -> Inputs:
    """``--store``'s paths sorted out once (:func:`rasterkit.inputs.classify_inputs`):
    stores or TFRecord shards; a usage error for a mix."""
    from rasterkit.inputs import classify_inputs

    try:
        return classify_inputs(list(paths))
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None


def convert_options(
    ctx: click.Context,
    values: Mapping[str, Any],
    inputs: Inputs,
    trained: TrainConfig | None = None,
) -> ConvertOptions | None:
    """The conversion options of :func:`shard_options`' values for reading ``inputs``
    (:func:`read_inputs`); None where they are stores (which carry their own spec:
    giving these options then is a usage error). The spec options not given on the
    command line are taken from ``trained`` (a checkpoint's run options) where it has
    them, so that shards are drawn as the model was trained."""
    from rasterkit.errors import LayerError
    from rasterkit.presets import ParamSyntaxError

    given = given_on_command_line(ctx, READ_FIELDS)
    if inputs.stores:
        if given:
            flags = {d.name: d.long_flag for d in declared_options(TrainConfig)}
            named = [flags[k] for k in READ_FIELDS if k in given]
            raise click.UsageError(
                f"{', '.join(named)} {'applies' if len(named) == 1 else 'apply'} to TFRecord "
                "shard input; a store carries the spec and selection it was converted with"
            )
        return None
    read = {k: values[k] for k in READ_FIELDS}
    for k in SPEC_FIELDS:
        if trained is not None and k not in given and getattr(trained.data, k) is not None:
            read[k] = getattr(trained.data, k)
    try:
        return DataConfig(train=list(inputs.items), **read).convert_options()
    except ParamSyntaxError as exc:
        raise click.BadParameter(str(exc), param_hint="--param") from None
    except LayerError as exc:
        raise click.ClickException(str(exc)) from None


def predictions_option(required: bool = True) -> Callable[[F], F]:
    """``--predictions``, passed as ``predictions_path`` (a :class:`~pathlib.Path`)."""
    return click.option(
        "--predictions",
        "predictions_path",
        required=required,
        default=None,
        type=click.Path(exists=True, dir_okay=False, path_type=Path),
        metavar="PREDS",
        help="Predictions .npz (confidences, trajectories_world, object_id, scenario_id).",
    )


def open_inputs(inputs: Inputs, options: ConvertOptions | None = None) -> SampleSource:
    """The store of ``inputs`` (:func:`read_inputs`; exactly one), or the samples of the
    TFRecord shards they name, read with ``options``
    (:func:`rasterkit.inputs.open_samples`): what reads like a store. A click error if
    they do not open."""
    from rasterkit.inputs import open_samples

    try:
        samples = open_samples(inputs, options)
    except Exception as exc:
        shown = ", ".join(map(str, inputs.items))
        raise click.ClickException(f"cannot open {shown}: {exc}") from exc
    if hasattr(samples, "summary_lines"):
        for line in samples.summary_lines():
            click.echo(line, err=True)
    return samples


def load_checkpoint_model(checkpoint: Path | None, device: str = "auto") -> Any:
    """``(model, run options, device)`` of ``--checkpoint`` (None without one): loaded
    once, so that its options can say how to read shards before it predicts on them."""
    if checkpoint is None:
        return None
    from motioncnn_model.checkpoint import load_model
    from motioncnn_model.loader import resolve_device

    dev = resolve_device(device)
    model, config = load_model(checkpoint, dev)
    return model, config, dev


def load_predictions(
    store: SampleSource, predictions_path: Path | None, loaded: Any = None
) -> Predictions:
    """The predictions to work on: read from ``--predictions``, or made by running the
    checkpoint model ``loaded`` (:func:`load_checkpoint_model`) on ``store`` (the one
    place where the source is chosen)."""
    if (predictions_path is None) == (loaded is None):
        raise click.UsageError("give exactly one of --predictions and --checkpoint")
    if loaded is not None:
        from motioncnn_model.predict import predict

        model, config, dev = loaded
        raw = predict(model, store, device=dev, transpose_hw=config.model.transpose_hw)
        return Predictions.load(raw)
    try:
        return Predictions.load(predictions_path)
    except (OSError, ValueError) as exc:
        raise click.ClickException(f"invalid predictions {predictions_path}: {exc}") from exc
