"""``datakit publish DS s3://bucket/prefix``: a finished dataset onto object storage, immutable once there.

Order of the writes (``docs/scale-out.md`` § Publishing): a claim (``.datakit-publish.json``, created only if
absent, naming the dataset's ``index.json`` sha256), every shard and sidecar, the small files, and
``index.json`` **last, with a create-only write** (``If-None-Match: *``), so "``index.json`` marks a complete
dataset" holds remotely: a publisher killed before it leaves no index ("no dataset"), two publishers at once
are decided by the claim (the second is refused, naming the first), and a published dataset is never
written over. A rerun of the same dataset continues a killed publish (its claim names the same index).
Each upload is checked by a fresh look at its size (never a cached listing).

Credentials and endpoint are the ones S3 users set: ``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY`` (botocore reads them), or fsspec ``storage_options`` from the Python API.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from datakit.errors import ConfigError, OutputNotWritableError
from datakit.store.index import DatasetPaths, load_index

__all__ = ["PublishSummary", "CLAIM_FILE", "remote_fs", "publish", "is_remote", "create_only", "http_status"]

CLAIM_FILE = ".datakit-publish.json"


def is_remote(url: str) -> bool:
    """A URL of an fsspec filesystem other than the local one (``s3://…``)."""
    return "://" in str(url) and not str(url).startswith("file://")


def remote_fs(url: str, storage_options: Mapping[str, Any] | None = None) -> tuple[Any, str]:
    """The fsspec filesystem of ``url`` and the path in it, with no listing cache (every look is fresh).

    Raises:
        ConfigError: the URL's protocol has no fsspec filesystem installed (``pip install 'datakit[scale]'``).
    """
    import fsspec

    options = {"use_listings_cache": False, **dict(storage_options or {})}
    try:
        fs, path = fsspec.core.url_to_fs(url, **options)
    except (ImportError, ValueError) as e:
        raise ConfigError(f"{url}: cannot open ({e}); for s3:// install the scale extra: "
                          f"pip install 'datakit[scale]'") from e
    return fs, path.rstrip("/")


@dataclass
class PublishSummary:
    """What ``datakit publish`` uploaded."""

    url: str
    files: int
    bytes: int
    seconds: float
    resumed: int = 0            # files a killed publish of the same dataset had uploaded already

    @property
    def mib_per_s(self) -> float:
        return self.bytes / 2**20 / max(self.seconds, 1e-9)

    def line(self) -> str:
        """The one-line summary the CLI prints."""
        kept = f" ({self.resumed} already there)" if self.resumed else ""
        return (f"published {self.files} files{kept}, {self.bytes / 2**20:,.1f} MiB in {self.seconds:,.1f} s "
                f"({self.mib_per_s:,.1f} MiB/s) → {self.url} (index.json last)")


def _files(paths: DatasetPaths, index: Mapping[str, Any]) -> list[str]:
    """The dataset's files in upload order: shards and sidecars, then the small files (index.json apart)."""
    rels = [rel for s in index["shards"] for rel in (s["path"], s["offsets"])]
    rels += [p.name for p in (paths.frames, paths.stats, paths.quarantine, paths.episodes, paths.config)
             if p.is_file()]
    return rels


def _size(fs: Any, key: str) -> int | None:
    """The object's size by a fresh look (None when there is none)."""
    fs.invalidate_cache(key)
    try:
        return int(fs.info(key)["size"])
    except FileNotFoundError:
        return None


def http_status(error: BaseException) -> int | None:
    """The HTTP status of a failed S3 request, from the botocore error s3fs chains to what it raises."""
    seen: BaseException | None = error
    while seen is not None:
        response = getattr(seen, "response", None)
        if isinstance(response, dict):
            return response.get("ResponseMetadata", {}).get("HTTPStatusCode")
        seen = seen.__cause__ or seen.__context__
    return None


def create_only(fs: Any, key: str, data: bytes) -> bool:
    """Write ``key`` only if no object is there (``If-None-Match: *``); returns whether this call created it.

    s3fs raises FileExistsError for the 412 when the store names the failed condition, an OSError
    otherwise (SeaweedFS): both are the same answer.
    """
    try:
        fs.pipe_file(key, data, mode="create")
        return True
    except FileExistsError:
        return False
    except OSError as e:
        if http_status(e) == 412:
            return False
        raise


def _create_file(fs: Any, local: str, key: str, size: int) -> bool:
    """Upload a file create-only; False when another object of another size is there (one of the same size
    was written by a publish of this same dataset: its claim says so)."""
    try:
        fs.put_file(local, key, mode="create")
        return True
    except FileExistsError:
        pass
    except OSError as e:
        if http_status(e) != 412:
            raise
    return _size(fs, key) == size


def _claim(fs: Any, base: str, url: str, index_sha: str) -> bool:
    """Claim the prefix for this dataset (create-only); returns whether a killed publish of it is continued.

    Raises:
        OutputNotWritableError: another publisher (another dataset) claimed it.
    """
    key = f"{base}/{CLAIM_FILE}"
    doc = {"index_sha256": index_sha, "host": socket.gethostname(), "pid": os.getpid(), "started": time.time()}
    if create_only(fs, key, json.dumps(doc).encode()):
        return False
    fs.invalidate_cache(key)
    try:
        there = json.loads(fs.cat_file(key))
    except (OSError, ValueError):
        there = {}
    if there.get("index_sha256") == index_sha:
        return True
    raise OutputNotWritableError(f"{url}: another publisher claimed this prefix ({there.get('host', '?')} pid "
                                 f"{there.get('pid', '?')}, dataset {str(there.get('index_sha256', '?'))[:12]}…); "
                                 f"exactly one dataset is published per prefix: publish elsewhere")


def publish(dataset: Path, url: str, storage_options: Mapping[str, Any] | None = None,
            progress: Callable[[int, int], None] | None = None) -> PublishSummary:
    """Upload a finished dataset to ``url``, ``index.json`` last and create-only.

    Args:
        dataset: the local dataset (``index.json`` present: complete).
        url: where to publish, e.g. ``s3://bucket/prefix``.
        storage_options: fsspec options (``{"endpoint_url": …, "key": …, "secret": …}``); default: the
            AWS environment.
        progress: called as ``progress(files done, files in all)``.

    Raises:
        InputNotFoundError: ``dataset`` is not a finished dataset.
        OutputNotWritableError: ``url`` already holds a published dataset (immutable), another publisher
            claimed it, or an upload came back with another size.
    """
    t0 = time.perf_counter()
    dataset = Path(dataset)
    paths = DatasetPaths(dataset)
    index = load_index(dataset)
    index_bytes = paths.index.read_bytes()
    fs, base = remote_fs(url, storage_options)
    index_key = f"{base}/index.json"
    if _size(fs, index_key) is not None:
        raise OutputNotWritableError(f"{url}: already holds a published dataset (index.json); a published dataset "
                                     f"is immutable: publish to another prefix")
    resuming = _claim(fs, base, url, hashlib.sha256(index_bytes).hexdigest())
    rels = _files(paths, index)
    total = resumed = 0
    for n, rel in enumerate(rels, 1):
        local, key = dataset / rel, f"{base}/{rel}"
        size = local.stat().st_size
        if resuming and _size(fs, key) == size:
            resumed += 1                  # uploaded by the killed publish of this same dataset
        else:
            if not _create_file(fs, str(local), key, size):
                raise OutputNotWritableError(f"{url}/{rel}: another dataset's file is there (its size differs); "
                                             f"exactly one dataset is published per prefix: publish elsewhere")
            got = _size(fs, key)
            if got != size:
                raise OutputNotWritableError(f"{url}/{rel}: uploaded {size} bytes, the store holds {got}; "
                                             f"publish again (nothing is published until index.json is)")
            total += size
        if progress is not None:
            progress(n, len(rels) + 1)
    if not create_only(fs, index_key, index_bytes):     # If-None-Match: * — exactly one index, and last
        raise OutputNotWritableError(f"{url}: another publisher wrote index.json first; a published dataset is "
                                     f"immutable: publish to another prefix")
    total += len(index_bytes)
    if progress is not None:
        progress(len(rels) + 1, len(rels) + 1)
    return PublishSummary(url=url, files=len(rels) + 1, bytes=total, seconds=time.perf_counter() - t0,
                          resumed=resumed)
