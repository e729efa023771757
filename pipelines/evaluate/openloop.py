"""Open-loop evaluation of a policy: waypoint and speed errors per command branch, and ``datakit evaluate``.

The metrics (``docs/evaluation.md`` § Open loop), for every branch (follow, straight, left, right) and
over all samples:

- ``w5_l1``, ``w10_l1``: mean L1 distance |Δx| + |Δy| between the predicted and the target waypoint at
  5 m and at 10 m ahead (m), over the samples whose target exists (``waypoints_valid``);
- ``w5_epe``, ``w10_epe``: mean endpoint error, the Euclidean distance ‖Δ‖ (m), over the same samples;
- ``speed_mae``: mean |predicted − target speed| (m/s) over the samples with a target speed
  (``speed_ahead``: the logged speed 1 s later) — only for a policy with a speed head;
- ``n`` windows, ``w5_n``/``w10_n`` valid waypoints, ``speed_n`` target speeds.

They are computed from sums (:func:`openloop_begin`, :func:`openloop_add`, :func:`openloop_end`), so
the training core adds them over DDP ranks before the means are taken (exact under DDP), and the
train-apn validation and ``datakit evaluate`` are the same computation. (The training loss's
``waypoint`` term is the mean of |Δx| and |Δy| over both waypoints: half the mean of w5_l1 and w10_l1
when both exist.) A mean over no sample is NaN (``null`` in JSON), never 0.

``datakit evaluate RUN [--dataset DS] [--split val]`` (:class:`EvaluateConfig`, :func:`evaluate`) runs
the run's policy over a split — from the images by default, every network computed online as the
closed-loop agent does, or from the caches with ``--cached`` — and writes ``RUN/eval-<split>.json``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Mapping

import torch

from datakit.errors import ConfigError
from datakit.schema import BRANCHES
from pipelines.common.device import set_threads
from pipelines.common.rundir import dataset_identity, jsonable, write_json_atomic
from pipelines.evaluate.policyrun import open_policy_run, policy_batches

__all__ = ["WAYPOINT_NAMES", "GROUPS", "METRICS", "openloop_begin", "openloop_add", "openloop_end", "flat_metrics",
           "format_openloop", "EVAL_FORMAT", "EvaluateConfig", "evaluate"]

#: The waypoints of the policy, near to far (APN K = 2): 5 m and 10 m ahead along the path.
WAYPOINT_NAMES: tuple[str, ...] = ("w5", "w10")
#: Metric groups: every sample, then each command branch (``datakit.schema.BRANCHES``).
GROUPS: tuple[str, ...] = ("all", *BRANCHES)
#: The metrics of each group, in table order.
METRICS: tuple[str, ...] = ("n", "w5_n", "w5_l1", "w5_epe", "w10_n", "w10_l1", "w10_epe", "speed_n", "speed_mae")
_COUNTS = frozenset(("n", *(f"{w}_n" for w in WAYPOINT_NAMES), "speed_n"))
_P = "openloop."                    # prefix of the accumulator names (beside the training core's "loss.")


# ---- the accumulators -------------------------------------------------------------------------------

def openloop_begin(device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """Fresh sums: per branch N (4) and waypoint K (2), float64 so counts and sums stay exact."""
    n, k = len(BRANCHES), len(WAYPOINT_NAMES)
    z = lambda *shape: torch.zeros(shape, dtype=torch.float64, device=device)  # noqa: E731
    return {f"{_P}count": z(n), f"{_P}valid": z(n, k), f"{_P}l1": z(n, k), f"{_P}epe": z(n, k),
            f"{_P}speed_n": z(n), f"{_P}speed_abs": z(n)}


def openloop_add(acc: dict[str, torch.Tensor], waypoints: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
                 command: torch.Tensor, speed: torch.Tensor | None = None,
                 target_speed: torch.Tensor | None = None) -> None:
    """Add one batch.

    Args:
        acc: the sums (:func:`openloop_begin`), updated in place.
        waypoints: (B, K, 2) predicted, m, ego frame.
        target: (B, K, 2) target waypoints (anything where not valid, NaN included).
        valid: (B, K) bool.
        command: (B,) branch 0..3.
        speed: (B,) predicted target speed (m/s), or None without a speed head.
        target_speed: (B,) target speed, NaN where absent.
    """
    n = len(BRANCHES)
    one_hot = torch.nn.functional.one_hot(command.long(), n).to(torch.float64)           # (B, N)
    valid = valid.bool()
    diff = torch.where(valid[..., None], waypoints.double() - target.double(), torch.zeros((), dtype=torch.float64,
                                                                                       device=waypoints.device))
    l1 = diff.abs().sum(-1)                                                               # (B, K)
    epe = diff.square().sum(-1).sqrt()                                                    # (B, K)
    acc[f"{_P}count"] += one_hot.sum(0)
    acc[f"{_P}valid"] += one_hot.T @ valid.double()                                       # (N, B) @ (B, K)
    acc[f"{_P}l1"] += one_hot.T @ l1
    acc[f"{_P}epe"] += one_hot.T @ epe
    if speed is not None and target_speed is not None:
        has = torch.isfinite(target_speed)
        err = torch.where(has, (speed.double() - target_speed.double()).abs(),
                          torch.zeros((), dtype=torch.float64, device=speed.device))      # (B,)
        acc[f"{_P}speed_n"] += one_hot.T @ has.double()
        acc[f"{_P}speed_abs"] += one_hot.T @ err


def _mean(total: float, count: float) -> float:
    return total / count if count > 0 else math.nan


def openloop_end(acc: Mapping[str, torch.Tensor]) -> dict[str, dict[str, float]]:
    """The metrics from the sums: ``{group: {metric: value}}`` for every group of :data:`GROUPS`."""
    count, valid = acc[f"{_P}count"].double().cpu(), acc[f"{_P}valid"].double().cpu()
    l1, epe = acc[f"{_P}l1"].double().cpu(), acc[f"{_P}epe"].double().cpu()
    sn, sa = acc[f"{_P}speed_n"].double().cpu(), acc[f"{_P}speed_abs"].double().cpu()
    rows = [(g, slice(None) if g == "all" else slice(b - 1, b)) for b, g in enumerate(GROUPS)]
    out: dict[str, dict[str, float]] = {}
    for group, sel in rows:
        m: dict[str, float] = {"n": float(count[sel].sum())}
        for k, name in enumerate(WAYPOINT_NAMES):
            v = float(valid[sel, k].sum())
            m[f"{name}_n"] = v
            m[f"{name}_l1"] = _mean(float(l1[sel, k].sum()), v)
            m[f"{name}_epe"] = _mean(float(epe[sel, k].sum()), v)
        m["speed_n"] = float(sn[sel].sum())
        m["speed_mae"] = _mean(float(sa[sel].sum()), m["speed_n"])
        out[group] = {k: (int(v) if k in _COUNTS else v) for k, v in m.items()}
    return out


def flat_metrics(metrics: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
    """One flat dict for ``metrics.jsonl``: the ``all`` group as ``w10_l1``…, each branch as ``left.w10_l1``…"""
    out: dict[str, float] = {}
    for group, values in metrics.items():
        for k, v in values.items():
            out[k if group == "all" else f"{group}.{k}"] = v
    return out


def _cell(v: Any, digits: int = 3) -> str:
    if isinstance(v, int):
        return f"{v:,}"
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def format_openloop(metrics: Mapping[str, Mapping[str, Any]], title: str = "") -> str:
    """A plain-text table: one row per group, the columns of :data:`METRICS`."""
    head = ("group", "windows", "w5 n", "w5 L1 m", "w5 EPE m", "w10 n", "w10 L1 m", "w10 EPE m", "speed n",
            "speed MAE m/s")
    body = [(g, *(_cell(metrics[g].get(k)) for k in METRICS)) for g in GROUPS if g in metrics]
    widths = [max(len(str(r[i])) for r in (head, *body)) for i in range(len(head))]
    lines = [title] if title else []
    lines.append("  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(head, widths))))
    lines += ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
              for r in body]
    return "\n".join(lines)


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
        if self.inputs not in _MEMBERS:
            raise ConfigError(f"--inputs: expected one of {', '.join(_MEMBERS)}, got {self.inputs!r}")
        if not self.split or not all(c.isalnum() or c in "_-" for c in self.split):
            raise ConfigError(f"--split: expected a split name, got {self.split!r}")
        for name, low in (("batch_size", 1), ("workers", 0), ("threads", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ConfigError(f"--{name.replace('_', '-')}: expected an integer ≥ {low}, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def evaluate(cfg: EvaluateConfig) -> dict[str, Any]:
    """Run a train-apn run's policy over ``cfg.split`` and compute its open-loop metrics.

    Returns:
        The document written to ``RUN/eval-<split>.json`` (``docs/evaluation.md`` § Open loop).

    Raises:
        InputNotFoundError: no run or dataset there.
        CheckpointError: the run is not a train-apn run, or its checkpoint is damaged.
        StaleCacheError: ``inputs="caches"`` and a cache differs from what the policy was trained on.
    """
    t0 = time.perf_counter()
    set_threads(cfg.threads)
    pr = open_policy_run(cfg.run, cfg.which, cfg.dataset, cfg.device)
    caches: dict[str, Any] = {}
    acc = openloop_begin(pr.device)
    with torch.inference_mode():
        for b in policy_batches(pr, cfg.split, cfg.inputs, cfg.batch_size, cfg.workers, caches):
            out = pr.net(b.given, b.ego, b.inputs["command"])
            x = b.inputs
            openloop_add(acc, out["waypoints"], x["waypoints"], x["valid"], x["command"], out.get("speed"), x["speed"])
    metrics = openloop_end(acc)
    net, (_, history, skip) = pr.net, pr.read_window(cfg.inputs)
    result = {"format": EVAL_FORMAT, "version": 1, "run": str(pr.run.root),
              "checkpoint": {"which": cfg.which, "step": pr.step}, "combo": net.cfg.combo,
              "merge": net.cfg.merge_kind, "dataset": dataset_identity(pr.dataset), "split": cfg.split,
              "inputs": cfg.inputs, "caches": caches,
              "window": {"history": history, "frame_skip": skip, "pad_history": True},
              "metrics": jsonable(metrics), "seconds": round(time.perf_counter() - t0, 3),
              "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if cfg.write:
        write_json_atomic(pr.run.root / f"eval-{cfg.split}.json", result)
    return result
