"""Tests for models/mpn.py: output shapes, the MS-SSIM rule, the loss, and that the MPN learns."""

from __future__ import annotations

import json

import pytest
import torch
from hypothesis import given, settings, strategies as st
from pytorch_msssim import ms_ssim, ssim

from models.encoder import EncoderConfig
from models.mpn import MPN, MPNConfig, msssim_settings


def _mpn(size: int = 64, **kwargs) -> MPN:
    return MPN(MPNConfig(encoder=EncoderConfig(image_size=size), **kwargs))


@pytest.mark.parametrize(("batch", "steps", "latent_weight"), [(2, 3, 0.0), (1, 2, 0.5)])
def test_mpn_smoke(batch, steps, latent_weight):
    model = _mpn(latent_weight=latent_weight)
    frames = torch.rand(batch, steps, 1, 64, 64, requires_grad=True)
    ego = torch.randn(batch, steps, 6, requires_grad=True)
    out = model(frames, ego)
    shapes = {k: tuple(v.shape) for k, v in out.items()}
    assert shapes == {
        "latent_t": (batch, 128),
        "latent_next": (batch, 128),
        "recon_next": (batch, steps, 1, 64, 64),
        "latents": (batch, steps, 128),
        "latents_next": (batch, steps, 128),
    }
    assert all(torch.isfinite(v).all() for v in out.values())
    assert torch.equal(out["latent_t"], out["latents"][:, -1])
    losses = model.loss(out, torch.rand(batch, steps, 1, 64, 64))
    assert set(losses) == {"total", "msssim", "latent"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in losses.values())
    assert torch.allclose(losses["total"], losses["msssim"] + latent_weight * losses["latent"])
    losses["total"].backward()
    for x in (frames, ego):
        assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_prediction_is_causal():
    # ℓ_{i+1|i} may depend on frames ≤ i only: changing the last frame leaves earlier predictions unchanged
    model = _mpn().eval()
    frames, ego = torch.rand(1, 3, 1, 64, 64), torch.randn(1, 3, 6)
    changed = frames.clone()
    changed[:, -1] = torch.rand(1, 1, 64, 64)
    a, b = model(frames, ego), model(changed, ego)
    assert torch.allclose(a["latents_next"][:, :2], b["latents_next"][:, :2])
    assert not torch.allclose(a["latent_next"], b["latent_next"])
    # the ego state of frame i is fused into the GRU input of step i: it moves ℓ_{j+1|j} for j ≥ i only
    ego_changed = ego.clone()
    ego_changed[:, 1] += 1.0
    c = model(frames, ego_changed)
    assert torch.equal(a["latents"], c["latents"])  # the encoder does not see the ego state
    assert torch.allclose(a["latents_next"][:, :1], c["latents_next"][:, :1])
    assert not torch.allclose(a["latents_next"][:, 1], c["latents_next"][:, 1])
    assert not torch.allclose(a["latents_next"][:, 2], c["latents_next"][:, 2])  # carried by the GRU state


def test_embed_matches_forward_without_gradients():
    model = _mpn().eval()
    frames, ego = torch.rand(2, 3, 1, 64, 64), torch.randn(2, 3, 6)
    out, emb = model(frames, ego), model.embed(frames, ego)
    assert set(emb) == {"latent_t", "latent_next"}
    for key in emb:
        assert torch.allclose(emb[key], out[key]) and not emb[key].requires_grad
    assert torch.allclose(model.encode(frames[:, 0]), out["latents"][:, 0])


@pytest.mark.parametrize(
    ("size", "expected"),
    [(256, (11, 5)), (128, (7, 5)), (64, (3, 5)), (48, (3, 5)), (40, (3, 4)), (32, (11, 1)), (16, (11, 1))],
)
def test_msssim_rule(size, expected):
    assert msssim_settings(size, size) == expected
    assert MPNConfig(encoder=EncoderConfig(image_size=size)).msssim == expected


@settings(max_examples=30, deadline=None)
@given(h=st.integers(8, 300), w=st.integers(8, 300))
def test_msssim_rule_always_satisfies_pytorch_msssim(h, w):
    # property: whatever the size, the resolved settings run in pytorch-msssim and score identical images 1
    window, levels = msssim_settings(h, w)
    x = torch.rand(1, 1, h, w)
    if levels == 1:
        score = ssim(x, x, data_range=1.0, win_size=window)
    else:
        score = ms_ssim(x, x, data_range=1.0, win_size=window, weights=[1.0 / levels] * levels)
    assert torch.isclose(score, torch.tensor(1.0), atol=1e-4)


@pytest.mark.parametrize("size", [64, 32])
def test_loss_is_zero_for_a_perfect_prediction(size):
    model = _mpn(size)
    frames, ego = torch.rand(2, 2, 1, size, size), torch.randn(2, 2, 6)
    out = model(frames, ego)
    target = torch.rand(2, 2, 1, size, size)
    wrong = model.loss(out, target)["msssim"]
    perfect = model.loss({**out, "recon_next": target}, target)["msssim"]
    assert perfect.abs() < 1e-4 and wrong > 0.1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"ego_dim": 0}, "MPNConfig.ego_dim must be a positive int"),
        ({"latent_weight": -1.0}, "MPNConfig.latent_weight must be a finite number ≥ 0"),
        ({"latent_weight": float("nan")}, "MPNConfig.latent_weight must be a finite number ≥ 0"),
        ({"msssim_window": 4}, "MPNConfig.msssim_window must be odd"),
        ({"msssim_window": 11, "msssim_levels": 5}, r"MPNConfig.msssim_levels must be in 1..1 for 64×64 px"),
        ({"msssim_levels": 6}, r"MPNConfig.msssim_levels must be in 1..5"),
        ({"encoder": "big"}, "MPNConfig.encoder: expected EncoderConfig or a dict of its fields, got str"),
    ],
)
def test_config_errors(kwargs, message):
    kwargs.setdefault("encoder", EncoderConfig(image_size=64))
    with pytest.raises(ValueError, match=message):
        MPNConfig(**kwargs)


def test_input_shape_errors():
    model = _mpn()
    with pytest.raises(ValueError, match=r"MPN: frames must have shape \(B, T, 1, 64, 64\), got \(2, 1, 64, 64\)"):
        model(torch.rand(2, 1, 64, 64), torch.rand(2, 1, 6))
    with pytest.raises(ValueError, match=r"MPN: ego must have shape \(B, T, 6\)"):
        model(torch.rand(2, 3, 1, 64, 64), torch.rand(2, 3, 4))
    with pytest.raises(ValueError, match=r"MPN: training with ego_norm .* needs B·T ≥ 2 frames, got 1"):
        model(torch.rand(1, 1, 1, 64, 64), torch.rand(1, 1, 6))
    assert model.eval()(torch.rand(1, 1, 1, 64, 64), torch.rand(1, 1, 6))["latent_next"].shape == (1, 128)
    model.train()
    out = model(torch.rand(1, 2, 1, 64, 64), torch.rand(1, 2, 6))
    with pytest.raises(ValueError, match=r"MPN.loss: next_frames must have shape \(1, 2, 1, 64, 64\)"):
        model.loss(out, torch.rand(1, 3, 1, 64, 64))


def test_config_dict_round_trip():
    cfg = MPNConfig(encoder=EncoderConfig(image_size=64), latent_weight=0.1, msssim_levels=3)
    assert MPNConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_mpn_learns_to_predict_the_next_frame(moving_sequences):
    # two sequences of a square moving with different velocities; the MPN must clearly reduce 1 − MS-SSIM and
    # beat both baselines that ignore the dynamics: copying the current frame, and the best sequence-blind
    # prediction (the mean over the sequences of each next frame)
    seqs, ego = moving_sequences(num=2, steps=4)
    frames, next_frames, ego = seqs[:, :-1], seqs[:, 1:], ego[:, :-1]  # (B, 3, 1, 64, 64), (B, 3, 6)
    model = _mpn(latent_weight=0.1)

    def score(recon: torch.Tensor) -> float:
        out = {"recon_next": recon.contiguous(), "latents_next": torch.zeros(2, 3, 128)}
        return model.loss(out, next_frames)["msssim"].item()

    copy_baseline = score(frames)
    blind_baseline = score(next_frames.mean(0, keepdim=True).expand_as(next_frames))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    history = []
    for _ in range(100):
        losses = model.loss(model(frames, ego), next_frames)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        history.append(losses["msssim"].item())
    assert all(torch.isfinite(torch.tensor(history)))
    first, last = sum(history[:3]) / 3, sum(history[-3:]) / 3
    assert last < 0.5 * first, f"1 − MS-SSIM went from {first:.3f} to {last:.3f}"
    assert last < min(copy_baseline, blind_baseline), (last, copy_baseline, blind_baseline)


def test_a_residual_mpn_starts_at_copying_the_last_frame() -> None:
    """With ``residual`` the decoder predicts the change: before training, frame i + 1 = frame i."""
    torch.manual_seed(0)
    net = MPN(MPNConfig(encoder=EncoderConfig(image_size=32), residual=True)).eval()
    frames = torch.rand(2, 3, 1, 32, 32)
    out = net(frames, torch.zeros(2, 3, 6))
    torch.testing.assert_close(out["recon_next"], frames.clamp(1e-3, 1 - 1e-3), rtol=0, atol=1e-6)
    out["recon_next"].sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.decoder.parameters())   # it can learn
