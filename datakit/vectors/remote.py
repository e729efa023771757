"""Embedding caches on object storage: published shard by shard, the manifest replaced by compare-and-swap.

``publish_cache(CACHE_DIR, "s3://bucket/prefix/mpn-…")`` copies a finished local cache
(``docs/scale-out.md`` § Caches on S3): first its marker (``cache.json``), then per shard its field files and
**the shard's keys record last** (the record marks the shard complete, as it does locally), then the
manifest, written with ``If-Match`` on the etag read when the publish planned (``If-None-Match: *`` when
there was none). A writer that loses the swap (another one replaced the manifest meanwhile) re-plans: it
reads the manifest that won, re-uploads what that one changed and tries again; a reader never sees a
manifest listing files that are not there. :func:`mirror_cache` brings a remote cache into a local mirror
(by exact keys, each file's size checked against the manifest), where
:class:`~datakit.vectors.store.VectorStore` opens it as any local cache (and re-hashes every file).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Mapping

from datakit.errors import CacheCorruptError, OutputNotWritableError
from datakit.store.publish import http_status, remote_fs
from datakit.vectors.store import MANIFEST_FILE, MARKER_FILE, read_manifest

__all__ = ["publish_cache", "mirror_cache", "SWAP_TRIES"]

SWAP_TRIES = 5          # plans of a publish whose manifest swap keeps losing to other writers


def _remote_manifest(fs: Any, key: str) -> tuple[str | None, dict[str, Any] | None]:
    """The remote manifest's etag and content, by a fresh look (None, None when there is none)."""
    fs.invalidate_cache(key)
    try:
        info = fs.info(key)
    except FileNotFoundError:
        return None, None
    try:
        doc = json.loads(fs.cat_file(key))
    except (OSError, ValueError):
        doc = None
    return info.get("ETag"), doc


def _uploads(manifest: Mapping[str, Any], remote: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """The files of ``manifest`` the remote one does not list with the same sha256: field files, then keys records."""
    there = {f["file"]: f["sha256"] for f in (remote or {}).get("files", [])}
    todo = [f for f in manifest["files"] if there.get(f["file"]) != f["sha256"]]
    return [f for f in todo if f["field"] is not None] + [f for f in todo if f["field"] is None]


def publish_cache(cache_dir: Path, url: str, storage_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Publish a finished local cache to ``url``; returns ``{"uploaded", "plans", "manifest"}``.

    Raises:
        InputNotFoundError / CacheCorruptError: the local cache has no (valid) manifest.
        OutputNotWritableError: an upload came back with another size, or the swap lost :data:`SWAP_TRIES` times.
    """
    cache_dir = Path(cache_dir)
    manifest = read_manifest(cache_dir)
    data = (cache_dir / MANIFEST_FILE).read_bytes()
    fs, base = remote_fs(url, storage_options)
    key = f"{base}/{MANIFEST_FILE}"
    uploaded = 0
    fs.put_file(str(cache_dir / MARKER_FILE), f"{base}/{MARKER_FILE}")
    for plan in range(1, SWAP_TRIES + 1):
        etag, remote = _remote_manifest(fs, key)                       # read at plan time
        if remote is not None and remote.get("key") == manifest["key"]:
            return {"uploaded": uploaded, "plans": plan, "manifest": "already there"}
        for f in _uploads(manifest, remote):                           # each shard's keys record after its fields
            local, target = cache_dir / f["file"], f"{base}/{f['file']}"
            fs.put_file(str(local), target)
            fs.invalidate_cache(target)
            if int(fs.info(target)["size"]) != f["bytes"]:
                raise OutputNotWritableError(f"{url}/{f['file']}: uploaded {f['bytes']} bytes, the store holds "
                                             f"{fs.info(target)['size']}; publish again")
            uploaded += 1
        match = {"IfMatch": etag} if etag is not None else {"IfNoneMatch": "*"}
        try:
            fs.pipe_file(key, data, **match)                           # compare-and-swap on the etag read above
            return {"uploaded": uploaded, "plans": plan, "manifest": "replaced" if etag else "created"}
        except (FileExistsError, OSError) as e:
            if not isinstance(e, FileExistsError) and http_status(e) != 412:
                raise
            continue                                                   # another writer won: plan again
    raise OutputNotWritableError(f"{url}: the manifest swap lost to other writers {SWAP_TRIES} times; publish again")


def mirror_cache(url: str, mirror_root: Path, storage_options: Mapping[str, Any] | None = None) -> Path:
    """A local copy of the remote cache at ``url`` (fetched by exact keys, each file's size checked); its path.

    Raises:
        InputNotFoundError: no manifest there (nothing published, or a publish that did not finish).
        CacheCorruptError: a file came back with another size than the manifest lists.
    """
    fs, base = remote_fs(url, storage_options)
    local = Path(mirror_root) / hashlib.sha256(url.rstrip("/").encode()).hexdigest()[:16]
    local.mkdir(parents=True, exist_ok=True)
    for name in (MARKER_FILE, MANIFEST_FILE):
        _fetch(fs, f"{base}/{name}", local / name, None, url)
    manifest = read_manifest(local)
    for f in manifest["files"]:
        target = local / f["file"]
        if not (target.is_file() and target.stat().st_size == f["bytes"]):
            _fetch(fs, f"{base}/{f['file']}", target, f["bytes"], url)
    return local


def _fetch(fs: Any, key: str, target: Path, size: int | None, url: str) -> None:
    tmp = target.with_name(f"{target.name}.{os.getpid()}.partial")
    fs.invalidate_cache(key)
    try:
        fs.get_file(key, str(tmp))
    except FileNotFoundError as e:
        tmp.unlink(missing_ok=True)
        from datakit.errors import InputNotFoundError
        raise InputNotFoundError(f"{url}: no {Path(key).name} (no cache published there, or its publish did not "
                                 f"finish)") from e
    if size is not None and tmp.stat().st_size != size:
        got = tmp.stat().st_size
        tmp.unlink()
        raise CacheCorruptError(f"{url}/{Path(key).name}: fetched {got} bytes, the manifest lists {size}")
    os.replace(tmp, target)
