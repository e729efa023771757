"""The window index of a split (``frames.parquet`` + ``index.json``) and where its members lie.

Also where each frame's members lie in the shards (:func:`member_offsets`, from the shard sidecars).

A *window* is ``history + future`` frames of one episode, ``frame_skip`` frame numbers apart, taken
from a run of consecutive frame numbers, so a window never spans a frame quarantined inside the
episode. Each episode is cut into
*segments* (runs of consecutive frame numbers; one segment when nothing was quarantined) and
windows are numbered ``0 … N-1`` segment by segment (episodes sorted by id, frames in order), so
``N = Σ_segments max(0, frames − span + 1)`` with ``span = (window_len − 1)·frame_skip + 1`` —
equal to ``Σ_episodes`` when no frame of the
split was quarantined. A window is located by frame *rows* (one row
per ingested frame, in shard order), and every row knows its shard and its position inside it, so
an episode that continues into the next shard loses no window: the reader fetches each frame by
offsets from whichever shard holds it (``docs/loader.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from datakit.errors import IndexMismatchError, LoaderError
from datakit.schema import JSON_MEMBER, parse_sample_key, sample_key
from datakit.store.frames import Col, load_frames
from datakit.store.index import DatasetPaths, load_index
from datakit.store.shards import load_offsets
from datakit.store.source import DatasetSource

__all__ = ["FrameTable", "WindowIndex", "WindowSubset", "select_windows", "load_frame_table", "member_offsets"]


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
    table = table.filter(_eq(table.column(Col.SPLIT), split))
    episode = np.asarray(table.column(Col.EPISODE).to_pylist(), dtype=object)
    frame = table.column(Col.FRAME).to_numpy().astype(np.int64)
    position = table.column(Col.POSITION).to_numpy().astype(np.int64)
    shard_names = table.column(Col.SHARD).to_pylist()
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
    """Windows of ``length`` frames, ``step`` frame numbers apart, of one episode over a :class:`FrameTable`.

    With ``pad = p`` the first ``p`` frames of a window may fall before its segment's first frame
    and are then that first frame, repeated (the history rule of the embedding cache and of the
    closed-loop agent's buffer); with ``p = history − 1`` and no future frames every frame of a
    segment is the current frame of exactly one window.

    An episode is first cut into *segments*: runs of rows whose frame numbers follow each other
    (a frame quarantined inside an episode is absent from the table and ends a segment). Windows
    lie inside one segment, so none spans a hole; a window covers ``(length − 1)·step + 1``
    consecutive frames and holds every ``step``-th of them. Window ids are ``0 … len-1``, segment
    by segment, and :meth:`rows` maps ids to frame rows. Memory is O(segments): nothing per window.
    """

    def __init__(self, table: FrameTable, length: int, step: int = 1, pad: int = 0) -> None:
        if length < 1 or step < 1 or not 0 <= pad < length:
            raise ValueError(f"window length and step must be ≥ 1 and 0 ≤ pad < length, got {length}, {step}, {pad}")
        self.table = table
        self.length, self.step, self.pad = length, step, pad
        n = len(table)
        new = np.zeros(n, dtype=bool)                                   # (N,) a segment starts here
        new[table.episode_start[:-1][np.diff(table.episode_start) > 0]] = True
        if n:
            new[1:] |= table.frame[1:] != table.frame[:-1] + 1
        self.segment_start = np.append(np.flatnonzero(new), n).astype(np.int64)   # (S + 1,) first rows
        frames = np.diff(self.segment_start)
        self.span = (length - 1) * step + 1                               # consecutive frames a window covers
        # with padding, the first `pad` frames of a window may lie before the segment start (they
        # repeat its first frame), so only the rest must fit: windows = frames − (span − 1 − pad·step)
        self.per_segment = np.maximum(frames - (self.span - 1 - pad * step), 0)   # (S,) windows per segment
        self.offset = np.concatenate([[0], np.cumsum(self.per_segment)]).astype(np.int64)  # (S + 1,)

    def __len__(self) -> int:
        return int(self.offset[-1])

    def segment(self, ids: np.ndarray) -> np.ndarray:
        """(n,) segment number of each window id."""
        return np.searchsorted(self.offset, np.asarray(ids, np.int64), side="right") - 1

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """(n, length) frame rows of each window, oldest first (padded ones repeat the segment's first row)."""
        ids = np.asarray(ids, np.int64)
        s = self.segment(ids)
        start = self.segment_start[s]
        anchor = start + (ids - self.offset[s])                          # row of window frame `pad`
        rows = anchor[:, None] + self.step * (np.arange(self.length, dtype=np.int64) - self.pad)[None, :]
        return np.maximum(rows, start[:, None]) if self.pad else rows

    def frame_rows(self, ids: np.ndarray, position: int) -> np.ndarray:
        """(n,) frame row of window frame ``position`` (0 = oldest) of each window: one column of :meth:`rows`."""
        ids = np.asarray(ids, np.int64)
        s = self.segment(ids)
        start = self.segment_start[s]
        rows = start + (ids - self.offset[s]) + self.step * (position - self.pad)
        return np.maximum(rows, start) if self.pad else rows

    def chunks(self, chunk_windows: int) -> np.ndarray:
        """(C, 2) ``[begin, end)`` window-id ranges: runs of ≤ ``chunk_windows`` windows of one segment."""
        out = []
        for s in np.flatnonzero(self.per_segment):
            begin, end = int(self.offset[s]), int(self.offset[s + 1])
            starts = np.arange(begin, end, chunk_windows, dtype=np.int64)
            out.append(np.stack([starts, np.minimum(starts + chunk_windows, end)], axis=1))
        return np.concatenate(out) if out else np.zeros((0, 2), np.int64)


class WindowSubset:
    """Some windows of a :class:`WindowIndex`, renumbered ``0 … M-1`` in their original order.

    Offers what the epoch order and the batch assembly use of a window index (``len``, ``rows``,
    ``chunks``, ``table``, ``length``), so a loader reads the selection exactly as it reads a split:
    the windows' frames (history frames included) come from wherever they lie.
    """

    def __init__(self, windows: WindowIndex, ids: np.ndarray) -> None:
        self.base = windows
        self.ids = np.asarray(ids, np.int64)          # (M,) original window ids, ascending
        self.table, self.length, self.step, self.pad = windows.table, windows.length, windows.step, windows.pad

    def __len__(self) -> int:
        return len(self.ids)

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """(n, length) frame rows of windows ``ids`` of the selection."""
        return self.base.rows(self.ids[np.asarray(ids, np.int64)])

    def chunks(self, chunk_windows: int) -> np.ndarray:
        """(C, 2) ``[begin, end)`` ranges of selection ids: runs of ≤ ``chunk_windows`` windows that are
        consecutive windows of one segment."""
        if not len(self.ids):
            return np.zeros((0, 2), np.int64)
        seg = self.base.segment(self.ids)
        new = np.ones(len(self.ids), bool)                             # (M,) a run of consecutive windows starts
        new[1:] = (np.diff(self.ids) != 1) | (seg[1:] != seg[:-1])
        bounds = np.append(np.flatnonzero(new), len(self.ids))
        out = []
        for begin, end in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
            starts = np.arange(begin, end, chunk_windows, dtype=np.int64)
            out.append(np.stack([starts, np.minimum(starts + chunk_windows, end)], axis=1))
        return np.concatenate(out)


def select_windows(windows: WindowIndex, position: int, shards: Sequence[str] = (),
                   keys: Sequence[str] = ()) -> WindowSubset:
    """The windows whose *current* frame (window frame ``position``) lies in ``shards`` or is one of ``keys``.

    Only the current frame is tested: history (and future) frames may lie in other shards, e.g. the
    previous shard, when an episode continues across a shard boundary. A caching worker reads its
    shards this way; with ``pad_history`` and no future frames every frame of those shards is the
    current frame of exactly one selected window.

    Args:
        windows: the split's window index.
        position: index of the current frame inside a window (``history - 1``).
        shards: shard paths as in ``index.json`` (``shards/train-000003.tar``) or their file names
            (``train-000003.tar``, ``train-000003``).
        keys: sample keys.

    Raises:
        LoaderError: a shard is not a shard of the split, or a key is not a frame of it.
    """
    table = windows.table
    current = windows.frame_rows(np.arange(len(windows), dtype=np.int64), position)   # (N,) current rows
    keep = np.zeros(len(windows), bool)
    if shards:
        names = {}
        for i, p in enumerate(table.shards):
            for alias in (p, Path(p).name, Path(p).name.removesuffix(".tar")):
                names[alias] = i
        unknown = [s for s in shards if s not in names]
        if unknown:
            raise LoaderError(f"shards: {', '.join(unknown[:3])} not among the {len(table.shards)} shards of split "
                              f"{table.split!r}" + (f" ({Path(table.shards[0]).name} …)" if table.shards else ""))
        wanted = np.zeros(len(table.shards), bool)
        wanted[[names[s] for s in shards]] = True
        keep |= wanted[table.shard[current]]
    if keys:
        episode = {e: i for i, e in enumerate(table.episodes)}
        rows, missing = [], []
        for k in keys:
            ep, frame = parse_sample_key(k) if "_" in k else (k, -1)
            e = episode.get(ep)
            if e is None:
                missing.append(k)
                continue
            lo, hi = int(table.episode_start[e]), int(table.episode_start[e + 1])
            r = lo + int(np.searchsorted(table.frame[lo:hi], frame))
            if r < hi and table.frame[r] == frame:
                rows.append(r)
            else:
                missing.append(k)
        if missing:
            raise LoaderError(f"keys: {', '.join(repr(k) for k in missing[:3])} not among the frames of split "
                              f"{table.split!r}")
        keep |= np.isin(current, np.asarray(rows, np.int64))
    return WindowSubset(windows, np.flatnonzero(keep))


def member_offsets(source: DatasetSource, index: Mapping[str, Any], table: Any,
                   names: Sequence[str]) -> dict[str, np.ndarray]:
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
