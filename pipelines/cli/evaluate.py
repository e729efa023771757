"""``datakit evaluate RUN`` (open loop, ``docs/evaluation.md`` § Open loop) and ``datakit ablate RUN`` (Table V)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from datakit.cli.common import run_command
from datakit.cli.configfile import build_config, config_option
from datakit.cli.options import JsonOpt, ProgressOpt, workers_option
from datakit.cli.progress import ProgressBar
from pipelines.cli.options import Device, DeviceOpt, Which, WhichOpt

__all__ = ["app"]

app = typer.Typer(add_completion=False)


class Inputs(str, Enum):
    images = "images"
    caches = "caches"


RunArg = Annotated[Path, typer.Argument(help="A train-apn run directory.")]
DatasetOpt = Annotated[Path | None, typer.Option("--dataset", help="Processed dataset (default: the run's "
                                                                   "training dataset).")]
BatchOpt = Annotated[int, typer.Option("--batch-size", "-b", help="Windows per forward pass.")]
LoaderWorkers = workers_option("Loader worker processes (0: in process).")
EvaluateConfigFile = config_option()
AblateConfigFile = config_option()


@app.command("evaluate")
def evaluate(
    ctx: typer.Context,
    run: RunArg,
    dataset: DatasetOpt = None,
    split: Annotated[str, typer.Option("--split", help="Split to evaluate.")] = "val",
    which: WhichOpt = Which.best,
    inputs: Annotated[Inputs, typer.Option("--inputs", help="images: every network runs on the frames (as in "
                                                            "closed loop); caches: the frozen networks' cached "
                                                            "vectors (as in training).")] = Inputs.images,
    batch_size: BatchOpt = 64,
    workers: LoaderWorkers = 1,
    threads: Annotated[int, typer.Option("--threads", help="torch intra-op threads (0: default).")] = 0,
    device: DeviceOpt = Device.auto,
    as_json: JsonOpt = False,
    progress: ProgressOpt = True,
    config: EvaluateConfigFile = None,
) -> None:
    """Waypoint L1 / endpoint error at 5 m and 10 m and speed MAE per command branch; writes RUN/eval-SPLIT.json."""

    def make() -> Any:
        from pipelines.evaluate.openloop import EvaluateConfig

        return EvaluateConfig(run=str(run), dataset=str(dataset) if dataset else "", split=split, which=which.value,
                              inputs=inputs.value, batch_size=batch_size, workers=workers, threads=threads,
                              device=device.value)

    from pipelines.common.waypoint_metrics import format_openloop
    from pipelines.evaluate.openloop import evaluate as run_evaluate

    cfg = run_command(build_config, ctx, make)
    with ProgressBar("evaluate", "windows", enabled=progress) as bar:
        summary = run_command(run_evaluate, cfg, progress=lambda done, total: bar.update(done, total))
    doc = summary.doc
    if as_json:
        typer.echo(json.dumps(doc, indent=1))
        return
    typer.echo(format_openloop(doc["metrics"], f"{doc['run']} ({doc['combo']}, {doc['merge']}), checkpoint "
                                               f"{doc['checkpoint']['which']} step {doc['checkpoint']['step']}, "
                                               f"split {doc['split']}, from {doc['inputs']}"))
    typer.echo(summary.line())


@app.command("ablate")
def ablate(
    ctx: typer.Context,
    run: Annotated[Path, typer.Argument(help="A train-apn run directory (two or more embeddings).")],
    dataset: DatasetOpt = None,
    split: Annotated[str, typer.Option("--split", help="Split whose frames are the path points.")] = "val",
    which: WhichOpt = Which.best,
    inputs: Annotated[Inputs, typer.Option("--inputs", help="images: embeddings computed online; caches: the "
                                                            "frozen networks' cached vectors.")] = Inputs.images,
    max_windows: Annotated[int, typer.Option("--max-windows", help="Stop after this many windows (0: all).")] = 0,
    batch_size: BatchOpt = 64,
    workers: LoaderWorkers = 1,
    device: DeviceOpt = Device.auto,
    as_json: JsonOpt = False,
    progress: ProgressOpt = True,
    config: AblateConfigFile = None,
) -> None:
    """Feature ablation over the merge inputs (Table V): |Δx|+|Δy| of w5/w10 per embedding and path type."""

    def make() -> Any:
        from pipelines.evaluate.ablation import AblateConfig

        return AblateConfig(run=str(run), dataset=str(dataset) if dataset else "", split=split, which=which.value,
                            inputs=inputs.value, max_windows=max_windows, batch_size=batch_size, workers=workers,
                            device=device.value)

    from pipelines.evaluate.ablation import run as run_ablate

    cfg = run_command(build_config, ctx, make)
    with ProgressBar("ablate", "windows", enabled=progress) as bar:
        summary = run_command(run_ablate, cfg, progress=lambda done, total: bar.update(done, total))
    if as_json:
        typer.echo(json.dumps(summary.doc, indent=1))
        return
    typer.echo(run_command(summary.table.to_text))
    typer.echo(summary.line())
