"""The data commands on hostile input: one line naming the input, exit 1, never a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from tests.datakit.factories import write_native_episode, write_processed_dataset
from tests.datakit.formats.writers import write_transfuser_route


def _run(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app, list(args))
    return result.exit_code, result.output


def _one_error_line(output: str) -> str:
    lines = [x for x in output.splitlines() if x.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in output and "datakit bug" not in output, output
    return lines[0]


def test_two_routes_with_one_id(tmp_path: Path) -> None:
    for name in ("r 1", "r_1"):
        write_transfuser_route(tmp_path / "raw" / name, 2, cameras=("rgb_front",), extra_folders=())
    code, out = _run("ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "ds"), "--no-progress")
    assert code == 1
    assert "route folders 'r 1' and 'r_1' both map to episode id 'r_1'" in _one_error_line(out)


def test_inspect_of_deep_json_lists_the_problem(tmp_path: Path) -> None:
    write_native_episode(tmp_path / "raw", "ep_0", frames=2, size=16)
    (tmp_path / "raw" / "ep_0" / "measurements" / "000001.json").write_text("[" * 50_000 + "]" * 50_000)
    code, out = _run("inspect", str(tmp_path / "raw"))
    assert code == 0 and "ep_0/measurements/000001.json: nests deeper than max_json_depth (64 levels)" in out


@pytest.mark.parametrize("damage, command, message", [
    (lambda d: (d / "index.json").write_text(json.dumps({**json.loads((d / "index.json").read_text()),
                                                         "shards": "oops"})),
     "stats", "index.json: shards must be a list of shard entries, got a string 'oops'"),
    (lambda d: (d / "frames.parquet").write_bytes(b"PAR1xPAR1"),
     "stats", "frames.parquet: not a readable parquet file"),
    (lambda d: (d / "index.json").write_text((d / "index.json").read_text()
                                             .replace('"frames_seen": 12', '"frames_seen": NaN')),
     "verify", "index.json: frames_seen must be an integer >= 0, got a number nan"),
])
def test_damaged_datasets_are_one_line(tmp_path: Path, damage, command: str, message: str) -> None:
    ds = write_processed_dataset(tmp_path / "ds")
    damage(ds)
    code, out = _run(command, str(ds))
    assert code == 1 and message in _one_error_line(out)


def test_export_of_a_dataset_missing_a_shard_entry_is_refused(tmp_path: Path) -> None:
    ds = write_processed_dataset(tmp_path / "ds")
    index = json.loads((ds / "index.json").read_text())
    index["shards"].pop()
    (ds / "index.json").write_text(json.dumps(index))
    code, out = _run("export-zarr", str(ds), "--out", str(tmp_path / "x.zarr"))
    assert code == 1 and "disagree, so nothing was exported" in _one_error_line(out)
    assert not (tmp_path / "x.zarr").exists()


def test_a_second_run_of_one_output_names_the_first(tmp_path: Path) -> None:
    from datakit.outputs import output_lock

    write_native_episode(tmp_path / "raw", "ep_0", frames=2, size=16)
    (tmp_path / "ds").mkdir()
    with output_lock(tmp_path / "ds", "ingest"):
        code, out = _run("ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "ds"), "--resume", "--no-progress")
    assert code == 1 and "another datakit run holds its lock (pid" in _one_error_line(out)
