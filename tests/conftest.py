"""Shared fixtures: where the real WOMD record and the golden rasters are, and small
synthetic stores converted once per session."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_WOMD = REPO.parent / "shared" / "womd"


def _real_record_path() -> Path | None:
    env = os.environ.get("RASTERKIT_WOMD_EXAMPLE")
    candidates = [Path(env)] if env else []
    candidates.append(SHARED_WOMD / "motion_data_one_example.tfrecord")
    for path in candidates:
        if path.is_file():
            return path
    return None


@pytest.fixture(scope="session")
def real_record() -> Path:
    """The real WOMD record (tf.Example, one scenario); skips where it is absent."""
    path = _real_record_path()
    if path is None:
        pytest.skip(
            "real WOMD record not found: set RASTERKIT_WOMD_EXAMPLE or place it at "
            f"{SHARED_WOMD / 'motion_data_one_example.tfrecord'}"
        )
    return path


@pytest.fixture(scope="session")
def reference_dir(real_record: Path) -> Path:
    """The golden rasters of the authors' renderer for the real record."""
    env = os.environ.get("RASTERKIT_WOMD_REFERENCE")
    path = Path(env) if env else real_record.parent / "reference"
    if not path.is_dir() or not list(path.glob("*.npz")):
        pytest.skip(f"golden reference rasters not found in {path}")
    return path


# ------------------------------------------------------------ small synthetic stores


def _convert_synthetic(
    root: Path, name: str, *, size: int | None, n_shards: int, scenarios: int, seed: int
) -> str:
    """Synthetic WOMD shards converted with the default preset, the geometry scaled to
    ``size`` x ``size`` pixels (same metres covered, target on the middle row)."""
    from rasterkit.convert import ConvertOptions, convert
    from rasterkit.presets import get_preset
    from rasterkit.womd import write_example_dataset

    spec = get_preset("motioncnn")
    if size is not None:
        g = spec.geometry
        scale = size / g.image_size[0]
        geometry = dataclasses.replace(
            g,
            image_size=(size, size),
            pixels_per_metre=g.pixels_per_metre * scale,
            target_pixel=(g.target_pixel[0] * scale, g.target_pixel[1] * scale),
        )
        spec = dataclasses.replace(spec, geometry=geometry)
    src = root / f"{name}-src"
    src.mkdir()
    shards = write_example_dataset(src, n_shards=n_shards, scenarios_per_shard=scenarios, seed=seed)
    out = str(root / f"{name}.zarr")
    convert(shards, out, ConvertOptions(spec=spec), workers=1)
    return out


@pytest.fixture(scope="session")
def small_store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A synthetic store of 64 x 64 rasters (2 parts, 6 scenarios), for fast training."""
    root = tmp_path_factory.mktemp("small")
    return _convert_synthetic(root, "small", size=64, n_shards=2, scenarios=3, seed=0)


@pytest.fixture(scope="session")
def small_val_store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Another small synthetic store (other scenarios), for validation."""
    root = tmp_path_factory.mktemp("small-val")
    return _convert_synthetic(root, "small-val", size=64, n_shards=1, scenarios=2, seed=1)


@pytest.fixture(scope="session")
def full_store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A synthetic store of full-size (224 x 224) MotionCNN rasters (2 parts)."""
    root = tmp_path_factory.mktemp("full")
    return _convert_synthetic(root, "full", size=None, n_shards=2, scenarios=3, seed=0)


@pytest.fixture(scope="session")
def real_store(real_record: Path, tmp_path_factory: pytest.TempPathFactory) -> str:
    """The real WOMD record converted with the default preset (its tracks to predict)."""
    from rasterkit.convert import ConvertOptions, convert
    from rasterkit.presets import get_preset

    out = str(tmp_path_factory.mktemp("real") / "real.zarr")
    convert([str(real_record)], out, ConvertOptions(spec=get_preset("motioncnn")))
    return out
