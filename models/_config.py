"""Helpers every config dataclass of models/ shares: building from a config.json dict and checking options.

Private to the package (the module name starts with ``_``); the names are plain because the module is
the boundary. Nothing here imports torch, so the numpy-only PID config can use it too.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

__all__ = ["dataclass_from_dict", "check_positive_int", "check_non_negative", "sub_config"]

_C = TypeVar("_C")


def dataclass_from_dict(cls: type[_C], d: dict[str, Any]) -> _C:
    """Build dataclass ``cls`` from a dict (e.g. read from config.json).

    Raises:
        ValueError: ``d`` has keys that are not fields of ``cls`` (named, with the known ones), instead of
            the bare TypeError the constructor would raise.
    """
    known = set(cls.__dataclass_fields__)  # type: ignore[attr-defined]
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown option(s) {unknown}; known: {sorted(known)}")
    return cls(**d)


def check_positive_int(owner: str, name: str, value: object) -> None:
    """Raise ValueError ``owner.name must be a positive int, got …`` unless ``value`` is an int ≥ 1 (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{owner}.{name} must be a positive int, got {value!r}")


def check_non_negative(owner: str, name: str, value: object) -> None:
    """Raise ValueError ``owner.name must be a finite number ≥ 0, got …`` unless ``value`` is one (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{owner}.{name} must be a finite number ≥ 0, got {value!r}")


def sub_config(owner: str, name: str, value: object, cls: type[_C]) -> _C:
    """A nested config: ``value`` itself if it is a ``cls``, built with ``cls.from_dict`` if it is a dict.

    Raises:
        ValueError: ``value`` is neither (names ``owner.name`` and the type found).
    """
    if isinstance(value, dict):  # from config.json
        return cls.from_dict(value)  # type: ignore[attr-defined]
    if not isinstance(value, cls):
        raise ValueError(f"{owner}.{name}: expected {cls.__name__} or a dict of its fields, got {type(value).__name__}")
    return value
