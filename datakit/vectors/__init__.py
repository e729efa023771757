"""The embedding cache: its content key, the memory-mapped store, the writer, the one lookup, the recompute check."""

from datakit.vectors.compare import check_vectors, compare_vectors, tolerance
from datakit.vectors.key import cache_key, describe_changes, make_components
from datakit.vectors.lookup import find_caches, open_cache
from datakit.vectors.store import VectorField, VectorStore, read_manifest
from datakit.vectors.writer import CachePlan, VectorWriter, assign_shards

__all__ = ["cache_key", "describe_changes", "make_components", "VectorStore", "VectorField", "read_manifest",
           "find_caches", "open_cache", "VectorWriter", "CachePlan", "assign_shards", "compare_vectors",
           "check_vectors", "tolerance"]
