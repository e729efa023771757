"""``datakit evaluate RUN``: the open-loop metrics of a policy run on a split (``docs/evaluation.md`` § Open loop)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer

from datakit.cli.common import JsonOpt, run_command

__all__ = ["app"]

app = typer.Typer(add_completion=False)


class Inputs(str, Enum):
    images = "images"
    caches = "caches"


@app.command("evaluate")
def evaluate(
    run: Annotated[Path, typer.Argument(help="A train-apn run directory.")],
    dataset: Annotated[Path | None, typer.Option("--dataset", help="Processed dataset (default: the run's "
                                                                   "training dataset).")] = None,
    split: Annotated[str, typer.Option("--split", help="Split to evaluate.")] = "val",
    which: Annotated[str, typer.Option("--which", help="Checkpoint: best or latest.")] = "best",
    inputs: Annotated[Inputs, typer.Option("--inputs", help="images: every network runs on the frames (as in "
                                                            "closed loop); caches: the frozen networks' cached "
                                                            "vectors (as in training).")] = Inputs.images,
    batch_size: Annotated[int, typer.Option("--batch-size", "-b", help="Windows per forward pass.")] = 64,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Loader worker processes.")] = 1,
    threads: Annotated[int, typer.Option("--threads", help="torch intra-op threads (0: default).")] = 0,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    as_json: JsonOpt = False,
) -> None:
    """Waypoint L1 / endpoint error at 5 m and 10 m and speed MAE per command branch; writes RUN/eval-SPLIT.json."""

    def make() -> Any:
        from pipelines.evaluate.openloop import EvaluateConfig

        return EvaluateConfig(run=str(run), dataset=str(dataset) if dataset else "", split=split, which=which,
                              inputs=inputs.value, batch_size=batch_size, workers=workers, threads=threads,
                              device=device)

    from pipelines.common.waypoint_metrics import format_openloop
    from pipelines.evaluate.openloop import evaluate as run_evaluate

    cfg = run_command(make)
    doc = run_command(run_evaluate, cfg)
    if as_json:
        typer.echo(json.dumps(doc, indent=1))
        return
    typer.echo(format_openloop(doc["metrics"], f"{doc['run']} ({doc['combo']}, {doc['merge']}), checkpoint "
                                               f"{doc['checkpoint']['which']} step {doc['checkpoint']['step']}, "
                                               f"split {doc['split']}, from {doc['inputs']}"))
    m = doc["metrics"]["all"]
    w10 = "—" if m["w10_l1"] is None else f"{m['w10_l1']:.3f} m"
    typer.echo(f"evaluate: {m['n']:,} windows of {doc['split']}, w10 L1 {w10} in {doc['seconds']:.1f} s → "
               f"{Path(doc['run']) / ('eval-' + doc['split'] + '.json')}")


@app.command("ablate")
def ablate(
    run: Annotated[Path, typer.Argument(help="A train-apn run directory (two or more embeddings).")],
    dataset: Annotated[Path | None, typer.Option("--dataset", help="Processed dataset (default: the run's "
                                                                   "training dataset).")] = None,
    split: Annotated[str, typer.Option("--split", help="Split whose frames are the path points.")] = "val",
    which: Annotated[str, typer.Option("--which", help="Checkpoint: best or latest.")] = "best",
    inputs: Annotated[Inputs, typer.Option("--inputs", help="images: embeddings computed online; caches: the "
                                                            "frozen networks' cached vectors.")] = Inputs.images,
    max_windows: Annotated[int, typer.Option("--max-windows", help="Stop after this many windows (0: all).")] = 0,
    batch_size: Annotated[int, typer.Option("--batch-size", "-b", help="Windows per forward pass.")] = 64,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Loader worker processes.")] = 1,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    as_json: JsonOpt = False,
) -> None:
    """Feature ablation over the merge inputs (Table V): |Δx|+|Δy| of w5/w10 per embedding and path type."""

    def make() -> Any:
        from pipelines.evaluate.ablation import AblateConfig

        return AblateConfig(run=str(run), dataset=str(dataset) if dataset else "", split=split, which=which,
                            inputs=inputs.value, max_windows=max_windows, batch_size=batch_size, workers=workers,
                            device=device)

    from pipelines.evaluate.ablation import AblationTable, run as run_ablate

    cfg = run_command(make)
    doc = run_command(run_ablate, cfg)
    if as_json:
        typer.echo(json.dumps(doc, indent=1))
        return
    table = AblationTable(tuple(doc["embeddings"]), doc["values"], doc["counts"], doc["ranking"])
    typer.echo(run_command(table.to_text))
    typer.echo(f"ablate: {doc['windows']:,} windows of {doc['split']} ({doc['combo']}, {doc['merge']}) in "
               f"{doc['seconds']:.1f} s → {Path(doc['run']) / ('ablation-' + doc['split'] + '.json')}")
