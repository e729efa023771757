"""Tests for models/ensemble.py: every combination, frozen MPN/DPN, precomputed latents, input checks."""

from __future__ import annotations

import json

import pytest
import torch

from models.apn import APNConfig
from models.brn import BRNConfig
from models.dpn import DPNConfig
from models.encoder import EncoderConfig
from models.ensemble import EMBEDDINGS, Ensemble, EnsembleConfig
from models.merge import MERGE_KINDS
from models.mpn import MPNConfig

SIZE, T, S, B = 64, 3, 6, 4  # px, frames, ego-state size, batch
COMBOS = [(False, False), (True, False), (False, True), (True, True)]  # (use_mpn, use_dpn)


def _cfg(use_mpn: bool = True, use_dpn: bool = True, merge_kind: str = "conv", brn_frames: int = 1) -> EnsembleConfig:
    enc = EncoderConfig(image_size=SIZE)
    return EnsembleConfig(
        use_mpn=use_mpn,
        use_dpn=use_dpn,
        merge_kind=merge_kind,
        mpn=MPNConfig(encoder=enc, ego_dim=S),
        dpn=DPNConfig(encoder=enc),
        brn=BRNConfig(frames=brn_frames, stem_channels=16, widths=(32, 64, 128, 256)),  # small for speed
        apn=APNConfig(fc_sizes=(64,)),
    )


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, T, 1, SIZE, SIZE, generator=g)  # (B, T, C, H, W)
    ego = torch.randn(B, T, S, generator=g)  # (B, T, S)
    return images, ego, torch.tensor([0, 1, 2, 3])


@pytest.mark.parametrize(("use_mpn", "use_dpn"), COMBOS)
def test_every_combination_smoke(use_mpn: bool, use_dpn: bool) -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg(use_mpn, use_dpn))
    images, ego, command = _inputs()
    images.requires_grad_(True)
    out = ens(images, ego, command)
    names = ens.embedding_names
    assert names == tuple(n for n in EMBEDDINGS if n in names)  # fixed stacking order
    assert len(names) == 1 + 2 * use_mpn + use_dpn
    assert out["waypoints"].shape == (B, 2, 2) and out["alpha"].shape == (B, 128)
    assert out["embeddings"].shape == (B, len(names), 128)
    for p, name in enumerate(names):
        torch.testing.assert_close(out["embeddings"][:, p], out[name])
    assert all(torch.isfinite(v).all() for v in out.values())
    out["waypoints"].sum().backward()
    assert images.grad is not None and images.grad.abs().sum() > 0  # through the BRN
    for frozen in (ens.mpn, ens.dpn):
        if frozen is not None:
            assert all(p.grad is None and not p.requires_grad for p in frozen.parameters())
    assert all(p.grad is not None for p in ens.trainable_parameters())


@pytest.mark.parametrize("kind", MERGE_KINDS)
def test_every_merge_kind(kind: str) -> None:
    ens = Ensemble(_cfg(True, True, kind))
    images, ego, command = _inputs()
    out = ens(images, ego, command)
    assert out["alpha"].shape == (B, 128) and torch.isfinite(out["waypoints"]).all()
    assert ens.merge.cfg.num_embeddings == 4


def test_frozen_networks_unchanged_by_an_optimiser_step() -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg(True, True))
    ens.train()
    assert ens.brn.training and ens.apn.training
    assert not ens.mpn.training and not ens.dpn.training
    assert all(not m.training for m in ens.mpn.modules()) and all(not m.training for m in ens.dpn.modules())
    frozen_before = {k: v.clone() for k, v in {**_prefixed(ens.mpn, "mpn"), **_prefixed(ens.dpn, "dpn")}.items()}
    brn_before = {k: v.clone() for k, v in ens.brn.state_dict().items()}
    opt = torch.optim.AdamW(ens.parameters(), lr=1e-2, weight_decay=0.1)  # all parameters, on purpose
    images, ego, command = _inputs()
    for _ in range(2):
        opt.zero_grad()
        ens(images, ego, command)["waypoints"].square().mean().backward()
        opt.step()
    for key, value in {**_prefixed(ens.mpn, "mpn"), **_prefixed(ens.dpn, "dpn")}.items():
        torch.testing.assert_close(value, frozen_before[key], rtol=0, atol=0, msg=key)  # weights and BN stats
    brn_after = ens.brn.state_dict()
    assert any(not torch.equal(brn_after[k], v) for k, v in brn_before.items() if "running_mean" not in k)
    assert not torch.equal(brn_after["bn1.running_mean"], brn_before["bn1.running_mean"])  # BRN does train


def _prefixed(module: torch.nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v for k, v in module.state_dict().items()}  # parameters and buffers (BN stats)


@pytest.mark.parametrize(("use_mpn", "use_dpn"), COMBOS[1:])
def test_precomputed_latents_give_the_same_result(use_mpn: bool, use_dpn: bool) -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg(use_mpn, use_dpn, "attention")).eval()
    images, ego, command = _inputs()
    from_images = ens(images, ego, command)
    given: dict[str, torch.Tensor] = {"images": images}
    if use_mpn:
        given.update(ens.mpn.embed(images, ego))
    if use_dpn:
        given["dpn_latent"] = ens.dpn.embed(images[:, -1])
    from_cache = ens(given, None, command)  # no ego needed once the MPN latents are given
    for key in from_images:
        torch.testing.assert_close(from_cache[key], from_images[key], rtol=0, atol=0, msg=key)
    half = {k: (v.half() if k != "images" else v) for k, v in given.items()}  # the cache stores fp16
    from_half = ens(half, None, command)
    assert from_half["waypoints"].dtype == torch.float32
    torch.testing.assert_close(from_half["waypoints"], from_images["waypoints"], rtol=1e-2, atol=1e-2)


def test_brn_stacks_the_last_frames_as_channels() -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg(False, False, brn_frames=2)).eval()
    assert ens.cfg.brn_frames == 2 and ens.brn.conv1.in_channels == 2
    images, ego, command = _inputs()
    eta = ens.embed(images)["eta"]
    changed_first = images.clone()
    changed_first[:, 0] = 0.0  # frame t−2: not among the BRN's last 2 frames
    torch.testing.assert_close(ens.embed(changed_first)["eta"], eta, rtol=0, atol=0)
    changed_second = images.clone()
    changed_second[:, 1] = 0.0  # frame t−1: read
    assert not torch.allclose(ens.embed(changed_second)["eta"], eta)


def test_changing_one_command_changes_only_that_sample() -> None:
    ens = Ensemble(_cfg(True, False)).eval()
    images, ego, command = _inputs()
    before = ens(images, ego, command)["waypoints"]
    after = ens(images, ego, torch.tensor([0, 1, 0, 3]))["waypoints"]
    torch.testing.assert_close(after[[0, 1, 3]], before[[0, 1, 3]], rtol=0, atol=0)
    assert not torch.allclose(after[2], before[2])


@pytest.mark.parametrize(
    ("use_mpn", "use_dpn", "given", "ego", "message"),
    [
        (False, True, {"latent_t": 0}, False,
         r"unexpected input\(s\) \['latent_t'\] for embeddings \['eta', 'dpn_latent'\]"),
        (True, False, {"latent_t": 0}, True,
         "give both precomputed MPN latents 'latent_t' and 'latent_next', or neither"),
        (True, False, {}, False, r"the MPN latents are not precomputed, so ego \(B, T, S\) is required"),
        (True, True, {"dpn_latent": torch.zeros(B, 64)}, True, r"dpn_latent must have shape \(4, 128\), got \(4, 64\)"),
    ],
)
def test_bad_inputs_are_named(use_mpn: bool, use_dpn: bool, given: dict, ego: bool, message: str) -> None:
    ens = Ensemble(_cfg(use_mpn, use_dpn)).eval()
    images, ego_state, command = _inputs()
    given = {k: (torch.zeros(B, 128) if isinstance(v, int) else v) for k, v in given.items()}
    with pytest.raises(ValueError, match=message):
        ens({"images": images, **given}, ego_state if ego else None, command)


def test_images_shape_is_checked() -> None:
    ens = Ensemble(_cfg(False, False, brn_frames=2))
    with pytest.raises(ValueError, match=r"images must have shape \(B, T ≥ 2, 1, H, W\), got \(4, 1, 1, 64, 64\)"):
        ens(torch.zeros(B, 1, 1, SIZE, SIZE), None, torch.zeros(B, dtype=torch.long))
    with pytest.raises(ValueError, match="the input dict needs 'images'"):
        ens({}, None, torch.zeros(B, dtype=torch.long))


def test_config_checks_name_the_option() -> None:
    with pytest.raises(ValueError, match="EnsembleConfig.brn.embed_dim: every embedding must have the APN's width "
                                         "apn.in_dim = 128"):
        EnsembleConfig(brn=BRNConfig(embed_dim=64))
    with pytest.raises(ValueError, match="EnsembleConfig.mpn.encoder.latent_dim"):
        EnsembleConfig(mpn=MPNConfig(encoder=EncoderConfig(image_size=SIZE, latent_dim=32)))
    EnsembleConfig(use_mpn=False, mpn=MPNConfig(encoder=EncoderConfig(image_size=SIZE, latent_dim=32)))  # unused: ok
    with pytest.raises(ValueError, match="EnsembleConfig.dpn.encoder: the MPN and DPN read the same images"):
        EnsembleConfig(dpn=DPNConfig(encoder=EncoderConfig(image_size=SIZE)))
    with pytest.raises(ValueError, match="EnsembleConfig.mpn.encoder.in_channels: the encoder reads frames of "
                                         "image_channels = 1 channel"):
        EnsembleConfig(mpn=MPNConfig(encoder=EncoderConfig(in_channels=3)))
    with pytest.raises(ValueError, match=r"EnsembleConfig.brn.frame_channels: the BRN stacks frames of "
                                         r"image_channels = 3 channel\(s\), got 1"):
        enc = EncoderConfig(image_size=SIZE, in_channels=3)
        EnsembleConfig(image_channels=3, mpn=MPNConfig(encoder=enc), dpn=DPNConfig(encoder=enc),
                       brn=BRNConfig(frames=3))
    with pytest.raises(ValueError, match="EnsembleConfig.merge_kind: expected one of conv, convex, stack, attention"):
        EnsembleConfig(merge_kind="max")
    with pytest.raises(ValueError, match=r"EnsembleConfig.merge_\*: MergeConfig.stack_hidden: expected two"):
        EnsembleConfig(merge_kind="stack", merge_stack_hidden=(0, 5))
    with pytest.raises(ValueError, match="EnsembleConfig.apn: expected APNConfig or a dict of its fields, got int"):
        EnsembleConfig(apn=3)


def test_config_round_trips_through_json() -> None:
    cfg = _cfg(True, False, "stack", brn_frames=3)
    cfg.merge_stack_hidden = (300, 200)
    back = EnsembleConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.to_dict() == cfg.to_dict()
    assert back.brn_frames == 3 and back.brn.in_channels == 3
    assert back.merge_config().stack_widths() == (384, 300, 200, 128)
