"""Where a dataset's files are: a local directory, or a local mirror of an fsspec URL."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from datakit.errors import ShardCorruptError
from datakit.store.shards import ShardFile

__all__ = ["DatasetSource"]


def _is_local(url: str) -> bool:
    return "://" not in url or url.startswith("file://")


class DatasetSource:
    """Where a dataset's files are: a local directory, or a local mirror of a remote URL.

    A remote dataset's small files (index, frames, stats, offsets) are copied at init; each shard
    is fetched into the mirror on its first read (atomically), then read by offsets like a local one.
    """

    def __init__(self, url: str, cache_dir: str) -> None:
        self.url = url.rstrip("/")
        if _is_local(url):
            self.root = Path(url.removeprefix("file://"))
            self.remote = False
            return
        base = Path(cache_dir or Path.home() / ".cache" / "datakit" / "remote")
        self.root = base / hashlib.sha256(self.url.encode()).hexdigest()[:16]
        self.remote = True

    def _fs(self) -> Any:
        import fsspec

        return fsspec.core.url_to_fs(self.url)

    def fetch(self, rel: str) -> Path:
        """Local path of a dataset file, copying it from the remote URL first if needed."""
        local = self.root / rel
        if self.remote and not local.exists():
            fs, base = self._fs()
            local.parent.mkdir(parents=True, exist_ok=True)
            tmp = local.with_name(f"{local.name}.{os.getpid()}.partial")
            try:
                fs.get_file(f"{base.rstrip('/')}/{rel}", str(tmp))
            except (OSError, ValueError) as e:
                tmp.unlink(missing_ok=True)
                raise ShardCorruptError(f"{self.url}/{rel}: cannot fetch ({e})") from e
            os.replace(tmp, local)
        return local

    def where(self, rel: str) -> str:
        """The URL (or path) of a dataset file, for messages."""
        return f"{self.url}/{rel}"

    def open_shard(self, rel: str) -> ShardFile:
        """Open a shard for reads by offsets (fetched first when remote); errors name its URL."""
        return ShardFile(self.fetch(rel), name=self.where(rel))
