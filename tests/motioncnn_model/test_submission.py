"""Challenge submissions: the protobuf schema, wire format, round trip, files and CLI."""

from __future__ import annotations

import struct
import tarfile

import numpy as np
import pytest
from click.testing import CliRunner
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, text_format

from motioncnn_model import submission as sub
from motioncnn_model.predictions import subsample_2hz
from rasterkit_cli.motioncnn_submit import submit_command

# An independent copy of motion_submission.proto's schema (waymo-open-dataset 1.6.7), as a
# FileDescriptorProto in text format: the reference the module's descriptor is checked
# against, and a second decoder of what it writes.
REFERENCE_DESCRIPTOR = """
name: "waymo_open_dataset/protos/motion_submission.proto"
package: "waymo.open_dataset"
message_type {
  name: "Trajectory"
  field { name: "center_x" number: 2 label: LABEL_REPEATED type: TYPE_FLOAT
          options { packed: true } }
  field { name: "center_y" number: 3 label: LABEL_REPEATED type: TYPE_FLOAT
          options { packed: true } }
}
message_type {
  name: "ScoredTrajectory"
  field { name: "trajectory" number: 1 label: LABEL_OPTIONAL type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.Trajectory" }
  field { name: "confidence" number: 2 label: LABEL_OPTIONAL type: TYPE_FLOAT }
}
message_type {
  name: "SingleObjectPrediction"
  field { name: "object_id" number: 1 label: LABEL_OPTIONAL type: TYPE_INT32 }
  field { name: "trajectories" number: 2 label: LABEL_REPEATED type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.ScoredTrajectory" }
}
message_type {
  name: "PredictionSet"
  field { name: "predictions" number: 1 label: LABEL_REPEATED type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.SingleObjectPrediction" }
}
message_type {
  name: "ObjectTrajectory"
  field { name: "object_id" number: 1 label: LABEL_OPTIONAL type: TYPE_INT32 }
  field { name: "trajectory" number: 2 label: LABEL_OPTIONAL type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.Trajectory" }
}
message_type {
  name: "ScoredJointTrajectory"
  field { name: "trajectories" number: 2 label: LABEL_REPEATED type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.ObjectTrajectory" }
  field { name: "confidence" number: 3 label: LABEL_OPTIONAL type: TYPE_FLOAT }
}
message_type {
  name: "JointPrediction"
  field { name: "joint_trajectories" number: 1 label: LABEL_REPEATED type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.ScoredJointTrajectory" }
}
message_type {
  name: "ChallengeScenarioPredictions"
  field { name: "scenario_id" number: 1 label: LABEL_OPTIONAL type: TYPE_STRING }
  field { name: "single_predictions" number: 2 label: LABEL_OPTIONAL type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.PredictionSet" oneof_index: 0 }
  field { name: "joint_prediction" number: 3 label: LABEL_OPTIONAL type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.JointPrediction" oneof_index: 0 }
  oneof_decl { name: "prediction_set" }
}
message_type {
  name: "MotionChallengeSubmission"
  field { name: "account_name" number: 3 label: LABEL_OPTIONAL type: TYPE_STRING }
  field { name: "unique_method_name" number: 4 label: LABEL_OPTIONAL type: TYPE_STRING }
  field { name: "authors" number: 5 label: LABEL_REPEATED type: TYPE_STRING }
  field { name: "affiliation" number: 6 label: LABEL_OPTIONAL type: TYPE_STRING }
  field { name: "description" number: 7 label: LABEL_OPTIONAL type: TYPE_STRING }
  field { name: "method_link" number: 8 label: LABEL_OPTIONAL type: TYPE_STRING }
  field { name: "submission_type" number: 2 label: LABEL_OPTIONAL type: TYPE_ENUM
          type_name: ".waymo.open_dataset.MotionChallengeSubmission.SubmissionType" }
  field { name: "uses_lidar_data" number: 9 label: LABEL_OPTIONAL type: TYPE_BOOL }
  field { name: "uses_camera_data" number: 10 label: LABEL_OPTIONAL type: TYPE_BOOL }
  field { name: "uses_public_model_pretraining" number: 11 label: LABEL_OPTIONAL
          type: TYPE_BOOL }
  field { name: "public_model_names" number: 13 label: LABEL_REPEATED type: TYPE_STRING }
  field { name: "num_model_parameters" number: 12 label: LABEL_OPTIONAL type: TYPE_STRING }
  field { name: "scenario_predictions" number: 1 label: LABEL_REPEATED type: TYPE_MESSAGE
          type_name: ".waymo.open_dataset.ChallengeScenarioPredictions" }
  enum_type {
    name: "SubmissionType"
    value { name: "UNKNOWN" number: 0 }
    value { name: "MOTION_PREDICTION" number: 1 }
    value { name: "INTERACTION_PREDICTION" number: 2 }
  }
}
"""

META = dict(
    account_name="someone@example.com",
    method_name="MotionCNN-test",
    authors=["A. Author", "B. Author"],
    affiliation="Somewhere",
    description="unit test",
    method_link="https://example.com/motioncnn",
)


def reference_class():
    """``MotionChallengeSubmission`` from the independent descriptor, in its own pool."""
    fd = text_format.Parse(REFERENCE_DESCRIPTOR, descriptor_pb2.FileDescriptorProto())
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    desc = pool.FindMessageTypeByName("waymo.open_dataset.MotionChallengeSubmission")
    return message_factory.GetMessageClass(desc)


# A generic wire-format reader (no schema): field number -> list of (wire type, value).


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def wire_fields(data: bytes) -> dict[int, list[tuple[int, object]]]:
    """Decode one message level: {field number: [(wire type, int or bytes), ...]}."""
    out: dict[int, list[tuple[int, object]]] = {}
    pos = 0
    while pos < len(data):
        key, pos = _varint(data, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(data, pos)
        elif wire == 1:
            value, pos = data[pos : pos + 8], pos + 8
        elif wire == 2:
            n, pos = _varint(data, pos)
            value, pos = data[pos : pos + n], pos + n
        elif wire == 5:
            value, pos = data[pos : pos + 4], pos + 4
        else:
            raise ValueError(f"unexpected wire type {wire}")
        out.setdefault(number, []).append((wire, value))
    assert pos == len(data)
    return out


def _len_field(number: int, payload: bytes) -> bytes:
    assert len(payload) < 128
    return bytes([number << 3 | 2, len(payload)]) + payload


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def store(example_store):
    return example_store


@pytest.fixture(scope="module")
def preds(predictions_from_store, store):
    rng = np.random.default_rng(11)
    p = predictions_from_store(store, offsets=rng.normal(0, 3, (6, 80, 2)))
    p["confidences"] = rng.random(p["confidences"].shape).astype(np.float32)
    p["confidences"][0, 1] = p["confidences"][0, 4]  # a tie: stable order kept
    return p


# -------------------------------------------------------------------------------- schema


def test_descriptor_matches_the_reference_schema():
    reference = text_format.Parse(REFERENCE_DESCRIPTOR, descriptor_pb2.FileDescriptorProto())
    assert sub.file_descriptor_proto() == reference
    fields = {f.name: f.number for f in sub.MotionChallengeSubmission.DESCRIPTOR.fields}
    assert fields["scenario_predictions"] == 1 and fields["submission_type"] == 2
    assert sub.SingleObjectPrediction.DESCRIPTOR.fields_by_name["object_id"].number == 1
    assert sub.MotionChallengeSubmission.MOTION_PREDICTION == 1
    assert sub.MotionChallengeSubmission.DESCRIPTOR.full_name == (
        "waymo.open_dataset.MotionChallengeSubmission"
    )


def test_wire_format_of_a_tiny_hand_encoded_submission():
    msg = sub.MotionChallengeSubmission(
        account_name="a@b", submission_type=sub.MotionChallengeSubmission.MOTION_PREDICTION
    )
    scenario = msg.scenario_predictions.add(scenario_id="s1")
    obj = scenario.single_predictions.predictions.add(object_id=300)
    scored = obj.trajectories.add(confidence=0.5)
    scored.trajectory.center_x.extend([1.0, -2.5])
    scored.trajectory.center_y.extend([3.0, 4.0])

    f32 = lambda *v: struct.pack(f"<{len(v)}f", *v)  # noqa: E731
    trajectory = _len_field(2, f32(1.0, -2.5)) + _len_field(3, f32(3.0, 4.0))  # packed
    scored_bytes = _len_field(1, trajectory) + bytes([2 << 3 | 5]) + f32(0.5)
    single = bytes([1 << 3 | 0, 0xAC, 0x02]) + _len_field(2, scored_bytes)  # 300 as a varint
    prediction_set = _len_field(1, single)
    scenario_bytes = _len_field(1, b"s1") + _len_field(2, prediction_set)
    expected = _len_field(1, scenario_bytes) + bytes([2 << 3 | 0, 1]) + _len_field(3, b"a@b")
    assert msg.SerializeToString() == expected
    assert sub.MotionChallengeSubmission.FromString(expected) == msg


# ----------------------------------------------------------------------------- contents


def _expected(preds: dict[str, np.ndarray]) -> dict[tuple[str, int], tuple[np.ndarray, ...]]:
    """Per (scenario, object): confidences and 2 Hz world points, sorted by confidence."""
    out = {}
    points = subsample_2hz(preds["trajectories_world"])
    for i, key in enumerate(zip(preds["scenario_id"].tolist(), preds["object_id"].tolist())):
        order = np.argsort(-preds["confidences"][i], kind="stable")
        out[key] = (preds["confidences"][i][order], points[i][order])
    return out


def _check_contents(msg, preds) -> None:
    expected = _expected(preds)
    arrays = sub.submission_arrays(msg)
    n = len(preds["object_id"])
    assert len(arrays["object_id"]) == n
    assert len(msg.scenario_predictions) == len(set(preds["scenario_id"].tolist()))
    sids = [s.scenario_id for s in msg.scenario_predictions]
    assert sids == sorted(sids)
    for i, key in enumerate(zip(arrays["scenario_id"].tolist(), arrays["object_id"].tolist())):
        conf, points = expected[key]
        assert arrays["confidences"][i].shape == (6,) and arrays["trajectories"][i].shape == (
            6,
            16,
            2,
        )
        np.testing.assert_array_equal(arrays["confidences"][i], conf)  # float32 exact
        np.testing.assert_array_equal(arrays["trajectories"][i], points)
        assert np.all(np.diff(arrays["confidences"][i]) <= 0)  # sorted, descending
    assert {(s, o) for s, o in expected} == set(
        zip(arrays["scenario_id"].tolist(), arrays["object_id"].tolist())
    )


def test_build_write_read_round_trip(shuffled, store, preds, tmp_path):
    msg = sub.build_submission(shuffled(preds), num_model_parameters=22_855_952, **META)
    assert msg.unique_method_name == META["method_name"] and list(msg.authors) == META["authors"]
    assert msg.submission_type == sub.MotionChallengeSubmission.MOTION_PREDICTION
    assert msg.num_model_parameters == "23M"
    _check_contents(msg, preds)

    paths = sub.write_submission(msg, tmp_path / "one")
    assert [p.name for p in paths] == ["submission.binproto-00000-of-00001", "submission.tar.gz"]
    for path in paths:
        back = sub.read_submission(path)
        assert back == msg
        _check_contents(back, preds)
    with tarfile.open(paths[-1]) as tar:
        assert tar.getnames() == ["submission.binproto-00000-of-00001"]

    paths = sub.write_submission(msg, tmp_path / "three", shards=3, name="mcnn")
    assert len(paths) == 4 and paths[-1].name == "mcnn.tar.gz"
    shards = [sub.read_submission(p) for p in paths[:3]]
    assert [len(s.scenario_predictions) for s in shards] == [3, 2, 3]
    assert all(s.account_name == META["account_name"] and len(s.authors) == 2 for s in shards)
    assert sub.read_submission(paths[-1]) == msg
    # Reproducible bytes, whatever the row order of the predictions.
    again = sub.write_submission(
        sub.build_submission(shuffled(preds, 5), num_model_parameters="23M", **META),
        tmp_path / "again",
        shards=3,
        name="mcnn",
    )
    assert [p.read_bytes() for p in again] == [p.read_bytes() for p in paths]


def test_a_generic_decoder_reads_the_binary(store, preds, tmp_path):
    msg = sub.build_submission(preds, **META)
    data = sub.write_submission(msg, tmp_path)[0].read_bytes()
    # The class of an independently built descriptor parses it to the same content.
    ref = reference_class().FromString(data)
    assert ref.SerializeToString() == data
    assert text_format.MessageToString(ref) == text_format.MessageToString(msg)
    # Schema-less wire walk: top level, one scenario, one object, one trajectory.
    top = wire_fields(data)
    assert [w for w, _ in top[1]] == [2] * 8  # 8 scenarios, length-delimited
    assert top[2] == [(0, 1)]  # submission_type = MOTION_PREDICTION (varint)
    assert top[3] == [(2, META["account_name"].encode())]
    assert [v for _, v in top[5]] == [a.encode() for a in META["authors"]]
    scenario = wire_fields(top[1][0][1])
    first_sid = sorted(set(preds["scenario_id"].tolist()))[0]
    assert scenario[1] == [(2, first_sid.encode())]
    obj = wire_fields(wire_fields(scenario[2][0][1])[1][0][1])
    rows = np.nonzero(preds["scenario_id"] == first_sid)[0]
    row = rows[np.argmin(preds["object_id"][rows])]
    assert obj[1] == [(0, int(preds["object_id"][row]))]
    assert len(obj[2]) == 6
    best = int(np.argmax(preds["confidences"][row]))
    scored = wire_fields(obj[2][0][1])
    (conf,) = struct.unpack("<f", scored[2][0][1])
    assert conf == preds["confidences"][row, best]
    traj = wire_fields(scored[1][0][1])
    xs = np.frombuffer(traj[2][0][1], "<f4")  # one packed run of 16 floats
    ys = np.frombuffer(traj[3][0][1], "<f4")
    np.testing.assert_array_equal(xs, preds["trajectories_world"][row, best, 4::5, 0])
    np.testing.assert_array_equal(ys, preds["trajectories_world"][row, best, 4::5, 1])


def test_more_than_six_modes_keeps_the_six_most_confident(predictions_from_store, store):
    offsets = np.zeros((8, 2))
    offsets[:, 1] = np.arange(8)
    conf = np.array([0.05, 0.3, 0.01, 0.2, 0.02, 0.15, 0.12, 0.15])
    preds = predictions_from_store(store, offsets=offsets, confidences=conf)
    msg = sub.build_submission(preds, **META)
    arrays = sub.submission_arrays(msg)
    assert arrays["confidences"].shape[1] == 6
    np.testing.assert_allclose(
        arrays["confidences"][0], np.float32([0.3, 0.2, 0.15, 0.15, 0.12, 0.05])
    )
    # Modes 5 and 7 tie at 0.15: the lower index comes first. The y offset is the mode.
    gt = predictions_from_store(store, offsets=np.zeros((1, 2)))
    row = {
        key: i for i, key in enumerate(zip(gt["scenario_id"].tolist(), gt["object_id"].tolist()))
    }
    for j, key in enumerate(zip(arrays["scenario_id"].tolist(), arrays["object_id"].tolist())):
        y = gt["trajectories_world"][row[key], 0, 4::5, 1]
        lateral = arrays["trajectories"][j, :, :, 1] - y
        np.testing.assert_allclose(
            lateral, np.array([1, 3, 5, 7, 6, 0.0])[:, None].repeat(16, 1), atol=1e-3
        )


def test_invalid_submissions_are_refused(store, preds, tmp_path):
    with pytest.raises(ValueError, match="account_name"):
        sub.build_submission(preds, **{**META, "account_name": " "})
    big = {**preds, "object_id": preds["object_id"].copy()}
    big["object_id"][0] = 2**40
    with pytest.raises(ValueError, match="int32"):
        sub.build_submission(big, **META)
    msg = sub.build_submission(preds, **META)
    with pytest.raises(ValueError, match="empty"):
        sub.write_submission(msg, tmp_path, shards=9)
    # Shards of different submissions do not merge.
    a = sub.write_submission(msg, tmp_path / "a")[0]
    other = sub.build_submission(preds, **{**META, "method_name": "other"})
    b = sub.write_submission(other, tmp_path / "b", name="z")[0]
    with tarfile.open(tmp_path / "mixed.tar.gz", "w:gz") as tar:
        tar.add(a, arcname=a.name)
        tar.add(b, arcname=b.name)
    with pytest.raises(ValueError, match="different metadata"):
        sub.read_submission(tmp_path / "mixed.tar.gz")
    assert sub.format_num_parameters(950) == "950"
    assert sub.format_num_parameters(1_500) == "2K"
    assert sub.format_num_parameters(" 20M ") == "20M"


@pytest.mark.parametrize(
    ("given", "written"), [("1.5b", "1.5B"), ("950", "950"), ("22855952", "23M"), ("12k", "12K")]
)
def test_num_model_parameters_strings_are_counts(given, written):
    assert sub.format_num_parameters(given) == written


@pytest.mark.parametrize("given", ["lots", "23X", "M", "1e6", "-5M", ""])
def test_num_model_parameters_that_are_not_counts_are_refused(given):
    with pytest.raises(ValueError, match="K/M/B/T suffix"):
        sub.format_num_parameters(given)


def test_cli_submit_writes_the_tarball(store, preds, tmp_path):
    np.savez(tmp_path / "p.npz", **preds)
    args = [
        "--store", store.url,
        "--predictions", str(tmp_path / "p.npz"),
        "--out", str(tmp_path / "sub"),
        "--account-name", META["account_name"],
        "--method-name", META["method_name"],
        "--authors", "A. Author, B. Author",
        "--affiliation", META["affiliation"],
        "--num-model-parameters", "23M",
        "--shards", "2",
    ]  # fmt: skip
    result = CliRunner().invoke(submit_command, args)
    assert result.exit_code == 0, result.output
    assert "8 scenarios, 56 objects" in result.output
    assert "warning" not in result.output  # the default selection: the tracks to predict
    msg = sub.read_submission(tmp_path / "sub" / "submission.tar.gz")
    assert list(msg.authors) == ["A. Author", "B. Author"] and msg.num_model_parameters == "23M"
    assert not msg.uses_public_model_pretraining
    _check_contents(msg, preds)
    # A predictions file that misses a store sample is refused unless --allow-partial.
    np.savez(tmp_path / "part.npz", **{k: v[1:] for k, v in preds.items()})
    args[3] = str(tmp_path / "part.npz")
    result = CliRunner().invoke(submit_command, args)
    assert result.exit_code != 0 and "no prediction" in result.output
    result = CliRunner().invoke(submit_command, [*args, "--allow-partial"])
    assert result.exit_code == 0, result.output
    help_text = CliRunner().invoke(submit_command, ["--help"]).output
    for option in ("--account-name", "--method-name", "--authors", "--affiliation", "--shards"):
        assert option in help_text


def test_cli_submit_warns_when_the_samples_are_not_the_tracks_to_predict(
    predictions_from_store, tmp_path
):
    from rasterkit_cli.rasterkit import main as rasterkit

    everyone = tmp_path / "all.zarr"
    result = CliRunner().invoke(
        rasterkit, ["convert", "--example", str(everyone), "--select", "all", "-j", "1", "-q"]
    )
    assert result.exit_code == 0, result.output
    from rasterkit.store import open_store

    store = open_store(str(everyone))
    np.savez(tmp_path / "p.npz", **predictions_from_store(store))
    args = ["--store", str(everyone), "--predictions", str(tmp_path / "p.npz")]
    args += ["--out", str(tmp_path / "sub"), "--account-name", "a@b.c", "--method-name", "m"]
    args += ["--authors", "A", "--affiliation", "X"]
    result = CliRunner().invoke(submit_command, args)
    assert result.exit_code == 0, result.output
    assert "warning: the samples were selected with --select all" in result.output
    assert f"{len(store)} objects" in result.output
