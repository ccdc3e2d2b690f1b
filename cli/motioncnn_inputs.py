"""The inputs of the ``motioncnn evaluate``, ``submit`` and ``visualize`` commands.

Each works on a converted store and the predictions made on it: ``--store`` and
``--predictions`` (the ``.npz`` that ``motioncnn predict`` writes, or any model's
predictions with the same keys) are declared here once, with the functions that open
them; :func:`load_predictions` is also where ``evaluate --checkpoint`` predicts first.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

from motioncnn_model.evaluate import Predictions

__all__ = ["load_predictions", "open_store", "predictions_option", "store_option"]

F = TypeVar("F", bound=Callable[..., Any])

#: ``--store``, passed as ``store_path``.
store_option: Callable[[F], F] = click.option(
    "--store",
    "store_path",
    required=True,
    metavar="STORE",
    help="Converted rasterkit store (path or URL) the predictions were made on.",
)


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


def open_store(path: str) -> Any:
    """The store at ``path`` (a click error if it does not open)."""
    from rasterkit.store import open_store as open_rasterkit_store

    try:
        return open_rasterkit_store(path)
    except Exception as exc:
        raise click.ClickException(f"cannot open store {path}: {exc}") from exc


def load_predictions(
    store: Any,
    predictions_path: Path | None,
    checkpoint: Path | None = None,
    device: str = "auto",
) -> Predictions:
    """The predictions to work on: read from ``--predictions``, or made by running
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
