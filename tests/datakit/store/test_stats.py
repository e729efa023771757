"""Tests of datakit/stats.py: counts and class balance from frames.parquet, tables and JSON via the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datakit.errors import InputNotFoundError
from datakit.store.stats import dataset_stats
from pipelines.cli import app
from tests.datakit.factories import write_processed_dataset


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return write_processed_dataset(tmp_path / "ds")


def test_counts_and_balance(dataset: Path) -> None:
    s = dataset_stats(dataset)
    assert (s["frames"], s["frames_seen"], s["frames_quarantined"], s["episodes"], s["shards"]) == (11, 12, 1, 3, 4)
    assert s["counts"]["split"] == {"train": 8, "val": 3}
    assert s["counts"]["town"] == {"Town01": 7, "Town02": 4}
    assert s["counts"]["weather"] == {"ClearNoon": 7, "WetSunset": 4}
    assert s["counts"]["command"] == {"4 LANEFOLLOW": 11}
    assert s["balance"]["branch"] == {"0 follow": 11}
    # ep0: red light, lead at 5 m; ep1: green, no lead vehicle; ep2: no light logged, lead at 35 m.
    assert s["balance"]["light"] == {"0 red/yellow": 4, "1 green/none": 4, "absent": 3}
    assert s["balance"]["lead_class"] == {"0 0-10 m": 4, "3 30-40 m": 3, "4 40-100 m/none": 4}
    assert s["splits"]["val"] == {"branch": {"0 follow": 3}, "light": {"absent": 3}, "lead_class": {"3 30-40 m": 3}}
    assert s["splits"]["train"]["light"] == {"0 red/yellow": 4, "1 green/none": 4}


def test_not_a_dataset(tmp_path: Path) -> None:
    with pytest.raises(InputNotFoundError, match="no index.json"):
        dataset_stats(tmp_path)


def test_cli_tables_and_json(dataset: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    tables = runner.invoke(app, ["stats", str(dataset)])
    assert tables.exit_code == 0, tables.output
    for text in ("frames per town", "Town02", "class balance: lead_class", "40-100 m/none", "36.4%"):
        assert text in tables.output
    as_json = runner.invoke(app, ["stats", str(dataset), "--json"])
    assert as_json.exit_code == 0
    assert json.loads(as_json.stdout) == json.loads(json.dumps(dataset_stats(dataset)))
    (dataset / "frames.parquet").unlink()
    missing = runner.invoke(app, ["stats", str(dataset)])
    assert missing.exit_code == 1 and missing.output.startswith("error:") and "frames.parquet" in missing.output
