"""Evaluation of saved predictions on a store: op inputs, matching, metrics, report, CLI.

The converted stores and the predictions built from a store's own ground truth are
fixtures of conftest.py, shared with test_submission.py and test_visualize.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from motioncnn_model.evaluate import (
    evaluate,
    evaluation_inputs,
    iter_evaluation_inputs,
    load_report,
    plan_evaluation,
    report_table,
    save_report,
)
from motioncnn_model.metrics import REPORTED_OBJECT_TYPES, MetricsConfig, motion_metrics
from motioncnn_model.predictions import PredictionMismatchError, Predictions, subsample_2hz
from rasterkit_cli.motioncnn_evaluate import evaluate_command

STEPS = [sc.measurement_step for sc in MetricsConfig().step_configurations]


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def store(example_store):
    return example_store


@pytest.fixture(scope="module")
def preds(predictions_from_store, store):
    return predictions_from_store(store)


# -------------------------------------------------------------------------- Predictions


def test_predictions_load_checks_keys_and_shapes_and_keeps_extras(preds, tmp_path):
    p = Predictions.load({**preds, "embedding": np.zeros((len(preds["object_id"]), 3))})
    assert len(p) == len(preds["object_id"]) and p.num_modes == 6
    assert p.trajectories_world.dtype == np.float32 and p.object_id.dtype == np.int64
    assert p.scenario_id.dtype.kind == "U" and set(p.extras) == {"embedding"}
    assert Predictions.load(p) is p
    # npz round trip, with the optional keys absent.
    minimal = {k: preds[k] for k in ("confidences", "trajectories_world", "object_id")}
    minimal["scenario_id"] = preds["scenario_id"].astype("S")  # bytes ids are decoded
    np.savez(tmp_path / "p.npz", **minimal)
    q = Predictions.load(tmp_path / "p.npz")
    assert q.trajectories is None and q.agent_type is None
    assert q.scenario_id.tolist() == preds["scenario_id"].tolist()
    np.testing.assert_array_equal(q.trajectories_world, preds["trajectories_world"])

    def bad(**change):
        data = {**preds, **change}
        for k, v in change.items():
            if v is None:
                del data[k]
        return data

    with pytest.raises(ValueError, match="lack trajectories_world"):
        Predictions.load(bad(trajectories_world=None))
    with pytest.raises(ValueError, match="trajectories_world"):
        Predictions.load(bad(trajectories_world=preds["trajectories_world"][:, :, 4::5]))
    with pytest.raises(ValueError, match="confidences"):
        Predictions.load(bad(confidences=preds["confidences"][:, 0]))
    nan = preds["trajectories_world"].copy()
    nan[3, 2, 7, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Predictions.load(bad(trajectories_world=nan))
    with pytest.raises(ValueError, match="object_id"):
        Predictions.load(bad(object_id=preds["object_id"][:-1]))
    dup = preds["object_id"].copy()
    dup[1] = dup[0]
    dup_sid = preds["scenario_id"].copy()
    dup_sid[1] = dup_sid[0]
    with pytest.raises(ValueError, match="more than once"):
        Predictions.load(bad(object_id=dup, scenario_id=dup_sid))


# ----------------------------------------------------------------------- the op inputs


def test_evaluation_inputs_layout_2hz_world_frame(store, preds):
    f = store.sample_fields
    inputs = evaluation_inputs(store, preds)
    scenes = np.unique(f["global_scene_index"])
    B, A = len(scenes), 128
    per_scene = np.bincount(f["global_scene_index"])
    M = int(per_scene.max())
    assert B == store.n_scenes == 8 and M > 1
    assert inputs["prediction_trajectory"].shape == (B, M, 6, 1, 16, 2)
    assert inputs["prediction_score"].shape == (B, M, 6)
    assert inputs["ground_truth_trajectory"].shape == (B, A, 91, 7)
    assert inputs["ground_truth_is_valid"].shape == (B, A, 91)
    assert inputs["prediction_ground_truth_indices"].shape == (B, M, 1)
    assert inputs["prediction_ground_truth_indices_mask"].shape == (B, M, 1)
    assert inputs["object_type"].shape == inputs["object_id"].shape == (B, A)
    assert inputs["scenario_id"].shape == (B,)
    mask = inputs["prediction_ground_truth_indices_mask"][..., 0]
    np.testing.assert_array_equal(mask.sum(1), per_scene)

    world = preds["trajectories_world"]
    seen = set()
    for b in range(B):
        scene = store.get_scene(int(scenes[b]))
        assert inputs["scenario_id"][b] == scene["scenario_id"]
        np.testing.assert_array_equal(inputs["ground_truth_trajectory"][b], scene["gt_trajectory"])
        np.testing.assert_array_equal(inputs["ground_truth_is_valid"][b], scene["gt_valid"])
        np.testing.assert_array_equal(inputs["object_type"][b], scene["gt_object_type"])
        np.testing.assert_array_equal(inputs["object_id"][b], scene["gt_object_id"])
        for m in range(M):
            if not mask[b, m]:
                continue
            slot = int(inputs["prediction_ground_truth_indices"][b, m, 0])
            oid = int(scene["gt_object_id"][slot])
            i = int(
                np.nonzero((f["scenario_id"] == scene["scenario_id"]) & (f["object_id"] == oid))[0][
                    0
                ]
            )
            seen.add(i)
            assert slot == int(f["agent_slot"][i])
            # 2 Hz: future indices 4, 9, ..., 79 (track steps 15, 20, ..., 90).
            pred = inputs["prediction_trajectory"][b, m, :, 0]
            np.testing.assert_array_equal(pred, world[i][:, [4 + 5 * t for t in range(16)]])
            np.testing.assert_array_equal(inputs["prediction_score"][b, m], preds["confidences"][i])
            # World frame: mode 0 (the GT future) sits on the scene's GT at steps 15..90.
            track = scene["gt_trajectory"][slot, 15::5, :2]
            ok = scene["gt_valid"][slot, 15::5]
            np.testing.assert_allclose(pred[0][ok], track[ok], atol=1e-4)
    assert seen == set(range(len(store)))


def test_subsample_2hz_takes_future_indices_4_9_to_79():
    x = np.arange(80.0)[:, None].repeat(2, 1)
    np.testing.assert_array_equal(subsample_2hz(x)[:, 0], np.arange(4, 80, 5))
    with pytest.raises(ValueError):
        subsample_2hz(x[:16])


def test_predictions_are_matched_by_ids_not_position(shuffled, store, preds):
    a = evaluation_inputs(store, preds)
    b = evaluation_inputs(store, shuffled(preds, 1))
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # Rows in a different order with *different* content still land on their own agent.
    plan = plan_evaluation(store, shuffled(preds, 2))
    assert plan.num_scenarios == 8 and plan.num_agents == len(store)


def test_missing_extra_and_inconsistent_predictions_raise(store, preds):
    drop = {k: v[1:] for k, v in preds.items()}
    with pytest.raises(PredictionMismatchError, match="1 store samples have no prediction"):
        evaluation_inputs(store, drop)
    extra = {k: np.concatenate([v, v[:1]]) for k, v in preds.items()}
    extra["object_id"][-1] = 10**6
    with pytest.raises(PredictionMismatchError, match="1 predictions match no store sample"):
        evaluate(store, extra)
    other_scene = {**preds, "scenario_id": preds["scenario_id"].copy()}
    other_scene["scenario_id"][0] = "no-such-scenario"
    with pytest.raises(PredictionMismatchError, match="no-such-scenario") as info:
        evaluate(store, other_scene)
    assert "have no prediction" in str(info.value)
    wrong_type = {**preds, "agent_type": preds["agent_type"].copy()}
    wrong_type["agent_type"][5] = 4
    with pytest.raises(PredictionMismatchError, match="agent_type"):
        evaluate(store, wrong_type)


# --------------------------------------------------------------------------- metrics


def _measurable(store, valid: np.ndarray, step: int) -> dict[int, bool]:
    """Per object type: whether some agent of that type has GT at prediction step ``step``
    (``valid``: the store's ground-truth validity ``(N, 80)``, from ``gt_future_world``)."""
    types = store.sample_fields["agent_type"]
    return {int(t): bool(valid[types == t, 4 + 5 * step].any()) for t in REPORTED_OBJECT_TYPES}


def _check_perfect(store, results: dict[str, float], valid: np.ndarray) -> None:
    types = set(store.sample_fields["agent_type"].tolist())
    for t in REPORTED_OBJECT_TYPES:
        for s in STEPS:
            key = f"{t.name}_{s}/"
            if int(t) not in types:
                assert results[key + "minADE"] == -1.0
                continue
            assert results[key + "minADE"] == pytest.approx(0.0, abs=1e-4), key
            if _measurable(store, valid, s)[int(t)]:
                assert results[key + "minFDE"] == pytest.approx(0.0, abs=1e-4), key
                assert results[key + "MissRate"] == 0.0, key
                assert results[key + "mAP"] == pytest.approx(1.0), key
                assert results[key + "softmAP"] == pytest.approx(1.0), key


def test_ground_truth_predictions_score_perfectly(gt_future_world, shuffled, store, preds):
    results = evaluate(store, shuffled(preds))
    _check_perfect(store, results, gt_future_world(store)[1])
    assert results["AVG/minADE"] == pytest.approx(0.0, abs=1e-4)
    assert {f"TYPE_{n}_5/minADE" for n in ("VEHICLE", "PEDESTRIAN", "CYCLIST")} <= set(results)


def test_known_offset_gives_the_hand_computed_min_ade(
    gt_future_world, predictions_from_store, store
):
    # Mode 0 drifts 0.1 m per 0.1 s along x: 0.5, 1.0, ..., 8.0 m at the 2 Hz steps; the
    # other modes are 20 m further. minADE(type, s) = mean over the objects with a valid
    # step <= s of the mean of those offsets over their valid 2 Hz steps.
    drift = np.zeros((6, 80, 2))
    drift[:, :, 0] = (np.arange(80) + 1) * 0.1
    drift[1:, :, 0] += 20.0 * np.arange(1, 6)[:, None]
    results = evaluate(store, predictions_from_store(store, offsets=drift), batch_scenarios=3)
    _, valid = gt_future_world(store)
    types = store.sample_fields["agent_type"]
    two_hz = 0.5 * np.arange(1, 17)
    for t in REPORTED_OBJECT_TYPES:
        if not (types == t).any():
            continue
        for s in STEPS:
            ades, fdes = [], []
            for i in np.nonzero(types == t)[0]:
                ok = valid[i, 4::5][: s + 1]
                if ok.any():
                    ades.append(two_hz[: s + 1][ok].mean())
                if ok[s]:
                    fdes.append(two_hz[s])
            key = f"{t.name}_{s}/"
            assert results[key + "minADE"] == pytest.approx(
                np.mean(ades) if ades else 0.0, abs=1e-4
            )
            assert results[key + "minFDE"] == pytest.approx(
                np.mean(fdes) if fdes else 0.0, abs=1e-4
            )


def test_batched_evaluation_equals_one_op_call(predictions_from_store, store):
    rng = np.random.default_rng(3)
    offsets = rng.normal(0.0, 2.0, (6, 80, 2)).cumsum(1) * 0.2
    preds = predictions_from_store(store, offsets=offsets, confidences=rng.random(6))
    whole = motion_metrics(**evaluation_inputs(store, preds))
    for batch in (1, 3, 100):
        pooled = evaluate(store, preds, batch_scenarios=batch)
        assert pooled.keys() == whole.keys()
        for key in whole:
            assert pooled[key] == pytest.approx(whole[key], abs=1e-6), (batch, key)
    batches = list(iter_evaluation_inputs(store, preds, 3))
    assert [len(b["scenario_id"]) for b in batches] == [3, 3, 2]
    assert 0.0 < whole["AVG/MissRate"] < 1.0


@pytest.mark.real
def test_real_record_ground_truth_gives_zero_min_ade(
    gt_future_world, shuffled, predictions_from_store, real_cli_store
):
    store = real_cli_store
    assert len(store) == 8
    preds = predictions_from_store(store)
    inputs = evaluation_inputs(store, shuffled(preds))
    assert inputs["prediction_trajectory"].shape == (1, 8, 6, 1, 16, 2)
    assert inputs["prediction_ground_truth_indices_mask"].all()
    results = evaluate(store, shuffled(preds))
    _check_perfect(store, results, gt_future_world(store)[1])
    for t in ("TYPE_VEHICLE", "TYPE_CYCLIST"):
        for s in STEPS:
            assert results[f"{t}_{s}/minADE"] == pytest.approx(0.0, abs=1e-4)
    assert results["TYPE_PEDESTRIAN_5/minADE"] == -1.0  # no pedestrian in the record


# ------------------------------------------------------------------------ report, CLI


def test_save_report_and_table(store, preds, tmp_path):
    results = evaluate(store, preds)
    path = save_report(results, tmp_path / "out" / "report.json", {"store": "x"})
    doc = json.loads(path.read_text())
    assert list(doc["metrics"]) == list(results) and doc["info"] == {"store": "x"}
    assert load_report(path) == pytest.approx(results)
    table = report_table(results)
    assert "TYPE_VEHICLE_15" in table and "AVG" in table and "minADE" in table


def test_cli_evaluate_prints_table_and_writes_json(shuffled, store, preds, tmp_path):
    np.savez(tmp_path / "p.npz", **shuffled(preds))
    runner = CliRunner()
    out = tmp_path / "report.json"
    result = runner.invoke(
        evaluate_command,
        ["--store", store.url, "--predictions", str(tmp_path / "p.npz"), "--out", str(out)],
    )
    assert result.exit_code == 0, result.output
    assert "TYPE_VEHICLE_5" in result.output and "mAP" in result.output
    report = load_report(out)
    assert report["TYPE_VEHICLE_5/minADE"] == pytest.approx(0.0, abs=1e-4)
    assert json.loads(out.read_text())["info"]["num_predictions"] == len(store)

    np.savez(tmp_path / "bad.npz", **{k: v[2:] for k, v in preds.items()})
    result = runner.invoke(
        evaluate_command, ["--store", store.url, "--predictions", str(tmp_path / "bad.npz")]
    )
    assert result.exit_code != 0 and "2 store samples have no prediction" in result.output
    help_text = runner.invoke(evaluate_command, ["--help"]).output
    for option in ("--store", "--predictions", "--out", "--batch-scenarios"):
        assert option in help_text
