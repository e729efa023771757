"""The processed dataset directory: its paths, index.json, frames.parquet, stats.json, quarantine.jsonl.

Layout (``docs/dataset-format.md``)::

    dataset/
      shards/{split}-{NNNNNN}.tar           WebDataset shards (``datakit.shards``)
      shards/{split}-{NNNNNN}.offsets.json  member offsets of every sample
      index.json                            schema version, config, counts, episodes, splits, shards
      frames.parquet                        one row per ingested frame
      stats.json                            per-field mean/std/min/max, class histograms
      quarantine.jsonl                      one JSON line per quarantined frame or episode
      config.json                           the resolved IngestConfig

``index.json`` is written last, so its presence marks a complete dataset.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from datakit.errors import IndexMismatchError, InputNotFoundError, SchemaError
from datakit.schema import DATASET_SCHEMA_VERSION, F, T
from datakit.shards import PARTIAL_SUFFIX, ShardInfo

__all__ = [
    "SHARDS_DIR",
    "INDEX_FILE",
    "FRAMES_FILE",
    "STATS_FILE",
    "QUARANTINE_FILE",
    "CONFIG_FILE",
    "JOURNAL_FILE",
    "FRAME_COLUMNS",
    "HISTOGRAM_FIELDS",
    "DatasetPaths",
    "shard_name",
    "write_json",
    "load_index",
    "shard_entries",
    "write_frames",
    "load_frames",
    "Quarantine",
    "load_quarantine",
    "StatsAccumulator",
    "sample_numeric_fields",
    "load_stats",
]

SHARDS_DIR = "shards"
INDEX_FILE = "index.json"
FRAMES_FILE = "frames.parquet"
STATS_FILE = "stats.json"
QUARANTINE_FILE = "quarantine.jsonl"
CONFIG_FILE = "config.json"
JOURNAL_FILE = ".ingest-journal.jsonl"   # progress of an unfinished ingest run; removed at the end

# frames.parquet columns, in order; light and lead_class are null when the source lacks them.
FRAME_COLUMNS: tuple[str, ...] = ("key", "episode", "frame", "split", "town", "weather", "command",
                                  "branch", "speed", "light", "lead_class", "shard", "position")
# Class histograms kept in stats.json: name → where the value comes from.
HISTOGRAM_FIELDS: tuple[str, ...] = ("branch", "command", "light", "lead_class")
_ABSENT = "absent"                        # histogram bin of frames whose source lacks the field


def shard_name(split: str, number: int) -> str:
    """The file name of a split's ``number``-th shard: ``train-000000.tar``."""
    return f"{split}-{number:06d}.tar"


@dataclass(frozen=True)
class DatasetPaths:
    """Where each file of a dataset directory lives."""

    root: Path

    @property
    def shards(self) -> Path:
        return self.root / SHARDS_DIR

    @property
    def index(self) -> Path:
        return self.root / INDEX_FILE

    @property
    def frames(self) -> Path:
        return self.root / FRAMES_FILE

    @property
    def stats(self) -> Path:
        return self.root / STATS_FILE

    @property
    def quarantine(self) -> Path:
        return self.root / QUARANTINE_FILE

    @property
    def config(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def journal(self) -> Path:
        return self.root / JOURNAL_FILE

    def shard(self, split: str, number: int) -> Path:
        """Final path of a split's ``number``-th shard."""
        return self.shards / shard_name(split, number)

    def outputs(self) -> list[Path]:
        """Every file an ingest run writes (existing ones only), shards included."""
        fixed = [self.index, self.frames, self.stats, self.quarantine, self.config, self.journal]
        found = [p for p in fixed if p.exists()] + sorted(self.root.glob("*" + PARTIAL_SUFFIX))
        if self.shards.is_dir():
            found += sorted(self.shards.iterdir())
        return found


def write_json(path: Path, obj: Any, indent: int | None = 1) -> None:
    """Write JSON atomically (temporary name, then rename); NaN/inf are refused."""
    tmp = path.with_name(path.name + PARTIAL_SUFFIX)
    try:
        text = json.dumps(obj, indent=indent, allow_nan=False)
    except ValueError as e:   # json's own message names neither the file nor the cause
        raise ValueError(f"{path}: not written, a value is NaN or infinite, which JSON cannot hold ({e})") from e
    tmp.write_text(text + "\n")
    os.replace(tmp, path)


def load_index(root: Path) -> dict[str, Any]:
    """Read and sanity-check ``index.json`` of a dataset.

    Args:
        root: the dataset directory.

    Returns:
        The parsed index (see ``docs/dataset-format.md``).

    Raises:
        InputNotFoundError: there is no index.json (not a dataset, or an unfinished ingest).
        IndexMismatchError: the file is not valid JSON or lacks required keys.
        SchemaError: the dataset was written with another schema version.
    """
    path = DatasetPaths(Path(root)).index
    if not path.exists():
        hint = (" (an ingest run is unfinished: rerun it with --resume)"
                if DatasetPaths(Path(root)).journal.exists() else "")
        raise InputNotFoundError(f"{path}: no index.json, {root} is not a datakit dataset{hint}")
    try:
        index = json.loads(path.read_text())
    except ValueError as e:
        raise IndexMismatchError(f"{path}: not valid JSON ({e})") from e
    required = ("schema_version", "frames_seen", "frames_ingested", "frames_quarantined",
                "episodes", "splits", "shards")
    missing = [k for k in required if not isinstance(index, dict) or k not in index]
    if missing:
        raise IndexMismatchError(f"{path}: missing keys {', '.join(missing)}")
    if index["schema_version"] != DATASET_SCHEMA_VERSION:
        raise SchemaError(f"{path}: schema_version {index['schema_version']!r}, this datakit "
                          f"reads {DATASET_SCHEMA_VERSION!r}; re-ingest the raw logs")
    return index


def shard_entries(index: Mapping[str, Any], split: str | None = None) -> list[ShardInfo]:
    """The shard entries of an index, optionally only one split's, in index order."""
    return [ShardInfo.from_dict(s) for s in index["shards"] if split is None or s["split"] == split]


_ROWS_PER_GROUP = 65_536   # frames.parquet row-group size (fixed, so the file is a function of the rows)


def write_frames(path: Path, rows: Iterable[Mapping[str, Any]]) -> int:
    """Stream rows (columns :data:`FRAME_COLUMNS`) into ``frames.parquet``, atomically.

    Memory stays bounded by one row group whatever the number of rows.

    Returns:
        The number of rows written.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([("key", pa.string()), ("episode", pa.string()), ("frame", pa.int64()),
                        ("split", pa.string()), ("town", pa.string()), ("weather", pa.string()),
                        ("command", pa.int64()), ("branch", pa.int64()), ("speed", pa.float64()),
                        ("light", pa.int64()), ("lead_class", pa.int64()), ("shard", pa.string()),
                        ("position", pa.int64())])
    tmp = path.with_name(path.name + PARTIAL_SUFFIX)
    n = 0
    with pq.ParquetWriter(tmp, schema) as writer:
        batch: list[Mapping[str, Any]] = []

        def flush() -> None:
            writer.write_table(pa.table({c: [r.get(c) for r in batch] for c in FRAME_COLUMNS}, schema=schema))
            batch.clear()

        for row in rows:
            batch.append(row)
            n += 1
            if len(batch) == _ROWS_PER_GROUP:
                flush()
        if batch or n == 0:
            flush()
    os.replace(tmp, path)
    return n


def load_frames(root: Path) -> Any:
    """Read ``frames.parquet`` of a dataset as a ``pyarrow.Table``.

    Raises:
        InputNotFoundError: the file is missing.
    """
    import pyarrow.parquet as pq

    path = DatasetPaths(Path(root)).frames
    if not path.exists():
        raise InputNotFoundError(f"{path}: missing; re-run `datakit ingest`")
    return pq.read_table(path)


class Quarantine:
    """Writer of ``quarantine.jsonl``: records are appended under a temporary name, renamed on close.

    Frame record: ``{"episode", "frame", "file", "reason", "problems"}``. Episode record (the whole
    episode unusable): the same with ``frame`` null and ``frames`` = how many frames it had.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + PARTIAL_SUFFIX)
        self._file = open(self._tmp, "w")
        self.records = 0           # lines written
        self.frames = 0            # frames quarantined (an episode record counts all its frames)

    @staticmethod
    def frame_record(episode: str, frame: int, file: str, reason: str, problems: list[str]) -> dict[str, Any]:
        """One quarantined frame: the offending file, the reason, and every problem found."""
        return {"episode": episode, "frame": frame, "file": file, "reason": reason,
                "problems": list(problems)}

    @staticmethod
    def episode_record(episode: str, file: str, reason: str, problems: list[str],
                       frames: int) -> dict[str, Any]:
        """One whole quarantined episode (``frame`` null) with the number of frames it had."""
        return {"episode": episode, "frame": None, "file": file, "reason": reason,
                "problems": list(problems), "frames": frames}

    def add(self, record: Mapping[str, Any]) -> None:
        """Append one record (as one compact JSON line)."""
        self._file.write(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")
        self.records += 1
        self.frames += record["frames"] if record["frame"] is None else 1

    def close(self) -> None:
        """Make the file appear under its final name (empty when nothing was quarantined)."""
        self._file.close()
        os.replace(self._tmp, self.path)

    def __enter__(self) -> "Quarantine":
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self._file.close()
            self._tmp.unlink(missing_ok=True)


def load_quarantine(root: Path) -> Iterator[dict[str, Any]]:
    """Yield the records of a dataset's ``quarantine.jsonl``."""
    path = DatasetPaths(Path(root)).quarantine
    if not path.exists():
        raise InputNotFoundError(f"{path}: missing; re-run `datakit ingest`")
    with open(path) as f:
        for n, line in enumerate(f, 1):
            try:
                yield json.loads(line)
            except ValueError as e:
                raise IndexMismatchError(f"{path}:{n}: not valid JSON ({e})") from e


def _flatten_dict(prefix: str, value: dict[str, Any], out: dict[str, float]) -> None:
    # exact type tests: bool (a subclass of int) is a flag, not a number; strings and None are skipped
    for k, v in value.items():
        t = type(v)
        if t is float or t is int:
            out[prefix + k] = v
        elif t is dict:
            _flatten_dict(f"{prefix}{k}.", v, out)
        elif t is list or t is tuple:
            _flatten_list(prefix + k, v, out)


def _flatten_list(prefix: str, value: list[Any], out: dict[str, float]) -> None:
    for i, v in enumerate(value):
        t = type(v)
        if t is float or t is int:
            out[f"{prefix}[{i}]"] = v
        elif t is dict:
            _flatten_dict(f"{prefix}[{i}].", v, out)
        elif t is list or t is tuple:
            _flatten_list(f"{prefix}[{i}]", v, out)


# Measurement fields left out of the numeric statistics: identifiers and variable-length lists.
_STATS_SKIP = (F.FRAME, F.ROUTE, F.COMMAND)
# Targets that are class labels: histograms, not means.
_TARGET_CLASSES = (T.LEAD_CLASS, T.LIGHT, T.BRANCH, T.WAYPOINTS, T.WAYPOINTS_VALID)


def sample_numeric_fields(measurement: Mapping[str, Any], targets: Mapping[str, Any]) -> dict[str, float]:
    """The numeric leaves of one sample that ``stats.json`` summarises.

    Measurement leaves keep their path (``control.steer``, ``imu.accelerometer[2]``); targets are
    prefixed ``targets.``; waypoints enter only where ``waypoints_valid`` is true.
    """
    out: dict[str, float] = {}
    _flatten_dict("", {k: v for k, v in measurement.items() if k not in _STATS_SKIP}, out)
    _flatten_dict("targets.", {k: v for k, v in targets.items() if k not in _TARGET_CLASSES}, out)
    valid = targets.get(T.WAYPOINTS_VALID) or []
    for i, wp in enumerate(targets.get(T.WAYPOINTS) or []):
        if i < len(valid) and valid[i]:
            _flatten_list(f"targets.{T.WAYPOINTS}[{i}]", wp, out)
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
            self.histograms[h][_ABSENT if v is None else str(v)] += 1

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
    return json.loads(path.read_text())
