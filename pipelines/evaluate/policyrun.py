"""A trained policy run over a split of a dataset: what ``datakit evaluate`` and ``datakit ablate`` iterate.

:func:`open_policy_run` reads a train-apn run directory (the whole ensemble, its stage config, the
dataset it was trained on); :func:`policy_batches` streams a split through the same loader and inputs
the policy was trained with — from the images (every network computed online, as the closed-loop
agent does; history padded at the episode start, ``pad_history``) or from the caches (checked
against the policy's own key components, a stale cache is refused).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import torch

from datakit.errors import CheckpointError
from datakit.load import Loader
from datakit.store.index import load_index
from pipelines.cache.components import FIELDS, frozen_from_ensemble, open_frozen_cache, policy_window
from pipelines.common.adapter import gray, policy_inputs, policy_loader_config
from pipelines.common.checkpoint import load_network, read_meta, read_pointer
from pipelines.common.device import resolve_device
from pipelines.common.rundir import RunDir, read_json

__all__ = ["PolicyRun", "PolicyBatch", "open_policy_run", "policy_batches"]


@dataclass
class PolicyRun:
    """A train-apn run, opened: the ensemble (eval mode, on ``device``) and what it was trained with."""

    run: RunDir
    net: Any                           # models.Ensemble
    stage_cfg: dict[str, Any]          # config.json["config"]
    dataset: str                       # the dataset it reads ("" → the one it was trained on)
    which: str                         # best | latest
    step: int | None                   # the checkpoint's step
    size: int                          # px, the square gray front camera
    window: dict[str, int]             # {"history", "frame_skip"} of the images it reads
    device: torch.device

    def read_window(self, inputs: str) -> tuple[bool, int, int]:
        """``(images read?, history frames, frame_skip)`` of the loader for ``inputs`` images | caches."""
        if inputs != "caches":
            return True, self.window["history"], self.window["frame_skip"]
        images = not self.net.cfg.freeze_brn                 # the BRN still reads its frame stack
        return images, (self.net.cfg.brn_frames if images else 1), int(self.stage_cfg.get("frame_skip") or 1)


@dataclass
class PolicyBatch:
    """One batch of a split, ready for the policy: its forward input, ego state, targets, and the loader batch."""

    given: dict[str, torch.Tensor] | torch.Tensor   # images (B, T, 1, H, W), or a dict of images and cached vectors
    ego: torch.Tensor | None                        # (B, T, S) when the MPN runs on images
    inputs: dict[str, torch.Tensor]                 # the adapter's policy inputs (command, waypoints, valid, speed)
    batch: dict[str, Any]                           # the loader batch (keys, frames)


def open_policy_run(run_dir: Path | str, which: str = "best", dataset: str = "", device: str = "auto") -> PolicyRun:
    """Open a train-apn run's policy.

    Raises:
        InputNotFoundError: no run there.
        CheckpointError: not a train-apn run, or a damaged checkpoint.
    """
    run = RunDir(Path(run_dir))
    name, net, stage_cfg = load_network(run.root, which)
    if name != "ensemble" or "sources" not in stage_cfg:
        raise CheckpointError(f"{run.root}: holds a {name} network, not a policy; give a train-apn run")
    doc = read_json(run.config, "the run's config")
    dev = resolve_device(device)
    net.to(dev).eval()
    step = read_meta(read_pointer(run, which)).get("step")                    # type: ignore[arg-type]
    return PolicyRun(run=run, net=net, stage_cfg=stage_cfg, dataset=dataset or doc["dataset"]["path"], which=which,
                     step=step, size=int(stage_cfg["train"]["size"]), window=policy_window(stage_cfg), device=dev)


def policy_batches(pr: PolicyRun, split: str, inputs: str = "images", batch_size: int = 64, workers: int = 1,
                   caches: dict[str, Any] | None = None) -> Iterator[PolicyBatch]:
    """Every window of ``split`` in order, each frame of it the current frame once (``pad_history``).

    Args:
        pr: the opened run.
        split: e.g. ``"val"``.
        inputs: ``"images"`` (every network online) or ``"caches"`` (frozen networks' vectors from their caches).
        batch_size: windows per batch.
        workers: loader worker processes.
        caches: filled with ``{model: {"dir", "key"}}`` of the caches read (``inputs="caches"``).

    Raises:
        StaleCacheError: a cache differs from what the policy was trained on.
    """
    net, stage_cfg, side = pr.net, pr.stage_cfg, {}
    if inputs == "caches":
        index = load_index(Path(pr.dataset))
        for model in net.frozen:
            frozen = frozen_from_ensemble(net, stage_cfg, model, run=str(pr.run.root), which=pr.which, step=pr.step)
            store, _ = open_frozen_cache(Path(pr.dataset), model, gray(pr.size), stage_cfg.get("cache_dtype", "fp16"),
                                         index, net=frozen)
            side.update({f: store.side(f) for f in FIELDS[model]})
            if caches is not None:
                caches[model] = {"dir": str(store.cache_dir), "key": store.key}
    images, history, skip = pr.read_window(inputs)
    lc = policy_loader_config(pr.dataset, split, pr.size, history=history, frame_skip=skip, images=images,
                              pad_history=True, batch_size=batch_size, workers=workers, shuffle=False)
    with Loader(lc, side=side) as loader:
        for batch in loader:
            x = {k: v.to(pr.device) for k, v in policy_inputs(batch).items()}
            given: dict[str, torch.Tensor] = {f: batch[f][:, -1].to(pr.device) for f in side}
            if "images" in x:
                given["images"] = x["images"]
            yield PolicyBatch(given=given if side else given["images"], ego=x["ego"] if inputs == "images" else None,
                              inputs=x, batch=batch)
