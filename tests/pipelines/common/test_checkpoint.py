"""Checkpoints: atomic writes, weights-only loading, one-line errors for foreign/truncated files, pruning, digests."""

from __future__ import annotations

import errno
import hashlib
import json
from pathlib import Path

import pytest
import torch

import models
from datakit.errors import CheckpointError, InputNotFoundError
from datakit.safejson import write_json_atomic
from pipelines.common.checkpoint import (
    MODEL_FILE,
    TRAINER_FILE,
    load_network,
    load_payload,
    prune_checkpoints,
    read_meta,
    read_pointer,
    save_checkpoint,
    tensor_digest,
    write_pointer,
)
from pipelines.common.device import rng_state, set_rng_state
from pipelines.common.rundir import RUN_FORMAT, RunDir

SIZE = 32


def _mpn(size: int = SIZE) -> tuple[torch.nn.Module, dict]:
    cfg = models.MPNConfig(encoder=models.EncoderConfig(image_size=size))
    return models.build("mpn", cfg), cfg.to_dict()


def _run(tmp_path: Path, name: str = "run") -> RunDir:
    run = RunDir(tmp_path / name)
    run.root.mkdir()
    write_json_atomic(run.config, {"format": RUN_FORMAT, "stage": "train-mpn", "run_id": "r1",
                                   "config": {"train": {"size": SIZE}}})
    return run


def _save(run: RunDir, step: int, net: torch.nn.Module, config: dict, network: str = "mpn", run_id: str = "r1"):
    opt = torch.optim.Adam(net.parameters())
    trainer = {"step": step, "optimizer": opt.state_dict(), "rng": [rng_state()], "loader": [{"epoch": 0}]}
    return save_checkpoint(run, step=step, model={"network": network, "config": config, "state_dict": net.state_dict()},
                           trainer=trainer, meta={"run_id": run_id, "network": network, "world_size": 1})


def test_digest_is_stable_and_sees_every_change() -> None:
    torch.manual_seed(0)
    net, _ = _mpn()
    sd = net.state_dict()
    d = tensor_digest(sd)
    assert d == tensor_digest({k: v.clone() for k, v in reversed(list(sd.items()))})     # order and copies
    name = next(k for k, v in sd.items() if v.is_floating_point())
    changed = dict(sd)
    changed[name] = sd[name].clone()
    changed[name].view(-1)[0] += 1e-6
    assert tensor_digest(changed) != d
    assert tensor_digest({**sd, name: sd[name].double()}) != d                                # dtype
    assert tensor_digest({**sd, name: sd[name].reshape(-1)}) != d                              # shape
    assert tensor_digest({("x" + k if k == name else k): v for k, v in sd.items()}) != d     # name


def test_round_trip_weights_only_and_rng(tmp_path: Path) -> None:
    run = _run(tmp_path)
    net, config = _mpn()
    torch.manual_seed(5)
    state = rng_state()
    expected = torch.rand(3)
    folder = _save(run, 7, net, config)
    assert folder == run.step_dir(7) and read_pointer(run, "latest") == folder
    for name in (MODEL_FILE, TRAINER_FILE):                       # plain torch.load, no pickled code allowed
        torch.load(folder / name, weights_only=True)
    trainer = load_payload(folder, TRAINER_FILE)
    assert trainer["step"] == 7
    set_rng_state(state)
    assert torch.equal(torch.rand(3), expected)
    meta = read_meta(folder)
    assert meta["step"] == 7 and set(meta["files"]) == {MODEL_FILE, TRAINER_FILE}
    assert not [p for p in run.checkpoints.iterdir() if p.name.startswith(".tmp")]


def test_load_network_rebuilds_the_net_from_the_run_alone(tmp_path: Path) -> None:
    run = _run(tmp_path)
    net, config = _mpn()
    folder = _save(run, 3, net, config)
    write_pointer(run.best, folder, step=3, val_loss=0.5)
    name, module, stage_cfg = load_network(run.root, "best")
    assert name == "mpn" and not module.training and stage_cfg == {"train": {"size": SIZE}}
    assert tensor_digest(module.state_dict()) == tensor_digest(net.state_dict())


def test_errors_name_the_file_and_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(InputNotFoundError, match="no run directory"):
        load_network(tmp_path / "nowhere")
    run = _run(tmp_path)
    with pytest.raises(CheckpointError, match=r"best: missing .*no validation has run yet"):
        load_network(run.root, "best")
    net, config = _mpn()
    folder = _save(run, 1, net, config)
    model_pt = folder / MODEL_FILE
    data = model_pt.read_bytes()
    model_pt.write_bytes(data[: len(data) // 2])                  # truncated (killed copy, full disk, …)
    with pytest.raises(CheckpointError, match=r"model\.pt: [\d,]+ bytes, the checkpoint wrote [\d,]+ \(truncated"):
        load_network(run.root, "latest")
    model_pt.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))       # same size, altered
    with pytest.raises(CheckpointError, match="sha256 differs"):
        load_network(run.root, "latest")
    meta = json.loads((folder / "meta.json").read_text())
    meta["files"][MODEL_FILE]["bytes"] = len(data) // 2           # record and file agree, the bytes do not load
    model_pt.write_bytes(data[: len(data) // 2])
    meta["files"][MODEL_FILE]["sha256"] = hashlib.sha256(model_pt.read_bytes()).hexdigest()
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="not a loadable checkpoint"):
        load_network(run.root, "latest")
    meta["files"].pop(MODEL_FILE)                                 # no record: not read at all (its size unbounded)
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"model\.pt: not listed in meta\.json"):
        load_network(run.root, "latest")


def test_another_network_or_size_is_refused_in_one_line(tmp_path: Path) -> None:
    from pipelines.common.checkpoint import load_model_state

    run = _run(tmp_path)
    dpn = models.build("dpn", models.DPNConfig(encoder=models.EncoderConfig(image_size=SIZE)))
    folder = _save(run, 1, dpn, dpn.cfg.to_dict(), network="dpn")
    payload = load_payload(folder, MODEL_FILE)
    net, config = _mpn()
    with pytest.raises(CheckpointError, match=r"model\.pt: holds a dpn for 32×32 px images, expected a mpn"):
        load_model_state(net, payload, folder / MODEL_FILE, network="mpn", config=config)
    small, small_cfg = _mpn(64)
    folder = _save(run, 2, small, small_cfg)
    with pytest.raises(CheckpointError, match=r"another shape: it holds a mpn for 64×64 px images, this run builds "
                                              r"a mpn for 32×32 px images"):
        load_model_state(net, load_payload(folder, MODEL_FILE), folder / MODEL_FILE, network="mpn", config=config)


def test_disk_full_keeps_the_previous_checkpoint(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = _run(tmp_path)
    net, config = _mpn()
    first = _save(run, 1, net, config)

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("pipelines.common.checkpoint._write_file", full)
    with pytest.raises(CheckpointError, match=r"step-0000002: cannot save the checkpoint of step 2: no space left on "
                                              r"device; the previous checkpoint step-0000001 is intact"):
        _save(run, 2, net, config)
    assert read_pointer(run, "latest") == first and not run.step_dir(2).exists()
    assert sorted(p.name for p in run.checkpoints.iterdir()) == ["step-0000001"]
    load_network(run.root, "latest")


def test_pruning_keeps_newest_best_and_what_others_wrote(tmp_path: Path) -> None:
    run = _run(tmp_path)
    net, config = _mpn()
    for step in (1, 2, 3, 4):
        _save(run, step, net, config)
    other = _save(run, 5, net, config, run_id="someone-else")
    (run.checkpoints / "notes").mkdir()
    removed = prune_checkpoints(run, keep=1, run_id="r1", protect=(run.step_dir(2),))
    assert sorted(p.name for p in removed) == ["step-0000001", "step-0000003"]
    assert sorted(p.name for p in run.checkpoints.iterdir()) == ["notes", "step-0000002", "step-0000004", other.name]
