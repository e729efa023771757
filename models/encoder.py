"""The convolutional autoencoder shared by the MPN and the DPN: `Encoder` image → latent, `Decoder` latent → image.

Layout follows the paper's autoencoder table (KARNet): stages of two 3×3 convolutions, the second one with
stride 2 so each stage halves the resolution, with widths 2, 4, 8, 16, 32, 64 at 256×256; then one convolution
whose kernel covers the whole remaining feature map gives the D×1×1 latent. The decoder mirrors it with
transposed convolutions.

Stage rule (how the number of stages follows the input size):
    n = floor(log2(min(H, W) / bottleneck_size)) halvings, so the last feature map is between
    ``bottleneck_size`` and ``2·bottleneck_size − 1`` px on its shorter side (4×4 at both 256 and 64);
    the stage widths are the LAST n entries of ``channels``. A stage therefore keeps the width the table gives
    its resolution: the 64×64 encoder is the 256×256 encoder without its first two stages (widths 8..64).
    H and W must both be divisible by 2**n.

Shape legend: B batch, C channels, H height, W width, D latent.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from models._config import check_positive_int, dataclass_from_dict

__all__ = ["EncoderConfig", "Encoder", "Decoder", "FINAL_ACTIVATIONS"]

#: Values accepted by `Decoder(final_activation=...)`: "sigmoid" for images in [0, 1], "none" for logits.
FINAL_ACTIVATIONS = ("none", "sigmoid")


@dataclass
class EncoderConfig:
    """Shape of the autoencoder; the defaults are the paper's (one grayscale channel, 256×256, latent 128)."""

    in_channels: int = 1  # image channels (1 grayscale, 3 RGB)
    image_size: int = 256  # px, side of a square input; overridden per axis by `height` / `width`
    latent_dim: int = 128  # D, size of the latent vector ℓ / δ
    channels: tuple[int, ...] = (2, 4, 8, 16, 32, 64)  # widths of the stages at 256 px (paper's table)
    height: int | None = None  # px, input height when not square (None: image_size)
    width: int | None = None  # px, input width when not square (None: image_size)
    bottleneck_size: int = 4  # px, smallest side of the last feature map before the latent convolution

    def __post_init__(self) -> None:
        self.channels = tuple(self.channels)  # lists come back from config.json
        check_positive_int("EncoderConfig", "in_channels", self.in_channels)
        check_positive_int("EncoderConfig", "image_size", self.image_size)
        check_positive_int("EncoderConfig", "latent_dim", self.latent_dim)
        check_positive_int("EncoderConfig", "bottleneck_size", self.bottleneck_size)
        for name in ("height", "width"):
            if getattr(self, name) is not None:
                check_positive_int("EncoderConfig", name, getattr(self, name))
        if not self.channels or not all(isinstance(c, int) and c > 0 for c in self.channels):
            raise ValueError(f"EncoderConfig.channels must be a non-empty tuple of positive ints, "
                             f"got {self.channels!r}")
        h, w = self.image_hw
        side = min(h, w)
        if side < 2 * self.bottleneck_size:
            raise ValueError(
                f"EncoderConfig.image_size: the input ({h}×{w} px) must be at least 2·bottleneck_size = "
                f"{2 * self.bottleneck_size} px on its shorter side for one stage; use a larger image or a "
                f"smaller bottleneck_size"
            )
        n = self.num_stages
        if n > len(self.channels):
            raise ValueError(
                f"EncoderConfig.channels: a {h}×{w} px input needs {n} stages to reach {self.bottleneck_size} px "
                f"but channels has only {len(self.channels)} widths {self.channels}; "
                "add widths or raise bottleneck_size"
            )
        if h % 2**n or w % 2**n:
            raise ValueError(
                f"EncoderConfig.image_size: height {h} and width {w} px must both be divisible by 2**{n} = {2**n} "
                f"({n} halving stages); resize the images"
            )

    @property
    def image_hw(self) -> tuple[int, int]:
        """(H, W) in px of the input images."""
        return (self.height or self.image_size, self.width or self.image_size)

    @property
    def num_stages(self) -> int:
        """Number of halving stages n = floor(log2(min(H, W) / bottleneck_size)) (the stage rule)."""
        return int(math.floor(math.log2(min(self.image_hw) / self.bottleneck_size)))

    @property
    def stage_channels(self) -> tuple[int, ...]:
        """Widths of the stages used at this input size: the last `num_stages` entries of `channels`."""
        return self.channels[len(self.channels) - self.num_stages :]

    @property
    def bottleneck_hw(self) -> tuple[int, int]:
        """(h, w) in px of the last feature map, which the latent convolution covers entirely."""
        h, w = self.image_hw
        return (h >> self.num_stages, w >> self.num_stages)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists) for config.json."""
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EncoderConfig":
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        return dataclass_from_dict(cls, d)


# ---------------------------------------------------------------- helpers


def _conv_bn_relu(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def _deconv_bn_relu(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    # stride 2 with output_padding 1 exactly doubles H and W, mirroring the stride-2 conv of the encoder
    return nn.Sequential(
        nn.ConvTranspose2d(c_in, c_out, 3, stride=stride, padding=1, output_padding=stride - 1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


# ---------------------------------------------------------------- blocks


class _DownStage(nn.Sequential):
    """Two 3×3 convolutions, the second with stride 2: (B, C_in, H, W) → (B, C_out, H/2, W/2)."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(_conv_bn_relu(c_in, c_out, 1), _conv_bn_relu(c_out, c_out, 2))


class _UpStage(nn.Sequential):
    """Mirror of `_DownStage`: (B, C_in, H, W) → (B, C_out, 2H, 2W); `last` leaves the output raw."""

    def __init__(self, c_in: int, c_out: int, last: bool) -> None:
        up = _deconv_bn_relu(c_in, c_in, 2)
        if last:
            out: nn.Module = nn.ConvTranspose2d(c_in, c_out, 3, stride=1, padding=1)
        else:
            out = _deconv_bn_relu(c_in, c_out, 1)
        super().__init__(up, out)


# ---------------------------------------------------------------- networks


class Encoder(nn.Module):
    """Image → latent: (B, C, H, W) → (B, D). The latent is the raw output of the last convolution."""

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        widths = (cfg.in_channels, *cfg.stage_channels)
        self.stages = nn.Sequential(*(_DownStage(a, b) for a, b in zip(widths[:-1], widths[1:])))
        # the kernel covers the whole bottleneck map, so the output is D×1×1 (the paper's "conv to 128×1×1")
        self.to_latent = nn.Conv2d(widths[-1], cfg.latent_dim, kernel_size=cfg.bottleneck_hw)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encode images (B, C, H, W), values in [0, 1], to latents (B, D).

        Raises:
            ValueError: the images are not (B, in_channels, H, W) of the configured size (a larger image would
                otherwise leave a D×2×2 map that flattens silently to the wrong width).
        """
        expected = (self.cfg.in_channels, *self.cfg.image_hw)
        if x.dim() != 4 or tuple(x.shape[1:]) != expected:
            raise ValueError(f"Encoder: images must have shape (B, {', '.join(map(str, expected))}), "
                             f"got {tuple(x.shape)}")
        h = self.stages(x)  # (B, C_n, h, w)
        return self.to_latent(h).flatten(1)  # (B, D, 1, 1) -> (B, D)


class Decoder(nn.Module):
    """Latent → image: (B, D) → (B, C_out, H, W), mirroring `Encoder` with transposed convolutions.

    Args:
        cfg: the encoder's config (the decoder mirrors it).
        out_channels: output channels (default ``cfg.in_channels``; 23 for segmentation logits).
        final_activation: "sigmoid" for image reconstruction in [0, 1], "none" for raw logits.
    """

    def __init__(self, cfg: EncoderConfig, out_channels: int | None = None, final_activation: str = "none") -> None:
        super().__init__()
        if final_activation not in FINAL_ACTIVATIONS:
            raise ValueError(f"Decoder.final_activation must be one of {FINAL_ACTIVATIONS}, got {final_activation!r}")
        out_channels = cfg.in_channels if out_channels is None else out_channels
        check_positive_int("Decoder", "out_channels", out_channels)
        self.cfg = cfg
        self.out_channels = out_channels
        self.final_activation = final_activation
        widths = cfg.stage_channels
        self.from_latent = nn.Sequential(
            nn.ConvTranspose2d(cfg.latent_dim, widths[-1], kernel_size=cfg.bottleneck_hw, bias=False),
            nn.BatchNorm2d(widths[-1]),
            nn.ReLU(inplace=True),
        )
        # stage i maps widths[i] → widths[i-1] (the last one → out_channels), doubling the resolution
        targets = (out_channels, *widths[:-1])
        ups = [_UpStage(c_in, c_out, last=(i == 0)) for i, (c_in, c_out) in enumerate(zip(widths, targets))]
        self.stages = nn.Sequential(*reversed(ups))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Decode latents (B, D) to images or logits (B, C_out, H, W)."""
        h = self.from_latent(z[:, :, None, None])  # (B, D) -> (B, D, 1, 1) -> (B, C_n, h, w)
        y = self.stages(h)  # (B, C_out, H, W)
        return torch.sigmoid(y) if self.final_activation == "sigmoid" else y
