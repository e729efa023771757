"""The figures of a run: ``curves.png`` (losses, the stage's validation metrics and the learning rate against
step) and the per-validation sample grids of ``samples/``.

``curves.png`` is drawn from ``metrics.jsonl`` alone (the figure is a pure function of the log), with matplotlib's Agg
canvas and no pyplot state, written through ``datakit.outputs.atomic_path`` (a temporary file and a rename: a
link planted at either name is replaced, never written through).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import torch

from datakit.outputs import atomic_path
from pipelines.common.rundir import read_metrics

__all__ = ["draw_curves", "draw_grid"]


def _series(records: Sequence[dict[str, Any]], split: str, name: str) -> tuple[list[int], list[float]]:
    xs, ys = [], []
    for r in records:
        v = r.get(name)
        if r.get("split") == split and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            xs.append(int(r["step"]))
            ys.append(float(v))
    return xs, ys


def draw_curves(metrics: Path, out: Path, panels: Sequence[tuple[str, ...]] = (), title: str = "",
                loss: str = "total") -> Path:
    """Redraw ``out`` from the records of ``metrics``.

    Args:
        metrics: the run's ``metrics.jsonl``.
        out: the PNG to write (``curves.png``).
        panels: groups of validation metric names, one panel each (e.g. ``("msssim", "copy_msssim")``).
        title: the figure title (stage and run).
        loss: the loss term drawn in the first panel, train and val.

    Returns:
        ``out``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    records = read_metrics(metrics) if Path(metrics).exists() else []
    n = 2 + len(panels)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(6.0 * cols, 3.4 * rows), dpi=72)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.9, wspace=0.22, hspace=0.45)
    axes = [fig.add_subplot(rows, cols, i + 1) for i in range(n)]

    ax = axes[0]
    for split, style in (("train", "-"), ("val", "o-")):
        xs, ys = _series(records, split, loss)
        if xs:
            ax.plot(xs, ys, style, label=f"{split} {loss}", markersize=3, linewidth=1.2)
    ax.set_title("loss")
    for i, names in enumerate(panels, start=1):
        ax = axes[i]
        for name in names:
            xs, ys = _series(records, "val", name)
            if xs:
                ax.plot(xs, ys, "o-", label=name, markersize=3, linewidth=1.2)
        ax.set_title("val " + ", ".join(names))
    ax = axes[-1]
    xs, ys = _series(records, "train", "lr")
    if xs:
        ax.plot(xs, ys, "-", label="lr", linewidth=1.2)
        if min(ys) > 0 and max(ys) / min(ys) > 20:
            ax.set_yscale("log")
    ax.set_title("learning rate")
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    with atomic_path(Path(out), fsync=False) as tmp, open(tmp, "r+b") as f:
        fig.savefig(f, format="png")
    return out


def draw_grid(out: Path, columns: Sequence[tuple[str, torch.Tensor, str, float]], title: str) -> Path:
    """A PNG grid, one column per ``(label, images, colormap, vmax)`` and one row per sample.

    ``images`` are (n, 1, H, W) or (n, H, W): frames in [0, 1] (``"gray"``, 1.0) or label maps
    (e.g. ``"tab20"``, 22 for the CARLA tags). Each column is one mosaic image (one axes, fast to draw).
    """
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = int(columns[0][1].shape[0])
    fig = Figure(figsize=(1.8 * len(columns), 1.8 * n + 0.5), dpi=80)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.02, right=0.98, bottom=0.02, top=1 - 0.5 / (1.8 * n + 0.5), wspace=0.05)
    for c, (label, images, cmap, vmax) in enumerate(columns):
        img = images.detach().float().cpu()
        img = img[:, 0] if img.dim() == 4 else img                             # (n, H, W)
        pad = torch.full((n, max(1, img.shape[1] // 16), img.shape[2]), float("nan"))
        mosaic = torch.cat([img, pad], dim=1).flatten(0, 1)[: -pad.shape[1]]     # (n·(H + pad) − pad, W)
        ax = fig.add_subplot(1, len(columns), c + 1)
        ax.imshow(np.ma.masked_invalid(mosaic.numpy()), cmap=cmap, vmin=0, vmax=vmax, interpolation="nearest")
        ax.set_axis_off()
        ax.set_title(label, fontsize=8)
    fig.suptitle(title, fontsize=8)
    out = Path(out)
    with atomic_path(out, fsync=False) as tmp, open(tmp, "r+b") as f:
        fig.savefig(f, format="png")
    return out
