"""`datakit stats`: counts per split/town/weather/command and class balance of a dataset, from frames.parquet.

(The per-field ``stats.json`` is written by ingest with ``datakit.dataset.StatsAccumulator``; this
module summarises the frame table for people.)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from datakit.dataset import load_frames, load_index
from datakit.schema import BRANCHES, NUM_LEAD_CLASSES, ROAD_OPTION

__all__ = ["GROUPS", "CLASSES", "ABSENT", "COMMAND_NAMES", "LIGHT_NAMES", "LEAD_CLASS_NAMES", "dataset_stats",
           "print_stats"]

GROUPS: tuple[str, ...] = ("split", "town", "weather", "command")   # counted per value
CLASSES: tuple[str, ...] = ("branch", "light", "lead_class")                 # class balance, also per split
ABSENT = "absent"                      # frames whose source lacks the field (light / lead unknown)

# Readable names of the class values (also used by `datakit show`).
COMMAND_NAMES = {v: k for k, v in ROAD_OPTION.items()}             # RoadOption int → name
LIGHT_NAMES = ("red/yellow", "green/none")                        # light target 0, 1
LEAD_CLASS_NAMES = ("0-10 m", "10-20 m", "20-30 m", "30-40 m", "40-100 m/none")  # lead_class 0..4
assert len(LEAD_CLASS_NAMES) == NUM_LEAD_CLASSES


def _label(column: str, value: Any) -> str:
    """A readable label for one value of a frames.parquet column."""
    if value is None:
        return ABSENT
    names = {"command": COMMAND_NAMES, "branch": dict(enumerate(BRANCHES)),
             "light": dict(enumerate(LIGHT_NAMES)), "lead_class": dict(enumerate(LEAD_CLASS_NAMES))}.get(column)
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
