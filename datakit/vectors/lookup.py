"""Finding the cache a reader needs: the one search over a dataset's caches, and the message saying what went stale.

Every reader of a cache opens it through :func:`open_cache`. A reader knows what the cache must have been
made from — the *expected components* (``datakit.vectors.key``) — either outright (a policy's own frozen
network, a checkpoint given on the command line) or only per candidate (a cache records the checkpoint it
was made with; the reader re-hashes that checkpoint to learn what the cache should be). Both cases are
one search: the candidates are the given directory, else the default directory of the expected
components, else every finished cache of that name in the dataset, newest first; the first whose key
equals its expected key is opened. When none matches, the error compares the newest candidate with what
was expected and names each changed component (``checkpoint weights differ``, ``shard train-000003
changed since caching``), so a user learns *why* rather than only that nothing was found.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Callable, Mapping, Union

from datakit.errors import DatakitError, InputNotFoundError, StaleCacheError
from datakit.vectors.key import cache_key, describe_changes
from datakit.vectors.store import CACHE_DIR, MANIFEST_FILE, VectorStore, default_cache_dir, read_manifest

__all__ = ["Expected", "find_caches", "open_cache"]

#: What a reader expects: the components outright, or a function of a candidate's manifest that returns
#: them (it may raise a :class:`~datakit.errors.DatakitError` to pass over a candidate it cannot judge).
Expected = Union[Mapping[str, Any], Callable[[Mapping[str, Any]], Mapping[str, Any]]]

_RECOMPUTE = "recompute it (datakit cache-embeddings)"


def find_caches(dataset: Path, name: str) -> list[Path]:
    """The finished ``name`` caches of a dataset (``DATASET/cache/<name>-<16 hex>/`` with a manifest), oldest first."""
    own = re.compile(re.escape(name) + r"-[0-9a-f]{16}")
    base = Path(dataset) / CACHE_DIR
    found = [p for p in base.iterdir() if own.fullmatch(p.name) and (p / MANIFEST_FILE).is_file()] \
        if base.is_dir() else []
    return sorted(found, key=lambda p: ((p / MANIFEST_FILE).stat().st_mtime_ns, p.name))


def _candidates(dataset: Path, name: str, expected: Expected, cache_dir: Path | None) -> list[Path]:
    if cache_dir is not None:
        return [Path(cache_dir)]
    if not callable(expected):
        where = default_cache_dir(dataset, name, expected)
        if where.is_dir():
            return [where]
    return list(reversed(find_caches(dataset, name)))          # newest first: the first that matches is taken


def open_cache(dataset: Path, name: str, expected: Expected, cache_dir: Path | None = None,
               max_open: int = 256) -> VectorStore:
    """Open the ``name`` cache of a dataset that matches ``expected``; refuse a stale one saying what changed.

    Args:
        dataset: the dataset whose ``cache/`` folder is searched.
        name: the cache's name (``mpn``, ``dpn``, ``brn``).
        expected: the components the cache must have been made from, or a function of a candidate's
            manifest giving them (see :data:`Expected`).
        cache_dir: open this directory only (a cache outside the dataset).
        max_open: memory maps kept open at once.

    Raises:
        InputNotFoundError: no ``name`` cache at all (the message says how to make one).
        StaleCacheError: caches exist, none matches; the message names each component that changed
            against the newest candidate.
        CacheCorruptError: the matching cache's manifest or files are damaged.
    """
    dataset = Path(dataset)
    candidates = _candidates(dataset, name, expected, cache_dir)
    if not candidates:
        raise InputNotFoundError(f"{dataset / CACHE_DIR}: no {name} cache; create it with datakit cache-embeddings "
                                 f"{dataset} --model {name} --checkpoint RUN")
    newest: tuple[Path, Mapping[str, Any], Mapping[str, Any]] | None = None
    passed: DatakitError | None = None
    for d in candidates:
        m = read_manifest(d)
        if m.get("name") not in (None, name):
            raise StaleCacheError(f"{d}: a {m.get('name')} cache, expected a {name} cache")
        try:
            want = expected(m) if callable(expected) else expected
        except DatakitError as e:               # e.g. the checkpoint the cache records is gone: try the next
            passed = passed or e
            continue
        if cache_key(want) == m["key"]:
            return VectorStore(d, want, max_open=max_open)
        newest = newest or (d, m, want)
    if newest is None:
        assert passed is not None
        raise type(passed)(f"{dataset / CACHE_DIR}: no usable {name} cache: {passed}; give the {name} run "
                           f"(--{name} RUN) or {_RECOMPUTE}")
    d, m, want = newest
    changes = describe_changes(m["components"], want) or ["cache key differs"]
    scope = "" if cache_dir is not None else f" (no {name} cache under {dataset / CACHE_DIR} matches)"
    raise StaleCacheError(f"{d}: stale cache{scope}: {'; '.join(changes)}; {_RECOMPUTE}")
