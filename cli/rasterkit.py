"""The ``rasterkit`` command: convert WOMD shards, list layers, inspect and show stores."""

from __future__ import annotations

import json
import logging
import sys
import tempfile
from collections import Counter
from pathlib import Path

import click

from rasterkit.errors import RasterkitError
from rasterkit.executors import single_thread_environment
from rasterkit_cli.common import CONTEXT

# One process per core: numerical thread pools would only busy-wait. The commands
# import numpy lazily, so this runs first.
single_thread_environment()


@click.group(context_settings=CONTEXT)
@click.version_option(package_name="rasterkit")
def main() -> None:
    """Rasterize the Waymo Open Motion Dataset for MotionCNN into chunked zarr stores."""


def _parse_params(values: tuple[str, ...]) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for item in values:
        key, sep, value = item.partition("=")
        layer, dot, name = key.partition(".")
        if not sep or not dot or not layer or not name:
            raise click.BadParameter(f"{item!r}: expected LAYER.PARAM=VALUE", param_hint="--param")
        out.setdefault(layer, {})[name] = value
    return out


class _Progress:
    """A tqdm bar on a terminal, plain log lines otherwise."""

    def __init__(self, n_shards: int, quiet: bool) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty() and not quiet
        self.records = 0
        self.samples = 0
        self.bar = None
        if self.tty:
            from tqdm import tqdm

            self.bar = tqdm(total=n_shards, unit="shard", dynamic_ncols=True, file=sys.stderr)

    def event(self, e: dict) -> None:
        self.records += e.get("records", 0)
        self.samples += e.get("samples", 0)
        if self.bar is not None:
            rate = self.samples / max(self.bar.format_dict["elapsed"], 1e-9)
            self.bar.set_postfix_str(
                f"records={self.records} samples={self.samples} {rate:.0f} samples/s", refresh=True
            )

    def shard(self, result, summary) -> None:  # type: ignore[no-untyped-def]
        if self.bar is not None:
            self.bar.update(1)
        elif not self.quiet:
            done = summary.shards_done + len(summary.failures) + summary.shards_resumed
            if result is None:
                click.echo(f"[{done}/{summary.shards}] FAILED {summary.failures[-1]}", err=True)
            else:
                click.echo(
                    f"[{done}/{summary.shards}] {result.source}: {result.samples} samples from "
                    f"{result.records} records in {result.seconds['total']:.1f} s",
                    err=True,
                )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@main.command(context_settings=CONTEXT)
@click.argument("paths", nargs=-1, required=True)
@click.option(
    "--example",
    is_flag=True,
    help="Convert a generated WOMD-schema example (2 synthetic shards); PATHS is just OUTPUT.",
)
@click.option("--workers", "-j", type=int, default=None, help="Local worker processes [CPUs].")
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Run on a Dask cluster: tcp://HOST:PORT of a running scheduler, or local:N for N "
    "local Dask worker processes (needs rasterkit[dask]; see docs/scaling.md).",
)
@click.option(
    "--scheduler-file",
    type=click.Path(dir_okay=False),
    default=None,
    help="Run on the Dask cluster whose scheduler wrote this JSON file.",
)
@click.option("--preset", default="motioncnn", show_default=True, help="Raster preset.")
@click.option(
    "--layers",
    default=None,
    help="Comma-separated layers in output order: names (see `rasterkit layers`) or "
    "module:Class paths. Default: the preset's.",
)
@click.option(
    "--param",
    "params",
    multiple=True,
    metavar="LAYER.PARAM=VALUE",
    help="Override a layer parameter, e.g. roadmap.style=reference (repeatable).",
)
@click.option(
    "--select",
    "selection",
    type=click.Choice(["tracks_to_predict", "all", "objects_of_interest"]),
    default="tracks_to_predict",
    show_default=True,
    help="Which agents become samples.",
)
@click.option("--limit", type=int, default=None, help="Read at most N records of each shard.")
@click.option(
    "--womd-version",
    type=click.Choice(["1.0", "1.1", "1.2"]),
    default=None,
    help="WOMD version of the inputs [detected per record].",
)
@click.option(
    "--skip-bad-records",
    is_flag=True,
    help="Skip (and count) records that fail to parse instead of failing their shard.",
)
@click.option("--codec", default=None, help="Raster codec (see docs/store-format.md).")
@click.option("--overwrite", is_flag=True, help="Replace an existing store.")
@click.option("--resume", is_flag=True, help="Continue an interrupted conversion.")
@click.option("--quiet", "-q", is_flag=True, help="No progress output.")
def convert(
    paths: tuple[str, ...],
    example: bool,
    workers: int | None,
    scheduler: str | None,
    scheduler_file: str | None,
    preset: str,
    layers: str | None,
    params: tuple[str, ...],
    selection: str,
    limit: int | None,
    womd_version: str | None,
    skip_bad_records: bool,
    codec: str | None,
    overwrite: bool,
    resume: bool,
    quiet: bool,
) -> None:
    """Convert WOMD tf.Example shards INPUTS... into the store OUTPUT.zarr.

    INPUTS are files, globs, directories or fsspec URLs (gs://, s3://, ...). One
    input shard is one unit of work; each becomes visible in the store only once
    complete, so an interrupted run continues with --resume.
    """
    from rasterkit.convert import ConvertOptions, default_workers
    from rasterkit.convert import convert as run_convert
    from rasterkit.presets import get_preset
    from rasterkit.store import DEFAULT_RASTER_CODEC

    if overwrite and resume:
        raise click.UsageError("--overwrite and --resume exclude each other")
    if scheduler and scheduler_file:
        raise click.UsageError("--scheduler and --scheduler-file exclude each other")
    on_dask = bool(scheduler or scheduler_file)
    if on_dask and workers is not None:
        raise click.UsageError("--workers is for local processes; a Dask cluster has its own")
    if example:
        if len(paths) != 1:
            raise click.UsageError("with --example give only OUTPUT.zarr")
        inputs: list[str] = []
    else:
        if len(paths) < 2:
            raise click.UsageError("give INPUTS... and OUTPUT.zarr (or --example OUTPUT.zarr)")
        inputs = list(paths[:-1])
    output = paths[-1]
    if on_dask and output.startswith("memory://"):
        raise click.UsageError("a memory:// store is not reachable from Dask worker processes")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        spec = get_preset(preset)
        if layers or params:
            names = [n.strip() for n in layers.split(",") if n.strip()] if layers else None
            spec = spec.with_layers(names, _parse_params(params))
        spec.build_layers()  # fail here, not in a worker, on a bad layer or parameter
        options = ConvertOptions(
            spec=spec,
            selection=selection,
            limit=limit,
            version=womd_version,
            skip_bad_records=skip_bad_records,
            raster_codec=codec or DEFAULT_RASTER_CODEC,
        )
        executor = None
        if on_dask:
            from rasterkit.dask_executor import DaskExecutor

            executor = DaskExecutor(scheduler, scheduler_file=scheduler_file)
            # Workers write the parts themselves: a local path must mean the same
            # directory to every one of them (their working directory may differ).
            local = output[len("file://") :] if output.startswith("file://") else output
            if "://" not in local and not Path(local).expanduser().is_absolute():
                output = str(Path(local).expanduser().absolute())
                if executor.remote and not quiet:
                    click.echo(
                        f"warning: workers write to {output}: it must be on a filesystem "
                        "every worker mounts at this path (or give a gs:// / s3:// URL)",
                        err=True,
                    )
        with tempfile.TemporaryDirectory(prefix="rasterkit-example-") as tmp:
            if example:
                from rasterkit.womd import write_example_dataset

                inputs = write_example_dataset(tmp, n_shards=2, scenarios_per_shard=4, seed=0)
                if not quiet:
                    click.echo(f"generated {len(inputs)} synthetic WOMD shards in {tmp}", err=True)
            from rasterkit.womd import resolve_inputs

            n_shards = len(resolve_inputs(inputs))
            progress = _Progress(n_shards, quiet)
            try:
                summary = run_convert(
                    inputs,
                    output,
                    options,
                    executor=executor,
                    workers=workers if workers is not None else min(default_workers(), n_shards),
                    overwrite=overwrite,
                    resume=resume,
                    on_progress=progress.event,
                    on_shard=progress.shard,
                )
            finally:
                progress.close()
    except (RasterkitError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:  # e.g. the output is not writable, or its credentials fail
        raise click.ClickException(f"{output}: {type(exc).__name__}: {exc}") from None
    if not quiet:
        for line in summary.lines():
            click.echo(line, err=True)
        for w in summary.warnings[:10]:
            click.echo(f"warning: {w}", err=True)


@main.command(context_settings=CONTEXT)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def layers(as_json: bool) -> None:
    """List the installed layers with their channels and parameters."""
    import dataclasses

    from rasterkit.layers import available_layers, build_layer

    rows = []
    for name, target in available_layers().items():
        try:
            layer = build_layer(name)
        except RasterkitError as exc:
            rows.append({"name": name, "class": target, "error": str(exc)})
            continue
        params = {f.name: getattr(layer.params, f.name) for f in dataclasses.fields(layer.params)}
        rows.append(
            {"name": name, "class": target, "channels": list(layer.channel_names), "params": params}
        )
    if as_json:
        click.echo(json.dumps(rows, indent=2, default=str))
        return
    for row in rows:
        click.echo(f"{row['name']}  ({row['class']})")
        if "error" in row:
            click.echo(f"    cannot load: {row['error']}")
            continue
        ch = row["channels"]
        shown = ", ".join(ch) if len(ch) <= 4 else f"{ch[0]}, ..., {ch[-1]}"
        click.echo(f"    {len(ch)} channels: {shown}")
        for k, v in row["params"].items():
            click.echo(f"    --param {row['name']}.{k}={v}")


@main.command(context_settings=CONTEXT)
def presets() -> None:
    """List the raster presets and their layers."""
    from rasterkit.presets import DEFAULT_PRESET, PRESETS

    for name, spec in PRESETS.items():
        mark = " (default)" if name == DEFAULT_PRESET else ""
        click.echo(f"{name}{mark}")
        g = spec.geometry
        click.echo(
            f"    {g.width}x{g.height} px, {g.pixels_per_metre} px/m, target at {g.target_pixel},"
            f" rotation by {g.rotation}"
        )
        for ls in spec.layers:
            params = ", ".join(f"{k}={v}" for k, v in ls.params.items())
            click.echo(f"    {ls.layer}: {params}")


_TYPE_NAMES = {0: "unset", 1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}


@main.command(context_settings=CONTEXT)
@click.argument("store_path")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def info(store_path: str, as_json: bool) -> None:
    """Describe the store STORE_PATH: samples per agent type, spec, sources, size."""
    from rasterkit.store import open_store

    try:
        store = open_store(store_path)
    except (RasterkitError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    attrs = store.attrs
    n = len(store)
    types = Counter(store.sample_fields["agent_type"].tolist()) if n else Counter()
    size = store.nbytes_on_disk()
    files = store.n_files()
    report = {
        "store": store_path,
        "samples": n,
        "scenes": store.n_scenes,
        "agent_types": {_TYPE_NAMES.get(k, str(k)): v for k, v in sorted(types.items())},
        "raster_shape": list(store.raster_shape),
        "preset": attrs.get("raster", {}).get("preset"),
        "channel_names": store.channel_names,
        "layers": attrs.get("raster", {}).get("layers"),
        "options": attrs.get("options"),
        "sources": attrs.get("sources", []),
        "bytes_on_disk": size,
        "files": files,
        "format_version": attrs.get("format_version"),
        "rasterkit_version": attrs.get("rasterkit_version"),
        "finalized": attrs.get("finalized"),
    }
    if as_json:
        click.echo(json.dumps(report, indent=2, default=str))
        return
    click.echo(
        f"store       {store_path}  (format {report['format_version']}, "
        f"rasterkit {report['rasterkit_version']})"
    )
    state = "finalized " + str(report["finalized"]) if report["finalized"] else "NOT finalized"
    click.echo(f"state       {state}")
    click.echo(f"samples     {n} from {store.n_scenes} scenes")
    click.echo("by type     " + ", ".join(f"{k}: {v}" for k, v in report["agent_types"].items()))
    c, h, w = store.raster_shape
    click.echo(f"raster      {c} x {h} x {w} uint8, preset {report['preset']}")
    for layer in report["layers"] or []:
        params = ", ".join(f"{k}={v}" for k, v in layer.get("params", {}).items())
        click.echo(f"  layer     {layer['name']} ({len(layer['channels'])} ch): {params}")
    opts = report["options"] or {}
    click.echo(f"selection   {opts.get('selection')}, limit {opts.get('limit')}")
    per = size / n if n else 0
    click.echo(f"on disk     {size / 1e6:.2f} MB in {files} files ({per / 1e3:.1f} KB/sample)")
    click.echo(f"sources     {len(report['sources'])}")
    for s in report["sources"][:20]:
        click.echo(
            f"  {s.get('part')}  {s.get('path')}: {s.get('records')} records, "
            f"{s.get('samples')} samples"
        )
    if len(report["sources"]) > 20:
        click.echo(f"  ... and {len(report['sources']) - 20} more")


@main.command(context_settings=CONTEXT)
@click.argument("store_path")
@click.argument("index", type=int)
@click.option("-o", "--output", type=click.Path(dir_okay=False), required=True, help="PNG file.")
def show(store_path: str, index: int, output: str) -> None:
    """Draw sample INDEX of STORE_PATH: a colour composite with the future and every channel."""
    from rasterkit.store import open_store
    from rasterkit.viz import sample_figure, save_png

    try:
        store = open_store(store_path)
        sample = store[index]
    except IndexError:
        msg = f"index {index} out of range (store has {len(store)} samples)"
        raise click.ClickException(msg) from None
    except (RasterkitError, FileNotFoundError) as exc:
        raise click.ClickException(str(exc)) from None
    figure = sample_figure(sample, store.channel_names, store.raster_spec)
    Path(output).parent.mkdir(parents=True, exist_ok=True)
    save_png(output, figure)
    click.echo(f"wrote {output}")


if __name__ == "__main__":
    main()
