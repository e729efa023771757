"""``quarantine.jsonl``: one JSON line per quarantined frame or whole episode, with the reason."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator, Mapping

from datakit.errors import IndexMismatchError, InputNotFoundError
from datakit.outputs import create_temp
from datakit.store.index import DatasetPaths

__all__ = ["Quarantine", "load_quarantine", "record_problem"]


class Quarantine:
    """Writer of ``quarantine.jsonl``: records are appended under a temporary name, renamed on close.

    Frame record: ``{"episode", "frame", "file", "reason", "problems"}``. Episode record (the whole
    episode unusable): the same with ``frame`` null and ``frames`` = how many frames it had.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._tmp = create_temp(self.path)            # created exclusively, never through a link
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
    """Yield the records of a dataset's ``quarantine.jsonl``, each checked for the documented keys.

    Raises:
        InputNotFoundError: the file is missing.
        IndexMismatchError: a line is not JSON or not a record (``episode``, ``frame``, ``file``,
            ``reason``, ``problems``; ``frames`` for an episode record); the message names the line.
    """
    path = DatasetPaths(Path(root)).quarantine
    if not path.exists():
        raise InputNotFoundError(f"{path}: missing; re-run `datakit ingest`")
    with open(path, encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            try:
                rec = json.loads(line)
            except (ValueError, RecursionError) as e:
                raise IndexMismatchError(f"{path}:{n}: not valid JSON ({str(e)[:120]})") from e
            problem = record_problem(rec)
            if problem is not None:
                raise IndexMismatchError(f"{path}:{n}: {problem}")
            yield rec


def record_problem(rec: Any) -> str | None:
    """What is wrong with one quarantine record (None when it is a documented frame or episode record)."""
    if not isinstance(rec, dict):
        return f"a record must be an object, got {type(rec).__name__}"
    if not isinstance(rec.get("episode"), str) or not isinstance(rec.get("reason"), str):
        return "a record needs an episode and a reason (strings)"
    if not isinstance(rec.get("problems"), list) or not all(isinstance(p, str) for p in rec["problems"]):
        return "problems must be a list of strings"
    frame = rec.get("frame", "missing")
    if frame is None:
        if type(rec.get("frames")) is not int or rec["frames"] < 0:
            return "an episode record (frame null) needs frames, an integer >= 0"
    elif type(frame) is not int or frame < 0:
        return f"frame must be an integer >= 0 or null, got {frame!r:.30}"
    return None
