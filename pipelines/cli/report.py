"""``datakit report DIR --out report.html``: one self-contained HTML page of a dataset, run, evaluation or study."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from datakit.cli.common import run_command
from datakit.cli.options import ProgressOpt, input_dir, out_option
from datakit.cli.progress import ProgressBar

__all__ = ["app"]

app = typer.Typer(add_completion=False)

ReportDir = input_dir("A dataset, run, evaluation or study folder.",
                      "give a dataset, run, evaluation or study folder")
ReportOut = out_option("HTML file to write.")


@app.command("report")
def report(
    directory: ReportDir,
    out: ReportOut = Path("report.html"),
    sample_frames: Annotated[int, typer.Option(help="Frames per dataset rendered as `datakit show` does.")] = 4,
    n_boot: Annotated[int, typer.Option(help="Bootstrap resamples of the closed-loop intervals.")] = 2000,
    seed: Annotated[int, typer.Option(help="Bootstrap seed.")] = 0,
    progress: ProgressOpt = True,
) -> None:
    """Write one static HTML file, everything inlined, viewable offline (docs/report.md)."""
    from pipelines.report import ReportConfig, run

    cfg = run_command(lambda: ReportConfig(root=directory, out=out, sample_frames=sample_frames, n_boot=n_boot,
                                           seed=seed))
    with ProgressBar("report", "sections", enabled=progress, rate=False) as bar:
        summary = run_command(run, cfg, progress=lambda done, total: bar.update(done, total))
    typer.echo(summary.line())
