"""Tests of the `datakit models summary` command."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from models.registry import summary
from pipelines.cli import app

SIZE = 64


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    torch.manual_seed(0)
    return summary(SIZE)


def test_cli_summary_json(rows: list[dict]) -> None:
    result = CliRunner().invoke(app, ["models", "summary", "--size", str(SIZE), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{k: v for k, v in r.items() if k != "config"} for r in rows]


def test_cli_summary_table_lists_merges_and_combinations(rows: list[dict]) -> None:
    # a wide terminal, so rich folds no cell
    result = CliRunner().invoke(app, ["models", "summary", "--size", str(SIZE)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    out = result.stdout
    for title in ("networks at 64×64 px", "merge methods (all four embeddings)", "ensemble combinations (conv merge)"):
        assert title in out
    for r in rows:
        line = next(line for line in out.splitlines() if f" {r['name']} " in line)
        assert f"{r['params']:,}" in line and f"{r['trainable']:,}" in line and f"{r['frozen']:,}" in line
    for combo in ("ensemble:brn", "ensemble:mpn+brn", "ensemble:dpn+brn", "ensemble:mpn+dpn+brn"):
        assert combo in out
    ens = next(r for r in rows if r["name"] == "ensemble")
    assert out.strip().endswith(f"9 networks, 4 merge methods, 4 combinations; full ensemble {ens['params']:,} "
                                f"parameters, {ens['trainable']:,} trainable, {ens['frozen']:,} frozen (MPN and DPN)")


def test_cli_summary_bad_size_is_one_line() -> None:
    result = CliRunner().invoke(app, ["models", "summary", "--size", "100"])
    assert result.exit_code == 1
    assert result.stderr.strip() == (
        "error: --size 100: EncoderConfig.image_size: height 100 and width 100 px must both be divisible by "
        "2**4 = 16 (4 halving stages); resize the images")
    assert "Traceback" not in result.output
    result = CliRunner().invoke(app, ["models", "summary", "--size", "0"])
    assert result.exit_code == 2 and "--size" in result.output
