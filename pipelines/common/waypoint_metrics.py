"""Open-loop waypoint and speed errors per command branch, as sums: added over batches and DDP ranks, then meaned.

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
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import torch

from datakit.schema import BRANCHES

__all__ = ["WAYPOINT_NAMES", "GROUPS", "METRICS", "openloop_begin", "openloop_add", "openloop_end", "flat_metrics",
           "format_openloop"]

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
