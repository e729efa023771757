"""The library logs every stage's warnings and summary line (datakit.logs); the command shows the warnings."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datakit.ingest import IngestConfig, ingest
from pipelines.cli import app
from tests.datakit.factories import write_native_episode


def test_ingest_logs_its_warning_and_summary(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    write_native_episode(tmp_path / "raw", "ep_0", frames=3, size=16)
    with caplog.at_level(logging.INFO, logger="datakit"):
        summary = ingest(IngestConfig(raw=tmp_path / "raw", out=tmp_path / "ds", split_by="town",
                                      holdout=("NoSuchTown",), fsync=False))
    records = [(r.name, r.levelname, r.getMessage()) for r in caplog.records]
    assert summary.warnings and ("datakit.ingest.run", "WARNING", summary.warnings[0]) in records
    assert ("datakit.ingest.run", "INFO", summary.line()) in records


def test_the_command_shows_the_warning_once(tmp_path: Path) -> None:
    write_native_episode(tmp_path / "raw", "ep_0", frames=3, size=16)
    result = CliRunner().invoke(app, ["ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "ds"), "--split-by",
                                      "town", "--holdout", "NoSuchTown", "--no-progress"])
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1 and "NoSuchTown" in warnings[0], result.stderr
    assert result.stdout.startswith("ingested ")
