"""The whole researcher's path on a synthetic store: convert, train, predict, evaluate,
submit, visualize — through the command lines, as a user runs them."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

pytestmark = pytest.mark.slow


def test_convert_train_predict_evaluate_submit_visualize(small_store, tmp_path: Path) -> None:
    from motioncnn_model.submission import read_submission
    from rasterkit_cli.motioncnn import main as motioncnn

    store = small_store  # converted with rasterkit from synthetic WOMD shards
    runner = CliRunner()
    run = tmp_path / "run"
    args = ["train", "--train", store, "--val", store, "--out", str(run)]
    args += ["--backbone", "resnet18", "--steps", "12", "--batch-size", "8", "--lr", "1e-3"]
    args += ["--workers", "0", "--val-every", "12", "--log-every", "1", "--no-tensorboard"]
    r = runner.invoke(motioncnn, args)
    assert r.exit_code == 0, r.output
    train_losses = [
        rec["loss"]
        for rec in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
        if rec.get("kind", "train") == "train" and "loss" in rec
    ]
    assert len(train_losses) >= 2
    assert np.mean(train_losses[-3:]) < np.mean(train_losses[:3])  # it learns

    preds = tmp_path / "preds.npz"
    r = runner.invoke(
        motioncnn,
        [
            "predict",
            "--store",
            store,
            "--checkpoint",
            str(run / "last.pt"),
            "--out",
            str(preds),
            "--workers",
            "0",
        ],
    )
    assert r.exit_code == 0, r.output

    report = tmp_path / "report.json"
    r = runner.invoke(
        motioncnn, ["evaluate", "--store", store, "--predictions", str(preds), "--out", str(report)]
    )
    assert r.exit_code == 0, r.output
    metrics = json.loads(report.read_text())["metrics"]
    assert metrics["TYPE_VEHICLE_15/minADE"] > 0 and 0 <= metrics["TYPE_VEHICLE_15/mAP"] <= 1

    sub = tmp_path / "sub"
    r = runner.invoke(
        motioncnn,
        [
            "submit",
            "--store",
            store,
            "--predictions",
            str(preds),
            "--out",
            str(sub),
            "--account-name",
            "a@b.c",
            "--method-name",
            "e2e",
            "--authors",
            "A,B",
            "--affiliation",
            "test",
        ],
    )
    assert r.exit_code == 0, r.output
    (archive,) = sub.glob("*.tar.gz")
    with tarfile.open(archive) as tar:
        assert tar.getnames()
    msg = read_submission(archive)
    n_objects = sum(len(s.single_predictions.predictions) for s in msg.scenario_predictions)
    assert n_objects == len(np.load(preds)["object_id"])

    png = tmp_path / "vis.png"
    r = runner.invoke(
        motioncnn,
        [
            "visualize",
            "--store",
            store,
            "--predictions",
            str(preds),
            "--index",
            "0",
            "-o",
            str(png),
        ],
    )
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000
