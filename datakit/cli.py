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

# [ingest]

# [verify/stats/show]

# [inspect/export-zarr]

# [models]


def main() -> None:  # pragma: no cover - console-script shim
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
