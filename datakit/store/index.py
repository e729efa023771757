"""The processed dataset directory: where its files are, and ``index.json``.

Layout (``docs/dataset-format.md``)::

    dataset/
      shards/{split}-{NNNNNN}.tar           WebDataset shards (``datakit.store.shards``)
      shards/{split}-{NNNNNN}.offsets.json  member offsets of every sample
      index.json                            schema version, config, counts, episodes, splits, shards
      frames.parquet                        one row per ingested frame
      stats.json                            per-field mean/std/min/max, class histograms
      quarantine.jsonl                      one JSON line per quarantined frame or episode
      episodes.jsonl                        per episode: split, samples, content digest, statistics state
      config.json                           the resolved IngestConfig

``index.json`` is written last, so its presence marks a complete dataset.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from datakit.errors import IndexMismatchError, InputNotFoundError, SchemaError
from datakit.limits import Limits
from datakit.outputs import temporaries
from datakit.safejson import JSONDecodeProblem, read_json_file
from datakit.schema import DATASET_SCHEMA_VERSIONS
from datakit.store.shards import ShardInfo

__all__ = [
    "SHARDS_DIR",
    "INDEX_FILE",
    "FRAMES_FILE",
    "STATS_FILE",
    "QUARANTINE_FILE",
    "CONFIG_FILE",
    "EPISODES_FILE",
    "JOURNAL_FILE",
    "DatasetPaths",
    "EpisodeEntry",
    "shard_name",
    "load_index",
    "index_problems",
    "shard_entries",
]

SHARDS_DIR = "shards"
INDEX_FILE = "index.json"
FRAMES_FILE = "frames.parquet"
STATS_FILE = "stats.json"
QUARANTINE_FILE = "quarantine.jsonl"
CONFIG_FILE = "config.json"
EPISODES_FILE = "episodes.jsonl"         # per-episode records an append continues from (datakit.ingest.records)
JOURNAL_FILE = ".ingest-journal.jsonl"   # progress of an unfinished ingest run; removed at the end
# How much a dataset's own JSON files (index.json, sidecars, stats.json) may hold: large enough for
# millions of frames, small enough that a damaged file cannot exhaust memory.
_DATASET_LIMITS = Limits(max_json_bytes=2 * 2**30, max_json_depth=16)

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
    def episodes(self) -> Path:
        return self.root / EPISODES_FILE

    @property
    def journal(self) -> Path:
        return self.root / JOURNAL_FILE

    def shard(self, split: str, number: int) -> Path:
        """Final path of a split's ``number``-th shard."""
        return self.shards / shard_name(split, number)

    @property
    def fixed(self) -> tuple[Path, ...]:
        """The dataset's files of fixed name (everything but the shards)."""
        return (self.index, self.frames, self.stats, self.quarantine, self.episodes, self.config, self.journal)

    def present(self) -> list[Path]:
        """What is at the places an ingest run writes: its fixed files (and their temporaries), and
        everything inside ``shards/``, whoever wrote it."""
        found = [q for p in self.fixed for q in (p, *temporaries(p)) if q.exists() or q.is_symlink()]
        if self.shards.is_dir():
            found += sorted(self.shards.iterdir())
        return found

    def own_shard_file(self, rel: str) -> Path | None:
        """The path of a shard-directory file named in datakit's own index or journal, if the name is one
        datakit writes (``shards/{split}-NNNNNN.tar``, its ``.offsets.json``, their ``.partial``); else None.

        A name from a damaged or edited index that points anywhere else is never trusted.
        """
        path = self.root / rel
        if path.parent != self.shards or not _OWN_SHARD_NAME.fullmatch(path.name):
            return None
        return path


_OWN_SHARD_NAME = re.compile(r"[a-z]+-\d{6}(\.tar|\.offsets\.json)(\.partial)?")


@dataclass
class EpisodeEntry:
    """One episode's entry in ``index.json`` ``episodes`` (``docs/dataset-format.md``)."""

    split: str                                   # split the whole episode went to
    town: str | None                             # episode.json town, when known
    weather: str | None                          # episode.json weather, when known
    source: str                                  # where the reader found it
    frames_seen: int                             # frames the reader yielded
    frames_ingested: int                         # frames written to the shards
    quarantined: str | None = None               # why the whole episode was quarantined, else None
    missing: list[str] = field(default_factory=list)   # sensors the source lacks (RawEpisode.missing)
    # what later stages need from episode.json: camera intrinsics/mounts (show, closed-loop
    # evaluation), frame period and the GNSS origin (the EKF)
    cameras: Any = None
    dt: float | None = None                      # s between frames
    geo_reference: dict[str, Any] | None = None
    not_read: dict[str, Any] = field(default_factory=dict)  # source content the reader could not use

    @property
    def frames_quarantined(self) -> int:
        return self.frames_seen - self.frames_ingested

    def to_dict(self) -> dict[str, Any]:
        """The JSON form, with the derived ``frames_quarantined`` after ``frames_ingested``."""
        d = asdict(self)
        head = {k: d.pop(k) for k in ("split", "town", "weather", "source", "frames_seen", "frames_ingested")}
        return {**head, "frames_quarantined": self.frames_quarantined, **d}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EpisodeEntry":
        """Inverse of :meth:`to_dict` (``frames_quarantined`` is derived, not read)."""
        return cls(**{f.name: d[f.name] for f in fields(cls) if f.name in d})


def load_index(root: Path) -> dict[str, Any]:
    """Read and check ``index.json`` of a dataset: valid JSON of the documented shape and types.

    Args:
        root: the dataset directory.

    Returns:
        The parsed index (see ``docs/dataset-format.md``); every field the readers use has the
        documented type (counts are integers >= 0, ``shards`` a list of entries, …).

    Raises:
        InputNotFoundError: there is no index.json (not a dataset, or an unfinished ingest).
        IndexMismatchError: the file is not valid JSON, lacks required keys or holds a value of
            the wrong type; the message names the field.
        SchemaError: the dataset was written with another schema version.
    """
    path = DatasetPaths(Path(root)).index
    if not path.exists():
        hint = (" (an ingest run is unfinished: rerun it with --resume)"
                if DatasetPaths(Path(root)).journal.exists() else "")
        raise InputNotFoundError(f"{path}: no index.json, {root} is not a datakit dataset{hint}")
    try:
        index = read_json_file(path, str(path), _DATASET_LIMITS)
    except JSONDecodeProblem as e:
        raise IndexMismatchError(f"{e}; re-run `datakit ingest`".replace(f"{path}: ", f"{path}: ", 1)) from e
    except OSError as e:
        raise IndexMismatchError(f"{path}: cannot be read ({e.strerror or e})") from e
    required = ("schema_version", "frames_seen", "frames_ingested", "frames_quarantined",
                "episodes", "splits", "shards")
    missing = [k for k in required if not isinstance(index, dict) or k not in index]
    if missing:
        raise IndexMismatchError(f"{path}: missing keys {', '.join(missing)}")
    if index["schema_version"] not in DATASET_SCHEMA_VERSIONS:
        raise SchemaError(f"{path}: schema_version {index['schema_version']!r:.40}, this datakit "
                          f"reads {', '.join(map(repr, DATASET_SCHEMA_VERSIONS))}; re-ingest the raw logs")
    problems = index_problems(index)
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise IndexMismatchError(f"{path}: {'; '.join(problems[:3])}{more}; the file is damaged or was edited, "
                                 f"re-run `datakit ingest` (or `datakit verify` to see what else differs)")
    return index


def _count(v: Any) -> bool:
    return type(v) is int and v >= 0


def _kind(v: Any) -> str:
    return "null" if v is None else {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
                                     int: "an integer", float: "a number"}.get(type(v), type(v).__name__)


def index_problems(index: Mapping[str, Any]) -> list[str]:
    """Every field of a parsed ``index.json`` whose type or value is not the documented one."""
    out: list[str] = []
    for k in ("frames_seen", "frames_ingested", "frames_quarantined"):
        if not _count(index.get(k)):
            out.append(f"{k} must be an integer >= 0, got {_kind(index.get(k))} {index.get(k)!r:.30}")
    episodes, splits, shards = index.get("episodes"), index.get("splits"), index.get("shards")
    if not isinstance(episodes, dict):
        out.append(f"episodes must be an object, got {_kind(episodes)}")
    else:
        for name, e in episodes.items():
            if not isinstance(e, dict):
                out.append(f"episodes[{name!r:.40}] must be an object, got {_kind(e)}")
            elif not (isinstance(e.get("split"), str) and _count(e.get("frames_seen"))
                      and _count(e.get("frames_ingested")) and e["frames_ingested"] <= e["frames_seen"]):
                out.append(f"episodes[{name!r:.40}] needs split (a string) and frames_seen >= frames_ingested "
                           f"(integers >= 0)")
            if len(out) > 20:
                break
    if not isinstance(splits, dict) or not all(isinstance(v, dict) and _count(v.get("frames", 0))
                                               and _count(v.get("episodes", 0)) for v in splits.values()):
        out.append(f"splits must map each split to {{episodes, frames}} integers >= 0, got {_kind(splits)}")
    if not isinstance(shards, list):
        out.append(f"shards must be a list of shard entries, got {_kind(shards)} {shards!r:.30}")
    else:
        for i, e in enumerate(shards):
            if not isinstance(e, dict):
                out.append(f"shards[{i}] must be an object, got {_kind(e)}")
                continue
            bad = [k for k in ("path", "split", "sha256", "offsets") if not isinstance(e.get(k), str)]
            bad += [k for k in ("samples", "bytes") if not _count(e.get(k))]
            if not (isinstance(e.get("episodes"), list) and all(isinstance(x, str) for x in e["episodes"])):
                bad.append("episodes")
            for k in ("path", "offsets"):      # relative to the dataset, inside it (never followed outside)
                rel = e.get(k)
                if isinstance(rel, str) and (rel.startswith("/") or ".." in Path(rel).parts or not rel):
                    bad.append(f"{k} ({rel!r:.60} is not a path inside the dataset)")
            if bad:
                out.append(f"shards[{i}] has a missing or wrong-typed {', '.join(bad)}")
            if len(out) > 20:
                break
    return out


def shard_entries(index: Mapping[str, Any], split: str | None = None) -> list[ShardInfo]:
    """The shard entries of an index, optionally only one split's, in index order."""
    return [ShardInfo.from_dict(s) for s in index["shards"] if split is None or s["split"] == split]
