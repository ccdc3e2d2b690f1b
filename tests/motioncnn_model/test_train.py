"""Training: bit-exact resume after a kill, atomic checkpoints, the CLI end to end, and a
model that overfits a handful of real samples."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")


from motioncnn_model.checkpoint import (  # noqa: E402
    atomic_save,
    load_checkpoint,
    load_model,
    rng_state,
    set_rng_state,
)
from motioncnn_model.config import (  # noqa: E402
    FIXED_ON_RESUME,
    PAPER_RECIPE,
    DataConfig,
    RuntimeConfig,
    TrainConfig,
    check_resume,
)
from motioncnn_model.files import atomic_link  # noqa: E402
from motioncnn_model.train import Trainer  # noqa: E402
from rasterkit.executors import SINGLE_THREAD_ENV  # noqa: E402
from rasterkit.options import declared_options, from_values, option  # noqa: E402
from rasterkit.store import open_store  # noqa: E402
from rasterkit_cli.motioncnn import main  # noqa: E402
from rasterkit_cli.options import config_options, config_values  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def repo_pythonpath() -> str:
    """A subprocess's PYTHONPATH: this repository first, then the caller's (which may
    say where ``rasterkit_cli`` comes from)."""
    return os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)


@pytest.fixture(scope="session")
def config(small_store: str) -> Any:
    """A TrainConfig for a short CPU run, as a factory (out, **overrides by option name,
    as on the command line)."""

    def config(out: Path, **kw: Any) -> TrainConfig:
        base: dict[str, Any] = {
            "train": [small_store],
            "out": str(out),
            "backbone": "test_resnet",  # a tiny timm ResNet (with batch norm)
            "batch_size": 8,
            "steps": 8,
            "val_every": 0,
            "checkpoint_every": 4,
            "log_every": 1,
            "workers": 0,
            "device": "cpu",
            "mirror_p": 0.5,
            "seed": 3,
            "tensorboard": False,
            "progress": False,
        }
        base.update(kw)
        return from_values(TrainConfig, base)

    return config


@pytest.fixture
def one_thread() -> Any:
    """torch on one thread in this process and in the training subprocesses, so that
    their float reductions agree whatever an earlier import set the thread variables to."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def subprocess_env() -> dict[str, str]:
    """The environment of a training subprocess: one thread (see :func:`one_thread`)."""
    return {**os.environ, **SINGLE_THREAD_ENV, "PYTHONPATH": repo_pythonpath()}


def train_losses(run: Path) -> dict[int, float]:
    out = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if rec["kind"] == "train":
            assert rec["step"] not in out, "a step logged twice"
            out[rec["step"]] = rec["loss"]
    return out


class Crash(Exception):
    """Stands in for the process dying: no handler saves anything."""


@pytest.mark.slow
def test_resume_after_kill_equals_uninterrupted(config, one_thread, tmp_path: Path) -> None:
    # 42 samples / batch 8 = 5 steps per epoch: the 8 steps cross an epoch boundary.
    whole = tmp_path / "whole"
    summary = Trainer(config(whole)).fit()
    assert summary["step"] == 8 and summary["epoch"] == 1

    killed = tmp_path / "killed"
    trainer = Trainer(config(killed, workers=1))  # the worker count must not matter
    step = trainer.train_step

    def dying_step(batch: Any) -> Any:
        if trainer.position.step == 6:  # after the step-4 checkpoint, in the second epoch
            raise Crash
        return step(batch)

    trainer.train_step = dying_step  # type: ignore[method-assign]
    with pytest.raises(Crash):
        trainer.fit()
    assert load_checkpoint(killed / "last.pt")["step"] == 4
    assert max(train_losses(killed)) == 6  # steps 5, 6 were logged, then lost

    # Resume N/2 more in a fresh process, through the CLI, options from config.json.
    env = subprocess_env()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rasterkit_cli.motioncnn",
            "train",
            "--out",
            str(killed),
            "--resume",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resumed at step 4" in proc.stderr

    a, b = load_checkpoint(whole / "last.pt"), load_checkpoint(killed / "last.pt")
    assert a["step"] == b["step"] == 8
    assert a["sampler"] == b["sampler"]
    for name, tensor in a["model"].items():
        torch.testing.assert_close(b["model"][name], tensor, rtol=0, atol=1e-6, msg=name)
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        torch.testing.assert_close(sb["exp_avg"], sa["exp_avg"], rtol=0, atol=1e-6)
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 8
    la, lb = train_losses(whole), train_losses(killed)
    assert sorted(la) == sorted(lb) == list(range(1, 9))
    np.testing.assert_allclose([lb[s] for s in la], [la[s] for s in la], rtol=1e-6)


def test_fresh_run_after_a_kill_before_any_checkpoint_logs_only_itself(
    config, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    stale = {"kind": "train", "step": 1, "loss": 123.0, "lr": 0.001}
    (out / "metrics.jsonl").write_text(json.dumps(stale) + "\n")  # the killed run's line
    Trainer(config(out, steps=2, checkpoint_every=0)).fit()
    losses = train_losses(out)
    assert sorted(losses) == [1, 2] and losses[1] != 123.0


def test_atomic_save_keeps_the_old_file_when_a_write_fails(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "last.pt"
    atomic_save({"v": torch.ones(3)}, path)

    def broken_save(obj: Any, f: Any) -> None:
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        atomic_save({"v": torch.zeros(3)}, path)
    monkeypatch.undo()
    assert torch.equal(torch.load(path, weights_only=True)["v"], torch.ones(3))
    assert os.listdir(tmp_path) == ["last.pt"]
    atomic_link(path, tmp_path / "best.pt")
    atomic_save({"v": torch.full((3,), 2.0)}, path)
    assert torch.equal(torch.load(tmp_path / "best.pt", weights_only=True)["v"], torch.ones(3))


_WRITER = """
import sys, torch
from motioncnn_model.checkpoint import atomic_save
path = sys.argv[1]
n = 0
while True:
    n += 1
    atomic_save({"n": n, "x": torch.full((2_000_000,), float(n))}, path)
    print(n, flush=True)
"""


@pytest.mark.slow
def test_checkpoint_survives_kill_9(tmp_path: Path) -> None:
    path = tmp_path / "last.pt"
    env = subprocess_env()
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)],
        stdout=subprocess.PIPE,
        env=env,
        text=True,
    )
    assert proc.stdout is not None
    proc.stdout.readline()  # at least one complete checkpoint
    time.sleep(0.37)  # then kill it mid-write (most of its time is spent writing)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ckpt = torch.load(path, weights_only=True)
    assert torch.equal(ckpt["x"], torch.full((2_000_000,), float(ckpt["n"])))


def test_rng_state_round_trip() -> None:
    import random

    state = rng_state()
    a = (torch.rand(3), np.random.random(3), random.random())  # noqa: NPY002
    set_rng_state(state)
    b = (torch.rand(3), np.random.random(3), random.random())  # noqa: NPY002
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


@pytest.mark.slow
def test_train_cli_end_to_end(small_store, small_val_store, tmp_path: Path) -> None:
    from click.testing import CliRunner

    run = tmp_path / "run"
    args = [
        "train",
        "--train",
        small_store,
        "--val",
        small_val_store,
        "-o",
        str(run),
        "--backbone",
        "test_resnet",
        "--batch-size",
        "4",
        "--steps",
        "4",
        "--val-every",
        "2",
        "--checkpoint-every",
        "0",
        "--log-every",
        "1",
        "--workers",
        "1",
        "--device",
        "cpu",
        "--no-tensorboard",
    ]
    runner = CliRunner()
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert {"config.json", "metrics.jsonl", "last.pt", "best.pt"} <= set(os.listdir(run))
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "train"] == [1, 2, 3, 4]
    vals = [r for r in records if r["kind"] == "val"]
    assert [r["step"] for r in vals] == [2, 4]
    assert all(np.isfinite(r["loss"]) and r["n"] == 14 for r in vals)
    assert all(r["samples_per_s"] > 0 and r["lr"] <= 1e-3 for r in records if r["kind"] == "train")
    cfg = json.loads((run / "config.json").read_text())
    options = cfg["options"]
    assert options["model"]["backbone"] == "test_resnet" and options["optim"]["lr"] == 1e-3
    assert options["schedule"]["t0"] == 11350 and options["optim"]["weight_decay"] == 1e-2
    assert cfg["resolved"]["in_channels"] == 25
    prov = cfg["stores"]["train"][0]
    assert prov["n_samples"] == 42 and prov["attrs"]["raster"]["preset"] == "motioncnn"
    best = load_checkpoint(run / "best.pt")
    assert best["best"] == min(r["loss"] for r in vals)

    # predict with the best checkpoint
    preds_path = tmp_path / "preds.npz"
    result = runner.invoke(
        main,
        [
            "predict",
            "--store",
            small_val_store,
            "--checkpoint",
            str(run / "best.pt"),
            "-o",
            str(preds_path),
            "--device",
            "cpu",
            "--workers",
            "0",
        ],
    )
    assert result.exit_code == 0, result.output
    preds = np.load(preds_path)
    assert preds["confidences"].shape == (14, 6)
    assert preds["trajectories_world"].shape == (14, 6, 80, 2)
    np.testing.assert_allclose(preds["confidences"].sum(-1), 1.0, rtol=1e-5)

    # what predict refuses, in one line: a model of other channels, a file that is not
    # a checkpoint, a device that is not one
    assert best["channel_names"] == open_store(small_store).channel_names
    other = dict(best, channel_names=["lanes", *best["channel_names"][1:]])
    torch.save(other, tmp_path / "other.pt")
    (tmp_path / "notes.pt").write_text("not a checkpoint")
    metrics_json = str(tmp_path / "metrics.json")  # as evaluate --json writes
    Path(metrics_json).write_text('{"minADE": 1.0}')
    predict_args = ["predict", "--store", small_val_store, "-o", str(preds_path)]
    refused = [
        (["--checkpoint", str(tmp_path / "other.pt")], "0: 'map_lanes' here, 'lanes' trained"),
        (["--checkpoint", str(tmp_path / "notes.pt")], "a text file, not a MotionCNN training"),
        (["--checkpoint", metrics_json], "a JSON file, not a MotionCNN training checkpoint"),
        (["--checkpoint", str(run / "best.pt"), "--device", "gpu"], "unknown device 'gpu'"),
    ]
    for extra, message in refused:
        result = runner.invoke(main, [*predict_args, *extra, "--workers", "0"])
        lines = result.output.strip().splitlines()
        assert result.exit_code == 1 and len(lines) == 1, result.output
        assert message in lines[0] and "Traceback" not in result.output
    result = runner.invoke(
        main, [*predict_args, "--checkpoint", str(run / "best.pt"), "--select", "all"]
    )
    assert result.exit_code == 2 and "Error: --select applies to TFRecord" in result.output
    # evaluate given a file that is no predictions: one line, what it is and what is wanted
    result = runner.invoke(
        main, ["evaluate", "--store", small_val_store, "--predictions", metrics_json]
    )
    lines = result.output.strip().splitlines()
    assert result.exit_code == 1 and len(lines) == 1, result.output
    assert "a JSON file, not predictions (the .npz that motioncnn predict -o writes)" in lines[0]

    # an existing run is not overwritten; a resumed one may not change its recipe
    result = runner.invoke(main, args)
    assert result.exit_code != 0 and "already holds a run" in result.output
    result = runner.invoke(main, ["train", "--out", str(run), "--resume", "--batch-size", "8"])
    assert result.exit_code != 0 and "batch_size" in result.output
    empty = tmp_path / "empty"
    result = runner.invoke(main, ["train", "--out", str(empty), "--resume"])
    assert result.exit_code == 2 and f"{empty} holds no run to resume" in result.output
    # resuming with more steps continues the run
    result = runner.invoke(main, ["train", "--out", str(run), "--resume", "--steps", "6"])
    assert result.exit_code == 0, result.output
    steps = [
        json.loads(line)["step"]
        for line in (run / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "train"
    ]
    assert steps == [1, 2, 3, 4, 5, 6]


def test_gpu_recipe_options_run_on_cpu(config, tmp_path: Path) -> None:
    """bf16 autocast and channels-last (the CUDA defaults) also work on a CPU."""
    cfg = config(
        tmp_path / "amp",
        batch_size=4,
        steps=2,
        amp=True,
        channels_last=True,
        checkpoint_every=0,
        transpose_hw=True,
    )
    trainer = Trainer(cfg)
    assert trainer.amp and trainer.channels_last
    summary = trainer.fit()
    assert summary["status"] == "finished"
    losses = train_losses(tmp_path / "amp")
    assert all(np.isfinite(v) for v in losses.values())


@pytest.mark.slow
@pytest.mark.real
def test_overfits_real_samples(config, real_store, real_record: Path, tmp_path: Path) -> None:
    store = real_store  # the 8 tracks_to_predict agents of the real scenario
    cfg = config(
        tmp_path / "overfit",
        train=[store],
        backbone="resnet18",
        batch_size=8,
        steps=12,
        lr=1e-2,
        mirror_p=0.0,
        checkpoint_every=0,
    )
    trainer = Trainer(cfg)
    assert len(trainer.train_set) == 8 and trainer.train_set.raster_shape == (25, 224, 224)
    trainer.fit()
    losses = train_losses(tmp_path / "overfit")
    first, last = losses[1], min(losses[s] for s in (10, 11, 12))
    assert last < 0.25 * first, losses


# ------------------------------------------------ the options, declared once


def test_every_config_field_is_a_documented_cli_option() -> None:
    command = main.commands["train"]
    params = {p.name: p for p in command.params}
    fields = [d.name for d in declared_options(TrainConfig)]
    assert set(params) == {*fields, "resume", "ddp"}
    for name in fields:
        assert params[name].help, f"--{name} has no help"
    help_text = _runner().invoke(main, ["train", "--help"]).output
    for name in ("--train", "-o, --out", "--n-modes", "--no-tensorboard", "--amp / --no-amp"):
        assert name in help_text


def _another(value: Any, field_type: type) -> Any:
    """A value of the field's type that differs from ``value``."""
    if isinstance(value, list):
        return [*value, "/elsewhere.zarr"]
    if field_type is bool:
        return not value
    if field_type is str:
        return "valid_steps" if value == "none" else f"{value}-other"
    return 0.5 if value is None else value + 1


def test_resume_check_covers_exactly_the_fields_declared_not_resumable() -> None:
    base = from_values(TrainConfig, {"train": ["/a.zarr"], "out": "/run"})
    saved = base.to_dict()
    fixed = set()
    for d in declared_options(TrainConfig):
        value = _another(d.value_of(base), d.value_type)
        changed = from_values(TrainConfig, {d.name: value}, base=base)
        try:
            check_resume(saved, changed)
        except ValueError as exc:
            assert d.name in str(exc)
            fixed.add(d.name)
    not_resumable = {d.name for d in declared_options(TrainConfig) if not d.spec.resumable}
    assert fixed == not_resumable == set(FIXED_ON_RESUME)
    assert {"train", "backbone", "batch_size", "lr", "seed"} <= fixed
    assert not {"out", "steps", "workers", "device", "val"} & fixed


def test_a_declared_field_is_all_a_new_option_needs() -> None:
    """click options, their conversion back to field values, and the resume rule all
    come from the dataclass declaration."""
    import dataclasses

    import click

    @dataclasses.dataclass
    class Toy:
        stores: list[str] = option(  # noqa: RUF009
            default_factory=list, help="Stores.", path="store", resumable=False
        )
        size: int = option(3, help="A size.", min=1, resumable=True)
        mode: str = option("a", help="A mode.", choices=("a", "b"), resumable=True)
        fast: bool = option(False, help="Go fast.", resumable=True)
        colour: bool | None = option(None, help="Colour.", flag="colour", resumable=True)

    seen: dict[str, Any] = {}

    @click.command()
    @config_options(Toy)
    def command(**params: Any) -> None:
        seen.update(config_values(Toy, params))

    args = ["--stores", "x.zarr", "--stores", "s3://b/y.zarr", "--size", "5", "--fast"]
    result = _runner().invoke(command, [*args, "--no-colour"])
    assert result.exit_code == 0, result.output
    assert seen == {
        "stores": [os.path.abspath("x.zarr"), "s3://b/y.zarr"],
        "size": 5,
        "mode": "a",
        "fast": True,
        "colour": False,
    }
    assert _runner().invoke(command, ["--size", "0"]).exit_code == 2  # min=1
    assert _runner().invoke(command, ["--mode", "c"]).exit_code == 2  # choices
    assert [d.name for d in declared_options(Toy) if not d.spec.resumable] == ["stores"]


def test_the_config_is_frozen_and_its_defaults_are_the_papers_recipe() -> None:
    import dataclasses

    assert PAPER_RECIPE.model.backbone == "xception71" and PAPER_RECIPE.model.n_modes == 6
    optim, schedule = PAPER_RECIPE.optim, PAPER_RECIPE.schedule
    assert (optim.batch_size, optim.lr, optim.weight_decay) == (48, 1e-3, 1e-2)
    assert (schedule.t0, schedule.t_mult, schedule.eta_min) == (11_350, 1, 1e-5)
    assert optim.loss_normalize == "none" and schedule.steps is None  # DEFAULT_STEPS
    with pytest.raises(dataclasses.FrozenInstanceError):
        PAPER_RECIPE.optim.lr = 1.0  # type: ignore[misc]
    run = dataclasses.replace(
        PAPER_RECIPE, data=DataConfig(train=["/a.zarr"]), runtime=RuntimeConfig(out="/run")
    )
    assert run.model == PAPER_RECIPE.model and run.data.train == ["/a.zarr"]
    # the CLI's flat options and the grouped config hold the same values
    flat = {d.name: d.value_of(run) for d in declared_options(TrainConfig)}
    assert from_values(TrainConfig, flat) == run == TrainConfig.from_dict(run.to_dict())


def _flat_options(train: str, out: str) -> dict[str, Any]:
    """A run's options as runs wrote them (config.json, checkpoints) before the options
    were grouped: one flat dict, in the old key order."""
    return {
        "train": [train], "out": out, "val": [], "preset": "motioncnn", "layers": None,
        "params": [], "selection": "tracks_to_predict", "limit": None, "version": None,
        "input_format": "auto", "skip_bad_records": False, "scene_limits": [],
        "shuffle_window": 4, "backbone": "test_resnet", "pretrained": False,
        "weights": None, "n_modes": 6, "batch_size": 8, "lr": 1e-3, "weight_decay": 1e-2,
        "t0": 11350, "t_mult": 1, "eta_min": 1e-5, "steps": 2, "epochs": None,
        "val_every": 0, "val_limit": None, "val_batch_size": None, "train_fraction": None,
        "checkpoint_every": 4, "log_every": 1, "workers": 0, "transport": "auto",
        "seed": 3, "device": "cpu", "amp": None, "channels_last": None, "compile": False,
        "loss_normalize": "none", "transpose_hw": True, "mirror_p": 0.5,
        "aug_rotate": 0.0, "aug_shift": 0.0, "grad_clip": None, "tensorboard": False,
        "progress": False,
    }  # fmt: skip


def test_runs_written_with_flat_options_load_predict_and_resume(
    config, small_store: str, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    Trainer(config(out, steps=2, transpose_hw=True)).fit()
    flat = _flat_options(small_store, str(out))
    # the run as an older version wrote it: flat options in last.pt and config.json
    ckpt = torch.load(out / "last.pt", weights_only=True)
    torch.save({**ckpt, "config": flat}, out / "last.pt")
    doc = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**doc, "options": flat}))

    model, options = load_model(out / "last.pt")
    assert model.config["backbone"] == "test_resnet" and not model.training
    assert options.model.transpose_hw is True and options.data.preset == "motioncnn"
    assert options.data.train == [small_store] and options.optim.batch_size == 8
    check_resume(flat, options)
    with pytest.raises(ValueError, match=r"lr: 0\.001 -> 0\.5"):
        check_resume(flat, from_values(TrainConfig, {"lr": 0.5}, base=options))

    preds = tmp_path / "preds.npz"
    args = ["predict", "--store", small_store, "--checkpoint", str(out / "last.pt")]
    result = _runner().invoke(main, [*args, "-o", str(preds), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    result = _runner().invoke(main, ["train", "--out", str(out), "--resume", "--steps", "3"])
    assert result.exit_code == 0, result.output
    assert load_checkpoint(out / "last.pt")["step"] == 3
    saved = json.loads((out / "config.json").read_text())["options"]
    assert saved["model"]["transpose_hw"] is True and saved["schedule"]["steps"] == 3


def test_every_command_that_writes_takes_o_out() -> None:
    """One output convention: -o/--out, named ``out``, on every motioncnn command that
    writes a file or directory (train's run directory included)."""
    writers = set()
    for name, command in main.commands.items():
        for param in command.params:
            if param.name == "out":
                assert param.opts[:2] == ["-o", "--out"], (name, param.opts)
                writers.add(name)
            else:
                assert "-o" not in param.opts, (name, param.opts)
    assert writers == {"train", "predict", "evaluate", "submit", "visualize"}


def test_the_old_entry_point_says_where_training_went() -> None:
    """``python -m motioncnn_model.train`` fails with a pointer to ``motioncnn train``
    instead of silently doing nothing (that imports flow one way, never from the library
    back to the command line, is tests/test_structure.py's rule)."""
    import runpy

    import motioncnn_model.train

    with pytest.raises(SystemExit) as stop:  # what python -m runs, in this process
        runpy.run_path(motioncnn_model.train.__file__, run_name="__main__")
    assert "motioncnn train" in str(stop.value.code)  # sys.exit(text): printed, exit 1


def _runner() -> Any:
    from click.testing import CliRunner

    return CliRunner()


@pytest.mark.slow
@pytest.mark.real
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_stopped_run_says_so_in_one_line_and_exits_128_plus_the_signal(
    real_store, tmp_path: Path, signum: int
) -> None:
    """Ctrl-C (SIGINT) or SIGTERM to `motioncnn train` on the real record: one line on
    stderr (no click "Aborted!"), the checkpoint saved, exit 130 or 143."""
    run = tmp_path / "run"
    motioncnn = str(Path(sys.executable).parent / "motioncnn")
    args = [motioncnn, "train", "--train", real_store, "-o", str(run), "--backbone",
            "test_resnet", "--batch-size", "2", "--steps", "100000", "--log-every", "1",
            "--checkpoint-every", "0", "--workers", "0", "--device", "cpu",
            "--no-tensorboard", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=subprocess_env())  # fmt: skip
    metrics = run / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 2):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err
    assert "Aborted" not in err and "Traceback" not in err
    step = torch.load(run / "last.pt", weights_only=True)["step"]
    said = [line for line in err.strip().splitlines() if not line.startswith("step ")]
    if signum == signal.SIGINT:  # besides the progress lines (--no-progress: plain)
        assert said == [
            f"interrupted at step {step}; checkpoint of step {step} saved, resume with --resume"
        ]
    else:  # the summary on stdout, as for a finished run, with the status
        assert said == [f"stopped at step {step}; checkpoint saved, resume with --resume"]
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["status"] == "stopped" and summary["step"] == step
        assert summary["signal"] == signal.SIGTERM
