"""`datakit inspect`: detected format and why, counts, sensors present/missing, first problems; writes nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from datakit.errors import ConfigError
from datakit.ingest.inspect import InspectConfig, inspect_raw
from pipelines.cli import app
from tests.datakit.factories import corrupt_frame, write_native_episode
from tests.datakit.formats.writers import (
    CollectorSample,
    collector_record,
    write_collector_series,
    write_transfuser_route,
)

runner = CliRunner()


def _tree(root: Path) -> list[tuple[str, int]]:
    return sorted((str(p.relative_to(root)), p.stat().st_mtime_ns) for p in root.rglob("*"))


def test_transfuser_report_lists_missing_and_problems(tmp_path: Path) -> None:
    write_transfuser_route(tmp_path / "r0", 4, broken_frames=(1,))
    write_transfuser_route(tmp_path / "r1", 3, cameras=("rgb_front",), seg_folder=None)
    before = _tree(tmp_path)
    rep = inspect_raw(tmp_path)
    assert _tree(tmp_path) == before                                     # writes nothing
    assert (rep.format, rep.episodes, rep.frames) == ("transfuser", 2, 7)
    assert rep.reason.startswith("auto-detected transfuser")
    assert rep.sensors_present == {"rgb_front": 2, "rgb_left": 1, "seg_front": 1}
    assert rep.missing["rgb_rear"] == 2 and rep.missing["seg_front"] == 1 and rep.missing["imu"] == 2
    assert rep.episodes_validated == 2 and rep.frames_ok == 6 and rep.frames_validated == 7
    assert rep.problems_total == 1 and rep.problems[0].startswith("r0/measurements/0001.json: not valid JSON")
    text = rep.to_text()
    assert "format transfuser" in text and "missing: " in text and "seg_front (1/2 ep)" in text
    assert "validated 2 episode(s): 6/7 frames valid" in text
    assert rep.not_read["unmapped_sensors"] == ["topdown"]
    assert "  not read (unmapped_sensors): topdown" in text.splitlines()


def test_native_validator_problems_and_limits(tmp_path: Path) -> None:
    for i in range(3):
        write_native_episode(tmp_path, f"ep{i}", frames=4, size=16, seed=i)
    expected = corrupt_frame(tmp_path / "ep0", 2, "garbage_jpg")
    rep = inspect_raw(tmp_path, InspectConfig(validate=1, max_problems=5, max_episodes=2))
    assert rep.format == "native" and rep.episodes == 3 and rep.episodes_read == 2 and rep.frames == 8
    assert rep.episodes_validated == 1 and any(expected in p for p in rep.problems)
    assert "(2 read)" in rep.to_text()


def test_collector_boundaries_counted(tmp_path: Path) -> None:
    samples = [CollectorSample(t, collector_record(t, (0 if t < 9 else 500) + 0.5 * t, 0.0, 0.0, 5.0))
               for t in range(0, 18, 3)]
    write_collector_series(tmp_path, "Town01_ClearNoon_normal", samples, per_shard=4)
    rep = inspect_raw(tmp_path, InspectConfig(validate=0))
    assert rep.format == "collector" and rep.episodes == 2 and rep.boundaries == {"series_start": 1, "location_jump": 1}
    assert rep.problems_total == 0  # no images → reader problems only; the validator was not run
    assert rep.missing["rgb_front"] == 2


def test_cli_text_json_and_errors(tmp_path: Path) -> None:
    write_transfuser_route(tmp_path / "r0", 2)
    res = runner.invoke(app, ["inspect", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "format transfuser" in res.output and "frames: 2" in res.output
    res = runner.invoke(app, ["inspect", str(tmp_path), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["frames"] == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    res = runner.invoke(app, ["inspect", str(empty)])
    assert res.exit_code == 1 and "no raw-log format recognised" in res.output
    res = runner.invoke(app, ["inspect", str(tmp_path), "--rotate-images", "45"])
    assert res.exit_code == 1 and "rotate_images must be 0, 90, 180 or 270" in res.output


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="--validate: expected an integer in 0..1000000, got -1"):
        InspectConfig(validate=-1)
