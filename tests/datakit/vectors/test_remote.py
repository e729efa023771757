"""Embedding caches on S3 against the session's real SeaweedFS server: published shard by shard with each keys
record last, the manifest swapped on its etag (a losing writer re-plans), read back through a local mirror."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from datakit.errors import InputNotFoundError
from datakit.store.publish import remote_fs
from datakit.vectors.remote import mirror_cache, publish_cache
from datakit.vectors.store import MANIFEST_FILE, VectorStore
from tests.datakit.vectors.test_store import FIELDS, _cache, _components, _vectors, _write_dataset

pytestmark = pytest.mark.xdist_group("s3")


def test_a_published_cache_reads_back_through_a_mirror(s3_server: Any, tmp_path: Path) -> None:
    ds = _write_dataset(tmp_path / "ds", {"ep0": 6, "ep1": 5})
    writer = _cache(ds)
    url = f"s3://{s3_server.bucket('cache-one')}/caches/mpn"
    result = publish_cache(writer.cache_dir, url, s3_server.options)
    assert result["manifest"] == "created" and result["uploaded"] == len(list(writer.cache_dir.glob("train-*")))
    fs, base = remote_fs(url, s3_server.options)
    assert fs.cat_file(f"{base}/{MANIFEST_FILE}") == (writer.cache_dir / MANIFEST_FILE).read_bytes()
    local = mirror_cache(url, tmp_path / "mirror", s3_server.options)
    store = VectorStore(local, _components(ds))                   # the same checks as any local cache
    keys = store.sample_keys(len(store))
    assert np.array_equal(store.get(keys, "latent_t").astype(np.float32),
                          _vectors(keys, "latent_t").astype(np.float16).astype(np.float32))
    assert publish_cache(writer.cache_dir, url, s3_server.options)["manifest"] == "already there"
    with pytest.raises(InputNotFoundError, match=r"s3://cache-none/x: no cache.json \(no cache published there"):
        mirror_cache(f"s3://{s3_server.bucket('cache-none')}/x", tmp_path / "m2", s3_server.options)


def test_a_writer_that_loses_the_manifest_swap_replans(s3_server: Any, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import datakit.vectors.remote as remote

    ds = _write_dataset(tmp_path / "ds", {"ep0": 6, "ep1": 5})
    old = _cache(ds)                                               # a first version of the cache, published
    url = f"s3://{s3_server.bucket('cache-swap')}/caches/mpn"
    publish_cache(old.cache_dir, url, s3_server.options)
    grown = _write_dataset(tmp_path / "ds2", {"ep0": 6, "ep1": 5, "ep2": 4})   # the dataset grew: a new key
    new = _cache(grown)
    rival = _write_dataset(tmp_path / "ds3", {"ep0": 6, "ep1": 5, "ep3": 7})
    other = _cache(rival)
    real, raced = remote._remote_manifest, {"done": False}

    def racing(fs: Any, key: str) -> Any:                           # between our plan and our swap, a rival swaps
        seen = real(fs, key)
        if not raced["done"]:
            raced["done"] = True
            publish_cache(other.cache_dir, url, s3_server.options)
        return seen
    monkeypatch.setattr(remote, "_remote_manifest", racing)
    result = publish_cache(new.cache_dir, url, s3_server.options)
    assert result["plans"] == 2 and result["manifest"] == "replaced"   # lost once, re-planned, swapped
    monkeypatch.undo()
    local = mirror_cache(url, tmp_path / "mirror", s3_server.options)
    store = VectorStore(local, _components(grown))                  # the winner's manifest, every file of it there
    assert len(store) == 15 and set(FIELDS) <= set(store.fields)
