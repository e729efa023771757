"""The embedding-cache stage (``datakit cache-embeddings``) and the one computation of a cache's expected key.

``docs/embedding-cache.md``: :func:`run` writes a frozen network's vectors per input shard;
:func:`expected_components` (used by the writer and by every reader) keys them; :func:`open_frozen_cache`
finds, checks and opens the cache a reader needs.
"""

from pipelines.cache.components import (
    FIELDS,
    MODELS,
    FrozenNetwork,
    cache_info,
    expected_components,
    frozen_from_ensemble,
    load_frozen,
    open_frozen_cache,
    policy_window,
    window_component,
)
from pipelines.cache.config import CacheConfig
from pipelines.cache.run import CacheSummary, compute_shards, embed_batch, loader_config, run, verify_cache

__all__ = ["MODELS", "FIELDS", "FrozenNetwork", "load_frozen", "frozen_from_ensemble", "policy_window",
           "window_component",
           "expected_components", "open_frozen_cache", "cache_info", "CacheConfig", "CacheSummary", "run",
           "embed_batch", "loader_config", "compute_shards", "verify_cache"]
