"""The ingest journal: what an unfinished `datakit ingest` run has finished, and where a resume starts.

``DATASET/.ingest-journal.jsonl`` holds one JSON line per shard about to be written
(``{"kind": "open", "path": "shards/train-000003.tar"}``, before any of its files exists), per
finished shard (``{"kind": "shard", "shard": <index entry>}``) and per finished episode
(``{"kind": "episode", "episode", "split", "samples", "entry", "stats", "rows", "quarantine"}``),
appended and flushed as the run goes. The ``open`` lines are what lets a later run prove which
files in ``shards/`` are its own, whatever moment the previous one was killed at. A resume keeps the
complete shards whose files are intact, restarts from the earliest episode not wholly inside them,
and rewrites the journal with only what it keeps (``docs/dataset-format.md`` § Crash safety).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from datakit.errors import ConfigError
from datakit.ingest.splits import SPLITS
from datakit.outputs import atomic_path
from datakit.store.index import DatasetPaths
from datakit.store.shards import PARTIAL_SUFFIX, ShardInfo, offsets_path

__all__ = ["Journal", "ResumePlan", "iter_journal", "journal_files", "shard_intact", "plan_resume",
           "restart_journal", "clean_shards_dir"]


class Journal:
    """Append-only writer of the journal; every line is flushed as soon as it is written."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "a")

    def open_shard(self, rel: str) -> None:
        """Record a shard before its first byte is written (``rel``: path relative to the dataset)."""
        self._write({"kind": "open", "path": rel})

    def shard(self, info: ShardInfo) -> None:
        """Record a shard that is complete under its final name."""
        self._write({"kind": "shard", "shard": info.to_dict()})

    def episode(self, record: Mapping[str, Any]) -> None:
        """Record a finished episode (``kind`` is set here)."""
        self._write({"kind": "episode", **record})

    def _write(self, record: Mapping[str, Any]) -> None:
        self._file.write(json.dumps(record, allow_nan=False) + "\n")
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


@dataclass
class ResumePlan:
    """Where a run starts: episode index, what is kept of the journal, complete shards per split.

    ``episodes`` holds the kept episodes' light records (split, sample count, index entry,
    statistics); their frame rows and quarantine records stay in the journal.
    """

    start: int = 0
    episodes: list[dict[str, Any]] = field(default_factory=list)
    shards: dict[str, list[ShardInfo]] = field(default_factory=lambda: {s: [] for s in SPLITS})
    warnings: list[str] = field(default_factory=list)     # what the journal could not tell (shown to the user)


def iter_journal(path: Path, problems: list[str] | None = None) -> Iterator[tuple[str, dict[str, Any]]]:
    """``(line, record)`` of each intact journal line, in order, up to the first line that is not.

    A last line cut by a crash is expected and ends the journal quietly; an unparsable line with
    more lines after it, or a line that parses but is not a record of the documented shape (an
    edited or damaged journal), ends it too: what follows is not trusted either, and ``problems``
    (when given) gets one message saying so (the resumed run redoes that work).
    """
    with open(path, encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            parsed = False
            try:
                rec = json.loads(line)
                if not isinstance(rec, dict):
                    raise ValueError(f"a {type(rec).__name__}, not an object")
                parsed = True
                _check_record(rec)
            except (ValueError, KeyError, TypeError, RecursionError) as e:
                rest = sum(1 for _ in f)
                if problems is not None and (rest or parsed):
                    what = "damaged journal record" if parsed else "unparsable journal line"
                    problems.append(f"{path}:{n}: {what} ({type(e).__name__}: {str(e)[:80]}); it and the {rest} "
                                    f"line(s) after it are ignored, their work is redone")
                return
            yield line, rec


def shard_intact(root: Path, s: ShardInfo) -> bool:
    """A journaled shard is still what was written: same size and sha256, sidecar present."""
    tar = root / s.path
    if not tar.is_file() or tar.stat().st_size != s.bytes or not (root / s.offsets).is_file():
        return False
    with open(tar, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest() == s.sha256


def plan_resume(paths: DatasetPaths, order: list[str]) -> ResumePlan:
    """Work out what an interrupted run finished (see the module docstring)."""
    journaled: list[dict[str, Any]] = []
    shard_recs: list[ShardInfo] = []
    warnings: list[str] = []
    for _, rec in iter_journal(paths.journal, warnings):
        if rec.get("kind") == "shard":
            shard_recs.append(ShardInfo.from_dict(rec["shard"]))
        elif rec.get("kind") == "episode":
            i = len(journaled)
            if i >= len(order) or rec["episode"] != order[i]:
                now = order[i] if i < len(order) else "nothing"
                raise ConfigError(f"cannot resume {paths.root}: the raw input changed since the interrupted "
                                  f"run (episode {i} was {rec['episode']!r}, now {now!r}); use --overwrite")
            journaled.append({k: rec.get(k) for k in ("episode", "split", "samples", "entry", "stats", "digest")})
    plan = ResumePlan()
    for split in SPLITS:   # keep the leading run of shards that are numbered in order and intact
        for s in (s for s in shard_recs if s.split == split):
            expected = paths.shard(split, len(plan.shards[split])).relative_to(paths.root).as_posix()
            if s.path != expected or not shard_intact(paths.root, s):
                break
            plan.shards[split].append(s)
    # restart at the first episode not wholly inside complete shards, over every split
    start = len(journaled)
    for split in SPLITS:
        done = sum(s.samples for s in plan.shards[split])
        end = 0
        for i, rec in enumerate(journaled):
            if rec["split"] != split:
                continue
            end += rec["samples"]
            if end > done:
                start = min(start, i)
                break
    plan.start = start
    plan.episodes = journaled[:start]
    plan.warnings = warnings
    return plan


def _check_record(rec: dict[str, Any]) -> None:
    """Raise (KeyError/TypeError/ValueError) when a journal record lacks what a resume reads from it."""
    if not isinstance(rec.get("kind"), str):
        raise ValueError("a record needs a kind")
    if rec["kind"] == "shard":
        info = ShardInfo.from_dict(rec["shard"])
        if not all(isinstance(v, str) for v in (info.path, info.split, info.sha256, info.offsets)):
            raise TypeError("shard path/split/sha256/offsets must be strings")
    elif rec["kind"] == "episode":
        if not isinstance(rec["episode"], str) or rec["split"] not in SPLITS:
            raise ValueError("episode id must be a string and split train or val")
        if type(rec["samples"]) is not int or rec["samples"] < 0:
            raise ValueError(f"samples must be an integer >= 0, got {rec['samples']!r}")
        if not isinstance(rec["entry"], dict) or not isinstance(rec["stats"], dict):
            raise TypeError("entry and stats must be objects")
        if not isinstance(rec.get("rows", []), list) or not isinstance(rec.get("quarantine", []), list):
            raise TypeError("rows and quarantine must be lists")


def restart_journal(paths: DatasetPaths, plan: ResumePlan) -> None:
    """Rewrite the journal with only what the plan keeps (aside, then renamed: a crash loses nothing)."""
    with atomic_path(paths.journal, fsync=False) as tmp, open(tmp, "w") as out:
        for s in (s for v in plan.shards.values() for s in v):
            out.write(json.dumps({"kind": "shard", "shard": s.to_dict()}) + "\n")
        if plan.start and paths.journal.exists():
            kept = 0
            for line, rec in iter_journal(paths.journal):
                if rec.get("kind") == "episode" and kept < plan.start:
                    out.write(line)
                    kept += 1


def _every_record(path: Path) -> Iterator[dict[str, Any]]:
    """Every line of the journal that parses as an object, damaged lines skipped (for ownership only)."""
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except (ValueError, RecursionError):
                continue
            if isinstance(rec, dict):
                yield rec


def journal_files(paths: DatasetPaths) -> set[Path]:
    """The shard-directory files the journal proves this run family wrote: every opened or finished
    shard, its sidecar and their temporaries (names datakit writes only, see ``DatasetPaths.own_shard_file``)."""
    out: set[Path] = set()
    for rec in _every_record(paths.journal):    # past a damaged line too: names are checked below
        shard = rec.get("shard") if isinstance(rec.get("shard"), dict) else {}
        rels = ([rec.get("path")] if rec.get("kind") == "open" else
                [shard.get("path"), shard.get("offsets")] if rec.get("kind") == "shard" else [])
        for rel in rels:
            if not isinstance(rel, str):
                continue
            tar = paths.own_shard_file(rel)
            if tar is not None:
                side = offsets_path(tar) if tar.name.endswith(".tar") else tar
                out.update({tar, side, tar.with_name(tar.name + PARTIAL_SUFFIX),
                            side.with_name(side.name + PARTIAL_SUFFIX)})
    return out


def clean_shards_dir(owned: Iterable[Path], keep: Iterable[ShardInfo], root: Path) -> None:
    """Remove the files of ``owned`` (proven datakit's) that are not part of the complete shards kept."""
    kept = {root / p for s in keep for p in (s.path, s.offsets)}
    for p in owned:
        if p not in kept and (p.is_file() or p.is_symlink()):
            p.unlink()
