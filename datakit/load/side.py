"""Side data: per-sample vectors (e.g. the embedding cache) joined into loader batches by sample key.

A store answers ``get(keys)``. A store may also offer ``bind(keys)``: given the sample key of every frame
row of a split (once, when the loader opens), it returns an object whose ``take(rows)`` gives the vectors
of frame rows directly — no key string built and no key looked up per batch, which is what keeps a
loader that reads only cached vectors fast. The loader uses ``bind`` when a store has it (:func:`bind_rows`).
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, Sequence

import numpy as np

from datakit.errors import MissingKeyError

__all__ = ["SideData", "RowSide", "ArraySideData", "bind_rows"]


class SideData(Protocol):
    """A store of per-sample vectors (e.g. the embedding cache) joined into batches by sample key."""

    def get(self, keys: Sequence[str]) -> np.ndarray:
        """Return ``(len(keys), D)`` vectors in key order; raise MissingKeyError naming an absent key."""
        ...


class RowSide(Protocol):
    """Side data bound to the frame rows of one split."""

    def take(self, rows: np.ndarray) -> np.ndarray:
        """``(len(rows), D)`` vectors of frame rows; MissingKeyError naming the first row's key the store lacks."""
        ...


class _ByKey:
    """The fallback binding of a store without ``bind``: key strings built per batch, ``get`` by key."""

    def __init__(self, store: Any, key: Callable[[int], str]) -> None:
        self.store, self.key = store, key

    def take(self, rows: np.ndarray) -> np.ndarray:
        return np.asarray(self.store.get([self.key(int(r)) for r in rows]))


def bind_rows(store: Any, keys_of_rows: Callable[[], list[str]], key: Callable[[int], str]) -> RowSide:
    """``store.bind(keys)`` when the store offers it, else a key-by-key binding.

    Args:
        store: a :class:`SideData`.
        keys_of_rows: builds the sample key of every frame row, in row order (called only for ``bind``).
        key: the key of one row.
    """
    bind = getattr(store, "bind", None)
    return bind(keys_of_rows()) if callable(bind) else _ByKey(store, key)


class _BoundArray:
    def __init__(self, side: "ArraySideData", keys: Sequence[str]) -> None:
        self.side, self.keys = side, keys
        self.index = np.fromiter((side._row.get(k, -1) for k in keys), np.int64, count=len(keys))   # (N,) rows

    def take(self, rows: np.ndarray) -> np.ndarray:
        idx = self.index[rows]
        if len(idx) and idx.min() < 0:
            missing = self.keys[int(rows[int(np.argmin(idx))])]
            raise MissingKeyError(f"{self.side.name}: no vector for sample key {missing!r} "
                                  f"({len(self.side._row)} keys stored)")
        return self.side.vectors[idx]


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

    def bind(self, keys: Sequence[str]) -> RowSide:
        """Bound to the frame rows whose keys are ``keys`` (see the module docstring)."""
        return _BoundArray(self, keys)
