"""predict and submit refuse a store that holds an agent twice (issue #16, point 2), as
evaluate does: the same scene converted twice gives duplicate (scenario_id, object_id)
pairs, whose predictions could not be told apart."""

from __future__ import annotations

import numpy as np
import pytest

from rasterkit.convert import ConvertOptions, convert
from rasterkit.presets import get_preset
from rasterkit.store import DuplicateScenarioWarning, open_store
from rasterkit.womd import iter_records, write_example_dataset, write_records

torch = pytest.importorskip("torch")

from motioncnn_model.model import MotionCNN  # noqa: E402
from motioncnn_model.predict import predict  # noqa: E402
from motioncnn_model.predictions import PredictionMismatchError  # noqa: E402
from motioncnn_model.submission import build_submission  # noqa: E402


def test_predict_and_submit_refuse_duplicate_pairs(tmp_path):
    shards = write_example_dataset(tmp_path / "in", n_shards=1, scenarios_per_shard=2, seed=3)
    records = [raw for _, raw in iter_records(shards[0])]
    mixed = tmp_path / "mixed.tfrecord"
    write_records(mixed, [records[0]])
    with pytest.warns(DuplicateScenarioWarning):
        convert(
            [shards[0], str(mixed)],
            str(tmp_path / "s.zarr"),
            ConvertOptions(spec=get_preset("motioncnn")),
        )
    store = open_store(tmp_path / "s.zarr")
    model = MotionCNN("resnet18", in_channels=len(store.channel_names))
    with pytest.raises(PredictionMismatchError, match="pairs more than once"):
        predict(model, str(tmp_path / "s.zarr"), device="cpu")
    n = len(store)
    fields = store.sample_fields
    preds = {
        "confidences": np.full((n, 6), 1 / 6, np.float32),
        "trajectories": np.zeros((n, 6, 80, 2), np.float32),
        "trajectories_world": np.zeros((n, 6, 80, 2), np.float32),
        "object_id": fields["object_id"],
        "scenario_id": fields["scenario_id"],
        "agent_type": fields["agent_type"],
    }
    with pytest.raises(ValueError, match="appear more than once"):
        build_submission(preds, account_name="a", method_name="m", authors=["x"], affiliation="y")
