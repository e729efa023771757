"""The options every command spells one way: ``--out/-o``, ``--workers/-j``, ``--progress``, ``--json``,
``--overwrite``, the dataset argument, and the exit codes they end with.

A command takes these types rather than writing its own ``typer.Option``: the flag names, short names and
bounds are then the same everywhere, and only the help text says what the option means for that command
(``out_option("Dataset directory to write.")``). Choices (``--device``, ``--which``) are enums; the ones only
the network commands use live in :mod:`pipelines.cli.options`. How to add an option: ``docs/cli.md``
§ Adding an option.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from datakit.options import WORKERS

__all__ = ["EXIT_OK", "EXIT_INPUT", "EXIT_USAGE", "EXIT_BUG", "CONTEXT", "out_option", "workers_option", "input_dir",
           "DatasetArg", "ProgressOpt", "JsonOpt", "OverwriteOpt"]

# The exit codes of every command (docs/cli.md § Exit codes).
EXIT_OK = 0          # done
EXIT_INPUT = 1       # bad input or data (a missing or damaged input, a refused option value): one `error:` line
EXIT_USAGE = 2       # usage: an unknown option, a missing argument, a value of the wrong type (click's own)
EXIT_BUG = 70        # an internal error: a bug in datakit (sysexits' EX_SOFTWARE); one line asking to report it

#: Context settings of the root command (sub-commands inherit them): ``-h`` as well as ``--help``.
CONTEXT: dict[str, Any] = {"help_option_names": ["-h", "--help"]}


def out_option(help: str) -> Any:
    """``--out/-o PATH``: where a command writes (required; a command with a default output gives the default)."""
    return Annotated[Path, typer.Option("--out", "-o", help=help)]


def workers_option(help: str, low: int = 0) -> Any:
    """``--workers/-j N``: processes, ``low`` (0: in this process, or 1) to the shared upper bound."""
    return Annotated[int, typer.Option("--workers", "-j", min=low, max=WORKERS.high, help=help)]


def input_dir(help: str, fix: str) -> Any:
    """A folder argument that must exist; one that is not there is bad input (exit 1, one line saying ``fix``),
    not a usage error."""
    def check(path: Path | None) -> Path | None:
        if path is not None and not path.is_dir():
            what = "is not a folder" if path.exists() else "does not exist"
            typer.echo(f"error: {path}: {what}; {fix}", err=True)
            raise typer.Exit(code=EXIT_INPUT)
        return path

    return Annotated[Path, typer.Argument(help=help, callback=check)]


DatasetArg = input_dir("Processed dataset directory (datakit ingest --out).",
                       "give a processed dataset directory (datakit ingest --out)")
ProgressOpt = Annotated[bool, typer.Option("--progress/--no-progress", help="Show a progress bar on stderr.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of text.")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Replace what an earlier run of this command "
                                                                "wrote at the output.")]
