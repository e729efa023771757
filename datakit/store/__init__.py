"""The processed dataset on disk: paths, index, shards, frames table, quarantine, stats, source, verify, show, zarr."""

from datakit.store.index import DatasetPaths, EpisodeEntry, load_index
from datakit.store.shards import ShardFile, read_shard, write_shard
from datakit.store.source import DatasetSource

__all__ = ["DatasetPaths", "EpisodeEntry", "load_index", "ShardFile", "read_shard", "write_shard", "DatasetSource"]
