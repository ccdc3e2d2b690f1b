"""Configuration and enumerations of the WOMD motion metrics (``docs/metrics.md`` §0-§3).

Part of :mod:`motioncnn_model.metrics`, which re-exports every public name here; import them
from there.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "REPORTED_OBJECT_TYPES",
    "MetricsConfig",
    "ObjectType",
    "StepConfig",
    "TrajectoryType",
    "breakdown_names",
]


class ObjectType(enum.IntEnum):
    """``Track.ObjectType`` of the WOMD scenario proto (the values of ``object_type``)."""

    TYPE_UNSET = 0
    TYPE_VEHICLE = 1
    TYPE_PEDESTRIAN = 2
    TYPE_CYCLIST = 3
    TYPE_OTHER = 4


class TrajectoryType(enum.IntEnum):
    """Trajectory-type buckets of mAP, with the enum values of ``motion_metrics_utils.h``."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7


#: The object types the op reports, in its (type-major) output order.
REPORTED_OBJECT_TYPES: tuple[ObjectType, ...] = (
    ObjectType.TYPE_VEHICLE,
    ObjectType.TYPE_PEDESTRIAN,
    ObjectType.TYPE_CYCLIST,
)

#: Metric names, in the order of the result dict (soft mAP is not an op output, §8).
METRIC_NAMES: tuple[str, ...] = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "softmAP")


@dataclasses.dataclass(frozen=True)
class StepConfig:
    """One ``step_configurations`` entry: a measurement step and its miss thresholds (m)."""

    measurement_step: int
    lateral_miss_threshold: float
    longitudinal_miss_threshold: float


@dataclasses.dataclass(frozen=True)
class MetricsConfig:
    """``MotionMetricsConfig`` of the 2021/2022 challenge (``GetChallengeConfig()``, §0).

    Float fields are stored by the op in float32 proto fields; the computation uses those
    float32 values, as the op does.
    """

    track_steps_per_second: int = 10
    prediction_steps_per_second: int = 2
    track_history_samples: int = 10
    track_future_samples: int = 80
    speed_lower_bound: float = 1.4
    speed_upper_bound: float = 11.0
    speed_scale_lower: float = 0.5
    speed_scale_upper: float = 1.0
    step_configurations: tuple[StepConfig, ...] = (
        StepConfig(5, 1.0, 2.0),
        StepConfig(9, 1.8, 3.6),
        StepConfig(15, 3.0, 6.0),
    )
    max_predictions: int = 6

    def __post_init__(self) -> None:
        """Check the config as ``ValidateConfig`` does, plus what the numpy code needs."""
        tps, pps = self.track_steps_per_second, self.prediction_steps_per_second
        if pps <= 0 or tps <= 0 or pps > tps or tps % pps != 0:
            raise ValueError(
                "track_steps_per_second must be a positive integer multiple of "
                f"prediction_steps_per_second, got {tps} and {pps}"
            )
        if self.max_predictions < 1:
            raise ValueError(f"max_predictions must be >= 1, got {self.max_predictions}")
        if self.speed_lower_bound >= self.speed_upper_bound:
            raise ValueError("speed_upper_bound must be greater than speed_lower_bound")
        if not self.step_configurations:
            raise ValueError("step_configurations must not be empty")
        steps = [sc.measurement_step for sc in self.step_configurations]
        if len(set(steps)) != len(steps):
            raise ValueError(f"measurement steps must be distinct, got {steps}")
        for step in steps:
            if not 0 <= step < self.num_prediction_steps:
                raise ValueError(
                    f"measurement_step {step} outside 0..{self.num_prediction_steps - 1}"
                )

    @property
    def num_prediction_steps(self) -> int:
        """Points per predicted trajectory (16)."""
        return (
            self.track_future_samples
            * self.prediction_steps_per_second
            // self.track_steps_per_second
        )

    @property
    def num_track_steps(self) -> int:
        """States per GT track (91)."""
        return self.track_history_samples + self.track_future_samples + 1

    @property
    def current_step(self) -> int:
        """Track index of the current state (10)."""
        return self.track_history_samples

    @property
    def prediction_track_steps(self) -> np.ndarray:
        """Track index of each prediction step: ``(t + 1) * 5 + 10`` = 15, 20, ..., 90."""
        ratio = self.track_steps_per_second // self.prediction_steps_per_second
        t = np.arange(self.num_prediction_steps)
        return (t + 1) * ratio + self.current_step


def breakdown_names(config: MetricsConfig | None = None) -> list[str]:
    """The op's breakdown names, type-major: ``TYPE_VEHICLE_5``, ..., ``TYPE_CYCLIST_15``."""
    config = config or MetricsConfig()
    return [
        f"{t.name}_{sc.measurement_step}"
        for t in REPORTED_OBJECT_TYPES
        for sc in config.step_configurations
    ]
