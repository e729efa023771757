"""Merging of the P stacked embeddings (ℓ_t, ℓ_{t+1}, η_t, δ_t) into one α_t: conv, convex, stack, attention."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from models._config import check_positive_int, dataclass_from_dict

__all__ = ["MERGE_KINDS", "MergeConfig", "Merge"]

# Shape legend: B batch, P embeddings, D latent width.

MERGE_KINDS: tuple[str, ...] = ("conv", "convex", "stack", "attention")
_MAX_EMBEDDINGS = 4  # ℓ_t, ℓ_{t+1}, η_t, δ_t


@dataclass
class MergeConfig:
    """How the P embeddings are merged into α_t (paper, "Merging").

    ``conv``: a 1×P convolution across the stacked embeddings, α = Σ_p w_p e_p + b, w unconstrained;
    initialised to the mean (w_p = 1/P, b = 0). ``convex``: α = Σ_p w_p e_p with w = softmax(θ), θ ∈ R^P
    learned (initialised to 0, i.e. the mean), so w_p ≥ 0 and Σ w_p = 1 hold exactly for any θ the
    optimiser reaches, no projection step needed; there is no bias, which would leave the convex hull.
    ``stack``: concatenate to (B, P·D), then three FC layers of decreasing width down to D.
    ``attention``: single-head self-attention across the P embeddings (learned W_Q, W_K, W_V), then the
    mean over P.

    With one embedding (P = 1, the BRN-only policy) there is nothing to merge: every kind is the identity
    α_t = e_1, with no parameters. So the BRN-only policy is the same network whatever the kind (the paper
    reports one BRN row for both merges), and it gets no extra capacity a one-embedding "merge" would add
    (a learned scale and bias for ``conv``, W_V for ``attention``, three FC layers for ``stack``).
    """

    kind: str = "conv"  # one of MERGE_KINDS
    num_embeddings: int = 4  # P, 1..4
    dim: int = 128  # D, width of every embedding and of α_t
    # stack: widths of the first two FC layers; None = evenly spaced between P·D and D (512, 384, 256 → 128 at P=4)
    stack_hidden: tuple[int, int] | None = None
    attention_dim: int | None = None  # attention: width of the queries/keys; None = D

    def __post_init__(self) -> None:
        if self.kind not in MERGE_KINDS:
            raise ValueError(f"MergeConfig.kind: expected one of {', '.join(MERGE_KINDS)}, got {self.kind!r}")
        p = self.num_embeddings
        if isinstance(p, bool) or not isinstance(p, int) or not 1 <= p <= _MAX_EMBEDDINGS:
            raise ValueError(
                f"MergeConfig.num_embeddings: expected 1..{_MAX_EMBEDDINGS} (ℓ_t, ℓ_t+1, η_t, δ_t), "
                f"got {self.num_embeddings}"
            )
        check_positive_int("MergeConfig", "dim", self.dim)
        if self.stack_hidden is not None:
            self.stack_hidden = tuple(int(w) for w in self.stack_hidden)  # type: ignore[assignment]
            if len(self.stack_hidden) != 2 or min(self.stack_hidden) < 1:
                raise ValueError(
                    f"MergeConfig.stack_hidden: expected two positive widths, got {self.stack_hidden}"
                )
        if self.attention_dim is not None:
            check_positive_int("MergeConfig", "attention_dim", self.attention_dim)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json."""
        d = asdict(self)
        d["stack_hidden"] = None if self.stack_hidden is None else list(self.stack_hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MergeConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        return dataclass_from_dict(cls, d)

    def stack_widths(self) -> tuple[int, int, int, int]:
        """Input and output widths of the three ``stack`` FC layers: (P·D, h1, h2, D)."""
        first, last = self.num_embeddings * self.dim, self.dim
        if self.stack_hidden is not None:
            return (first, *self.stack_hidden, last)
        step = (first - last) / 3
        return (first, round(first - step), round(first - 2 * step), last)


# ---- blocks ------------------------------------------------------------------------------------


class _OneEmbedding(nn.Module):
    """P = 1: α = e_1, whatever the kind (nothing to merge, nothing to learn)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0]  # (B, 1, D) -> (B, D)


class _ConvMerge(nn.Module):
    """α = Σ_p w_p e_p + b as a 1×P convolution over the (D, P) stack, shared across D."""

    def __init__(self, num_embeddings: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(1, 1, kernel_size=(1, num_embeddings), bias=True)
        with torch.no_grad():  # start as the mean of the embeddings
            self.conv.weight.fill_(1.0 / num_embeddings)
            self.conv.bias.zero_()

    def weights(self) -> torch.Tensor:
        return self.conv.weight.reshape(-1)  # (P,)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.transpose(1, 2).unsqueeze(1)  # (B, 1, D, P)
        return self.conv(x).flatten(1)  # (B, 1, D, 1) -> (B, D)


class _ConvexMerge(nn.Module):
    """α = Σ_p softmax(θ)_p e_p: mixing weights on the probability simplex by construction."""

    def __init__(self, num_embeddings: int) -> None:
        super().__init__()
        self.logits = nn.Parameter(torch.zeros(num_embeddings))  # θ, (P,)

    def weights(self) -> torch.Tensor:
        return torch.softmax(self.logits, dim=0)  # (P,)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("p,bpd->bd", self.weights(), x)  # (B, D)


class _StackMerge(nn.Module):
    """Concatenate the P embeddings and reduce with three FC layers (ReLU between, linear output)."""

    def __init__(self, widths: tuple[int, int, int, int]) -> None:
        super().__init__()
        w0, w1, w2, w3 = widths
        self.mlp = nn.Sequential(
            nn.Linear(w0, w1), nn.ReLU(inplace=True), nn.Linear(w1, w2), nn.ReLU(inplace=True), nn.Linear(w2, w3)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x.flatten(1))  # (B, P·D) -> (B, D)


class _AttentionMerge(nn.Module):
    """Scaled dot-product self-attention across the P embeddings, then the mean over P."""

    def __init__(self, dim: int, attention_dim: int) -> None:
        super().__init__()
        self.query = nn.Linear(dim, attention_dim, bias=False)  # W_Q
        self.key = nn.Linear(dim, attention_dim, bias=False)  # W_K
        self.value = nn.Linear(dim, dim, bias=False)  # W_V
        self.scale = 1.0 / math.sqrt(attention_dim)
        self.last_attention: torch.Tensor | None = None  # (B, P, P), detached, rows sum to 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.query(x), self.key(x), self.value(x)  # (B, P, A), (B, P, A), (B, P, D)
        attn = torch.softmax(q @ k.transpose(1, 2) * self.scale, dim=-1)  # (B, P, P)
        self.last_attention = attn.detach()
        return (attn @ v).mean(dim=1)  # (B, P, D) -> (B, D)


# ---- network -----------------------------------------------------------------------------------


class Merge(nn.Module):
    """Merge stacked embeddings (B, P, D) into α_t (B, D) with the configured kind."""

    def __init__(self, cfg: MergeConfig) -> None:
        super().__init__()
        self.cfg = cfg
        p, d = cfg.num_embeddings, cfg.dim
        if p == 1:
            self.body: nn.Module = _OneEmbedding()
        elif cfg.kind == "conv":
            self.body = _ConvMerge(p)
        elif cfg.kind == "convex":
            self.body = _ConvexMerge(p)
        elif cfg.kind == "stack":
            self.body = _StackMerge(cfg.stack_widths())
        else:
            self.body = _AttentionMerge(d, cfg.attention_dim or d)

    def forward(self, embeddings: torch.Tensor) -> torch.Tensor:
        """Merge the embeddings.

        Args:
            embeddings: (B, P, D) stacked embeddings, in the order the ensemble fixes (ℓ_t, ℓ_t+1, η_t, δ_t).

        Returns:
            α_t, (B, D).

        Raises:
            ValueError: ``embeddings`` is not (B, P, D) with the configured P and D.
        """
        p, d = self.cfg.num_embeddings, self.cfg.dim
        if embeddings.ndim != 3 or tuple(embeddings.shape[1:]) != (p, d):
            raise ValueError(
                f"Merge({self.cfg.kind}): expected embeddings of shape (B, {p}, {d}), got {tuple(embeddings.shape)}"
            )
        return self.body(embeddings)

    def mixing_weights(self) -> torch.Tensor:
        """The learned per-embedding weights w (P,), for analysis (``conv`` and ``convex`` only; [1] at P = 1).

        Raises:
            ValueError: the merge kind has no per-embedding weights (``stack``, ``attention``).
        """
        if self.cfg.kind not in ("conv", "convex"):
            raise ValueError(
                f"Merge.mixing_weights: only the conv and convex merges have per-embedding weights, "
                f"this one is {self.cfg.kind!r} (use attention_map() for attention)"
            )
        if isinstance(self.body, _OneEmbedding):
            return torch.ones(1)
        return self.body.weights().detach().clone()

    def attention_map(self) -> torch.Tensor:
        """The attention map (B, P, P) of the last forward pass (``attention`` only); rows sum to 1.

        Raises:
            ValueError: the merge kind is not ``attention``, P = 1 (the identity, no attention), or no
                forward pass has run yet.
        """
        if self.cfg.kind != "attention":
            raise ValueError(f"Merge.attention_map: only the attention merge has one, this one is {self.cfg.kind!r}")
        if not isinstance(self.body, _AttentionMerge):
            raise ValueError("Merge.attention_map: with one embedding the merge is the identity, there is no attention")
        if self.body.last_attention is None:
            raise ValueError("Merge.attention_map: no forward pass has run yet")
        return self.body.last_attention
