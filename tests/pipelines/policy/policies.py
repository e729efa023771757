"""Policy runs in the run-directory format of ``datakit train-apn`` without its sources (for the tests whose
subject is not training: any combination, window, size or head, in a second or two).

``make_policy_run`` writes ``RUN/config.json`` as ``pipelines/train/apn.py`` does (stage ``train-apn``,
``config.train.size``, ``combo``, ``merge``, ``brn_frames``, ``frame_skip``, ``sources.window``, ``model``, the
dataset's identity) and one checkpoint holding the ``ensemble`` with ``best`` and ``latest`` pointing at it,
untrained or trained a few steps through the policy loader. Real ``train-apn`` runs are the
``tests/pipelines/conftest.py`` fixtures (``policy_run``: MPN + DPN + BRN from caches).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

import models
from models import APNConfig, EnsembleConfig, MPNConfig
from models.encoder import EncoderConfig
from pipelines.common.adapter import policy_inputs, policy_loader_config
from pipelines.common.checkpoint import save_checkpoint, write_pointer
from pipelines.common.rundir import RunDir, prepare_run_dir
from pipelines.train.config import TrainConfig

SIZE = 32


def make_policy_run(dataset: Path, out: Path, combo: str = "brn", size: int = SIZE, history: int = 1,
                    frame_skip: int = 1, steps: int = 0, speed_head: bool = True, seed: int = 0,
                    config_size: int | None = None, network: str = "ensemble", **overrides: Any) -> Path:
    """Write a policy run directory; ``steps`` > 0 trains the ensemble that many Adam steps first.

    ``config_size`` writes another ``train.size`` into config.json than the network was built for (a
    checkpoint of another image size); ``network`` other than ``ensemble`` writes that network instead.
    """
    torch.manual_seed(seed)
    if network == "ensemble":
        cfg: Any = EnsembleConfig.for_combo(combo, image_size=size, apn=APNConfig(speed_head=speed_head), **overrides)
    else:
        cfg = MPNConfig(encoder=EncoderConfig(image_size=size))     # e.g. a train-mpn run's network
    net = models.build(network, cfg)
    if steps and network == "ensemble":
        _train(net, dataset, size, history, frame_skip, steps)
    train = TrainConfig(dataset=str(dataset), out=str(out), size=config_size or size, epochs=1, workers=0)
    stage = {"train": train.to_dict(), "combo": combo, "merge": "conv", "brn_frames": cfg.brn.frames if
             network == "ensemble" else 1, "frame_skip": frame_skip,
             "sources": {"window": {"history": history, "frame_skip": frame_skip}},
             "model": cfg.to_dict() if network == "ensemble" else None}
    doc = prepare_run_dir(out, stage="train-apn", config=stage, dataset=str(dataset), resume=False,
                          overwrite=False, world_size=1, mutable=())
    run = RunDir(out)
    step = max(steps, 1)
    folder = save_checkpoint(run, step=step, model={"network": network, "config": cfg.to_dict(),
                                                    "state_dict": net.state_dict()},
                             trainer={"step": step}, meta={"run_id": doc["run_id"], "stage": "train-apn",
                                                           "network": network, "epoch": 0, "world_size": 1})
    write_pointer(run.best, folder, step=step, val_loss=1.0)
    return out


def _train(net: torch.nn.Module, dataset: Path, size: int, history: int, frame_skip: int, steps: int) -> None:
    from datakit.load import Loader

    cfg = policy_loader_config(str(dataset), "train", size, history=history, frame_skip=frame_skip, batch_size=8,
                               workers=0, seed=0, shuffle=True, pad_history=True)
    opt = torch.optim.Adam(net.trainable_parameters(), lr=1e-3)
    net.train()
    done = 0
    with Loader(cfg) as loader:
        for batch in loader:
            x = policy_inputs(batch)
            out = net(x["images"], x["ego"], x["command"])
            loss = net.apn.loss(out, x["waypoints"], x["valid"], x["speed"])["total"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            done += 1
            if done >= steps:
                break
    net.eval()


def nominal_camera_copy(run: Path, out: Path) -> Path:
    """A copy of a train-apn run whose recorded front camera is nominal (as a run trained on logs ingested
    without ``--camera-preset`` records it): what ``drive``, the CARLA agent and ``serve-policy`` refuse."""
    import json
    import shutil

    shutil.copytree(run, out)
    doc = json.loads((out / "config.json").read_text())
    cam = doc["config"]["sources"]["inputs"]["camera"]
    cam["mount"] = {"x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    cam["mount_source"] = "nominal"
    (out / "config.json").write_text(json.dumps(doc))
    return out
