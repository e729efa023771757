"""``frames.parquet``: one row per ingested frame, its column names defined once (``docs/dataset-format.md``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping

from datakit.errors import IndexMismatchError, InputNotFoundError
from datakit.outputs import atomic_path
from datakit.store.index import DatasetPaths

__all__ = ["Col", "FRAME_COLUMNS", "write_frames", "load_frames"]


class Col:
    """Column names of ``frames.parquet`` (one row per ingested frame); the one place they are spelled."""

    KEY = "key"                  # str, sample key
    EPISODE = "episode"          # str, episode id
    FRAME = "frame"              # int64, frame number inside the episode
    SPLIT = "split"              # str, train | val
    TOWN = "town"                # str or null (episode.json)
    WEATHER = "weather"          # str or null (episode.json)
    COMMAND = "command"          # int64, CARLA RoadOption
    BRANCH = "branch"            # int64, APN branch 0..3
    SPEED = "speed"              # float64, m/s
    LIGHT = "light"              # int64 0/1, null when the source lacks the light
    LEAD_CLASS = "lead_class"    # int64 0..4, null when the source lacks the lead vehicle
    SHARD = "shard"              # str, shard path relative to the dataset
    POSITION = "position"        # int64, sample index inside the shard


# frames.parquet columns, in order.
FRAME_COLUMNS: tuple[str, ...] = (Col.KEY, Col.EPISODE, Col.FRAME, Col.SPLIT, Col.TOWN, Col.WEATHER, Col.COMMAND,
                                  Col.BRANCH, Col.SPEED, Col.LIGHT, Col.LEAD_CLASS, Col.SHARD, Col.POSITION)

_ROWS_PER_GROUP = 65_536   # frames.parquet row-group size (fixed, so the file is a function of the rows)


def write_frames(path: Path, rows: Iterable[Mapping[str, Any]]) -> int:
    """Stream rows (columns :data:`FRAME_COLUMNS`) into ``frames.parquet``, atomically.

    Memory stays bounded by one row group whatever the number of rows.

    Returns:
        The number of rows written.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {Col.KEY: pa.string(), Col.EPISODE: pa.string(), Col.FRAME: pa.int64(), Col.SPLIT: pa.string(),
             Col.TOWN: pa.string(), Col.WEATHER: pa.string(), Col.COMMAND: pa.int64(), Col.BRANCH: pa.int64(),
             Col.SPEED: pa.float64(), Col.LIGHT: pa.int64(), Col.LEAD_CLASS: pa.int64(), Col.SHARD: pa.string(),
             Col.POSITION: pa.int64()}
    schema = pa.schema([(c, types[c]) for c in FRAME_COLUMNS])
    n = 0
    with atomic_path(path, fsync=False) as tmp, pq.ParquetWriter(tmp, schema) as writer:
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
    return n


def load_frames(root: Path) -> Any:
    """Read ``frames.parquet`` of a dataset as a ``pyarrow.Table``, checked for the documented columns.

    Raises:
        InputNotFoundError: the file is missing.
        IndexMismatchError: the file is not a readable parquet file, or a column is missing or of
            another type (the message names it).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = DatasetPaths(Path(root)).frames
    if not path.exists():
        raise InputNotFoundError(f"{path}: missing; re-run `datakit ingest`")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise IndexMismatchError(f"{path}: not a readable parquet file ({str(e).splitlines()[0][:200]}); "
                                 f"re-run `datakit ingest`") from e
    wrong = [f"{c} (missing)" if c not in table.column_names else f"{c} ({table.schema.field(c).type}, expected {t()})"
             for c, t in _column_types().items()
             if c not in table.column_names or not table.schema.field(c).type.equals(t())]
    if wrong:
        raise IndexMismatchError(f"{path}: columns not as documented: {', '.join(wrong[:4])}; re-run `datakit ingest`")
    return table


def _column_types() -> dict[str, Any]:
    """Column → pyarrow type factory of the documented columns (pyarrow is imported lazily)."""
    import pyarrow as pa

    return {"key": pa.string, "episode": pa.string, "frame": pa.int64, "split": pa.string, "shard": pa.string,
            "position": pa.int64, "command": pa.int64, "branch": pa.int64, "speed": pa.float64,
            "light": pa.int64, "lead_class": pa.int64}
