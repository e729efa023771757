"""`datakit verify`: check a processed dataset against its ``index.json``, shard by shard, sample by sample.

Every shard listed in ``index.json`` is read once, sequentially, while its sha256 and byte count are
computed on the fly; each sample's members are checked against the contract of
``docs/architecture.md`` (member names and order, the JSON parses and names its key, every image
passes ingest's own check :func:`datakit.media.check_image`: type by magic bytes, not truncated,
decodes without corrupt data, channels, segmentation tags in range) and against the offsets sidecar. Dataset-level
counts (``frames_ingested``, per-split frames, ``frames.parquet`` rows and their shard/position)
are checked too. Problems are collected, never raised one at a time, so one run names every
corrupt or missing shard.
"""

from __future__ import annotations

import hashlib
import json
import tarfile
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

from datakit.errors import ConfigError, DatakitError, ShardCorruptError
from datakit.logs import logs_summary
from datakit.media import check_image
from datakit.options import PROCESSES
from datakit.schema import CAMERAS, JSON_MEMBER, SEG_MEMBER, S, parse_sample_key
from datakit.store.frames import Col, load_frames
from datakit.store.index import FRAMES_FILE, DatasetPaths, load_index
from datakit.store.quarantine import load_quarantine
from datakit.store.shards import OFFSETS_SUFFIX, PARTIAL_SUFFIX, load_offsets, offsets_path
from datakit.store.stats import load_stats

__all__ = ["VerifyProblem", "VerifyReport", "ShardCheck", "verify_dataset", "verify_shard", "check_structure"]

_IMAGE_EXTS = ("jpg", "png")
_MEMBER_ORDER = {**{f"{cam}.{ext}": i for i, cam in enumerate(CAMERAS) for ext in _IMAGE_EXTS},
                 f"{SEG_MEMBER}.png": len(CAMERAS), JSON_MEMBER: len(CAMERAS) + 1}
_SAMPLE_KEYS = (S.SCHEMA_VERSION, S.KEY, S.EPISODE, S.FRAME, S.MEASUREMENT, S.TARGETS)
_CHUNK = 1 << 20


@dataclass(frozen=True)
class VerifyProblem:
    """One thing wrong with a dataset; ``shard`` is the shard path from index.json, or "" (dataset-level)."""

    shard: str
    message: str

    def __str__(self) -> str:
        return f"{self.shard}: {self.message}" if self.shard else self.message


@dataclass
class VerifyReport:
    """What :func:`verify_dataset` checked and every problem it found."""

    dataset: str
    shards_checked: int = 0
    samples_read: int = 0
    images_decoded: int = 0
    bytes_read: int = 0
    problems: list[VerifyProblem] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)   # not failures (e.g. leftover *.partial files)

    @property
    def ok(self) -> bool:
        """True when no problem was found."""
        return not self.problems

    @property
    def bad_shards(self) -> list[str]:
        """Shards with at least one problem, in index order, each once."""
        return list(dict.fromkeys(p.shard for p in self.problems if p.shard))

    def summary(self) -> str:
        """One line: what was checked and the verdict."""
        head = (f"checked {self.shards_checked:,} shards, {self.samples_read:,} samples, "
                f"{self.images_decoded:,} images, {self.bytes_read:,} bytes")
        if self.ok:
            return f"{head}: OK"
        return (f"{head}: {len(self.problems)} problem(s) in {len(self.bad_shards)} shard(s)"
                + (f": {', '.join(self.bad_shards)}" if self.bad_shards else ""))

    def raise_if_failed(self) -> None:
        """Raise :class:`ShardCorruptError` listing every problem, if there is any."""
        if not self.ok:
            raise ShardCorruptError(self.summary() + "\n" + "\n".join(f"  {p}" for p in self.problems))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``datakit verify --json``)."""
        return {"dataset": self.dataset, "ok": self.ok, "shards_checked": self.shards_checked,
                "samples_read": self.samples_read, "images_decoded": self.images_decoded,
                "bytes_read": self.bytes_read, "bad_shards": self.bad_shards,
                "problems": [{"shard": p.shard, "message": p.message} for p in self.problems],
                "warnings": list(self.warnings)}


# ---- one shard ----------------------------------------------------------------------------------

class _HashingReader:
    """A read-only file wrapper that hashes and counts every byte read through it (one pass)."""

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.sha = hashlib.sha256()
        self.count = 0

    def read(self, size: int = -1) -> bytes:
        data = self._f.read(size)
        self.sha.update(data)
        self.count += len(data)
        return data

    def drain(self) -> None:
        """Read (and hash) whatever the tar reader left unread."""
        while self.read(_CHUNK):
            pass


@dataclass
class ShardCheck:
    """What :func:`verify_shard` found in one shard (messages do not repeat the shard name)."""

    samples: int = 0          # samples found in the tar
    images: int = 0           # image members that decoded
    bytes: int = 0            # bytes read (the file size)
    keys: list[str] = field(default_factory=list)       # sample keys in shard order
    problems: list[str] = field(default_factory=list)
    readable: bool = True     # the tar was walked to its end


def _check_image(name: str, suffix: str, data: bytes, problems: list[str]) -> bool:
    """The ingest validator's image check (magic bytes, truncation, decode, channels, tag range); True if decoded."""
    member, _, ext = suffix.partition(".")
    checked = check_image(data, ext.lower(), member, None)
    problems.extend(f"{name}: {what}" for what in checked.problems)
    return checked.size is not None


def _check_json(name: str, key: str, data: bytes, problems: list[str]) -> None:
    try:
        doc = json.loads(data)
    except ValueError as e:
        problems.append(f"{name}: JSON does not parse ({e})")
        return
    if not isinstance(doc, dict):
        problems.append(f"{name}: JSON must be an object, got {type(doc).__name__}")
        return
    missing = [k for k in _SAMPLE_KEYS if k not in doc]
    if missing:
        problems.append(f"{name}: JSON lacks {', '.join(missing)}")
    if doc.get("key", key) != key:
        problems.append(f"{name}: JSON names key {doc.get('key')!r}, expected {key!r}")


def _iter_samples(tar: tarfile.TarFile,
                  problems: list[str]) -> Iterator[tuple[str, list[tuple[str, tarfile.TarInfo, bytes]]]]:
    """Group consecutive members by key; yields (key, [(suffix, info, data), ...])."""
    key: str | None = None
    members: list[tuple[str, tarfile.TarInfo, bytes]] = []
    for info in tar:
        if not info.isfile():
            problems.append(f"member {info.name!r} is not a regular file")
            continue
        k, _, suffix = info.name.partition(".")
        f = tar.extractfile(info)
        data = f.read() if f is not None else b""
        if len(data) != info.size:
            raise tarfile.ReadError(f"member {info.name!r} truncated: {len(data)} of {info.size} bytes")
        if k != key:
            if key is not None:
                yield key, members
            key, members = k, []
        members.append((suffix, info, data))
    if key is not None:
        yield key, members


def verify_shard(path: Path, entry: dict[str, Any]) -> ShardCheck:
    """Check one shard file against its ``index.json`` entry and its offsets sidecar.

    Args:
        path: the shard file.
        entry: its ``index.json`` ``shards`` entry (``samples``, ``bytes``, ``sha256``, ``episodes``).

    Returns:
        Counts and the problems found (messages without the shard name).
    """
    res = ShardCheck()
    if not path.is_file():
        res.problems.append("shard file missing")
        res.readable = False
        return res
    side_path = offsets_path(path)
    sidecar: list[dict[str, Any]] | None = None
    try:
        sidecar = load_offsets(path)
    except ShardCorruptError as e:
        what = f"malformed ({e.__cause__})" if side_path.exists() else "missing"
        res.problems.append(f"offsets sidecar {side_path.name} {what}")

    seen: set[str] = set()
    with open(path, "rb") as raw:
        reader = _HashingReader(raw)
        try:
            with tarfile.open(fileobj=reader, mode="r|") as tar:  # type: ignore[call-overload]
                for key, members in _iter_samples(tar, res.problems):
                    _check_sample(key, members, res, seen, sidecar)
        except (tarfile.TarError, EOFError, OSError) as e:
            res.problems.append(f"unreadable tar after {res.samples} samples ({e}); truncated or corrupt")
            res.readable = False
        reader.drain()
    res.bytes = reader.count
    if reader.count != entry.get("bytes"):
        res.problems.append(f"size is {reader.count:,} bytes, index.json says {entry.get('bytes')!r}")
    if reader.sha.hexdigest() != entry.get("sha256"):
        res.problems.append(f"sha256 is {reader.sha.hexdigest()}, index.json says {entry.get('sha256')!r}")
    if res.samples != entry.get("samples"):
        res.problems.append(f"holds {res.samples} samples, index.json says {entry.get('samples')!r}")
    if not res.readable:  # counts below would only restate the unreadable tar
        return res
    if sidecar is not None and len(sidecar) != res.samples:
        res.problems.append(f"offsets sidecar lists {len(sidecar)} samples, the tar holds {res.samples}")
    episodes = list(dict.fromkeys(_episode_of(k) for k in res.keys))
    if "episodes" in entry and episodes != list(entry["episodes"]):
        res.problems.append(f"holds episodes {episodes}, index.json says {entry['episodes']}")
    return res


def _episode_of(key: str) -> str:
    try:
        return parse_sample_key(key)[0]
    except ValueError:
        return key


def _check_sample(key: str, members: list[tuple[str, tarfile.TarInfo, bytes]], res: ShardCheck,
                  seen: set[str], sidecar: list[dict[str, Any]] | None) -> None:
    i = res.samples
    res.samples += 1
    res.keys.append(key)
    p = res.problems
    if key in seen:
        p.append(f"sample {key}: key appears twice")
    seen.add(key)
    try:
        parse_sample_key(key)
    except ValueError:
        p.append(f"sample {key}: key is not '{{episode}}_{{frame:06d}}'")
    suffixes = [s for s, _, _ in members]
    unknown = [s for s in suffixes if s not in _MEMBER_ORDER]
    if unknown:
        p.append(f"sample {key}: unknown member(s) {', '.join(unknown)}")
    known = [_MEMBER_ORDER[s] for s in suffixes if s in _MEMBER_ORDER]
    if known != sorted(known) or len(set(known)) != len(known):
        p.append(f"sample {key}: members out of the documented order or repeated: {suffixes}")
    if JSON_MEMBER not in suffixes:
        p.append(f"sample {key}: no {JSON_MEMBER} member")
    for suffix, _, data in members:
        name = f"{key}.{suffix}"
        if suffix == JSON_MEMBER:
            _check_json(name, key, data, p)
        elif suffix.rpartition(".")[2] in _IMAGE_EXTS:
            res.images += _check_image(name, suffix, data, p)
    if sidecar is None:
        return
    if i >= len(sidecar):
        p.append(f"sample {key}: not in the offsets sidecar")
        return
    entry = sidecar[i]
    if entry.get("key") != key:
        p.append(f"sample {i}: offsets sidecar names {entry.get('key')!r}, the tar holds {key!r}")
        return
    want = {s: [info.offset_data, info.size] for s, info, _ in members}
    got = {s: list(v) for s, v in entry.get("members", {}).items()}
    if got != want:
        p.append(f"sample {key}: offsets sidecar {got} disagrees with the tar {want}")


def _verify_entry(args: tuple[str, str, dict[str, Any]]) -> tuple[str, ShardCheck]:
    root, rel, entry = args
    return rel, verify_shard(Path(root) / rel, entry)


# ---- the dataset --------------------------------------------------------------------------------

@logs_summary
def verify_dataset(path: Path | str, workers: int = 1,
                   progress: Callable[[int, int, int], None] | None = None) -> VerifyReport:
    """Verify a processed dataset against its ``index.json``.

    Args:
        path: the dataset directory (holding ``index.json``, ``shards/``, ``frames.parquet``).
        workers: processes checking shards in parallel (1 = in this process).
        progress: called after each shard with (shards done, shards total, samples read so far).

    Returns:
        The report; ``report.ok`` is False when anything is corrupt, missing or inconsistent, and
        every problem names its shard.

    Raises:
        ConfigError: ``workers`` < 1.
        InputNotFoundError: ``path`` is not a dataset (no ``index.json``).
        IndexMismatchError: ``index.json`` is not valid JSON of the documented shape.
        SchemaError: the dataset was written with another schema version.
    """
    if PROCESSES.problem(workers):
        raise ConfigError(f"--workers: {PROCESSES.problem(workers)}")
    root = Path(path)
    index = load_index(root)
    report = VerifyReport(dataset=str(root))
    entries = list(index.get("shards", []))
    jobs = [(str(root), str(e.get("path", "")), e) for e in entries]
    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs))) if workers > 1 and len(jobs) > 1 else None
    keys_of: dict[str, list[str]] = {}
    unreadable: set[str] = set()
    try:
        for rel, res in (pool.map(_verify_entry, jobs) if pool is not None else map(_verify_entry, jobs)):
            report.shards_checked += 1
            report.samples_read += res.samples
            report.images_decoded += res.images
            report.bytes_read += res.bytes
            report.problems.extend(VerifyProblem(rel, m) for m in res.problems)
            if res.readable:
                keys_of[rel] = res.keys
            else:
                unreadable.add(rel)
            if progress is not None:
                progress(report.shards_checked, len(jobs), report.samples_read)
    finally:
        if pool is not None:
            pool.shutdown()
    _check_counts(index, entries, report)
    _check_frames(root, index, keys_of, unreadable, report)
    _check_episodes(root, index, report)
    _check_quarantine(root, index, report)
    _check_stats(root, index, report)
    _check_strays(root, entries, report)
    return report


def _check_episodes(root: Path, index: dict[str, Any], report: VerifyReport) -> None:
    """Per-episode counts add up to the totals and match frames.parquet's rows per episode."""
    episodes = index["episodes"]
    for key, what in (("frames_seen", "frames_seen"), ("frames_ingested", "frames_ingested")):
        total = sum(e[key] for e in episodes.values())
        if total != index[key]:
            report.problems.append(VerifyProblem("", f"index.json: the episodes' {what} add up to {total:,}, "
                                                     f"the dataset's {what} is {index[key]:,}"))
    try:
        rows = Counter(load_frames(root).column("episode").to_pylist())
    except DatakitError:
        return                               # reported by _check_frames
    for name, e in episodes.items():
        if rows.get(name, 0) != e["frames_ingested"]:
            report.problems.append(VerifyProblem("", f"index.json: episode {name} lists {e['frames_ingested']} "
                                                     f"frames ingested, {FRAMES_FILE} has {rows.get(name, 0)}"))
    for name in sorted(set(rows) - set(episodes))[:5]:
        report.problems.append(VerifyProblem("", f"{FRAMES_FILE}: {rows[name]} row(s) of episode {name!r:.60}, "
                                                 f"which index.json does not list"))


def _check_quarantine(root: Path, index: dict[str, Any], report: VerifyReport) -> None:
    """quarantine.jsonl parses, every line is a record, and it accounts for every quarantined frame."""
    path = DatasetPaths(root).quarantine
    if not path.is_file():
        report.problems.append(VerifyProblem("", f"{path.name} missing"))
        return
    per_episode: Counter[str] = Counter()
    try:
        for rec in load_quarantine(root):
            per_episode[rec["episode"]] += rec["frames"] if rec["frame"] is None else 1
    except DatakitError as e:
        report.problems.append(VerifyProblem("", str(e).replace(f"{root}/", "")))
        return
    total = sum(per_episode.values())
    if total != index["frames_quarantined"]:
        report.problems.append(VerifyProblem("", f"{path.name} accounts for {total:,} quarantined frame(s), "
                                                 f"index.json frames_quarantined is {index['frames_quarantined']:,}"))
    for name, e in index["episodes"].items():
        expected = e["frames_seen"] - e["frames_ingested"]
        if per_episode.get(name, 0) != expected:
            report.problems.append(VerifyProblem("", f"{path.name}: episode {name} has {per_episode.get(name, 0)} "
                                                     f"quarantined frame(s), index.json says {expected}"))


def _check_stats(root: Path, index: dict[str, Any], report: VerifyReport) -> None:
    """stats.json parses, is of the documented shape, and counts the frames the index does."""
    try:
        stats = load_stats(root)
    except DatakitError as e:
        report.problems.append(VerifyProblem("", str(e).replace(f"{root}/", "")))
        return
    if stats["frames"] != index["frames_ingested"]:
        report.problems.append(VerifyProblem("", f"stats.json counts {stats['frames']:,} frames, index.json "
                                                 f"frames_ingested is {index['frames_ingested']:,}"))
    for split, info in index["splits"].items():
        block = (stats.get("splits") or {}).get(split)
        if isinstance(block, dict) and block.get("frames") != info.get("frames", block.get("frames")):
            report.problems.append(VerifyProblem("", f"stats.json split {split!r} counts {block.get('frames')} "
                                                     f"frames, index.json says {info.get('frames')}"))


def _check_counts(index: dict[str, Any], entries: list[dict[str, Any]], report: VerifyReport) -> None:
    total = sum(int(e.get("samples", 0)) for e in entries)
    if index.get("frames_ingested") != total:
        report.problems.append(VerifyProblem("", f"index.json: frames_ingested is {index.get('frames_ingested')!r} "
                                                 f"but the shards list {total} samples"))
    seen, ingested, quarantined = (index.get(k) for k in ("frames_seen", "frames_ingested", "frames_quarantined"))
    if all(isinstance(v, int) for v in (seen, ingested, quarantined)) and seen != ingested + quarantined:
        report.problems.append(VerifyProblem("", f"index.json: frames_seen {seen} != frames_ingested {ingested} "
                                                 f"+ frames_quarantined {quarantined}"))
    per_split = Counter()
    for e in entries:
        per_split[e.get("split", "")] += int(e.get("samples", 0))
    for split, info in (index.get("splits") or {}).items():
        frames = info.get("frames") if isinstance(info, dict) else None
        if frames is not None and frames != per_split.get(split, 0):
            report.problems.append(VerifyProblem("", f"index.json: split {split!r} has {frames} frames but its "
                                                     f"shards hold {per_split.get(split, 0)}"))


def _check_frames(root: Path, index: dict[str, Any], keys_of: dict[str, list[str]], unreadable: set[str],
                  report: VerifyReport) -> None:
    if not DatasetPaths(root).frames.is_file():
        report.problems.append(VerifyProblem("", f"{FRAMES_FILE} missing"))
        return
    try:
        frames = load_frames(root).select([Col.KEY, Col.SHARD, Col.POSITION]).to_pydict()
    except Exception as e:  # noqa: BLE001 - any parquet failure is a corrupt dataset, reported
        report.problems.append(VerifyProblem("", f"{FRAMES_FILE} unreadable ({e})"))
        return
    # frames.parquet may name a shard by its index path or by its file name.
    rel_of = {**{Path(r).name: r for r in (*keys_of, *unreadable)}, **{r: r for r in (*keys_of, *unreadable)}}
    bad: Counter[str] = Counter()
    rows = 0
    for key, shard, position in zip(frames[Col.KEY], frames[Col.SHARD], frames[Col.POSITION]):
        rows += 1
        rel = rel_of.get(str(shard))
        if rel in unreadable:
            continue   # already reported as unreadable or missing
        keys = keys_of.get(rel) if rel is not None else None
        if keys is None or position is None or not (0 <= position < len(keys)) or keys[position] != key:
            bad[rel or str(shard)] += 1
    if rows != index.get("frames_ingested"):
        report.problems.append(VerifyProblem("", f"{FRAMES_FILE} has {rows} rows, index.json frames_ingested is "
                                                 f"{index.get('frames_ingested')!r}"))
    for rel, n in bad.items():
        report.problems.append(VerifyProblem(rel, f"{n} {FRAMES_FILE} row(s) point at a shard/position that "
                                                  f"does not hold their key"))


def _check_strays(root: Path, entries: list[dict[str, Any]], report: VerifyReport) -> None:
    listed = {(root / str(e.get("path", ""))).resolve() for e in entries}
    shards_dir = DatasetPaths(root).shards
    if not shards_dir.is_dir():
        return
    for f in sorted(shards_dir.iterdir()):
        if f.name.endswith(PARTIAL_SUFFIX):
            report.warnings.append(f"{f.relative_to(root).as_posix()}: leftover temporary file of an "
                                   f"interrupted run (run `datakit ingest --resume` or delete it)")
        elif f.suffix == ".tar" and f.resolve() not in listed:
            report.problems.append(VerifyProblem(f.relative_to(root).as_posix(), "shard on disk is not listed "
                                                                                 "in index.json"))
        elif (f.name.endswith(OFFSETS_SUFFIX)
              and f.with_name(f.name.removesuffix(OFFSETS_SUFFIX) + ".tar").resolve() not in listed):
            report.warnings.append(f"{f.relative_to(root).as_posix()}: offsets sidecar of no listed shard")


# ---- the cheap cross-check (export-zarr, before it reads anything) -------------------------------

def check_structure(path: Path | str, index: dict[str, Any] | None = None,
                    hash_shards: bool = True) -> list[VerifyProblem]:
    """Cross-check ``index.json``, ``frames.parquet`` and the offsets sidecars without decoding anything.

    What a reader that follows the sidecars (``datakit export-zarr``) must know before it starts, so a
    lost shard entry or swapped offsets stop it instead of producing half a store: every shard is listed
    once, exists with its size (and sha256 when ``hash_shards``), its sidecar lists its sample count
    with offsets inside the file and the tar header at each offset naming that member;
    ``frames.parquet`` rows point at exactly the sidecars' keys; the counts of the index, the parquet
    and the episodes agree; no ``.tar`` in ``shards/`` is unlisted.

    Returns:
        The problems found (empty: consistent).
    """
    from datakit.store.shards import ShardFile

    root = Path(path)
    index = load_index(root) if index is None else index
    problems: list[VerifyProblem] = []
    keys_of: dict[str, list[str]] = {}
    for entry in index["shards"]:
        rel = entry["path"]
        file = root / rel
        if not file.is_file():
            problems.append(VerifyProblem(rel, "shard file missing"))
            continue
        if file.stat().st_size != entry["bytes"]:
            problems.append(VerifyProblem(rel, f"size is {file.stat().st_size:,} bytes, index.json says "
                                               f"{entry['bytes']:,}"))
            continue
        if hash_shards:
            with open(file, "rb") as f:
                if hashlib.file_digest(f, "sha256").hexdigest() != entry["sha256"]:
                    problems.append(VerifyProblem(rel, "sha256 differs from index.json"))
                    continue
        try:
            with ShardFile(file, name=rel) as shard:
                samples = shard.samples
                if len(samples) != entry["samples"]:
                    problems.append(VerifyProblem(rel, f"offsets sidecar lists {len(samples)} samples, index.json "
                                                       f"says {entry['samples']}"))
                    continue
                for sample in samples:
                    shard.check_headers(sample)
                keys_of[rel] = [smp["key"] for smp in samples]
        except ShardCorruptError as e:
            problems.append(VerifyProblem(rel, str(e).removeprefix(f"{rel}: ")))
    _check_counts(index, index["shards"], _Collect(problems))
    if problems:
        return problems
    try:
        frames = load_frames(root).select(["key", "episode", "shard", "position"]).to_pydict()
    except DatakitError as e:
        return [VerifyProblem("", str(e))]
    rel_of = {**{Path(r).name: r for r in keys_of}, **{r: r for r in keys_of}}
    seen: Counter[str] = Counter()
    bad = 0
    for key, shard, position in zip(frames["key"], frames["shard"], frames["position"]):
        rel = rel_of.get(str(shard))
        keys = keys_of.get(rel) if rel is not None else None
        if keys is None or position is None or not 0 <= position < len(keys) or keys[position] != key:
            bad += 1
        else:
            seen[rel] += 1
    if bad:
        problems.append(VerifyProblem("", f"{bad:,} {FRAMES_FILE} row(s) point at a shard/position whose sidecar "
                                          f"does not hold their key (a shard missing from index.json, or "
                                          f"swapped offsets)"))
    for rel, keys in keys_of.items():
        if seen[rel] != len(keys):
            problems.append(VerifyProblem(rel, f"{len(keys) - seen[rel]:,} sample(s) no {FRAMES_FILE} row points at"))
    rows = Counter(frames["episode"])
    for name, e in index["episodes"].items():
        if rows.get(name, 0) != e["frames_ingested"]:
            problems.append(VerifyProblem("", f"index.json: episode {name} lists {e['frames_ingested']} frames "
                                              f"ingested, {FRAMES_FILE} has {rows.get(name, 0)}"))
    _check_strays(root, index["shards"], _Collect(problems))
    return problems


class _Collect:
    """The ``problems`` list of a VerifyReport, for the checks shared with :func:`check_structure`."""

    def __init__(self, problems: list[VerifyProblem]) -> None:
        self.problems = problems
        self.warnings: list[str] = []
