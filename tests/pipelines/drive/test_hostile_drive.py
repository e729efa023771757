"""Hostile input against ``datakit drive`` (issue 20): links in OUT, driver names in drive.json, an OUT that
overlaps the run, one writer per folder, a full disk, damaged drive.json and route logs."""

from __future__ import annotations

import errno
import hashlib
import json
import multiprocessing as mp
import os
import shutil
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from datakit.errors import (
    ConfigError,
    DatakitError,
    OutputNotWritableError,
    RouteLogError,
    RunFileError,
    RunLockedError,
)
from datakit.outputs import output_lock
from pipelines.cli import app
from pipelines.drive.run import DriveConfig, run

USER = b"the user's own bytes\n"
# one short route per driver, a policy and one baseline: seconds
SMALL = dict(name="tiny", routes=1, route_length_m=100.0, vehicles=0, pedestrians=0, max_frames=8,
             target_speed=2.78)


def _snapshot(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


@pytest.fixture(scope="module")
def driven(policy_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One finished drive of the tiny policy and the baselines (copied by each test that changes it)."""
    out = tmp_path_factory.mktemp("drive") / "eval"
    run(DriveConfig(run=str(policy_run), out=str(out), **SMALL))
    return out


def _copy(driven: Path, tmp_path: Path) -> Path:
    out = tmp_path / "eval"
    shutil.copytree(driven, out, symlinks=True)
    return out


def _victim(tmp_path: Path) -> Path:
    victim = tmp_path / "victim"
    (victim / "r00_s0").mkdir(parents=True)          # looks like a drive's own route directory
    (victim / "r00_s0" / "route.json").write_bytes(USER)
    (victim / "thesis.tex").write_bytes(USER)
    return victim


@pytest.mark.parametrize("overwrite", [True, False])
@pytest.mark.parametrize("plant", ["autopilot", "tiny/r00_s0", "straight"])
def test_a_link_in_out_stops_the_drive_before_anything_is_written_or_deleted(policy_run: Path, driven: Path,
                                                                             tmp_path: Path, plant: str,
                                                                             overwrite: bool) -> None:
    out = _copy(driven, tmp_path)
    victim = _victim(tmp_path)
    shutil.rmtree(out / plant)
    (out / plant).symlink_to(victim if "/" not in plant else victim / "r00_s0")
    before, mine = _snapshot(victim), _snapshot(out)
    with pytest.raises(OutputNotWritableError, match="holding symbolic links"):
        run(DriveConfig(run=str(policy_run), out=str(out), overwrite=overwrite, **SMALL))
    assert _snapshot(victim) == before and _snapshot(out) == mine


@pytest.mark.parametrize("name", ["../victim", "/etc", "a/b", ".hidden"])
def test_driver_names_in_drive_json_are_folder_names_of_out(policy_run: Path, driven: Path, tmp_path: Path,
                                                            name: str) -> None:
    out = _copy(driven, tmp_path)
    victim = tmp_path / "victim"
    victim.mkdir()                                    # empty: the overwrite's rmdir of empty driver folders
    doc = json.loads((out / "drive.json").read_text())
    doc["drivers"][name] = doc["drivers"]["tiny"]
    (out / "drive.json").write_text(json.dumps(doc))
    with pytest.raises(RunFileError, match=r"drive\.json: drivers key .* must be a plain name"):
        run(DriveConfig(run=str(policy_run), out=str(out), overwrite=True, **SMALL))
    assert victim.is_dir()


@pytest.mark.parametrize("text", ['{"format": "datakit-drive", "drivers": ', '{"format": "datakit-drive", '
                                  '"scenarios": {}, "drivers": []}', '{"format": "datakit-drive", "scenarios": NaN, '
                                  '"drivers": {}}', '{"format": "datakit-drive", "x": ' + "[" * 4000 + "]" * 4000 + "}",
                                  "fifo"])
def test_a_damaged_drive_json_is_one_line(policy_run: Path, driven: Path, tmp_path: Path, text: str) -> None:
    out = _copy(driven, tmp_path)
    (out / "drive.json").unlink()
    if text == "fifo":
        os.mkfifo(out / "drive.json")
    else:
        (out / "drive.json").write_text(text)
    before = _snapshot(out)
    res = CliRunner().invoke(app, ["drive", str(policy_run), "--out", str(out), "--name", "tiny", "--routes", "1",
                                   "--route-length", "100", "--vehicles", "0", "--pedestrians", "0", "--max-frames",
                                   "8", "--target-speed", "2.78", "--no-progress"])
    assert res.exit_code == 1 and "datakit bug" not in res.output, res.output
    assert "drive.json" in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert _snapshot(out) == before


@pytest.mark.parametrize("where", ["run", "parent", "checkpoints"])
def test_out_never_overlaps_the_run(policy_run: Path, tmp_path: Path, where: str) -> None:
    copy = tmp_path / "runs" / "run"
    shutil.copytree(policy_run, copy)
    before = _snapshot(copy)
    out = {"run": copy, "parent": copy.parent, "checkpoints": copy / "checkpoints" / "drive"}[where]
    with pytest.raises(ConfigError, match="overlaps the run directory"):
        run(DriveConfig(run=str(copy), out=str(out), **SMALL))
    assert _snapshot(copy) == before


def _hold(folder: str, ready: Any, release: Any) -> None:
    with output_lock(Path(folder), "drive"):
        ready.set()
        release.wait(60)


def test_a_second_drive_into_out_is_refused(policy_run: Path, driven: Path, tmp_path: Path) -> None:
    out = _copy(driven, tmp_path)
    before = _snapshot(out)
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(out), ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        with pytest.raises(RunLockedError, match="another datakit run holds its lock .*datakit drive"):
            run(DriveConfig(run=str(policy_run), out=str(out), overwrite=True, **SMALL))
    finally:
        release.set()
        holder.join(30)
    assert _snapshot(out) == before


def test_a_full_disk_while_driving_says_what_ingest_says(policy_run: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    def full(*_a: Any, **_k: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", "route.json.1.partial")

    monkeypatch.setattr("pipelines.drive.rollout.write_route_record", full)
    with pytest.raises(OutputNotWritableError, match=r"writing the drive failed \(No space left on device: "
                                                     r"route\.json\.1\.partial\); free space or fix the output, then "
                                                     r"rerun the same command: finished routes are kept"):
        run(DriveConfig(run=str(policy_run), out=str(tmp_path / "eval"), baselines=False, **SMALL))


@pytest.mark.parametrize("file, text", [("route.json", "[" * 5000 + "]" * 5000), ("route.json", "fifo"),
                                        ("events.jsonl", '{"t": 1, "frame": 1, "x": 0, "y": 0, "kind": "off_road", '
                                                         '"actor_id": null, "actor_type": null, "v": ' + "[" * 3000),
                                        ("events.jsonl", "fifo"), ("plan.json", '{"policies": NaN}')])
def test_damaged_route_logs_are_one_line(policy_run: Path, driven: Path, tmp_path: Path, file: str,
                                         text: str) -> None:
    from pipelines.scoring import read_plan, read_route_logs

    out = _copy(driven, tmp_path)
    path = out / file if file == "plan.json" else out / "tiny" / "r00_s0" / file
    path.unlink()
    if text == "fifo":
        os.mkfifo(path)
    else:
        path.write_text(text)
    with pytest.raises(RouteLogError) as e:
        read_plan(out / "plan.json") if file == "plan.json" else read_route_logs(out)
    assert file in str(e.value) and "\n" not in str(e.value)
    if file != "plan.json":                            # a finished route counts as finished: the drive reads it
        with pytest.raises(DatakitError):
            run(DriveConfig(run=str(policy_run), out=str(out), **SMALL))
