"""What a training run reports as it goes: metrics.jsonl, TensorBoard, the progress display.

:class:`RunLog` is the one object the trainer reports to (rank 0 writes, the other ranks
hold a disabled one): a training record every ``log_every`` steps, a validation record
after each validation, notes (resume, stop). :func:`write_json` writes config.json
atomically; :func:`versions` are the library versions it records.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from motioncnn_model.files import atomic_write_bytes

__all__ = ["MetricsLog", "Progress", "RunLog", "open_tensorboard", "versions", "write_json"]


def versions() -> dict[str, str]:
    """The versions of python, torch, numpy, timm and rasterkit, for config.json."""
    import numpy as np
    import torch

    from motioncnn_model.model import import_timm

    out = {"python": platform.python_version(), "torch": torch.__version__}
    out["numpy"] = np.__version__
    try:
        out["timm"] = import_timm().__version__
    except Exception:  # pragma: no cover - reported, not needed
        out["timm"] = "unavailable"
    try:
        from importlib.metadata import version

        out["rasterkit"] = version("rasterkit")
    except Exception:
        out["rasterkit"] = "source"
    return out


def write_json(doc: Mapping[str, Any], path: Path) -> None:
    """``doc`` as indented JSON at ``path``, atomically (non-JSON values as ``str``)."""
    atomic_write_bytes(json.dumps(doc, indent=2, default=str).encode(), path)


class MetricsLog:
    """metrics.jsonl: one flushed JSON line per record (nothing when not ``enabled``).

    On resume (``resume_step`` given) the lines past the checkpoint's step are dropped
    first; a fresh run (e.g. after one killed before its first checkpoint) starts the
    file anew."""

    def __init__(self, path: Path, enabled: bool, resume_step: int | None) -> None:
        self.path = path
        self.file = None
        if not enabled:
            return
        if resume_step is not None and path.exists():
            kept = []
            for line in path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue  # a line cut by a kill
                if int(rec.get("step", 0)) <= resume_step:
                    kept.append(json.dumps(rec))
            atomic_write_bytes(("\n".join(kept) + "\n" if kept else "").encode(), path)
        mode = "a" if resume_step is not None else "w"
        self.file = open(path, mode, encoding="utf-8")  # noqa: SIM115 - closed in close()

    def write(self, record: Mapping[str, Any]) -> None:
        """Append ``record`` as one line and flush."""
        if self.file is not None:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self.file is not None:
            self.file.close()
            self.file = None


class Progress:
    """A tqdm bar on a terminal, plain lines on stderr otherwise (nothing when not
    ``enabled``). ``tty`` forces the bar (True) or the lines (False); None: detect."""

    def __init__(self, total: int, initial: int, enabled: bool, tty: bool | None) -> None:
        self.enabled = enabled
        self.bar = None
        tty = sys.stderr.isatty() if tty is None else tty
        if enabled and tty:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)

    def step(self) -> None:
        """Advance the bar by one step."""
        if self.bar is not None:
            self.bar.update(1)

    def report(self, text: str, postfix: Mapping[str, str]) -> None:
        """A periodic status: the bar's postfix, or ``text`` as a line."""
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.set_postfix(postfix, refresh=False)
        else:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def note(self, text: str) -> None:
        """A one-off message (written above the bar)."""
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()

    def close(self) -> None:
        """Close the bar."""
        if self.bar is not None:
            self.bar.close()


def open_tensorboard(path: Path) -> Any:
    """A TensorBoard ``SummaryWriter`` on ``path``, or None without tensorboard."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:
        return None
    return SummaryWriter(str(path))


class RunLog:
    """The records of a run in ``out``: metrics.jsonl, TensorBoard events (``tb/``, if
    ``tensorboard`` and installed) and the progress display, all off unless ``enabled``
    (rank 0). ``resume_step``: the step the run resumed at (see :class:`MetricsLog`);
    ``progress``: :class:`Progress`'s ``tty``."""

    def __init__(
        self,
        out: Path,
        *,
        enabled: bool,
        resume_step: int | None,
        tensorboard: bool,
        progress: bool | None,
        total_steps: int,
        step: int,
    ) -> None:
        self.metrics = MetricsLog(out / "metrics.jsonl", enabled, resume_step)
        self.tb = open_tensorboard(out / "tb") if (enabled and tensorboard) else None
        self.progress = Progress(total_steps, step, enabled, progress)
        self.total_steps = total_steps

    def resumed(self, step: int, epoch: int) -> None:
        """Record that the run resumed at ``step``."""
        self.metrics.write({"kind": "resume", "step": step, "time": time.time()})
        self.progress.note(f"resumed at step {step} (epoch {epoch})")

    def step(self) -> None:
        """One training step done."""
        self.progress.step()

    def train(self, step: int, epoch: int, loss: float, lr: float, rate: float) -> None:
        """A training record: mean ``loss`` since the last one, ``lr``, samples/s."""
        rec = {
            "kind": "train",
            "step": step,
            "epoch": epoch,
            "loss": loss,
            "lr": lr,
            "samples_per_s": rate,
            "time": time.time(),
        }
        self.metrics.write(rec)
        if self.tb is not None:
            self.tb.add_scalar("train/loss", loss, step)
            self.tb.add_scalar("train/lr", lr, step)
            self.tb.add_scalar("train/samples_per_s", rate, step)
        self.progress.report(
            f"step {step}/{self.total_steps} epoch {epoch} "
            f"loss {loss:.4g} lr {lr:.3g} {rate:.0f} samples/s",
            {"loss": f"{loss:.4g}", "samples/s": f"{rate:.0f}"},
        )

    def validation(self, step: int, val: Mapping[str, Any]) -> None:
        """A validation record (``loss``, ``min_ade``, ``min_fde``, ``n``)."""
        self.metrics.write({"kind": "val", "step": step, **val, "time": time.time()})
        if self.tb is not None:
            for k in ("loss", "min_ade", "min_fde"):
                self.tb.add_scalar(f"val/{k}", val[k], step)
        self.progress.note(
            f"validation at step {step}: loss {val['loss']:.4g} "
            f"minADE {val['min_ade']:.3f} minFDE {val['min_fde']:.3f} ({val['n']} samples)"
        )

    def note(self, text: str) -> None:
        """A one-off message on the progress display."""
        self.progress.note(text)

    def close(self) -> None:
        """Close the display, metrics.jsonl and the TensorBoard writer."""
        self.progress.close()
        self.metrics.close()
        if self.tb is not None:
            self.tb.close()
