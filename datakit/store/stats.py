"""Dataset statistics: ``stats.json`` (per-field moments and class histograms, accumulated by ingest)
and ``datakit stats`` (counts per split/town/weather/command and class balance, from ``frames.parquet``)."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any, Mapping

from datakit.errors import IndexMismatchError, InputNotFoundError
from datakit.limits import DEFAULT_LIMITS, Limits
from datakit.safejson import JSONDecodeProblem, read_json_file
from datakit.schema import BRANCHES, COMMAND_NAMES, LEAD_CLASS_NAMES, LIGHT_NAMES, F, T
from datakit.store.frames import Col, load_frames
from datakit.store.index import DatasetPaths, load_index

__all__ = ["HISTOGRAM_FIELDS", "MAX_LIST_LEAVES", "StatsAccumulator", "sample_numeric_fields", "load_stats",
           "stats_problem",
           "GROUPS", "CLASSES", "ABSENT", "dataset_stats", "print_stats"]

# Class histograms kept in stats.json: name → where the value comes from.
HISTOGRAM_FIELDS: tuple[str, ...] = (Col.BRANCH, Col.COMMAND, Col.LIGHT, Col.LEAD_CLASS)
ABSENT = "absent"    # histogram bin / label of frames whose source lacks the field (light, lead unknown)


# A list longer than this is not summarised element-wise (an unknown 800 KB array must not become
# 100,000 statistics fields); the schema's vectors (vec3, imu, ego_state) are far shorter.
MAX_LIST_LEAVES = 64


class _Budget:
    """How many more numeric leaves one sample may add (``Limits.max_numeric_leaves``)."""

    def __init__(self, left: int) -> None:
        self.left = left


def _flatten_dict(prefix: str, value: dict[str, Any], out: dict[str, float], budget: _Budget) -> None:
    # exact type tests: bool (a subclass of int) is a flag, not a number; strings and None are skipped
    for k, v in value.items():
        if budget.left <= 0:
            return
        t = type(v)
        if t is float or t is int:
            out[prefix + k] = v
            budget.left -= 1
        elif t is dict:
            _flatten_dict(f"{prefix}{k}.", v, out, budget)
        elif (t is list or t is tuple) and len(v) <= MAX_LIST_LEAVES:
            _flatten_list(prefix + k, v, out, budget)


def _flatten_list(prefix: str, value: list[Any], out: dict[str, float], budget: _Budget) -> None:
    for i, v in enumerate(value):
        if budget.left <= 0:
            return
        t = type(v)
        if t is float or t is int:
            out[f"{prefix}[{i}]"] = v
            budget.left -= 1
        elif t is dict:
            _flatten_dict(f"{prefix}[{i}].", v, out, budget)
        elif (t is list or t is tuple) and len(v) <= MAX_LIST_LEAVES:
            _flatten_list(f"{prefix}[{i}]", v, out, budget)


# Measurement fields left out of the numeric statistics: identifiers and variable-length lists.
_STATS_SKIP = (F.FRAME, F.ROUTE, F.COMMAND)
# Targets that are class labels: histograms, not means.
_TARGET_CLASSES = (T.LEAD_CLASS, T.LIGHT, T.BRANCH, T.WAYPOINTS, T.WAYPOINTS_VALID)


def sample_numeric_fields(measurement: Mapping[str, Any], targets: Mapping[str, Any],
                          max_leaves: int = DEFAULT_LIMITS.max_numeric_leaves) -> dict[str, float]:
    """The numeric leaves of one sample that ``stats.json`` summarises.

    Targets come first (prefixed ``targets.``; waypoints only where ``waypoints_valid`` is true), then
    the measurement's leaves by path (``control.steer``, ``imu.accelerometer[2]``), in record order,
    at most ``max_leaves`` in all; lists longer than :data:`MAX_LIST_LEAVES` are left out.
    """
    out: dict[str, float] = {}
    budget = _Budget(max_leaves)
    _flatten_dict("targets.", {k: v for k, v in targets.items() if k not in _TARGET_CLASSES}, out, budget)
    valid = targets.get(T.WAYPOINTS_VALID) or []
    for i, wp in enumerate(targets.get(T.WAYPOINTS) or []):
        if i < len(valid) and valid[i]:
            _flatten_list(f"targets.{T.WAYPOINTS}[{i}]", wp, out, budget)
    _flatten_dict("", {k: v for k, v in measurement.items() if k not in _STATS_SKIP}, out, budget)
    return out


class StatsAccumulator:
    """Count/mean/M2/min/max per numeric field and class histograms.

    Frames are buffered and folded in as one batch (numpy) whenever the state is read; batches
    (one per episode, possibly built in workers) are merged in episode order with Chan's parallel
    update, so the result is identical whatever the number of workers.
    """

    def __init__(self) -> None:
        self.fields: dict[str, list[float]] = {}     # name → [count, mean, M2, min, max]
        self.histograms: dict[str, Counter[str]] = {h: Counter() for h in HISTOGRAM_FIELDS}
        self.frames = 0
        self._pending: dict[str, list[float]] = {}

    def add(self, numeric: Mapping[str, float], classes: Mapping[str, Any]) -> None:
        """Add one frame: its numeric fields and its class labels (None → ``absent``)."""
        self.frames += 1
        pending = self._pending
        for name, x in numeric.items():
            column = pending.get(name)
            if column is None:
                pending[name] = [x]
            else:
                column.append(x)
        for h in HISTOGRAM_FIELDS:
            v = classes.get(h)
            self.histograms[h][ABSENT if v is None else str(v)] += 1

    def _flush(self) -> None:
        import numpy as np

        pending, self._pending = self._pending, {}
        for name, values in pending.items():
            x = np.asarray(values, dtype=np.float64)
            mean = float(x.mean())
            self._fold(name, [float(len(x)), mean, float(((x - mean) ** 2).sum()),
                              float(x.min()), float(x.max())])

    def _fold(self, name: str, other: list[float]) -> None:
        s = self.fields.get(name)
        if s is None:
            self.fields[name] = list(other)
            return
        nb, mb, m2b, lo, hi = other
        na = s[0]
        n = na + nb
        d = mb - s[1]
        s[1] = s[1] + d * nb / n
        s[2] = s[2] + m2b + d * d * na * nb / n
        s[0] = n
        s[3] = min(s[3], lo)
        s[4] = max(s[4], hi)

    def merge(self, other: "StatsAccumulator") -> None:
        """Fold another accumulator (a later episode) into this one."""
        self._flush()
        other._flush()
        self.frames += other.frames
        for name, values in other.fields.items():
            self._fold(name, values)
        for h, c in other.histograms.items():
            self.histograms.setdefault(h, Counter()).update(c)

    def to_state(self) -> dict[str, Any]:
        """Exact, JSON-serialisable state (for the resume journal)."""
        self._flush()
        return {"frames": self.frames, "fields": self.fields,
                "histograms": {h: dict(c) for h, c in self.histograms.items()}}

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> "StatsAccumulator":
        """Inverse of :meth:`to_state`."""
        acc = cls()
        acc.frames = int(state["frames"])
        acc.fields = {k: [float(x) for x in v] for k, v in state["fields"].items()}
        acc.histograms = {h: Counter(c) for h, c in state["histograms"].items()}
        return acc

    def summary(self) -> dict[str, Any]:
        """The ``stats.json`` block: frames, per-field count/mean/std/min/max, histograms."""
        self._flush()
        fields = {}
        for name in sorted(self.fields):
            n, mean, m2, lo, hi = self.fields[name]
            fields[name] = {"count": int(n), "mean": mean, "std": math.sqrt(max(m2, 0.0) / n),
                            "min": lo, "max": hi}
        hist = {h: dict(sorted(c.items())) for h, c in sorted(self.histograms.items())}
        return {"frames": self.frames, "fields": fields, "histograms": hist}


def load_stats(root: Path) -> dict[str, Any]:
    """Read ``stats.json`` of a dataset.

    Raises:
        InputNotFoundError: the file is missing.
    """
    path = DatasetPaths(Path(root)).stats
    if not path.exists():
        raise InputNotFoundError(f"{path}: missing; re-run `datakit ingest`")
    try:
        stats = read_json_file(path, str(path), Limits(max_json_bytes=2 * 2**30, max_json_depth=16))
    except (JSONDecodeProblem, OSError) as e:
        raise IndexMismatchError(f"{e}; re-run `datakit ingest`") from e
    problem = stats_problem(stats)
    if problem is not None:
        raise IndexMismatchError(f"{path}: {problem}; re-run `datakit ingest`")
    return stats


def stats_problem(stats: Any) -> str | None:
    """What in a parsed ``stats.json`` is not of the documented shape (None when nothing is): frames
    an integer >= 0; every field {count integer >= 0, mean/std/min/max finite numbers}; histograms
    of integer counts; the same for each split block."""
    blocks = [("", stats)]
    if isinstance(stats, dict) and isinstance(stats.get("splits"), dict):
        blocks += [(f"splits.{k}.", v) for k, v in stats["splits"].items()]
    for where, block in blocks:
        if not isinstance(block, dict) or type(block.get("frames")) is not int or block["frames"] < 0:
            return f"{where}frames must be an integer >= 0"
        fields = block.get("fields", {})
        if not isinstance(fields, dict):
            return f"{where}fields must be an object"
        for name, f in fields.items():
            ok = isinstance(f, dict) and type(f.get("count")) is int and f["count"] >= 0 and all(
                type(f.get(k)) in (int, float) and math.isfinite(f[k]) for k in ("mean", "std", "min", "max"))
            if not ok:
                return f"{where}fields[{name!r:.60}] must hold count (integer) and finite mean/std/min/max"
        hist = block.get("histograms", {})
        if not isinstance(hist, dict) or not all(isinstance(h, dict) and all(type(n) is int and n >= 0
                                                                             for n in h.values())
                                                 for h in hist.values()):
            return f"{where}histograms must map class labels to integer counts"
    return None


# ---- `datakit stats` ----------------------------------------------------------------------------

GROUPS: tuple[str, ...] = (Col.SPLIT, Col.TOWN, Col.WEATHER, Col.COMMAND)   # counted per value
CLASSES: tuple[str, ...] = (Col.BRANCH, Col.LIGHT, Col.LEAD_CLASS)            # class balance, also per split


def _label(column: str, value: Any) -> str:
    """A readable label for one value of a frames.parquet column."""
    if value is None:
        return ABSENT
    names = {Col.COMMAND: COMMAND_NAMES, Col.BRANCH: dict(enumerate(BRANCHES)),
             Col.LIGHT: dict(enumerate(LIGHT_NAMES)), Col.LEAD_CLASS: dict(enumerate(LEAD_CLASS_NAMES))}.get(column)
    if names is None:
        return str(value)
    return f"{value} {names[value]}" if value in names else f"{value} (unknown)"


def _counts(values: list[Any], column: str) -> dict[str, int]:
    """Counts per label, sorted by value (absent last)."""
    counts: dict[Any, int] = {}
    for v in values:
        counts[v] = counts.get(v, 0) + 1
    order = sorted((v for v in counts if v is not None), key=lambda v: (isinstance(v, str), v))
    if None in counts:
        order.append(None)
    return {_label(column, v): counts[v] for v in order}


def dataset_stats(path: Path | str) -> dict[str, Any]:
    """Summarise a dataset's frames: counts per group and class balance, overall and per split.

    Args:
        path: the dataset directory.

    Returns:
        ``{"dataset", "frames", "frames_seen", "frames_quarantined", "episodes", "shards",
        "counts": {group: {label: n}}, "balance": {class: {label: n}},
        "splits": {split: {class: {label: n}}}}``; labels are ``"value name"`` (e.g.
        ``"4 LANEFOLLOW"``, ``"0 follow"``) and ``"absent"`` for frames whose source lacks the field.

    Raises:
        InputNotFoundError: not a dataset, or frames.parquet is missing.
    """
    root = Path(path)
    index = load_index(root)
    table = load_frames(root)
    cols = {c: table.column(c).to_pylist() for c in set(GROUPS) | set(CLASSES)}
    out: dict[str, Any] = {
        "dataset": str(root),
        "frames": table.num_rows,
        "frames_seen": index.get("frames_seen"),
        "frames_quarantined": index.get("frames_quarantined"),
        "episodes": len(index.get("episodes") or {}),
        "shards": len(index.get("shards") or []),
        "counts": {g: _counts(cols[g], g) for g in GROUPS},
        "balance": {c: _counts(cols[c], c) for c in CLASSES},
        "splits": {},
    }
    for split in sorted({s for s in cols["split"] if s is not None}):
        rows = [i for i, s in enumerate(cols["split"]) if s == split]
        out["splits"][split] = {c: _counts([cols[c][i] for i in rows], c) for c in CLASSES}
    return out


def print_stats(stats: Mapping[str, Any], console: Any = None) -> None:
    """Print :func:`dataset_stats` output as rich tables: one per group, one per class with a column per split."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    console.print(f"[bold]{stats['dataset']}[/bold]: {stats['frames']:,} frames in {stats['episodes']} episodes, "
                  f"{stats['shards']} shards (seen {stats['frames_seen']}, quarantined {stats['frames_quarantined']})")

    def share(n: int, total: int) -> str:
        return f"{n:,} ({100.0 * n / (total or 1):.1f}%)"

    for group, counts in stats["counts"].items():
        t = Table(title=f"frames per {group}", title_justify="left")
        t.add_column("value")
        t.add_column("frames", justify="right")
        total = sum(counts.values())
        for label, n in counts.items():
            t.add_row(label, share(n, total))
        console.print(t)
    splits = stats["splits"]
    for cls in CLASSES:
        t = Table(title=f"class balance: {cls}", title_justify="left")
        t.add_column("value")
        t.add_column("all", justify="right")
        for split in splits:
            t.add_column(split, justify="right")
        overall = stats["balance"][cls]
        totals = {split: sum(splits[split][cls].values()) for split in splits}
        for label, n in overall.items():
            t.add_row(label, share(n, sum(overall.values())),
                      *(share(splits[split][cls].get(label, 0), totals[split]) for split in splits))
        console.print(t)
