"""Tests of datakit.load.windows: window counts and rows against frames.parquet, epoch order, rank split."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import LoaderError
from datakit.ingest import IngestConfig, ingest
from datakit.load.config import LoaderConfig
from datakit.load.loader import Loader
from datakit.load.order import OrderConfig, epoch_order, num_batches, rank_windows
from datakit.load.windows import FrameTable, WindowIndex, load_frame_table
from datakit.store.index import load_index
from tests.datakit.factories import corrupt_frame, write_native_episode
from tests.datakit.load.test_loader import dataset  # noqa: F401  (session fixture: a tiny ingested dataset)


def _parquet_episode_frames(root, split="train"):
    rows = pq.read_table(root / "frames.parquet").to_pylist()
    return Counter(r["episode"] for r in rows if r["split"] == split), rows


@pytest.mark.parametrize("length", [1, 2, 4, 7])
def test_window_count_matches_frames_parquet(dataset, length):  # noqa: F811
    per_episode, _ = _parquet_episode_frames(dataset)
    expected = sum(max(0, n - length + 1) for n in per_episode.values())
    assert len(WindowIndex(load_frame_table(dataset, "train"), length)) == expected


def test_windows_stay_in_one_episode_and_cross_shards(dataset):  # noqa: F811
    _, parquet = _parquet_episode_frames(dataset)
    by_key = {r["key"]: r for r in parquet}
    table = load_frame_table(dataset, "train")
    win = WindowIndex(table, 4)
    rows = win.rows(np.arange(len(win)))                     # (N, 4)
    crossing = 0
    seen_starts = set()
    for window in rows:
        recs = [by_key[table.key(int(r))] for r in window]
        assert len({r["episode"] for r in recs}) == 1
        frames = [r["frame"] for r in recs]
        assert frames == list(range(frames[0], frames[0] + 4))
        crossing += len({r["shard"] for r in recs}) > 1
        assert (table.shards[table.shard[window[0]]], int(table.position[window[0]])) == \
            (recs[0]["shard"], recs[0]["position"])
        seen_starts.add((recs[0]["episode"], frames[0]))
    assert crossing > 0, "fixture must have episodes spanning shards"
    assert len(seen_starts) == len(win)


def test_split_check(dataset):  # noqa: F811
    with pytest.raises(LoaderError, match="no split 'nope'"):
        load_frame_table(dataset, "nope")


def _segments(frames):
    """Lengths of the runs of consecutive frame numbers in a sorted list."""
    runs = []
    for i, f in enumerate(frames):
        if i and f == frames[i - 1] + 1:
            runs[-1] += 1
        else:
            runs.append(1)
    return runs


def test_windows_never_span_a_quarantined_frame(tmp_path):
    raw = tmp_path / "raw"
    damaged = write_native_episode(raw, "ep00", frames=12, size=32, seed=0)
    write_native_episode(raw, "ep01", frames=5, size=32, seed=1)
    corrupt_frame(damaged, 5, "garbage_jpg")
    ds = tmp_path / "ds"
    ingest(IngestConfig(raw=raw, out=ds, shard_samples=4, val_fraction=0.0, fsync=False))
    assert load_index(ds)["episodes"]["ep00"]["frames_quarantined"] == 1
    table = load_frame_table(ds, "train")
    by_episode = {e: table.frame[table.episode_start[i]:table.episode_start[i + 1]].tolist()
                  for i, e in enumerate(table.episodes)}
    assert by_episode == {"ep00": [0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11], "ep01": [0, 1, 2, 3, 4]}
    for length in (1, 3, 5, 6, 7):
        win = WindowIndex(table, length)
        segments = [n for frames in by_episode.values() for n in _segments(frames)]   # [5, 6, 5]
        assert len(win) == sum(max(0, n - length + 1) for n in segments)
        for window in win.rows(np.arange(len(win))):
            episode = {table.key(int(r)).rsplit("_", 1)[0] for r in window}
            frames = table.frame[window].tolist()
            assert len(episode) == 1 and frames == list(range(frames[0], frames[0] + length))
    assert len(WindowIndex(table, 3)) == 3 + 4 + 3 < sum(n - 3 + 1 for n in (11, 5))   # not Σ over episodes
    loader = Loader(LoaderConfig(dataset=str(ds), history=2, future=1, batch_size=4, shuffle_buffer=64,
                                 chunk_windows=2))
    frames = [f for b in loader for f in b["frame"].tolist()]
    assert len(frames) == loader.windows == 10
    assert all(f == list(range(f[0], f[0] + 3)) for f in frames)


@settings(max_examples=40, deadline=None)
@given(frames=st.lists(st.lists(st.integers(0, 40), max_size=25, unique=True), min_size=1, max_size=4),
       length=st.integers(1, 5), chunk=st.integers(1, 4), step=st.integers(1, 4))
def test_windows_with_holes_count_and_stay_consecutive(frames, length, chunk, step):
    frames = [sorted(f) for f in frames if f] or [[0]]
    table = _table_of(frames)
    starts = table.episode_start
    win = WindowIndex(table, length, step)
    span = (length - 1) * step + 1
    assert len(win) == sum(max(0, k - span + 1) for f in frames for k in _segments(f))
    rows = win.rows(np.arange(len(win)))
    episode = np.searchsorted(starts, rows, side="right") - 1
    assert (episode == episode[:, :1]).all()
    assert (np.diff(table.frame[rows], axis=1) == step).all()          # frame_skip apart, no hole inside
    assert (np.diff(rows, axis=1) == step).all()
    assert len({tuple(r) for r in rows.tolist()}) == len(win)                  # every window once
    chunks = win.chunks(chunk)
    assert (chunks[:, 1] - chunks[:, 0] <= chunk).all() and (chunks[:, 1] - chunks[:, 0]).sum() == len(win)
    for b, e in chunks.tolist():                                               # a chunk stays in one segment
        r = win.rows(np.arange(b, e))
        assert (np.diff(table.frame[r[:, 0]]) == 1).all() and len(set(episode[b:e, 0].tolist())) == 1
    if len(win):                                                               # every frame of a window exists
        assert set(table.frame[rows[:, -1]] - table.frame[rows[:, 0]]) == {span - 1}


@settings(max_examples=40, deadline=None)
@given(frames=st.lists(st.lists(st.integers(0, 40), max_size=25, unique=True), min_size=1, max_size=4),
       history=st.integers(1, 5), future=st.integers(0, 2), step=st.integers(1, 3))
def test_padded_history_gives_every_frame_one_window(frames, history, future, step):
    frames = [sorted(f) for f in frames if f] or [[0]]
    table = _table_of(frames)
    n = len(table.frame)
    win = WindowIndex(table, history + future, step, pad=history - 1)
    assert len(win) == sum(max(0, k - future * step) for f in frames for k in _segments(f))
    rows = win.rows(np.arange(len(win)))
    current = rows[:, history - 1]
    assert len(set(current.tolist())) == len(win)                         # each current frame once
    if not future:
        assert sorted(current.tolist()) == list(range(n))                 # … and every frame is one
    seg = np.searchsorted(win.segment_start, rows, side="right") - 1
    assert (seg == seg[:, :1]).all()                                      # never across a hole
    first = win.segment_start[seg[:, 0]]
    wanted = current[:, None] + step * (np.arange(history + future) - (history - 1))[None, :]
    assert (rows == np.maximum(wanted, first[:, None])).all()           # before the segment: its first frame


def _table_of(frames):
    """A one-shard FrameTable of episodes holding these sorted frame numbers (one list per episode)."""
    starts = np.concatenate([[0], np.cumsum([len(f) for f in frames])]).astype(np.int64)
    n = int(starts[-1])
    return FrameTable(split="train", episodes=tuple(f"e{i:03d}" for i in range(len(frames))),
                      episode_start=starts, frame=np.concatenate([np.asarray(f, np.int64) for f in frames])
                      if n else np.zeros(0, np.int64), shard=np.zeros(n, np.int32),
                      position=np.arange(n, dtype=np.int64), shards=("shards/train-000000.tar",),
                      shard_samples=(n,))


def _table(lengths):
    """Episodes of these lengths, frames 0, 1, … without holes."""
    return _table_of([range(k) for k in lengths])


def test_same_seed_same_order_new_epoch_new_order():
    win = WindowIndex(_table([30, 41, 17, 25]), 3)
    cfg = OrderConfig(batch_size=8, chunk_windows=4, shuffle_buffer=64)
    a, b = epoch_order(win, cfg, 0), epoch_order(win, cfg, 0)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, epoch_order(win, cfg, 1))
    assert not np.array_equal(a, epoch_order(win, OrderConfig(batch_size=8, chunk_windows=4, shuffle_buffer=64,
                                                                seed=1), 0))
    assert sorted(a.tolist()) == list(range(len(win)))
    plain = epoch_order(win, OrderConfig(batch_size=8, shuffle=False), 5)
    assert plain.tolist() == list(range(len(win)))


@settings(max_examples=40, deadline=None)
@given(lengths=st.lists(st.integers(0, 30), min_size=1, max_size=6), length=st.integers(1, 4),
       world=st.integers(1, 5), batch=st.integers(1, 9), chunk=st.integers(1, 6), buffer=st.integers(1, 40),
       uneven=st.sampled_from(["pad", "drop"]), drop_last=st.booleans(), epoch=st.integers(0, 3))
def test_ranks_equal_and_cover(lengths, length, world, batch, chunk, buffer, uneven, drop_last, epoch):
    win = WindowIndex(_table(lengths), length)
    total = len(win)
    cfg = OrderConfig(batch_size=batch, chunk_windows=chunk, shuffle_buffer=buffer, uneven=uneven,
                      drop_last=drop_last, seed=3)
    if total == 0 or rank_windows(total, world, uneven) == 0:
        with pytest.raises(LoaderError):
            epoch_order(win, cfg, epoch, 0, world)
        return
    parts = [epoch_order(win, cfg, epoch, r, world) for r in range(world)]
    nb = num_batches(total, cfg, world)
    for p in parts:  # every rank: the same number of batches, known from the index alone
        assert -(-len(p) // batch) == nb
    per_rank = rank_windows(total, world, uneven)
    if not drop_last:
        everything = np.concatenate(parts)
        assert len(everything) == world * per_rank
        counts = Counter(everything.tolist())
        if uneven == "pad":
            assert set(counts) == set(range(total))                 # nothing lost
            assert sum(c - 1 for c in counts.values()) == world * per_rank - total   # only the padding repeats
        else:
            assert max(counts.values()) == 1                          # drop: disjoint
            assert len(counts) == world * (total // world)


def test_drop_needs_enough_windows():
    win = WindowIndex(_table([3]), 1)
    with pytest.raises(LoaderError, match="3 windows for 4 ranks with uneven='drop'"):
        epoch_order(win, OrderConfig(uneven="drop"), 0, 0, 4)
    with pytest.raises(LoaderError, match="no window of 5 frames"):
        epoch_order(WindowIndex(_table([3, 4]), 5), OrderConfig(), 0)
