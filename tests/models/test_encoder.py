"""Tests for models/encoder.py: the stage rule, shapes, gradients and config validation."""

from __future__ import annotations

import json

import pytest
import torch
from hypothesis import given, settings, strategies as st

from models.encoder import Decoder, Encoder, EncoderConfig


@pytest.mark.parametrize(
    ("kwargs", "stages", "bottleneck"),
    [
        ({}, (2, 4, 8, 16, 32, 64), (4, 4)),
        ({"image_size": 64}, (8, 16, 32, 64), (4, 4)),
        ({"image_size": 32}, (16, 32, 64), (4, 4)),
        ({"image_size": 96}, (8, 16, 32, 64), (6, 6)),
        ({"height": 64, "width": 128}, (8, 16, 32, 64), (4, 8)),
        ({"image_size": 64, "channels": (16, 16, 16, 32, 32, 64)}, (16, 32, 32, 64), (4, 4)),
    ],
)
def test_stage_rule(kwargs, stages, bottleneck):
    cfg = EncoderConfig(**kwargs)
    assert cfg.stage_channels == stages
    assert cfg.bottleneck_hw == bottleneck
    assert len(Encoder(cfg).stages) == len(stages)


@pytest.mark.parametrize(
    ("kwargs", "out_channels", "activation"),
    [
        ({"image_size": 64}, None, "sigmoid"),
        ({"image_size": 64, "in_channels": 3}, 23, "none"),
        ({"height": 32, "width": 64, "latent_dim": 16}, 2, "none"),
    ],
)
def test_autoencoder_smoke(kwargs, out_channels, activation):
    cfg = EncoderConfig(**kwargs)
    enc, dec = Encoder(cfg), Decoder(cfg, out_channels=out_channels, final_activation=activation)
    x = torch.rand(2, cfg.in_channels, *cfg.image_hw, requires_grad=True)
    z = enc(x)
    y = dec(z)
    assert z.shape == (2, cfg.latent_dim)
    assert y.shape == (2, out_channels or cfg.in_channels, *cfg.image_hw)
    assert torch.isfinite(z).all() and torch.isfinite(y).all()
    if activation == "sigmoid":
        assert y.min() >= 0 and y.max() <= 1
    else:
        assert y.min() < 0  # raw logits, no squashing
    y.square().mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_latent_depends_on_every_image_region():
    # the latent convolution covers the whole bottleneck map: a change in any corner moves the latent
    cfg = EncoderConfig(image_size=64)
    enc = Encoder(cfg).eval()
    x = torch.rand(1, 1, 64, 64)
    for r, c in [(0, 0), (0, 63), (63, 0), (63, 63)]:
        y = x.clone()
        y[0, 0, r, c] += 1.0
        assert not torch.allclose(enc(x), enc(y))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"image_size": 0}, "EncoderConfig.image_size must be a positive int"),
        ({"latent_dim": -1}, "EncoderConfig.latent_dim must be a positive int"),
        ({"image_size": 4}, "EncoderConfig.image_size: the input (4×4 px) must be at least"),
        ({"image_size": 100}, "EncoderConfig.image_size: height 100 and width 100 px must both be divisible by 2**4"),
        ({"image_size": 512}, "EncoderConfig.channels: a 512×512 px input needs 7 stages"),
        ({"channels": ()}, "EncoderConfig.channels must be a non-empty tuple"),
        ({"height": 64, "width": 72}, "height 64 and width 72 px must both be divisible by 2**4 = 16"),
    ],
)
def test_config_errors(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("*", r"\*")):
        EncoderConfig(**kwargs)


def test_encoder_rejects_images_of_another_size():
    with pytest.raises(ValueError, match=r"Encoder: images must have shape \(B, 1, 64, 64\), got \(2, 1, 128, 128\)"):
        Encoder(EncoderConfig(image_size=64))(torch.rand(2, 1, 128, 128))


def test_decoder_rejects_unknown_activation():
    with pytest.raises(ValueError, match="Decoder.final_activation must be one of"):
        Decoder(EncoderConfig(image_size=64), final_activation="tanh")


def test_config_dict_round_trip():
    cfg = EncoderConfig(image_size=64, in_channels=3, channels=(16, 16, 16, 32, 32, 64))
    back = EncoderConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    with pytest.raises(ValueError, match=r"EncoderConfig: unknown option\(s\) \['size'\]"):
        EncoderConfig.from_dict({"size": 64})


@settings(max_examples=30, deadline=None)
@given(h=st.integers(1, 160), w=st.integers(1, 160), bottleneck=st.integers(1, 8))
def test_any_accepted_size_round_trips_its_shape(h, w, bottleneck):
    # property: the config either rejects the size with a named option, or the decoder mirrors it exactly
    try:
        cfg = EncoderConfig(height=h, width=w, latent_dim=8, bottleneck_size=bottleneck, channels=(4,) * 8)
    except ValueError as e:
        assert str(e).startswith("EncoderConfig.")
        return
    x = torch.rand(2, 1, h, w)  # batch 2: train-mode batch norm needs > 1 value per channel at a 1×1 bottleneck
    assert Decoder(cfg)(Encoder(cfg)(x)).shape == x.shape
    assert bottleneck <= min(cfg.bottleneck_hw) < 2 * bottleneck
