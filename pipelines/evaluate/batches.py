"""A trained policy run over a split of a dataset: what ``datakit evaluate`` and ``datakit ablate`` iterate.

:func:`policy_batches` streams a split of a dataset (the one the policy was trained on, or another)
through the same loader and inputs the policy (:func:`pipelines.policy.load_policy`) was trained with —
from the images (every network computed online, as the closed-loop agent does; history padded at the
episode start, ``pad_history``) or from the caches (checked against the policy's own key components, a
stale cache is refused).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import torch

from datakit.load import Loader
from datakit.store.index import load_index
from pipelines.cache.components import FIELDS, frozen_from_ensemble, open_frozen_cache
from pipelines.common.adapter import policy_inputs, policy_loader_config
from pipelines.policy import Policy

__all__ = ["PolicyBatch", "policy_batches"]


@dataclass
class PolicyBatch:
    """One batch of a split, ready for the policy: its forward input, ego state, targets, and the loader batch."""

    given: dict[str, torch.Tensor] | torch.Tensor   # images (B, T, 1, H, W), or a dict of images and cached vectors
    ego: torch.Tensor | None                        # (B, T, S) when the MPN runs on images
    inputs: dict[str, torch.Tensor]                 # the adapter's policy inputs (command, waypoints, valid, speed)
    batch: dict[str, Any]                           # the loader batch (keys, frames)
    windows: int = 0                                # windows of the split in all (what a progress bar counts to)


def policy_batches(policy: Policy, split: str, inputs: str = "images", batch_size: int = 64, workers: int = 1,
                   caches: dict[str, Any] | None = None, dataset: str = "") -> Iterator[PolicyBatch]:
    """Every window of ``split`` in order, each frame of it the current frame once (``pad_history``).

    Args:
        policy: the policy.
        split: e.g. ``"val"``.
        inputs: ``"images"`` (every network online) or ``"caches"`` (frozen networks' vectors from their caches).
        batch_size: windows per batch.
        workers: loader worker processes.
        caches: filled with ``{model: {"dir", "key"}}`` of the caches read (``inputs="caches"``).
        dataset: the dataset read (default: the one the policy was trained on).

    Raises:
        StaleCacheError: a cache differs from what the policy was trained on.
    """
    net, stage_cfg, side = policy.network, policy.stage_cfg, {}
    dataset = dataset or policy.dataset
    if inputs == "caches":
        index = load_index(Path(dataset))
        for model in net.frozen:
            frozen = frozen_from_ensemble(net, stage_cfg, model, run=str(policy.run), which=policy.which,
                                          step=policy.step)
            store, _ = open_frozen_cache(Path(dataset), model, policy.preprocess, stage_cfg.get("cache_dtype", "fp16"),
                                         index, net=frozen)
            side.update({f: store.side(f) for f in FIELDS[model]})
            if caches is not None:
                caches[model] = {"dir": str(store.cache_dir), "key": store.key}
    images, history, skip = policy.read_window(inputs)
    lc = policy_loader_config(dataset, split, policy.size, history=history, frame_skip=skip, images=images,
                              pad_history=True, batch_size=batch_size, workers=workers, shuffle=False)
    with Loader(lc, side=side) as loader:
        for batch in loader:
            x = {k: v.to(policy.device) for k, v in policy_inputs(batch).items()}
            given: dict[str, torch.Tensor] = {f: batch[f][:, -1].to(policy.device) for f in side}
            if "images" in x:
                given["images"] = x["images"]
            yield PolicyBatch(given=given if side else given["images"], ego=x["ego"] if inputs == "images" else None,
                              inputs=x, batch=batch, windows=loader.windows)
