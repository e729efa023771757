"""The embedding cache's content key: its components, the one key function, and the message naming what changed.

A cache is keyed by content, never by path (``docs/embedding-cache.md``). The caller fills a plain
dict of *components*; the store knows nothing about networks::

    {"network": {"class": "MPN", "config": {...}},          # what computes the vectors
     "weights": "<sha256 of the checkpoint's tensors>",     # hash_arrays(state_dict)
     "preprocess": {"fingerprint": "…", "resize": [128, 128], ...},   # preprocess_component(...)
     "window": {"history": 4, "frame_skip": 1},
     "dtype": "fp16",                                       # a key of VECTOR_DTYPES
     "format_version": CACHE_FORMAT_VERSION,
     "shards": {"shards/train-000000.tar": "<sha256>", ...}}  # dataset_shards(index)

:func:`cache_key` is the sha256 of their canonical JSON (sorted keys, no whitespace, no NaN), the
one function the writer and the reader both call. :func:`base_key` is the key of every component
but the shards: it names a cache directory, so a rerun after more episodes were ingested finds
the same directory and recomputes only the shards it lacks. :func:`describe_changes` compares the
components a cache was made with against the expected ones and says, in component order, what
changed (``checkpoint weights differ``, ``preprocessing: resize [128, 128] → [64, 64]``,
``shard train-000003 changed since caching``).
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import PurePosixPath
from typing import Any, Iterable, Mapping

import numpy as np

from datakit.errors import ConfigError

__all__ = [
    "CACHE_FORMAT_VERSION",
    "VECTOR_DTYPES",
    "COMPONENTS",
    "canonical_json",
    "cache_key",
    "base_key",
    "check_components",
    "make_components",
    "dataset_shards",
    "preprocess_component",
    "hash_arrays",
    "describe_changes",
]

# Bumped whenever the files a cache holds change meaning or layout, so old caches stop matching.
CACHE_FORMAT_VERSION = 1
# Storage dtypes of the cached vectors, by their name in the key.
VECTOR_DTYPES: dict[str, np.dtype] = {"fp16": np.dtype("<f2"), "fp32": np.dtype("<f4")}
# Every component of a key, in the order a stale-cache message names them.
COMPONENTS: tuple[str, ...] = ("format_version", "network", "weights", "preprocess", "window", "dtype", "shards")
_LABEL = {"format_version": "cache format version", "network": "network", "preprocess": "preprocessing",
          "window": "window", "dtype": "dtype"}
_SHA256 = re.compile(r"[0-9a-f]{64}")
_ABSENT = "(absent)"
_LISTED = 3                     # shards named per kind of change before "… and N more"


def canonical_json(obj: Any) -> str:
    """The canonical JSON text of ``obj``: sorted keys, no whitespace, UTF-8 text, NaN/inf refused.

    Tuples and lists are the same JSON array; ``1`` and ``1.0`` stay different numbers (callers
    pass normalised values, as :meth:`datakit.load.Preprocess.to_dict` does).

    Raises:
        ConfigError: a value is NaN/infinite or not JSON (e.g. a numpy scalar or a Path).
    """
    try:
        return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"cache key components: {e}; use plain JSON values (str, int, float, bool, "
                          f"None, lists, dicts with str keys)") from e


def check_components(components: Mapping[str, Any]) -> None:
    """Check that ``components`` has every key component in a usable form.

    Raises:
        ConfigError: naming the missing or malformed component.
    """
    if not isinstance(components, Mapping):
        raise ConfigError(f"cache key components: expected a dict, got {type(components).__name__}")
    missing = [c for c in COMPONENTS if c not in components]
    if missing:
        raise ConfigError(f"cache key components: missing {', '.join(missing)} "
                          f"(a key needs all of {', '.join(COMPONENTS)})")
    if not isinstance(components["dtype"], str) or components["dtype"] not in VECTOR_DTYPES:
        raise ConfigError(f"cache key components: dtype must be one of {', '.join(VECTOR_DTYPES)}, "
                          f"got {components['dtype']!r}")
    shards = components["shards"]
    if not isinstance(shards, Mapping) or not all(
            isinstance(p, str) and isinstance(s, str) and _SHA256.fullmatch(s) for p, s in shards.items()):
        raise ConfigError("cache key components: shards must map each shard path to its sha256 "
                          "(64 lowercase hex digits), as index.json lists them")


def cache_key(components: Mapping[str, Any]) -> str:
    """The cache key: sha256 (hex) of the canonical JSON of every component.

    Args:
        components: the key components (module docstring); extra components are allowed and count.

    Returns:
        64 hex digits. Equal components give equal keys whatever the dict order.

    Raises:
        ConfigError: a component is missing or malformed, or a value is not JSON.
    """
    check_components(components)
    return hashlib.sha256(canonical_json(dict(components)).encode()).hexdigest()


def base_key(components: Mapping[str, Any]) -> str:
    """The key of every component but the shards (which count as empty): names a cache directory."""
    return cache_key({**components, "shards": {}})


def make_components(network: Mapping[str, Any], weights: str, preprocess: Mapping[str, Any],
                    window: Mapping[str, Any], dtype: str, shards: Mapping[str, str],
                    **extra: Any) -> dict[str, Any]:
    """Assemble key components, with this store's :data:`CACHE_FORMAT_VERSION`.

    Args:
        network: e.g. ``{"class": "MPN", "config": asdict(mpn_config)}``.
        weights: hash of the checkpoint's tensors (:func:`hash_arrays`).
        preprocess: :func:`preprocess_component` of the loader's preprocessing.
        window: e.g. ``{"history": 4, "frame_skip": 1}``.
        dtype: storage dtype, a key of :data:`VECTOR_DTYPES`.
        shards: :func:`dataset_shards` of the dataset's index.
        **extra: further components that must also match (e.g. ``fields``).

    Returns:
        The components dict (validated).
    """
    components = {"format_version": CACHE_FORMAT_VERSION, "network": dict(network), "weights": weights,
                  "preprocess": dict(preprocess), "window": dict(window), "dtype": dtype,
                  "shards": dict(shards), **extra}
    check_components(components)
    return components


def dataset_shards(index: Mapping[str, Any]) -> dict[str, str]:
    """The ``shards`` component of a dataset: every shard of ``index.json`` (all splits) → its sha256."""
    return {s["path"]: s["sha256"] for s in index["shards"]}


def preprocess_component(fingerprint: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """The ``preprocess`` component: the fingerprint plus the options, so a message can name a field.

    Args:
        fingerprint: ``Preprocess.fingerprint()``.
        options: ``Preprocess.to_dict()``.
    """
    return {"fingerprint": fingerprint, **{k: v for k, v in options.items() if k != "fingerprint"}}


def hash_arrays(arrays: Mapping[str, Any]) -> str:
    """sha256 (hex) of named arrays (a checkpoint's tensors as numpy): names, dtypes, shapes and bytes, by name.

    The result depends on the values only, not on the file they were saved in (pickle framing,
    zip metadata), so re-saving a checkpoint keeps its hash.
    """
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.asarray(arrays[name])                 # torch: t.detach().cpu().numpy() (bf16: view as int16)
        h.update(canonical_json([name, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())                        # C order whatever the strides
    return h.hexdigest()


# ---- what changed --------------------------------------------------------------------------------

def _show(value: Any) -> str:
    if value is _MISSING:
        return _ABSENT
    return value if isinstance(value, str) else canonical_json(value).replace(",", ", ")


_MISSING = object()


def _leaf_changes(old: Any, new: Any, path: str = "") -> list[str]:
    """``"a.b old → new"`` for each differing leaf of two JSON values (dicts compared key by key)."""
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: list[str] = []
        for k in sorted(set(old) | set(new), key=str):
            out += _leaf_changes(old.get(k, _MISSING), new.get(k, _MISSING), f"{path}.{k}" if path else str(k))
        return out
    if old is not _MISSING and new is not _MISSING and canonical_json(old) == canonical_json(new):
        return []
    return [f"{path + ' ' if path else ''}{_show(old)} → {_show(new)}"]


def _shard_name(path: str) -> str:
    return PurePosixPath(path).name.removesuffix(".tar")


def _named(kind: str, names: Iterable[str]) -> list[str]:
    names = sorted(names)
    out = [f"shard {_shard_name(p)} {kind}" for p in names[:_LISTED]]
    if len(names) > _LISTED:
        out.append(f"… and {len(names) - _LISTED} more shard(s) {kind}")
    return out


def _shard_changes(old: Mapping[str, str], new: Mapping[str, str]) -> list[str]:
    if old and new and not set(old.values()) & set(new.values()):
        return [f"the cache was made from another dataset (none of its {len(old)} shard(s) is among "
                f"this dataset's {len(new)})"]
    return (_named("changed since caching", [p for p in old if p in new and old[p] != new[p]])
            + _named("added since caching", [p for p in new if p not in old])
            + _named("removed since caching", [p for p in old if p not in new]))


def describe_changes(stored: Mapping[str, Any], expected: Mapping[str, Any]) -> list[str]:
    """What differs between the components a cache was made with and the expected ones.

    Args:
        stored: the components recorded in the cache's manifest.
        expected: the components recomputed for this read (or this write).

    Returns:
        One phrase per difference, components in :data:`COMPONENTS` order (then any extra ones by
        name), e.g. ``["checkpoint weights differ", "preprocessing: resize [128, 128] → [64, 64]",
        "shard train-000003 changed since caching"]``; empty when they are equal.
    """
    extra = sorted((set(stored) | set(expected)) - set(COMPONENTS))
    out: list[str] = []
    for c in (*COMPONENTS, *extra):
        old, new = stored.get(c, _MISSING), expected.get(c, _MISSING)
        if (old is _MISSING and new is _MISSING) or (
                old is not _MISSING and new is not _MISSING and canonical_json(old) == canonical_json(new)):
            continue
        if c == "weights":
            out.append("checkpoint weights differ")
        elif c == "shards" and isinstance(old, Mapping) and isinstance(new, Mapping):
            out += _shard_changes(old, new)
        elif c == "preprocess" and isinstance(old, Mapping) and isinstance(new, Mapping):
            fields = _leaf_changes({k: v for k, v in old.items() if k != "fingerprint"},
                                   {k: v for k, v in new.items() if k != "fingerprint"})
            out.append("preprocessing: " + ("; ".join(fields) if fields else
                                            f"fingerprint {_show(old.get('fingerprint', _MISSING))} → "
                                            f"{_show(new.get('fingerprint', _MISSING))} with the same options "
                                            f"(the preprocessing code changed)"))
        else:
            label = _LABEL.get(c, f"component {c}")
            sep = ": " if isinstance(old, Mapping) and isinstance(new, Mapping) else " "
            out.append(label + sep + "; ".join(_leaf_changes(old, new)))
    return out
