"""The Direct Perception Network: encoder → δ_t, decoder → segmentation logits, heads on δ_t → lead distance and light.

Same encoder/decoder shape as the MPN, the decoder ending in 23 channels (CARLA semantic tags 0–22) with no
activation before the cross-entropy; two small heads on the latent δ_t classify the lead-vehicle distance
(5 bins: 0–10, 10–20, 20–30, 30–40, 40–100 m, no lead vehicle = farthest) and the traffic light (0 red/yellow,
1 green or none). Loss = weighted sum of the three cross-entropies; targets equal to ``IGNORE_INDEX`` (−100,
torch ``cross_entropy``'s default and the loader's fill for an absent label) are masked out. Trained offline,
then frozen.

Shape legend: B batch, C channels, H, W, D latent, K classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from models._config import check_non_negative, check_positive_int, dataclass_from_dict, sub_config
from models.encoder import Decoder, Encoder, EncoderConfig

__all__ = ["DPNConfig", "DPN", "IGNORE_INDEX"]

#: Target value that masks a pixel / sample out of a cross-entropy: torch ``cross_entropy``'s default, and the
#: value the loader writes for an absent class label (kept equal to ``datakit`` by a test there, not imported).
IGNORE_INDEX = -100

_HEADS = ("seg", "lead", "light")


@dataclass
class DPNConfig:
    """DPN shape and loss weights."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)  # shared autoencoder shape (D = latent_dim)
    num_seg_classes: int = 23  # CARLA semantic tags 0–22
    num_lead_classes: int = 5  # lead-distance bins 0–10, 10–20, 20–30, 30–40, 40–100 m
    num_light_classes: int = 2  # 0 red/yellow, 1 green or none
    head_hidden: int = 64  # width of the hidden layer of the lead / light heads
    seg_weight: float = 1.0  # weight of the segmentation cross-entropy in the total
    lead_weight: float = 1.0  # weight of the lead-distance cross-entropy
    light_weight: float = 1.0  # weight of the traffic-light cross-entropy
    seg_class_weights: tuple[float, ...] | None = None  # per-class CE weights (num_seg_classes), None = uniform
    lead_class_weights: tuple[float, ...] | None = None  # per-class CE weights (num_lead_classes)
    light_class_weights: tuple[float, ...] | None = None  # per-class CE weights (num_light_classes)

    def __post_init__(self) -> None:
        self.encoder = sub_config("DPNConfig", "encoder", self.encoder, EncoderConfig)
        check_positive_int("DPNConfig", "head_hidden", self.head_hidden)
        for head in _HEADS:
            n = getattr(self, f"num_{head}_classes")
            check_positive_int("DPNConfig", f"num_{head}_classes", n)
            if n < 2:
                raise ValueError(f"DPNConfig.num_{head}_classes must be at least 2, got {n}")
            check_non_negative("DPNConfig", f"{head}_weight", getattr(self, f"{head}_weight"))
            name = f"{head}_class_weights"
            cw = getattr(self, name)
            if cw is None:
                continue
            cw = tuple(float(v) for v in cw)
            if len(cw) != n:
                raise ValueError(f"DPNConfig.{name} must have num_{head}_classes = {n} entries, got {len(cw)}")
            if not all(math.isfinite(v) and v >= 0 for v in cw) or sum(cw) <= 0:
                raise ValueError(f"DPNConfig.{name} must be finite, ≥ 0 and not all zero, got {cw}")
            setattr(self, name, cw)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json."""
        d = {name: getattr(self, name) for name in self.__dataclass_fields__}
        d["encoder"] = self.encoder.to_dict()
        for head in _HEADS:
            cw = d[f"{head}_class_weights"]
            d[f"{head}_class_weights"] = None if cw is None else list(cw)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DPNConfig":
        """Inverse of `to_dict`."""
        return dataclass_from_dict(cls, d)


def _head(d_in: int, hidden: int, k: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, k))


def _masked_ce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Weighted-mean cross-entropy ignoring `IGNORE_INDEX`; 0 (still in the graph) when no target counts.

    Same value as ``F.cross_entropy(..., reduction="mean")``, which would give NaN when every target is masked.
    """
    per = F.cross_entropy(logits, target, weight=weight, ignore_index=IGNORE_INDEX, reduction="none")  # (B, ...)
    valid = (target != IGNORE_INDEX).to(per.dtype)  # (B, ...)
    if weight is not None:
        valid = valid * weight[target.clamp(min=0)]  # (B, ...) weight of each target's class
    return per.sum() / valid.sum().clamp(min=torch.finfo(per.dtype).tiny)


class DPN(nn.Module):
    """Image (B, C, H, W) → latent δ (B, D), segmentation logits (B, 23, H, W), lead (B, 5) and light (B, 2) logits."""

    def __init__(self, cfg: DPNConfig) -> None:
        super().__init__()
        self.cfg = cfg
        enc = cfg.encoder
        self.encoder = Encoder(enc)
        self.decoder = Decoder(enc, out_channels=cfg.num_seg_classes, final_activation="none")
        self.lead_head = _head(enc.latent_dim, cfg.head_hidden, cfg.num_lead_classes)
        self.light_head = _head(enc.latent_dim, cfg.head_hidden, cfg.num_light_classes)
        for head in _HEADS:
            cw = getattr(cfg, f"{head}_class_weights")
            self.register_buffer(f"{head}_class_weights", None if cw is None else torch.tensor(cw), persistent=False)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Run the DPN.

        Args:
            image: (B, C, H, W) in [0, 1].

        Returns:
            ``latent`` (B, D) δ_t, ``seg_logits`` (B, K_seg, H, W), ``lead_logits`` (B, K_lead),
            ``light_logits`` (B, K_light); raw logits, no softmax.
        """
        enc = self.cfg.encoder
        expected = (enc.in_channels, *enc.image_hw)
        if image.dim() != 4 or tuple(image.shape[1:]) != expected:
            raise ValueError(f"DPN: image must have shape (B, {', '.join(map(str, expected))}), "
                             f"got {tuple(image.shape)}")
        delta = self.encoder(image)  # (B, D)
        return {
            "latent": delta,
            "seg_logits": self.decoder(delta),  # (B, K_seg, H, W)
            "lead_logits": self.lead_head(delta),  # (B, K_lead)
            "light_logits": self.light_head(delta),  # (B, K_light)
        }

    @torch.no_grad()
    def embed(self, image: torch.Tensor) -> torch.Tensor:
        """The cacheable embedding δ_t (B, D) of images (B, C, H, W): encoder only, no gradients."""
        return self.encoder(image)

    def loss(
        self, out: dict[str, torch.Tensor], seg: torch.Tensor, lead: torch.Tensor, light: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Weighted sum of the three cross-entropies; targets equal to ``IGNORE_INDEX`` (−100) are ignored.

        Args:
            out: the dict `forward` returned.
            seg: (B, H, W) long semantic tags in 0..K_seg−1 or ``IGNORE_INDEX``.
            lead: (B,) long lead-distance bins in 0..K_lead−1 or ``IGNORE_INDEX``.
            light: (B,) long traffic-light classes in 0..K_light−1 or ``IGNORE_INDEX``.

        Returns:
            ``total``, ``seg``, ``lead``, ``light`` (unweighted cross-entropies), scalars.

        Raises:
            ValueError: a target has the wrong shape, or a value that is neither a class 0..K−1 nor
                ``IGNORE_INDEX`` (e.g. −1, this package's former ignore value), listing the values found.
        """
        targets = {"seg": seg, "lead": lead, "light": light}
        losses = {}
        for head in _HEADS:
            logits, target = out[f"{head}_logits"], targets[head]
            k = logits.shape[1]
            expected = (logits.shape[0], *logits.shape[2:])  # logits (B, K, ...) -> target (B, ...)
            if tuple(target.shape) != expected:
                raise ValueError(f"DPN.loss: {head} target must have shape {expected}, got {tuple(target.shape)}")
            bad = target[((target < 0) | (target >= k)) & (target != IGNORE_INDEX)]  # (n_bad,)
            if bad.numel():
                values = bad.unique().tolist()
                raise ValueError(
                    f"DPN.loss: {head} target classes must be in 0..{k - 1} (or {IGNORE_INDEX} to ignore), "
                    f"got {bad.numel()} other value(s): {values[:5]}{' …' if len(values) > 5 else ''}"
                )
            losses[head] = _masked_ce(logits, target.long(), getattr(self, f"{head}_class_weights"))
        total = sum(getattr(self.cfg, f"{head}_weight") * losses[head] for head in _HEADS)
        return {"total": total, **losses}
