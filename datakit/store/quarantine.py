"""``quarantine.jsonl``: one JSON line per quarantined frame or whole episode, with the reason."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator, Mapping

from datakit.errors import IndexMismatchError, InputNotFoundError
from datakit.store.index import DatasetPaths
from datakit.store.shards import PARTIAL_SUFFIX

__all__ = ["Quarantine", "load_quarantine"]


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
