"""Tests for models/dpn.py: output shapes, masked and weighted losses, and that the DPN learns its classes."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F

import models
from models.dpn import DPN, IGNORE_INDEX, DPNConfig
from models.encoder import EncoderConfig


def _dpn(size: int = 64, in_channels: int = 1, **kwargs) -> DPN:
    return DPN(DPNConfig(encoder=EncoderConfig(image_size=size, in_channels=in_channels), **kwargs))


@pytest.mark.parametrize(("batch", "size", "in_channels"), [(2, 64, 1), (3, 32, 3)])
def test_dpn_smoke(batch, size, in_channels):
    model = _dpn(size, in_channels)
    image = torch.rand(batch, in_channels, size, size, requires_grad=True)
    out = model(image)
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "latent": (batch, 128),
        "seg_logits": (batch, 23, size, size),
        "lead_logits": (batch, 5),
        "light_logits": (batch, 2),
    }
    assert all(torch.isfinite(v).all() for v in out.values())
    seg = torch.randint(0, 23, (batch, size, size))
    seg[:, : size // 4] = IGNORE_INDEX  # a band of unlabelled pixels
    losses = model.loss(out, seg, torch.randint(0, 5, (batch,)), torch.randint(0, 2, (batch,)))
    assert set(losses) == {"total", "seg", "lead", "light"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    assert image.grad is not None and torch.isfinite(image.grad).all() and image.grad.abs().sum() > 0


def test_loss_matches_weighted_cross_entropies():
    model = _dpn(seg_weight=0.5, lead_weight=2.0, light_weight=0.0, lead_class_weights=(1, 2, 3, 4, 5))
    out = model(torch.rand(4, 1, 64, 64))
    seg = torch.randint(0, 23, (4, 64, 64))
    seg[0] = IGNORE_INDEX  # a fully masked image
    lead, light = torch.tensor([0, IGNORE_INDEX, 3, 4]), torch.tensor([1, 0, IGNORE_INDEX, 1])
    losses = model.loss(out, seg, lead, light)
    # torch's own default ignore_index is the same value, so the plain calls are the reference
    expected_seg = F.cross_entropy(out["seg_logits"], seg)
    expected_lead = F.cross_entropy(out["lead_logits"], lead, weight=torch.arange(1.0, 6.0))
    expected_light = F.cross_entropy(out["light_logits"], light)
    assert torch.allclose(losses["seg"], expected_seg)
    assert torch.allclose(losses["lead"], expected_lead)
    assert torch.allclose(losses["light"], expected_light)
    assert torch.allclose(losses["total"], 0.5 * expected_seg + 2.0 * expected_lead)


def test_fully_masked_targets_give_zero_not_nan():
    model = _dpn()
    out = model(torch.rand(2, 1, 64, 64))
    absent = torch.full((2,), IGNORE_INDEX)
    losses = model.loss(out, torch.full((2, 64, 64), IGNORE_INDEX), absent, absent)
    assert all(v.item() == 0.0 for v in losses.values())
    losses["total"].backward()  # still attached to the graph


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("lead", r"DPN.loss: lead target classes must be in 0..4 \(or -100 to ignore\), got 1 other value\(s\): \[5\]"),
        ("light", r"DPN.loss: light target must have shape \(2,\), got \(3,\)"),
        # −1, the old ignore value, is refused rather than silently read as a class or a crash in cross_entropy
        ("seg", r"DPN.loss: seg target classes must be in 0..22 \(or -100 to ignore\), got 192 other value\(s\): "
                r"\[-101, -1\]"),
    ],
)
def test_bad_targets_are_named(target, message):
    model = _dpn()
    out = model(torch.rand(2, 1, 64, 64))
    targets = {"seg": torch.zeros(2, 64, 64, dtype=torch.long), "lead": torch.zeros(2, dtype=torch.long),
               "light": torch.zeros(2, dtype=torch.long)}
    seg = torch.zeros(2, 64, 64, dtype=torch.long).index_fill_(2, torch.tensor([5]), -1)  # column 5: −1
    seg[0, :, 6] = IGNORE_INDEX - 1  # and one column below the ignore value
    seg[1, :, 7] = IGNORE_INDEX  # the ignore value itself is fine
    targets[target] = {"lead": torch.tensor([0, 5]), "light": torch.zeros(3, dtype=torch.long), "seg": seg}[target]
    with pytest.raises(ValueError, match=message):
        model.loss(out, **targets)


def test_wrong_image_shape_is_named():
    with pytest.raises(ValueError, match=r"DPN: image must have shape \(B, 1, 64, 64\), got \(2, 3, 64, 64\)"):
        _dpn()(torch.rand(2, 3, 64, 64))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"num_lead_classes": 1}, "DPNConfig.num_lead_classes must be at least 2"),
        ({"num_seg_classes": 0}, "DPNConfig.num_seg_classes must be a positive int"),
        ({"light_weight": -0.1}, "DPNConfig.light_weight must be a finite number ≥ 0"),
        ({"lead_class_weights": (1.0, 2.0)}, "DPNConfig.lead_class_weights must have num_lead_classes = 5 entries"),
        ({"light_class_weights": (0.0, 0.0)}, "DPNConfig.light_class_weights must be finite, ≥ 0 and not all zero"),
        ({"head_hidden": 0}, "DPNConfig.head_hidden must be a positive int"),
    ],
)
def test_config_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DPNConfig(encoder=EncoderConfig(image_size=64), **kwargs)


def test_ignore_index_is_torchs_default_and_exported():
    assert IGNORE_INDEX == -100 == models.IGNORE_INDEX
    assert torch.nn.CrossEntropyLoss().ignore_index == IGNORE_INDEX


def test_config_dict_round_trip():
    cfg = DPNConfig(encoder=EncoderConfig(image_size=64), light_class_weights=(1.0, 3.0))
    assert DPNConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_dpn_learns_light_and_lead_classes(blob_frames):
    # 8 fixed frames: the blob's row band is the lead class, its colour the light class; after a few hundred
    # steps the frozen (eval-mode) DPN must classify every frame right and segment the blob
    lead = [0, 1, 2, 3, 4, 0, 2, 4]
    light = [0, 1, 1, 0, 1, 1, 0, 0]
    images, seg = blob_frames(lead, light, size=32)
    lead_t, light_t = torch.tensor(lead), torch.tensor(light)
    model = _dpn(size=32, in_channels=3)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(150):
        losses = model.loss(model(images), seg, lead_t, light_t)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(images)
    assert out["lead_logits"].argmax(1).tolist() == lead
    assert out["light_logits"].argmax(1).tolist() == light
    blob = seg > 0
    pred = out["seg_logits"].argmax(1)
    assert (pred[blob] == seg[blob]).float().mean() > 0.8 and (pred[~blob] == 0).float().mean() > 0.95
