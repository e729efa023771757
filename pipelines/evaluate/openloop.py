"""``datakit evaluate RUN``: the open-loop metrics (:mod:`pipelines.common.waypoint_metrics`) of a policy on a split.

``datakit evaluate RUN [--dataset DS] [--split val]`` (:class:`EvaluateConfig`, :func:`evaluate`) runs
the run's policy over a split — from the images by default, every network computed online as the
closed-loop agent does, or from the caches with ``--cached`` — and writes ``RUN/eval-<split>.json``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch

from datakit.errors import ConfigError
from datakit.logs import logs_summary
from datakit.options import BATCH, THREADS, WORKERS, Choice, Flag, check_options
from datakit.safejson import jsonable, write_json_atomic
from pipelines.common.checkpoint import WHICH
from pipelines.common.device import DEVICES, set_threads
from pipelines.common.rundir import dataset_identity
from pipelines.common.waypoint_metrics import openloop_add, openloop_begin, openloop_end
from pipelines.evaluate.batches import policy_batches
from pipelines.policy import load_policy

__all__ = ["EVAL_FORMAT", "EvaluateConfig", "EvaluateSummary", "evaluate"]


# ---- datakit evaluate RUN ---------------------------------------------------------------------------

EVAL_FORMAT = "datakit-eval-openloop"
_MEMBERS = ("images", "caches")


@dataclass
class EvaluateConfig:
    """``datakit evaluate RUN``: the open-loop metrics of a train-apn run's policy on one split."""

    run: str = ""                      # the train-apn run directory
    dataset: str = ""                  # processed dataset ("" → the one the run was trained on)
    split: str = "val"                 # split evaluated
    which: str = "best"                # checkpoint: best | latest
    inputs: str = "images"             # images: every network runs on the frames (as in closed loop);
    #                                    caches: the frozen networks' vectors from their caches (as in training)
    batch_size: int = 64               # windows per forward pass
    workers: int = 1                   # loader worker processes
    threads: int = 0                   # torch intra-op threads (0: torch's default)
    device: str = "auto"               # auto | cpu | cuda
    write: bool = True                 # write RUN/eval-<split>.json

    def __post_init__(self) -> None:
        self.run, self.dataset = str(self.run), str(self.dataset or "")
        if not self.run:
            raise ConfigError("RUN: give a train-apn run directory")
        check_options(self, which=Choice(WHICH), inputs=Choice(_MEMBERS), batch_size=BATCH, workers=WORKERS,
                      threads=THREADS, device=Choice(DEVICES), write=Flag())
        if not isinstance(self.split, str) or not self.split or not all(c.isalnum() or c in "_-" for c in self.split):
            raise ConfigError(f"--split: expected a split name, got {self.split!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class EvaluateSummary:
    """What ``datakit evaluate`` computed: the document of ``RUN/eval-<split>.json``; ``line()`` closes the command."""

    doc: dict[str, Any]
    path: Path | None                  # where it was written (None with ``write=False``)

    def line(self) -> str:
        m = self.doc["metrics"]["all"]
        w10 = "—" if m["w10_l1"] is None else f"{m['w10_l1']:.3f} m"
        where = f" → {self.path}" if self.path is not None else ""
        return (f"evaluate: {m['n']:,} windows of {self.doc['split']}, w10 L1 {w10} "
                f"in {self.doc['seconds']:.1f} s{where}")


@logs_summary
def evaluate(cfg: EvaluateConfig, progress: Callable[[int, int], None] | None = None) -> EvaluateSummary:
    """Run a train-apn run's policy over ``cfg.split`` and compute its open-loop metrics.

    Args:
        cfg: the run, split, inputs and device.
        progress: called as ``progress(windows_done, windows_total)`` after every batch.

    Returns:
        The summary; its ``doc`` is written to ``RUN/eval-<split>.json`` (``docs/evaluation.md`` § Open loop).

    Raises:
        InputNotFoundError: no run or dataset there.
        CheckpointError: the run is not a train-apn run, or its checkpoint is damaged.
        StaleCacheError: ``inputs="caches"`` and a cache differs from what the policy was trained on.
    """
    t0 = time.perf_counter()
    set_threads(cfg.threads)
    policy = load_policy(cfg.run, cfg.which, device=cfg.device)
    dataset = cfg.dataset or policy.dataset
    caches: dict[str, Any] = {}
    acc = openloop_begin(policy.device)
    done = 0
    with torch.inference_mode():
        for b in policy_batches(policy, cfg.split, cfg.inputs, cfg.batch_size, cfg.workers, caches, dataset):
            out = policy.network(b.given, b.ego, b.inputs["command"], b.inputs["measured_speed"])
            x = b.inputs
            openloop_add(acc, out["waypoints"], x["waypoints"], x["valid"], x["command"], out.get("speed"), x["speed"])
            done += len(b.batch["key"])
            if progress is not None:
                progress(done, b.windows)
    metrics = openloop_end(acc)
    net, (_, history, skip) = policy.network, policy.read_window(cfg.inputs)
    result = {"format": EVAL_FORMAT, "version": 1, "run": str(policy.run),
              "checkpoint": {"which": cfg.which, "step": policy.step}, "combo": net.cfg.combo,
              "merge": net.cfg.merge_kind, "dataset": dataset_identity(dataset), "split": cfg.split,
              "inputs": cfg.inputs, "caches": caches,
              "window": {"history": history, "frame_skip": skip, "pad_history": True},
              "metrics": jsonable(metrics), "seconds": round(time.perf_counter() - t0, 3),
              "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    path = policy.run / f"eval-{cfg.split}.json" if cfg.write else None
    if path is not None:
        write_json_atomic(path, result)
    summary = EvaluateSummary(result, path)
    return summary
