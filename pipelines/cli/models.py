"""``datakit models``: inspect the networks of the ensemble (parameter counts, input and output shapes)."""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from datakit.cli.common import run_command
from datakit.cli.options import JsonOpt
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
    """Per network, merge method and ensemble combination: parameters (trainable, frozen), input and output shapes."""
    from rich.console import Console
    from rich.table import Table

    rows = run_command(_models_summary_rows, size)
    if as_json:
        typer.echo(json.dumps([{k: v for k, v in r.items() if k != "config"} for r in rows], indent=1))
        return
    console = Console()
    for kind, title in (("network", "networks"), ("merge", "merge methods (all four embeddings)"),
                        ("ensemble", "ensemble combinations (conv merge)")):
        table = Table(title=f"{title} at {size}×{size} px", title_justify="left")
        for column in ("name", "params", "trainable", "frozen", "inputs", "outputs"):
            table.add_column(column, justify="right" if column in ("params", "trainable", "frozen") else "left",
                             overflow="fold")
        for r in (r for r in rows if r["kind"] == kind):
            table.add_row(r["name"], f"{r['params']:,}", f"{r['trainable']:,}", f"{r['frozen']:,}",
                          _shapes(r["inputs"]), _shapes(r["outputs"]))
        console.print(table)
    ens = next(r for r in rows if r["name"] == "ensemble")
    counts = {k: sum(1 for r in rows if r["kind"] == k) for k in ("network", "merge", "ensemble")}
    typer.echo(f"{counts['network']} networks, {counts['merge']} merge methods, {counts['ensemble']} combinations; "
               f"full ensemble {ens['params']:,} parameters, {ens['trainable']:,} trainable, "
               f"{ens['frozen']:,} frozen (MPN and DPN)")
