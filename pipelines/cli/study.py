"""``datakit study --out STUDY``: every stage of the paper in one resumable command (``docs/study.md``).

An option of the study is a field of :class:`~pipelines.study.StudyConfig` (bounded in its ``__post_init__``)
and a parameter here of the same name; ``--config FILE`` (e.g. a study's own ``study.json``) sets any of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from datakit.cli.common import run_command
from datakit.cli.configfile import build_config, config_option
from datakit.cli.options import ProgressOpt, out_option, workers_option
from datakit.cli.progress import ProgressBar
from pipelines.cli.options import Device, DeviceOpt

__all__ = ["app"]

app = typer.Typer(add_completion=False)


StudyOut = out_option("The study folder (created; rerun to continue it).")
StudyWorkers = workers_option("Processes for synth, ingest and driving; loader workers of every stage.", low=1)
StudyConfigFile = config_option()


@app.command("study")
def study(
    ctx: typer.Context,
    out: StudyOut,
    preset: Annotated[str, typer.Option("--preset", help="micro, tiny (the demo: ≤ 10 min on 2 cores), small or "
                                                         "paper (docs/study.md).")] = "tiny",
    seeds: Annotated[int | None, typer.Option("--seeds", help="Training seeds per cell (default: the "
                                                              "preset's).")] = None,
    brn_frames: Annotated[int | None, typer.Option("--brn-frames", help="Frames the BRN stacks, up to the MPN's "
                                                                         "window (default: the preset's; the "
                                                                         "paper: 3).")] = None,
    dataset: Annotated[Path | None, typer.Option("--dataset", help="Start from this processed dataset instead of "
                                                                   "the synthetic town (closed loop is then "
                                                                   "skipped).")] = None,
    workers: StudyWorkers = 2,
    device: DeviceOpt = Device.auto,
    threads: Annotated[int, typer.Option("--threads", help="torch intra-op threads per process.")] = 1,
    eval_seed: Annotated[int, typer.Option("--eval-seed", help="Seed of the closed-loop routes.")] = 0,
    progress: ProgressOpt = True,
    config: StudyConfigFile = None,
) -> None:
    """synth → ingest → train-mpn → train-dpn → caches + train-apn grid → evaluate → drive → ablate → report."""

    def make() -> Any:
        from pipelines.study import StudyConfig

        return StudyConfig(out=str(out), preset=preset, seeds=seeds, brn_frames=brn_frames,
                           dataset=str(dataset) if dataset else "", workers=workers, device=device.value,
                           threads=threads, eval_seed=eval_seed)

    from pipelines.study import STAGES, run

    cfg = run_command(build_config, ctx, make)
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
