"""``datakit train-dpn``: the Direct Perception Network on gray front-camera frames.

Heads: segmentation (23 CARLA tags), lead-vehicle distance class (5) and traffic light (2). Loss: the
weighted sum of the three cross-entropies (``--seg-weight`` …; optional inverse-frequency class
weights for lead and light from ``stats.json``); absent labels (−100) are ignored. A head left out of
``--heads`` gets weight 0 (its layers stay in the network, untrained). Validation: the loss terms,
per-class IoU and mIoU, pixel accuracy, lead and light accuracy beside the majority class's (``lead_majority``,
``light_majority``: always answering the most common true class) and confusion matrices;
``samples/step-NNNNNNN.png`` shows image, true and predicted segmentation of fixed validation frames.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from torch import nn

from datakit.errors import ConfigError, refuse_unknown_options
from datakit.load import IGNORE_INDEX, LoaderConfig
from datakit.options import Choice, Int, Names, Real, check_options
from datakit.schema import SEG_MEMBER, T
from datakit.store.index import INDEX_FILE, STATS_FILE, load_index, shard_entries
from datakit.store.shards import load_offsets
from datakit.store.source import DatasetSource
from datakit.store.stats import ABSENT, load_stats
from models import DPNConfig, build
from models.encoder import EncoderConfig
from pipelines.common.adapter import dpn_inputs, dpn_loader_config
from pipelines.common.curves import draw_grid
from pipelines.common.distributed import unwrap
from pipelines.common.rundir import RunDir
from pipelines.train.config import TrainConfig
from pipelines.train.loop import Stage, TrainSummary, train

__all__ = ["HEADS", "CLASS_WEIGHTS", "TrainDPNConfig", "DPNStage", "run", "stats_class_weights", "unlabelled_heads"]

HEADS: tuple[str, ...] = ("seg", "lead", "light")
CLASS_WEIGHTS: tuple[str, ...] = ("none", "stats")
_TARGET_OF = {"lead": T.LEAD_CLASS, "light": T.LIGHT}       # stats.json histogram of each class head


@dataclass
class TrainDPNConfig:
    """``datakit train-dpn``: the shared training options, the heads and their weights, and the network."""

    train: TrainConfig = field(default_factory=TrainConfig)
    heads: tuple[str, ...] = HEADS     # heads trained; the others get loss weight 0
    seg_weight: float = 1.0            # weight of the segmentation cross-entropy
    lead_weight: float = 1.0           # weight of the lead-distance cross-entropy
    light_weight: float = 1.0          # weight of the traffic-light cross-entropy
    class_weights: str = "none"        # none | stats: inverse class frequency of lead and light (train split)
    model: DPNConfig | None = None     # the network; None → DPNConfig at train.size with the weights above
    samples: int = 4                   # fixed validation frames drawn in samples/step-NNNNNNN.png (0: none)

    def __post_init__(self) -> None:
        if isinstance(self.train, Mapping):
            self.train = TrainConfig.from_dict(self.train)
        if isinstance(self.heads, str):
            self.heads = (self.heads,)
        check_options(self, heads=Names(HEADS), seg_weight=Real(0, 1e6), lead_weight=Real(0, 1e6),
                      light_weight=Real(0, 1e6), class_weights=Choice(CLASS_WEIGHTS), samples=Int(0, 64))
        self.heads = tuple(h for h in HEADS if h in self.heads)
        size = self.train.size
        try:
            if isinstance(self.model, Mapping):
                self.model = DPNConfig.from_dict(dict(self.model))
            if self.model is None:
                weights = {f"{h}_weight": float(getattr(self, f"{h}_weight")) if h in self.heads else 0.0
                           for h in HEADS}
                self.model = DPNConfig(encoder=EncoderConfig(image_size=size), **weights)
        except ValueError as e:
            raise ConfigError(f"--size {size}: {e}") from e
        enc = self.model.encoder
        if tuple(enc.image_hw) != (size, size) or enc.in_channels != 1:
            raise ConfigError(f"model.encoder: reads {enc.in_channels}×{enc.image_hw[0]}×{enc.image_hw[1]} images, "
                              f"the loader gives 1×{size}×{size} (--size {size}, gray)")

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["train"], d["model"], d["heads"] = self.train.to_dict(), self.model.to_dict(), list(self.heads)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainDPNConfig":
        refuse_unknown_options(cls, d, "train-dpn")
        return cls(**dict(d))


def stats_class_weights(dataset: str, head: str, classes: int, cache_dir: str = "") -> tuple[float, ...]:
    """Inverse-frequency weights (mean 1) of a class head from the train split's ``stats.json`` histogram.

    A class never seen counts as seen once (its weight is the largest, not infinite); frames whose
    label is absent are left out.
    """
    source = DatasetSource(dataset, cache_dir)
    source.fetch(STATS_FILE)
    stats = load_stats(source.root)
    hist = (stats.get("splits", {}).get("train", {}).get("histograms") or stats.get("histograms", {}))
    counts = hist.get(_TARGET_OF[head], {})
    n = [max(float(counts.get(str(k), 0)), 1.0) for k in range(classes)]
    inv = [sum(n) / (classes * c) for c in n]
    mean = sum(inv) / classes
    return tuple(round(w / mean, 6) for w in inv)


def unlabelled_heads(dataset: str, heads: tuple[str, ...], cache_dir: str = "") -> list[str]:
    """The class heads among ``heads`` whose target no train frame carries (``stats.json``: every label of the
    train split is ``absent``, e.g. lead and light of TransFuser 2021 or LBC logs)."""
    source = DatasetSource(dataset, cache_dir)
    source.fetch(STATS_FILE)
    stats = load_stats(source.root)
    hist = (stats.get("splits", {}).get("train", {}).get("histograms") or stats.get("histograms", {}))
    return [h for h in heads if h in _TARGET_OF
            and not any(n > 0 for k, n in (hist.get(_TARGET_OF[h]) or {}).items() if k != ABSENT)]


def _seg_present(dataset: str, split: str, cache_dir: str) -> bool:
    """Whether the split's samples carry the segmentation member (from the first shard's offsets sidecar)."""
    source = DatasetSource(dataset, cache_dir)
    source.fetch(INDEX_FILE)
    shards = shard_entries(load_index(source.root), split)
    if not shards:
        return True                   # no shard: the loader says the split is empty
    source.fetch(shards[0].offsets)
    samples = load_offsets(source.root / shards[0].path)
    return any(any(m.split(".")[0] == SEG_MEMBER for m in s["members"]) for s in samples[:64])


class DPNStage(Stage):
    """The DPN on the training core (:class:`~pipelines.train.loop.Stage`)."""

    name = "train-dpn"
    network = "dpn"

    def __init__(self, cfg: TrainDPNConfig) -> None:
        super().__init__(cfg)
        self.heads = cfg.heads
        panels = []
        if "seg" in self.heads:
            panels.append(("miou", "pixel_acc"))
        panels += [tuple(f"{h}_acc" for h in ("lead", "light") if h in self.heads)] if set(self.heads) - {"seg"} else []
        self.curve_panels = tuple(panels)

    def build_model(self) -> nn.Module:
        return build("dpn", self.cfg.model)

    def model_config(self) -> dict[str, Any]:
        return self.cfg.model.to_dict()

    def check_data(self) -> None:
        """Every head asked for has labels in the dataset; the message names the ``--heads`` that can train."""
        t = self.train
        no_seg = "seg" in self.heads and not all(_seg_present(t.dataset, split, t.cache_dir)
                                                 for split in ("train", t.val_split))
        empty = unlabelled_heads(t.dataset, self.heads, t.cache_dir)
        rest = ",".join(h for h in self.heads if h not in empty and not (h == "seg" and no_seg))
        fix = f"train the other heads with --heads {rest}" if rest else "no DPN head can be trained on this dataset"
        if no_seg:
            raise ConfigError(f"{t.dataset}: a split has no {SEG_MEMBER} member (no segmentation labels), so the "
                              f"seg head cannot be trained; {fix}")
        if empty:
            raise ConfigError(f"{t.dataset}: no train frame has a {' or '.join(empty)} label (stats.json: all "
                              f"absent; the raw format does not log it), so the {', '.join(empty)} head(s) would "
                              f"train on nothing; {fix}")

    def loader_config(self, split: str, training: bool) -> LoaderConfig:
        t = self.train
        return dpn_loader_config(t.dataset, split, t.size, seg="seg" in self.heads, batch_size=t.batch_size,
                                 workers=t.workers, seed=t.seed, shuffle=training, cache_dir=t.cache_dir)

    def inputs(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        x = dpn_inputs(batch)
        if "seg" not in x:                       # not read: every pixel ignored (its weight is 0 as well)
            img = x["image"]
            x["seg"] = torch.full((img.shape[0], *img.shape[2:]), IGNORE_INDEX, dtype=torch.int64, device=img.device)
        for h in ("lead", "light"):
            if h not in self.heads:
                x[h] = torch.full_like(x[h], IGNORE_INDEX)
        return x

    def loss(self, model: nn.Module, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = model(inputs["image"])
        terms = unwrap(model).loss(out, inputs["seg"], inputs["lead"], inputs["light"])
        return {k: v for k, v in terms.items() if k == "total" or k in self.heads}

    # -- validation --
    def val_begin(self, device: torch.device) -> dict[str, torch.Tensor]:
        m = self.cfg.model
        k = {"seg": m.num_seg_classes, "lead": m.num_lead_classes, "light": m.num_light_classes}
        return {f"confusion.{h}": torch.zeros(k[h], k[h], dtype=torch.float64, device=device) for h in self.heads}

    def val_step(self, model: nn.Module, inputs: Mapping[str, torch.Tensor], acc: dict[str, torch.Tensor]) -> None:
        out = model(inputs["image"])
        terms = model.loss(out, inputs["seg"], inputs["lead"], inputs["light"])
        n = torch.tensor(float(inputs["image"].shape[0]), device=inputs["image"].device)
        for name, value in terms.items():
            if name == "total" or name in self.heads:
                acc[f"loss.{name}"] = acc.get(f"loss.{name}", torch.zeros_like(n)) + value.detach().float() * n
        acc["loss.count"] = acc.get("loss.count", torch.zeros_like(n)) + n
        for h in self.heads:
            logits, target = out[f"{h}_logits"], inputs[h]
            pred = logits.argmax(1)                       # (B, ...) class of each pixel / sample
            valid = target != IGNORE_INDEX
            k = acc[f"confusion.{h}"].shape[0]
            idx = target[valid] * k + pred[valid]         # row = true class, column = predicted
            acc[f"confusion.{h}"] += torch.bincount(idx, minlength=k * k).view(k, k).to(torch.float64)

    def val_end(self, acc: Mapping[str, torch.Tensor]) -> dict[str, Any]:
        metrics = super().val_end(acc)
        for h in self.heads:
            cm = acc[f"confusion.{h}"].double().cpu()
            total = float(cm.sum())
            correct = float(cm.diag().sum())
            if h == "seg":
                union = cm.sum(0) + cm.sum(1) - cm.diag()
                iou = [float(cm[i, i] / union[i]) if union[i] > 0 else None for i in range(cm.shape[0])]
                seen = [v for v in iou if v is not None]
                metrics["miou"] = sum(seen) / len(seen) if seen else None
                metrics["iou"] = iou
                metrics["pixel_acc"] = correct / total if total else None
            else:
                metrics[f"{h}_acc"] = correct / total if total else None
                # always answering the most common true class: what an accuracy must beat to mean anything
                metrics[f"{h}_majority"] = float(cm.sum(1).max()) / total if total else None
                metrics[f"{h}_confusion"] = cm.to(torch.int64).tolist()
        return metrics

    def artifacts(self, model: nn.Module, inputs: Mapping[str, torch.Tensor], run: RunDir, step: int) -> None:
        n = min(self.cfg.samples, int(inputs["image"].shape[0]))
        if n <= 0 or "seg" not in self.heads:
            return
        with torch.no_grad():
            pred = model(inputs["image"][:n])["seg_logits"].argmax(1)        # (n, H, W)
        k = self.cfg.model.num_seg_classes - 1
        columns = (("image", inputs["image"][:n], "gray", 1.0),
                   ("segmentation true", inputs["seg"][:n].clamp(min=0), "tab20", float(k)),
                   ("segmentation predicted", pred, "tab20", float(k)))
        draw_grid(run.sample_png(step), columns, f"{self.name} step {step}: {n} fixed val frames")


def run(cfg: TrainDPNConfig, progress: Any = None) -> TrainSummary:
    """Train the DPN as ``cfg`` says into ``cfg.train.out`` (see :func:`pipelines.train.loop.train`).

    With ``class_weights="stats"`` the lead and light class weights come from the dataset's
    ``stats.json`` (train split) and are written into the network config, so ``config.json`` and every
    checkpoint hold the weights actually used.
    """
    if cfg.class_weights == "stats":
        model = cfg.model
        weights = {f"{h}_class_weights": stats_class_weights(cfg.train.dataset, h, getattr(model, f"num_{h}_classes"),
                                                             cfg.train.cache_dir)
                   for h in ("lead", "light") if h in cfg.heads}
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(model, **weights))
    return train(DPNStage(cfg), progress=progress)
