"""The Behavior Reflex Network: a small bottleneck ResNet mapping a stack of frames to the embedding η_t.

The input is the last ``frames`` frames stacked as channels, (B, frames·frame_channels, H, W). The paper
speaks of a stack of three images (x_{t-3} … x_t); the authors' code feeds one, which is the default here
(see docs/models.md, "BRN frame stack", for why).

The paper's table: 7×7/2 stem with 64 channels, 3×3/2 max-pool, four residual stages of one bottleneck block
each with outputs 256, 512, 1024, 2048 (the first at stride 1, the others halving), adaptive average pool,
FC 2048 → 128. Laid out like torchvision's resnet.py (helpers → blocks → network), written here because
torchvision is not a dependency. Trained jointly with the APN.

Shape legend: B batch, C channels, H, W, D embedding.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from models._config import check_positive_int, dataclass_from_dict

__all__ = ["BRNConfig", "BRN", "Bottleneck"]


@dataclass
class BRNConfig:
    """BRN shape; the defaults are the paper's table, with the authors' one-frame input."""

    frames: int = 1  # frames stacked as channels: frame t alone (the authors' code); the paper's text says 3
    frame_channels: int = 1  # C, channels of one frame (1 grayscale as in the paper, 3 RGB)
    embed_dim: int = 128  # D, size of η_t
    stem_channels: int = 64  # width of the 7×7/2 stem convolution
    widths: tuple[int, ...] = (256, 512, 1024, 2048)  # output channels of the stages
    blocks: tuple[int, ...] = (1, 1, 1, 1)  # bottleneck blocks per stage
    expansion: int = 4  # bottleneck expansion: inner width = stage width / expansion
    zero_init_residual: bool = False  # start each block's last BN at 0 so blocks begin as identities

    def __post_init__(self) -> None:
        self.widths = tuple(self.widths)
        self.blocks = tuple(self.blocks)
        for name in ("frames", "frame_channels", "embed_dim", "stem_channels", "expansion"):
            check_positive_int("BRNConfig", name, getattr(self, name))
        if not self.widths:
            raise ValueError("BRNConfig.widths must name at least one stage, got ()")
        for w in self.widths:
            check_positive_int("BRNConfig", "widths", w)
            if w % self.expansion:
                raise ValueError(f"BRNConfig.widths: every width must be divisible by expansion {self.expansion}, "
                                 f"got {w}")
        if len(self.blocks) != len(self.widths):
            raise ValueError(
                f"BRNConfig.blocks must have one count per stage ({len(self.widths)} widths), got {self.blocks}"
            )
        for n in self.blocks:
            check_positive_int("BRNConfig", "blocks", n)

    @property
    def in_channels(self) -> int:
        """Input channels of the stem: ``frames × frame_channels``."""
        return self.frames * self.frame_channels

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict for config.json (the fields only; ``in_channels`` follows from them)."""
        d = asdict(self)
        d["widths"], d["blocks"] = list(self.widths), list(self.blocks)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BRNConfig":
        """Inverse of `to_dict`."""
        return dataclass_from_dict(cls, d)


# ---------------------------------------------------------------- helpers


def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel_size=3, stride=stride, padding=1, bias=False)


def _conv1x1(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel_size=1, stride=stride, bias=False)


# ---------------------------------------------------------------- blocks


class Bottleneck(nn.Module):
    """1×1 reduce → 3×3 (carries the stride) → 1×1 expand, plus a projected shortcut when the shape changes."""

    def __init__(self, c_in: int, c_out: int, stride: int, expansion: int) -> None:
        super().__init__()
        inner = c_out // expansion
        self.conv1 = _conv1x1(c_in, inner)
        self.bn1 = nn.BatchNorm2d(inner)
        self.conv2 = _conv3x3(inner, inner, stride)
        self.bn2 = nn.BatchNorm2d(inner)
        self.conv3 = _conv1x1(inner, c_out)
        self.bn3 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(_conv1x1(c_in, c_out, stride), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, H, W) → (B, C_out, H/stride, W/stride)."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))  # (B, inner, H, W)
        out = self.relu(self.bn2(self.conv2(out)))  # (B, inner, H/stride, W/stride)
        out = self.bn3(self.conv3(out))  # (B, C_out, H/stride, W/stride)
        return self.relu(out + identity)


def _max_pool(pool: nn.MaxPool2d, x: torch.Tensor) -> torch.Tensor:
    """``pool(x)``. Without gradients on a CPU it runs PyTorch's channels-last kernel, three times faster there
    than the NCHW one on the stem's maps (the closed loop's forward), on the same values (a max is exact) and
    back in NCHW, so the next convolution sees what it always saw."""
    if torch.is_grad_enabled() or x.device.type != "cpu":
        return pool(x)
    return pool(x.contiguous(memory_format=torch.channels_last)).contiguous()  # (B, C, H, W) -> (B, C, H/2, W/2)


# ---------------------------------------------------------------- network


class BRN(nn.Module):
    """Stack of frames as channels (B, frames·C, H, W) → η_t (B, D)."""

    def __init__(self, cfg: BRNConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.conv1 = nn.Conv2d(cfg.in_channels, cfg.stem_channels, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(cfg.stem_channels)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        stages, c_in = [], cfg.stem_channels
        for i, (width, n) in enumerate(zip(cfg.widths, cfg.blocks)):
            stages.append(self._make_stage(c_in, width, n, stride=1 if i == 0 else 2))
            c_in = width
        self.stages = nn.Sequential(*stages)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(c_in, cfg.embed_dim)
        self._init_weights()

    def _make_stage(self, c_in: int, c_out: int, blocks: int, stride: int) -> nn.Sequential:
        layers = [Bottleneck(c_in, c_out, stride, self.cfg.expansion)]
        layers += [Bottleneck(c_out, c_out, 1, self.cfg.expansion) for _ in range(blocks - 1)]
        return nn.Sequential(*layers)

    def _init_weights(self) -> None:
        # He initialisation for ReLU networks, as torchvision's resnet does
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if self.cfg.zero_init_residual:
            for m in self.modules():
                if isinstance(m, Bottleneck):
                    nn.init.zeros_(m.bn3.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Embed frames stacked as channels, oldest first, (B, frames·C, H, W) in [0, 1] into η_t (B, D).

        Raises:
            ValueError: ``x`` is not 4-D with ``in_channels`` channels.
        """
        cfg = self.cfg
        if x.dim() != 4 or x.shape[1] != cfg.in_channels:
            raise ValueError(f"BRN: input must have shape (B, {cfg.in_channels}, H, W) ({cfg.frames} frame(s) × "
                             f"{cfg.frame_channels} channel(s) stacked as channels), got {tuple(x.shape)}")
        x = _max_pool(self.maxpool, self.relu(self.bn1(self.conv1(x))))  # (B, 64, H/4, W/4)
        x = self.stages(x)  # (B, 2048, H/32, W/32)
        x = self.avgpool(x).flatten(1)  # (B, 2048, 1, 1) -> (B, 2048)
        return self.fc(x)  # (B, D)
