"""The batch → network contract: what each network asks the loader for, and its inputs from a loader batch.

The loader speaks the dataset's language (``datakit.load.keys``: ``rgb_front`` uint8 RGB by default,
``targets.*`` with ``IGNORE_INDEX`` for absent labels); the networks speak the paper's (a gray
front-camera frame 1×H×W in [0, 1], windows of T frames for the MPN, the EKF ego state, class
targets as int64). This module is the only place that translates, one preset per network:

============  ===========================================  ==============================================
network       loader (``*_loader_config``)                  inputs (``*_inputs``)
============  ===========================================  ==============================================
MPN           front gray, ``history`` T + 1 future frame,   ``frames`` (B, T, 1, H, W), ``ego`` (B, T, S),
              ``frame_skip``, ego state                     ``next_frames`` (B, T, 1, H, W)
DPN           front gray + segmentation, lead, light        ``image`` (B, 1, H, W), ``seg`` (B, H, W),
                                                            ``lead`` (B,), ``light`` (B,) (−100 = absent)
policy        front gray, ``history`` frames (BRN stack /   ``images`` (B, T, 1, H, W), ``ego`` (B, T, S),
(BRN + APN,   MPN window), waypoints, validity, branch,     ``command`` (B,), ``waypoints`` (B, K, 2),
ensemble)     target speed, ego state, every branch's       ``valid`` (B, K), ``speed`` (B,),
              waypoints                                     ``branch_waypoints`` (B, N, K, 2), ``branch_valid``
============  ===========================================  ==============================================

Shape legend: B batch, T time, H, W image, S ego-state size, K waypoints.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping

import torch

from datakit.load import IGNORE_INDEX, LoaderConfig, Preprocess
from datakit.load.keys import TARGET_PREFIX
from datakit.schema import CAMERAS, SEG_MEMBER, T

__all__ = ["FRONT", "IGNORE_INDEX", "gray", "unit_images", "mpn_loader_config", "mpn_inputs", "dpn_loader_config",
           "dpn_inputs", "policy_loader_config", "policy_inputs", "to_device"]

FRONT = CAMERAS[0]           # the camera every network of the ensemble reads (paper: front camera)


def _target(name: str) -> str:
    return TARGET_PREFIX + name


def gray(size: int) -> Preprocess:
    """The preprocessing of every network here: gray, resized to ``size × size`` px, uint8 (scaled on the device)."""
    return Preprocess(color="gray", resize=(size, size))


def unit_images(images: torch.Tensor) -> torch.Tensor:
    """uint8 images (..., H, W) → float32 in [0, 1] (the MPN decoder ends in a sigmoid; MS-SSIM uses data_range 1)."""
    return images.to(torch.float32).div_(255.0)


def to_device(inputs: Mapping[str, torch.Tensor], device: torch.device | str) -> dict[str, torch.Tensor]:
    """Move every tensor of an input dict to ``device`` (non-blocking: batches may be pinned)."""
    return {k: v.to(device, non_blocking=True) for k, v in inputs.items()}


def _loader(dataset: str, split: str, size: int, **options: Any) -> LoaderConfig:
    return LoaderConfig(dataset=str(dataset), split=split, cameras=(FRONT,), preprocess=gray(size), **options)


# ---- MPN (KARNet) -----------------------------------------------------------------------------------

def mpn_loader_config(dataset: str, split: str, size: int, history: int = 4, frame_skip: int = 1,
                      **options: Any) -> LoaderConfig:
    """Windows of ``history`` input frames and the frame after the last, ``frame_skip`` apart, with ego states."""
    return _loader(dataset, split, size, history=history, future=1, frame_skip=frame_skip,
                   targets=(T.EGO_STATE,), **options)


def mpn_inputs(batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The MPN's inputs of a batch.

    ``frames`` x_{t−T+1..t}, ``ego`` their filtered ego states, ``next_frames`` x_{t−T+2..t+1} (each frame's next).
    """
    x = unit_images(batch[FRONT])                          # (B, T + 1, 1, H, W)
    ego = batch[_target(T.EGO_STATE)]                      # (B, T + 1, S)
    return {"frames": x[:, :-1], "ego": ego[:, :-1].to(torch.float32), "next_frames": x[:, 1:]}


# ---- DPN --------------------------------------------------------------------------------------------

def dpn_loader_config(dataset: str, split: str, size: int, seg: bool = True, **options: Any) -> LoaderConfig:
    """The current frame with its segmentation (resized nearest) and its lead-distance and light classes."""
    return _loader(dataset, split, size, seg=seg, targets=(T.LEAD_CLASS, T.LIGHT), **options)


def dpn_inputs(batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """``image`` (B, 1, H, W) in [0, 1]; ``seg`` (B, H, W), ``lead`` (B,), ``light`` (B,) int64, absent = −100."""
    out = {"image": unit_images(batch[FRONT][:, -1]),
           "lead": batch[_target(T.LEAD_CLASS)][:, -1].to(torch.int64),
           "light": batch[_target(T.LIGHT)][:, -1].to(torch.int64)}
    if SEG_MEMBER in batch:
        out["seg"] = batch[SEG_MEMBER][:, -1].to(torch.int64)        # (B, H, W) CARLA tags
    return out


# ---- the policy (BRN + merge + APN, with or without the MPN/DPN) -----------------------------------

POLICY_TARGETS = (T.WAYPOINTS, T.WAYPOINTS_VALID, T.BRANCH, T.SPEED_AHEAD, T.SPEED, T.EGO_STATE, T.BRANCH_WAYPOINTS,
                  T.BRANCH_WAYPOINTS_VALID)


def policy_loader_config(dataset: str, split: str, size: int, history: int = 1, frame_skip: int = 1,
                         images: bool = True, **options: Any) -> LoaderConfig:
    """``history`` frames up to t (the BRN's stack, or the MPN's window when it runs on images) and the targets.

    ``images=False`` reads no image at all: every embedding then comes from side data (the cache).
    """
    cfg = _loader(dataset, split, size, history=history, frame_skip=frame_skip, targets=POLICY_TARGETS, **options)
    return replace(cfg, cameras=()) if not images else cfg


def policy_inputs(batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """``images`` (B, T, 1, H, W) when read, ``ego`` (B, T, S), and the current frame's ``command`` (branch),
    ``waypoints`` (B, K, 2), ``valid`` (B, K) and ``speed`` (B,) targets; ``speed`` is the target speed
    (``targets.speed_ahead``: the logged speed 1 s later, NaN where absent — ``models.speed_l1`` masks it);
    ``branch_waypoints`` (B, N, K, 2) and ``branch_valid`` (B, N, K), every branch's lane-centre targets
    (all invalid in a dataset ingested without them); ``measured_speed`` (B,) the logged speed (an input of a
    speed head that reads it)."""
    out = {"ego": batch[_target(T.EGO_STATE)].to(torch.float32),
           "command": batch[_target(T.BRANCH)][:, -1].to(torch.int64),
           "waypoints": batch[_target(T.WAYPOINTS)][:, -1].to(torch.float32),
           "valid": batch[_target(T.WAYPOINTS_VALID)][:, -1].to(torch.bool),
           "speed": batch[_target(T.SPEED_AHEAD)][:, -1].to(torch.float32),
           "measured_speed": batch[_target(T.SPEED)][:, -1].to(torch.float32),
           "branch_waypoints": batch[_target(T.BRANCH_WAYPOINTS)][:, -1].to(torch.float32),
           "branch_valid": batch[_target(T.BRANCH_WAYPOINTS_VALID)][:, -1].to(torch.bool)}
    if FRONT in batch:
        out["images"] = unit_images(batch[FRONT])
    return out
