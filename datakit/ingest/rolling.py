"""The shard-rolling rule: which shard of a split each sample goes to, as a pure function of the sample sizes.

A sample goes into the open shard when that shard is empty, or when it holds fewer than ``max_samples``
samples and the sample's bytes still fit under ``max_bytes``; a shard that reaches ``max_samples`` is
closed at once, one that a sample does not fit is closed when that sample arrives. Shard boundaries
therefore depend on the size of every earlier sample of the split: a merge of parts lays the bytes
out again through this rule rather than concatenating indexes (``docs/scale-out.md``). The writer
(:mod:`datakit.ingest.writer`) asks :func:`fits` and :func:`full`; :func:`layout` is the same rule
over a whole sequence, property-tested against the writer.
"""

from __future__ import annotations

from typing import Iterable

__all__ = ["fits", "full", "layout"]


def fits(samples: int, size: int, blob: int, max_samples: int, max_bytes: int) -> bool:
    """Whether a sample of ``blob`` bytes goes into an open shard holding ``samples`` samples of ``size`` bytes.

    An empty shard takes any sample (a sample never straddles shards, so one larger than
    ``max_bytes`` gets a shard of its own).
    """
    return samples == 0 or (samples < max_samples and size + blob <= max_bytes)


def full(samples: int, max_samples: int) -> bool:
    """Whether a shard holding ``samples`` samples is closed at once."""
    return samples >= max_samples


def layout(blobs: Iterable[int], max_samples: int, max_bytes: int,
           start: tuple[int, int] = (0, 0)) -> list[tuple[int, int]]:
    """``(samples, bytes)`` of each shard the rule makes of samples of the given sizes, in order.

    Args:
        blobs: each sample's size in bytes (tar headers and padding included), in split order.
        max_samples: ``IngestConfig.shard_samples``.
        max_bytes: ``IngestConfig.shard_bytes``.
        start: the open shard the samples continue (its samples and bytes), ``(0, 0)`` for none.

    Returns:
        One entry per shard, the continued one first; the last may still be open.
    """
    shards: list[tuple[int, int]] = []
    samples, size = start
    opened = samples > 0
    for blob in blobs:
        if not fits(samples, size, blob, max_samples, max_bytes):
            shards.append((samples, size))
            samples, size = 0, 0
        samples, size, opened = samples + 1, size + blob, True
        if full(samples, max_samples):
            shards.append((samples, size))
            samples, size, opened = 0, 0, False
    if opened:
        shards.append((samples, size))
    return shards
