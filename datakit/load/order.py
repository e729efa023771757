"""The order of one epoch: which windows each rank yields, batch by batch (``docs/loader.md``).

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

import math
from dataclasses import dataclass

import numpy as np

from datakit.errors import LoaderError
from datakit.load.windows import WindowIndex

__all__ = ["UNEVEN", "OrderConfig", "epoch_order", "rank_windows", "num_batches"]

UNEVEN: tuple[str, ...] = ("pad", "drop")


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
