"""Train/val assignment of whole episodes: by a seeded hash of the episode id, or by a metadata field.

An episode is never split across train and val. Both rules are deterministic functions of the
inputs, so re-ingesting (or resuming) assigns every episode to the same split.
"""

from __future__ import annotations

import fnmatch
import hashlib
from typing import Any, Iterable, Mapping, Sequence

__all__ = ["TRAIN", "VAL", "SPLITS", "SPLIT_FIELDS", "episode_hash", "split_by_fraction", "split_by_field",
           "assign_splits"]

TRAIN = "train"
VAL = "val"
SPLITS: tuple[str, ...] = (TRAIN, VAL)
SPLIT_FIELDS: tuple[str, ...] = ("town", "weather")   # episode.json fields usable with --split-by


def episode_hash(episode: str, seed: int) -> str:
    """The seeded, platform-independent hash that orders episodes for the fraction split."""
    # surrogateescape: a folder name that is not UTF-8 hashes as its own bytes (it is quarantined, but ranked)
    return hashlib.sha256(f"{seed}\0{episode}".encode("utf-8", "surrogateescape")).hexdigest()


def split_by_fraction(episodes: Iterable[str], fraction: float, seed: int) -> dict[str, str]:
    """Assign episodes to val by rank of their seeded hash: the ``round(fraction · n)`` lowest.

    Ranking (rather than thresholding each hash) gives the requested fraction even for a handful
    of episodes. When ``0 < fraction < 1`` and there are at least two episodes, val and train
    each get at least one episode.

    Args:
        episodes: every episode id listed in the raw root (quarantined ones included, so a bad
            episode never shifts the others' splits).
        fraction: share of episodes in val, in [0, 1).
        seed: the split seed.

    Returns:
        Episode id → ``"train"`` or ``"val"``.
    """
    ids = sorted(set(episodes))
    n = len(ids)
    n_val = round(fraction * n)
    if 0 < fraction and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    ranked = sorted(ids, key=lambda e: (episode_hash(e, seed), e))
    val = set(ranked[:n_val])
    return {e: VAL if e in val else TRAIN for e in ids}


def split_by_field(meta: Mapping[str, Any], field: str, holdout: Sequence[str]) -> str:
    """``"val"`` when the episode's ``field`` (e.g. town) is one of the held-out values, else ``"train"``."""
    return VAL if str(meta.get(field)) in holdout else TRAIN


def assign_splits(order: Sequence[str], fraction: float, seed: int, train_only: Sequence[str],
                  by_field: bool) -> dict[str, str | None]:
    """The split of every episode that the episode ids decide: pinned ones (``train_only`` glob patterns) to
    train, the others by :func:`split_by_fraction` over every unpinned id; None for each one left to
    :func:`split_by_field` (``by_field``: its metadata decides, when it is read).

    The same function decides a one-shot ingest, a plan of parts and an append, so the three agree.
    """
    pinned = {e for e in order if any(fnmatch.fnmatchcase(e, p) for p in train_only)}
    out: dict[str, str | None] = ({e: None for e in order} if by_field else
                                  dict(split_by_fraction([e for e in order if e not in pinned], fraction, seed)))
    out.update({e: TRAIN for e in pinned})
    return {e: out[e] for e in order}
