"""What the scene validation costs: ``validate_scene`` per record against the conversion.

Issue #9 allows validation and the drawing's clipping together at most 2% of the
conversion time. This times :func:`rasterkit.limits.validate_scene` on each real
record (the tf.Example one and the two Scenario ones; many calls, best and median of
repeats) and, side by side (round robin, so a noisy spell hits both), the
conversion's own per-record time of the real tf.Example record (replicated into one
shard, converted on one worker process as ``benchmarks/convert.py`` does) in both
presets, and prints the share. Usage::

    python benchmarks/validate.py [--copies 20] [--repeat 5] [--calls 2000]

The machine this runs on may be shared and noisy: compare numbers of one run.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from rasterkit.convert import ConvertOptions, convert
from rasterkit.executors import ProcessExecutor, single_thread_environment
from rasterkit.limits import validate_scene
from rasterkit.presets import get_preset
from rasterkit.scene import Scene
from rasterkit.womd import iter_records, write_records
from rasterkit.womd.formats import parse_record

SHARED = Path(__file__).resolve().parents[2] / "shared/womd"
RECORDS = {
    "tf.Example a3bb37c2": SHARED / "motion_data_one_example.tfrecord",
    "Scenario 637f20ca": SHARED / "motion_data_one_scenario.tfrecord",
    "Scenario ee519cf5": SHARED / "womd_scenario_input.tfrecord",
}
PRESETS = ("motioncnn", "motioncnn-reference")


def _validate_us(scene: Scene, calls: int) -> float:
    """Microseconds per ``validate_scene`` call, over ``calls`` calls."""
    t0 = time.perf_counter()
    for _ in range(calls):
        validate_scene(scene)
    return 1e6 * (time.perf_counter() - t0) / calls


def _convert_ms(shard: str, out: Path, preset: str) -> float:
    """The shard task's own milliseconds per record (read, parse and validate,
    rasterize, write), on one worker process."""
    if out.exists():
        shutil.rmtree(out)
    options = ConvertOptions(spec=get_preset(preset))
    (result,) = convert([shard], str(out), options, executor=ProcessExecutor(1)).results
    return 1e3 * result.seconds["total"] / result.records


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--copies", type=int, default=20, help="copies of the real record")
    ap.add_argument("--repeat", type=int, default=5, help="round-robin repeats")
    ap.add_argument("--calls", type=int, default=2000, help="validate_scene calls per repeat")
    args = ap.parse_args()
    single_thread_environment()
    scenes = {
        name: parse_record(next(iter_records(path))[1])
        for name, path in RECORDS.items()
        if path.is_file()
    }
    if "tf.Example a3bb37c2" not in scenes:
        raise SystemExit(f"the real tf.Example record is not at {RECORDS['tf.Example a3bb37c2']}")
    tmp = Path(tempfile.mkdtemp(prefix="rasterkit-bench-validate-"))
    try:
        shard = tmp / "real.tfrecord"
        raw = next(iter_records(RECORDS["tf.Example a3bb37c2"]))[1]
        write_records(shard, [raw] * args.copies)
        valid_us: dict[str, list[float]] = {name: [] for name in scenes}
        convert_ms: dict[str, list[float]] = {preset: [] for preset in PRESETS}
        for _ in range(args.repeat):
            for preset in PRESETS:
                convert_ms[preset].append(_convert_ms(str(shard), tmp / "out.zarr", preset))
                for name, scene in scenes.items():
                    valid_us[name].append(_validate_us(scene, args.calls))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    n = args.repeat * len(PRESETS)
    print(f"validate_scene, us per record (best / median of {n} x {args.calls} calls):")
    for name, times in valid_us.items():
        print(f"  {name:<22} {min(times):7.1f} / {statistics.median(times):7.1f}")
    tf_us = statistics.median(valid_us["tf.Example a3bb37c2"])
    print(
        f"conversion of the real tf.Example record, ms per record (best / median of {args.repeat}):"
    )
    for preset, times in convert_ms.items():
        ms = statistics.median(times)
        print(
            f"  {preset:<22} {min(times):7.2f} / {ms:7.2f}   validation: "
            f"{100 * tf_us / (1e3 * ms):.2f}% of it (medians)"
        )


if __name__ == "__main__":
    main()
