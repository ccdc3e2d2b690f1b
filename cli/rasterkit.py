"""The ``rasterkit`` command: convert WOMD shards, list layers, inspect, verify and show
stores."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import shlex
import shutil
import signal
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

#: Whether this module runs as the ``rasterkit`` program (not imported by other code).
_AS_PROGRAM = Path(sys.argv[0]).stem == "rasterkit"
#: Ctrl-C while the program starts (the imports below take seconds) must not print a
#: traceback: until a command decides, SIGINT is only noted here. ``convert`` then stops
#: at its first check; the other commands exit at once (:func:`_end_startup_sigint`).
_STARTUP_SIGINTS: list[int] = []


def _startup_sigint(signum: int, frame: Any) -> None:
    _STARTUP_SIGINTS.append(signum)


if _AS_PROGRAM:
    with contextlib.suppress(ValueError):  # not in the main thread
        signal.signal(signal.SIGINT, _startup_sigint)

import click  # noqa: E402

from rasterkit.errors import RasterkitError, StoreExistsError  # noqa: E402
from rasterkit.executors import StopRequest, single_thread_environment  # noqa: E402
from rasterkit_cli.common import CONTEXT, one_line_warnings  # noqa: E402

if TYPE_CHECKING:
    from rasterkit.convert import ConvertSummary, ShardResult
    from rasterkit.executors import Executor
    from rasterkit.presets import RasterSpec

# One process per core: numerical thread pools would only busy-wait. This runs before
# anything imports numpy.
single_thread_environment()

# The conversion options are declared once, in ConvertOptions and SpecOptions; `convert`'s
# click options are made from them (rasterkit_cli.options.config_options), so they are
# needed here.
from rasterkit.convert import ConvertOptions, ShardError  # noqa: E402
from rasterkit.presets import ParamSyntaxError, SpecOptions  # noqa: E402
from rasterkit_cli.options import config_options  # noqa: E402


@click.group(context_settings=CONTEXT)
@click.version_option(package_name="rasterkit")
def main() -> None:
    """Rasterize the Waymo Open Motion Dataset for MotionCNN into chunked zarr stores."""
    _end_startup_sigint()
    one_line_warnings()


def _end_startup_sigint() -> None:
    """Give Ctrl-C back its ``KeyboardInterrupt`` for every command but ``convert``
    (which stops cleanly on it); exit now if it came while the program started."""
    ctx = click.get_current_context()
    if ctx.invoked_subcommand == "convert" or signal.getsignal(signal.SIGINT) != _startup_sigint:
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if _STARTUP_SIGINTS:
        click.echo("interrupted", err=True)
        ctx.exit(130)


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

    def shard(self, result: ShardResult | None, summary: ConvertSummary) -> None:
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

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@main.command(context_settings=CONTEXT)
@click.argument("paths", nargs=-1, required=True, metavar="INPUTS... OUTPUT.zarr")
@click.option(
    "--example",
    is_flag=True,
    help="Convert a generated WOMD-schema example (2 synthetic shards); give just OUTPUT.zarr.",
)
@click.option(
    "--workers",
    "-j",
    type=click.IntRange(min=1),
    default=None,
    help="Local worker processes [CPUs] (1: convert in this process).",
)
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
@config_options(SpecOptions)
@config_options(ConvertOptions, exclude=("spec",))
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
    overwrite: bool,
    resume: bool,
    quiet: bool,
    **options: Any,
) -> None:
    """Convert WOMD shards INPUTS... into the store OUTPUT.zarr.

    INPUTS are shards of tf.Example or Scenario records (each shard's format is
    detected on its first record, or given by --input-format): files, globs,
    directories or fsspec URLs (gs://, s3://, ...). One input shard is one unit of
    work; each becomes visible in the store only once complete, so an interrupted
    run continues with --resume. Ctrl-C or SIGTERM stops the run cleanly (exit code
    130 or 143): running shards remove what they wrote, committed ones stay.
    """
    from rasterkit.convert import ConversionInterrupted, default_workers
    from rasterkit.convert import convert as run_convert
    from rasterkit.executors import stop_on_signals
    from rasterkit.womd import resolve_inputs

    if overwrite and resume:
        raise click.UsageError("--overwrite and --resume exclude each other")
    inputs, output = _inputs_and_output(paths, example, workers, scheduler, scheduler_file)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    stop = StopRequest()
    interrupted: int | None = None  # parts committed, once interrupted
    signum = signal.SIGINT  # the signal that interrupted
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(stop_on_signals(stop))  # Ctrl-C: stop cleanly
            for signum in _STARTUP_SIGINTS:  # Ctrl-C while the program started
                stop.set(signum)
            convert_options = ConvertOptions(spec=_spec(preset, layers, params), **options)
            executor = None
            if scheduler or scheduler_file:
                executor, output = _dask_executor(scheduler, scheduler_file, output, quiet)
                stack.enter_context(_quiet_dask_logs())
            if example:
                inputs = _write_example(quiet)
            n_shards = len(resolve_inputs(inputs))
            progress = stack.enter_context(_Progress(n_shards, quiet))
            summary = run_convert(
                inputs,
                output,
                convert_options,
                executor=executor,
                workers=workers if workers is not None else min(default_workers(), n_shards),
                overwrite=overwrite,
                resume=resume,
                on_progress=progress.event,
                on_shard=progress.shard,
                stop=stop,
                command=shlex.join(["rasterkit", *sys.argv[1:]]) if _AS_PROGRAM else None,
            )
        except ConversionInterrupted as exc:
            interrupted = exc.committed
            signum = exc.signum or signal.SIGINT
        except KeyboardInterrupt:  # before or after the conversion proper
            interrupted = _committed_parts(output)
        except StoreExistsError as exc:
            raise click.ClickException(
                f"{exc.url} already exists: add --overwrite to replace it or --resume to "
                "continue the conversion that wrote it"
            ) from None
        except ShardError as exc:
            if _AS_PROGRAM:
                click.echo(f"to continue: {_continue_command(exc.resume_options)}", err=True)
            raise click.ClickException(str(exc)) from None
        except (RasterkitError, ValueError) as exc:
            raise click.ClickException(str(exc)) from None
        except OSError as exc:  # e.g. the output is not writable, or its credentials fail
            raise click.ClickException(_os_error_message(exc, output)) from None
    if interrupted is not None:
        how = (
            "interrupted"
            if signum == signal.SIGINT
            else f"stopped by {signal.Signals(signum).name}"
        )
        click.echo(f"{how}; {interrupted} parts committed, resume with --resume", err=True)
        raise click.exceptions.Exit(128 + signum)
    if not quiet:
        _print_summary(summary)


def _continue_command(options: tuple[str, ...]) -> str:
    """This command line, as it continues a run: without ``--overwrite`` (which would
    throw the committed parts away) and with ``options`` added where missing."""
    args = [a for a in sys.argv[1:] if a != "--overwrite"]
    args += [o for o in options if o not in args]
    return shlex.join(["rasterkit", *args])


def _committed_parts(output: str) -> int:
    """How many parts of the store ``output`` are committed (0 if it cannot be read)."""
    from rasterkit.store.format import committed_parts
    from rasterkit.store.location import Location

    try:
        return len(committed_parts(Location(output)))
    except (OSError, RasterkitError, ValueError):
        return 0


#: What an OS error on the output means, in this command's words.
_OS_CAUSES = {
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "the file system is read-only",
    errno.ENOSPC: "no space left on the device",
    getattr(errno, "EDQUOT", errno.ENOSPC): "the disk quota is exceeded",
}


def _file_in_the_way(path: str) -> str | None:
    """The nearest existing ancestor-or-self of ``path`` that is not a directory."""
    p = Path(path).absolute()
    for candidate in (p, *p.parents):
        if candidate.exists() or candidate.is_symlink():
            return None if candidate.is_dir() else str(candidate)
    return None


def _about_output(path: str, output: str) -> bool:
    """Whether ``path`` is the output, in it, beside it (its lock) or above it."""
    if "://" in output and not output.startswith("file://"):
        return output.split("://", 1)[1].rstrip("/") in path
    out = str(Path(output.removeprefix("file://")).expanduser().absolute())
    p = str(Path(path).expanduser().absolute())
    return p.startswith(out) or out.startswith(p.rstrip(os.sep) + os.sep)


def _os_error_message(exc: OSError, output: str) -> str:
    """One line for an OS error of ``convert``: which path, and why, without errno."""
    path = os.fspath(exc.filename) if exc.filename else output
    if not _about_output(path, output):
        return f"{path}: {exc.strerror or f'{type(exc).__name__}: {exc}'}"
    blocking = _file_in_the_way(path) if "://" not in output else None
    if exc.errno in (errno.EEXIST, errno.ENOTDIR) and blocking is not None:
        return (
            f"cannot write {output}: {blocking} is a file, not a directory "
            "(move it away or choose another output)"
        )
    cause = _OS_CAUSES.get(exc.errno or -1) or exc.strerror or f"{type(exc).__name__}: {exc}"
    message = f"cannot write {output}: {cause} ({path})"
    if exc.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
        message += "; free some space, then rerun with --resume"
    return message


def _inputs_and_output(
    paths: tuple[str, ...],
    example: bool,
    workers: int | None,
    scheduler: str | None,
    scheduler_file: str | None,
) -> tuple[list[str], str]:
    """The inputs and the output of ``convert``'s arguments, after checking that the
    arguments and the options that pick where it runs fit together."""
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
    return inputs, output


def _spec(preset: str, layers: str | None, params: tuple[str, ...]) -> RasterSpec:
    """The raster spec of ``--preset``, ``--layers`` and ``--param`` (built and checked by
    :meth:`rasterkit.presets.SpecOptions.spec`, which the ``motioncnn`` commands share)."""
    try:
        return SpecOptions(preset, layers, list(params)).spec()
    except ParamSyntaxError as exc:
        raise click.BadParameter(str(exc), param_hint="--param") from None


def _dask_executor(
    scheduler: str | None, scheduler_file: str | None, output: str, quiet: bool
) -> tuple[Executor, str]:
    """The Dask executor of ``--scheduler``/``--scheduler-file``, and the output as every
    worker must see it: a relative local path made absolute (their working directory
    may differ), with a warning if workers on other machines must reach it."""
    from rasterkit.dask_executor import DaskExecutor

    executor = DaskExecutor(scheduler, scheduler_file=scheduler_file)
    local = output[len("file://") :] if output.startswith("file://") else output
    if "://" not in local and not Path(local).expanduser().is_absolute():
        output = str(Path(local).expanduser().absolute())
        if executor.remote and not quiet:
            click.echo(
                f"warning: workers write to {output}: it must be on a filesystem "
                "every worker mounts at this path (or give a gs:// / s3:// URL)",
                err=True,
            )
    return executor, output


@contextlib.contextmanager
def _quiet_dask_logs() -> Iterator[None]:
    """Keep the INFO lines of ``distributed`` (cluster start and stop, every connection)
    off the terminal while a conversion runs on Dask; its warnings and errors still show.

    Importing ``distributed`` sets its logger to INFO, and with the root handler this
    command installs those records would all be printed.
    """
    logger = logging.getLogger("distributed")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        logger.setLevel(level)


#: The built-in example: synthetic WOMD shards (``rasterkit convert --example``).
EXAMPLE_SHARDS, EXAMPLE_SCENARIOS_PER_SHARD = 2, 4


def _write_example(quiet: bool) -> list[str]:
    """The built-in example's synthetic shards, written once into a directory of the
    system's temporary directory named by this version (seeded: the same bytes every
    time), so that an example store can be resumed or repaired like any other; their
    paths."""
    from importlib.metadata import version

    from rasterkit.womd import write_example_dataset

    user = os.getuid() if hasattr(os, "getuid") else "user"
    home = Path(tempfile.gettempdir()) / f"rasterkit-example-{user}-{version('rasterkit')}"
    names = {f"training.tfrecord-{k:05d}-of-{EXAMPLE_SHARDS:05d}" for k in range(EXAMPLE_SHARDS)}
    if not home.is_dir() or {p.name for p in home.iterdir()} != names:
        tmp = tempfile.mkdtemp(prefix=f"{home.name}.", dir=home.parent)
        write_example_dataset(tmp, EXAMPLE_SHARDS, EXAMPLE_SCENARIOS_PER_SHARD, seed=0)
        shutil.rmtree(home, ignore_errors=True)  # e.g. thinned by a temp-file cleaner
        try:
            os.rename(tmp, home)  # complete, or not there: never half-written
        except OSError:  # another run put it there meanwhile
            shutil.rmtree(tmp, ignore_errors=True)
    inputs = sorted(str(home / name) for name in names)
    if not quiet:
        click.echo(f"example: {len(inputs)} synthetic WOMD shards in {home}", err=True)
    return inputs


def _print_summary(summary: ConvertSummary) -> None:
    """The end of a conversion on stderr: its summary lines, then the first warnings."""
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
        if not row["params"]:
            click.echo("    no parameters")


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
            click.echo(f"    {ls.layer}: {params}" if params else f"    {ls.layer}")


from rasterkit_cli.rasterkit_store import info, show, upgrade, verify  # noqa: E402

for _command in (info, show, verify, upgrade):
    main.add_command(_command)


if __name__ == "__main__":
    main()
