"""``episodes.jsonl`` and a finished dataset read back as episode records: what an append continues from.

Every dataset keeps, beside ``index.json``, one line per episode in episode order with what the index
does not hold: its split, sample count, raw content digest and the exact state of its statistics
(``{"episode", "split", "samples", "digest", "stats"}``; ``docs/dataset-format.md``). With the index
entry, the episode's rows of ``frames.parquet``, its lines of ``quarantine.jsonl`` and its samples' bytes
in the shards, that is the journal record the run wrote for it (:func:`dataset_records`): an append
(:mod:`datakit.ingest.merge`) continues from the dataset exactly where a one-shot ingest of all the
episodes would be after the last old one, statistics folded in the same order.
"""

from __future__ import annotations

import hashlib
import json
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from datakit.errors import IndexMismatchError, InputNotFoundError
from datakit.limits import Limits
from datakit.outputs import atomic_path
from datakit.safejson import JSONDecodeProblem, parse_json
from datakit.store.frames import Col, load_frames
from datakit.store.index import DatasetPaths
from datakit.store.quarantine import load_quarantine
from datakit.store.shards import BLOCK, EncodedSample, load_offsets

__all__ = ["episode_records_writer", "read_episode_records", "dataset_records", "LIGHT_KEYS"]

LIGHT_KEYS: tuple[str, ...] = ("episode", "split", "samples", "digest", "stats")   # one line of episodes.jsonl
_LINE_LIMITS = Limits(max_json_bytes=64 * 2**20, max_json_depth=8)     # one episode's statistics state


@contextmanager
def episode_records_writer(path: Path) -> Iterator[Callable[[Mapping[str, Any]], None]]:
    """``episodes.jsonl``, written atomically: the function yielded adds one journal episode record's line (in
    order, as the records stream by); the file appears when the block ends without an error."""
    with atomic_path(path, fsync=False) as tmp, open(tmp, "w", encoding="ascii") as f:
        def add(rec: Mapping[str, Any]) -> None:
            f.write(json.dumps({k: rec[k] for k in LIGHT_KEYS}, separators=(",", ":"), allow_nan=False) + "\n")
        yield add


def read_episode_records(root: Path) -> Iterator[dict[str, Any]]:
    """The lines of a dataset's ``episodes.jsonl``, each checked for the documented keys and types.

    Raises:
        InputNotFoundError: the file is missing (a dataset written before datakit kept it).
        IndexMismatchError: a line is not JSON or not such a record; the message names the line.
    """
    path = DatasetPaths(Path(root)).episodes
    if not path.is_file():
        raise InputNotFoundError(f"{path}: missing (the dataset was written by a datakit before appends existed); "
                                 f"ingest everything again with --overwrite")
    with open(path, "rb") as f:
        for n, line in enumerate(f, 1):
            try:
                rec = parse_json(line, f"{path}:{n}", _LINE_LIMITS)
            except JSONDecodeProblem as e:
                raise IndexMismatchError(f"{e}; the file is damaged, ingest again with --overwrite") from e
            if not (isinstance(rec, dict) and isinstance(rec.get("episode"), str) and isinstance(rec.get("split"), str)
                    and type(rec.get("samples")) is int and rec["samples"] >= 0 and isinstance(rec.get("digest"), str)
                    and isinstance(rec.get("stats"), dict)):
                raise IndexMismatchError(f"{path}:{n}: a record needs episode, split, digest (strings), samples "
                                         f"(an integer >= 0) and stats (an object); ingest again with --overwrite")
            yield rec


def _sample_blobs(shard: Path, entries: list[dict[str, Any]], expected_sha: str) -> Iterator[EncodedSample]:
    """Each sample of a shard as its tar bytes, after checking the shard against the index's sha256."""
    data = shard.read_bytes()
    if hashlib.sha256(data).hexdigest() != expected_sha:
        raise IndexMismatchError(f"{shard}: sha256 differs from index.json (the dataset changed since it was "
                                 f"written); run `datakit verify` and ingest again with --overwrite")
    for entry in entries:
        spans = [(off, size) for off, size in entry["members"].values()]
        start = min(off for off, _ in spans) - BLOCK
        end = max(off + size + (-size % BLOCK) for off, size in spans)
        members = {suffix: (off - start, size) for suffix, (off, size) in entry["members"].items()}
        yield EncodedSample(key=entry["key"], blob=data[start:end], members=members)


def dataset_records(root: Path, index: Mapping[str, Any], with_samples_from: int) -> Iterator[
        tuple[dict[str, Any], list[EncodedSample] | None]]:
    """A finished dataset as the journal records of its episodes, in order.

    Args:
        root: the dataset.
        index: its loaded ``index.json``.
        with_samples_from: episodes at this position and later come with their samples (read from the
            shards, each shard checked against its sha256 once); earlier ones with None.

    Yields:
        ``(record, samples)``: the journal's episode record (rows with their ``shard``/``position``).

    Raises:
        InputNotFoundError: ``episodes.jsonl`` is missing.
        IndexMismatchError: the files disagree with each other or with the index (named).
    """
    root = Path(root)
    episodes = index["episodes"]
    shards = {s["path"]: s for s in index["shards"]}
    table = load_frames(root)
    rows = iter(table.to_batches(max_chunksize=65_536))
    pending: list[dict[str, Any]] = []
    quarantine = iter(load_quarantine(root))
    q_next = next(quarantine, None)
    opened: dict[str, tuple[str, list[EncodedSample]]] = {}     # split → its shard read last (one per split)
    for i, light in enumerate(read_episode_records(root)):
        name = light["episode"]
        entry = episodes.get(name)
        if entry is None or entry["split"] != light["split"] or entry["frames_ingested"] != light["samples"]:
            raise IndexMismatchError(f"{DatasetPaths(root).episodes}: episode {name!r} disagrees with index.json; "
                                     f"ingest again with --overwrite")
        while len(pending) < light["samples"]:
            batch = next(rows, None)
            if batch is None:
                raise IndexMismatchError(f"{DatasetPaths(root).frames}: fewer rows than index.json counts")
            pending += batch.to_pylist()
        mine, pending = pending[:light["samples"]], pending[light["samples"]:]
        if any(r[Col.EPISODE] != name for r in mine):
            raise IndexMismatchError(f"{DatasetPaths(root).frames}: rows are not in the order of episodes.jsonl "
                                     f"(at episode {name!r}); ingest again with --overwrite")
        records = []
        while q_next is not None and q_next["episode"] == name:
            records.append(q_next)
            q_next = next(quarantine, None)
        rec = {**light, "entry": entry, "rows": mine, "quarantine": records}
        samples = None
        if i >= with_samples_from:
            samples = []
            for r in mine:
                shard, split = r[Col.SHARD], r[Col.SPLIT]
                if opened.get(split, ("",))[0] != shard:
                    info = shards.get(shard)
                    if info is None or info["split"] != split:
                        raise IndexMismatchError(f"{DatasetPaths(root).frames}: shard {shard!r} of split {split!r} "
                                                 f"is not in index.json")
                    opened[split] = (shard, list(_sample_blobs(root / shard, load_offsets(root / shard),
                                                               info["sha256"])))
                samples.append(opened[split][1][r[Col.POSITION]])
        yield rec, samples
    if pending or next(rows, None) is not None or q_next is not None:
        raise IndexMismatchError(f"{root}: frames.parquet or quarantine.jsonl holds records of no episode of "
                                 f"episodes.jsonl; ingest again with --overwrite")
