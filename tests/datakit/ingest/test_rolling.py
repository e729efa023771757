"""The shard-rolling rule is a pure function, and the writer follows it exactly."""

from __future__ import annotations

import tempfile
from pathlib import Path

from hypothesis import given, strategies as st

from datakit.ingest.rolling import fits, full, layout
from datakit.ingest.writer import SplitShards
from datakit.store.index import DatasetPaths
from datakit.store.shards import encode_sample

END = 1024          # the two zero blocks that close a tar (in ShardInfo.bytes, not in the rule's sizes)


def _written(episodes: list[list[int]], max_samples: int, max_bytes: int) -> list[tuple[int, int]]:
    """(samples, bytes) of each shard the writer makes of episodes of samples with these data sizes."""
    with tempfile.TemporaryDirectory() as tmp:
        paths = DatasetPaths(Path(tmp))
        paths.shards.mkdir()
        done = []
        shards = SplitShards(paths, "train", [], 0, lambda rel: None, done.append, max_samples, max_bytes,
                             fsync=False)
        for e, sizes in enumerate(episodes):
            samples = [encode_sample(f"ep{e}_{i:06d}", [("json", b"x" * n)]) for i, n in enumerate(sizes)]
            shards.add(samples, f"ep{e}")
        shards.finish()
        return [(s.samples, s.bytes - END) for s in done]


@given(st.lists(st.lists(st.integers(0, 3000), max_size=6), max_size=6), st.integers(1, 5),
       st.integers(1, 8000))
def test_the_writer_rolls_shards_by_the_rule(episodes: list[list[int]], max_samples: int, max_bytes: int) -> None:
    blobs = [len(encode_sample("k_000000", [("json", b"x" * n)]).blob) for sizes in episodes for n in sizes]
    assert _written(episodes, max_samples, max_bytes) == layout(blobs, max_samples, max_bytes)


@given(st.lists(st.integers(1, 5000), max_size=40), st.integers(1, 6), st.integers(1, 9000), st.integers(0, 39))
def test_a_layout_continued_from_its_open_shard_equals_the_whole(blobs: list[int], max_samples: int,
                                                                 max_bytes: int, cut: int) -> None:
    # what an append relies on: laying out the rest from the open shard's state gives the same shards
    whole = layout(blobs, max_samples, max_bytes)
    head = layout(blobs[:cut], max_samples, max_bytes)
    if head and head[-1][0] < max_samples:
        kept, start = head[:-1], head[-1]
    else:
        kept, start = head, (0, 0)
    assert kept + layout(blobs[cut:], max_samples, max_bytes, start) == whole


def test_the_rule() -> None:
    assert fits(0, 0, 10**9, 1, 1)                  # an empty shard takes any sample
    assert not fits(1, 10, 1, 5, 10) and fits(1, 9, 1, 5, 10) and not fits(5, 0, 0, 5, 10)
    assert full(5, 5) and not full(4, 5)
    assert layout([], 3, 100) == [] and layout([60, 60, 10], 3, 100) == [(1, 60), (2, 70)]
