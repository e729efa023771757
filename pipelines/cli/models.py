"""``datakit models``: inspect the networks of the ensemble (parameter counts, input and output shapes)."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from datakit.cli.common import JsonOpt, run_command
from datakit.errors import ConfigError

__all__ = ["app"]

app = typer.Typer(help="Inspect the networks of the ensemble.", no_args_is_help=True)


def _models_summary_rows(size: int) -> list[dict[str, Any]]:
    """models.summary(size), with an unusable size turned into a one-line ConfigError."""
    from models.encoder import EncoderConfig
    from models.registry import summary

    try:
        EncoderConfig(image_size=size)
    except ValueError as e:
        raise ConfigError(f"--size {size}: {e}") from e
    return summary(size)


def _shapes(shapes: dict[str, list[int | str]]) -> str:
    return "\n".join(f"{name} ({'×'.join(map(str, shape)) or 'scalar'})" for name, shape in shapes.items())


@app.command("summary")
def models_summary(
    size: Annotated[int, typer.Option("--size", min=1, help="Side of the square input images, px.")] = 256,
    as_json: JsonOpt = False,
) -> None:
    """Per network: parameter count, input shapes and output shapes (default configs, batch B)."""
    from rich.console import Console
    from rich.table import Table

    rows = run_command(_models_summary_rows, size)
    if as_json:
        typer.echo(json.dumps([{k: v for k, v in r.items() if k != "config"} for r in rows], indent=1))
        return
    table = Table(title=f"networks at {size}×{size} px")
    for column in ("network", "params", "trainable", "inputs", "outputs"):
        table.add_column(column, justify="right" if column in ("params", "trainable") else "left", overflow="fold")
    for r in rows:
        table.add_row(r["name"], f"{r['params']:,}", f"{r['trainable']:,}", _shapes(r["inputs"]), _shapes(r["outputs"]))
    Console().print(table)
    ens = next(r for r in rows if r["name"] == "ensemble")
    typer.echo(f"{len(rows)} networks; ensemble {ens['params']:,} parameters, {ens['trainable']:,} trainable "
               f"(MPN and DPN frozen)")
