"""The ``datakit`` command: one typer root assembling every stage's commands.

The data commands live in :mod:`datakit.cli` (they need nothing above the data layer); the
commands that need the networks (``models``, training, caching, evaluation, the study) live
beside this module. Each sub-app is merged into the root without a prefix, except ``models``. Every
command takes ``-h``/``--help``; the root takes ``--version`` and ``--verbose``. Exit codes: 0 done, 1 bad
input or data, 2 usage, 70 a bug in datakit (``docs/cli.md`` § Exit codes).
"""

from __future__ import annotations

import sys

import typer

from datakit.cli import app as data_app, set_verbose
from datakit.cli.options import CONTEXT, EXIT_BUG
from pipelines.cli.cache import app as cache_app
from pipelines.cli.drive import app as drive_app
from pipelines.cli.evaluate import app as evaluate_app
from pipelines.cli.models import app as models_app
from pipelines.cli.report import app as report_app
from pipelines.cli.study import app as study_app
from pipelines.cli.synth import app as synth_app
from pipelines.cli.train import app as train_app

__all__ = ["app", "main"]

app = typer.Typer(
    name="datakit",
    help="Verified, fast data pipeline and ensemble imitation-learning policies for logged driving rollouts.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings=CONTEXT,
)
app.add_typer(synth_app)
app.add_typer(data_app)
app.add_typer(models_app, name="models")
app.add_typer(report_app)
app.add_typer(train_app)
app.add_typer(cache_app)
app.add_typer(evaluate_app)
app.add_typer(drive_app)
app.add_typer(study_app)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"datakit {version('datakit')}")
        except PackageNotFoundError:      # a source tree that was never installed
            typer.echo("datakit (not installed: run `make venv`)")
        raise typer.Exit()


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Show tracebacks on errors and the "
                                                                      "library's INFO log lines."),
          version: bool = typer.Option(False, "--version", is_eager=True, callback=_version,
                                       help="Print datakit's version and exit.")) -> None:
    set_verbose(verbose)


def main() -> None:  # pragma: no cover - console-script shim
    try:
        app()
    except Exception as e:    # outside a command's own boundary (run_command): still one line, exit 70
        typer.echo(f"error: unexpected {type(e).__name__}: {e} — this is a datakit bug; please report it", err=True)
        sys.exit(EXIT_BUG)
