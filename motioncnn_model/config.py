"""The options of a training run, each declared once, and the rules for resuming a run.

:class:`TrainConfig` is the one declaration of the training options. Every field is
declared with :func:`rasterkit.options.option`: its name, type and default are the
dataclass field's, its :class:`~rasterkit.options.Option` metadata holds the rest (help
text, flag name if it differs, short flag, metavar, bounds or choices, whether the value
is a path, and whether a resumed run may change it). From that one declaration:

* ``motioncnn train`` generates its command-line options
  (:func:`rasterkit_cli.options.config_options`);
* ``config.json`` stores :meth:`TrainConfig.to_dict` under ``"options"``;
* a resumed run is checked by :func:`check_resume` against :data:`FIXED_ON_RESUME`, the
  fields declared ``resumable=False``.

Adding an option is one new field here (and the code that uses it). The options of
TFRecord shard input (``--preset``, ``--layers``, ``--param``, ``--select``, ``--limit``,
``--womd-version``, ``--input-format``, ``--skip-bad-records``, ``--scene-limit``) are
the conversion's, offered here with :func:`~rasterkit.options.option_like` (declared once, in
:class:`~rasterkit.presets.SpecOptions` and :class:`~rasterkit.reading.ConvertOptions`);
:meth:`TrainConfig.convert_options` turns them into the conversion's options.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rasterkit.options import declared_options, option, option_like
from rasterkit.presets import SpecOptions
from rasterkit.reading import ConvertOptions

__all__ = [
    "DEFAULT_STEPS",
    "DEFAULT_WINDOW",
    "FIXED_ON_RESUME",
    "SHARD_OPTIONS",
    "TrainConfig",
    "check_resume",
    "merge_resume_options",
]

#: The paper's schedule length: 60 epochs of 5,675 iterations (1/8 of WOMD, batch 48).
DEFAULT_STEPS = 340_500

#: The values of ``loss_normalize`` (see :mod:`motioncnn_model.loss`).
LOSS_NORMALIZE = ("none", "valid_steps")
_SHARDS = "Shard input: "
#: Global batches per shuffle window of shard input (:mod:`motioncnn_model.sampler`).
DEFAULT_WINDOW = 4


@dataclass
class TrainConfig:
    """Every option of a training run (the CLI's options, one to one).

    ``steps`` wins over ``epochs``; with neither, :data:`DEFAULT_STEPS`. ``amp`` and
    ``channels_last`` default to on for CUDA, off otherwise. ``val_every`` /
    ``checkpoint_every`` of 0 mean only at the end. ``val_limit`` validates on a fixed
    random subset of that many samples; ``train_fraction`` trains on a fixed random
    fraction of the training stores. The field order is the key order of config.json.
    """

    # (RUF009: option() returns a dataclasses.field; a list default is a factory.)
    train: list[str] = option(  # noqa: RUF009
        help="Training store, or TFRecord shards: paths, globs, directories, URLs (repeatable).",
        path="store",
        metavar="STORE",
        resumable=False,
    )
    out: str = option(help="Run directory.", short="-o", path="dir", resumable=True)
    val: list[str] = option(  # noqa: RUF009
        default_factory=list,
        help="Validation store, or TFRecord shards (repeatable).",
        path="store",
        metavar="STORE",
        resumable=True,
    )
    # -- TFRecord shard input: the conversion's options (stores carry their own)
    preset: str = option_like(SpecOptions, "preset", help_prefix=_SHARDS)
    layers: str | None = option_like(SpecOptions, "layers", help_prefix=_SHARDS)
    params: list[str] = option_like(SpecOptions, "params", help_prefix=_SHARDS)  # noqa: RUF009
    selection: str = option_like(ConvertOptions, "selection", help_prefix=_SHARDS)
    limit: int | None = option_like(ConvertOptions, "limit", help_prefix=_SHARDS)
    version: str | None = option_like(ConvertOptions, "version", help_prefix=_SHARDS)
    input_format: str = option_like(ConvertOptions, "input_format", help_prefix=_SHARDS)
    skip_bad_records: bool = option_like(ConvertOptions, "skip_bad_records", help_prefix=_SHARDS)
    scene_limits: list[str] = option_like(  # noqa: RUF009
        ConvertOptions, "scene_limits", help_prefix=_SHARDS
    )
    shuffle_window: int = option(
        DEFAULT_WINDOW,
        help=_SHARDS + "global batches per shuffle window: scenes are shuffled, then their "
        "samples within windows of N batches (see docs/model.md).",
        metavar="N",
        min=1,
        resumable=False,
    )
    backbone: str = option("xception71", help="timm model name.", resumable=False)
    pretrained: bool = option(
        False, help="Download timm's ImageNet weights (at the start of a run).", resumable=True
    )
    weights: str | None = option(
        None,
        help="Local backbone or MotionCNN weights (at the start of a run).",
        path="file",
        resumable=True,
    )
    n_modes: int = option(6, help="Predicted trajectories (K).", min=1, resumable=False)
    batch_size: int = option(
        48, help="Samples per step (per process under --ddp).", min=1, resumable=False
    )
    lr: float = option(1e-3, help="AdamW learning rate.", resumable=False)
    weight_decay: float = option(1e-2, help="AdamW weight decay.", resumable=False)
    t0: int = option(
        11_350, help="CosineAnnealingWarmRestarts T_0 (iterations).", min=1, resumable=False
    )
    t_mult: int = option(1, help="CosineAnnealingWarmRestarts T_mult.", min=1, resumable=False)
    eta_min: float = option(
        1e-5, help="CosineAnnealingWarmRestarts eta_min (lowest lr).", resumable=False
    )
    steps: int | None = option(
        None, help=f"Iterations [{DEFAULT_STEPS}, the paper's].", min=0, resumable=True
    )
    epochs: float | None = option(None, help="Epochs instead of --steps.", resumable=True)
    val_every: int = option(
        2000, help="Validate every M steps (0: only at the end).", min=0, resumable=True
    )
    val_limit: int | None = option(
        None, help="Validate on a fixed random subset of N samples.", min=1, resumable=True
    )
    val_batch_size: int | None = option(
        None, help="Validation batch size [--batch-size].", min=1, resumable=True
    )
    train_fraction: float | None = option(
        None, help="Train on a fixed random fraction.", min=0, max=1, resumable=False
    )
    checkpoint_every: int = option(
        1000, help="Checkpoint every M steps (0: only at the end).", min=0, resumable=True
    )
    log_every: int = option(50, help="Metrics line every M steps.", min=1, resumable=True)
    workers: int = option(
        4, help="Loader worker processes (0: read in the main process).", min=0, resumable=True
    )
    transport: str = option(
        "auto",
        help="How rasters leave the workers.",
        choices=("auto", "compressed", "packed", "raw"),
        resumable=True,
    )
    seed: int = option(0, help="Sampler order, augmentation, initial weights.", resumable=False)
    device: str = option("auto", help="cpu, cuda, cuda:1, ... or auto.", resumable=True)
    amp: bool | None = option(None, help="bf16 autocast [on for CUDA].", resumable=True)
    channels_last: bool | None = option(
        None, help="Channels-last memory format [on for CUDA].", resumable=True
    )
    compile: bool = option(False, help="torch.compile the model.", resumable=True)
    loss_normalize: str = option(
        "none",
        help="none: the authors' sum over valid steps.",
        choices=LOSS_NORMALIZE,
        resumable=False,
    )
    transpose_hw: bool = option(
        False, help="Feed (C, W, H) like the authors' code.", resumable=False
    )
    mirror_p: float = option(
        0.0, help="Mirror augmentation probability.", min=0, max=1, resumable=False
    )
    aug_rotate: float = option(
        0.0,
        help=_SHARDS + "turn each sample's agent frame by up to DEG degrees either way.",
        metavar="DEG",
        min=0,
        resumable=False,
    )
    aug_shift: float = option(
        0.0,
        help=_SHARDS + "shift each target's position by up to M metres along each axis.",
        metavar="M",
        min=0,
        resumable=False,
    )
    grad_clip: float | None = option(None, help="Clip the gradient norm.", resumable=False)
    tensorboard: bool = option(True, help="Write TensorBoard events.", resumable=True)
    progress: bool | None = option(
        None,
        help="A progress bar, or plain lines on stderr [a bar on a terminal].",
        resumable=True,
    )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able options (the ``options`` of config.json and of a checkpoint)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Options from :meth:`to_dict` output (unknown keys are ignored)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def check(self) -> None:
        """Raise :class:`ValueError` for options no run can start with."""
        if not self.train:
            raise ValueError("no training store given")
        if self.loss_normalize not in LOSS_NORMALIZE:
            raise ValueError("loss_normalize must be 'none' or 'valid_steps'")

    def convert_options(self) -> ConvertOptions:
        """The conversion's options of shard input: how shards become samples (raises
        for a bad preset, layer or parameter)."""
        spec = SpecOptions(self.preset, self.layers, list(self.params)).spec()
        return ConvertOptions(
            spec=spec,
            selection=self.selection,
            limit=self.limit,
            version=self.version,
            input_format=self.input_format,
            skip_bad_records=self.skip_bad_records,
            scene_limits=list(self.scene_limits),
        )

    def shard_options_given(self) -> list[str]:
        """The flags of the :data:`SHARD_OPTIONS` set to other than their defaults
        (an error with store input, which carries its own spec and selection)."""
        defaults = {d.name: d for d in declared_options(TrainConfig)}
        return [
            defaults[k].long_flag for k in SHARD_OPTIONS if getattr(self, k) != defaults[k].default
        ]


#: The options of TFRecord shard input (ignored by, and refused with, store input).
SHARD_OPTIONS: tuple[str, ...] = (
    "preset",
    "layers",
    "params",
    "selection",
    "limit",
    "version",
    "input_format",
    "skip_bad_records",
    "scene_limits",
    "shuffle_window",
    "aug_rotate",
    "aug_shift",
)

#: Options that must not change when a run is resumed (they define what is trained):
#: the fields declared ``resumable=False``.
FIXED_ON_RESUME: tuple[str, ...] = tuple(
    d.name for d in declared_options(TrainConfig) if not d.spec.resumable
)


def check_resume(saved: Mapping[str, Any], config: TrainConfig) -> None:
    """Raise :class:`ValueError` if ``config`` changes an option of :data:`FIXED_ON_RESUME`
    from the run's ``saved`` options (store lists compare as absolute paths)."""
    now = config.to_dict()
    diffs = [k for k in FIXED_ON_RESUME if _norm(saved.get(k)) != _norm(now.get(k))]
    if diffs:
        detail = ", ".join(f"{k}: {saved.get(k)!r} -> {now.get(k)!r}" for k in diffs)
        raise ValueError(f"cannot resume with different options ({detail})")


def _norm(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [os.path.abspath(v) if isinstance(v, str) else v for v in value]
    return value


def merge_resume_options(saved: Mapping[str, Any], given: Mapping[str, Any]) -> TrainConfig:
    """The config of a resumed run: the saved options with ``given`` ones on top."""
    base = dict(saved)
    base.update(given)
    return TrainConfig.from_dict(base)
