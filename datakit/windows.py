"""The window index of a split (``frames.parquet`` + ``index.json``), its member offsets, and the epoch order.

Also where a dataset's files are (:class:`DatasetSource`: a directory, or a local mirror of an
fsspec URL, whose shards it opens as :class:`datakit.shards.ShardFile`) and where each frame's
members lie in them (:func:`member_offsets`, from the shard sidecars).

A *window* is ``history + future`` consecutive frames of one episode: consecutive frame numbers,
so a window never spans a frame quarantined inside the episode. Each episode is cut into
*segments* (runs of consecutive frame numbers; one segment when nothing was quarantined) and
windows are numbered ``0 … N-1`` segment by segment (episodes sorted by id, frames in order), so
``N = Σ_segments max(0, frames − window_len + 1)`` — equal to ``Σ_episodes`` when no frame of the
split was quarantined. A window is located by frame *rows* (one row
per ingested frame, in shard order), and every row knows its shard and its position inside it, so
an episode that continues into the next shard loses no window: the reader fetches each frame by
offsets from whichever shard holds it (``docs/loader.md``).

The order of one epoch (:func:`epoch_order`) is fixed by ``(seed, epoch)`` alone:

1. windows are grouped into *chunks* of at most ``chunk_windows`` consecutive windows of one
   episode, and the chunks are permuted (the episode-chunk-order shuffle);
2. the resulting sequence is cut into ``world_size`` equal contiguous parts, one per rank, padded
   by repeating windows from the start of the sequence (``uneven="pad"``) or truncated to
   ``N // world_size`` (``uneven="drop"``), so every rank has the same number of windows;
3. each rank's part is cut into blocks of ``shuffle_buffer`` windows (rounded up to whole
   batches) and each block is permuted (the sample shuffle buffer, seeded by
   ``(seed, epoch, rank, block)``).

Batch ``j`` of a rank is ``order[j * batch_size:(j + 1) * batch_size]``. Everything here is
integer arithmetic over the index; no image is touched.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from datakit.dataset import DatasetPaths, load_frames, load_index
from datakit.errors import IndexMismatchError, LoaderError, ShardCorruptError
from datakit.schema import JSON_MEMBER, sample_key
from datakit.shards import ShardFile, load_offsets

__all__ = ["UNEVEN", "FrameTable", "WindowIndex", "OrderConfig", "DatasetSource",
           "load_frame_table", "member_offsets", "epoch_order", "rank_windows", "num_batches"]

UNEVEN: tuple[str, ...] = ("pad", "drop")


@dataclass(frozen=True)
class FrameTable:
    """The ingested frames of one split, one row per frame, episodes sorted by id, frames in order."""

    split: str
    episodes: tuple[str, ...]     # episode ids, in row order
    episode_start: np.ndarray     # (E + 1,) int64: rows of episode e are [start[e], start[e + 1])
    frame: np.ndarray             # (N,) int64 frame number inside its episode
    shard: np.ndarray             # (N,) int32 index into ``shards``
    position: np.ndarray          # (N,) int64 sample index inside its shard
    shards: tuple[str, ...]       # shard paths relative to the dataset root, index order
    shard_samples: tuple[int, ...]  # samples per shard (index.json)

    def __post_init__(self) -> None:
        # (N,) int32 episode number of each row, so a key costs no search (4 bytes per frame)
        episode = np.repeat(np.arange(len(self.episodes), dtype=np.int32), np.diff(self.episode_start))
        object.__setattr__(self, "_episode", episode)

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def episode_of_row(self) -> np.ndarray:
        """(N,) episode number of each row."""
        return self._episode

    def key(self, row: int) -> str:
        """The sample key of one row."""
        return sample_key(self.episodes[self._episode[row]], int(self.frame[row]))


def load_frame_table(root: Path, split: str, index: Mapping[str, Any] | None = None) -> FrameTable:
    """Build the frame table of one split from ``frames.parquet``, checked against ``index.json``.

    Args:
        root: a local dataset directory.
        split: e.g. ``"train"``.
        index: the parsed ``index.json`` when the caller has it already.

    Returns:
        The split's frames in episode/frame order with their shard and position.

    Raises:
        LoaderError: the split does not exist in the dataset.
        IndexMismatchError: ``frames.parquet`` disagrees with ``index.json`` (frame counts, shard
            names, positions) or repeats a frame.
    """
    index = load_index(root) if index is None else index
    frames_path = DatasetPaths(Path(root)).frames
    splits = index.get("splits", {})
    if split not in splits:
        raise LoaderError(f"{root}: no split {split!r} (splits: {', '.join(sorted(splits)) or 'none'})")
    shards = [s for s in index["shards"] if s["split"] == split]
    shard_paths = tuple(s["path"] for s in shards)
    lookup = {p: i for i, p in enumerate(shard_paths)}
    lookup.update({Path(p).name: i for i, p in enumerate(shard_paths)})

    table = load_frames(root)
    table = table.filter(_eq(table.column("split"), split))
    episode = np.asarray(table.column("episode").to_pylist(), dtype=object)
    frame = table.column("frame").to_numpy().astype(np.int64)
    position = table.column("position").to_numpy().astype(np.int64)
    shard_names = table.column("shard").to_pylist()
    unknown = sorted({s for s in shard_names if s not in lookup})
    if unknown:
        raise IndexMismatchError(f"{frames_path}: shard(s) {', '.join(unknown[:3])} of split {split!r} "
                                 f"are not in index.json; re-run `datakit ingest`")
    shard = np.fromiter((lookup[s] for s in shard_names), dtype=np.int32, count=len(shard_names))
    expected = int(splits[split].get("frames", len(frame)))
    if len(frame) != expected:
        raise IndexMismatchError(f"{frames_path}: {len(frame)} rows for split {split!r}, index.json "
                                 f"says {expected} frames; re-run `datakit ingest`")

    order = np.lexsort((frame, episode.astype(str))) if len(frame) else np.zeros(0, np.int64)
    episode, frame, shard, position = episode[order], frame[order], shard[order], position[order]
    new_episode = np.ones(len(frame), dtype=bool)
    new_episode[1:] = episode[1:] != episode[:-1]
    same = ~new_episode[1:]
    if np.any(same & (frame[1:] <= frame[:-1])):
        i = int(np.flatnonzero(same & (frame[1:] <= frame[:-1]))[0]) + 1
        raise IndexMismatchError(f"{frames_path}: frame {frame[i]} of episode {episode[i]} appears twice")
    samples = tuple(int(s["samples"]) for s in shards)
    bad = np.flatnonzero((position < 0) | (position >= np.asarray(samples, np.int64)[shard])) if len(frame) else []
    if len(bad):
        i = int(bad[0])
        raise IndexMismatchError(f"{frames_path}: position {position[i]} of {episode[i]} frame {frame[i]} "
                                 f"lies outside shard {shard_paths[shard[i]]} ({samples[shard[i]]} samples)")
    starts = np.flatnonzero(new_episode)
    return FrameTable(split=split, episodes=tuple(str(e) for e in episode[starts]),
                      episode_start=np.append(starts, len(frame)).astype(np.int64),
                      frame=frame, shard=shard, position=position, shards=shard_paths,
                      shard_samples=samples)


def _eq(column: Any, value: str) -> Any:
    import pyarrow.compute as pc

    return pc.equal(column, value)


class WindowIndex:
    """Windows of ``length`` consecutive frames of one episode over a :class:`FrameTable`.

    An episode is first cut into *segments*: runs of rows whose frame numbers follow each other
    (a frame quarantined inside an episode is absent from the table and ends a segment). Windows
    lie inside one segment, so none spans a hole; window ids are ``0 … len-1``, segment by
    segment, and :meth:`rows` maps ids to frame rows. Memory is O(segments): nothing per window.
    """

    def __init__(self, table: FrameTable, length: int) -> None:
        if length < 1:
            raise ValueError(f"window length must be ≥ 1, got {length}")
        self.table = table
        self.length = length
        n = len(table)
        new = np.zeros(n, dtype=bool)                                   # (N,) a segment starts here
        new[table.episode_start[:-1][np.diff(table.episode_start) > 0]] = True
        if n:
            new[1:] |= table.frame[1:] != table.frame[:-1] + 1
        self.segment_start = np.append(np.flatnonzero(new), n).astype(np.int64)   # (S + 1,) first rows
        frames = np.diff(self.segment_start)
        self.per_segment = np.maximum(frames - length + 1, 0)             # (S,) windows per segment
        self.offset = np.concatenate([[0], np.cumsum(self.per_segment)]).astype(np.int64)  # (S + 1,)

    def __len__(self) -> int:
        return int(self.offset[-1])

    def segment(self, ids: np.ndarray) -> np.ndarray:
        """(n,) segment number of each window id."""
        return np.searchsorted(self.offset, np.asarray(ids, np.int64), side="right") - 1

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """(n, length) frame rows of each window, oldest first."""
        ids = np.asarray(ids, np.int64)
        s = self.segment(ids)
        first = self.segment_start[s] + (ids - self.offset[s])
        return first[:, None] + np.arange(self.length, dtype=np.int64)[None, :]

    def chunks(self, chunk_windows: int) -> np.ndarray:
        """(C, 2) ``[begin, end)`` window-id ranges: runs of ≤ ``chunk_windows`` windows of one segment."""
        out = []
        for s in np.flatnonzero(self.per_segment):
            begin, end = int(self.offset[s]), int(self.offset[s + 1])
            starts = np.arange(begin, end, chunk_windows, dtype=np.int64)
            out.append(np.stack([starts, np.minimum(starts + chunk_windows, end)], axis=1))
        return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


@dataclass(frozen=True)
class OrderConfig:
    """The options that fix an epoch's window order (a view of ``LoaderConfig``)."""

    batch_size: int = 64          # windows per batch
    shuffle: bool = True          # permute chunks and shuffle inside blocks
    seed: int = 0                 # with the epoch, seeds every permutation
    chunk_windows: int = 16       # windows per episode chunk (unit of the chunk-order shuffle)
    shuffle_buffer: int = 1024    # windows per shuffle block (rounded up to whole batches)
    uneven: str = "pad"           # "pad" | "drop": how ranks are made equal
    drop_last: bool = False       # drop each rank's final partial batch


def rank_windows(total: int, world_size: int, uneven: str) -> int:
    """Windows each rank yields per epoch: ``ceil(total / world)`` (pad) or ``total // world`` (drop)."""
    return -(-total // world_size) if uneven == "pad" else total // world_size


def num_batches(total: int, cfg: OrderConfig, world_size: int) -> int:
    """Batches each rank yields per epoch (the loader's ``len()``)."""
    n = rank_windows(total, world_size, cfg.uneven)
    return n // cfg.batch_size if cfg.drop_last else -(-n // cfg.batch_size)


def epoch_order(windows: WindowIndex, cfg: OrderConfig, epoch: int, rank: int = 0,
                world_size: int = 1) -> np.ndarray:
    """The window ids one rank yields in one epoch, in order (batch ``j`` is the ``j``-th slice).

    Args:
        windows: the split's window index.
        cfg: the ordering options.
        epoch: the epoch number (with ``cfg.seed`` it seeds every permutation).
        rank: this process's rank in ``[0, world_size)``.
        world_size: number of ranks.

    Returns:
        (num_batches · batch_size or fewer,) int64 window ids; equal length on every rank.

    Raises:
        LoaderError: there are no windows, or fewer windows than ranks with ``uneven="drop"``.
    """
    total = len(windows)
    if total == 0:
        raise LoaderError(f"split {windows.table.split!r} has no window of {windows.length} frames "
                          f"(episodes are shorter); lower history/future")
    per_rank = rank_windows(total, world_size, cfg.uneven)
    if per_rank == 0:
        raise LoaderError(f"split {windows.table.split!r} has {total} windows for {world_size} ranks "
                          f"with uneven='drop'; use uneven='pad' or fewer ranks")
    if cfg.shuffle:
        chunks = windows.chunks(cfg.chunk_windows)
        chunks = chunks[np.random.default_rng([cfg.seed, epoch]).permutation(len(chunks))]
        seq = np.concatenate([np.arange(b, e, dtype=np.int64) for b, e in chunks])
    else:
        seq = np.arange(total, dtype=np.int64)
    begin = rank * per_rank
    part = np.take(seq, np.arange(begin, begin + per_rank) % total)     # pad wraps to the start
    used = num_batches(total, cfg, world_size) * cfg.batch_size
    if cfg.shuffle:
        block = max(1, math.ceil(cfg.shuffle_buffer / cfg.batch_size)) * cfg.batch_size
        for b, start in enumerate(range(0, len(part), block)):
            rng = np.random.default_rng([cfg.seed, epoch, rank, b])
            part[start:start + block] = rng.permutation(part[start:start + block])
    return part[:used]


# ---- where the files are ---------------------------------------------------------------------------

def _is_local(url: str) -> bool:
    return "://" not in url or url.startswith("file://")


class DatasetSource:
    """Where a dataset's files are: a local directory, or a local mirror of a remote URL.

    A remote dataset's small files (index, frames, stats, offsets) are copied at init; each shard
    is fetched into the mirror on its first read (atomically), then read by offsets like a local one.
    """

    def __init__(self, url: str, cache_dir: str) -> None:
        self.url = url.rstrip("/")
        if _is_local(url):
            self.root = Path(url.removeprefix("file://"))
            self.remote = False
            return
        base = Path(cache_dir or Path.home() / ".cache" / "datakit" / "remote")
        self.root = base / hashlib.sha256(self.url.encode()).hexdigest()[:16]
        self.remote = True

    def _fs(self) -> Any:
        import fsspec

        return fsspec.core.url_to_fs(self.url)

    def fetch(self, rel: str) -> Path:
        """Local path of a dataset file, copying it from the remote URL first if needed."""
        local = self.root / rel
        if self.remote and not local.exists():
            fs, base = self._fs()
            local.parent.mkdir(parents=True, exist_ok=True)
            tmp = local.with_name(f"{local.name}.{os.getpid()}.partial")
            try:
                fs.get_file(f"{base.rstrip('/')}/{rel}", str(tmp))
            except (OSError, ValueError) as e:
                tmp.unlink(missing_ok=True)
                raise ShardCorruptError(f"{self.url}/{rel}: cannot fetch ({e})") from e
            os.replace(tmp, local)
        return local

    def where(self, rel: str) -> str:
        """The URL (or path) of a dataset file, for messages."""
        return f"{self.url}/{rel}"

    def open_shard(self, rel: str) -> ShardFile:
        """Open a shard for reads by offsets (fetched first when remote); errors name its URL."""
        return ShardFile(self.fetch(rel), name=self.where(rel))


def member_offsets(source: DatasetSource, index: Mapping[str, Any], table: Any, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Data offsets of the wanted members of every frame row, from the split's shard sidecars.

    Args:
        source: where the dataset's files are.
        index: the parsed ``index.json``.
        table: the split's :class:`FrameTable`.
        names: member names (``rgb_front``, ``seg_front``, ``json``; extensions are matched).

    Returns:
        member → (N, 2) int64 ``[offset, size]`` per frame row.

    Raises:
        IndexMismatchError: a sidecar's key at a row's position is not the row's sample key.
        LoaderError: a member is missing in some samples (count and first key named).
    """
    out = {m: np.full((len(table), 2), -1, np.int64) for m in names}
    entries = {s["path"]: s for s in index["shards"]}
    missing: dict[str, list[str]] = {m: [] for m in names}
    for s, rel in enumerate(table.shards):
        rows = np.flatnonzero(table.shard == s)
        if not len(rows):
            continue
        source.fetch(entries[rel]["offsets"])
        samples = load_offsets(source.root / rel)
        episode_of = np.searchsorted(table.episode_start, rows, side="right") - 1
        for row, e in zip(rows, episode_of):
            pos = int(table.position[row])
            key = sample_key(table.episodes[e], int(table.frame[row]))
            entry = samples[pos] if pos < len(samples) else None
            if entry is None or entry.get("key") != key:
                found = None if entry is None else entry.get("key")
                raise IndexMismatchError(f"{source.where(rel)}: sample {pos} is {found!r}, frames.parquet "
                                         f"says {key!r}; the index is stale, re-run `datakit ingest`")
            for m in names:
                hit = _find_member(entry["members"], m)
                if hit is None:
                    missing[m].append(key)
                else:
                    out[m][row] = hit
    bad = {m: ks for m, ks in missing.items() if ks}
    if bad:
        raise LoaderError("; ".join(f"member {m} is missing in {len(ks)} of {len(table)} {table.split} samples "
                                    f"(first {ks[0]})" for m, ks in bad.items())
                          + "; ask only for members the dataset has")
    return out


def _find_member(members: Mapping[str, Any], name: str) -> tuple[int, int] | None:
    if name == JSON_MEMBER:
        hit = members.get(JSON_MEMBER)
    else:
        hit = next((v for k, v in members.items() if k.partition(".")[0] == name), None)
    return None if hit is None else (int(hit[0]), int(hit[1]))
