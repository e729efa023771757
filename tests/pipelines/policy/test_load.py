"""load_policy: what it reads from a train-apn run directory and its dataset, and what it refuses."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from datakit.errors import CheckpointError, ConfigError, InputNotFoundError
from pipelines.policy import load_policy
from tests.pipelines.policy.policies import make_policy_run


def test_reads_the_window_size_camera_and_targets(policy_run: Path, policy_sources: Any) -> None:
    """The train-apn run of MPN + DPN + BRN (tests/pipelines/conftest.py): MPN window of 2 frames 2 apart."""
    p = load_policy(policy_run)
    assert (p.name, p.size, p.history, p.frame_skip, p.combo) == ("run", 32, 2, 2, "mpn+dpn+brn")
    best = json.loads((policy_run / "best").read_text())
    assert p.speed_head and p.uses_ego and p.checkpoint == best["checkpoint"] and p.step == best["step"]
    assert p.preprocess.to_dict()["resize"] == [32, 32] and p.preprocess.color == "gray"
    assert p.dataset == str(policy_sources.dataset)
    index = json.loads((policy_sources.dataset / "index.json").read_text())
    synth = [e["cameras"]["rgb_front"] for e in index["episodes"].values() if e["source"].find("synth") >= 0]
    assert p.camera.to_dict() == synth[0]              # the most common camera of the training episodes
    train = [e for e in index["episodes"].values() if e["split"] == "train"]
    assert p.describe()["train_episodes"] == len(train) and p.describe()["camera_episodes"] <= len(train)
    assert p.dt == pytest.approx(0.1) and p.targets.position_scale_m == 100.0
    assert json.dumps(p.describe())                        # JSON-ready


def test_a_run_without_a_trained_apn_is_refused(policy_sources: Any, tiny_dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"a train-mpn run holding a trained mpn, not a policy: give a "
                                              r"train-apn run"):
        load_policy(policy_sources.mpn)
    empty = make_policy_run(tiny_dataset, tmp_path / "nockpt")
    (empty / "best").unlink()
    (empty / "latest").unlink()
    with pytest.raises(CheckpointError, match=r"best: missing — the run has no best checkpoint"):
        load_policy(empty)
    with pytest.raises(InputNotFoundError, match="no run directory there"):
        load_policy(tmp_path / "nothing")


def other_size(run: Path, out: Path, size: int = 64) -> Path:
    """A copy of ``run`` whose config.json says another --size than its checkpoint was trained at."""
    shutil.copytree(run, out)
    doc = json.loads((out / "config.json").read_text())
    doc["config"]["train"]["size"] = size
    (out / "config.json").write_text(json.dumps(doc))
    return out


def test_a_checkpoint_of_another_image_size_is_refused(policy_run: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"holds an ensemble for 32×32 px images, but the run trains at "
                                              r"--size 64"):
        load_policy(other_size(policy_run, tmp_path / "mixed"))


def test_the_dataset_must_be_the_one_trained_on(tiny_dataset: Path, tmp_path: Path) -> None:
    moved = tmp_path / "moved"
    shutil.copytree(tiny_dataset, moved)
    run = make_policy_run(moved, tmp_path / "run")
    shutil.rmtree(moved)
    with pytest.raises(InputNotFoundError, match=r"training dataset is not there .* pass --dataset"):
        load_policy(run)
    assert load_policy(run, dataset=str(tiny_dataset)).dataset == str(tiny_dataset)   # the same index.json
    other = tmp_path / "other"
    shutil.copytree(tiny_dataset, other)
    index = json.loads((other / "index.json").read_text())
    index["frames_seen"] += 1
    (other / "index.json").write_text(json.dumps(index))
    with pytest.raises(ConfigError, match="not the dataset the run was trained on"):
        load_policy(run, dataset=str(other))
    with pytest.raises(ConfigError, match="is a baseline's"):
        load_policy(run, dataset=str(tiny_dataset), name="autopilot")


def test_a_relative_dataset_path_is_found_beside_the_run(tiny_dataset: Path, tmp_path: Path) -> None:
    """``datakit train-apn dataset --out runs/x`` records ``dataset`` relative to where it ran."""
    shutil.copytree(tiny_dataset, tmp_path / "dataset")
    run = make_policy_run(tmp_path / "dataset", tmp_path / "runs" / "x")
    doc = json.loads((run / "config.json").read_text())
    doc["dataset"]["path"] = "dataset"
    (run / "config.json").write_text(json.dumps(doc))
    assert load_policy(run).dataset == str(tmp_path / "dataset")          # the one with the recorded sha256


def test_a_run_records_its_inputs_and_loads_without_its_dataset(policy_run: Path, policy_sources: Any,
                                                                tmp_path: Path) -> None:
    """train-apn writes the camera, frame period and targets into the run: a copy without the dataset drives."""
    there = load_policy(policy_run)
    copy = tmp_path / "elsewhere" / "run"
    shutil.copytree(policy_run, copy)
    doc = json.loads((copy / "config.json").read_text())
    doc["dataset"]["path"] = str(tmp_path / "gone")                    # the dataset is not where it was
    (copy / "config.json").write_text(json.dumps(doc))
    moved = load_policy(copy)
    assert (moved.camera, moved.dt, moved.targets) == (there.camera, there.dt, there.targets)
    assert moved.describe()["camera_episodes"] == there.describe()["camera_episodes"]
    recorded = doc["config"]["sources"]["inputs"]
    recorded["camera"] = {"width": 32}                                 # a damaged record: named, not a traceback
    (copy / "config.json").write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match=r"config\.json: config\.sources\.inputs: camera\.height is missing"):
        load_policy(copy)
