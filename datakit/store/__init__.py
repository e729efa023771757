"""The processed dataset on disk: paths and index, shards, frames table, quarantine, stats, source, verify, show, zarr, embedding cache."""

from datakit.store.index import DatasetPaths, EpisodeEntry, load_index
from datakit.store.shards import ShardFile, read_shard, write_shard
from datakit.store.source import DatasetSource
from datakit.store.cachekey import cache_key, describe_changes, make_components
from datakit.store.vectors import VectorField, VectorStore, open_cache
from datakit.store.vectorwriter import CachePlan, VectorWriter, assign_shards

__all__ = ["DatasetPaths", "EpisodeEntry", "load_index", "ShardFile", "read_shard", "write_shard", "DatasetSource",
           "cache_key", "describe_changes", "make_components", "VectorStore", "VectorField", "open_cache",
           "VectorWriter", "CachePlan", "assign_shards"]
