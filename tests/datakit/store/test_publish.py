"""Datasets on object storage against a real S3 server on loopback (SeaweedFS, the session's ``s3_server``):
publish and download byte for byte, the loader over s3://, a killed publisher, two publishers, a cut response."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import pytest
import torch
from typer.testing import CliRunner

from datakit.errors import OutputNotWritableError, ShardCorruptError
from datakit.ingest import IngestConfig, ingest
from datakit.load import Loader, LoaderConfig
from datakit.store.index import load_index
from datakit.store.publish import CLAIM_FILE, publish, remote_fs
from datakit.store.source import DatasetSource
from tests.datakit.factories import write_native_episode

pytestmark = pytest.mark.xdist_group("s3")


def _dataset(root: Path, episodes: int = 3, seed: int = 0) -> Path:
    raw = root / "raw"
    for k in range(episodes):
        write_native_episode(raw, f"ep_{k:02d}", frames=6, size=16, seed=seed + k)
    out = root / "ds"
    ingest(IngestConfig(raw=raw, out=out, shard_samples=5, val_fraction=0.0, fsync=False))
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _dataset(tmp_path_factory.mktemp("pub"))


def _local_files(ds: Path) -> dict[str, bytes]:
    return {p.relative_to(ds).as_posix(): p.read_bytes() for p in sorted(ds.rglob("*"))
            if p.is_file() and p.name != ".datakit.lock"}


def test_publish_then_download_equals_the_dataset(s3_server: Any, dataset: Path) -> None:
    url = f"s3://{s3_server.bucket('roundtrip')}/runs/ds"
    s = publish(dataset, url, s3_server.options)
    assert s.files == len(_local_files(dataset)) and "index.json last" in s.line()
    fs, base = remote_fs(url, s3_server.options)
    remote = {k[len(base) + 1:]: fs.cat_file(k) for k in fs.find(base)}
    assert json.loads(remote.pop(CLAIM_FILE))["index_sha256"]       # the claim stays: the prefix is this dataset's
    assert remote == _local_files(dataset)                         # every file, byte for byte
    with pytest.raises(OutputNotWritableError, match=r"already holds a published dataset \(index.json\); a "
                                                     r"published dataset is immutable"):
        publish(dataset, url, s3_server.options)


def _batches(cfg: LoaderConfig) -> list[dict]:
    return list(Loader(cfg))


def test_the_loader_over_s3_yields_the_batches_of_the_local_dataset(s3_server: Any, dataset: Path,
                                                                   tmp_path: Path, monkeypatch: Any) -> None:
    url = f"s3://{s3_server.bucket('loader')}/ds"
    publish(dataset, url, s3_server.options)
    for k, v in s3_server.env.items():                    # the standard AWS environment, nothing datakit's own
        monkeypatch.setenv(k, v)
    kw: dict[str, Any] = dict(batch_size=4, chunk_windows=2, shuffle_buffer=16, seed=3)
    remote = _batches(LoaderConfig(dataset=url, cache_dir=str(tmp_path / "mirror"), remote_sha256=True, **kw))
    local = _batches(LoaderConfig(dataset=str(dataset), **kw))
    assert len(remote) == len(local) > 0
    for a, b in zip(remote, local):
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]) if isinstance(a[key], torch.Tensor) else a[key] == b[key]


def test_a_publisher_killed_after_the_shards_leaves_no_dataset_and_a_rerun_finishes(
        s3_server: Any, dataset: Path, tmp_path: Path) -> None:
    url = f"s3://{s3_server.bucket('killed')}/ds"
    shards = 2 * len(load_index(dataset)["shards"])

    def killed(done: int, total: int) -> None:
        if done == shards:
            raise KeyboardInterrupt("killed after the shards")
    with pytest.raises(KeyboardInterrupt):
        publish(dataset, url, s3_server.options, progress=killed)
    source = DatasetSource(url, str(tmp_path / "mirror"), storage_options=s3_server.options)
    with pytest.raises(ShardCorruptError, match=r"index.json: cannot fetch"):
        source.fetch("index.json")                                     # "no dataset": nothing marks it complete
    again = publish(dataset, url, s3_server.options)                   # the same dataset: the claim is its own
    assert again.resumed == shards
    fs, base = remote_fs(url, s3_server.options)
    assert fs.exists(f"{base}/index.json")


def test_two_publishers_at_once_exactly_one_wins(s3_server: Any, dataset: Path, tmp_path: Path) -> None:
    other = _dataset(tmp_path, episodes=2, seed=7)
    url = f"s3://{s3_server.bucket('race')}/ds"
    start = threading.Barrier(2)
    outcome: dict[str, Any] = {}

    def run(name: str, ds: Path) -> None:
        start.wait()
        try:
            outcome[name] = publish(ds, url, s3_server.options)
        except OutputNotWritableError as e:
            outcome[name] = e
    threads = [threading.Thread(target=run, args=(n, d)) for n, d in (("a", dataset), ("b", other))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    errors = [v for v in outcome.values() if isinstance(v, OutputNotWritableError)]
    assert len(errors) == 1 and "another publisher claimed this prefix" in str(errors[0])
    winner = dataset if not isinstance(outcome["a"], Exception) else other
    fs, base = remote_fs(url, s3_server.options)
    assert fs.cat_file(f"{base}/index.json") == (winner / "index.json").read_bytes()


def test_a_response_cut_mid_body_is_refused_for_size_and_fetched_again(s3_server: Any, dataset: Path,
                                                                       tmp_path: Path) -> None:
    url = f"s3://{s3_server.bucket('cut')}/ds"
    publish(dataset, url, s3_server.options)
    shard = load_index(dataset)["shards"][0]["path"]
    source = DatasetSource(url, str(tmp_path / "mirror"), storage_options=s3_server.options)
    source.fetch("index.json")
    fs, base = source._fs()
    cuts = {"left": 1}

    class Cutting:                                  # the real store; each body of the shard ends early while cuts last
        def __getattr__(self, name: str) -> Any:
            return getattr(fs, name)

        def get_file(self, rpath: str, lpath: str, **kw: Any) -> None:
            fs.get_file(rpath, lpath, **kw)
            if rpath.endswith(shard) and cuts["left"]:
                cuts["left"] -= 1
                data = Path(lpath).read_bytes()
                Path(lpath).write_bytes(data[: len(data) // 2])
    source._fs = lambda: (Cutting(), base)
    local = source.fetch(shard)
    assert local.read_bytes() == (dataset / shard).read_bytes() and cuts["left"] == 0
    cuts["left"] = 10                                                   # cut every time: refused, never kept
    local.unlink()
    with pytest.raises(ShardCorruptError, match=r"fetched \d+ bytes, index.json says \d+ in each of 3 fetches"):
        source.fetch(shard)
    assert not local.exists() and cuts["left"] == 7


def test_publish_and_ingest_to_s3_from_the_command_line(s3_server: Any, dataset: Path, tmp_path: Path,
                                                        monkeypatch: Any) -> None:
    from pipelines.cli import app

    for k, v in s3_server.env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("HOME", str(tmp_path))                           # the staging folder of --out s3://
    bucket = s3_server.bucket("cli")
    r = CliRunner().invoke(app, ["publish", str(dataset), f"s3://{bucket}/one", "--no-progress"])
    assert r.exit_code == 0 and f"→ s3://{bucket}/one (index.json last)" in r.output, r.output
    r = CliRunner().invoke(app, ["publish", str(dataset), f"s3://{bucket}/one", "--no-progress"])
    assert r.exit_code == 1 and "a published dataset is immutable" in r.output
    raw = dataset.parent / "raw"
    r = CliRunner().invoke(app, ["ingest", str(raw), "--out", f"s3://{bucket}/two", "--shard-samples", "5",
                                 "--val-fraction", "0", "--no-progress"])
    assert r.exit_code == 0 and f"→ s3://{bucket}/two" in r.output, r.output
    fs, base = remote_fs(f"s3://{bucket}/two")
    published = json.loads(fs.cat_file(f"{base}/index.json"))
    assert published["shards"] == load_index(dataset)["shards"]          # the same shards, published
    assert not any((tmp_path / ".cache" / "datakit" / "stage").iterdir())   # the staged copy is gone
