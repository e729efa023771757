"""Hostile input against embedding caches (issue 20): paths in the manifest, deletions of user files, wrong vectors
used silently, one writer per cache, a full disk, damaged manifests and records."""

from __future__ import annotations

import errno
import json
import multiprocessing as mp
import os
import shutil
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from typer.testing import CliRunner

from datakit.errors import CacheCorruptError, ConfigError, DatakitError, OutputNotWritableError, RunLockedError
from datakit.outputs import output_lock
from datakit.vectors.store import MANIFEST_FILE, VectorStore
from datakit.vectors.writer import VectorWriter
from pipelines.cache import CacheConfig, run as run_cache
from pipelines.cli import app
from tests.datakit.hostile import json_values
from tests.datakit.vectors.test_store import FIELDS, _cache, _components, _write_dataset
from tests.pipelines.conftest import PolicySources

USER = b"the user's own bytes\n"


@pytest.fixture
def ds(tmp_path: Path) -> Path:
    return _write_dataset(tmp_path / "ds", {"ep0": 6, "ep1": 5, "ep2": 3})     # 14 samples → 4 shards


def _manifest(writer: VectorWriter) -> dict[str, Any]:
    return json.loads((writer.cache_dir / MANIFEST_FILE).read_text())


def _write_manifest(writer: VectorWriter, m: dict[str, Any]) -> None:
    (writer.cache_dir / MANIFEST_FILE).write_text(json.dumps(m))


# ---- §1 paths in the manifest are data; a rewrite deletes only what a manifest listed ---------------

@pytest.mark.parametrize("name, message", [
    ("../../victim.npy", r"files\[1\]\.file must be a cache file name"),
    ("/etc/passwd", r"files\[1\]\.file must be a cache file name"),
    ("train-000001.latent_t.npy", r"files\[1\] lists train-000001\.latent_t\.npy for shard .*000000.* whose file is "
                                  r"train-000000\.latent_t\.npy"),
    (7, r"files\[1\]\.file must be a cache file name"),
])
def test_a_manifest_path_outside_its_own_names_is_refused(ds: Path, tmp_path: Path, name: Any, message: str) -> None:
    writer = _cache(ds)
    m = _manifest(writer)
    assert m["files"][1]["field"] == "latent_t" and m["files"][1]["shard"].endswith("000000.tar")
    m["files"][1]["file"] = name
    _write_manifest(writer, m)
    with pytest.raises(CacheCorruptError, match=message):
        VectorStore(writer.cache_dir, writer.components)


def test_a_cache_file_that_is_a_link_outside_is_refused(ds: Path, tmp_path: Path) -> None:
    writer = _cache(ds)
    victim = tmp_path / "victim.npy"
    path = writer.cache_dir / "train-000000.latent_t.npy"
    shutil.copy(path, victim)
    path.unlink()
    path.symlink_to(victim)
    with pytest.raises(CacheCorruptError, match="leads to .*victim.npy through a symbolic link"):
        VectorStore(writer.cache_dir, writer.components)


def test_a_manifest_rewrite_deletes_only_names_a_manifest_listed(ds: Path) -> None:
    writer = _cache(ds)
    lookalikes = ["train-000099.latent_t.npy", "val-000000.keys.json", "notes.keys.json",
                  "train-000000.latent_t.npy.123.partial.bak", "train-000007.latent_t1.npy.1.partial"]
    for name in lookalikes:
        (writer.cache_dir / name).write_bytes(USER)
    comps = _components(ds)
    comps["shards"].pop("shards/train-000003.tar")         # the dataset lost a shard: its files go
    w2 = VectorWriter(ds, comps, FIELDS, name="mpn", fsync=False)
    w2.write_manifest()
    assert not list(writer.cache_dir.glob("train-000003.*"))
    assert all((writer.cache_dir / n).read_bytes() == USER for n in lookalikes)
    w2.write_manifest(rehash=True)
    assert all((writer.cache_dir / n).read_bytes() == USER for n in lookalikes)


# ---- §2 wrong vectors are never used silently ------------------------------------------------------

@pytest.mark.parametrize("damage", ["swap shards", "flip a byte", "another field's vectors", "fifo"])
def test_vectors_that_are_not_the_cached_ones_are_refused_on_open(ds: Path, damage: str) -> None:
    writer = _cache(ds)
    a, b = writer.cache_dir / "train-000000.latent_t.npy", writer.cache_dir / "train-000001.latent_t.npy"
    if damage == "swap shards":                       # both shards hold 4 samples: same sizes
        tmp = a.with_name("swap")
        os.replace(a, tmp)
        os.replace(b, a)
        os.replace(tmp, b)
    elif damage == "flip a byte":
        data = bytearray(a.read_bytes())
        data[len(data) // 2] ^= 0x10
        a.write_bytes(bytes(data))
    elif damage == "another field's vectors":
        shutil.copy(writer.cache_dir / "train-000000.latent_t1.npy", a)
    else:
        a.unlink()
        os.mkfifo(a)
    message = ("not a regular file" if damage == "fifo"
               else r"sha256 .* differs from manifest\.json .*delete it and rerun")
    with pytest.raises(CacheCorruptError, match=message):
        VectorStore(writer.cache_dir, writer.components)
    if damage != "fifo":                              # the way out the message gives: delete, recompute
        a.unlink()
        rerun = VectorWriter(ds, writer.components, FIELDS, name="mpn", fsync=False)
        assert "shards/train-000000.tar" in rerun.plan().compute


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=json_values, where=st.sampled_from(["files", "fields", "dtype", "name", "key", "components", "info",
                                                 "files.0", "files.0.rows", "files.0.bytes", "files.0.field",
                                                 "files.0.sha256", "files.0.shard"]))
def test_any_value_in_a_manifest_opens_or_is_refused_in_one_line(tmp_path_factory: pytest.TempPathFactory,
                                                                 value: Any, where: str) -> None:
    root = tmp_path_factory.mktemp("m")
    writer = _cache(_write_dataset(root / "ds", {"ep0": 3, "ep1": 2}))
    m = _manifest(writer)
    node: Any = m
    parts = [int(p) if p.isdigit() else p for p in where.split(".")]
    for p in parts[:-1]:
        node = node[p]
    node[parts[-1]] = value
    _write_manifest(writer, m)
    try:
        VectorStore(writer.cache_dir, writer.components)
    except DatakitError as e:
        assert "\n" not in str(e)
    try:
        VectorWriter(writer.dataset, writer.components, FIELDS, name="mpn", fsync=False).write_manifest()
    except DatakitError as e:                         # the writer treats a damaged manifest as absent
        assert "\n" not in str(e)


def test_a_damaged_keys_record_is_recomputed_not_trusted(ds: Path) -> None:
    writer = _cache(ds)
    record = writer.cache_dir / "train-000002.keys.json"
    doc = json.loads(record.read_text())
    doc["fields"]["latent_t"]["file"] = "train-000000.latent_t.npy"     # points at another shard's vectors
    record.write_text(json.dumps(doc))
    os.truncate(writer.cache_dir / "train-000002.latent_t.npy", 10)     # … so the plan must look at the record
    assert VectorWriter(ds, writer.components, FIELDS, name="mpn", fsync=False).plan().compute == \
        ("shards/train-000002.tar",)
    record.write_text('{"shard": [' * 2000)
    assert VectorWriter(ds, writer.components, FIELDS, name="mpn", fsync=False).plan().compute == \
        ("shards/train-000002.tar",)


# ---- the stage: --out apart from its checkpoint, one writer, a full disk, train-apn on a damaged cache ----

def _copy(sources: PolicySources, tmp_path: Path) -> tuple[Path, Path]:
    dataset = tmp_path / "dataset"
    shutil.copytree(sources.dataset, dataset)
    return dataset, dataset / "cache" / sources.mpn_cache.name


@pytest.mark.parametrize("where, how", [("run", "is --checkpoint RUN itself"), ("run/cache", "lies inside")])
def test_cache_out_is_kept_apart_from_its_checkpoint(policy_sources: PolicySources, tmp_path: Path, where: str,
                                                     how: str) -> None:
    run = tmp_path / "run"
    shutil.copytree(policy_sources.mpn, run)
    with pytest.raises(ConfigError, match=how):
        run_cache(CacheConfig(dataset=str(policy_sources.dataset), model="mpn", checkpoint=str(run),
                              out=str(tmp_path / where), fsync=False, loader_workers=0))
    assert not (run / "cache").exists() and not (run / "manifest.json").exists()


def _hold(folder: str, ready: Any, release: Any) -> None:
    with output_lock(Path(folder), "cache-embeddings"):
        ready.set()
        release.wait(60)


def test_a_second_writer_of_a_cache_is_refused(policy_sources: PolicySources, tmp_path: Path) -> None:
    dataset, cache = _copy(policy_sources, tmp_path)
    (cache / MANIFEST_FILE).unlink()                     # something left to write
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(cache), ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        with pytest.raises(RunLockedError, match="another datakit run holds its lock .*cache-embeddings"):
            run_cache(CacheConfig(dataset=str(dataset), model="mpn", checkpoint=str(policy_sources.mpn),
                                  fsync=False, loader_workers=0))
    finally:
        release.set()
        holder.join(30)
    assert not (cache / MANIFEST_FILE).exists()


def test_a_full_disk_while_caching_says_what_ingest_says(policy_sources: PolicySources, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    dataset = tmp_path / "dataset"
    shutil.copytree(policy_sources.dataset, dataset, ignore=shutil.ignore_patterns("cache"))

    def full(*_a: Any, **_k: Any) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", "train-000000.latent_t.npy.1.partial")

    monkeypatch.setattr("datakit.vectors.writer.ShardVectorWriter.close", full)
    with pytest.raises(OutputNotWritableError, match=r"writing the cache failed \(No space left on device: "
                                                     r"train-000000.*\); free space or fix the output, then rerun the "
                                                     r"same command: finished shards are kept"):
        run_cache(CacheConfig(dataset=str(dataset), model="mpn", checkpoint=str(policy_sources.mpn), fsync=False,
                              loader_workers=0))


def test_train_apn_on_flipped_cache_bytes_stops_in_one_line(policy_sources: PolicySources, tmp_path: Path) -> None:
    dataset, cache = _copy(policy_sources, tmp_path)
    path = next(cache.glob("*.latent_t.npy"))
    data = bytearray(path.read_bytes())
    data[-3] ^= 0x01                                     # one bit of one vector
    path.write_bytes(bytes(data))
    out = tmp_path / "policy"
    res = CliRunner().invoke(app, ["train-apn", str(dataset), "--out", str(out), "--combo", "mpn+brn",
                                   "--mpn", str(policy_sources.mpn), "--size", "32", "--epochs", "1",
                                   "--batch-size", "8", "--workers", "0", "--brn-stem", "8", "--brn-widths",
                                   "16,32,64,128", "--no-progress"])
    assert res.exit_code == 1, res.output
    assert "sha256" in res.output and path.name in res.output and "datakit bug" not in res.output
    assert not out.exists()
