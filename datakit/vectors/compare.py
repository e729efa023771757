"""Cached vectors against their recomputation: each storage dtype's tolerance and the check ``--verify N`` makes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from datakit.errors import CacheCorruptError, ConfigError

__all__ = ["TOLERANCE", "tolerance", "VectorComparison", "compare_vectors", "check_vectors"]

_RECOMPUTE = "; recompute it (datakit cache-embeddings)"


# (rtol, atol) per storage dtype for |cached − recomputed| ≤ atol + rtol·|recomputed|. fp16 rounds
# to 11 significant bits (relative error ≤ 2^-11 ≈ 4.9e-4 in its normal range, ≤ 3e-8 absolute
# below it); fp32 stores the value exactly. The rest of each bound is room for the recomputation
# itself (another batch size, thread count, or cuDNN algorithm moves fp32 results by ~1e-6
# relative); a recompute on another device with TF32 convolutions needs rtol ≈ 1e-3 given explicitly.
TOLERANCE: dict[str, tuple[float, float]] = {"fp16": (1e-3, 1e-4), "fp32": (1e-4, 1e-5)}


def tolerance(dtype: str) -> tuple[float, float]:
    """``(rtol, atol)`` within which a cached vector of storage ``dtype`` equals its recomputation."""
    if dtype not in TOLERANCE:
        raise ConfigError(f"tolerance: dtype must be one of {', '.join(TOLERANCE)}, got {dtype!r}")
    return TOLERANCE[dtype]


@dataclass(frozen=True)
class VectorComparison:
    """How cached vectors compare with recomputed ones, row by row."""

    rows: int                       # rows compared
    bad: tuple[int, ...]            # rows with an element beyond tolerance
    max_abs: float                  # largest |cached − recomputed|
    max_excess: float               # largest |Δ| / (atol + rtol·|recomputed|); ≤ 1 passes
    rtol: float
    atol: float

    @property
    def ok(self) -> bool:
        """True when every row is within tolerance."""
        return not self.bad


def compare_vectors(cached: Any, recomputed: Any, dtype: str, rtol: float | None = None,
                    atol: float | None = None) -> VectorComparison:
    """Compare ``(n, D)`` cached vectors with their recomputation within the tolerance of ``dtype``.

    Non-finite values never pass. ``rtol``/``atol`` override :data:`TOLERANCE`.
    """
    r0, a0 = tolerance(dtype)
    rtol, atol = (r0 if rtol is None else rtol), (a0 if atol is None else atol)
    c = np.asarray(cached, dtype=np.float64)
    r = np.asarray(recomputed, dtype=np.float64)
    if c.shape != r.shape:
        raise ConfigError(f"compare_vectors: cached {c.shape} and recomputed {r.shape} differ in shape")
    c2, r2 = c.reshape(len(c), -1), r.reshape(len(r), -1)            # (n, D)
    diff = np.abs(c2 - r2)
    excess = diff / (atol + rtol * np.abs(r2))
    excess[~(np.isfinite(c2) & np.isfinite(r2))] = np.inf
    worst = excess.max(axis=1) if excess.size else np.zeros(len(c2))
    finite = diff[np.isfinite(diff)]
    return VectorComparison(rows=len(c2), bad=tuple(int(i) for i in np.flatnonzero(worst > 1)),
                            max_abs=float(finite.max()) if finite.size else 0.0,
                            max_excess=float(worst.max()) if len(worst) else 0.0, rtol=rtol, atol=atol)


def check_vectors(cached: Any, recomputed: Any, dtype: str, keys: Sequence[str], where: str,
                  rtol: float | None = None, atol: float | None = None) -> VectorComparison:
    """:func:`compare_vectors`, raising when a row is beyond tolerance.

    Args:
        keys: the sample key of each row, for the message.
        where: what was compared, e.g. ``"DATASET/cache/mpn-3fa2…: latent_t"``.

    Raises:
        CacheCorruptError: naming how many rows differ and the first few keys.
    """
    cmp = compare_vectors(cached, recomputed, dtype, rtol, atol)
    if not cmp.ok:
        names = ", ".join(repr(keys[i]) for i in cmp.bad[:3]) + (" …" if len(cmp.bad) > 3 else "")
        raise CacheCorruptError(f"{where}: {len(cmp.bad)} of {cmp.rows} verified samples differ from their "
                                f"recomputation beyond the {dtype} tolerance (rtol {cmp.rtol:g}, atol {cmp.atol:g}; "
                                f"max |Δ| {cmp.max_abs:.3g}): {names}{_RECOMPUTE}")
    return cmp
