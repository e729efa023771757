"""Build any network of the ensemble by name, and summarise them all (parameters, input and output shapes).

`summary(size)` gives one row per registered network, per merge kind and per combination of the paper, each a
dict with the keys ``SUMMARY_KEYS``, for a table (``datakit models summary``) or JSON.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from models.apn import APN, APNConfig
from models.brn import BRN, BRNConfig
from models.dpn import DPN, DPNConfig
from models.encoder import Decoder, Encoder, EncoderConfig
from models.ensemble import COMBOS, Ensemble, EnsembleConfig
from models.merge import MERGE_KINDS, Merge, MergeConfig
from models.mpn import MPN, MPNConfig
from models.pid import PIDConfig, PIDController

__all__ = ["NETWORKS", "SUMMARY_KEYS", "SUMMARY_KINDS", "build", "config_class", "summary"]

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

#: The keys of every `summary` row, in display order.
SUMMARY_KEYS: tuple[str, ...] = ("name", "kind", "params", "trainable", "frozen", "inputs", "outputs", "config")
#: The row kinds, in the order `summary` lists them: each registered network at its default config, each merge
#: kind over the four embeddings, each combination of the paper (conv merge).
SUMMARY_KINDS: tuple[str, ...] = ("network", "merge", "ensemble")

# what the networks that return one tensor call it
_OUTPUT_NAME = {"encoder": "latent", "decoder": "image", "brn": "eta", "merge": "alpha"}
_SUMMARY_T = 2  # frames per window in the summary's example inputs
_BATCH = "B"  # how the batch dimension is shown in summary shapes
_SUMMARY_MERGE = "conv"  # the merge of the combination rows (the paper's Table III)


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
        return _combo_example(COMBOS[-1], size)  # the default config: all three networks, conv merge
    if name == "pid":
        return PIDConfig(), {"waypoints": np.zeros((2, 2)), "speed": 0.0, "target_speed": 0.0, "pose": (0.0, 0.0, 0.0)}
    raise AssertionError(f"no summary example for {name}")  # every registry name has one


def _merge_example(kind: str) -> tuple[MergeConfig, dict[str, Any]]:
    """The merge of ``kind`` over all four embeddings (P = 4, D = 128) and example inputs (batch 1)."""
    cfg = MergeConfig(kind=kind)
    return cfg, {"embeddings": torch.zeros(1, cfg.num_embeddings, cfg.dim)}  # (B, P, D)


def _combo_example(combo: str, size: int) -> tuple[EnsembleConfig, dict[str, Any]]:
    """The ensemble of ``combo`` (conv merge) at ``size`` px and example inputs; ego None when no MPN reads it."""
    cfg = EnsembleConfig.for_combo(combo, _SUMMARY_MERGE, image_size=size)
    frames = torch.zeros(1, _SUMMARY_T, cfg.image_channels, size, size)  # (B, T, C, H, W)
    ego = torch.zeros(1, _SUMMARY_T, cfg.mpn.ego_dim) if cfg.use_mpn else None  # (B, T, S)
    return cfg, {"images": frames, "ego": ego, "command": torch.zeros(1, dtype=torch.long)}


def _shape(value: Any, batched: bool) -> list[int | str]:
    shape: list[int | str] = list(np.shape(value) if not isinstance(value, torch.Tensor) else value.shape)
    if batched and shape:
        shape[0] = _BATCH
    return shape


def _row(name: str, kind: str, network: str, cfg: Any, inputs: dict[str, Any]) -> dict[str, Any]:
    """Build registered ``network`` from ``cfg``, run it once on ``inputs`` and describe it as a summary row."""
    net = build(network, cfg)
    if isinstance(net, PIDController):
        steer, throttle, brake = net.step(**inputs)
        outputs: dict[str, Any] = {"steer": steer, "throttle": throttle, "brake": brake}
        params = trainable = 0
        batched = False
    else:
        net.eval()
        with torch.no_grad():
            result = net(*inputs.values())
        outputs = result if isinstance(result, dict) else {_OUTPUT_NAME[network]: result}
        params = sum(p.numel() for p in net.parameters())
        trainable = sum(p.numel() for p in net.parameters() if p.requires_grad)
        batched = True
    return {
        "name": name,
        "kind": kind,
        "params": params,
        "trainable": trainable,
        "frozen": params - trainable,
        "inputs": {k: _shape(v, batched) for k, v in inputs.items() if v is not None},  # None: not needed
        "outputs": {k: _shape(v, batched) for k, v in outputs.items()},
        "config": cfg.to_dict(),
    }


def summary(size: int = 256) -> list[dict[str, Any]]:
    """Describe every network, every merge kind and every combination of the paper for ``size``×``size`` px inputs.

    Each one runs once on zeros (batch 1, eval mode, no gradients) so the shapes are the real ones.

    Args:
        size: side of the square input images, px (the paper's 256; 64 works too).

    Returns:
        One dict per row with the keys ``SUMMARY_KEYS``, in this order: ``kind`` "network" for each name of
        ``NETWORKS`` at its default config (``name`` the registry name; "ensemble" is MPN+DPN+BRN with the
        conv merge); "merge" for each of ``MERGE_KINDS`` over the four embeddings, P = 4, D = 128
        (``name`` "merge:<kind>"); "ensemble" for each of ``COMBOS`` with the conv merge (``name``
        "ensemble:<combo>"). ``params``, ``trainable`` and ``frozen`` are parameter counts (params =
        trainable + frozen; frozen = the ensemble's MPN and DPN), ``inputs`` and ``outputs`` map names to
        shapes with the batch shown as "B" (the PID's are scalars, shape []; an ensemble without the MPN
        takes no ``ego``), and ``config`` is the resolved config as a dict.

    Raises:
        ValueError: ``size`` does not fit the encoder (names the option and the rule).
    """
    EncoderConfig(image_size=size)  # validate before building anything
    rows = [_row(name, "network", name, *_example(name, size)) for name in NETWORKS]
    rows += [_row(f"merge:{kind}", "merge", "merge", *_merge_example(kind)) for kind in MERGE_KINDS]
    rows += [_row(f"ensemble:{combo}", "ensemble", "ensemble", *_combo_example(combo, size)) for combo in COMBOS]
    return rows
