"""DDP training on the CPU (gloo, 2 processes on 127.0.0.1).

* 2 ranks with batch B train exactly like one process with batch 2B: the sampler gives
  the ranks the two halves of the single-process batch and DDP averages the gradients.
  The backbone is timm's ``test_convnext`` (LayerNorm, no batch statistics): with batch
  norm each rank would normalise over its own B samples, which is a different model
  step, not a rounding difference.
* A DDP run stopped by SIGTERM on one rank only stops on both ranks at the same step
  (the stop is agreed on), saves every rank's RNG state, each rank restores its own on
  resume, and a resume under torchrun ends with the weights of the uninterrupted run.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
dist = pytest.importorskip("torch.distributed")


from motioncnn_model.checkpoint import load_checkpoint  # noqa: E402
from motioncnn_model.config import TrainConfig  # noqa: E402
from motioncnn_model.train import Trainer  # noqa: E402
from rasterkit.options import from_values  # noqa: E402
from rasterkit_cli.motioncnn import main  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def repo_pythonpath() -> str:
    """A subprocess's PYTHONPATH: this repository first, then the caller's (which may
    say where ``rasterkit_cli`` comes from)."""
    return os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)


GLOO = dist.is_available() and dist.is_gloo_available()
needs_gloo = pytest.mark.skipif(not GLOO, reason="torch.distributed with gloo is unavailable")
BACKBONE = "test_convnext"  # a tiny timm ConvNeXt: LayerNorm, no batch norm
BATCH = 4  # per rank; the single-process reference uses 2 x BATCH
STEPS = 6  # 42 samples / global batch 8 = 5 steps per epoch: crosses an epoch boundary
TIMEOUT = 180  # s per launch, far above a run's time; ranks out of step would hang instead


@pytest.fixture(scope="session")
def options(small_store: str, small_val_store: str) -> Any:
    """The run's options by option name, as a factory (out, **overrides)."""

    def options(out: Path, **kw: Any) -> dict[str, Any]:
        """The run's options by option name (as on the command line)."""
        base: dict[str, Any] = {
            "train": [small_store],
            "val": [small_val_store],
            "out": str(out),
            "backbone": BACKBONE,
            "batch_size": BATCH,
            "steps": STEPS,
            "val_every": 3,
            "checkpoint_every": 0,
            "log_every": 1,
            "workers": 0,
            "device": "cpu",
            "tensorboard": False,
        }
        base.update(kw)
        return base

    return options


def cli_args(opts: dict[str, Any]) -> list[str]:
    """The same options as ``motioncnn train`` arguments."""
    args = ["--out", opts["out"], "--no-tensorboard"]
    for store in opts["train"]:
        args += ["--train", store]
    for store in opts["val"]:
        args += ["--val", store]
    for key in ("backbone", "batch_size", "steps", "val_every", "checkpoint_every"):
        args += [f"--{key.replace('_', '-')}", str(opts[key])]
    for key in ("log_every", "workers", "device"):
        args += [f"--{key.replace('_', '-')}", str(opts[key])]
    return args


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_env() -> dict[str, str]:
    """Environment that keeps gloo on the loopback interface."""
    env = {"OMP_NUM_THREADS": "1"}
    if sys.platform.startswith("linux"):
        env["GLOO_SOCKET_IFNAME"] = "lo"
    return env


def start_torchrun(args: list[str], nproc: int = 2) -> subprocess.Popen[str]:
    """Start ``torchrun --nproc_per_node nproc -m rasterkit_cli.motioncnn train --ddp
    ARGS`` on 127.0.0.1, in a session of its own (so that a hang can be killed with its
    workers)."""
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        str(nproc),
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(free_port()),
        "-m",
        "rasterkit_cli.motioncnn",
        "train",
        "--ddp",
        *args,
    ]
    env = {**os.environ, **loopback_env(), "PYTHONPATH": repo_pythonpath()}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    return subprocess.Popen(
        cmd,
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def finish(proc: subprocess.Popen[str]) -> subprocess.CompletedProcess[str]:
    """Wait for a :func:`start_torchrun` process (killing it, and failing, on a hang)."""
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"torchrun did not finish in {TIMEOUT} s:\n{err[-4000:]}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def torchrun(args: list[str], nproc: int = 2) -> subprocess.CompletedProcess[str]:
    """Run :func:`start_torchrun` to the end."""
    return finish(start_torchrun(args, nproc))


def records(run: Path, kind: str) -> list[dict[str, Any]]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def assert_same_weights(a: dict[str, Any], b: dict[str, Any], atol: float) -> None:
    assert a["model"].keys() == b["model"].keys()
    for name, tensor in a["model"].items():
        torch.testing.assert_close(b["model"][name], tensor, rtol=0, atol=atol, msg=name)
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        scale = float(sa["exp_avg"].abs().max())  # gradients of a loss of ~1e4
        torch.testing.assert_close(sb["exp_avg"], sa["exp_avg"], rtol=0, atol=1e-4 * scale)


@pytest.fixture(scope="module")
def ddp_run(options, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted 2-process run (B per rank) through torchrun and the CLI."""
    run = tmp_path_factory.mktemp("ddp") / "run"
    proc = torchrun(cli_args(options(run)))
    assert proc.returncode == 0, proc.stderr[-4000:]
    summaries = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert len(summaries) == 1, proc.stdout  # printed by rank 0 only
    assert json.loads(summaries[0])["status"] == "finished"
    return run


@pytest.mark.slow
@needs_gloo
def test_two_ranks_match_one_process_with_the_global_batch(
    options, ddp_run: Path, tmp_path: Path
) -> None:
    single = tmp_path / "single"
    summary = Trainer(from_values(TrainConfig, options(single, batch_size=2 * BATCH))).fit()
    assert summary["step"] == STEPS and summary["epoch"] == 1

    # rank 0 alone wrote the run directory
    assert set(os.listdir(ddp_run)) == {"config.json", "metrics.jsonl", "last.pt", "best.pt"}
    cfg = json.loads((ddp_run / "config.json").read_text())
    assert cfg["resolved"]["world_size"] == 2 and cfg["options"]["optim"]["batch_size"] == BATCH
    assert cfg["resolved"]["batches_per_epoch"] == 5

    a, b = load_checkpoint(single / "last.pt"), load_checkpoint(ddp_run / "last.pt")
    assert a["step"] == b["step"] == STEPS and a["sampler"] == b["sampler"]
    assert a["world_size"] == 1 and b["world_size"] == 2
    # Only the order of the floating-point sums differs (measured: 1.2e-6 after 6 steps).
    assert_same_weights(a, b, atol=1e-5)

    # the logged training loss is the mean over both ranks: the global batch's loss
    la, lb = records(single, "train"), records(ddp_run, "train")
    assert [r["step"] for r in lb] == list(range(1, STEPS + 1))
    np.testing.assert_allclose([r["loss"] for r in lb], [r["loss"] for r in la], rtol=1e-5)
    # validation: each rank takes half of the 14 samples, the sums are all-reduced
    va, vb = records(single, "val"), records(ddp_run, "val")
    assert [r["step"] for r in vb] == [3, 6] and all(r["n"] == 14 for r in vb)
    for key in ("loss", "min_ade", "min_fde"):
        np.testing.assert_allclose([r[key] for r in vb], [r[key] for r in va], rtol=1e-5)

    # every rank's RNG state is in the checkpoint; the ranks' streams differ
    assert len(b["rng_ranks"]) == 2 and torch.equal(b["rng"]["torch"], b["rng_ranks"][0]["torch"])
    assert not torch.equal(b["rng_ranks"][0]["torch"], b["rng_ranks"][1]["torch"])

    # a 2-process checkpoint does not resume in one process
    copy = tmp_path / "copy"
    shutil.copytree(ddp_run, copy)
    result = _runner().invoke(main, ["train", "--out", str(copy), "--resume", "--steps", "8"])
    assert result.exit_code != 0 and "2 process(es)" in result.output


def _stop_worker(rank: int, opts: dict[str, Any], port: int) -> None:
    """One rank of the run that rank 1 stops with SIGTERM during step 3."""
    from motioncnn_model.checkpoint import rng_state
    from motioncnn_model.distributed import distributed

    os.environ.update(
        {
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": "2",
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            **loopback_env(),
        }
    )
    torch.set_num_threads(1)
    with distributed("cpu"):
        trainer = Trainer(from_values(TrainConfig, opts))
        step = trainer.train_step

        def signalled_step(batch: Any) -> Any:
            loss = step(batch)
            torch.rand(1 + rank)  # draw from the RNGs, as dropout would
            np.random.random()  # noqa: NPY002
            if rank == 1 and trainer.position.step == 2:  # the third step
                os.kill(os.getpid(), signal.SIGTERM)
            return loss

        trainer.train_step = signalled_step  # type: ignore[method-assign]
        summary = trainer.fit()
        assert summary["status"] == "stopped" and summary["step"] == 3, summary
        mine = rng_state()
        ckpt = load_checkpoint(Path(opts["out"]) / "last.pt")
        assert ckpt["step"] == 3 and len(ckpt["rng_ranks"]) == 2
        assert torch.equal(ckpt["rng_ranks"][rank]["torch"], mine["torch"])
        other = ckpt["rng_ranks"][1 - rank]["torch"]
        assert not torch.equal(other, mine["torch"])
        # A new trainer seeds every rank afresh; resuming gives each rank its own state.
        resumed = Trainer(from_values(TrainConfig, opts), resume=True)
        assert resumed.position.step == 3
        assert torch.equal(torch.get_rng_state(), mine["torch"])
        np_key = np.random.get_state()[1]  # noqa: NPY002
        assert np.array_equal(np_key, mine["numpy"]["key"].numpy().astype(np.uint32))


@pytest.mark.slow
@needs_gloo
def test_stop_on_one_rank_then_resume_equals_uninterrupted(
    options, ddp_run: Path, tmp_path: Path
) -> None:
    import torch.multiprocessing as mp

    stopped = tmp_path / "stopped"
    workers = mp.start_processes(
        _stop_worker, args=(options(stopped), free_port()), nprocs=2, join=False
    )
    deadline = time.monotonic() + TIMEOUT
    while not workers.join(timeout=1):  # raises if a rank failed
        if time.monotonic() > deadline:
            for process in workers.processes:
                process.kill()
            pytest.fail(f"the DDP ranks did not finish in {TIMEOUT} s")
    assert records(stopped, "train")[-1]["step"] == 3  # rank 0 stopped at rank 1's step

    # resume in fresh processes, through torchrun; the options come from config.json
    proc = torchrun(["--out", str(stopped), "--resume"])
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "resumed at step 3" in proc.stderr

    a, b = load_checkpoint(ddp_run / "last.pt"), load_checkpoint(stopped / "last.pt")
    assert a["step"] == b["step"] == STEPS and a["sampler"] == b["sampler"]
    assert_same_weights(a, b, atol=1e-6)
    la, lb = records(ddp_run, "train"), records(stopped, "train")
    assert [r["step"] for r in lb] == list(range(1, STEPS + 1))
    np.testing.assert_allclose([r["loss"] for r in lb], [r["loss"] for r in la], rtol=1e-6)


@pytest.mark.slow
@needs_gloo
def test_sigterm_to_torchrun_stops_and_saves_with_loader_workers(options, tmp_path: Path) -> None:
    """torchrun forwards SIGTERM to each worker's whole process group: the loader's
    worker processes must survive it so that the ranks can finish the step and save."""
    run = tmp_path / "run"
    opts = options(run, val=[], steps=500, workers=1)
    proc = start_torchrun(cli_args(opts))
    deadline = time.monotonic() + TIMEOUT
    metrics = run / "metrics.jsonl"
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 2):
        if proc.poll() is not None or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)  # torchrun itself, as a scheduler would
    done = finish(proc)
    summaries = [line for line in done.stdout.splitlines() if line.startswith("{")]
    assert len(summaries) == 1, done.stderr[-4000:]
    summary = json.loads(summaries[0])
    assert summary["status"] == "stopped" and 2 <= summary["step"] < 500, summary
    assert "DataLoader worker" not in done.stderr
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["step"] == summary["step"] == records(run, "train")[-1]["step"]
    assert len(ckpt["rng_ranks"]) == 2


def _runner() -> Any:
    from click.testing import CliRunner

    return CliRunner()


def test_ddp_needs_torchrun(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(key, raising=False)
    out = str(tmp_path / "run")
    result = _runner().invoke(main, ["train", "--ddp", "--train", "x.zarr", "--out", out])
    assert result.exit_code == 2 and "torchrun --nproc_per_node N" in result.output

    # one of several processes without --ddp would train its shard alone: refused
    monkeypatch.setenv("WORLD_SIZE", "2")
    result = _runner().invoke(main, ["train", "--train", "x.zarr", "--out", out])
    assert result.exit_code == 2 and "without --ddp" in result.output
    config = from_values(TrainConfig, {"train": ["x.zarr"], "out": out})
    with pytest.raises(ValueError, match="no process group"):
        Trainer(config, rank=0, world_size=2)
