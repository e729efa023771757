"""The training loop on real batches: learning, exact resume (mid-epoch and at an epoch boundary), the run
directory's files and schema, a non-finite loss."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from datakit.errors import TrainingError
from pipelines.common.checkpoint import MODEL_FILE, load_network, load_payload, read_pointer, tensor_digest
from pipelines.common.rundir import RunDir, read_metrics
from pipelines.train.dpn import run as run_dpn
from pipelines.train.loop import train
from pipelines.train.mpn import MPNStage, TrainMPNConfig, run as run_mpn
from tests.pipelines.train.conftest import dpn_config, mpn_config

STEPS_PER_EPOCH = 9          # 3 train episodes × (24 − 3 + 1) windows of 3 frames, batches of 8


class Killed(Exception):
    """Stands for a kill -9 between two steps."""


def _kill_at(step: int):
    def hook(s: int, _net) -> None:
        if s == step:
            raise Killed
    return hook


def _cfg(dataset: Path, out: Path, **kw) -> TrainMPNConfig:
    return mpn_config(dataset, out, checkpoint_every=3, **kw)


def _records(run: Path, split: str) -> dict[int, dict]:
    return {r["step"]: {k: v for k, v in r.items() if k != "samples_per_s"}
            for r in read_metrics(RunDir(run).metrics) if r["split"] == split}


@pytest.fixture(scope="module")
def uninterrupted(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("core") / "run"
    run_mpn(_cfg(tiny_dataset, out, samples=2))
    return out


def test_loss_falls_and_the_run_directory_holds_every_file(uninterrupted: Path) -> None:
    run = RunDir(uninterrupted)
    train = _records(uninterrupted, "train")
    assert sorted(train) == list(range(1, 2 * STEPS_PER_EPOCH + 1))
    first, last = train[1]["total"], sum(train[s]["total"] for s in (16, 17, 18)) / 3
    assert last < 0.8 * first, f"1 − MS-SSIM went from {first:.3f} to {last:.3f}"
    assert set(train[1]) == {"split", "step", "epoch", "total", "msssim", "latent", "lr"}
    val = _records(uninterrupted, "val")
    assert sorted(val) == [9, 18] and val[9]["epoch"] == 0 and val[18]["epoch"] == 1
    assert {"total", "msssim", "latent", "pred_msssim", "copy_msssim"} <= set(val[18])
    assert val[18]["pred_msssim"] == pytest.approx(1 - val[18]["msssim"])
    assert 0.5 < val[18]["copy_msssim"] <= 1

    doc = json.loads(run.config.read_text())
    assert doc["stage"] == "train-mpn" and doc["config"]["history"] == 2 and doc["config"]["train"]["size"] == 32
    summary = json.loads(run.summary.read_text())
    assert summary["steps"] == 18 and summary["final"]["step"] == 18
    assert summary["final"]["val"]["total"] == val[18]["total"]
    best_step = min(val, key=lambda s: val[s]["total"])
    assert summary["best"]["step"] == best_step and summary["best"]["val_loss"] == val[best_step]["total"]
    assert read_pointer(run, "best") == run.step_dir(best_step)
    assert read_pointer(run, "latest") == run.step_dir(18)
    kept = sorted(p.name for p in run.checkpoints.iterdir())
    assert kept == sorted({f"step-{s:07d}" for s in (15, 18, best_step)})        # keep 2, plus the best
    for png in (run.curves, run.sample_png(9), run.sample_png(18)):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 2000
    name, net, stage_cfg = load_network(uninterrupted, "latest")
    assert name == "mpn" and stage_cfg["history"] == 2
    assert tensor_digest(net.state_dict()) == tensor_digest(load_payload(run.step_dir(18), MODEL_FILE)["state_dict"])


@pytest.mark.parametrize("kill, resumed_from", [(8, 6), (10, 9)], ids=["mid-epoch", "epoch-boundary"])
def test_resume_repeats_the_uninterrupted_steps_bit_for_bit(uninterrupted: Path, tiny_dataset: Path, tmp_path: Path,
                                                            kill: int, resumed_from: int) -> None:
    out = tmp_path / "run"
    with pytest.raises(Killed):
        train(MPNStage(_cfg(tiny_dataset, out)), on_step=_kill_at(kill))
    assert read_pointer(RunDir(out), "latest") == RunDir(out).step_dir(resumed_from)
    summary = run_mpn(_cfg(tiny_dataset, out, resume=True, log_every=1, keep=3))   # keep may change on resume
    assert summary.steps == 18
    want, got = _records(uninterrupted, "train"), _records(out, "train")
    assert sorted(got) == sorted(want)
    for step in range(resumed_from + 1, 19):             # every step trained after the resume, exactly
        assert got[step] == want[step], f"step {step}"
    assert _records(out, "val") == _records(uninterrupted, "val")
    assert (tensor_digest(load_network(out, "latest")[1].state_dict())
            == tensor_digest(load_network(uninterrupted, "latest")[1].state_dict()))


def test_a_non_finite_loss_stops_with_the_step_and_the_windows(tiny_dataset: Path, tmp_path: Path) -> None:
    class Exploding(MPNStage):
        def loss(self, model, inputs):
            terms = super().loss(model, inputs)
            if self.step == 4:
                terms["total"] = terms["total"] * float("nan")
            return terms

    stage = Exploding(mpn_config(tiny_dataset, tmp_path / "run", checkpoint_every=2, epochs=1))
    stage.step = 0

    def count(step: int, _net) -> None:
        stage.step = step

    with pytest.raises(TrainingError, match=r"step 5 \(epoch 0\): the loss is not finite \(total nan, .*batch windows "
                                            r"\w+_\d{6}, .*the last good checkpoint is checkpoints/step-0000004"):
        train(stage, on_step=count)
    run = RunDir(tmp_path / "run")
    assert read_pointer(run, "latest") == run.step_dir(4) and load_network(run.root, "latest")[0] == "mpn"


def test_dpn_overfits_a_few_batches_and_reports_its_metrics(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    torch.manual_seed(0)
    summary = run_dpn(dpn_config(tiny_dataset, out, batch_size=24, epochs=10, val_every=1000, lr=3e-3, samples=2))
    train = _records(out, "train")
    first, last = train[1]["total"], train[30]["total"]
    assert last < 0.5 * first, f"DPN loss went from {first:.3f} to {last:.3f}"
    assert set(train[1]) >= {"seg", "lead", "light", "total"}
    val = summary.final["val"]
    assert summary.final["step"] == 30 and len(val["iou"]) == 23 and 0 <= val["miou"] <= 1
    assert len(val["lead_confusion"]) == 5 and len(val["light_confusion"]) == 2
    assert 0 <= val["lead_acc"] <= 1 and 0 <= val["light_acc"] <= 1
    assert 0 < val["lead_majority"] <= 1 and 0 < val["light_majority"] <= 1             # the bar to beat
    assert RunDir(out).sample_png(30).exists()


def test_early_stopping_counts_validations_without_improvement(tiny_dataset: Path, tmp_path: Path) -> None:
    # min_delta 10: only the first validation can count as an improvement, so the second one stops the run
    cfg = mpn_config(tiny_dataset, tmp_path / "run", batch_size=24, epochs=5, early_stop=1, min_delta=10.0)
    summary = run_mpn(cfg)
    assert summary.steps == 6 and summary.stopped == "early stop: 1 validations without improvement"
    assert sorted(_records(tmp_path / "run", "val")) == [3, 6]
    assert summary.best["step"] == 3 and summary.final["step"] == 6
