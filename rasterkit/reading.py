"""Reading WOMD records for a conversion: its options and one record's scene.

Below both the conversion (:mod:`rasterkit.convert`) and the TFRecord shard readers
(:mod:`rasterkit.shard_index`, :mod:`rasterkit.shard_samples`), so that readers of
shards share the conversion's options and bad-record policy without importing its
orchestration: :class:`ConvertOptions` (everything about a conversion but where its
inputs and output are) and :func:`read_scene` (a record's scene, its known defects
repaired and its values checked; bad records per ``skip_bad_records``). The policy
is in docs/user-guide.md, "Bad input".
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

from rasterkit.errors import CorruptRecordError, RecordError
from rasterkit.limits import SceneLimits, validate_scene
from rasterkit.options import DeclaredOption, declared_options, option
from rasterkit.presets import RasterSpec
from rasterkit.repair import repair_scene
from rasterkit.samples import SELECTIONS
from rasterkit.scene import Scene
from rasterkit.store import DEFAULT_RASTER_CODEC, DEFAULT_SHARD_SAMPLES, RASTER_CODECS
from rasterkit.womd.features import ROADGRAPH_SAMPLES
from rasterkit.womd.formats import INPUT_FORMATS, ShardFormat

__all__ = ["ConvertOptions", "read_scene"]


@dataclass(frozen=True)
class ConvertOptions:
    """Everything about a conversion except where its inputs and output are.

    ``spec`` says what the rasters look like; every other field is an option, declared
    once here (:func:`~rasterkit.options.option`: help text, command-line flag), from
    which ``rasterkit convert`` makes its options and which the store records
    (:meth:`store_options`).
    """

    spec: RasterSpec
    selection: str = option(
        "tracks_to_predict",
        help="Which agents become samples.",
        flag="select",
        choices=SELECTIONS,
        resumable=False,
    )
    limit: int | None = option(
        None, help="Read at most N records of each shard.", min=1, resumable=False
    )
    version: str | None = option(
        None,
        help="WOMD version of the inputs: of tf.Example records, their roadgraph size "
        "[detected per record]; of Scenario records, the conversion rules [1.2].",
        flag="womd-version",
        choices=tuple(ROADGRAPH_SAMPLES),
        resumable=False,
    )
    input_format: str = option(
        "auto",
        help="Record format of the input shards: tf_example, scenario, or auto "
        "(detected per shard, on its first record).",
        choices=INPUT_FORMATS,
        resumable=False,
    )
    skip_bad_records: bool = option(
        False,
        help="Skip (and count) records that fail to parse instead of failing their shard "
        "(broken framing always fails it).",
        resumable=False,
    )
    scene_limits: list[str] = option(  # noqa: RUF009
        default_factory=list,
        help="Change a plausibility limit, NAME=VALUE (repeatable), e.g. max_coordinate=1e6; "
        "a scene beyond one is a bad record (limits: docs/user-guide.md, Bad input).",
        flag="scene-limit",
        metavar="NAME=VALUE",
        resumable=False,
    )
    raster_codec: str = option(
        DEFAULT_RASTER_CODEC,
        help="Raster codec (sizes and speeds: docs/store-format.md).",
        choices=tuple(RASTER_CODECS),
        flag="codec",
        resumable=False,
    )
    shard_samples: int = option(
        DEFAULT_SHARD_SAMPLES, help="Samples per raster shard file.", cli=False, resumable=False
    )

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {', '.join(SELECTIONS)}")
        if self.limit is not None and self.limit < 1:
            raise ValueError("limit must be >= 1")
        _ = self.limits  # a bad NAME=VALUE fails here

    @cached_property
    def limits(self) -> SceneLimits:
        """The :class:`~rasterkit.limits.SceneLimits` of ``scene_limits``."""
        return SceneLimits().with_overrides(self.scene_limits)

    @classmethod
    def declared(cls) -> tuple[DeclaredOption, ...]:
        """Every option (every field but ``spec``) with its declaration, in order."""
        return declared_options(cls, exclude=("spec",))

    def store_options(self) -> dict[str, Any]:
        """The options recorded in the store (everything but the spec, stored apart).

        ``input_format`` only where it is not ``"auto"``: stores of the default run are
        recorded as before the option existed (and such older stores resume); the
        format each shard had is in its source's provenance
        (:class:`rasterkit.convert.ShardResult`).
        ``scene_limits`` likewise only where some are given."""
        d = asdict(self)
        d.pop("spec")
        if d["input_format"] == "auto":
            del d["input_format"]
        if not d["scene_limits"]:
            del d["scene_limits"]
        return d


def read_scene(
    raw: bytes,
    source: str,
    index: int,
    options: ConvertOptions,
    skipped: Counter,
    warnings: list[str],
    shard: ShardFormat | None = None,
    repairs: list[dict[str, Any]] | None = None,
) -> Scene | None:
    """The record's scene, its known defects repaired (:func:`~rasterkit.repair.
    repair_scene`, each repair appended to ``repairs``) and checked against
    ``options.limits`` (:func:`~rasterkit.limits.validate_scene`); None for a bad
    record (one that does not parse or breaks a limit) skipped by
    ``skip_bad_records`` (counted in ``skipped`` by error class, the first 20
    messages kept in ``warnings``). Broken framing always raises. ``shard`` holds the
    shard's record format from record to record (see
    :class:`~rasterkit.womd.formats.ShardFormat`); without it the record is read in
    ``options.input_format`` on its own (``auto``: detected)."""
    if shard is None:
        shard = ShardFormat(options.input_format, version=options.version, source=source)
    try:
        scene, fixed = repair_scene(shard.parse(raw, index), options.limits, options.selection)
        validate_scene(scene, options.limits, source=source, index=index)
        if repairs is not None:
            repairs.extend(r.to_dict(index) for r in fixed)
        return scene
    except CorruptRecordError:
        raise
    except RecordError as exc:
        if not options.skip_bad_records:
            raise
        skipped[f"bad record ({type(exc).__name__})"] += 1
        if len(warnings) < 20:
            warnings.append(str(exc))
        return None
