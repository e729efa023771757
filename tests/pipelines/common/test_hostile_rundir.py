"""Hostile input against run directories (issue 20): inputs as --out, links, paths inside run files, bounded
memory from small edits, one writer per run, every damaged run file a one-line error."""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing as mp
import os
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st
from typer.testing import CliRunner

import models
from datakit.errors import CheckpointError, ConfigError, DatakitError, OutputNotWritableError, RunLockedError
from datakit.outputs import output_lock
from pipelines.cli import app
from pipelines.common.checkpoint import MODEL_FILE, load_network, read_pointer, save_checkpoint, write_pointer
from pipelines.common.curves import draw_curves
from pipelines.common.rundir import MetricsLog, RunDir, prepare_run_dir, read_metrics
from pipelines.policy import load_policy
from tests.datakit.hostile import json_values
from tests.pipelines.conftest import PolicySources

USER = b"the user's own bytes\n"


def _snapshot(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


def _prepare(out: Path, dataset: Path, **kw: Any) -> dict[str, Any]:
    opts: dict[str, Any] = dict(stage="train-mpn", config={"train": {"size": 32}}, dataset=str(dataset),
                                resume=False, overwrite=False, world_size=1, mutable=())
    opts.update(kw)
    return prepare_run_dir(out, **opts)


def _bug_free(output: str) -> None:
    assert "datakit bug" not in output and "Traceback" not in output, output
    assert output.strip().startswith("error: ") and len(output.strip().splitlines()) == 1, output


# ---- §1 an input run as --out -----------------------------------------------------------------

@pytest.mark.parametrize("where, how", [
    ("runs/mpn", "is --mpn runs/mpn itself"),
    ("runs", "lies inside --out"),
    ("runs/mpn/sub", "lies inside --mpn"),
])
def test_out_is_refused_when_it_is_holds_or_lies_in_any_input(tmp_path: Path, tiny_dataset: Path, where: str,
                                                              how: str) -> None:
    mpn = tmp_path / "runs" / "mpn"
    _prepare(mpn, tiny_dataset)
    (mpn / "notes.txt").write_bytes(USER)
    before = _snapshot(mpn)
    with pytest.raises(ConfigError, match=how):
        _prepare(tmp_path / where, tiny_dataset, overwrite=True, inputs={"--mpn runs/mpn": mpn})
    assert _snapshot(mpn) == before


def test_train_apn_refuses_an_out_that_is_one_of_its_runs(policy_sources: PolicySources, tmp_path: Path) -> None:
    """The issue's case: ``train-apn DS --out RUNS/mpn --overwrite --mpn RUNS/mpn`` exited 0 and replaced the MPN
    run; and the DPN run it only found through the DPN cache's manifest is an input too."""
    runs = tmp_path / "runs"
    shutil.copytree(policy_sources.mpn, runs / "mpn")
    before = _snapshot(runs)
    common = [str(policy_sources.dataset), "--combo", "mpn+dpn+brn", "--mpn", str(runs / "mpn"), "--size", "32",
              "--epochs", "1", "--batch-size", "8", "--workers", "0", "--brn-stem", "8", "--brn-widths",
              "16,32,64,128", "--no-progress"]
    res = CliRunner().invoke(app, ["train-apn", *common, "--out", str(runs / "mpn"), "--overwrite"])
    assert res.exit_code == 1 and "is --mpn" in res.output and "itself" in res.output, res.output
    _bug_free(res.output)
    assert _snapshot(runs) == before
    res = CliRunner().invoke(app, ["train-apn", *common, "--out", str(policy_sources.dpn / "policy")])
    assert res.exit_code == 1 and "lies inside the DPN run" in res.output, res.output
    assert not (policy_sources.dpn / "policy").exists()


# ---- §1 links --------------------------------------------------------------------------------------

def _own_run(tmp_path: Path, dataset: Path) -> RunDir:
    run = RunDir(tmp_path / "run")
    _prepare(run.root, dataset)
    run.step_dir(1).mkdir(parents=True)
    for name in ("model.pt", "trainer.pt", "meta.json"):
        (run.step_dir(1) / name).write_bytes(b"x")
    run.samples.mkdir()
    (run.samples / "step-0000001.png").write_bytes(b"png")
    run.metrics.write_text('{"split": "train", "step": 1}\n')
    return run


@pytest.mark.parametrize("plant", ["checkpoints", "samples", "metrics.jsonl", "checkpoints/step-0000002",
                                   "samples/step-0000002.png", "checkpoints/step-0000001/notes.txt"])
def test_overwrite_never_follows_a_link_nor_deletes_what_a_run_does_not_write(tmp_path: Path, tiny_dataset: Path,
                                                                               plant: str) -> None:
    run = _own_run(tmp_path, tiny_dataset)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "step-0000003").mkdir()            # looks like a run's own content
    (victim / "step-0000003.png").write_bytes(USER)
    (victim / "thesis.tex").write_bytes(USER)
    target = run.root / plant
    if plant == "checkpoints/step-0000001/notes.txt":
        target.write_bytes(USER)                  # a user file inside a checkpoint folder
    else:
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
        target.symlink_to(victim / ("thesis.tex" if plant.endswith((".jsonl", ".png")) else ""))
    before, mine = _snapshot(victim), _snapshot(run.root)
    with pytest.raises(OutputNotWritableError, match=r"refusing to replace the run: it holds 1 file\(s\) datakit did "
                                                     r"not write"):
        _prepare(run.root, tiny_dataset, overwrite=True)
    assert _snapshot(victim) == before and _snapshot(run.root) == mine


def test_logs_and_figures_never_write_through_a_link(tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_bytes(USER)
    log = MetricsLog(tmp_path / "metrics.jsonl")
    log.path.symlink_to(victim)
    with pytest.raises(OutputNotWritableError, match="symbolic link .* never writes through a link"):
        log.append({"split": "train", "step": 1})
    log.path.unlink()
    log.append({"split": "train", "step": 1, "total": 0.5})
    curves = tmp_path / "curves.png"
    curves.symlink_to(victim)
    draw_curves(log.path, curves)                  # replaced by the figure, never written into
    assert victim.read_bytes() == USER and not curves.is_symlink() and curves.read_bytes()[:4] == b"\x89PNG"
    tmp = tmp_path / f"metrics.jsonl.{os.getpid()}.partial"
    tmp.symlink_to(victim)                         # the temporary name of the next rewrite
    log.truncate_after(0)
    assert victim.read_bytes() == USER and read_metrics(log.path) == []


# ---- §1 paths inside run files ---------------------------------------------------------------------

def _tiny_run(tmp_path: Path, name: str = "run", config: dict[str, Any] | None = None) -> RunDir:
    run = RunDir(tmp_path / name)
    run.root.mkdir(parents=True)
    (run.config).write_text(json.dumps({"format": "datakit-run", "stage": "train-mpn", "run_id": "r1",
                                        "config": {"train": {"size": 32}}}))
    net = models.build("mpn", config or models.MPNConfig(encoder=models.EncoderConfig(image_size=32)).to_dict())
    save_checkpoint(run, step=1, model={"network": "mpn", "config": net.cfg.to_dict(), "state_dict": net.state_dict()},
                    trainer={"step": 1}, meta={"run_id": "r1", "network": "mpn", "world_size": 1})
    return run


@pytest.mark.parametrize("pointer", ["../other/checkpoints/step-0000001", "/etc", "checkpoints/../../other/"
                                     "checkpoints/step-0000001", "checkpoints/step-0000009", "checkpoints",
                                     "samples/step-0000001", 7, None])
def test_a_pointer_names_a_checkpoint_of_its_own_run_or_nothing(tmp_path: Path, pointer: Any) -> None:
    _tiny_run(tmp_path, "other")
    run = _tiny_run(tmp_path)
    (run.checkpoints / "step-0000009").symlink_to(tmp_path / "other" / "checkpoints" / "step-0000001")
    run.latest.write_text(json.dumps({"checkpoint": pointer, "step": 1}))
    with pytest.raises(CheckpointError, match=r"latest: (checkpoint: .* not a path inside|points at|checkpoint must)"):
        read_pointer(run, "latest")


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(pointer=st.one_of(json_values, st.text(max_size=40)))
def test_any_pointer_is_followed_inside_or_refused(tmp_path_factory: pytest.TempPathFactory, pointer: Any) -> None:
    root = tmp_path_factory.mktemp("ptr")
    run = RunDir(root / "run")
    (run.checkpoints / "step-0000001").mkdir(parents=True)
    run.latest.write_text(json.dumps({"checkpoint": pointer}))
    try:
        got = read_pointer(run, "latest")
    except CheckpointError as e:
        assert str(run.latest) in str(e) and "\n" not in str(e)
    else:
        assert got is not None and got.parent == run.checkpoints


# ---- §3 bounded memory from small edits ------------------------------------------------------------

def _rewrite_model(run: RunDir, edit: Any) -> None:
    step = read_pointer(run, "latest")
    assert step is not None
    payload = torch.load(step / MODEL_FILE, weights_only=True)
    edit(payload)
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    (step / MODEL_FILE).write_bytes(data)
    meta = json.loads((step / "meta.json").read_text())
    meta["files"][MODEL_FILE] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (step / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("network, path, value, message", [
    ("dpn", ("head_hidden",), 3_000_000, r"config head_hidden = 3,000,000 is more than the [\d,]+ values"),
    ("mpn", ("encoder", "latent_dim"), 10**9, r"config encoder\.latent_dim = 1,000,000,000 is more than"),
    ("dpn", ("head_hidden",), 32, r"its config builds .* as \(32, \d+\), the file holds \(64, \d+\)"),
])
def test_a_checkpoint_config_is_checked_against_its_tensors_before_building(tmp_path: Path, network: str,
                                                                             path: tuple[str, ...], value: int,
                                                                             message: str) -> None:
    cfg = (models.DPNConfig if network == "dpn" else models.MPNConfig)(encoder=models.EncoderConfig(image_size=32))
    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.config.write_text(json.dumps({"format": "datakit-run", "stage": f"train-{network}", "config": {}}))
    net = models.build(network, cfg)
    save_checkpoint(run, step=1, model={"network": network, "config": cfg.to_dict(), "state_dict": net.state_dict()},
                    trainer={"step": 1}, meta={"run_id": "r", "network": network, "world_size": 1})

    def edit(payload: dict[str, Any]) -> None:
        node = payload["config"]
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value

    _rewrite_model(run, edit)
    with pytest.raises(CheckpointError, match=message):
        load_network(run.root, "latest")


@pytest.mark.parametrize("field, value, message", [
    (("train", "size"), 100_000, r"config\.train\.size must be an integer in \[8, 8192\], got 100000"),
    (("sources", "window", "history"), 10**7, r"config\.sources\.window\.history must be an integer in \[1, 1024\]"),
    (("sources", "inputs", "camera", "width"), 100_000, r"camera\.width must be an integer in \[1, 8192\]"),
    (("sources", "inputs", "dt"), 1e-9, r"dt must be a finite number in \[0\.001, 10\]"),
])
def test_sizes_in_a_run_config_are_bounded(policy_run: Path, tmp_path: Path, field: tuple[str, ...], value: Any,
                                           message: str) -> None:
    run = tmp_path / "run"
    shutil.copytree(policy_run, run)
    doc = json.loads((run / "config.json").read_text())
    node = doc["config"]
    for k in field[:-1]:
        node = node[k]
    node[field[-1]] = value
    (run / "config.json").write_text(json.dumps(doc))
    with pytest.raises((CheckpointError, ConfigError), match=message):
        load_policy(run)


# ---- §4 one writer per run ------------------------------------------------------------------------

def _copy_mpn(sources: PolicySources, tmp_path: Path) -> Path:
    """The fixture's MPN run, as the command line would resume it (its default --samples)."""
    run = tmp_path / "mpn"
    shutil.copytree(sources.mpn, run)
    doc = json.loads((run / "config.json").read_text())
    doc["config"]["samples"] = 4
    (run / "config.json").write_text(json.dumps(doc))
    return run


def _hold(folder: str, ready: Any, release: Any) -> None:
    with output_lock(Path(folder), "train-mpn"):
        ready.set()
        release.wait(60)


def test_a_second_writer_of_a_run_is_refused_in_one_line(policy_sources: PolicySources, tmp_path: Path) -> None:
    run = _copy_mpn(policy_sources, tmp_path)
    before = _snapshot(run)
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(run), ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        res = CliRunner().invoke(app, ["train-mpn", str(policy_sources.dataset), "--out", str(run), "--resume",
                                       "--size", "32", "--history", "2", "--frame-skip", "2", "--epochs", "2",
                                       "--batch-size", "8", "--workers", "0", "--log-every", "1", "--keep", "2",
                                       "--schedule", "constant", "--max-steps", "2", "--threads", "1",
                                       "--no-progress"])
    finally:
        release.set()
        holder.join(30)
    assert res.exit_code == 1 and "another datakit run holds its lock" in res.output, res.output
    _bug_free(res.output)
    assert _snapshot(run) == before                 # nothing interleaved


def test_the_lock_is_held_while_a_run_directory_is_prepared(tmp_path: Path, tiny_dataset: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    with output_lock(out, "train-mpn"):
        pass                                        # a released lock (or a killed holder's file) is no obstacle
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(out), ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        from contextlib import ExitStack

        with ExitStack() as stack, pytest.raises(RunLockedError, match=r"pid \d+, datakit train-mpn"):
            _prepare(out, tiny_dataset, lock=stack)
    finally:
        release.set()
        holder.join(30)
    assert not (out / "config.json").exists()


# ---- §5 every damaged run file is a one-line error -------------------------------------------------

_DAMAGE = {
    "empty line list": "[]\n",
    "no step": '{"split": "train"}\n',
    "step of another type": '{"split": "train", "step": "12"}\n',
    "NaN": '{"split": "train", "step": 1, "total": NaN}\n',
    "very deep": "[" * 5000 + "]" * 5000 + "\n",
    "torn in the middle": '{"split": "tr\n{"split": "train", "step": 1}\n',
    "not UTF-8": '{"split": "\udcff"}\n',
}


@pytest.mark.parametrize("damage", sorted(_DAMAGE))
def test_a_damaged_metrics_log_is_one_line_naming_it(tmp_path: Path, tiny_dataset: Path, damage: str) -> None:
    run = _own_run(tmp_path, tiny_dataset)
    with open(run.metrics, "ab") as f:
        f.write(_DAMAGE[damage].encode("utf-8", "surrogateescape"))
    with pytest.raises(CheckpointError) as e:
        MetricsLog(run.metrics).truncate_after(0)
    assert "metrics.jsonl:" in str(e.value) and "\n" not in str(e.value)


def test_the_issues_metrics_example_through_the_command(policy_sources: PolicySources, tmp_path: Path) -> None:
    """``printf '[]\\n' >> RUN/metrics.jsonl; datakit train-mpn DS --out RUN --resume`` ended in the bug line."""
    run = _copy_mpn(policy_sources, tmp_path)
    with open(run / "metrics.jsonl", "a") as f:
        f.write("[]\n")
    res = CliRunner().invoke(app, ["train-mpn", str(policy_sources.dataset), "--out", str(run), "--resume",
                                   "--size", "32", "--history", "2", "--frame-skip", "2", "--epochs", "2",
                                   "--batch-size", "8", "--workers", "0", "--log-every", "1", "--keep", "2",
                                   "--schedule", "constant", "--max-steps", "4", "--threads", "1",
                                   "--no-progress"])
    assert res.exit_code == 1, res.output
    _bug_free(res.output)
    assert "metrics.jsonl:" in res.output and "must be an object" in res.output


@pytest.mark.parametrize("text", ['{"format": "datakit-run", "stage": "train-mpn"',                     # torn
                                  '{"format": "datakit-run", "stage": 7, "config": {}}',
                                  '{"format": "datakit-run", "stage": "train-mpn", "config": [], "run_id": "r"}',
                                  '{"format": "datakit-run", "stage": "train-mpn", "config": {}, "world_size": NaN}',
                                  '{"format": "datakit-run", "stage": "train-mpn", "config": {}, "run_id": "r", '
                                  '"world_size": "1", "dataset": {"index_sha256": "x"}}',
                                  '{"format": "datakit-run", "x": ' + "[" * 3000 + "]" * 3000 + "}",
                                  "fifo"])
def test_a_damaged_run_config_is_one_line_for_resume_and_every_reader(tmp_path: Path, tiny_dataset: Path,
                                                                       text: str) -> None:
    run = _tiny_run(tmp_path)
    write_pointer(run.best, run.step_dir(1), step=1)
    run.config.unlink()
    if text == "fifo":
        os.mkfifo(run.config)
    else:
        run.config.write_text(text)
    for call in (lambda: _prepare(run.root, tiny_dataset, resume=True), lambda: load_network(run.root),
                 lambda: _prepare(run.root, tiny_dataset, overwrite=True)):
        with pytest.raises(DatakitError) as e:
            call()
        assert "config.json" in str(e.value) and "\n" not in str(e.value)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=json_values, where=st.sampled_from(["config", "world_size", "dataset", "run_id", "stage", "resumed"]))
def test_any_value_in_a_run_config_resumes_or_is_refused_in_one_line(tmp_path_factory: pytest.TempPathFactory,
                                                                     tiny_dataset: Path, value: Any,
                                                                     where: str) -> None:
    out = tmp_path_factory.mktemp("cfg") / "run"
    doc = _prepare(out, tiny_dataset)
    doc[where] = value
    (out / "config.json").write_text(json.dumps(doc))
    try:
        _prepare(out, tiny_dataset, resume=True)
    except DatakitError as e:
        assert "\n" not in str(e)
