"""Where a dataset's files are: a local directory, or a local mirror of an fsspec URL."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Mapping

from datakit.errors import ShardCorruptError
from datakit.store.index import INDEX_FILE
from datakit.store.shards import ShardFile

__all__ = ["DatasetSource", "FETCH_TRIES"]

FETCH_TRIES = 3        # fetches of a remote shard whose bytes do not match index.json, before it is an error


def _mismatch(path: Path, expected: tuple[int, str] | None, sha256: bool) -> str:
    """How a fetched file differs from its index entry ("" when it does not)."""
    if expected is None:
        return ""
    size = path.stat().st_size
    if size != expected[0]:
        return f"fetched {size} bytes, index.json says {expected[0]}"
    if sha256:
        with open(path, "rb") as f:
            if hashlib.file_digest(f, "sha256").hexdigest() != expected[1]:
                return "sha256 differs from index.json"
    return ""


def _is_local(url: str) -> bool:
    return "://" not in url or url.startswith("file://")


class DatasetSource:
    """Where a dataset's files are: a local directory, or a local mirror of a remote URL.

    A remote dataset's small files (index, frames, stats, offsets) are copied on their first use; each
    shard is fetched into the mirror on its first read (atomically), then read by offsets like a local one.
    Every remote file is fetched by its exact key after a fresh look (no cached listing: s3fs's goes stale),
    and every shard fetched is checked against ``index.json``: its size always (a response cut mid-body is
    refused and fetched again, :data:`FETCH_TRIES` times in all), its sha256 with ``verify_sha256``.
    """

    def __init__(self, url: str, cache_dir: str, verify_sha256: bool = False,
                 storage_options: Mapping[str, Any] | None = None) -> None:
        self.url = url.rstrip("/")
        self.verify_sha256 = verify_sha256
        self.storage_options = dict(storage_options or {})
        self._expected: dict[str, tuple[int, str]] | None = None
        if _is_local(url):
            self.root = Path(url.removeprefix("file://"))
            self.remote = False
            return
        base = Path(cache_dir or Path.home() / ".cache" / "datakit" / "remote")
        self.root = base / hashlib.sha256(self.url.encode()).hexdigest()[:16]
        self.remote = True

    def _fs(self) -> Any:
        from datakit.store.publish import remote_fs

        return remote_fs(self.url, self.storage_options)

    def expected(self, rel: str) -> tuple[int, str] | None:
        """A shard's size and sha256 by the mirrored ``index.json`` (None for the dataset's other files)."""
        if self._expected is None:
            if rel == INDEX_FILE or not (self.root / INDEX_FILE).exists():
                return None
            from datakit.store.index import load_index

            self._expected = {s["path"]: (s["bytes"], s["sha256"]) for s in load_index(self.root)["shards"]}
        return self._expected.get(rel)

    def fetch(self, rel: str) -> Path:
        """Local path of a dataset file, copying it from the remote URL first if needed.

        Raises:
            ShardCorruptError: it cannot be fetched, or every try came back with another size (or sha256) than
                ``index.json`` says.
        """
        local = self.root / rel
        if self.remote and not local.exists():
            fs, base = self._fs()
            key = f"{base}/{rel}"
            local.parent.mkdir(parents=True, exist_ok=True)
            tmp = local.with_name(f"{local.name}.{os.getpid()}.partial")
            expected = self.expected(rel)
            problem = ""
            for _ in range(FETCH_TRIES):
                try:
                    fs.invalidate_cache(key)
                    fs.get_file(key, str(tmp))
                except (OSError, ValueError) as e:
                    tmp.unlink(missing_ok=True)
                    raise ShardCorruptError(f"{self.url}/{rel}: cannot fetch ({e})") from e
                problem = _mismatch(tmp, expected, self.verify_sha256)
                if not problem:
                    break
                tmp.unlink(missing_ok=True)
            else:
                raise ShardCorruptError(f"{self.url}/{rel}: {problem} in each of {FETCH_TRIES} fetches; the store "
                                        f"or the connection is damaging it")
            os.replace(tmp, local)
        return local

    def where(self, rel: str) -> str:
        """The URL (or path) of a dataset file, for messages."""
        return f"{self.url}/{rel}"

    def open_shard(self, rel: str) -> ShardFile:
        """Open a shard for reads by offsets (fetched first when remote); errors name its URL."""
        return ShardFile(self.fetch(rel), name=self.where(rel))
