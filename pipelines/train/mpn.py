"""``datakit train-mpn``: KARNet (the MPN world model) on windows of gray front-camera frames and ego states.

Data: windows of ``history`` frames T (1×H×W in [0, 1], ``frame_skip`` logged frames apart) with the
filtered ego state of each, and each frame's next frame as the target (``adapter.mpn_*``). Loss:
1 − MS-SSIM of the predicted next frames (+ ``latent_weight`` × the latent consistency term).
Validation: the loss terms, MS-SSIM of the prediction (``pred_msssim``) and of the copy-the-last-frame
baseline (``copy_msssim``: predicting frame i + 1 as frame i), so a user sees whether the world model
learned anything; ``samples/step-NNNNNNN.png`` shows true against predicted next frames of fixed
validation windows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from torch import nn

from datakit.errors import ConfigError, refuse_unknown_options
from datakit.load import LoaderConfig
from datakit.options import Int, check_options
from models import MPNConfig, build
from models.encoder import EncoderConfig
from pipelines.common.adapter import mpn_inputs, mpn_loader_config
from pipelines.common.curves import draw_grid
from pipelines.common.distributed import unwrap
from pipelines.common.rundir import RunDir
from pipelines.train.config import TrainConfig
from pipelines.train.loop import Stage, TrainSummary, train

__all__ = ["TrainMPNConfig", "MPNStage", "run"]


@dataclass
class TrainMPNConfig:
    """``datakit train-mpn``: the shared training options, the window, and the network."""

    train: TrainConfig = field(default_factory=TrainConfig)
    history: int = 4                  # input frames T per window (+1 read as the last target); the authors'
    #                                   sequences of 4 frames are 3 inputs (docs/models.md § What the paper says)
    frame_skip: int = 1               # logged frames from one window frame to the next (the authors' code: 4)
    model: MPNConfig | None = None    # the network; None → MPNConfig at train.size (gray, latent 128)
    samples: int = 4                  # fixed validation windows drawn in samples/step-NNNNNNN.png (0: none)

    def __post_init__(self) -> None:
        if isinstance(self.train, Mapping):
            self.train = TrainConfig.from_dict(self.train)
        check_options(self, history=Int(1, 64), frame_skip=Int(1, 1000), samples=Int(0, 64))
        size = self.train.size
        try:
            if isinstance(self.model, Mapping):
                self.model = MPNConfig.from_dict(dict(self.model))
            if self.model is None:
                self.model = MPNConfig(encoder=EncoderConfig(image_size=size))
        except ValueError as e:
            raise ConfigError(f"--size {size}: {e}") from e
        enc = self.model.encoder
        if tuple(enc.image_hw) != (size, size) or enc.in_channels != 1:
            raise ConfigError(f"model.encoder: reads {enc.in_channels}×{enc.image_hw[0]}×{enc.image_hw[1]} images, "
                              f"the loader gives 1×{size}×{size} (--size {size}, gray)")
        if self.history * self.train.batch_size < 2 and self.model.ego_norm:
            raise ConfigError("--history/--batch-size: the MPN's ego-state batch norm needs B·T ≥ 2 frames per step")

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["train"] = self.train.to_dict()
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainMPNConfig":
        refuse_unknown_options(cls, d, "train-mpn")
        return cls(**dict(d))


def _msssim(net: nn.Module, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean MS-SSIM (SSIM at small sizes) of frames (B, T, C, H, W) with the network's own settings."""
    from pytorch_msssim import ms_ssim, ssim

    x, y = x.flatten(0, 1).float(), y.flatten(0, 1).float()       # (B*T, C, H, W)
    if net.msssim_levels == 1:
        return ssim(x, y, data_range=1.0, win_size=net.msssim_window)
    return ms_ssim(x, y, data_range=1.0, win_size=net.msssim_window, weights=net.msssim_weights)


class MPNStage(Stage):
    """KARNet on the training core (:class:`~pipelines.train.loop.Stage`)."""

    name = "train-mpn"
    network = "mpn"
    curve_panels = (("pred_msssim", "copy_msssim"),)

    def build_model(self) -> nn.Module:
        return build("mpn", self.cfg.model)

    def model_config(self) -> dict[str, Any]:
        return self.cfg.model.to_dict()

    def loader_config(self, split: str, training: bool) -> LoaderConfig:
        t = self.train
        return mpn_loader_config(t.dataset, split, t.size, history=self.cfg.history, frame_skip=self.cfg.frame_skip,
                                 batch_size=t.batch_size, workers=t.workers, seed=t.seed, shuffle=training,
                                 cache_dir=t.cache_dir)

    def inputs(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        return mpn_inputs(batch)

    def loss(self, model: nn.Module, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = model(inputs["frames"], inputs["ego"])
        return unwrap(model).loss(out, inputs["next_frames"])

    def val_step(self, model: nn.Module, inputs: Mapping[str, torch.Tensor], acc: dict[str, torch.Tensor]) -> None:
        super().val_step(model, inputs, acc)
        n = float(inputs["frames"].shape[0])
        copy = _msssim(model, inputs["frames"], inputs["next_frames"]).float() * n    # frame i as frame i + 1
        acc["copy_msssim"] = acc.get("copy_msssim", torch.zeros_like(copy)) + copy

    def val_end(self, acc: Mapping[str, torch.Tensor]) -> dict[str, Any]:
        metrics = super().val_end(acc)
        count = max(float(acc["loss.count"]), 1.0)
        metrics["pred_msssim"] = 1.0 - metrics["msssim"]
        metrics["copy_msssim"] = float(acc["copy_msssim"]) / count
        return metrics

    def artifacts(self, model: nn.Module, inputs: Mapping[str, torch.Tensor], run: RunDir, step: int) -> None:
        n = min(self.cfg.samples, int(inputs["frames"].shape[0]))
        if n <= 0:
            return
        with torch.no_grad():
            pred = model(inputs["frames"][:n], inputs["ego"][:n])["recon_next"][:, -1].float()    # (n, 1, H, W)
        columns = (("x_t (last input)", inputs["frames"][:n, -1], "gray", 1.0),
                   ("x_t+1 true", inputs["next_frames"][:n, -1], "gray", 1.0),
                   ("x_t+1 predicted", pred, "gray", 1.0))
        draw_grid(run.sample_png(step), columns, f"{self.name} step {step}: next frame of {n} fixed val windows")


def run(cfg: TrainMPNConfig, progress: Any = None) -> TrainSummary:
    """Train the MPN as ``cfg`` says into ``cfg.train.out`` (see :func:`pipelines.train.loop.train`)."""
    return train(MPNStage(cfg), progress=progress)
