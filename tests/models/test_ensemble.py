"""Tests for models/ensemble.py: every combination, frozen MPN/DPN, precomputed latents, the speed head, input
checks, and configs built from a combination's name."""

from __future__ import annotations

import json

import pytest
import torch

from models.apn import APNConfig
from models.brn import BRNConfig
from models.dpn import DPNConfig
from models.encoder import EncoderConfig
from models.ensemble import COMBOS, EMBEDDINGS, Ensemble, EnsembleConfig
from models.merge import MERGE_KINDS
from models.mpn import MPNConfig

SIZE, T, S, B = 64, 3, 6, 4  # px, frames, ego-state size, batch


def _cfg(combo: str = "mpn+dpn+brn", merge_kind: str = "conv", brn_frames: int = 1, **apn: object) -> EnsembleConfig:
    return EnsembleConfig.for_combo(
        combo, merge_kind, image_size=SIZE,
        brn=BRNConfig(frames=brn_frames, stem_channels=16, widths=(32, 64, 128, 256)),  # small for speed
        apn=APNConfig(fc_sizes=(64,), **apn),
    )


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, T, 1, SIZE, SIZE, generator=g)  # (B, T, C, H, W)
    ego = torch.randn(B, T, S, generator=g)  # (B, T, S)
    return images, ego, torch.tensor([0, 1, 2, 3])


@pytest.mark.parametrize("combo", COMBOS)
def test_every_combination_smoke(combo: str) -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg(combo))
    use_mpn, use_dpn = ens.mpn is not None, ens.dpn is not None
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
    ens = Ensemble(_cfg("mpn+dpn+brn", kind))
    images, ego, command = _inputs()
    out = ens(images, ego, command)
    assert out["alpha"].shape == (B, 128) and torch.isfinite(out["waypoints"]).all()
    assert ens.merge.cfg.num_embeddings == 4


def test_frozen_networks_unchanged_by_an_optimiser_step() -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg("mpn+dpn+brn"))
    ens.train()
    assert ens.brn.training and ens.apn.training
    assert not ens.mpn.training and not ens.dpn.training
    assert all(not m.training for m in ens.mpn.modules()) and all(not m.training for m in ens.dpn.modules())
    ens.mpn.train()                                     # switched by hand: the next ens.train() undoes it
    ens.train()
    assert all(not m.training for m in ens.mpn.modules()) and ens.brn.training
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


@pytest.mark.parametrize("combo", COMBOS[1:])
def test_precomputed_latents_give_the_same_result(combo: str) -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg(combo, "attention")).eval()
    use_mpn, use_dpn = ens.mpn is not None, ens.dpn is not None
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
    ens = Ensemble(_cfg("brn", brn_frames=2)).eval()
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
    ens = Ensemble(_cfg("mpn+brn")).eval()
    images, ego, command = _inputs()
    before = ens(images, ego, command)["waypoints"]
    after = ens(images, ego, torch.tensor([0, 1, 0, 3]))["waypoints"]
    torch.testing.assert_close(after[[0, 1, 3]], before[[0, 1, 3]], rtol=0, atol=0)
    assert not torch.allclose(after[2], before[2])


@pytest.mark.parametrize(
    ("combo", "given", "ego", "message"),
    [
        ("dpn+brn", {"latent_t": 0}, False,
         r"unexpected input\(s\) \['latent_t'\] for embeddings \['eta', 'dpn_latent'\]"),
        ("mpn+brn", {"latent_t": 0}, True,
         "give both precomputed MPN latents 'latent_t' and 'latent_next', or neither"),
        ("mpn+brn", {}, False, r"the MPN latents are not precomputed, so ego \(B, T, S\) is required"),
        ("mpn+dpn+brn", {"dpn_latent": torch.zeros(B, 64)}, True,
         r"dpn_latent must have shape \(4, 128\), got \(4, 64\)"),
    ],
)
def test_bad_inputs_are_named(combo: str, given: dict, ego: bool, message: str) -> None:
    ens = Ensemble(_cfg(combo)).eval()
    images, ego_state, command = _inputs()
    given = {k: (torch.zeros(B, 128) if isinstance(v, int) else v) for k, v in given.items()}
    with pytest.raises(ValueError, match=message):
        ens({"images": images, **given}, ego_state if ego else None, command)


def test_images_shape_is_checked() -> None:
    ens = Ensemble(_cfg("brn", brn_frames=2))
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
    cfg = _cfg("mpn+brn", "stack", brn_frames=3)
    cfg.merge_stack_hidden = (300, 200)
    back = EnsembleConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.to_dict() == cfg.to_dict()
    assert back.brn_frames == 3 and back.brn.in_channels == 3
    assert back.merge_config().stack_widths() == (384, 300, 200, 128)


# ---- configs from a combination's name ----------------------------------------------------------------------


@pytest.mark.parametrize("merge", MERGE_KINDS)
@pytest.mark.parametrize(("combo", "embeddings"), [
    ("brn", ("eta",)),
    ("mpn+brn", ("latent_t", "latent_next", "eta")),
    ("dpn+brn", ("eta", "dpn_latent")),
    ("mpn+dpn+brn", ("latent_t", "latent_next", "eta", "dpn_latent")),
])
def test_for_combo_sets_the_networks_and_the_merge(combo: str, embeddings: tuple, merge: str) -> None:
    cfg = EnsembleConfig.for_combo(combo, merge, image_size=SIZE)
    assert cfg.combo == combo and cfg.embeddings == embeddings and cfg.merge_kind == merge
    assert cfg.merge_config().num_embeddings == len(embeddings)
    assert cfg.mpn.encoder.image_hw == cfg.dpn.encoder.image_hw == (SIZE, SIZE)
    assert cfg.brn_frames == 1 and cfg.apn == APNConfig()
    assert EnsembleConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_for_combo_passes_image_channels_frames_and_overrides_on() -> None:
    cfg = EnsembleConfig.for_combo("mpn+dpn+brn", "attention", image_size=32, image_channels=3, brn_frames=2,
                                   apn=APNConfig(speed_head=True), merge_attention_dim=16)
    assert (cfg.mpn.encoder.in_channels, cfg.dpn.encoder.in_channels, cfg.brn.frame_channels) == (3, 3, 3)
    assert cfg.brn_frames == 2 and cfg.brn.in_channels == 6
    assert cfg.apn.speed_head and cfg.merge_config().attention_dim == 16
    assert EnsembleConfig.for_combo("brn", brn=BRNConfig(frames=3)).brn_frames == 3
    assert EnsembleConfig.for_combo("brn") == EnsembleConfig(use_mpn=False, use_dpn=False)  # the defaults: 256 px


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        (("mpn+lidar",), {}, "EnsembleConfig.for_combo: unknown combo 'mpn\\+lidar'; expected one of brn, mpn\\+brn, "
                             "dpn\\+brn, mpn\\+dpn\\+brn"),
        (("brn+mpn",), {}, "unknown combo 'brn\\+mpn'"),
        (("brn", "max"), {}, "EnsembleConfig.for_combo: unknown merge 'max'; expected one of conv, convex, stack, "
                             "attention"),
        (("brn",), {"use_dpn": True}, r"\['use_dpn'\] follow from combo and merge"),
        (("brn",), {"apn_hidden": 3}, r"unknown option\(s\) \['apn_hidden'\]"),
        (("brn",), {"brn_frames": 3, "brn": BRNConfig()}, "give brn_frames or a brn config"),
        (("mpn+dpn+brn",), {"image_size": SIZE, "dpn": DPNConfig(encoder=EncoderConfig(image_size=32))},
         "EnsembleConfig.dpn.encoder: the MPN and DPN read the same images"),
    ],
)
def test_for_combo_errors_name_the_problem(args: tuple, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        EnsembleConfig.for_combo(*args, **kwargs)


def test_brn_only_merge_is_the_identity_for_every_kind() -> None:
    images, ego, command = _inputs()
    outputs, keys = [], []
    for kind in MERGE_KINDS:
        torch.manual_seed(0)
        ens = Ensemble(_cfg("brn", kind)).eval()
        assert ens.merge.cfg.num_embeddings == 1 and sum(p.numel() for p in ens.merge.parameters()) == 0
        out = ens(images, None, command)  # no ego: nothing needs it
        torch.testing.assert_close(out["alpha"], out["eta"], rtol=0, atol=0)
        outputs.append(out["waypoints"])
        keys.append(sorted(ens.state_dict()))
    assert all(k == keys[0] for k in keys)  # one network whatever the kind: the paper's single BRN row
    for waypoints in outputs[1:]:
        torch.testing.assert_close(waypoints, outputs[0], rtol=0, atol=0)


# ---- the speed head ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("combo", ["brn", "mpn+dpn+brn"])
def test_speed_head_runs_and_trains_through_the_ensemble(combo: str) -> None:
    torch.manual_seed(0)
    ens = Ensemble(_cfg(combo, speed_head=True))
    images, ego, command = _inputs()
    out = ens(images, ego, command)
    assert out["speed"].shape == (B,) and torch.isfinite(out["speed"]).all()
    target = torch.tensor([3.0, float("nan"), 5.0, float("nan")])  # the loader writes NaN where speed is absent
    waypoints = torch.zeros(B, 2, 2)
    losses = ens.apn.loss(out, waypoints, None, target)
    assert all(torch.isfinite(v) for v in losses.values())
    expected = (out["speed"][[0, 2]] - target[[0, 2]]).abs().mean()
    torch.testing.assert_close(losses["speed"], expected)
    torch.testing.assert_close(losses["total"], losses["waypoint"] + ens.cfg.apn.speed_weight * expected)
    ens.zero_grad()
    losses["speed"].backward()
    assert all(torch.isfinite(p.grad).all() for p in ens.trainable_parameters() if p.grad is not None)
    assert ens.brn.fc.weight.grad.abs().sum() > 0  # the speed target trains the BRN too


# ---- a frozen BRN: eta precomputed, vectors only -------------------------------------------------------------


def test_frozen_brn_takes_a_precomputed_eta_and_runs_from_vectors_only() -> None:
    torch.manual_seed(0)
    cfg = _cfg("mpn+dpn+brn", speed_head=True)
    cfg.freeze_brn = True
    ens = Ensemble(EnsembleConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))))   # round trip keeps the flag
    assert ens.cfg.freeze_brn and ens.frozen == ("mpn", "dpn", "brn")
    assert set(ens.precomputable) == {"latent_t", "latent_next", "dpn_latent", "eta"}
    ens.train()
    assert not ens.brn.training and ens.apn.training
    assert not any(p.requires_grad for p in ens.brn.parameters())
    trainable = {id(p) for p in ens.trainable_parameters()}
    assert trainable == {id(p) for m in (ens.merge, ens.apn) for p in m.parameters()}
    images, ego, command = _inputs()
    ens.eval()
    from_images = ens(images, ego, command)
    vectors = {name: from_images[name].half() for name in ens.embedding_names}   # as the caches store them
    ens.train()
    from_vectors = ens(vectors, None, command)                                    # no images, no ego
    assert from_vectors["waypoints"].dtype == torch.float32
    torch.testing.assert_close(from_vectors["waypoints"], from_images["waypoints"], rtol=1e-2, atol=1e-2)
    exact = ens({name: from_images[name] for name in ens.embedding_names}, None, command)
    torch.testing.assert_close(exact["waypoints"], from_images["waypoints"], rtol=0, atol=0)
    brn_before = {k: v.clone() for k, v in ens.brn.state_dict().items()}
    opt = torch.optim.Adam(ens.trainable_parameters(), lr=1e-2)
    ens.apn.loss(from_vectors, torch.zeros(B, 2, 2), None, torch.ones(B))["total"].backward()
    opt.step()
    assert all(torch.equal(v, brn_before[k]) for k, v in ens.brn.state_dict().items())
    ens(images, ego, command)                                                     # eta from images: BN stats fixed
    assert all(torch.equal(v, brn_before[k]) for k, v in ens.brn.state_dict().items())


def test_eta_is_refused_from_outside_while_the_brn_trains() -> None:
    ens = Ensemble(_cfg("dpn+brn"))
    images, _, command = _inputs()
    with pytest.raises(ValueError, match=r"unexpected input\(s\) \['eta'\].*precompute it only with freeze_brn"):
        ens({"images": images, "eta": torch.zeros(B, 128)}, None, command)
    with pytest.raises(ValueError, match=r"needs 'images' \(B, T, C, H, W\) to compute \['eta'\]"):
        ens({"dpn_latent": torch.zeros(B, 128)}, None, command)
