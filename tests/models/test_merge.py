"""Tests for models/merge.py: every merge kind, the convex constraint, and the analysis accessors."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings, strategies as st

from models.merge import MERGE_KINDS, Merge, MergeConfig

D = 16  # a small latent keeps the tests fast; the default (128) is exercised by the registry summary


@pytest.mark.parametrize("p", [1, 2, 4])
@pytest.mark.parametrize("kind", MERGE_KINDS)
def test_merge_smoke(kind: str, p: int) -> None:
    torch.manual_seed(0)
    merge = Merge(MergeConfig(kind=kind, num_embeddings=p, dim=D))
    x = torch.randn(3, p, D, requires_grad=True)  # (B, P, D)
    alpha = merge(x)
    assert alpha.shape == (3, D)
    assert torch.isfinite(alpha).all()
    alpha.square().sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(param.grad is not None for param in merge.parameters())


@pytest.mark.parametrize("kind", MERGE_KINDS)
def test_one_embedding_is_passed_through_unchanged(kind: str) -> None:
    merge = Merge(MergeConfig(kind=kind, num_embeddings=1, dim=D))
    assert list(merge.parameters()) == []  # nothing to merge, nothing to learn
    x = torch.randn(3, 1, D)
    torch.testing.assert_close(merge(x), x[:, 0], rtol=0, atol=0)
    if kind in ("conv", "convex"):
        torch.testing.assert_close(merge.mixing_weights(), torch.ones(1))
    if kind == "attention":
        with pytest.raises(ValueError, match="with one embedding the merge is the identity"):
            merge.attention_map()


def test_conv_starts_as_mean_and_is_a_weighted_sum() -> None:
    merge = Merge(MergeConfig(kind="conv", num_embeddings=3, dim=D))
    x = torch.randn(2, 3, D)
    torch.testing.assert_close(merge(x), x.mean(dim=1))
    with torch.no_grad():
        merge.body.conv.weight.copy_(torch.tensor([2.0, -1.0, 0.5]).view(1, 1, 1, 3))
        merge.body.conv.bias.fill_(0.25)
    expected = 2.0 * x[:, 0] - 1.0 * x[:, 1] + 0.5 * x[:, 2] + 0.25
    torch.testing.assert_close(merge(x), expected)
    torch.testing.assert_close(merge.mixing_weights(), torch.tensor([2.0, -1.0, 0.5]))


def test_convex_weights_stay_on_simplex_after_optimiser_steps() -> None:
    torch.manual_seed(0)
    merge = Merge(MergeConfig(kind="convex", num_embeddings=4, dim=D))
    opt = torch.optim.SGD(merge.parameters(), lr=5.0)
    x = torch.randn(8, 4, D)
    target = 3.0 * x[:, 2] - 2.0 * x[:, 0]  # outside the convex hull: pushes the weights to the boundary
    start = merge.mixing_weights()
    for _ in range(30):
        opt.zero_grad()
        (merge(x) - target).square().mean().backward()
        opt.step()
    w = merge.mixing_weights()
    assert not torch.allclose(w, start)  # the optimiser did move them
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(), torch.tensor(1.0))
    assert int(w.argmax()) == 2  # the embedding the target loads on most
    torch.testing.assert_close(merge(x), torch.einsum("p,bpd->bd", w, x))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-80.0, 80.0), min_size=2, max_size=4))  # P = 1 has no logits: the identity
def test_convex_weights_are_on_the_simplex_for_any_logits(logits: list[float]) -> None:
    merge = Merge(MergeConfig(kind="convex", num_embeddings=len(logits), dim=4))
    with torch.no_grad():
        merge.body.logits.copy_(torch.tensor(logits))
    w = merge.mixing_weights()
    assert torch.isfinite(w).all() and (w >= 0).all()
    assert abs(float(w.sum()) - 1.0) < 1e-5


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(MERGE_KINDS), st.integers(1, 4), st.integers(1, 5))
def test_every_kind_maps_b_p_d_to_b_d(kind: str, p: int, b: int) -> None:
    merge = Merge(MergeConfig(kind=kind, num_embeddings=p, dim=8))
    assert merge(torch.randn(b, p, 8)).shape == (b, 8)


def test_stack_widths_decrease_to_dim() -> None:
    assert MergeConfig(kind="stack", num_embeddings=4, dim=128).stack_widths() == (512, 384, 256, 128)
    assert MergeConfig(kind="stack", num_embeddings=2, dim=128, stack_hidden=(200, 150)).stack_widths() == (
        256, 200, 150, 128)
    merge = Merge(MergeConfig(kind="stack", num_embeddings=4, dim=128))
    linears = [m for m in merge.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(512, 384), (384, 256), (256, 128)]


def test_attention_map_rows_sum_to_one_and_match_output() -> None:
    torch.manual_seed(0)
    merge = Merge(MergeConfig(kind="attention", num_embeddings=3, dim=D))
    x = torch.randn(5, 3, D)
    alpha = merge(x)
    attn = merge.attention_map()
    assert attn.shape == (5, 3, 3)
    assert (attn >= 0).all()
    torch.testing.assert_close(attn.sum(-1), torch.ones(5, 3))
    v = merge.body.value(x)  # (B, P, D)
    torch.testing.assert_close(alpha, (attn @ v).mean(dim=1))


def test_accessors_refuse_the_wrong_kind() -> None:
    with pytest.raises(ValueError, match="only the conv and convex merges"):
        Merge(MergeConfig(kind="stack", num_embeddings=2, dim=D)).mixing_weights()
    with pytest.raises(ValueError, match="only the attention merge"):
        Merge(MergeConfig(kind="conv", num_embeddings=2, dim=D)).attention_map()
    with pytest.raises(ValueError, match="no forward pass has run yet"):
        Merge(MergeConfig(kind="attention", num_embeddings=2, dim=D)).attention_map()


def test_wrong_input_shape_is_named() -> None:
    merge = Merge(MergeConfig(kind="conv", num_embeddings=2, dim=D))
    with pytest.raises(ValueError, match=r"expected embeddings of shape \(B, 2, 16\), got \(4, 3, 16\)"):
        merge(torch.zeros(4, 3, D))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kind": "sum"}, "MergeConfig.kind: expected one of conv, convex, stack, attention, got 'sum'"),
        ({"num_embeddings": 0}, "MergeConfig.num_embeddings: expected 1..4"),
        ({"num_embeddings": 5}, "MergeConfig.num_embeddings: expected 1..4"),
        ({"dim": 0}, "MergeConfig.dim must be a positive int, got 0"),
        ({"stack_hidden": (10,)}, "MergeConfig.stack_hidden: expected two positive widths"),
        ({"attention_dim": 0}, "MergeConfig.attention_dim must be a positive int, got 0"),
    ],
)
def test_config_errors_name_the_option(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        MergeConfig(**kwargs)


def test_config_round_trips_through_dict() -> None:
    cfg = MergeConfig(kind="stack", num_embeddings=3, dim=32, stack_hidden=(80, 48))
    assert MergeConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['kinds'\]"):
        MergeConfig.from_dict({"kinds": "conv"})
