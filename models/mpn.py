"""The Mediated Perception Network (KARNet): encoder → ℓ_i, GRU over [ℓ_i, ego_i] → ℓ_{i+1|i}, decoder → frame i+1.

Each of T frames is encoded to ℓ_i; ℓ_i concatenated with that frame's filtered ego state (the Kalman-filter
output computed at ingest) passes a linear layer, a GRU and a linear layer that predict ℓ_{i+1|i}; the decoder
reconstructs frame i+1 from it (with ``residual``: the decoder's output is the change from frame i, in logits, so
an untrained model copies the last frame and training has to beat that). Loss: 1 − MS-SSIM between predicted and
true next frames, plus an optional latent-consistency term. Trained offline, then frozen; `embed` gives the vectors
the embedding cache stores.

MS-SSIM rule (pytorch-msssim needs enough resolution for its scales; see `msssim_settings`):
    s = min(H, W).
    If s > 32: window w = the largest odd w ≤ 11 with (w − 1)·16 < s (pytorch-msssim checks this bound for its
    4 downsamplings whatever the number of levels), levels L = min(5, 1 + floor(log2(s / w))) so the coarsest
    scale is still at least one window wide, weights = the first L of the standard 5 (Wang et al. 2003)
    renormalised to sum 1. 256 px → w 11, L 5 (the library default); 64 px → w 3, L 5.
    If s ≤ 32 no window ≥ 3 passes that check: single-scale SSIM (L = 1) with w = the largest odd ≤ min(11, s).

Shape legend: B batch, T time, C channels, H, W, S ego-state size, D latent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from pytorch_msssim import ms_ssim, ssim
from torch import nn

from models._config import check_non_negative, check_positive_int, dataclass_from_dict, sub_config
from models.encoder import Decoder, Encoder, EncoderConfig

__all__ = ["MPNConfig", "MPN", "msssim_settings", "MSSSIM_WEIGHTS"]

#: Standard MS-SSIM level weights, finest scale first (pytorch-msssim's default).
MSSSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
_MAX_WINDOW = 11  # px, the standard Gaussian window
_LIB_DOWNSAMPLINGS = 4  # pytorch-msssim asserts min side > (win − 1)·2**4 in ms_ssim regardless of the weights


def msssim_settings(height: int, width: int, window: int | None = None, levels: int | None = None) -> tuple[int, int]:
    """Resolve (window, levels) for MS-SSIM at an image size by the module's MS-SSIM rule.

    Args:
        height: image height in px.
        width: image width in px.
        window: Gaussian window in px (odd); None chooses it by the rule.
        levels: number of scales (1 = single-scale SSIM); None chooses it by the rule.

    Returns:
        (window, levels).

    Raises:
        ValueError: an explicit window/levels does not fit the image size (names the option).
    """
    side = min(height, width)
    fits_ms = lambda w: (w - 1) * 2**_LIB_DOWNSAMPLINGS < side  # noqa: E731 — pytorch-msssim's own bound
    if window is None:
        if levels == 1 or not fits_ms(3):
            window = min(_MAX_WINDOW, side if side % 2 else side - 1)
        else:
            window = max(w for w in range(3, _MAX_WINDOW + 1, 2) if fits_ms(w))
    if window < 1 or window % 2 == 0 or window > side:
        raise ValueError(f"MPNConfig.msssim_window must be odd and at most the image side {side} px, got {window}")
    max_levels = 1 if not fits_ms(window) else min(len(MSSSIM_WEIGHTS), 1 + int(math.floor(math.log2(side / window))))
    if levels is None:
        levels = max_levels
    if not 1 <= levels <= max_levels:
        raise ValueError(
            f"MPNConfig.msssim_levels must be in 1..{max_levels} for {height}×{width} px images with a "
            f"{window} px window, got {levels}; use fewer levels or a smaller msssim_window"
        )
    return window, levels


@dataclass
class MPNConfig:
    """MPN (KARNet) shape and loss; the encoder config also fixes the decoder."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)  # shared autoencoder shape (D = latent_dim)
    ego_dim: int = 6  # S, filtered ego state [px, py (m), vx, vy (m/s), cos yaw, sin yaw]
    fusion_dim: int = 128  # width of the linear layer between [ℓ_i, ego_i] and the GRU
    gru_hidden: int = 128  # GRU hidden size
    ego_norm: bool = True  # BatchNorm1d on the ego state so metres and m/s enter at unit scale
    latent_weight: float = 0.0  # weight of the latent-consistency MSE (predicted vs encoded next latent)
    residual: bool = False  # the decoder predicts the change from frame i (in logits) instead of frame i + 1 itself:
    #                         the prediction starts at copying the last frame (KARNet decodes the frame; see
    #                         docs/models.md § MPN)
    msssim_window: int | None = None  # px, Gaussian window; None: chosen from the image size (module docstring)
    msssim_levels: int | None = None  # MS-SSIM scales (1 = plain SSIM); None: chosen from the image size

    def __post_init__(self) -> None:
        self.encoder = sub_config("MPNConfig", "encoder", self.encoder, EncoderConfig)
        check_positive_int("MPNConfig", "ego_dim", self.ego_dim)
        check_positive_int("MPNConfig", "fusion_dim", self.fusion_dim)
        check_positive_int("MPNConfig", "gru_hidden", self.gru_hidden)
        check_non_negative("MPNConfig", "latent_weight", self.latent_weight)
        for name in ("msssim_window", "msssim_levels"):
            value = getattr(self, name)
            if value is not None:
                check_positive_int("MPNConfig", name, value)
        msssim_settings(*self.encoder.image_hw, self.msssim_window, self.msssim_levels)  # raises naming the option

    @property
    def msssim(self) -> tuple[int, int]:
        """Resolved (window px, levels) for the loss."""
        return msssim_settings(*self.encoder.image_hw, self.msssim_window, self.msssim_levels)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json."""
        d = {name: getattr(self, name) for name in self.__dataclass_fields__}
        d["encoder"] = self.encoder.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "MPNConfig":
        """Inverse of `to_dict`."""
        return dataclass_from_dict(cls, d)


class MPN(nn.Module):
    """KARNet: frames (B, T, C, H, W) + ego (B, T, S) → current and predicted next latents and next frames."""

    def __init__(self, cfg: MPNConfig) -> None:
        super().__init__()
        self.cfg = cfg
        enc = cfg.encoder
        self.encoder = Encoder(enc)
        self.decoder = Decoder(enc, out_channels=enc.in_channels,
                               final_activation="none" if cfg.residual else "sigmoid")
        if cfg.residual:              # start exactly at "frame i + 1 = frame i": the last layer adds nothing yet
            last = [m for m in self.decoder.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))][-1]
            nn.init.zeros_(last.weight)
            if last.bias is not None:
                nn.init.zeros_(last.bias)
        self.ego_norm = nn.BatchNorm1d(cfg.ego_dim) if cfg.ego_norm else nn.Identity()
        self.fuse = nn.Linear(enc.latent_dim + cfg.ego_dim, cfg.fusion_dim)
        self.gru = nn.GRU(cfg.fusion_dim, cfg.gru_hidden, batch_first=True)
        self.predict = nn.Linear(cfg.gru_hidden, enc.latent_dim)
        self.msssim_window, self.msssim_levels = cfg.msssim
        weights = MSSSIM_WEIGHTS[: self.msssim_levels]
        self.msssim_weights = [w / sum(weights) for w in weights]  # renormalised so the exponents sum to 1

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Latents ℓ of frames: (B, T, C, H, W) → (B, T, D), or (B, C, H, W) → (B, D)."""
        if frames.dim() == 4:
            return self.encoder(frames)  # (B, D)
        b, t = frames.shape[:2]
        return self.encoder(frames.flatten(0, 1)).view(b, t, -1)  # (B*T, C, H, W) -> (B*T, D) -> (B, T, D)

    def _predict_next(self, frames: torch.Tensor, ego: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(ℓ_i, ℓ_{i+1|i}) for every i: both (B, T, D)."""
        self._check_inputs(frames, ego)
        b, t = frames.shape[:2]
        latents = self.encode(frames)  # (B, T, D)
        ego = self.ego_norm(ego.flatten(0, 1)).view(b, t, -1)  # (B*T, S) -> (B, T, S)
        x = self.fuse(torch.cat([latents, ego], dim=-1))  # (B, T, D+S) -> (B, T, fusion)
        h, _ = self.gru(x)  # (B, T, gru_hidden)
        return latents, self.predict(h)  # (B, T, D)

    def forward(self, frames: torch.Tensor, ego: torch.Tensor) -> dict[str, torch.Tensor]:
        """Run KARNet over a window of T frames.

        Args:
            frames: (B, T, C, H, W) images in [0, 1].
            ego: (B, T, S) filtered ego state of each frame.

        Returns:
            ``latent_t`` (B, D) ℓ_t of the last input frame; ``latent_next`` (B, D) predicted ℓ_{t+1};
            ``recon_next`` (B, T, C, H, W) the predicted frame i+1 for every i; ``latents`` (B, T, D) encoded ℓ_i;
            ``latents_next`` (B, T, D) predicted ℓ_{i+1|i} for every i.
        """
        latents, pred = self._predict_next(frames, ego)
        recon = self.decoder(pred.flatten(0, 1)).view(frames.shape)  # (B*T, D) -> (B*T, C, H, W) -> (B, T, C, H, W)
        if self.cfg.residual:                                        # frame i + 1 = σ(logit(frame i) + Δ)
            recon = torch.sigmoid(torch.logit(frames.clamp(1e-3, 1 - 1e-3)) + recon)  # (B, T, C, H, W)
        return {
            "latent_t": latents[:, -1],  # (B, D)
            "latent_next": pred[:, -1],  # (B, D)
            "recon_next": recon,
            "latents": latents,
            "latents_next": pred,
        }

    @torch.no_grad()
    def embed(self, frames: torch.Tensor, ego: torch.Tensor) -> dict[str, torch.Tensor]:
        """The cacheable embeddings (no decoder pass, no gradients): ``latent_t`` and ``latent_next``, (B, D) each.

        Args:
            frames: (B, T, C, H, W) images in [0, 1], the last one being frame t.
            ego: (B, T, S) filtered ego state.
        """
        latents, pred = self._predict_next(frames, ego)
        return {"latent_t": latents[:, -1], "latent_next": pred[:, -1]}

    def loss(self, out: dict[str, torch.Tensor], next_frames: torch.Tensor) -> dict[str, torch.Tensor]:
        """1 − MS-SSIM(recon_next, next_frames) + latent_weight · MSE(predicted, encoded next latents).

        The encoded next latents are a stop-gradient target (computed without gradients), so the consistency
        term trains the predictor towards the encoder and cannot collapse the encoder's latents.

        Args:
            out: the dict `forward` returned.
            next_frames: (B, T, C, H, W) the true frame i+1 for every input frame i, values in [0, 1].

        Returns:
            ``total``, ``msssim`` (1 − MS-SSIM), ``latent`` (the unweighted MSE), scalars.
        """
        recon = out["recon_next"]
        if next_frames.shape != recon.shape:
            raise ValueError(f"MPN.loss: next_frames must have shape {tuple(recon.shape)}, "
                             f"got {tuple(next_frames.shape)}")
        x = recon.flatten(0, 1).float()  # (B*T, C, H, W)
        y = next_frames.flatten(0, 1).to(x.dtype)  # (B*T, C, H, W)
        if self.msssim_levels == 1:
            score = ssim(x, y, data_range=1.0, win_size=self.msssim_window)
        else:
            score = ms_ssim(x, y, data_range=1.0, win_size=self.msssim_window, weights=self.msssim_weights)
        msssim_loss = 1.0 - score
        with torch.no_grad():
            target = self.encode(next_frames)  # (B, T, D)
        latent_loss = F.mse_loss(out["latents_next"], target)
        total = msssim_loss + self.cfg.latent_weight * latent_loss
        return {"total": total, "msssim": msssim_loss, "latent": latent_loss}

    def _check_inputs(self, frames: torch.Tensor, ego: torch.Tensor) -> None:
        enc = self.cfg.encoder
        expected = (enc.in_channels, *enc.image_hw)
        if frames.dim() != 5 or tuple(frames.shape[2:]) != expected:
            raise ValueError(f"MPN: frames must have shape (B, T, {', '.join(map(str, expected))}), "
                             f"got {tuple(frames.shape)}")
        if ego.shape != (*frames.shape[:2], self.cfg.ego_dim):
            raise ValueError(
                f"MPN: ego must have shape (B, T, {self.cfg.ego_dim}) = {(*frames.shape[:2], self.cfg.ego_dim)}, "
                f"got {tuple(ego.shape)}"
            )
        if self.training and self.cfg.ego_norm and frames.shape[0] * frames.shape[1] < 2:
            raise ValueError("MPN: training with ego_norm (batch norm on the ego state) needs B·T ≥ 2 frames, got 1; "
                             "use a larger batch or window, call .eval(), or set MPNConfig.ego_norm=False")
