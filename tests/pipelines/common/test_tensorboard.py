"""``--tensorboard``: the event files beside metrics.jsonl hold the same scalars (read back with TensorBoard's own
reader); a missing package is one line naming the extra."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from datakit.errors import ConfigError
from pipelines.common.rundir import RunDir, read_metrics
from pipelines.common.tensorboard import scalars
from pipelines.train.mpn import run as run_mpn
from tests.pipelines.train.conftest import mpn_config, train_options

pytest.importorskip("tensorboard", reason="the tensorboard extra is not installed (pip install 'datakit[tensorboard]')")


def test_event_files_hold_the_metrics_jsonl_scalars(tiny_dataset: Path, tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    run_mpn(mpn_config(tiny_dataset, out, max_steps=4, val_every=2, tensorboard=True))
    events = sorted(out.glob("events.out.tfevents.*"))
    assert len(events) == 1                                   # beside metrics.jsonl, in the run directory
    acc = EventAccumulator(str(out))
    acc.Reload()
    records = read_metrics(RunDir(out).metrics)
    for split in ("train", "val"):
        want = {r["step"]: r["total"] for r in records if r["split"] == split}
        got = {e.step: e.value for e in acc.Scalars(f"{split}/total")}
        assert sorted(got) == sorted(want) and want
        assert all(got[s] == pytest.approx(want[s], rel=1e-6) for s in want)   # float32 in the event file
    assert "train/lr" in acc.Tags()["scalars"]


def test_scalars_flatten_numbers_and_skip_the_rest() -> None:
    got = dict(scalars({"split": "val", "step": 3, "epoch": 1, "total": 0.5, "ok": True, "iou": [0.1, 0.2],
                        "left": {"w10_l1": 1.5, "n": 4}, "nan": float("nan")}))
    assert got == {"total": 0.5, "left.w10_l1": 1.5, "left.n": 4.0}


def test_without_the_package_the_option_is_refused_in_one_line(tiny_dataset: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ConfigError, match=r"--tensorboard: the tensorboard package is not installed; pip install "
                                          r"'datakit\[tensorboard\]'"):
        train_options(tiny_dataset, tmp_path / "r", tensorboard=True)
