"""The options of a training run, each declared once, grouped by concern, and the rules
for resuming a run.

:class:`TrainConfig` is a frozen tree of option groups (:class:`DataConfig`,
:class:`ModelConfig`, :class:`OptimConfig`, :class:`ScheduleConfig`,
:class:`LoopConfig`, :class:`AugmentConfig`, :class:`RuntimeConfig`), changed with
:func:`dataclasses.replace`; :data:`PAPER_RECIPE` is the paper's recipe (the defaults).
How the options are declared, stored, offered on the command line and checked on resume
is specified in docs/model.md ("The options of a run").
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rasterkit.options import (
    DeclaredOption,
    declared_options,
    from_values,
    group,
    option,
    option_like,
)
from rasterkit.presets import SpecOptions
from rasterkit.reading import ConvertOptions

__all__ = [
    "DEFAULT_STEPS",
    "DEFAULT_WINDOW",
    "FIXED_ON_RESUME",
    "PAPER_RECIPE",
    "SHARD_OPTIONS",
    "AugmentConfig",
    "DataConfig",
    "LoopConfig",
    "ModelConfig",
    "OptimConfig",
    "RuntimeConfig",
    "ScheduleConfig",
    "TrainConfig",
    "check_resume",
]

#: The paper's schedule length: 60 epochs of 5,675 iterations (1/8 of WOMD, batch 48).
DEFAULT_STEPS = 340_500

#: The values of ``loss_normalize`` (see :mod:`motioncnn_model.loss`).
LOSS_NORMALIZE = ("none", "valid_steps")
_SHARDS = "Shard input: "
#: Global batches per shuffle window of shard input (:mod:`motioncnn_model.sampler`).
DEFAULT_WINDOW = 4

# (RUF009 below: option() returns a dataclasses.field; a list default is a factory.)


@dataclass(frozen=True)
class DataConfig:
    """What is read: the training and validation inputs, how TFRecord shards become
    samples (the conversion's options, offered with
    :func:`~rasterkit.options.option_like`), their order, and the subsets used.
    ``val_limit`` validates on a fixed random subset of that many samples;
    ``train_fraction`` trains on a fixed random fraction of the training inputs."""

    train: list[str] = option(  # noqa: RUF009
        help="Training store, or TFRecord shards: paths, globs, directories, URLs (repeatable).",
        path="store",
        metavar="STORE",
        resumable=False,
    )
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
    val_limit: int | None = option(
        None, help="Validate on a fixed random subset of N samples.", min=1, resumable=True
    )
    train_fraction: float | None = option(
        None, help="Train on a fixed random fraction.", min=0, max=1, resumable=False
    )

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


@dataclass(frozen=True)
class ModelConfig:
    """The network (:class:`~motioncnn_model.model.MotionCNN`), its initial weights at
    the start of a run, and the layout its input is fed in."""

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
    transpose_hw: bool = option(
        False, help="Feed (C, W, H) like the authors' code.", resumable=False
    )


@dataclass(frozen=True)
class OptimConfig:
    """The optimisation step: batch, AdamW, the loss, gradient clipping."""

    batch_size: int = option(
        48, help="Samples per step (per process under --ddp).", min=1, resumable=False
    )
    lr: float = option(1e-3, help="AdamW learning rate.", resumable=False)
    weight_decay: float = option(1e-2, help="AdamW weight decay.", resumable=False)
    loss_normalize: str = option(
        "none",
        help="none: the authors' sum over valid steps.",
        choices=LOSS_NORMALIZE,
        resumable=False,
    )
    grad_clip: float | None = option(None, help="Clip the gradient norm.", resumable=False)


@dataclass(frozen=True)
class ScheduleConfig:
    """The learning-rate schedule (cosine annealing with warm restarts, stepped every
    iteration) and the run's length: ``steps`` wins over ``epochs``; with neither,
    :data:`DEFAULT_STEPS`."""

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


@dataclass(frozen=True)
class LoopConfig:
    """What the step loop does between steps, and the run's seed. ``val_every`` /
    ``checkpoint_every`` of 0 mean only at the end."""

    val_every: int = option(
        2000, help="Validate every M steps (0: only at the end).", min=0, resumable=True
    )
    val_batch_size: int | None = option(
        None, help="Validation batch size [--batch-size].", min=1, resumable=True
    )
    checkpoint_every: int = option(
        1000, help="Checkpoint every M steps (0: only at the end).", min=0, resumable=True
    )
    log_every: int = option(50, help="Metrics line every M steps.", min=1, resumable=True)
    seed: int = option(0, help="Sampler order, augmentation, initial weights.", resumable=False)


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation (off by default): mirroring, and for shard input moved agent frames."""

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


@dataclass(frozen=True)
class RuntimeConfig:
    """Where and how the run executes: its directory, the loader's processes, the
    device and its settings, what it reports. ``amp`` and ``channels_last`` default to
    on for CUDA, off otherwise."""

    out: str = option(help="Run directory.", short="-o", path="dir", resumable=True)
    workers: int = option(
        4, help="Loader worker processes (0: read in the main process).", min=0, resumable=True
    )
    transport: str = option(
        "auto",
        help="How rasters leave the workers.",
        choices=("auto", "compressed", "packed", "raw"),
        resumable=True,
    )
    device: str = option("auto", help="cpu, cuda, cuda:1, ... or auto.", resumable=True)
    amp: bool | None = option(None, help="bf16 autocast [on for CUDA].", resumable=True)
    channels_last: bool | None = option(
        None, help="Channels-last memory format [on for CUDA].", resumable=True
    )
    compile: bool = option(False, help="torch.compile the model.", resumable=True)
    tensorboard: bool = option(True, help="Write TensorBoard events.", resumable=True)
    progress: bool | None = option(
        None,
        help="A progress bar, or plain lines on stderr [a bar on a terminal].",
        resumable=True,
    )


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Every option of a training run (the CLI's options, one to one), by group.

    ``data`` (its ``train`` inputs) and ``runtime`` (its ``out`` directory) are always
    given; the other groups default to the paper's recipe. The field order (groups, then
    their fields) is the key order of config.json's ``options``.
    """

    # (RUF009: group() returns a dataclasses.field whose default is a factory.)
    data: DataConfig = group()  # noqa: RUF009
    model: ModelConfig = group(ModelConfig)  # noqa: RUF009
    optim: OptimConfig = group(OptimConfig)  # noqa: RUF009
    schedule: ScheduleConfig = group(ScheduleConfig)  # noqa: RUF009
    loop: LoopConfig = group(LoopConfig)  # noqa: RUF009
    augment: AugmentConfig = group(AugmentConfig)  # noqa: RUF009
    runtime: RuntimeConfig = group()  # noqa: RUF009

    def to_dict(self) -> dict[str, Any]:
        """JSON-able options, one dict per group (the ``options`` of config.json and the
        ``config`` of a checkpoint)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        """Options from :meth:`to_dict` output, or from the flat dict of one option per
        key that runs wrote before the options were grouped (unknown keys are ignored;
        options absent take their defaults)."""
        return from_values(cls, _saved_values(d))

    def check(self) -> None:
        """Raise :class:`ValueError` for options no run can start with."""
        if not self.data.train:
            raise ValueError("no training store given")
        if self.optim.loss_normalize not in LOSS_NORMALIZE:
            raise ValueError("loss_normalize must be 'none' or 'valid_steps'")

    def shard_options_given(self) -> list[str]:
        """The flags of the :data:`SHARD_OPTIONS` set to other than their defaults
        (an error with store input, which carries its own spec and selection)."""
        return [d.long_flag for d in _OPTIONS if d.name in SHARD_OPTIONS and _changed(d, self)]


def _changed(d: DeclaredOption, config: TrainConfig) -> bool:
    return d.value_of(config) != d.default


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

#: Every option of a run, in order (each with its group path).
_OPTIONS: tuple[DeclaredOption, ...] = declared_options(TrainConfig)

#: Options that must not change when a run is resumed (they define what is trained):
#: the fields declared ``resumable=False``.
FIXED_ON_RESUME: tuple[str, ...] = tuple(d.name for d in _OPTIONS if not d.spec.resumable)

#: The MotionCNN paper's recipe (Konev, Brodt, Sanakoyeu 2021; the authors' code):
#: Xception71, batch 48, AdamW lr 1e-3 weight decay 1e-2, cosine warm restarts
#: (T_0 11,350 iterations, T_mult 1, eta_min 1e-5) stepped every iteration,
#: :data:`DEFAULT_STEPS` iterations, the authors' unnormalised loss. These are the
#: declared defaults; a run of it gives its inputs and directory, e.g.
#: ``replace(PAPER_RECIPE, data=DataConfig(train=[...]), runtime=RuntimeConfig(out=...))``.
PAPER_RECIPE = TrainConfig(data=DataConfig(train=[]), runtime=RuntimeConfig(out=""))


def _saved_values(saved: Mapping[str, Any]) -> dict[str, Any]:
    """The options present in a run's ``saved`` options, by name: grouped as
    :meth:`TrainConfig.to_dict` writes them, or flat as runs wrote them before."""
    values = {}
    for d in _OPTIONS:
        group = saved.get(d.path[0]) if len(d.path) > 1 else None
        if isinstance(group, Mapping) and d.name in group:
            values[d.name] = group[d.name]
        elif d.name in saved:
            values[d.name] = saved[d.name]
    return values


def check_resume(saved: Mapping[str, Any], config: TrainConfig) -> None:
    """Raise :class:`ValueError` if ``config`` changes an option of :data:`FIXED_ON_RESUME`
    from the run's ``saved`` options (grouped or flat; store lists compare as absolute
    paths)."""
    before = _saved_values(saved)
    now = {d.name: d.value_of(config) for d in _OPTIONS}
    diffs = [k for k in FIXED_ON_RESUME if _norm(before.get(k)) != _norm(now[k])]
    if diffs:
        detail = ", ".join(f"{k}: {before.get(k)!r} -> {now[k]!r}" for k in diffs)
        raise ValueError(f"cannot resume with different options ({detail})")


def _norm(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [os.path.abspath(v) if isinstance(v, str) else v for v in value]
    return value
