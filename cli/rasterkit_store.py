"""The ``rasterkit`` commands that read a store: ``info``, ``show``, ``verify`` and
``upgrade`` (registered on the ``rasterkit`` group by :mod:`rasterkit_cli.rasterkit`)."""

from __future__ import annotations

import json
import sys
import warnings
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from rasterkit.errors import RasterkitError
from rasterkit_cli.common import CONTEXT

if TYPE_CHECKING:
    from rasterkit.store import Store

__all__ = ["info", "show", "upgrade", "verify"]


def _store_error(store_path: str, exc: BaseException) -> click.ClickException:
    """One line for an error that opening or reading a store raised."""
    if isinstance(exc, RasterkitError):
        return click.ClickException(str(exc))
    if isinstance(exc, FileNotFoundError):
        return click.ClickException(f"{store_path}: no such store ({exc})")
    return click.ClickException(f"{store_path}: cannot read the store: {type(exc).__name__}: {exc}")


def _open_store(store_path: str) -> Store:
    """The store at ``store_path``; its errors as one line, and the warning that it is
    not finalized as a ``warning:`` line on stderr."""
    from rasterkit.store import UnfinalizedStoreWarning, open_store

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UnfinalizedStoreWarning)
        try:
            store = open_store(store_path)
        except (RasterkitError, OSError) as exc:
            raise _store_error(store_path, exc) from None
    for w in caught:
        if issubclass(w.category, UnfinalizedStoreWarning):
            click.echo(f"warning: {w.message}", err=True)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return store


@click.command(context_settings=CONTEXT)
@click.argument("store_path")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def info(store_path: str, as_json: bool) -> None:
    """Describe the store STORE_PATH: samples per agent type, spec, sources, size."""
    store = _open_store(store_path)
    try:
        report = _info_report(store, store_path)
    except (RasterkitError, OSError) as exc:
        raise _store_error(store_path, exc) from None
    if as_json:
        click.echo(json.dumps(report, indent=2, default=str))
    else:
        _print_info(report)


def _info_report(store: Store, store_path: str) -> dict[str, Any]:
    """What ``info`` prints, as JSON-able data. It reads every part's small fields
    (with its commit marker: a lost or other part fails here), in a few batched
    requests on object stores, and no raster."""
    from rasterkit.scene import AGENT_TYPE_NAMES

    attrs = store.attrs
    n = len(store)
    types = Counter(store.sample_fields["agent_type"].tolist()) if n else Counter()
    direct = store.compressed_rasters() is not None
    recorded = store.recorded_size()
    size, files = recorded if recorded else (store.nbytes_on_disk(), store.n_files())
    repairs: Counter = Counter()
    for source in attrs.get("sources", []):
        for fix in source.get("repairs", []):
            repairs[fix["kind"]] += int(fix["states"])
    return {
        "store": store_path,
        "samples": n,
        "scenes": store.n_scenes,
        "agent_types": {AGENT_TYPE_NAMES.get(k, str(k)): v for k, v in sorted(types.items())},
        "raster_shape": list(store.raster_shape),
        "preset": attrs.get("raster", {}).get("preset"),
        "channel_names": store.channel_names,
        "layers": attrs.get("raster", {}).get("layers"),
        "options": attrs.get("options"),
        "sources": attrs.get("sources", []),
        "repairs": dict(sorted(repairs.items())),
        "bytes_on_disk": size,
        "files": files,
        "size_recorded": recorded is not None,
        "format_version": attrs.get("format_version"),
        "rasterkit_version": attrs.get("rasterkit_version"),
        "finalized": attrs.get("finalized"),
        "direct_raster_reads": direct,
    }


def _print_info(report: dict[str, Any]) -> None:
    """``info``'s text output."""
    n = report["samples"]
    click.echo(
        f"store       {report['store']}  (format {report['format_version']}, "
        f"rasterkit {report['rasterkit_version']})"
    )
    state = "finalized " + str(report["finalized"]) if report["finalized"] else "NOT finalized"
    click.echo(f"state       {state}")
    click.echo(f"samples     {n} from {report['scenes']} scenes")
    click.echo("by type     " + ", ".join(f"{k}: {v}" for k, v in report["agent_types"].items()))
    c, h, w = report["raster_shape"]
    click.echo(f"raster      {c} x {h} x {w} uint8, preset {report['preset']}")
    for layer in report["layers"] or []:
        params = ", ".join(f"{k}={v}" for k, v in layer.get("params", {}).items())
        name = layer.get("name", layer.get("layer"))
        click.echo(f"  layer     {name} ({len(layer.get('channels', []))} ch): {params}")
    opts = report["options"] or {}
    click.echo(f"selection   {opts.get('selection')}, limit {opts.get('limit')}")
    if report["repairs"]:
        fixed = ", ".join(f"{n} {kind}" for kind, n in report["repairs"].items())
        click.echo(f"repaired    {fixed} (known defects of the data; each in its source below)")
    size, files = report["bytes_on_disk"], report["files"]
    per = size / n if n else 0
    how = "parts, as recorded at commit" if report["size_recorded"] else "listed"
    click.echo(
        f"on disk     {size / 1e6:.2f} MB in {files} files ({per / 1e3:.1f} KB/sample; {how})"
    )
    click.echo(f"sources     {len(report['sources'])}")
    for s in report["sources"][:20]:
        click.echo(
            f"  {s.get('part')}  {s.get('path')}: {s.get('records')} records, "
            f"{s.get('samples')} samples"
        )
    if len(report["sources"]) > 20:
        click.echo(f"  ... and {len(report['sources']) - 20} more")


# ignore_unknown_options: a negative INDEX (-1, the last sample) is an argument, not a flag.
@click.command(context_settings={**CONTEXT, "ignore_unknown_options": True})
@click.argument("store_path")
@click.argument("index", type=int)
@click.option(
    "-o",
    "--out",
    type=click.Path(dir_okay=False),
    required=True,
    help="Image file: PNG (another extension OpenCV writes, e.g. .jpg, picks that format).",
)
def show(store_path: str, index: int, out: str) -> None:
    """Draw sample INDEX of STORE_PATH (negative counts from the end): a colour composite
    with the future and every channel."""
    from rasterkit.viz import sample_figure, save_png

    store = _open_store(store_path)
    try:
        sample = store[index]
    except IndexError:
        msg = f"index {index} out of range (store has {len(store)} samples)"
        raise click.ClickException(msg) from None
    except (RasterkitError, OSError) as exc:
        raise _store_error(store_path, exc) from None
    figure = sample_figure(sample, store.channel_names, store.raster_spec)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    save_png(out, figure)
    click.echo(f"wrote {out}")


class _BytesProgress:
    """A tqdm bar of bytes on a terminal (shown once a check takes over a second),
    nothing otherwise or when ``quiet``."""

    def __init__(self, quiet: bool) -> None:
        self.enabled = sys.stderr.isatty() and not quiet
        self.bar: Any = None
        self.done = 0

    def update(self, done: int, total: int) -> None:
        """``done`` of ``total`` bytes checked."""
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total, unit="B", unit_scale=True, delay=1.0, file=sys.stderr, desc="verify"
            )
        self.bar.update(done - self.done)
        self.done = done

    def close(self) -> None:
        """Close the bar, if one was shown."""
        if self.bar is not None:
            self.bar.close()


@click.command(context_settings=CONTEXT)
@click.argument("store_path")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@click.pass_context
def verify(ctx: click.Context, store_path: str, as_json: bool, quiet: bool) -> None:
    """Check every file of the store STORE_PATH: present, of the recorded size and crc32c.

    Prints a line per problem, then a summary; exits 1 if the store is damaged.
    """
    from rasterkit.store import verify_store

    progress = _BytesProgress(quiet or as_json)
    try:
        report = verify_store(store_path, progress=progress.update)
    except (RasterkitError, OSError) as exc:
        raise _store_error(store_path, exc) from None
    finally:
        progress.close()
    if as_json:
        click.echo(json.dumps(report.to_dict(), indent=2))
    else:
        for line in report.lines():
            click.echo(line)
    ctx.exit(0 if report.ok else 1)


@click.command(context_settings=CONTEXT)
@click.argument("store_path")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
def upgrade(store_path: str, quiet: bool) -> None:
    """Bring the store STORE_PATH of format 1 up to the current format, in place.

    Rewrites each part's small fields as the two record arrays of format 2 and keeps
    the rasters and the ground truth as they are (a fraction of a conversion's time).
    A killed upgrade is continued by running it again; a current store is left as it
    is. Holds the store's lock, like a conversion.
    """
    from tqdm import tqdm

    from rasterkit.store import FORMAT_VERSION
    from rasterkit.store.upgrade import upgrade_store

    bar = None if quiet else tqdm(unit="part", delay=1.0, file=sys.stderr, desc="upgrade")

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        result = upgrade_store(store_path, progress=progress)
    except (RasterkitError, OSError) as exc:
        raise _store_error(store_path, exc) from None
    finally:
        if bar is not None:
            bar.close()
    if result["upgraded"] or result["skipped"]:
        click.echo(
            f"{store_path}: upgraded to format {FORMAT_VERSION}: {result['upgraded']} of "
            f"{result['parts']} parts rewritten ({result['skipped']} done before)"
        )
    else:
        click.echo(f"{store_path}: already format {FORMAT_VERSION} ({result['parts']} parts)")
