"""Build any network of the ensemble by name, and summarise them all (parameters, input and output shapes)."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from models.apn import APN, APNConfig
from models.brn import BRN, BRNConfig
from models.dpn import DPN, DPNConfig
from models.encoder import Decoder, Encoder, EncoderConfig
from models.ensemble import Ensemble, EnsembleConfig
from models.merge import Merge, MergeConfig
from models.mpn import MPN, MPNConfig
from models.pid import PIDConfig, PIDController

__all__ = ["NETWORKS", "build", "config_class", "summary"]

# name → (config class, builder); the decoder mirrors the encoder's config (image reconstruction in [0, 1]).
_REGISTRY: dict[str, tuple[type, Callable[[Any], Any]]] = {
    "encoder": (EncoderConfig, Encoder),
    "decoder": (EncoderConfig, lambda cfg: Decoder(cfg, final_activation="sigmoid")),
    "mpn": (MPNConfig, MPN),
    "dpn": (DPNConfig, DPN),
    "brn": (BRNConfig, BRN),
    "merge": (MergeConfig, Merge),
    "apn": (APNConfig, APN),
    "ensemble": (EnsembleConfig, Ensemble),
    "pid": (PIDConfig, PIDController),
}
#: Every name `build` accepts, in data-flow order.
NETWORKS: tuple[str, ...] = tuple(_REGISTRY)

# what the networks that return one tensor call it
_OUTPUT_NAME = {"encoder": "latent", "decoder": "image", "brn": "eta", "merge": "alpha"}
_SUMMARY_T = 2  # frames per window in the summary's example inputs
_BATCH = "B"  # how the batch dimension is shown in summary shapes


def config_class(name: str) -> type:
    """The config dataclass of network ``name``.

    Raises:
        ValueError: ``name`` is not one of ``NETWORKS``.
    """
    if name not in _REGISTRY:
        raise ValueError(f"models.build: unknown network {name!r}; expected one of {', '.join(NETWORKS)}")
    return _REGISTRY[name][0]


def build(name: str, config: Any = None) -> Any:
    """Build a network from its config alone.

    Args:
        name: one of ``NETWORKS`` ("encoder", "decoder", "mpn", "dpn", "brn", "merge", "apn", "ensemble", "pid").
        config: the network's config dataclass, a dict of its fields (as in ``config.json``), or None for the
            defaults (the paper's: one grayscale channel, 256×256, latent 128).

    Returns:
        The ``nn.Module`` (or, for "pid", the numpy ``PIDController``).

    Raises:
        ValueError: an unknown name, a config of the wrong type, or an invalid config option.
    """
    cls = config_class(name)
    if config is None:
        config = cls()
    elif isinstance(config, dict):
        config = cls.from_dict(config)
    elif not isinstance(config, cls):
        raise ValueError(f"models.build({name!r}): expected a {cls.__name__} or a dict, got {type(config).__name__}")
    return _REGISTRY[name][1](config)


# ---- summary -----------------------------------------------------------------------------------


def _example(name: str, size: int) -> tuple[Any, dict[str, Any]]:
    """A default config at ``size`` px and example inputs (batch 1) for network ``name``."""
    enc = EncoderConfig(image_size=size)
    mpn, dpn = MPNConfig(encoder=enc), DPNConfig(encoder=enc)
    image = torch.zeros(1, enc.in_channels, size, size)  # (B, C, H, W)
    frames = torch.zeros(1, _SUMMARY_T, enc.in_channels, size, size)  # (B, T, C, H, W)
    ego = torch.zeros(1, _SUMMARY_T, mpn.ego_dim)  # (B, T, S)
    if name == "encoder":
        return enc, {"image": image}
    if name == "decoder":
        return enc, {"latent": torch.zeros(1, enc.latent_dim)}
    if name == "mpn":
        return mpn, {"frames": frames, "ego": ego}
    if name == "dpn":
        return dpn, {"image": image}
    if name == "brn":
        cfg = BRNConfig(frame_channels=enc.in_channels)
        return cfg, {"image": image}
    if name == "merge":
        cfg = MergeConfig()
        return cfg, {"embeddings": torch.zeros(1, cfg.num_embeddings, cfg.dim)}
    if name == "apn":
        cfg = APNConfig()
        return cfg, {"alpha": torch.zeros(1, cfg.in_dim), "command": torch.zeros(1, dtype=torch.long)}
    if name == "ensemble":
        cfg = EnsembleConfig(mpn=mpn, dpn=dpn)
        return cfg, {"images": frames, "ego": ego, "command": torch.zeros(1, dtype=torch.long)}
    if name == "pid":
        return PIDConfig(), {"waypoints": np.zeros((2, 2)), "speed": 0.0, "target_speed": 0.0}
    raise AssertionError(f"no summary example for {name}")  # every registry name has one


def _shape(value: Any, batched: bool) -> list[int | str]:
    shape: list[int | str] = list(np.shape(value) if not isinstance(value, torch.Tensor) else value.shape)
    if batched and shape:
        shape[0] = _BATCH
    return shape


def _describe(name: str, size: int) -> dict[str, Any]:
    cfg, inputs = _example(name, size)
    net = build(name, cfg)
    if isinstance(net, PIDController):
        steer, throttle, brake = net.step(**inputs)
        outputs: dict[str, Any] = {"steer": steer, "throttle": throttle, "brake": brake}
        params = trainable = 0
        batched = False
    else:
        net.eval()
        with torch.no_grad():
            result = net(*inputs.values())
        outputs = result if isinstance(result, dict) else {_OUTPUT_NAME[name]: result}
        params = sum(p.numel() for p in net.parameters())
        trainable = sum(p.numel() for p in net.parameters() if p.requires_grad)
        batched = True
    return {
        "name": name,
        "params": params,
        "trainable": trainable,
        "inputs": {k: _shape(v, batched) for k, v in inputs.items()},
        "outputs": {k: _shape(v, batched) for k, v in outputs.items()},
        "config": cfg.to_dict(),
    }


def summary(size: int = 256) -> list[dict[str, Any]]:
    """Describe every network at its default config for ``size``×``size`` px inputs.

    Each network runs once on zeros (batch 1, eval mode, no gradients) so the shapes are the real ones.

    Args:
        size: side of the square input images, px (the paper's 256; 64 works too).

    Returns:
        One dict per network in ``NETWORKS`` order: ``name``, ``params`` (count), ``trainable`` (count, the
        ensemble's frozen MPN/DPN excluded), ``inputs`` and ``outputs`` (name → shape, batch shown as "B";
        the PID's are scalars, shape []), ``config`` (the resolved config as a dict).

    Raises:
        ValueError: ``size`` does not fit the encoder (names the option and the rule).
    """
    EncoderConfig(image_size=size)  # validate before building anything
    return [_describe(name, size) for name in NETWORKS]
