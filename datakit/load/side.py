"""Side data: per-sample vectors (e.g. the embedding cache) joined into loader batches by sample key."""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np

from datakit.errors import MissingKeyError

__all__ = ["SideData", "ArraySideData"]


class SideData(Protocol):
    """A store of per-sample vectors (e.g. the embedding cache) joined into batches by sample key."""

    def get(self, keys: Sequence[str]) -> np.ndarray:
        """Return ``(len(keys), D)`` vectors in key order; raise MissingKeyError naming an absent key."""
        ...


class ArraySideData:
    """An in-memory :class:`SideData`: ``vectors[i]`` belongs to ``keys[i]``."""

    def __init__(self, keys: Sequence[str], vectors: np.ndarray, name: str = "side data") -> None:
        vectors = np.asarray(vectors)
        if vectors.ndim != 2 or len(vectors) != len(keys):
            raise ValueError(f"{name}: expected ({len(keys)}, D) vectors for {len(keys)} keys, got {vectors.shape}")
        self.name = name
        self.vectors = vectors
        self._row = {k: i for i, k in enumerate(keys)}

    def get(self, keys: Sequence[str]) -> np.ndarray:
        try:
            return self.vectors[[self._row[k] for k in keys]]
        except KeyError as e:
            raise MissingKeyError(f"{self.name}: no vector for sample key {e.args[0]!r} "
                                  f"({len(self._row)} keys stored)") from None
