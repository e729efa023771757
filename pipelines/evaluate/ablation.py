"""Feature ablation over the merge inputs (the paper's Table V): how much each embedding moves the waypoints.

For every frame of a split, the trained ensemble embeds it (ℓ_t, ℓ_{t+1}, η_t, δ_t — those the
combination uses), then captum's ``FeatureAblation`` zeroes one embedding at a time at the merge
input (baseline 0, one feature group per embedding) and measures the change of each predicted
waypoint; the ablation value of an embedding for a waypoint is ``|Δx| + |Δy|`` (m, paper Eq. 4),
short term = w_near (5 m), long term = w_far (10 m). Values are averaged over the path points of each
path type (Eq. 5): the frames whose routing command is a left turn, a right turn, straight through a
junction, or lane following (the paper reports left, right and straight).

The paper's ranking for reference (conv merge; the paper names no town, the authors' code ablates on Town01 data):
η_t > ℓ_{t+1} > δ_t >> ℓ_t.

``datakit ablate RUN [--dataset DS] [--split val]`` (:class:`AblateConfig`, :func:`run`) writes
``RUN/ablation-<split>.json`` (the table, per-path counts, rankings, the paper's values beside),
``RUN/ablation-<split>.txt`` and ``RUN/ablation-<split>.png`` (the along-path plots of the longest
left and right turn of the split, turns shaded).

Shape legend: B batch, P embeddings, D latent, K waypoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch

from datakit.logs import logs_summary
from pipelines.scoring.reference import EMBEDDING_SYMBOLS, HORIZONS, PAPER_ORDER, PAPER_TABLE_V, PATH_TYPES

__all__ = ["ABLATION_FORMAT", "ablate_embeddings", "AblationTable", "summarise", "along_path", "plot_along_path",
           "AblateConfig", "AblateSummary", "run"]

ABLATION_FORMAT = "datakit-ablation"



def ablate_embeddings(decide: Any, embeddings: torch.Tensor, command: torch.Tensor) -> np.ndarray:
    """``|Δx| + |Δy|`` of every waypoint when each embedding is zeroed at the merge input.

    Args:
        decide: ``Ensemble.decide`` (or any ``(embeddings (B, P, D), command (B,)) -> {"waypoints": (B, K, 2)}``).
        embeddings: (B, P, D) the stacked embeddings of a batch.
        command: (B,) branch indices.

    Returns:
        (B, P, K) float64 ablation values, m.
    """
    from captum.attr import FeatureAblation

    b, p, d = embeddings.shape
    mask = torch.arange(p, device=embeddings.device).view(1, p, 1).expand(1, p, d)   # one group per embedding
    with torch.no_grad():
        k = int(decide(embeddings, command)["waypoints"].shape[1])
    out = np.zeros((b, p, k))
    for w in range(k):
        for axis in range(2):
            def forward(e: torch.Tensor, c: torch.Tensor, w: int = w, axis: int = axis) -> torch.Tensor:
                return decide(e, c)["waypoints"][:, w, axis]                        # (B,)
            with torch.no_grad():
                attr = FeatureAblation(forward).attribute(embeddings, baselines=0.0, feature_mask=mask,
                                                          additional_forward_args=(command,))   # (B, P, D)
            out[:, :, w] += attr[:, :, 0].abs().double().cpu().numpy()      # every element of a group is equal
    return out


@dataclass
class AblationTable:
    """Mean ablation value per path type × horizon × embedding, with the number of path points."""

    embeddings: tuple[str, ...]                                  # in the ensemble's stacking order
    values: dict[str, dict[str, dict[str, float]]]               # path → horizon → embedding → m
    counts: dict[str, int]                                        # path → frames averaged
    ranking: dict[str, list[str]] = field(default_factory=dict)  # path → embeddings, most important first

    def to_dict(self) -> dict[str, Any]:
        return {"embeddings": list(self.embeddings), "symbols": {e: EMBEDDING_SYMBOLS[e] for e in self.embeddings},
                "values": self.values, "counts": self.counts, "ranking": self.ranking,
                "paper": {"table": "V", "values": PAPER_TABLE_V,
                          "ranking": ["eta", "latent_next", "dpn_latent", "latent_t"],
                          "note": "the paper's Table V (MPN+DPN+BRN, conv merge; CARLA Town01 in the authors' code); "
                                  "a reference, not a comparable figure"}}

    def to_text(self) -> str:
        """The table as the paper prints it (columns δ_t, η_t, ℓ_t, ℓ_{t+1} where present)."""
        cols = [e for e in PAPER_ORDER if e in self.embeddings]
        lines = [f"{'path':<10}{'horizon':<8}{'n':>6}  " + "".join(f"{EMBEDDING_SYMBOLS[e]:>10}" for e in cols)]
        for path, horizons in self.values.items():
            for h in HORIZONS:
                row = horizons[h]
                lines.append(f"{path:<10}{h:<8}{self.counts[path]:>6}  " +
                             "".join(f"{'–':>10}" if row[e] is None or row[e] != row[e] else f"{row[e]:>10.4f}"
                                     for e in cols))
        for path, order in self.ranking.items():
            lines.append(f"ranking {path}: " + " > ".join(EMBEDDING_SYMBOLS[e] for e in order))
        return "\n".join(lines)


def summarise(values: np.ndarray, branches: np.ndarray, embeddings: Sequence[str]) -> AblationTable:
    """Average per-frame ablation values over the path points of each path type (paper Eq. 5).

    Args:
        values: (N, P, K) per-frame ablation values (:func:`ablate_embeddings`), K ≥ 2.
        branches: (N,) the branch of each frame.
        embeddings: the P embedding names, stacking order.

    Returns:
        The table; a path type without frames has NaN values and count 0.
    """
    out: dict[str, dict[str, dict[str, float]]] = {}
    counts: dict[str, int] = {}
    ranking: dict[str, list[str]] = {}
    for path, members in PATH_TYPES.items():
        rows = np.isin(branches, members)
        counts[path] = int(rows.sum())
        mean = values[rows].mean(axis=0) if rows.any() else np.full(values.shape[1:], np.nan)   # (P, K)
        out[path] = {h: {e: float(mean[p, w]) for p, e in enumerate(embeddings)} for w, h in enumerate(HORIZONS)}
        if rows.any():
            total = mean[:, :2].sum(axis=1)                         # short + long
            ranking[path] = [embeddings[p] for p in np.argsort(-total, kind="stable")]
    return AblationTable(tuple(embeddings), out, counts, ranking)


def along_path(values: np.ndarray, branches: np.ndarray, frames: np.ndarray, episode_of: np.ndarray,
               turn: int, context: int = 30) -> tuple[np.ndarray, np.ndarray] | None:
    """The frames around the longest run of ``turn`` (a branch) in one episode, for the along-path plot.

    Returns:
        ``(row indices into values, their branches)`` in frame order, or None when no frame turns so.
    """
    best: tuple[int, int] | None = None
    n = len(branches)
    i = 0
    while i < n:
        if branches[i] != turn:
            i += 1
            continue
        j = i
        while j + 1 < n and branches[j + 1] == turn and episode_of[j + 1] == episode_of[i] \
                and frames[j + 1] == frames[j] + 1:
            j += 1
        if best is None or j - i > best[1] - best[0]:
            best = (i, j)
        i = j + 1
    if best is None:
        return None
    lo, hi = best
    ep = episode_of[lo]
    while lo > 0 and best[0] - lo < context and episode_of[lo - 1] == ep:
        lo -= 1
    while hi + 1 < n and hi - best[1] < context and episode_of[hi + 1] == ep:
        hi += 1
    rows = np.arange(lo, hi + 1)
    return rows, branches[rows]


def plot_along_path(panels: Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray]], embeddings: Sequence[str],
                    horizon: int = 1) -> bytes:
    """PNG bytes of the along-path ablation plots (paper Fig. 6): one panel per (title, frames, values, branches).

    ``values`` (n, P, K) of consecutive frames; the frames whose command is the panel's turn are shaded.
    """
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(panels)
    fig, axes = plt.subplots(1, max(len(panels), 1), figsize=(6.0 * max(len(panels), 1), 3.4), squeeze=False)
    for ax, (title, frames, vals, branches) in zip(axes[0], panels):
        turn = np.isin(branches, (2, 3))
        for f, t in zip(frames, turn):
            if t:
                ax.axvspan(f - 0.5, f + 0.5, color="0.9", lw=0)
        for p, e in enumerate(embeddings):
            ax.plot(frames, vals[:, p, horizon], label=EMBEDDING_SYMBOLS[e], lw=1.4)
        ax.set_title(title)
        ax.set_xlabel("frame (shaded: turning)")
        ax.set_ylabel(f"|Δx| + |Δy| of {'w_far' if horizon else 'w_near'}, m")
        ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


# ---- the stage --------------------------------------------------------------------------------------

@dataclass
class AblateConfig:
    """Options of ``datakit ablate RUN``."""

    run: str = ""                      # a train-apn run (its ensemble is ablated)
    dataset: str = ""                  # processed dataset ("" → the one the run was trained on)
    split: str = "val"                 # the split whose frames are the path points
    which: str = "best"                # checkpoint: best | latest
    inputs: str = "images"             # images: embeddings computed online; caches: from the frozen networks' caches
    batch_size: int = 64               # windows per forward pass
    workers: int = 1                   # loader worker processes
    max_windows: int = 0               # stop after this many windows (0: the whole split)
    device: str = "auto"               # auto | cpu | cuda

    def __post_init__(self) -> None:
        from datakit.errors import ConfigError
        from datakit.options import BATCH, WORKERS, Choice, Int, check_options
        from pipelines.common.checkpoint import WHICH
        from pipelines.common.device import DEVICES

        self.run, self.dataset = str(self.run), str(self.dataset or "")
        if not self.run:
            raise ConfigError("RUN: give a train-apn run directory")
        check_options(self, which=Choice(WHICH), inputs=Choice(("images", "caches")), batch_size=BATCH,
                      workers=WORKERS, max_windows=Int(0, 10**9), device=Choice(DEVICES))
        if not isinstance(self.split, str) or not self.split or not all(c.isalnum() or c in "_-" for c in self.split):
            raise ConfigError(f"--split: expected a split name, got {self.split!r}")


@dataclass
class AblateSummary:
    """What ``datakit ablate`` computed: the document of ``RUN/ablation-<split>.json``.

    ``line()`` closes the command.
    """

    doc: dict[str, Any]
    path: Path

    @property
    def table(self) -> AblationTable:
        d = self.doc
        return AblationTable(tuple(d["embeddings"]), d["values"], d["counts"], d["ranking"])

    def line(self) -> str:
        d = self.doc
        return (f"ablate: {d['windows']:,} windows of {d['split']} ({d['combo']}, {d['merge']}) in "
                f"{d['seconds']:.1f} s → {self.path}")


@logs_summary
def run(cfg: AblateConfig, progress: Callable[[int, int], None] | None = None) -> AblateSummary:
    """Ablate every embedding of a policy over a split: the table, the along-path plots, written into RUN.

    Args:
        cfg: the run, split, inputs, device and how many windows.
        progress: called as ``progress(windows_done, windows_total)`` after every batch.

    Returns:
        The summary; its ``doc`` is written to ``RUN/ablation-<split>.json``.

    Raises:
        CheckpointError: not a train-apn run; ConfigError: a BRN-only policy (one embedding: nothing to rank).
    """
    import time

    from datakit.errors import ConfigError
    from datakit.outputs import write_atomic
    from datakit.safejson import jsonable, write_json_atomic
    from pipelines.evaluate.batches import policy_batches
    from pipelines.policy import load_policy

    t0 = time.perf_counter()
    policy = load_policy(cfg.run, cfg.which, device=cfg.device)
    net = policy.network
    names = tuple(net.embedding_names)
    if len(names) < 2:
        raise ConfigError(f"{policy.run}: a {net.cfg.combo} policy merges one embedding; ablation needs two or "
                          f"more (train mpn+brn, dpn+brn or mpn+dpn+brn)")
    parts, branches, frames, keys = [], [], [], []
    with torch.inference_mode():
        for b in policy_batches(policy, cfg.split, cfg.inputs, cfg.batch_size, cfg.workers, dataset=cfg.dataset):
            n = len(b.batch["key"])
            if cfg.max_windows:
                n = min(n, cfg.max_windows - len(keys))          # the last batch: only the windows still wanted
            given = b.given[:n] if isinstance(b.given, torch.Tensor) else {k: v[:n] for k, v in b.given.items()}
            command = b.inputs["command"][:n]
            vectors = net.embed(given, None if b.ego is None else b.ego[:n])
            stacked = torch.stack([vectors[e] for e in names], dim=1)                  # P × (B, D) -> (B, P, D)
            parts.append(ablate_embeddings(net.decide, stacked, command))
            branches.append(command.cpu().numpy())
            frames.append(b.batch["frame"][:n, -1].numpy())
            keys += list(b.batch["key"][:n])
            total = min(b.windows, cfg.max_windows) if cfg.max_windows else b.windows
            if progress is not None:
                progress(len(keys), total)
            if cfg.max_windows and len(keys) >= cfg.max_windows:
                break
    values, branch, frame = np.concatenate(parts), np.concatenate(branches), np.concatenate(frames)
    table = summarise(values, branch, names)
    episodes = np.array([k.rpartition("_")[0] for k in keys])
    _, episode_of = np.unique(episodes, return_inverse=True)
    panels = []
    for title, turn in (("left turn", 2), ("right turn", 3)):
        found = along_path(values, branch, frame, episode_of, turn)
        if found is not None:
            rows, b = found
            panels.append((f"{title} ({episodes[rows[0]]})", frame[rows], values[rows], b))
    stem = policy.run / f"ablation-{cfg.split}"
    if panels:
        write_atomic(stem.with_suffix(".png"), plot_along_path(panels, names))
    doc = {"format": ABLATION_FORMAT, "version": 1, "run": str(policy.run), "combo": net.cfg.combo,
           "merge": net.cfg.merge_kind, "checkpoint": {"which": cfg.which, "step": policy.step}, "split": cfg.split,
           "inputs": cfg.inputs, "windows": len(keys), **table.to_dict(),
           "plots": [p[0] for p in panels], "seconds": round(time.perf_counter() - t0, 3)}
    doc = jsonable(doc)                  # NaN (a path type without frames) → null, in the file and the result
    write_json_atomic(stem.with_suffix(".json"), doc)
    write_atomic(stem.with_suffix(".txt"), (table.to_text() + "\n").encode())
    summary = AblateSummary(doc, stem.with_suffix(".json"))
    return summary
