"""Run directories: created apart from the dataset, replaced only when they are ours, resumed only unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from datakit.errors import ConfigError, InputNotFoundError, OutputNotWritableError
from pipelines.common.rundir import MetricsLog, RunDir, prepare_run_dir, read_metrics

CFG = {"train": {"lr": 1e-3, "epochs": 2, "channels": (2, 4)}, "history": 4}
MUTABLE = ("train.epochs",)


def _prepare(out: Path, dataset: Path, config=CFG, **kw):
    opts = dict(stage="train-mpn", config=config, dataset=str(dataset), resume=False, overwrite=False, world_size=1,
                mutable=MUTABLE)
    opts.update(kw)
    return prepare_run_dir(out, **opts)


def test_config_json_records_the_run(tmp_path: Path, tiny_dataset: Path) -> None:
    doc = _prepare(tmp_path / "run", tiny_dataset)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved == doc and saved["format"] == "datakit-run" and saved["stage"] == "train-mpn"
    assert saved["config"]["train"]["channels"] == [2, 4]
    assert len(saved["dataset"]["index_sha256"]) == 64 and saved["dataset"]["path"] == str(tiny_dataset)
    assert set(saved["package"]) == {"version", "git"} and saved["world_size"] == 1


def test_outputs_never_overlap_the_dataset_and_need_a_dataset(tmp_path: Path, tiny_dataset: Path) -> None:
    with pytest.raises(ConfigError, match="lies inside the dataset"):
        _prepare(tiny_dataset / "run", tiny_dataset)
    with pytest.raises(InputNotFoundError, match=r"no index\.json — not a processed dataset"):
        _prepare(tmp_path / "run", tmp_path / "missing")


def test_non_empty_out_needs_resume_or_overwrite_and_overwrite_only_ours(tmp_path: Path, tiny_dataset: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "thesis.tex").write_text("mine")
    with pytest.raises(OutputNotWritableError, match="not empty; pass --resume .* or --overwrite"):
        _prepare(out, tiny_dataset)
    with pytest.raises(OutputNotWritableError, match="not a datakit run"):
        _prepare(out, tiny_dataset, overwrite=True)
    (out / "thesis.tex").unlink()
    _prepare(out, tiny_dataset)
    run = RunDir(out)
    run.step_dir(3).mkdir(parents=True)
    (run.root / "metrics.jsonl").write_text("{}\n")
    (out / "thesis.tex").write_text("mine")
    with pytest.raises(OutputNotWritableError, match=r"1 file\(s\) datakit did not write .*thesis\.tex"):
        _prepare(out, tiny_dataset, overwrite=True)
    assert run.step_dir(3).exists()                           # refused before touching anything
    (out / "thesis.tex").unlink()
    _prepare(out, tiny_dataset, overwrite=True)
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]


def test_resume_refuses_changes_but_the_mutable_ones(tmp_path: Path, tiny_dataset: Path) -> None:
    out = tmp_path / "run"
    with pytest.raises(InputNotFoundError, match="nothing to resume"):
        _prepare(out, tiny_dataset, resume=True)
    first = _prepare(out, tiny_dataset)
    again = _prepare(out, tiny_dataset, config={**CFG, "train": {**CFG["train"], "epochs": 5}}, resume=True)
    assert again["run_id"] == first["run_id"] and again["config"]["train"]["epochs"] == 5
    changed = {"train": {"lr": 0.1, "epochs": 2, "channels": (2, 4)}, "history": 3}
    with pytest.raises(ConfigError, match=r"changed config .*history: saved 4, now 3; train\.lr: saved 0\.001, "
                                          r"now 0\.1$"):
        _prepare(out, tiny_dataset, config=changed, resume=True)
    with pytest.raises(ConfigError, match=r"trained with 1 process\(es\), this resume has 2"):
        _prepare(out, tiny_dataset, resume=True, world_size=2)
    with pytest.raises(ConfigError, match="a train-mpn run; train-dpn cannot resume it"):
        _prepare(out, tiny_dataset, resume=True, stage="train-dpn")


def test_metrics_log_truncates_after_a_step_and_skips_a_torn_line(tmp_path: Path) -> None:
    log = MetricsLog(tmp_path / "metrics.jsonl")
    for step in (1, 2, 3):
        log.append({"split": "train", "step": step})
    with open(log.path, "a") as f:
        f.write('{"split": "tra')                           # killed mid-line
    assert [r["step"] for r in read_metrics(log.path)] == [1, 2, 3]
    log.truncate_after(2)
    assert [r["step"] for r in read_metrics(log.path)] == [1, 2]
