"""``datakit study --out STUDY``: every stage of the paper in one resumable command (``docs/study.md``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from datakit.cli.common import ProgressOpt, run_command
from datakit.cli.progress import ProgressBar

__all__ = ["app"]

app = typer.Typer(add_completion=False)


@app.command("study")
def study(
    out: Annotated[Path, typer.Option("--out", "-o", help="The study folder (created; rerun to continue it).")],
    preset: Annotated[str, typer.Option("--preset", help="micro, tiny (the demo: ≤ 10 min on 2 cores), small "
                                                         "or paper (docs/study.md).")] = "tiny",
    seeds: Annotated[int | None, typer.Option("--seeds", help="Training seeds per cell (default: the "
                                                              "preset's).")] = None,
    dataset: Annotated[Path | None, typer.Option("--dataset", help="Start from this processed dataset instead of "
                                                                   "the synthetic town (closed loop is then "
                                                                   "skipped).")] = None,
    workers: Annotated[int, typer.Option("--workers", "-j", help="Processes for synth, ingest and driving; "
                                                                 "loader workers for training.")] = 2,
    device: Annotated[str, typer.Option("--device", help="Training device: auto, cpu or cuda.")] = "auto",
    threads: Annotated[int, typer.Option("--threads", help="torch intra-op threads per process.")] = 1,
    eval_seed: Annotated[int, typer.Option("--eval-seed", help="Seed of the closed-loop routes.")] = 0,
    progress: ProgressOpt = True,
) -> None:
    """synth → ingest → train-mpn → train-dpn → caches + train-apn grid → evaluate → drive → ablate → report."""

    def make() -> Any:
        from pipelines.study import StudyConfig

        return StudyConfig(out=str(out), preset=preset, seeds=seeds, dataset=str(dataset) if dataset else "",
                           workers=workers, device=device, threads=threads, eval_seed=eval_seed)

    from pipelines.study import STAGES, run

    cfg = run_command(make)
    with ProgressBar("study", "stages", enabled=progress, rate=False) as bar:
        bar.update(completed=0, total=len(STAGES))

        def report(stage: str, index: int, stages: int, **_: Any) -> None:
            bar.update(completed=index, total=stages)
            typer.echo(f"study: {stage} …", err=True)

        summary = run_command(run, cfg, progress=report)
        bar.update(completed=len(STAGES))
    for name, state in summary.stages.items():
        typer.echo(f"  {name:<10} {state['status']:<8} {state.get('note', '')}")
    typer.echo(summary.line())
