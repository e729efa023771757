"""``datakit report DIR --out report.html``: one self-contained HTML page of a dataset, run, evaluation or study."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from datakit.cli.common import run_command

__all__ = ["app"]

app = typer.Typer(add_completion=False)


@app.command("report")
def report(
    directory: Annotated[Path, typer.Argument(exists=True, file_okay=False,
                                              help="A dataset, run, evaluation or study folder.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="HTML file to write (outside DIR).")] = Path("report.html"),
    sample_frames: Annotated[int, typer.Option(help="Frames per dataset rendered as `datakit show` does.")] = 4,
    n_boot: Annotated[int, typer.Option(help="Bootstrap resamples of the closed-loop intervals.")] = 2000,
    seed: Annotated[int, typer.Option(help="Bootstrap seed.")] = 0,
) -> None:
    """Write one static HTML file, everything inlined, viewable offline (docs/report.md)."""
    from pipelines.report import ReportConfig, run

    cfg = run_command(lambda: ReportConfig(root=directory, out=out, sample_frames=sample_frames, n_boot=n_boot,
                                           seed=seed))
    summary = run_command(run, cfg)
    typer.echo(summary.line())
