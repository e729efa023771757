"""The data commands of ``datakit``: ingest, verify, stats, show, inspect, export-zarr.

Each is thin: it parses its options, builds the stage's config, calls one library function inside
:func:`~datakit.cli.common.run_command` and prints a one-line summary; long work shows a
:class:`~datakit.cli.progress.ProgressBar`. Library modules are imported inside the commands so
``datakit --help`` stays fast. The full ``datakit`` command (these plus models, training,
caching, evaluation, study, and ``synth``, which can drive a trained policy) is assembled in
:mod:`pipelines.cli`.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from datakit.cli.common import (
    CameraOpt,
    CameraPresetOpt,
    ConventionOpt,
    FormatOpt,
    FrameDtOpt,
    JumpOpt,
    RotateOpt,
    XYFrameOpt,
    reader_options,
    run_command,
)
from datakit.cli.options import DatasetArg, JsonOpt, OverwriteOpt, ProgressOpt, input_dir, out_option, workers_option
from datakit.cli.progress import ProgressBar

__all__ = ["app"]

app = typer.Typer(add_completion=False)

EpisodeWorkers = workers_option("Processes over episodes.", low=1)
VerifyWorkers = workers_option("Processes checking shards.", low=1)
ShowOut = out_option("Output image (.png).")
ZarrOut = out_option("Zarr store to create, e.g. dataset.zarr.")
RawArg = input_dir("Raw-log root to look at.", "give a folder of raw logs (datakit synth --out, or CARLA logs)")


# ---- ingest --------------------------------------------------------------------------------


class SplitField(str, Enum):
    town = "town"
    weather = "weather"


class WaypointMode(str, Enum):
    route = "route"
    distance = "distance"
    time = "time"


# Options that shape the dataset: a part and the merge take them from the plan (--plan fixes them)
_SHAPING = ("fmt", "rotate_images", "jump_m", "command_convention", "xy_frame", "frame_dt", "camera_preset", "camera",
            "shard_samples", "shard_bytes", "val_fraction", "split_seed", "split_by", "holdout", "waypoints",
            "train_only")


class Engine(str, Enum):
    local = "local"
    ray = "ray"


@app.command("ingest")
def ingest(
    ctx: typer.Context,
    raw: Annotated[Path, typer.Argument(help="Raw-log root: a folder of episode folders (or one); with --merge, "
                                             "the dataset.")],
    out: Annotated[str | None, typer.Option("--out", "-o", help="Dataset directory to write (s3://…: written "
                                                                "here first, then published there).")] = None,
    fmt: FormatOpt = "auto",
    rotate_images: RotateOpt = None,
    jump_m: JumpOpt = None,
    command_convention: ConventionOpt = None,
    xy_frame: XYFrameOpt = None,
    frame_dt: FrameDtOpt = None,
    camera_preset: CameraPresetOpt = None,
    camera: CameraOpt = None,
    workers: EpisodeWorkers = 1,
    shard_samples: Annotated[int, typer.Option(help="Samples per shard, at most.")] = 1000,
    shard_bytes: Annotated[str, typer.Option(help="Bytes per shard, about (e.g. 512M, 1G).")] = "512M",
    val_fraction: Annotated[float, typer.Option(help="Share of episodes held out as val, by seeded hash.")] = 0.1,
    split_seed: Annotated[int, typer.Option(help="Seed of the fraction split.")] = 0,
    split_by: Annotated[SplitField | None, typer.Option(help="Hold out episodes by this episode.json field.")] = None,
    holdout: Annotated[str, typer.Option(help="Comma-separated values of --split-by that go to val.")] = "",
    train_only: Annotated[list[str] | None, typer.Option(
        help="Glob of episode ids that always go to train, outside the fraction split (repeatable).")] = None,
    waypoints: Annotated[WaypointMode, typer.Option(
        help="Waypoint targets: the route's lane centre (m, the default), the driven path by arc length (m) or "
             "time (s).")] = WaypointMode.route,
    strict: Annotated[bool, typer.Option("--strict", help="Fail (exit 1) if anything is quarantined.")] = False,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run in --out.")] = False,
    overwrite: OverwriteOpt = False,
    plan: Annotated[int, typer.Option(help="Only plan N parts (OUT/.parts/plan.json); then --part, --merge.",
                                      min=0)] = 0,
    part: Annotated[str | None, typer.Option(help="Run part i of the plan's N: i/N (e.g. "
                                                  "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT).")] = None,
    merge: Annotated[bool, typer.Option("--merge", help="Merge the plan's committed parts (RAW is the dataset).")]
    = False,
    append: Annotated[bool, typer.Option("--append", help="Add the episodes of RAW that the dataset in --out "
                                                          "lacks.")] = False,
    allow_mixed_platforms: Annotated[bool, typer.Option("--allow-mixed-platforms",
                                                        help="Merge parts made on different platforms.")] = False,
    engine: Annotated[Engine, typer.Option(help="local, or ray: plan, run the parts as Ray tasks, merge.")]
    = Engine.local,
    parts: Annotated[int, typer.Option(help="Parts of --engine ray (0: 4 per CPU of the cluster).", min=0)] = 0,
    progress: ProgressOpt = True,
) -> None:
    """Validate raw logs, quarantine bad frames, derive targets and write WebDataset shards + index."""
    from datakit.ingest import IngestConfig, ingest as run_ingest, parse_bytes
    from datakit.ingest.targets import TargetsConfig
    from datakit.store.publish import is_remote

    url = out if out is not None and is_remote(out) else None
    dataset = _staging(url) if url else Path(out) if out is not None else raw if merge else None
    if dataset is None:
        typer.echo("error: --out DATASET is required (the dataset directory to write)", err=True)
        raise typer.Exit(code=2)
    runtime = dict(workers=workers, strict=strict, resume=resume, overwrite=overwrite, merge=merge,
                   allow_mixed_platforms=allow_mixed_platforms)
    if part is not None or merge:
        cfg = run_command(_from_plan, ctx, dataset, None if merge else raw, part, runtime)
    else:
        cfg = run_command(lambda: IngestConfig(
            raw=raw, out=dataset, format=fmt, shard_samples=shard_samples, shard_bytes=parse_bytes(shard_bytes),
            val_fraction=val_fraction, split_seed=split_seed, split_by=split_by.value if split_by else None,
            holdout=holdout, train_only=tuple(train_only or ()), targets=TargetsConfig(mode=waypoints.value),
            plan=plan, append=append, engine=engine.value, parts=parts,
            reader_options=reader_options(rotate_images, jump_m, command_convention, xy_frame, frame_dt,
                                          camera_preset, camera), **runtime))
    with ProgressBar("ingest", "episodes", rate_of="frames", enabled=progress, frames=0) as bar:
        summary = run_command(run_ingest, cfg, progress=lambda frames, done, total: bar.update(done, total,
                                                                                           frames=frames))
    typer.echo(summary.line())               # its warnings were logged (datakit.logs): `warning: …` on stderr
    if url and (dataset / "index.json").exists():
        _publish_staged(dataset, url, progress)


def _staging(url: str) -> Path:
    """Where ``--out s3://…`` is written before it is published (one folder per URL, so --resume finds it)."""
    import hashlib

    return Path.home() / ".cache" / "datakit" / "stage" / hashlib.sha256(url.encode()).hexdigest()[:16]


def _publish_staged(dataset: Path, url: str, progress: bool) -> None:
    import shutil

    from datakit.store.publish import publish

    with ProgressBar("publish", "files", enabled=progress) as bar:
        summary = run_command(publish, dataset, url, progress=lambda done, total: bar.update(done, total))
    typer.echo(summary.line())
    shutil.rmtree(dataset)               # the staged copy: datakit's own folder under its cache


def _from_plan(ctx: typer.Context, dataset: Path, raw: Path | None, part: str | None,
               runtime: dict[str, object]) -> object:
    """The config of a part or the merge: the plan's options (an option that shapes the output, given here too,
    is refused: it would not be the plan's)."""
    from datakit.errors import ConfigError
    from datakit.ingest.config import parse_part
    from datakit.ingest.partition import config_from_plan
    from datakit.ingest.plan import load_plan

    given = [p.opts[0] for p in ctx.command.params if p.name in _SHAPING
             and getattr(ctx.get_parameter_source(p.name), "name", "") in ("COMMANDLINE", "ENVIRONMENT")]
    if given:
        raise ConfigError(f"{', '.join(given)}: a part and the merge take the plan's options "
                          f"({dataset}/.parts/plan.json); give them to --plan")
    doc = load_plan(dataset)
    extra = {"raw": raw} if raw is not None else {}
    return config_from_plan(doc, dataset, **runtime, **extra,
                            **({"part": parse_part(part)} if part is not None else {}))


# ---- verify / stats / show -----------------------------------------------------------------


@app.command("publish")
def publish(
    dataset: DatasetArg,
    url: Annotated[str, typer.Argument(help="Where to publish: s3://bucket/prefix (credentials and endpoint from "
                                            "AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL).")],
    progress: ProgressOpt = True,
) -> None:
    """Upload a finished dataset to object storage: shards, the small files, index.json last and create-only."""
    from datakit.store.publish import publish as run_publish

    with ProgressBar("publish", "files", enabled=progress) as bar:
        summary = run_command(run_publish, dataset, url, progress=lambda done, total: bar.update(done, total))
    typer.echo(summary.line())


@app.command("verify")
def verify(
    dataset: DatasetArg,
    workers: VerifyWorkers = 1,
    as_json: JsonOpt = False,
    progress: ProgressOpt = True,
) -> None:
    """Recompute sha256, sizes and counts against index.json and decode every sample; exit 1 naming each bad shard."""
    from datakit.store.verify import verify_dataset

    with ProgressBar("verify", "shards", rate_of="samples", enabled=progress, samples=0) as bar:
        report = run_command(verify_dataset, dataset, workers=workers,
                             progress=lambda done, total, samples: bar.update(done, total, samples=samples))
    if as_json:
        typer.echo(json.dumps(report.to_dict(), indent=1))
    else:                                      # its warnings were logged (datakit.logs): `warning: …` on stderr
        for p in report.problems:
            typer.echo(f"corrupt: {p}", err=True)
        typer.echo(report.summary(), err=not report.ok)
    if not report.ok:
        raise typer.Exit(code=1)


@app.command("stats")
def stats(dataset: DatasetArg, as_json: JsonOpt = False) -> None:
    """Counts per split/town/weather/command and class balance (light, lead class) from frames.parquet."""
    from datakit.store.stats import dataset_stats, print_stats

    result = run_command(dataset_stats, dataset)
    if as_json:
        typer.echo(json.dumps(result, indent=1))
    else:
        print_stats(result)


@app.command("show")
def show(
    dataset: DatasetArg,
    key: Annotated[str, typer.Option("--key", "-k", help="Sample key {episode}_{frame:06d}.")],
    out: ShowOut = Path("frame.png"),
    scale: Annotated[int, typer.Option("--scale", help="Draw every tile K times the camera's size (1-16), so "
                                                       "small frames are readable.")] = 1,
) -> None:
    """Render one frame: four cameras, segmentation overlay, projected waypoints, command/light/lead/speed.

    What ``datakit verify`` would say about the frame and its shard is printed first, one warning per line."""
    from datakit.store.show import check_sample, show_frame

    for problem in run_command(check_sample, dataset, key):
        typer.echo(f"warning: {problem} (what `datakit verify {dataset}` reports; the frame shown is damaged)",
                   err=True)
    width, height = run_command(show_frame, dataset, key, out, scale)
    typer.echo(f"wrote {out} ({width}x{height})")


# ---- inspect / export-zarr -----------------------------------------------------------------


@app.command("inspect")
def inspect(
    raw: RawArg,
    fmt: FormatOpt = "auto",
    validate: Annotated[int, typer.Option(help="Episodes run through the shared validator.")] = 3,
    max_problems: Annotated[int, typer.Option(help="Problems listed (all are counted).")] = 10,
    max_episodes: Annotated[int | None, typer.Option(help="Read at most this many episodes.")] = None,
    rotate_images: RotateOpt = None,
    jump_m: JumpOpt = None,
    command_convention: ConventionOpt = None,
    xy_frame: XYFrameOpt = None,
    frame_dt: FrameDtOpt = None,
    as_json: JsonOpt = False,
    progress: ProgressOpt = True,
) -> None:
    """Show the detected format and why, episodes, frames, sensors present/missing and first problems;
    writes nothing."""
    from datakit.formats.detect import reader_config
    from datakit.ingest.inspect import InspectConfig, inspect_raw

    cfg = run_command(lambda: InspectConfig(format=fmt, validate=validate, max_problems=max_problems,
                                            max_episodes=max_episodes))
    options = reader_options(rotate_images, jump_m, command_convention, xy_frame, frame_dt)
    configs = run_command(lambda: {name: reader_config(name, opts) for name, opts in options.items()})
    with ProgressBar("inspect", "episodes", enabled=progress) as bar:
        report = run_command(inspect_raw, raw, cfg, configs, progress=lambda done, total: bar.update(done, total))
    typer.echo(json.dumps(report.to_dict(), indent=1) if as_json else report.to_text())


@app.command("export-zarr")
def export_zarr(
    dataset: DatasetArg,
    out: ZarrOut,
    chunk_frames: Annotated[int, typer.Option(help="Frames per image chunk.")] = 8,
    zstd_level: Annotated[int, typer.Option(help="zstd level, 1..22.")] = 3,
    splits: Annotated[str, typer.Option("--splits", help="Comma-separated splits to export (default all).")] = "",
    overwrite: OverwriteOpt = False,
    progress: ProgressOpt = True,
) -> None:
    """Write a zarr v3 store (one group per episode, decoded images, numeric fields) for random access."""
    from datakit.store.zarrstore import ZarrExportConfig, export_zarr as run_export

    cfg = run_command(lambda: ZarrExportConfig(chunk_frames=chunk_frames, zstd_level=zstd_level, overwrite=overwrite,
                                               splits=tuple(x.strip() for x in splits.split(",") if x.strip())))
    with ProgressBar("export-zarr", "frames", enabled=progress) as bar:
        summary = run_command(run_export, dataset, out, cfg, progress=lambda done, total: bar.update(done, total))
    typer.echo(summary.line())
