"""`datakit train-mpn` / `train-dpn` through CliRunner: the summary line, and one-line errors with exit code 1."""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.common.rundir import RunDir

FAST = ["--size", "32", "-b", "8", "-j", "0", "--threads", "1", "--no-progress", "--schedule", "constant"]
MPN = ["--history", "2", *FAST]


def _invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def _error(result) -> str:
    assert result.exit_code == 1, (result.exit_code, result.output)
    lines = [line for line in result.output.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


@pytest.fixture(scope="module")
def cli_run(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "run"
    result = _invoke("train-mpn", tiny_dataset, "--out", out, "--epochs", "1",
                     *[a for a in MPN if a != "--no-progress"])
    assert result.exit_code == 0, result.output
    assert result.output.strip().splitlines()[-1].startswith("train-mpn: 9 steps (1 epochs, epochs) in ")
    assert "samples/s; val loss" in result.output and f"→ {out}" in result.output
    return out


def test_help_lists_the_shared_command_shape() -> None:
    for command in ("train-mpn", "train-dpn"):
        result = _invoke(command, "--help")
        assert result.exit_code == 0
        for option in ("--out", "--size", "--epochs", "--batch-size", "--lr", "--seed", "--workers", "--device",
                       "--resume"):
            assert option in result.output, (command, option)


def test_bad_inputs_are_one_line_errors(cli_run: Path, tiny_dataset: Path, no_seg_dataset: Path,
                                        tmp_path: Path) -> None:
    assert "no index.json — not a processed dataset" in _error(
        _invoke("train-mpn", tmp_path / "nothing", "--out", tmp_path / "r1", *MPN))
    assert "not empty; pass --resume" in _error(_invoke("train-mpn", tiny_dataset, "--out", cli_run, *MPN))
    line = _error(_invoke("train-mpn", tiny_dataset, "--out", cli_run, "--resume", "--lr", "0.1", "--history", "3",
                          *FAST))
    assert "cannot resume with a changed config" in line and "history: saved 2, now 3" in line
    assert "train.lr: saved 0.001, now 0.1" in line
    assert "a train-mpn run; train-dpn cannot resume it" in _error(
        _invoke("train-dpn", tiny_dataset, "--out", cli_run, "--resume", *FAST))
    line = _error(_invoke("train-mpn", tiny_dataset, "--out", tmp_path / "r2", "--history", "30", *FAST))
    assert "split 'train' has no window of 31 frames" in line
    line = _error(_invoke("train-dpn", no_seg_dataset, "--out", tmp_path / "r3", *FAST))
    assert "has no seg_front member" in line and "--heads lead,light" in line
    assert not (tmp_path / "r2").exists() and not (tmp_path / "r3").exists()   # refused before writing anything
    assert "--size 100" in _error(_invoke("train-mpn", tiny_dataset, "--out", tmp_path / "r4", "--size", "100",
                                          "--history", "2"))


def test_resume_from_a_bad_checkpoint_names_the_file(cli_run: Path, tiny_dataset: Path, tmp_path: Path) -> None:
    run = RunDir(tmp_path / "copy")
    shutil.copytree(cli_run, run.root)
    model_pt = run.step_dir(9) / "model.pt"
    data = model_pt.read_bytes()
    model_pt.write_bytes(data[:1000])
    line = _error(_invoke("train-mpn", tiny_dataset, "--out", run.root, "--resume", "--epochs", "2", *MPN))
    assert str(model_pt) in line and "truncated" in line
    model_pt.write_bytes(data)
    meta = json.loads((run.step_dir(9) / "meta.json").read_text())
    (run.step_dir(9) / "meta.json").write_text(json.dumps({**meta, "network": "dpn"}))
    line = _error(_invoke("train-mpn", tiny_dataset, "--out", run.root, "--resume", "--epochs", "2", *MPN))
    assert "a checkpoint of a dpn, this stage trains a mpn" in line


def test_disk_full_and_nan_stop_with_exit_1_and_keep_the_last_checkpoint(tiny_dataset: Path, tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import pipelines.common.checkpoint as ckpt

    real, calls = ckpt._write_file, []

    def fill_up(path, data):
        calls.append(path)
        if len(calls) > 2:                           # the second checkpoint's first file
            raise OSError(errno.ENOSPC, "No space left on device")
        real(path, data)

    monkeypatch.setattr(ckpt, "_write_file", fill_up)
    out = RunDir(tmp_path / "full")
    line = _error(_invoke("train-mpn", tiny_dataset, "--out", out.root, "--max-steps", "4", "--checkpoint-every", "2",
                          *MPN))
    assert "cannot save the checkpoint of step 4: no space left on device; the previous checkpoint step-0000002 " \
           "is intact" in line
    assert json.loads(out.latest.read_text())["step"] == 2
    monkeypatch.undo()

    from pipelines.train.mpn import MPNStage

    real_loss, calls = MPNStage.loss, []

    def diverging(self, model, inputs):          # the third step's loss overflows (a learning rate far too high)
        terms = real_loss(self, model, inputs)
        calls.append(1)
        return {k: v * float("inf") for k, v in terms.items()} if len(calls) == 3 else terms

    monkeypatch.setattr(MPNStage, "loss", diverging)
    line = _error(_invoke("train-mpn", tiny_dataset, "--out", tmp_path / "nan", "--max-steps", "4",
                          "--checkpoint-every", "1", *MPN))
    assert "is not finite" in line and "batch windows " in line and "the last good checkpoint is" in line


def test_train_dpn_refuses_heads_the_dataset_has_no_labels_for(tmp_path: Path) -> None:
    from datakit.ingest import IngestConfig, ingest
    from tests.datakit.formats.writers import expert_drive, write_lbc_route

    for r in range(2):        # LBC logs: no lead distance, no traffic light, no segmentation
        write_lbc_route(tmp_path / "raw" / f"route_0{r}", expert_drive(12), size=(36, 64))
    ds = tmp_path / "lbc"
    ingest(IngestConfig(raw=tmp_path / "raw", out=ds, format="transfuser", val_fraction=0.5, fsync=False))
    line = _error(_invoke("train-dpn", ds, "--out", tmp_path / "r", "--heads", "lead,light", *FAST))
    assert "no train frame has a lead or light label" in line and "no DPN head can be trained" in line
    line = _error(_invoke("train-dpn", ds, "--out", tmp_path / "r", *FAST))
    assert "seg head cannot be trained" in line and "no DPN head can be trained" in line
    assert not (tmp_path / "r").exists()
