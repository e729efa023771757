"""The caching stage: files and manifest read back independently, vectors equal to their recomputation,
incremental reruns, a killed run, torchrun ranks (gloo) and --workers, and the CLI's one-line errors."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import signal
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from typer.testing import CliRunner

from datakit.ingest import IngestConfig, ingest
from datakit.load import KEY, Loader
from datakit.store.index import load_index
from datakit.synth import SynthConfig, synthesize
from datakit.vectors import VectorStore, check_vectors, read_manifest
from pipelines.cache import CacheConfig, embed_batch, expected_components, load_frozen, loader_config, run
from pipelines.cli import app
from tests.pipelines.conftest import PolicySources


def _cfg(src: PolicySources, model: str = "mpn", **kw) -> CacheConfig:
    kw.setdefault("fsync", False)
    kw.setdefault("loader_workers", 0)
    return CacheConfig(dataset=str(src.dataset), model=model, checkpoint=str(getattr(src, model)), **kw)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _shard_keys(dataset: Path, shard: dict) -> list[str]:
    return [s["key"] for s in json.loads((dataset / shard["offsets"]).read_text())["samples"]]


def test_every_shard_has_its_files_and_the_manifest_lists_them(policy_sources) -> None:
    src = policy_sources
    index = load_index(src.dataset)
    m = read_manifest(src.mpn_cache)
    assert m["rows"] == sum(s["samples"] for s in index["shards"]) and m["dtype"] == "fp16"
    assert set(m["components"]) >= {"network", "weights", "preprocess", "window", "dtype", "format_version", "shards"}
    assert m["components"]["shards"] == {s["path"]: s["sha256"] for s in index["shards"]}
    listed = {f["file"]: f for f in m["files"]}
    for shard in index["shards"]:
        stem = Path(shard["path"]).stem
        keys = json.loads((src.mpn_cache / f"{stem}.keys.json").read_text())["keys"]
        assert keys == _shard_keys(src.dataset, shard)             # rows in the shard's sample order
        for field in ("latent_t", "latent_next"):
            path = src.mpn_cache / f"{stem}.{field}.npy"
            arr = np.load(path, mmap_mode="r")                      # an independent reader: plain numpy
            assert arr.shape == (shard["samples"], 128) and arr.dtype == np.float16
            assert listed[path.name]["sha256"] == _sha(path) and listed[path.name]["rows"] == shard["samples"]
    assert not list(src.mpn_cache.glob("*.partial"))


def test_cached_vectors_equal_recomputed_ones(policy_sources, tmp_path: Path) -> None:
    src = policy_sources
    s32 = run(_cfg(src, out=str(tmp_path / "mpn32"), dtype="fp32", verify=6, batch_size=16))
    assert s32.verified["samples"] == 6 and s32.verified["max_excess"] <= 1
    assert s32.bytes_per_sample["latent_t"] == pytest.approx(4 * 128, abs=16)
    net = load_frozen("mpn", src.mpn)
    index = load_index(src.dataset)
    f32 = VectorStore(tmp_path / "mpn32", expected_components(net, net.preprocess, "fp32", index))
    f16 = VectorStore(src.mpn_cache, expected_components(net, net.preprocess, "fp16", index))
    for split in ("train", "val"):
        shards = [s["path"] for s in index["shards"] if s["split"] == split]
        # the same windows in the same batches as the stage computed them: fp32 is stored exactly
        with Loader(loader_config(net, str(src.dataset), split, batch_size=16, workers=0, shards=shards)) as loader:
            for batch in loader:
                for field, v in embed_batch(net, batch).items():
                    np.testing.assert_array_equal(f32.get(batch[KEY], field), v.numpy())
                    check_vectors(f16.get(batch[KEY], field), v.numpy(), "fp16", batch[KEY], field)


def _small_dataset(root: Path, seed: int, episodes: int) -> Path:
    synthesize(SynthConfig(out=root / "raw", episodes=episodes, frames=16, size=32, seed=seed, workers=1))
    ingest(IngestConfig(raw=root / "raw", out=root / "ds", val_fraction=0.0, fsync=False, shard_samples=10,
                        overwrite=(root / "ds").exists()))
    return root / "ds"


def test_a_rerun_computes_only_new_or_changed_shards(policy_sources, tmp_path: Path) -> None:
    ds = _small_dataset(tmp_path, seed=5, episodes=2)                # 32 frames: shards of 10, 10, 10, 2
    cfg = CacheConfig(dataset=str(ds), model="dpn", checkpoint=str(policy_sources.dpn), fsync=False, loader_workers=0)
    first = run(cfg)
    assert (first.plan, first.computed, first.samples, first.manifest) == \
        ("4 of 4 shards to compute (0 reused)", 4, 32, True)
    kept = {p.name: p.stat().st_mtime_ns for p in Path(first.cache_dir).glob("train-00000[012].*")}
    again = run(cfg)
    assert (again.plan, again.computed, again.samples) == ("0 of 4 shards to compute (4 reused)", 0, 0)
    assert "nothing computed" in again.line() and "manifest up to date" in again.line()
    _small_dataset(tmp_path, seed=6, episodes=1)                      # one more episode: shard 3 fills, 4 is new
    more = run(cfg)
    assert (more.plan, more.computed, more.samples) == ("2 of 5 shards to compute (3 reused)", 2, 18)
    assert more.cache_dir == first.cache_dir and more.key != first.key
    assert {p.name: p.stat().st_mtime_ns for p in Path(first.cache_dir).glob("train-00000[012].*")} == kept
    assert read_manifest(Path(more.cache_dir))["rows"] == 48


def test_after_an_append_only_the_extended_and_new_shards_are_computed(policy_sources, tmp_path: Path) -> None:
    ds = _small_dataset(tmp_path, seed=5, episodes=2)                # 32 frames: shards of 10, 10, 10, 2
    cfg = CacheConfig(dataset=str(ds), model="dpn", checkpoint=str(policy_sources.dpn), fsync=False, loader_workers=0)
    first = run(cfg)
    full = {p: os.stat(ds / "shards" / p).st_ino for p in ("train-000000.tar", "train-000001.tar", "train-000002.tar")}
    kept = {p.name: p.stat().st_mtime_ns for p in Path(first.cache_dir).glob("train-00000[012].*")}
    synthesize(SynthConfig(out=tmp_path / "raw", episodes=1, frames=16, size=32, seed=6, workers=1))
    ingest(IngestConfig(raw=tmp_path / "raw", out=ds, val_fraction=0.0, fsync=False, shard_samples=10, append=True))
    assert {p: os.stat(ds / "shards" / p).st_ino for p in full} == full      # the full shards: the same files
    more = run(cfg)                                                          # shard 3 extended, shard 4 new
    assert (more.plan, more.computed, more.samples) == ("2 of 5 shards to compute (3 reused)", 2, 18)
    assert {p.name: p.stat().st_mtime_ns for p in Path(first.cache_dir).glob("train-00000[012].*")} == kept
    assert read_manifest(Path(more.cache_dir))["rows"] == 48


def _killed_child(cfg: CacheConfig, after: int) -> None:
    from datakit.vectors import writer as vectorwriter

    closes = [0]
    real = vectorwriter.ShardVectorWriter.close

    def close(self):
        closes[0] += 1
        if closes[0] > after:                       # mid-shard: its .partial files are written, not renamed
            os.kill(os.getpid(), signal.SIGKILL)
        return real(self)

    vectorwriter.ShardVectorWriter.close = close
    run(cfg)


def test_a_killed_run_leaves_no_half_written_file_and_the_rerun_continues(policy_sources, tmp_path: Path) -> None:
    cfg = _cfg(policy_sources, out=str(tmp_path / "c"))
    child = multiprocessing.get_context("fork").Process(target=_killed_child, args=(cfg, 2))
    child.start()
    child.join()
    assert child.exitcode == -signal.SIGKILL
    out = tmp_path / "c"
    assert not (out / "manifest.json").exists()
    assert len(list(out.glob("*.partial"))) == 2                      # the third shard's two fields
    records = sorted(out.glob("*.keys.json"))
    assert len(records) == 2
    finals = {p.name for p in out.glob("*.npy")}
    assert finals == {f"{r.name[:-len('.keys.json')]}.{f}.npy" for r in records for f in ("latent_t", "latent_next")}
    for r in records:                                                 # complete and as recorded
        rec = json.loads(r.read_text())
        for f in rec["fields"].values():
            assert _sha(out / f["file"]) == f["sha256"]
    rerun = run(cfg)
    assert rerun.plan == "4 of 6 shards to compute (2 reused)" and rerun.manifest
    assert not list(out.glob("*.partial"))
    whole = read_manifest(policy_sources.mpn_cache)
    assert read_manifest(out)["key"] == whole["key"]
    net = load_frozen("mpn", policy_sources.mpn)
    expected = expected_components(net, net.preprocess, "fp16", load_index(policy_sources.dataset))
    a, b = VectorStore(out, expected), VectorStore(policy_sources.mpn_cache, expected)
    keys = a.sample_keys(len(a))
    for field in ("latent_t", "latent_next"):
        check_vectors(a.get(keys, field), b.get(keys, field).astype(np.float32), "fp16", keys, field)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, world: int, port: int, cfg: dict, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    summary = run(CacheConfig.from_dict(cfg))
    Path(out, f"summary-rank{rank}.json.tmp").write_text(json.dumps(summary.to_dict()))


def test_torchrun_ranks_and_workers_take_disjoint_shards_one_manifest(policy_sources, tmp_path: Path) -> None:
    src = policy_sources
    ddp = tmp_path / "ddp"
    ddp.mkdir()
    mp.spawn(_rank_main, args=(2, _free_port(), _cfg(src, "dpn", out=str(ddp / "c")).to_dict(), str(ddp)),
             nprocs=2, join=True)
    summaries = [json.loads((ddp / f"summary-rank{r}.json.tmp").read_text()) for r in (0, 1)]
    assert summaries[0] == summaries[1] and summaries[0]["processes"] == 2
    assert summaries[0]["computed"] == 6 and summaries[0]["samples"] == 96 and summaries[0]["manifest"]
    workers = run(_cfg(src, "dpn", out=str(tmp_path / "w"), workers=2))
    assert workers.processes == 2 and workers.computed == 6 and workers.manifest
    net = load_frozen("dpn", src.dpn)
    expected = expected_components(net, net.preprocess, "fp16", load_index(src.dataset))
    one = VectorStore(src.dpn_cache, expected)
    for where in (ddp / "c", tmp_path / "w"):
        store = VectorStore(where, expected)
        assert store.key == one.key
        keys = one.sample_keys(len(one))
        check_vectors(store.get(keys, "dpn_latent"), one.get(keys, "dpn_latent").astype(np.float32), "fp16", keys,
                      str(where))


def _error(result) -> str:
    assert result.exit_code == 1, (result.exit_code, result.output)
    lines = [line for line in result.output.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


def test_the_command_prints_a_summary_and_one_line_errors(policy_sources, tmp_path: Path) -> None:
    src = policy_sources
    runner = CliRunner()
    result = runner.invoke(app, ["cache-embeddings", str(src.dataset), "--model", "dpn", "--checkpoint",
                                 str(src.dpn), "--verify", "4", "--loader-workers", "0"])
    assert result.exit_code == 0, result.output
    last = result.output.strip().splitlines()[-1]
    assert last.startswith("cache-embeddings dpn: 0 of 6 shards to compute (6 reused); nothing computed")
    assert "verified 4 samples" in last and f"→ {src.dpn_cache}" in last
    assert "holds a dpn network; --model mpn needs a train-mpn run" in _error(runner.invoke(
        app, ["cache-embeddings", str(src.dataset), "--model", "mpn", "--checkpoint", str(src.dpn)]))
    assert "no index.json — not a processed dataset" in _error(runner.invoke(
        app, ["cache-embeddings", str(tmp_path), "--model", "dpn", "--checkpoint", str(src.dpn)]))
    assert "--split: test not in" in _error(runner.invoke(
        app, ["cache-embeddings", str(src.dataset), "--model", "dpn", "--checkpoint", str(src.dpn), "--split", "test"]))
    inside = src.dataset / "shards" / "x"
    assert "lies inside the dataset" in _error(runner.invoke(
        app, ["cache-embeddings", str(src.dataset), "--model", "dpn", "--checkpoint", str(src.dpn), "--out",
              str(inside)]))
    partial = runner.invoke(app, ["cache-embeddings", str(src.dataset), "--model", "dpn", "--checkpoint", str(src.dpn),
                                  "--out", str(tmp_path / "p"), "--split", "val", "--loader-workers", "0"])
    assert partial.exit_code == 0 and "manifest.json not written: 4 shard(s) not computed yet" in partial.output
