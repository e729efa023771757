"""Tests for models/brn.py: the paper's layer table, shapes, gradients, config validation."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from models.brn import BRN, Bottleneck, BRNConfig


@pytest.mark.parametrize(
    ("kwargs", "batch", "size"),
    [({}, 2, 64), ({"frame_channels": 3}, 2, 64), ({"frames": 3}, 2, 64), ({"frames": 2, "frame_channels": 3,
                                                                            "embed_dim": 32}, 1, 40)],
)
def test_brn_smoke(kwargs, batch, size):
    model = BRN(BRNConfig(**kwargs))
    x = torch.rand(batch, model.cfg.in_channels, size, size, requires_grad=True)
    eta = model(x)
    assert eta.shape == (batch, model.cfg.embed_dim)
    assert torch.isfinite(eta).all()
    eta.square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_layer_table_matches_the_paper():
    model = BRN(BRNConfig())
    assert (model.conv1.kernel_size, model.conv1.stride, model.conv1.out_channels) == ((7, 7), (2, 2), 64)
    assert (model.maxpool.kernel_size, model.maxpool.stride) == (3, 2)
    shapes = []
    x = model.maxpool(model.relu(model.bn1(model.conv1(torch.rand(1, 1, 64, 64)))))
    assert x.shape == (1, 64, 16, 16)
    for stage in model.stages:
        assert len(stage) == 1 and isinstance(stage[0], Bottleneck)
        x = stage(x)
        shapes.append(tuple(x.shape[1:]))
    assert shapes == [(256, 16, 16), (512, 8, 8), (1024, 4, 4), (2048, 2, 2)]
    assert (model.fc.in_features, model.fc.out_features) == (2048, 128)


def test_zero_init_residual_makes_blocks_start_as_identity():
    model = BRN(BRNConfig(zero_init_residual=True)).eval()
    block = model.stages[1][0]
    assert block.bn3.weight.abs().sum() == 0
    x = torch.rand(1, 256, 8, 8)
    assert torch.allclose(block(x), torch.relu(block.downsample(x)))


def test_deeper_stages_stack_blocks():
    model = BRN(BRNConfig(blocks=(2, 1, 1, 3)))
    assert [len(s) for s in model.stages] == [2, 1, 1, 3]
    assert model.stages[0][1].downsample is None  # same shape: identity shortcut
    assert model(torch.rand(2, 1, 64, 64)).shape == (2, 128)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"frames": 0}, "BRNConfig.frames must be a positive int, got 0"),
        ({"frame_channels": 1.0}, "BRNConfig.frame_channels must be a positive int, got 1.0"),
        ({"widths": ()}, r"BRNConfig.widths must name at least one stage"),
        ({"widths": (256, 510, 1024, 2048)}, "BRNConfig.widths: every width must be divisible by expansion 4, got 510"),
        ({"blocks": (1, 1)}, r"BRNConfig.blocks must have one count per stage \(4 widths\)"),
        ({"blocks": (1, 0, 1, 1)}, "BRNConfig.blocks must be a positive int"),
    ],
)
def test_config_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        BRNConfig(**kwargs)


def test_wrong_channels_are_named():
    with pytest.raises(ValueError, match=r"BRN: input must have shape \(B, 3, H, W\) \(3 frame\(s\) × 1 channel\(s\) "
                                         r"stacked as channels\), got \(2, 1, 64, 64\)"):
        BRN(BRNConfig(frames=3))(torch.rand(2, 1, 64, 64))


def test_frames_set_the_stem_width():
    cfg = BRNConfig(frames=3, frame_channels=3)
    assert cfg.in_channels == 9
    assert BRN(cfg).conv1.in_channels == 9
    assert BRNConfig().in_channels == 1  # default: one grayscale frame, as the authors' code


def test_config_dict_round_trip():
    cfg = BRNConfig(frames=3, frame_channels=3, blocks=(1, 2, 1, 1))
    d = cfg.to_dict()
    assert "in_channels" not in d and (d["frames"], d["frame_channels"]) == (3, 3)  # derived, not stored twice
    back = BRNConfig.from_dict(json.loads(json.dumps(d)))
    assert back == cfg and back.to_dict() == d
    with pytest.raises(ValueError, match=r"BRNConfig: unknown option\(s\) \['in_channels'\]"):
        BRNConfig.from_dict({"in_channels": 3})


def test_brn_fits_a_batch():
    # a network that cannot learn fails: regress 4 random targets from 4 fixed images
    model = BRN(BRNConfig(widths=(64, 128, 256, 512), embed_dim=8))
    x, y = torch.rand(4, 1, 32, 32), torch.randn(4, 8)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    first = None
    for _ in range(40):
        loss = nn.functional.mse_loss(model(x), y)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.1 * first
