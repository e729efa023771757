"""The seam between data and networks: a real Loader batch through every network's forward, loss and backward."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import models
from datakit.load import IGNORE_INDEX as LOADER_IGNORE, Loader
from pipelines.common.adapter import (
    FRONT,
    dpn_inputs,
    dpn_loader_config,
    mpn_inputs,
    mpn_loader_config,
    policy_inputs,
    policy_loader_config,
)
from tests.pipelines.conftest import SIZE

BATCH = 8


def test_one_ignore_value_for_absent_labels() -> None:
    assert models.IGNORE_INDEX == LOADER_IGNORE == -100 == torch.nn.CrossEntropyLoss().ignore_index


def _first(cfg) -> dict:
    return next(iter(Loader(cfg)))


def _encoder_cfg() -> models.EncoderConfig:
    return models.EncoderConfig(image_size=SIZE)


def _run(name: str, dataset: Path) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Forward + loss of network ``name`` on a real batch; returns (loss, inputs that should get gradients)."""
    opts = dict(batch_size=BATCH, shuffle=False)
    if name in ("encoder", "decoder", "brn", "merge", "apn"):
        x = policy_inputs(_first(policy_loader_config(dataset, "train", SIZE, **opts)))
        image = x["images"][:, -1].requires_grad_()             # (B, 1, H, W)
        if name == "encoder":
            return models.build("encoder", _encoder_cfg())(image).square().mean(), [image]
        if name == "decoder":
            enc, dec = models.build("encoder", _encoder_cfg()), models.build("decoder", _encoder_cfg())
            return (dec(enc(image)) - image).abs().mean(), [image]            # reconstruction L1
        eta = models.build("brn", models.BRNConfig())(image)                 # (B, D)
        if name == "brn":
            return eta.square().mean(), [image]
        if name == "merge":
            stack = torch.stack([eta, eta.flip(0)], dim=1)                   # (B, P=2, D)
            alpha = models.build("merge", models.MergeConfig(num_embeddings=2))(stack)
            return alpha.square().mean(), [image]
        apn = models.build("apn", models.APNConfig())
        out = apn(eta, x["command"])
        return apn.loss(out, x["waypoints"], x["valid"])["total"], [image]
    if name == "mpn":
        x = mpn_inputs(_first(mpn_loader_config(dataset, "train", SIZE, history=3, **opts)))
        frames = x["frames"].requires_grad_()
        net = models.build("mpn", models.MPNConfig(encoder=_encoder_cfg()))
        return net.loss(net(frames, x["ego"]), x["next_frames"])["total"], [frames]
    if name == "dpn":
        batch = _first(dpn_loader_config(dataset, "train", SIZE, **opts))
        x = dpn_inputs(batch)
        assert (x["lead"] == -100).any() and (x["light"] == -100).any(), "the batch must hold absent labels"
        assert x["seg"].shape == (BATCH, SIZE, SIZE) and int(x["seg"].max()) < 23
        image = x["image"].requires_grad_()
        net = models.build("dpn", models.DPNConfig(encoder=_encoder_cfg()))
        return net.loss(net(image), x["seg"], x["lead"], x["light"])["total"], [image]
    if name == "ensemble":
        x = policy_inputs(_first(policy_loader_config(dataset, "train", SIZE, history=2, **opts)))
        images = x["images"].requires_grad_()
        enc = _encoder_cfg()
        cfg = models.EnsembleConfig(mpn=models.MPNConfig(encoder=enc), dpn=models.DPNConfig(encoder=enc))
        net = models.build("ensemble", cfg)
        out = net(images, x["ego"], x["command"])
        return net.apn.loss(out, x["waypoints"], x["valid"])["total"], [images]
    raise AssertionError(f"no adapter test for network {name!r}")


@pytest.mark.parametrize("name", [n for n in models.NETWORKS if n != "pid"])
def test_real_batch_through_forward_loss_backward(name: str, tiny_dataset: Path) -> None:
    torch.manual_seed(0)
    loss, leaves = _run(name, tiny_dataset)
    assert loss.ndim == 0 and torch.isfinite(loss), f"{name}: loss {loss}"
    loss.backward()
    for leaf in leaves:
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all() and leaf.grad.abs().sum() > 0, \
            f"{name}: no gradient reached the input"


def test_pid_takes_the_apn_waypoints(tiny_dataset: Path) -> None:
    """The PID (numpy, not a torch module) steers towards real target waypoints of a batch; every branch's targets
    come along, the commanded branch's equal to the frame's waypoints."""
    x = policy_inputs(_first(policy_loader_config(tiny_dataset, "train", SIZE, batch_size=BATCH, shuffle=False)))
    rows = torch.arange(len(x["command"]))
    assert x["branch_waypoints"].shape == (BATCH, 4, 2, 2) and x["branch_valid"].shape == (BATCH, 4, 2)
    mine = x["branch_valid"][rows, x["command"]]
    assert torch.equal(mine, x["valid"])
    assert torch.equal(x["branch_waypoints"][rows, x["command"]][mine], x["waypoints"][mine])
    pid = models.build("pid")
    for wp, ok in zip(x["waypoints"].numpy(), x["valid"].numpy()):
        if ok.all():
            steer, throttle, brake = pid.step(wp, speed=0.0, target_speed=3.0, pose=(0.0, 0.0, 0.0))
            assert -1 <= steer <= 1 and throttle > 0 and brake == 0
            break
    else:
        pytest.fail("no frame with valid waypoints in the batch")


def test_images_are_gray_unit_range_and_windows_line_up(tiny_dataset: Path) -> None:
    batch = _first(mpn_loader_config(tiny_dataset, "train", SIZE, history=3, frame_skip=2, batch_size=4,
                                     shuffle=False))
    x = mpn_inputs(batch)
    assert x["frames"].shape == x["next_frames"].shape == (4, 3, 1, SIZE, SIZE)
    assert x["frames"].dtype == torch.float32 and 0 <= float(x["frames"].min()) and float(x["frames"].max()) <= 1
    assert torch.equal(x["frames"][:, 1:], x["next_frames"][:, :-1])       # each frame's next is the next input
    assert (batch["frame"].diff(dim=1) == 2).all()
    assert x["ego"].shape == (4, 3, 6) and batch[FRONT].dtype == torch.uint8
