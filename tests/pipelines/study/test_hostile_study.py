"""Hostile input against ``datakit study`` (issue 20): damaged study.json, grid.json paths that lead out, damaged
results inputs, links at its outputs, one writer per study folder, a full disk."""

from __future__ import annotations

import errno
import json
import multiprocessing as mp
import os
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from typer.testing import CliRunner

from datakit.errors import DatakitError, OutputNotWritableError, RunFileError, RunLockedError
from datakit.outputs import output_lock
from pipelines.cli import app
from pipelines.study.results import write_results
from pipelines.study.runner import STAGES, StudyConfig, run
from tests.datakit.hostile import json_values

USER = b"the user's own bytes\n"


def _study_json(root: Path, **changes: Any) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    doc = {"format": "datakit-study", "version": 1, "config": StudyConfig(out=str(root), preset="micro").to_dict(),
           "stages": {s: {"status": "planned"} for s in STAGES}}
    doc.update(changes)
    (root / "study.json").write_text(json.dumps(doc))
    return root / "study.json"


def _grid(policies: Path, dirs: list[Any]) -> None:
    policies.mkdir(parents=True, exist_ok=True)
    runs = [{"name": f"brn-s{i}", "combo": "brn", "merge": None, "seed": i, "dir": d, "status": "done"}
            for i, d in enumerate(dirs)]
    (policies / "grid.json").write_text(json.dumps({"format": "datakit-grid", "version": 1, "config": {},
                                                    "caches": {}, "runs": runs}))


@pytest.mark.parametrize("text", ['{"format": "datakit-study", "config": {', '{"format": "datakit-study", '
                                  '"config": [], "stages": {}}', '{"format": "datakit-study", "config": {}, '
                                  '"stages": {"synth": {"status": NaN}}}', '{"format": "datakit-study", "a": '
                                  + "[" * 4000 + "]" * 4000 + "}", "fifo"])
def test_a_damaged_study_json_is_one_line_and_nothing_runs(tmp_path: Path, text: str) -> None:
    root = tmp_path / "study"
    path = _study_json(root)
    path.unlink()
    if text == "fifo":
        os.mkfifo(path)
    else:
        path.write_text(text)
    res = CliRunner().invoke(app, ["study", "--out", str(root), "--preset", "micro", "--no-progress"])
    assert res.exit_code == 1 and "datakit bug" not in res.output, res.output
    assert "study.json" in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert sorted(p.name for p in root.iterdir()) == ["study.json"]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=json_values)
def test_any_stage_state_is_resumed_or_refused_in_one_line(tmp_path_factory: pytest.TempPathFactory,
                                                            value: Any) -> None:
    root = tmp_path_factory.mktemp("s") / "study"
    _study_json(root, stages={**{s: {"status": "done"} for s in STAGES}, "report": value})
    try:
        run(StudyConfig(out=str(root), preset="micro"))
    except DatakitError as e:
        assert "\n" not in str(e)


@pytest.mark.parametrize("dir_", ["../../victim", "/tmp", "a/b", "..", 7])
def test_grid_run_dirs_are_folders_inside_the_grid(tmp_path: Path, dir_: Any) -> None:
    study = tmp_path / "study"
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "eval-val.json").write_text(json.dumps({"metrics": {"all": {"w5_l1": 0.0}}}))
    _grid(study / "runs" / "policies", ["brn-s0", dir_])
    with pytest.raises(RunFileError, match=r"grid\.json: runs\[1\]\.dir"):
        write_results(study, study / "runs" / "policies", None)
    assert not (study / "results.json").exists()


@pytest.mark.parametrize("file, text", [("eval-val.json", '{"metrics": {"all": ' + "[" * 5000),
                                        ("eval-val.json", '{"metrics": []}'), ("eval-val.json", "fifo"),
                                        ("ablation-val.json", '{"values": {}, "counts": NaN, "ranking": {}}')])
def test_damaged_results_inputs_are_one_line(tmp_path: Path, file: str, text: str) -> None:
    study = tmp_path / "study"
    policies = study / "runs" / "policies"
    _grid(policies, ["brn-s0"])
    (policies / "brn-s0").mkdir()
    if text == "fifo":
        os.mkfifo(policies / "brn-s0" / file)
    else:
        (policies / "brn-s0" / file).write_text(text)
    with pytest.raises(RunFileError) as e:
        write_results(study, policies, None)
    assert file in str(e.value) and "\n" not in str(e.value)


def test_results_replace_a_link_never_write_through_it(tmp_path: Path) -> None:
    study = tmp_path / "study"
    policies = study / "runs" / "policies"
    _grid(policies, ["brn-s0"])
    victim = tmp_path / "victim.md"
    victim.write_bytes(USER)
    (study / "results.md").symlink_to(victim)
    (study / "results.json").symlink_to(victim)
    write_results(study, policies, None)
    assert victim.read_bytes() == USER
    assert not (study / "results.md").is_symlink() and (study / "results.md").read_text().startswith("# Study")
    assert json.loads((study / "results.json").read_text())["format"] == "datakit-study-results"


def _hold(folder: str, ready: Any, release: Any) -> None:
    with output_lock(Path(folder), "study"):
        ready.set()
        release.wait(60)


def test_a_second_study_in_one_folder_is_refused(tmp_path: Path) -> None:
    root = tmp_path / "study"
    _study_json(root)
    before = (root / "study.json").read_bytes()
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(root), ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        with pytest.raises(RunLockedError, match="another datakit run holds its lock .*datakit study"):
            run(StudyConfig(out=str(root), preset="micro"))
    finally:
        release.set()
        holder.join(30)
    assert (root / "study.json").read_bytes() == before


def test_a_full_disk_in_a_study_says_what_ingest_says(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(self: Any) -> str:
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "study" / "raw"))

    monkeypatch.setattr("pipelines.study.runner._Study.synth", full)
    with pytest.raises(OutputNotWritableError, match=r"writing the study failed \(No space left on device: .*raw\); "
                                                     r"free space or fix the output, then rerun the same command: "
                                                     r"finished stages are kept"):
        run(StudyConfig(out=str(tmp_path / "study"), preset="micro"))
    doc = json.loads((tmp_path / "study" / "study.json").read_text())
    assert doc["stages"]["synth"]["status"] == "running"          # resumable: the rerun starts there
