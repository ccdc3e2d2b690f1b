"""Conversion throughput: samples/s per core end to end, the stage split, size and memory.

Runs ``rasterkit.convert`` on one worker process (one core) for
  * the real WOMD record (replicated into one shard so the timing is stable), and
  * synthetic WOMD-schema shards (128 agents, 91 steps, 20000 roadgraph points),
each as tf.Example records and as Scenario records (format column: the real Scenario
record, another scenario than the real tf.Example one, with the default v1.2
conversion; the synthetic scenes written both ways, the Scenario read with the v1.1
rules so that both give the same scenes, samples and rasters), in the default
selection (tracks_to_predict) and in ``--select all``, and prints one table. Rates
are the shard task's own time (read, parse, rasterize, write); the
once-per-conversion worker start-up and the once-per-worker load of the Scenario
decoder (preloaded here, lazy in ``rasterkit convert``) are printed apart.
``--huge-boxes`` adds the real record with every agent's box 1e6 m x 1e6 m (issue
#9: such boxes once cost seconds per record in the reference preset). Usage::

    python benchmarks/convert.py [--real PATH] [--real-scenario PATH] [--copies 40]
        [--scenarios 24] [--huge-boxes]

The machine this runs on may be shared and noisy: compare rows of one run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import timeit
import warnings
from pathlib import Path

from rasterkit.convert import ConvertOptions, convert
from rasterkit.executors import ProcessExecutor, single_thread_environment
from rasterkit.presets import get_preset
from rasterkit.store import DuplicateScenarioWarning, open_store
from rasterkit.womd import encode_example, iter_records, parse_example, write_records, write_shard
from rasterkit.womd.formats import detect_format, parse_record
from rasterkit.womd.synthetic_scenario import write_scenario_shard

SHARED = Path(__file__).resolve().parents[2] / "shared/womd"
DEFAULT_REAL = SHARED / "motion_data_one_example.tfrecord"
DEFAULT_REAL_SCENARIO = SHARED / "motion_data_one_scenario.tfrecord"
#: The workers' preload: the conversion's, plus the Scenario decoder, so that every
#: row times the steady state (rasterkit convert loads the decoder lazily instead).
PRELOAD = ("rasterkit._preload_scenario",)

#: The 1e6 m boxes of ``--huge-boxes`` are beyond the default scene limits (a bad
#: record, see rasterkit.limits): the benchmark lets them through to time drawing them.
HUGE_BOX_LIMITS = ["max_box_size=inf"]


def _run(
    name: str, shard: str, out: Path, preset: str, selection: str, version: str | None = None
) -> dict:
    if out.exists():
        shutil.rmtree(out)
    options = ConvertOptions(
        spec=get_preset(preset),
        selection=selection,
        version=version,
        scene_limits=HUGE_BOX_LIMITS if name.startswith("1e6m") else [],
    )
    t0 = time.perf_counter()
    with warnings.catch_warnings():  # the shard repeats one record on purpose
        warnings.simplefilter("ignore", DuplicateScenarioWarning)
        summary = convert([shard], str(out), options, executor=ProcessExecutor(1, preload=PRELOAD))
    wall = time.perf_counter() - t0
    (result,) = summary.results
    store = open_store(str(out))
    n = result.samples
    sec = result.seconds
    return {
        "data": name,
        "format": result.input.get("format", "tf_example"),
        "preset": preset,
        "select": selection,
        "samples": n,
        "per_core": n / sec["total"],
        "wall": n / wall,
        "read": 1e3 * sec["read"] / n,
        "parse": 1e3 * sec["parse"] / n,
        "parse_rec": 1e3 * sec["parse"] / result.records,
        "raster": 1e3 * sec["rasterize"] / n,
        "write": 1e3 * sec["write"] / n,
        "kb": store.nbytes_on_disk() / n / 1e3,
        "files": 1000 * store.n_files() / n,
        "rss": result.peak_rss_mb,
    }


def _huge_boxes(raw: bytes) -> bytes:
    """The record with every agent's box 1e6 m long and wide, at every step."""
    features = parse_example(raw)
    for name, values in features.items():
        if name.startswith("state/") and name.endswith(("/length", "/width")):
            values[:] = 1e6
    return encode_example(features)


def _startup_seconds() -> float:
    """Wall-clock seconds for a fresh interpreter to import the forkserver's preload."""
    subprocess.run([sys.executable, "-c", "import rasterkit._preload"], check=True)  # warm cache
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import rasterkit._preload"], check=True)
    return time.perf_counter() - t0


def _parse_ms(shard: str, version: str | None) -> tuple[str, float]:
    """The format of the shard's first record and its parse time in this process, ms
    (best of 7 rounds of 10: the parse alone, as noise-free as this machine allows)."""
    (_, raw), *_ = list(iter_records(shard))
    fmt = detect_format(raw)
    parse_record(raw, format=fmt, version=version)  # compiled code loaded
    rounds = timeit.repeat(
        lambda: parse_record(raw, format=fmt, version=version), number=10, repeat=7
    )
    return fmt, 1e3 * min(rounds) / 10


def _scenario_load_seconds() -> float:
    """Seconds a fresh worker (the conversion's preload imported) takes to load the
    compiled Scenario decoder: what its first Scenario record costs on top."""
    code = (
        "import time, rasterkit._preload; t = time.perf_counter(); "
        "from rasterkit.womd.scenario import warm_up; warm_up(); "
        "print(time.perf_counter() - t)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)  # warm cache
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(out.stdout.split()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--real", default=os.environ.get("RASTERKIT_WOMD_EXAMPLE", str(DEFAULT_REAL)))
    ap.add_argument(
        "--real-scenario",
        default=os.environ.get("RASTERKIT_WOMD_SCENARIO", str(DEFAULT_REAL_SCENARIO)),
    )
    ap.add_argument("--copies", type=int, default=40, help="copies of the real record")
    ap.add_argument("--scenarios", type=int, default=24, help="synthetic scenarios")
    ap.add_argument("--preset", default="motioncnn")
    ap.add_argument("--repeat", type=int, default=3, help="round-robin repeats of every row")
    ap.add_argument("--huge-boxes", action="store_true", help="add the real record, boxes 1e6 m")
    args = ap.parse_args()
    single_thread_environment()  # one core per worker, as `rasterkit convert` runs them

    startup = _startup_seconds()
    scenario_load = _scenario_load_seconds()
    tmp = Path(tempfile.mkdtemp(prefix="rasterkit-bench-"))
    try:
        datasets = []
        if Path(args.real).is_file():
            (_, raw), *_ = list(iter_records(args.real))
            real = tmp / "real.tfrecord"
            write_records(real, [raw] * args.copies)
            datasets.append((f"real x{args.copies}", str(real)))
            if args.huge_boxes:
                huge = tmp / "huge.tfrecord"
                write_records(huge, [_huge_boxes(raw)] * args.copies)
                datasets.append((f"1e6m x{args.copies}", str(huge)))
        else:
            print(f"(real record not found at {args.real}: synthetic only)", file=sys.stderr)
        if Path(args.real_scenario).is_file():
            (_, raw), *_ = list(iter_records(args.real_scenario))
            real = tmp / "real-scenario.tfrecord"
            write_records(real, [raw] * args.copies)
            datasets.append((f"real x{args.copies}", str(real)))
        else:
            print(f"(real Scenario record not found at {args.real_scenario})", file=sys.stderr)
        synth = write_shard(tmp / "synthetic.tfrecord", args.scenarios, seed=0)
        datasets.append((f"synthetic x{args.scenarios}", synth))
        synth = write_scenario_shard(tmp / "synthetic-scenario.tfrecord", args.scenarios, seed=0)
        datasets.append((f"synthetic x{args.scenarios}", synth))
        versions = {synth: "1.1"}  # the synthetic tf.Example scenes' layout

        configs = [
            (name, shard, preset, selection)
            for name, shard in datasets
            for preset in (args.preset, "motioncnn-reference")
            for selection in ("tracks_to_predict", "all")
            if preset == args.preset or selection == "tracks_to_predict"
        ]
        runs: dict[int, list[dict]] = {k: [] for k in range(len(configs))}
        for r in range(args.repeat):  # round robin: a noisy spell hits every row alike
            for k, (name, shard, preset, selection) in enumerate(configs):
                out = tmp / "out.zarr"
                runs[k].append(_run(name, shard, out, preset, selection, versions.get(shard)))
                print(f"  run {r + 1}: {name} {preset} {selection}", file=sys.stderr)
        rows = []
        for k in range(len(configs)):
            ordered = sorted(runs[k], key=lambda row: row["per_core"])
            row = dict(ordered[len(ordered) // 2])  # the median run's stage split
            row["best"] = ordered[-1]["per_core"]
            rows.append(row)
        parse = [(name, *_parse_ms(shard, versions.get(shard))) for name, shard in datasets]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    head = (
        f"{'data':<15} {'format':<10} {'preset':<20} {'select':<17} {'samples':>7} "
        f"{'smp/s/core':>10} {'best':>5} {'read':>6} {'parse':>6} {'raster':>6} {'write':>6} "
        f"{'parse/rec':>9} {'KB/smp':>6} {'files/1k':>8} {'RSS MB':>6}"
    )
    print(
        f"\nend to end on one worker process, median (and best) of {args.repeat} round-robin"
        " runs; stage columns are ms per sample of the median run, parse/rec ms per record"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['data']:<15} {r['format']:<10} {r['preset']:<20} {r['select']:<17} "
            f"{r['samples']:>7} {r['per_core']:>10.0f} {r['best']:>5.0f} {r['read']:>6.2f} "
            f"{r['parse']:>6.2f} {r['raster']:>6.2f} {r['write']:>6.2f} {r['parse_rec']:>9.2f} "
            f"{r['kb']:>6.1f} {r['files']:>8.1f} {r['rss']:>6.0f}"
        )
    print("\nparse alone, one record in this process, best of 7 rounds of 10 (ms per record)")
    for name, fmt, ms in parse:
        print(f"{name:<15} {fmt:<10} {ms:>6.2f}")
    print(
        f"worker start-up, once per conversion (a fresh interpreter importing what the"
        f" forkserver preloads, compiled kernels included): {startup:.2f} s; the Scenario"
        f" decoder's load, once per worker process on its first Scenario record: "
        f"{scenario_load:.2f} s"
    )


if __name__ == "__main__":
    main()
