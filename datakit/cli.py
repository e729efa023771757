"""The ``datakit`` command line: one typer root, thin commands that build a config and call one function."""

from __future__ import annotations

import sys
import traceback
from typing import Any, Callable, TypeVar

import typer

from datakit.errors import DatakitError

__all__ = ["app", "run_command"]

app = typer.Typer(
    name="datakit",
    help="Verified, fast data pipeline for ensemble imitation-learning driving policies.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
models_app = typer.Typer(help="Inspect the networks of the ensemble.", no_args_is_help=True)
app.add_typer(models_app, name="models")

_STATE = {"verbose": False}
R = TypeVar("R")


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Show tracebacks on errors.")) -> None:
    _STATE["verbose"] = verbose


def run_command(fn: Callable[..., R], *args: Any, **kwargs: Any) -> R:
    """Call a library function; turn a user error into one line on stderr and exit code 1.

    ``--verbose`` adds the traceback. Programming errors (anything not a DatakitError) propagate.
    """
    try:
        return fn(*args, **kwargs)
    except DatakitError as e:
        if _STATE["verbose"]:
            traceback.print_exc()
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(code=1) from e


# ---- commands are registered below, one block per stage ------------------------------------

# [synth]
from enum import Enum as _SynthEnum  # noqa: E402  (kept inside the block: the root imports are shared)
from pathlib import Path as _SynthPath  # noqa: E402
from typing import Annotated as _SynthAnnotated  # noqa: E402


class _ImageFormat(str, _SynthEnum):
    jpg = "jpg"
    png = "png"


@app.command("synth")
def _synth(
    out: _SynthAnnotated[_SynthPath, typer.Option("--out", "-o", help="Folder to write episode folders into.")],
    episodes: _SynthAnnotated[int, typer.Option(help="Number of episodes.")] = 4,
    frames: _SynthAnnotated[int, typer.Option(help="Frames per episode.")] = 100,
    size: _SynthAnnotated[int, typer.Option(help="Camera image width = height, px.")] = 256,
    seed: _SynthAnnotated[int, typer.Option(help="Seed (≥ 0); same arguments give byte-identical files.")] = 0,
    fps: _SynthAnnotated[float, typer.Option(help="Frames per second of the log.")] = 10.0,
    towns: _SynthAnnotated[int, typer.Option(help="Distinct town layouts; episode e uses layout e % towns.")] = 2,
    jpeg_quality: _SynthAnnotated[int, typer.Option(help="JPEG quality 1..100 of the rgb cameras.")] = 90,
    image_format: _SynthAnnotated[_ImageFormat, typer.Option("--format", help="Encoding of the rgb cameras.")]
    = _ImageFormat.jpg,
    workers: _SynthAnnotated[int, typer.Option("--workers", "-j", help="Processes over episodes.")] = 1,
    steer_noise: _SynthAnnotated[float, typer.Option(
        help="Steering perturbations per second (recovery data; the logged control stays the autopilot's).")] = 0.0,
    overwrite: _SynthAnnotated[bool, typer.Option("--overwrite", help="Replace episodes already in --out.")] = False,
    progress: _SynthAnnotated[bool, typer.Option(help="Show a progress bar on stderr.")] = True,
) -> None:
    """Drive the autopilot through the synthetic town and write rollouts in the native layout."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from datakit.synth import SynthConfig, synthesize

    cfg = run_command(lambda: SynthConfig(
        out=out, episodes=episodes, frames=frames, size=size, seed=seed, fps=fps, towns=towns,
        jpeg_quality=jpeg_quality, image_format=image_format.value, workers=workers, steer_noise=steer_noise,
        overwrite=overwrite))
    bar = Progress(TextColumn("synth"), BarColumn(), MofNCompleteColumn(), TextColumn("frames"),
                   TextColumn("{task.fields[rate]:,.0f} frames/s"), TimeElapsedColumn(),
                   console=Console(stderr=True), disable=not progress)
    task = bar.add_task("synth", total=cfg.episodes * cfg.frames, rate=0.0)
    import time as _time

    start = _time.perf_counter()

    def tick(n: int) -> None:
        bar.advance(task, n)
        done = bar.tasks[task].completed
        bar.update(task, rate=done / max(_time.perf_counter() - start, 1e-9))

    with bar:
        summary = run_command(synthesize, cfg, progress=tick)
    typer.echo(summary.line())


# [ingest]
from enum import Enum as _IngestEnum  # noqa: E402  (kept inside the block: the root imports are shared)
from pathlib import Path as _IngestPath  # noqa: E402
from typing import Annotated as _IngestAnnotated  # noqa: E402


class _SplitField(str, _IngestEnum):
    town = "town"
    weather = "weather"


class _WaypointMode(str, _IngestEnum):
    distance = "distance"
    time = "time"


@app.command("ingest")
def _ingest(
    raw: _IngestAnnotated[_IngestPath, typer.Argument(help="Raw-log root: a folder of episode folders (or one).")],
    out: _IngestAnnotated[_IngestPath, typer.Option("--out", "-o", help="Dataset directory to write.")],
    fmt: _IngestAnnotated[str, typer.Option("--format", help="Raw layout: auto, native, collector or transfuser.")] = "auto",
    rotate_images: _IngestAnnotated[int | None, typer.Option(help="collector: deg CCW to undo a rolled camera.")] = None,
    jump_m: _IngestAnnotated[float | None, typer.Option(help="collector: location jump (m) starting an episode.")] = None,
    command_convention: _IngestAnnotated[str | None, typer.Option(help="collector: auto, roadoption, carla08.")] = None,
    xy_frame: _IngestAnnotated[str | None, typer.Option(help="transfuser: gps (x north, y east) or carla.")] = None,
    frame_dt: _IngestAnnotated[float | None, typer.Option(help="transfuser: s between saved frames.")] = None,
    workers: _IngestAnnotated[int, typer.Option("--workers", "-j", help="Processes over episodes.")] = 1,
    shard_samples: _IngestAnnotated[int, typer.Option(help="Samples per shard, at most.")] = 1000,
    shard_bytes: _IngestAnnotated[str, typer.Option(help="Bytes per shard, about (e.g. 512M, 1G).")] = "512M",
    val_fraction: _IngestAnnotated[float, typer.Option(help="Share of episodes held out as val, by seeded hash.")] = 0.1,
    split_seed: _IngestAnnotated[int, typer.Option(help="Seed of the fraction split.")] = 0,
    split_by: _IngestAnnotated[_SplitField | None, typer.Option(help="Hold out episodes by this episode.json field.")] = None,
    holdout: _IngestAnnotated[str, typer.Option(help="Comma-separated values of --split-by that go to val.")] = "",
    waypoints: _IngestAnnotated[_WaypointMode, typer.Option(help="Waypoint horizons: arc length (m) or time (s).")]
    = _WaypointMode.distance,
    strict: _IngestAnnotated[bool, typer.Option("--strict", help="Fail (exit 1) if anything is quarantined.")] = False,
    resume: _IngestAnnotated[bool, typer.Option("--resume", help="Continue an interrupted run in --out.")] = False,
    overwrite: _IngestAnnotated[bool, typer.Option("--overwrite", help="Replace a dataset already in --out.")] = False,
    progress: _IngestAnnotated[bool, typer.Option(help="Show a progress bar on stderr.")] = True,
) -> None:
    """Validate raw logs, quarantine bad frames, derive targets and write WebDataset shards + index."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from datakit.ingest import IngestConfig, ingest, parse_bytes
    from datakit.targets import TargetsConfig

    cfg = run_command(lambda: IngestConfig(
        raw=raw, out=out, format=fmt, workers=workers, shard_samples=shard_samples,
        shard_bytes=parse_bytes(shard_bytes), val_fraction=val_fraction, split_seed=split_seed,
        split_by=split_by.value if split_by else None, holdout=holdout, strict=strict, resume=resume,
        overwrite=overwrite, targets=TargetsConfig(mode=waypoints.value),
        reader_options=reader_options(rotate_images, jump_m, command_convention, xy_frame, frame_dt)))
    bar = Progress(TextColumn("ingest"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
                   TextColumn("{task.fields[frames]:,} frames"), TextColumn("{task.fields[rate]:,.0f} frames/s"),
                   TimeElapsedColumn(), console=Console(stderr=True), disable=not progress)
    task = bar.add_task("ingest", total=None, frames=0, rate=0.0)
    base: dict[str, float] = {}

    def tick(frames: int, done: int, total: int) -> None:
        import time

        now = time.perf_counter()
        if not base:   # the first call reports what a resumed run restored: rate counts this run only
            base.update(t=now, frames=frames)
        rate = (frames - base["frames"]) / max(now - base["t"], 1e-9)
        bar.update(task, completed=done, total=total, frames=frames, rate=rate)

    with bar:
        summary = run_command(ingest, cfg, progress=tick)
    for w in summary.warnings:
        typer.echo(f"warning: {w}", err=True)
    typer.echo(summary.line())


# [verify/stats/show]
from pathlib import Path as _Path  # noqa: E402  (kept inside the block: the root imports are shared)
from typing import Annotated as _Annotated  # noqa: E402

_DatasetArg = _Annotated[_Path, typer.Argument(exists=True, file_okay=False, help="Processed dataset directory.")]


@app.command("verify")
def _verify(
    dataset: _DatasetArg,
    workers: _Annotated[int, typer.Option("--workers", "-j", min=1, help="Processes checking shards.")] = 1,
    as_json: _Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
    progress: _Annotated[bool, typer.Option(help="Show a progress bar on stderr.")] = True,
) -> None:
    """Recompute sha256, sizes and counts against index.json and decode every sample; exit 1 naming each bad shard."""
    import json as _json

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from datakit.verify import verify_dataset

    bar = Progress(TextColumn("verify"), BarColumn(), MofNCompleteColumn(), TextColumn("shards"),
                   TextColumn("{task.fields[samples]:,} samples"), TimeElapsedColumn(),
                   console=Console(stderr=True), disable=not progress)
    task = bar.add_task("verify", total=None, samples=0)
    with bar:
        report = run_command(verify_dataset, dataset, workers=workers,
                             progress=lambda done, total, samples: bar.update(task, completed=done, total=total,
                                                                             samples=samples))
    if as_json:
        typer.echo(_json.dumps(report.to_dict(), indent=1))
    else:
        for w in report.warnings:
            typer.echo(f"warning: {w}", err=True)
        for p in report.problems:
            typer.echo(f"corrupt: {p}", err=True)
        typer.echo(report.summary(), err=not report.ok)
    if not report.ok:
        raise typer.Exit(code=1)


@app.command("stats")
def _stats(
    dataset: _DatasetArg,
    as_json: _Annotated[bool, typer.Option("--json", help="Print the counts as JSON instead of tables.")] = False,
) -> None:
    """Counts per split/town/weather/command and class balance (light, lead class) from frames.parquet."""
    import json as _json

    from datakit.stats import dataset_stats, print_stats

    stats = run_command(dataset_stats, dataset)
    if as_json:
        typer.echo(_json.dumps(stats, indent=1))
    else:
        print_stats(stats)


@app.command("show")
def _show(
    dataset: _DatasetArg,
    key: _Annotated[str, typer.Option("--key", "-k", help="Sample key {episode}_{frame:06d}.")],
    out: _Annotated[_Path, typer.Option("--out", "-o", help="Output image (.png).")] = _Path("frame.png"),
) -> None:
    """Render one frame: four cameras, segmentation overlay, projected waypoints, command/light/lead/speed."""
    from datakit.show import show_frame

    width, height = run_command(show_frame, dataset, key, out)
    typer.echo(f"wrote {out} ({width}x{height})")


# [inspect/export-zarr]
from pathlib import Path as _FmtPath  # noqa: E402  (kept inside the block: the root imports are shared)
from typing import Annotated as _FmtAnnotated  # noqa: E402
from typing import Any as _FmtAny  # noqa: E402


def reader_options(rotate_images: int | None = None, jump_m: float | None = None,
                   command_convention: str | None = None, xy_frame: str | None = None,
                   frame_dt: float | None = None) -> dict[str, dict[str, _FmtAny]]:
    """Raw-reader options by format from the CLI flags that were given (shared by inspect and ingest)."""
    collector = {k: v for k, v in (("rotate_images", rotate_images), ("jump_m", jump_m),
                                   ("command_convention", command_convention)) if v is not None}
    transfuser = {k: v for k, v in (("xy_frame", xy_frame), ("dt", frame_dt)) if v is not None}
    return {name: opts for name, opts in (("collector", collector), ("transfuser", transfuser)) if opts}


@app.command("inspect")
def _inspect(
    raw: _FmtAnnotated[_FmtPath, typer.Argument(exists=True, file_okay=False, help="Raw-log root to look at.")],
    fmt: _FmtAnnotated[str, typer.Option("--format", help="auto, native, collector or transfuser.")] = "auto",
    validate: _FmtAnnotated[int, typer.Option(help="Episodes run through the shared validator.")] = 3,
    max_problems: _FmtAnnotated[int, typer.Option(help="Problems listed (all are counted).")] = 10,
    max_episodes: _FmtAnnotated[int | None, typer.Option(help="Read at most this many episodes.")] = None,
    rotate_images: _FmtAnnotated[int | None, typer.Option(help="collector: deg CCW to undo a rolled camera (0/90/180/270).")] = None,
    jump_m: _FmtAnnotated[float | None, typer.Option(help="collector: location jump (m) that starts an episode (20).")] = None,
    command_convention: _FmtAnnotated[str | None, typer.Option(help="collector: auto, roadoption or carla08.")] = None,
    xy_frame: _FmtAnnotated[str | None, typer.Option(help="transfuser: gps (x north, y east) or carla.")] = None,
    frame_dt: _FmtAnnotated[float | None, typer.Option(help="transfuser: s between saved frames (0.5).")] = None,
    as_json: _FmtAnnotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Show the detected format and why, episodes, frames, sensors present/missing and first problems; writes nothing."""
    import json as _json

    from datakit.formats.detect import reader_config
    from datakit.inspect import InspectConfig, inspect_raw

    cfg = run_command(lambda: InspectConfig(format=fmt, validate=validate, max_problems=max_problems,
                                            max_episodes=max_episodes))
    options = reader_options(rotate_images, jump_m, command_convention, xy_frame, frame_dt)
    configs = run_command(lambda: {name: reader_config(name, opts) for name, opts in options.items()})
    report = run_command(inspect_raw, raw, cfg, configs)
    typer.echo(_json.dumps(report.to_dict(), indent=1) if as_json else report.to_text())


@app.command("export-zarr")
def _export_zarr(
    dataset: _FmtAnnotated[_FmtPath, typer.Argument(exists=True, file_okay=False, help="Processed dataset directory.")],
    out: _FmtAnnotated[_FmtPath, typer.Option("--out", "-o", help="Zarr store to create, e.g. dataset.zarr.")],
    chunk_frames: _FmtAnnotated[int, typer.Option(help="Frames per image chunk.")] = 8,
    zstd_level: _FmtAnnotated[int, typer.Option(help="zstd level, 1..22.")] = 3,
    splits: _FmtAnnotated[str, typer.Option("--splits", help="Comma-separated splits to export (default all).")] = "",
    overwrite: _FmtAnnotated[bool, typer.Option("--overwrite", help="Replace an existing store.")] = False,
) -> None:
    """Write a zarr v3 store (one group per episode, decoded images, numeric fields) for random access."""
    from datakit.zarrstore import ZarrExportConfig, export_zarr

    cfg = run_command(lambda: ZarrExportConfig(chunk_frames=chunk_frames, zstd_level=zstd_level, overwrite=overwrite,
                                               splits=tuple(x.strip() for x in splits.split(",") if x.strip())))
    typer.echo(run_command(export_zarr, dataset, out, cfg).line())


# [models]
from typing import Annotated as _ModelsAnnotated  # noqa: E402  (kept inside the block: the root imports are shared)


def _models_summary_rows(size: int) -> list[dict[str, Any]]:
    """models.summary(size), with an unusable size turned into a one-line ConfigError."""
    from datakit.errors import ConfigError
    from models.encoder import EncoderConfig
    from models.registry import summary

    try:
        EncoderConfig(image_size=size)
    except ValueError as e:
        raise ConfigError(f"--size {size}: {e}") from e
    return summary(size)


def _shapes(shapes: dict[str, list[int | str]]) -> str:
    return "\n".join(f"{name} ({'×'.join(map(str, shape)) or 'scalar'})" for name, shape in shapes.items())


@models_app.command("summary")
def _models_summary(
    size: _ModelsAnnotated[int, typer.Option("--size", min=1, help="Side of the square input images, px.")] = 256,
    as_json: _ModelsAnnotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Per network: parameter count, input shapes and output shapes (default configs, batch B)."""
    import json as _json

    from rich.console import Console
    from rich.table import Table

    rows = run_command(_models_summary_rows, size)
    if as_json:
        typer.echo(_json.dumps([{k: v for k, v in r.items() if k != "config"} for r in rows], indent=1))
        return
    table = Table(title=f"networks at {size}×{size} px")
    for column in ("network", "params", "trainable", "inputs", "outputs"):
        table.add_column(column, justify="right" if column in ("params", "trainable") else "left", overflow="fold")
    for r in rows:
        table.add_row(r["name"], f"{r['params']:,}", f"{r['trainable']:,}", _shapes(r["inputs"]), _shapes(r["outputs"]))
    Console().print(table)
    ens = next(r for r in rows if r["name"] == "ensemble")
    typer.echo(f"{len(rows)} networks; ensemble {ens['params']:,} parameters, {ens['trainable']:,} trainable "
               f"(MPN and DPN frozen)")


def main() -> None:  # pragma: no cover - console-script shim
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
