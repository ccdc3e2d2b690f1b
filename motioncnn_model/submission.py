"""Waymo motion-prediction challenge submissions, without protoc and without waymo_open_dataset.

:func:`build_submission` makes the ``MotionChallengeSubmission`` message (its proto rebuilt
in code: :func:`file_descriptor_proto`) from predictions, :func:`write_submission` writes
the ``.binproto`` shards and the ``.tar.gz``; :func:`read_submission` and
:func:`submission_arrays` read one back.

Specification: docs/model.md, "The submission format" (and "Submit").
"""

from __future__ import annotations

import gzip
import io
import os
import re
import tarfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool
from google.protobuf.message import Message

from motioncnn_model.predictions import Predictions, subsample_2hz
from rasterkit.womd.example_pb import message_class

__all__ = [
    "MAX_TRAJECTORIES",
    "PACKAGE",
    "ChallengeScenarioPredictions",
    "JointPrediction",
    "MotionChallengeSubmission",
    "ObjectTrajectory",
    "PredictionSet",
    "ScoredJointTrajectory",
    "ScoredTrajectory",
    "SingleObjectPrediction",
    "Trajectory",
    "build_submission",
    "file_descriptor_proto",
    "format_num_parameters",
    "read_submission",
    "submission_arrays",
    "write_submission",
]

PACKAGE = "waymo.open_dataset"
PROTO_FILE = "waymo_open_dataset/protos/motion_submission.proto"
#: The challenge keeps the first 6 trajectories of each object.
MAX_TRAJECTORIES = 6

_F = descriptor_pb2.FieldDescriptorProto
_OPTIONAL, _REPEATED = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_FLOAT, _INT32, _STRING, _BOOL = _F.TYPE_FLOAT, _F.TYPE_INT32, _F.TYPE_STRING, _F.TYPE_BOOL
_MESSAGE, _ENUM = _F.TYPE_MESSAGE, _F.TYPE_ENUM

# (message, [(field name, number, label, type, type name or None, packed, oneof index)]),
# in the declaration order of motion_submission.proto.
_MESSAGES: tuple[tuple[str, tuple[tuple[Any, ...], ...]], ...] = (
    (
        "Trajectory",
        (
            ("center_x", 2, _REPEATED, _FLOAT, None, True, None),
            ("center_y", 3, _REPEATED, _FLOAT, None, True, None),
        ),
    ),
    (
        "ScoredTrajectory",
        (
            ("trajectory", 1, _OPTIONAL, _MESSAGE, "Trajectory", False, None),
            ("confidence", 2, _OPTIONAL, _FLOAT, None, False, None),
        ),
    ),
    (
        "SingleObjectPrediction",
        (
            ("object_id", 1, _OPTIONAL, _INT32, None, False, None),
            ("trajectories", 2, _REPEATED, _MESSAGE, "ScoredTrajectory", False, None),
        ),
    ),
    (
        "PredictionSet",
        (("predictions", 1, _REPEATED, _MESSAGE, "SingleObjectPrediction", False, None),),
    ),
    (
        "ObjectTrajectory",
        (
            ("object_id", 1, _OPTIONAL, _INT32, None, False, None),
            ("trajectory", 2, _OPTIONAL, _MESSAGE, "Trajectory", False, None),
        ),
    ),
    (
        "ScoredJointTrajectory",
        (
            ("trajectories", 2, _REPEATED, _MESSAGE, "ObjectTrajectory", False, None),
            ("confidence", 3, _OPTIONAL, _FLOAT, None, False, None),
        ),
    ),
    (
        "JointPrediction",
        (("joint_trajectories", 1, _REPEATED, _MESSAGE, "ScoredJointTrajectory", False, None),),
    ),
    (
        "ChallengeScenarioPredictions",
        (
            ("scenario_id", 1, _OPTIONAL, _STRING, None, False, None),
            ("single_predictions", 2, _OPTIONAL, _MESSAGE, "PredictionSet", False, 0),
            ("joint_prediction", 3, _OPTIONAL, _MESSAGE, "JointPrediction", False, 0),
        ),
    ),
    (
        "MotionChallengeSubmission",
        (
            ("account_name", 3, _OPTIONAL, _STRING, None, False, None),
            ("unique_method_name", 4, _OPTIONAL, _STRING, None, False, None),
            ("authors", 5, _REPEATED, _STRING, None, False, None),
            ("affiliation", 6, _OPTIONAL, _STRING, None, False, None),
            ("description", 7, _OPTIONAL, _STRING, None, False, None),
            ("method_link", 8, _OPTIONAL, _STRING, None, False, None),
            (
                "submission_type",
                2,
                _OPTIONAL,
                _ENUM,
                "MotionChallengeSubmission.SubmissionType",
                False,
                None,
            ),
            ("uses_lidar_data", 9, _OPTIONAL, _BOOL, None, False, None),
            ("uses_camera_data", 10, _OPTIONAL, _BOOL, None, False, None),
            ("uses_public_model_pretraining", 11, _OPTIONAL, _BOOL, None, False, None),
            ("public_model_names", 13, _REPEATED, _STRING, None, False, None),
            ("num_model_parameters", 12, _OPTIONAL, _STRING, None, False, None),
            (
                "scenario_predictions",
                1,
                _REPEATED,
                _MESSAGE,
                "ChallengeScenarioPredictions",
                False,
                None,
            ),
        ),
    ),
)
_ONEOFS = {"ChallengeScenarioPredictions": ("prediction_set",)}
_SUBMISSION_TYPES = (("UNKNOWN", 0), ("MOTION_PREDICTION", 1), ("INTERACTION_PREDICTION", 2))


def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """The ``FileDescriptorProto`` of ``motion_submission.proto``, built in code."""
    fd = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package=PACKAGE)  # proto2
    for name, fields in _MESSAGES:
        msg = fd.message_type.add(name=name)
        for oneof in _ONEOFS.get(name, ()):
            msg.oneof_decl.add(name=oneof)
        for fname, number, label, ftype, type_name, packed, oneof_index in fields:
            field = msg.field.add(name=fname, number=number, label=label, type=ftype)
            if type_name is not None:
                field.type_name = f".{PACKAGE}.{type_name}"
            if packed:
                field.options.packed = True
            if oneof_index is not None:
                field.oneof_index = oneof_index
        if name == "MotionChallengeSubmission":
            enum = msg.enum_type.add(name="SubmissionType")
            for value_name, value in _SUBMISSION_TYPES:
                enum.value.add(name=value_name, number=value)
    return fd


def _message_classes() -> dict[str, type[Message]]:
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_descriptor_proto())
    out = {}
    for name, _ in _MESSAGES:
        out[name] = message_class(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
    return out


_CLASSES = _message_classes()
Trajectory: Any = _CLASSES["Trajectory"]
ScoredTrajectory: Any = _CLASSES["ScoredTrajectory"]
SingleObjectPrediction: Any = _CLASSES["SingleObjectPrediction"]
PredictionSet: Any = _CLASSES["PredictionSet"]
ObjectTrajectory: Any = _CLASSES["ObjectTrajectory"]
ScoredJointTrajectory: Any = _CLASSES["ScoredJointTrajectory"]
JointPrediction: Any = _CLASSES["JointPrediction"]
ChallengeScenarioPredictions: Any = _CLASSES["ChallengeScenarioPredictions"]
MotionChallengeSubmission: Any = _CLASSES["MotionChallengeSubmission"]

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


#: A parameter count as the challenge writes it: a number with a K/M/B/T suffix.
_NUM_PARAMETERS = re.compile(r"\d+(\.\d+)?[KMBTkmbt]")


def format_num_parameters(count: int | str) -> str:
    """``num_model_parameters`` as the challenge wants it: an integer with a K/M/B/T suffix.

    A string must be such a count (``"23M"``, ``"1.5B"``, ``"950"``; a plain integer
    string is formatted like an integer) and is returned with its suffix upper-cased; an
    integer is rounded to the largest suffix that keeps at least one unit, e.g.
    ``22_855_952 -> "23M"``, ``950 -> "950"``. Raises :class:`ValueError` otherwise.
    """
    if isinstance(count, str):
        text = count.strip()
        if text.isdigit():
            return format_num_parameters(int(text))
        if not _NUM_PARAMETERS.fullmatch(text):
            raise ValueError(
                f"num_model_parameters must be an integer with a K/M/B/T suffix "
                f"(e.g. 23M, 1.5B) or a plain count, got {count!r}"
            )
        return text[:-1] + text[-1].upper()
    n = int(count)
    if n < 0:
        raise ValueError(f"a parameter count must be >= 0, got {n}")
    for suffix, scale in (("T", 10**12), ("B", 10**9), ("M", 10**6), ("K", 10**3)):
        if n >= scale:
            return f"{round(n / scale)}{suffix}"
    return str(n)


def _scenario_order(preds: Predictions) -> list[tuple[str, np.ndarray]]:
    """(scenario_id, rows sorted by object_id) for each scenario, sorted by scenario_id."""
    order = np.lexsort((preds.object_id, preds.scenario_id))
    sids = preds.scenario_id[order]
    out = []
    if len(order):
        cuts = np.flatnonzero(sids[1:] != sids[:-1]) + 1
        for chunk in np.split(order, cuts):
            out.append((str(preds.scenario_id[chunk[0]]), chunk))
    return out


def build_submission(
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    *,
    account_name: str,
    method_name: str,
    authors: Sequence[str],
    affiliation: str,
    description: str = "",
    method_link: str = "",
    uses_lidar_data: bool = False,
    uses_camera_data: bool = False,
    uses_public_model_pretraining: bool = False,
    public_model_names: Sequence[str] = (),
    num_model_parameters: int | str | None = None,
    max_trajectories: int = MAX_TRAJECTORIES,
) -> Any:
    """A ``MotionChallengeSubmission`` (motion prediction) for a predictions dict or npz.

    One ``ChallengeScenarioPredictions`` per scenario (sorted by id) with one
    ``SingleObjectPrediction`` per object (sorted by id), each with its modes sorted by
    confidence, descending (stable on ties), cut to the best ``max_trajectories`` (the
    challenge discards any past the first 6). A trajectory is the 16 world-frame points
    ``trajectories_world[..., 4::5, :]``; the confidence is the raw score. The output does
    not depend on the row order of the predictions.

    Raises:
        ValueError: on invalid predictions, an object id outside int32, an empty account or
            method name, or ``max_trajectories`` outside 1..6.
    """
    preds = Predictions.load(predictions)
    if not account_name.strip():
        raise ValueError("account_name must be the email registered at waymo.com/open")
    if not method_name.strip():
        raise ValueError("method_name must not be empty")
    if not 1 <= max_trajectories <= MAX_TRAJECTORIES:
        raise ValueError(f"max_trajectories must be in 1..{MAX_TRAJECTORIES}")
    if len(preds) and (preds.object_id.min() < _INT32_MIN or preds.object_id.max() > _INT32_MAX):
        raise ValueError("object ids must fit the int32 object_id field")
    msg = MotionChallengeSubmission(
        account_name=account_name,
        unique_method_name=method_name,
        authors=list(authors),
        affiliation=affiliation,
        description=description,
        method_link=method_link,
        submission_type=MotionChallengeSubmission.MOTION_PREDICTION,
        uses_lidar_data=uses_lidar_data,
        uses_camera_data=uses_camera_data,
        uses_public_model_pretraining=uses_public_model_pretraining,
        public_model_names=list(public_model_names),
    )
    if num_model_parameters is not None:
        msg.num_model_parameters = format_num_parameters(num_model_parameters)
    points = subsample_2hz(preds.trajectories_world)  # [N, K, 16, 2]
    mode_order = np.argsort(-preds.confidences, axis=1, kind="stable")[:, :max_trajectories]
    for scenario_id, rows in _scenario_order(preds):
        scenario = msg.scenario_predictions.add(scenario_id=scenario_id)
        prediction_set = scenario.single_predictions
        for row in rows.tolist():
            obj = prediction_set.predictions.add(object_id=int(preds.object_id[row]))
            for k in mode_order[row].tolist():
                scored = obj.trajectories.add(confidence=float(preds.confidences[row, k]))
                scored.trajectory.center_x.extend(points[row, k, :, 0].tolist())
                scored.trajectory.center_y.extend(points[row, k, :, 1].tolist())
    return msg


def _metadata_copy(msg: Any) -> Any:
    shard = MotionChallengeSubmission()
    shard.CopyFrom(msg)
    del shard.scenario_predictions[:]
    return shard


def _deterministic_targz(path: Path, files: Sequence[Path]) -> None:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for file in files:
            info = tarfile.TarInfo(file.name)
            data = file.read_bytes()
            info.size = len(data)
            info.mode = 0o644
            info.mtime = 0
            tar.addfile(info, io.BytesIO(data))
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as gz:
        gz.write(buf.getvalue())
    os.replace(tmp, path)


def write_submission(
    msg: Any, out_dir: str | os.PathLike[str], shards: int = 1, name: str = "submission"
) -> list[Path]:
    """Write a submission as the challenge takes it; returns the shard files, then the tarball.

    The scenarios are split into ``shards`` contiguous groups, each written as a
    serialized ``MotionChallengeSubmission`` with all the metadata, to
    ``OUT_DIR/NAME.binproto-00000-of-0000S`` ...; then ``OUT_DIR/NAME.tar.gz`` packs those
    files (flat, no directories), which is what gets uploaded. The tarball is byte-for-byte
    reproducible (zero mtimes).
    """
    if shards < 1:
        raise ValueError(f"shards must be >= 1, got {shards}")
    n = len(msg.scenario_predictions)
    if shards > max(n, 1):
        raise ValueError(f"{shards} shards for {n} scenarios would leave a shard empty")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bounds = np.linspace(0, n, shards + 1).round().astype(int).tolist()
    paths = []
    for i in range(shards):
        shard = _metadata_copy(msg)
        shard.scenario_predictions.extend(msg.scenario_predictions[bounds[i] : bounds[i + 1]])
        path = out / f"{name}.binproto-{i:05d}-of-{shards:05d}"
        path.write_bytes(shard.SerializeToString())
        paths.append(path)
    tarball = out / f"{name}.tar.gz"
    _deterministic_targz(tarball, paths)
    return [*paths, tarball]


def read_submission(path: str | os.PathLike[str]) -> Any:
    """Parse a submission back: one serialized file, or a ``.tar.gz`` of shards (merged:
    the first shard's metadata and every shard's scenarios, in file name order).

    Raises:
        ValueError: when a tarball has no files or its shards' metadata differ.
    """
    p = Path(path)
    with open(p, "rb") as f:
        magic = f.read(2)
    # A serialized message never starts with the gzip magic (0x1f is an invalid tag).
    if magic != b"\x1f\x8b" and p.suffix != ".tar":
        return MotionChallengeSubmission.FromString(p.read_bytes())
    with tarfile.open(p, "r:*") as tar:
        members = sorted((m for m in tar.getmembers() if m.isfile()), key=lambda m: m.name)
        blobs = [tar.extractfile(m).read() for m in members]  # type: ignore[union-attr]
    if not blobs:
        raise ValueError(f"{p} holds no submission files")
    shards = [MotionChallengeSubmission.FromString(b) for b in blobs]
    metadata = _metadata_copy(shards[0])
    merged = _metadata_copy(shards[0])
    for shard in shards:
        if _metadata_copy(shard) != metadata:
            raise ValueError(f"{p}: shards carry different metadata")
        merged.scenario_predictions.extend(shard.scenario_predictions)
    return merged


def submission_arrays(msg: Any) -> dict[str, np.ndarray]:
    """The trajectories of a (single-prediction) submission as arrays, in message order:
    ``scenario_id`` (n,), ``object_id`` (n,), ``confidences`` (n, K) and ``trajectories``
    (n, K, 16, 2) with K the most trajectories of an object (shorter ones padded with NaN).
    For checking and inspecting submissions."""
    sids, oids, confs, trajs = [], [], [], []
    for scenario in msg.scenario_predictions:
        if scenario.WhichOneof("prediction_set") != "single_predictions":
            raise ValueError(f"scenario {scenario.scenario_id!r} has no single predictions")
        for obj in scenario.single_predictions.predictions:
            sids.append(scenario.scenario_id)
            oids.append(obj.object_id)
            confs.append([t.confidence for t in obj.trajectories])
            trajs.append(
                [
                    np.stack([t.trajectory.center_x, t.trajectory.center_y], axis=-1)
                    if len(t.trajectory.center_x)
                    else np.zeros((0, 2))
                    for t in obj.trajectories
                ]
            )
    k = max((len(c) for c in confs), default=0)
    t = max((len(x) for modes in trajs for x in modes), default=16)
    conf = np.full((len(confs), k), np.nan, np.float32)
    traj = np.full((len(confs), k, t, 2), np.nan, np.float32)
    for i, (c, modes) in enumerate(zip(confs, trajs)):
        conf[i, : len(c)] = c
        for j, xy in enumerate(modes):
            traj[i, j, : len(xy)] = xy
    return {
        "scenario_id": np.array(sids, dtype=str) if sids else np.zeros((0,), "U1"),
        "object_id": np.array(oids, dtype=np.int64),
        "confidences": conf,
        "trajectories": traj,
    }
