"""Tests of the embedding cache's data layer: key, stale refusal, writer, plan, manifest, reader, verify tolerance."""

from __future__ import annotations

import copy
import hashlib
import json
import multiprocessing as mp
import os
import pickle
import random
import re
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from datakit.errors import (
    CacheCorruptError,
    ConfigError,
    InputNotFoundError,
    MissingKeyError,
    OutputNotWritableError,
    SchemaError,
    StaleCacheError,
)
from datakit.store.index import load_index
from datakit.store.shards import PARTIAL_SUFFIX, write_shard
from datakit.vectors.compare import check_vectors, compare_vectors, tolerance
from datakit.vectors.key import (
    CACHE_FORMAT_VERSION,
    COMPONENTS,
    cache_key,
    canonical_json,
    dataset_shards,
    describe_changes,
    hash_arrays,
    make_components,
    preprocess_component,
)
from datakit.vectors.lookup import find_caches, open_cache
from datakit.vectors.store import MANIFEST_FILE, VectorStore, default_cache_dir, read_manifest
from datakit.vectors.writer import VectorWriter, assign_shards

D = 8
FIELDS = {"latent_t": D, "latent_t1": D}


# ---- a tiny dataset: shards of JSON members, their sidecars, index.json ---------------------------

def _write_dataset(root: Path, episodes: dict[str, int], shard_samples: int = 4, salt: str = "") -> Path:
    """Episodes ``{id: frames}`` in id order, cut into train shards of ``shard_samples`` samples."""
    (root / "shards").mkdir(parents=True, exist_ok=True)
    keys = [f"{ep}_{f:06d}" for ep in sorted(episodes) for f in range(episodes[ep])]
    shards = []
    for n, i in enumerate(range(0, len(keys), shard_samples)):
        chunk = keys[i:i + shard_samples]
        info = write_shard(root / f"shards/train-{n:06d}.tar",
                           [(k, [("json", json.dumps({"key": k, "salt": salt}).encode())]) for k in chunk])
        shards.append({"path": f"shards/train-{n:06d}.tar", "split": "train", "samples": len(chunk),
                       "bytes": info.bytes, "sha256": info.sha256, "episodes": [],
                       "offsets": f"shards/train-{n:06d}.offsets.json"})
    index = {"schema_version": "1.0", "config": {}, "frames_seen": len(keys), "frames_ingested": len(keys),
             "frames_quarantined": 0, "episodes": {}, "splits": {}, "shards": shards}
    (root / "index.json").write_text(json.dumps(index))
    return root


def _components(root: Path, **changes: Any) -> dict[str, Any]:
    c = make_components(network={"class": "MPN", "config": {"latent": 128, "channels": [32, 64]}},
                        weights=hash_arrays({"enc.w": np.arange(6, dtype=np.float32).reshape(2, 3)}),
                        preprocess=preprocess_component("0123456789abcdef", {"color": "gray", "resize": [128, 128],
                                                                             "mean": None, "std": None}),
                        window={"history": 4, "frame_skip": 1}, dtype="fp16",
                        shards=dataset_shards(load_index(root)))
    c.update(changes)
    return c


def _vectors(keys: list[str], field: str) -> np.ndarray:
    """Deterministic per-key vectors, so any reader can recompute what belongs to a key."""
    seed = [int(hashlib.sha256(f"{field}/{k}".encode()).hexdigest()[:8], 16) for k in keys]
    return np.stack([np.random.default_rng(s).normal(size=D) for s in seed]).astype(np.float32) if keys else \
        np.zeros((0, D), np.float32)


def _shard_keys(root: Path, shard: str) -> list[str]:
    return [s["key"] for s in json.loads((root / shard.replace(".tar", ".offsets.json")).read_text())["samples"]]


def _fill(writer: VectorWriter, root: Path, shards: Any = None) -> None:
    for shard in (writer.plan().compute if shards is None else shards):
        keys = _shard_keys(root, shard)
        writer.write(shard, keys, {f: _vectors(keys, f) for f in FIELDS})


def _cache(root: Path, **kw: Any) -> VectorWriter:
    writer = VectorWriter(root, kw.pop("components", None) or _components(root), FIELDS, name="mpn", fsync=False,
                          info={"checkpoint": "runs/mpn/last.pt"}, **kw)
    _fill(writer, root)
    writer.write_manifest()
    return writer


@pytest.fixture
def ds(tmp_path: Path) -> Path:
    return _write_dataset(tmp_path / "ds", {"ep0": 6, "ep1": 5, "ep2": 3})     # 14 samples → 4 shards


# ---- the key -------------------------------------------------------------------------------------

def _reorder(obj: Any, rnd: random.Random) -> Any:
    if isinstance(obj, dict):
        items = list(obj.items())
        rnd.shuffle(items)
        return {k: _reorder(v, rnd) for k, v in items}
    return [_reorder(v, rnd) for v in obj] if isinstance(obj, list) else obj


_json = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.text(max_size=6)
                     | st.floats(allow_nan=False, allow_infinity=False),
                     lambda inner: (st.lists(inner, max_size=3)
                                    | st.dictionaries(st.text(max_size=4), inner, max_size=3)),
                     max_leaves=8)


@settings(max_examples=60)
@given(extra=st.dictionaries(st.text(min_size=1, max_size=5).filter(lambda s: s not in COMPONENTS), _json, max_size=2),
       seed=st.integers(0, 1000))
def test_key_ignores_dict_order(extra: dict[str, Any], seed: int) -> None:
    c = {"format_version": 1, "network": {"class": "MPN", "config": {"a": 1, "b": [1, 2]}}, "weights": "w",
         "preprocess": {"fingerprint": "f", "resize": [64, 64]}, "window": {"history": 4, "frame_skip": 1},
         "dtype": "fp16", "shards": {"shards/train-000000.tar": "a" * 64, "shards/train-000001.tar": "b" * 64},
         **extra}
    assert cache_key(_reorder(c, random.Random(seed))) == cache_key(c)


@settings(max_examples=80)
@given(component=st.sampled_from(COMPONENTS), value=_json)
def test_any_single_component_change_changes_the_key(component: str, value: Any) -> None:
    c = {"format_version": 1, "network": {"class": "MPN"}, "weights": "w", "preprocess": {"fingerprint": "f"},
         "window": {"history": 4}, "dtype": "fp16", "shards": {"shards/train-000000.tar": "a" * 64}}
    changed = {**c, component: value}
    if canonical_json(value) == canonical_json(c[component]):
        return
    try:
        other = cache_key(changed)
    except ConfigError:          # dtype and shards take only well-formed values
        assert component in ("dtype", "shards")
        return
    assert other != cache_key(c)
    assert describe_changes(c, changed)


def test_key_refuses_missing_and_non_json_components(ds: Path) -> None:
    c = _components(ds)
    with pytest.raises(ConfigError, match="missing weights"):
        cache_key({k: v for k, v in c.items() if k != "weights"})
    with pytest.raises(ConfigError, match="NaN|Out of range"):
        cache_key({**c, "window": {"history": float("nan")}})
    with pytest.raises(ConfigError, match="dtype must be one of fp16, fp32"):
        cache_key({**c, "dtype": "bf16"})
    with pytest.raises(ConfigError, match="sha256"):
        cache_key({**c, "shards": {"shards/train-000000.tar": "nope"}})


def test_hash_arrays_depends_on_values_names_and_dtypes() -> None:
    a = {"w": np.ones((2, 3), np.float32), "b": np.zeros(3, np.float32)}
    assert hash_arrays(a) == hash_arrays(dict(reversed(list(a.items()))))
    assert hash_arrays(a) != hash_arrays({**a, "w": a["w"] * 2})
    assert hash_arrays(a) != hash_arrays({**a, "w": a["w"].astype(np.float64)})
    assert hash_arrays(a) != hash_arrays({"w2": a["w"], "b": a["b"]})
    assert hash_arrays({"w": a["w"].T.copy().T}) == hash_arrays({"w": a["w"]})      # strides do not count
    assert hash_arrays({"n": np.int64(3)}) != hash_arrays({"n": np.array([3])})      # 0-d keeps its shape


# ---- what changed ----------------------------------------------------------------------------------

STALE = [
    ("weights", lambda c: {**c, "weights": hash_arrays({"enc.w": np.ones(6, np.float32)})},
     "checkpoint weights differ"),
    ("preprocess", lambda c: {**c, "preprocess": {**c["preprocess"], "fingerprint": "fedcba9876543210",
                                                  "resize": [64, 64]}},
     "preprocessing: resize [128, 128] → [64, 64]"),
    ("network", lambda c: {**c, "network": {"class": "MPN", "config": {"latent": 64, "channels": [32, 64]}}},
     "network: config.latent 128 → 64"),
    ("window", lambda c: {**c, "window": {"history": 2, "frame_skip": 1}}, "window: history 4 → 2"),
    ("dtype", lambda c: {**c, "dtype": "fp32"}, "dtype fp16 → fp32"),
    ("format_version", lambda c: {**c, "format_version": CACHE_FORMAT_VERSION + 1},
     f"cache format version {CACHE_FORMAT_VERSION} → {CACHE_FORMAT_VERSION + 1}"),
    ("shard changed", lambda c: {**c, "shards": {**c["shards"], "shards/train-000003.tar": "e" * 64}},
     "shard train-000003 changed since caching"),
    ("shard added", lambda c: {**c, "shards": {**c["shards"], "shards/train-000004.tar": "e" * 64}},
     "shard train-000004 added since caching"),
    ("shard removed", lambda c: {**c, "shards": {k: v for k, v in c["shards"].items() if "000001" not in k}},
     "shard train-000001 removed since caching"),
]


@pytest.mark.parametrize("what, change, message", STALE, ids=[s[0] for s in STALE])
def test_reader_refuses_a_stale_cache_naming_the_component(ds: Path, what: str, change: Any, message: str) -> None:
    writer = _cache(ds)
    expected = change(copy.deepcopy(writer.components))
    with pytest.raises(StaleCacheError, match="stale cache: " + re.escape(message)) as e:
        VectorStore(writer.cache_dir, expected)
    assert str(writer.cache_dir) in str(e.value)


def test_preprocess_same_options_other_fingerprint_names_the_code_change() -> None:
    old = {"preprocess": {"fingerprint": "a", "resize": [64, 64]}}
    new = {"preprocess": {"fingerprint": "b", "resize": [64, 64]}}
    assert describe_changes(old, new) == ["preprocessing: fingerprint a → b with the same options "
                                          "(the preprocessing code changed)"]


def test_changes_are_listed_in_component_order_and_many_shards_summarised() -> None:
    old = {"weights": "a", "window": {"history": 4},
           "shards": {f"shards/train-{i:06d}.tar": "a" * 64 for i in range(6)}}
    new = {"weights": "b", "window": {"history": 4},
           "shards": {**{f"shards/train-{i:06d}.tar": "b" * 64 for i in range(5)}, "shards/train-000005.tar": "a" * 64}}
    out = describe_changes(old, new)
    assert out[0] == "checkpoint weights differ"
    assert out[1:4] == [f"shard train-00000{i} changed since caching" for i in range(3)]
    assert out[4] == "… and 2 more shard(s) changed since caching"


def test_open_cache_finds_the_cache_and_names_what_changed_when_the_key_moved(ds: Path) -> None:
    writer = _cache(ds)
    assert writer.cache_dir == default_cache_dir(ds, "mpn", writer.components)
    assert open_cache(ds, "mpn", writer.components).key == writer.key
    other = {**writer.components, "weights": "0" * 64}          # another checkpoint: another directory
    with pytest.raises(StaleCacheError, match=r"no mpn cache under .* matches\): checkpoint weights differ"):
        open_cache(ds, "mpn", other)
    with pytest.raises(InputNotFoundError, match="no dpn cache; create it with datakit cache-embeddings"):
        open_cache(ds, "dpn", writer.components)
    assert find_caches(ds, "mpn") == [writer.cache_dir] and find_caches(ds, "mp") == []
    assert read_manifest(find_caches(ds, "mpn")[-1])["info"] == {"checkpoint": "runs/mpn/last.pt"}


# ---- writing and reading back ------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", ["fp32", "fp16"])
def test_round_trip_equals_what_was_written(ds: Path, dtype: str) -> None:
    writer = _cache(ds, components=_components(ds, dtype=dtype))
    store = VectorStore(writer.cache_dir, writer.components)
    keys = [k for s in writer.components["shards"] for k in _shard_keys(ds, s)]
    assert len(store) == len(keys) == 14 and store.fields == FIELDS
    rng = np.random.default_rng(0)
    query = [keys[i] for i in rng.permutation(len(keys))] + keys[:3]         # shuffled, spanning shards, repeats
    for field in FIELDS:
        got, want = store.get(query, field), _vectors(query, field)          # (n, D)
        assert got.shape == (len(query), D)
        if dtype == "fp32":
            assert got.dtype == np.float32 and np.array_equal(got, want)
        else:
            assert got.dtype == np.float16 and np.array_equal(got, want.astype(np.float16))
            assert compare_vectors(got, want, dtype).ok
        assert np.array_equal(store.side(field, dtype=np.float32).get(query), got.astype(np.float32))
    assert store.get([], "latent_t").shape == (0, D)
    assert np.array_equal(store.get(np.array(query[:5]), "latent_t"), store.get(tuple(query[:5]), "latent_t"))


def test_files_read_back_with_plain_numpy_and_json(ds: Path) -> None:
    """The documented format, read without datakit: one .npy per field and shard, a keys sidecar, the manifest."""
    writer = _cache(ds)
    manifest = json.loads((writer.cache_dir / MANIFEST_FILE).read_text())
    assert manifest["key"] == hashlib.sha256(canonical_json(manifest["components"]).encode()).hexdigest()
    assert manifest["rows"] == 14 and len(manifest["files"]) == 4 * 3
    for f in manifest["files"]:
        data = (writer.cache_dir / f["file"]).read_bytes()
        assert (len(data), hashlib.sha256(data).hexdigest()) == (f["bytes"], f["sha256"])
    for shard in writer.components["shards"]:
        stem = Path(shard).stem
        rec = json.loads((writer.cache_dir / f"{stem}.keys.json").read_text())
        assert rec["keys"] == _shard_keys(ds, shard) and rec["shard_sha256"] == writer.components["shards"][shard]
        arr = np.load(writer.cache_dir / f"{stem}.latent_t1.npy")
        assert arr.dtype == np.float16 and np.array_equal(arr, _vectors(rec["keys"], "latent_t1").astype(np.float16))


def test_store_pickles_without_its_maps_and_reopens_lazily(ds: Path) -> None:
    writer = _cache(ds)
    store = VectorStore(writer.cache_dir, writer.components, max_open=2)
    keys = store.sample_keys(10, seed=3)
    before = store.get(keys, "latent_t")
    assert 0 < len(store._maps) <= 2                               # bound on open maps
    clone = pickle.loads(pickle.dumps(store.side("latent_t")))
    assert not clone.store._maps
    assert np.array_equal(clone.get(keys), before)
    assert before.tobytes() not in pickle.dumps(store)             # index and offsets only, no vector data
    assert store.sample_keys(10, seed=3) == keys and keys[0] in store and "nope_000000" not in store


def test_stores_over_the_same_shards_share_one_key_index(ds: Path) -> None:
    mpn = _cache(ds)
    dpn = VectorWriter(ds, _components(ds, network={"class": "DPN"}), {"delta": D}, name="dpn", fsync=False)
    for shard in dpn.plan().compute:
        keys = _shard_keys(ds, shard)
        dpn.write(shard, keys, {"delta": _vectors(keys, "delta")})
    dpn.write_manifest()
    a, b = VectorStore(mpn.cache_dir, mpn.components), VectorStore(dpn.cache_dir, dpn.components)
    assert a._index is b._index and a.cache_dir != b.cache_dir
    keys = a.sample_keys(9, seed=1)[::-1]
    assert np.array_equal(a.get(keys, "latent_t"), _vectors(keys, "latent_t").astype(np.float16))
    assert np.array_equal(b.get(keys, "delta"), _vectors(keys, "delta").astype(np.float16))
    x, y = pickle.loads(pickle.dumps((a.side("latent_t"), b.side("delta"))))   # as a loader's side dict travels
    assert x.store._index is y.store._index and np.array_equal(y.get(keys), b.get(keys, "delta"))


def test_missing_key_names_the_cache_and_the_key(ds: Path) -> None:
    store = VectorStore(_cache(ds).cache_dir, _components(ds))
    with pytest.raises(MissingKeyError, match=r"mpn cache mpn-[0-9a-f]{16}: no vector for sample key 'ep9_000000' "
                                              r"\(14 keys stored\)"):
        store.side("latent_t").get(["ep0_000000", "ep9_000000"])
    with pytest.raises(ConfigError, match="no field 'delta'; it holds latent_t, latent_t1"):
        store.side("delta")


def test_rows_bound_once_give_what_get_gives(ds: Path) -> None:
    store = VectorStore(_cache(ds).cache_dir, _components(ds))
    keys = sorted(store.sample_keys(14)) + ["ep9_000000"]          # a loader's rows: every key, one unknown
    bound = store.side("latent_t", np.float32).bind(keys)
    rows = np.array([3, 0, 7, 7, 12, 1])
    np.testing.assert_array_equal(bound.take(rows), store.get([keys[r] for r in rows], "latent_t", np.float32))
    assert bound.take(np.zeros(0, np.int64)).shape == (0, store.fields["latent_t"])
    with pytest.raises(MissingKeyError, match=r"no vector for sample key 'ep9_000000' \(14 keys stored\)"):
        bound.take(np.array([0, len(keys) - 1]))


def test_side_data_in_a_loader_batch(tmp_path: Path) -> None:
    """The cache plugs into the Loader: batch[name] (B, L, D) holds each frame's vector, by key."""
    from datakit.load import Loader, LoaderConfig
    from tests.datakit.factories import write_processed_dataset

    root = write_processed_dataset(tmp_path / "ds")
    comps = _components(root)
    writer = VectorWriter(root, comps, FIELDS, name="mpn", fsync=False)
    _fill(writer, root)
    writer.write_manifest()
    store = open_cache(root, "mpn", comps)
    cfg = LoaderConfig(dataset=str(root), split="train", cameras=(), targets=("branch",), history=2, future=1,
                       batch_size=2, workers=0, seed=0)
    batches = list(Loader(cfg, side={"mpn_t": store.side("latent_t"), "mpn_t1": store.side("latent_t1")}))
    assert batches
    for b in batches:
        frames = np.asarray(b["frame"])                              # (B, L)
        assert tuple(b["mpn_t"].shape) == (*frames.shape, D)
        episodes = [k.rsplit("_", 1)[0] for k in b["key"]]
        keys = [f"{ep}_{int(f):06d}" for ep, row in zip(episodes, frames) for f in row]
        assert np.array_equal(np.asarray(b["mpn_t1"]).reshape(-1, D), _vectors(keys, "latent_t1").astype(np.float16))


# ---- incremental reruns, kills --------------------------------------------------------------------

def test_rerun_on_an_unchanged_dataset_computes_nothing(ds: Path) -> None:
    writer = _cache(ds)
    manifest = (writer.cache_dir / MANIFEST_FILE).read_bytes()
    again = VectorWriter(ds, _components(ds), FIELDS, name="mpn", fsync=False)
    plan = again.plan()
    assert plan.summary() == "0 of 4 shards to compute (4 reused)" and plan.manifest_current
    again.write_manifest()
    assert (writer.cache_dir / MANIFEST_FILE).read_bytes() == manifest      # kept as it was


def test_rerun_after_more_episodes_computes_only_new_and_changed_shards(ds: Path, tmp_path: Path) -> None:
    old = _cache(ds)
    old_keys = {s: _shard_keys(ds, s) for s in old.components["shards"]}
    (ds / "index.json").unlink()
    _write_dataset(ds, {"ep0": 6, "ep1": 5, "ep2": 3, "ep3": 6})      # ep3 fills train-000003, adds 000004
    comps = _components(ds)
    changed = [s for s in comps["shards"] if old.components["shards"].get(s) != comps["shards"][s]]
    assert changed == ["shards/train-000003.tar", "shards/train-000004.tar"]
    with pytest.raises(StaleCacheError, match="shard train-000003 changed since caching; "
                                              "shard train-000004 added since caching"):
        VectorStore(old.cache_dir, comps)
    writer = VectorWriter(ds, comps, FIELDS, name="mpn", fsync=False)
    assert writer.cache_dir == old.cache_dir                           # same directory: shards not in its name
    plan = writer.plan()
    assert list(plan.compute) == changed and plan.summary() == "2 of 5 shards to compute (3 reused)"
    kept = {s: (writer.cache_dir / f"{Path(s).stem}.latent_t.npy").stat().st_mtime_ns for s in plan.reuse}
    _fill(writer, ds)
    writer.write_manifest()
    assert all((writer.cache_dir / f"{Path(s).stem}.latent_t.npy").stat().st_mtime_ns == t for s, t in kept.items())
    store = VectorStore(writer.cache_dir, comps)
    keys = [k for s in comps["shards"] for k in _shard_keys(ds, s)]
    assert len(store) == 20
    assert np.array_equal(store.get(keys, "latent_t"), _vectors(keys, "latent_t").astype(np.float16))
    assert old_keys["shards/train-000000.tar"] == _shard_keys(ds, "shards/train-000000.tar")


def test_removed_shard_files_are_deleted_and_foreign_files_kept(ds: Path) -> None:
    writer = _cache(ds)
    mine = writer.cache_dir / "notes.txt"
    mine.write_text("mine")
    comps = _components(ds)
    comps["shards"].pop("shards/train-000003.tar")
    w2 = VectorWriter(ds, comps, FIELDS, name="mpn", fsync=False)
    assert w2.plan().compute == ()
    w2.write_manifest()
    assert not list(writer.cache_dir.glob("train-000003.*")) and mine.read_text() == "mine"
    assert len(VectorStore(writer.cache_dir, comps)) == 14 - 2


def _killed_mid_shard(ds: str, comps: dict[str, Any]) -> None:
    writer = VectorWriter(Path(ds), comps, FIELDS, name="mpn", fsync=False)
    shards = list(comps["shards"])
    _fill(writer, Path(ds), shards[:1])
    keys = _shard_keys(Path(ds), shards[1])
    w = writer.open_shard(shards[1])
    w.add(keys[:2], {f: _vectors(keys[:2], f) for f in FIELDS})
    os.kill(os.getpid(), signal.SIGKILL)                               # mid-shard, nothing flushed or renamed


def test_killed_run_leaves_no_half_written_file_and_the_rerun_continues(ds: Path) -> None:
    comps = _components(ds)
    proc = mp.get_context("fork").Process(target=_killed_mid_shard, args=(str(ds), comps))
    proc.start()
    proc.join(30)
    assert proc.exitcode == -signal.SIGKILL
    cache_dir = default_cache_dir(ds, "mpn", comps)
    finals = sorted(p.name for p in cache_dir.iterdir() if not p.name.endswith(PARTIAL_SUFFIX))
    assert finals == ["cache.json", "train-000000.keys.json", "train-000000.latent_t.npy", "train-000000.latent_t1.npy"]
    assert sorted(p.name for p in cache_dir.glob("*.partial")) == [f"train-000001.latent_t.npy.{proc.pid}.partial",
                                                                   f"train-000001.latent_t1.npy.{proc.pid}.partial"]
    with pytest.raises(InputNotFoundError, match="no manifest, caching did not finish"):
        VectorStore(cache_dir, comps)
    writer = VectorWriter(ds, comps, FIELDS, name="mpn", fsync=False)
    with pytest.raises(CacheCorruptError, match=r"cannot write manifest.json: 3 of 4 shard\(s\) not computed "
                                                r"\(train-000001, train-000002, train-000003\)"):
        writer.write_manifest()
    plan = writer.plan()
    assert plan.summary() == "3 of 4 shards to compute (1 reused)"
    _fill(writer, ds)
    writer.write_manifest()
    assert not list(cache_dir.glob("*.partial"))
    assert len(VectorStore(cache_dir, comps)) == 14


@settings(max_examples=40)
@given(n=st.integers(0, 30), parts=st.integers(1, 7))
def test_assign_shards_is_disjoint_and_complete(n: int, parts: int) -> None:
    shards = [f"shards/train-{i:06d}.tar" for i in range(n)]
    got = [assign_shards(shards, p, parts) for p in range(parts)]
    assert sorted(s for g in got for s in g) == shards
    assert max(map(len, got)) - min(map(len, got)) <= 1
    assert got == [assign_shards(shards, p, parts) for p in range(parts)]


def test_parallel_parts_write_disjoint_shards_then_one_manifest(ds: Path) -> None:
    comps = _components(ds)
    writers = [VectorWriter(ds, comps, FIELDS, name="mpn", fsync=False) for _ in range(3)]   # 3 "ranks"
    plans = [w.plan() for w in writers]                                 # all plan before any writes
    for part, (w, plan) in enumerate(zip(writers, plans)):
        _fill(w, ds, assign_shards(plan.compute, part, 3))
    writers[0].write_manifest()
    assert len(VectorStore(writers[0].cache_dir, comps)) == 14


# ---- bad input ------------------------------------------------------------------------------------

def test_cache_of_another_dataset_is_refused(ds: Path, tmp_path: Path) -> None:
    writer = _cache(ds)
    other = _write_dataset(tmp_path / "other", {"ep0": 6, "ep1": 5, "ep2": 3}, salt="x")
    with pytest.raises(StaleCacheError, match=r"stale cache: the cache was made from another dataset \(none of its "
                                              r"4 shard\(s\) is among this dataset's 4\)"):
        VectorStore(writer.cache_dir, _components(other))


def test_missing_cache_file_is_named(ds: Path) -> None:
    writer = _cache(ds)
    (writer.cache_dir / "train-000002.latent_t1.npy").unlink()
    with pytest.raises(CacheCorruptError, match=r"train-000002.latent_t1.npy: missing \(listed in manifest.json with "
                                                r"4 rows\)"):
        VectorStore(writer.cache_dir, writer.components)


def test_truncated_cache_file_is_named(ds: Path) -> None:
    writer = _cache(ds)
    path = writer.cache_dir / "train-000001.latent_t.npy"
    size = path.stat().st_size
    os.truncate(path, size - 10)
    with pytest.raises(CacheCorruptError, match=rf"train-000001.latent_t.npy: truncated: {size - 10} of {size} bytes"):
        VectorStore(writer.cache_dir, writer.components)
    rerun = VectorWriter(ds, writer.components, FIELDS, name="mpn", fsync=False)
    assert rerun.plan().compute == ("shards/train-000001.tar",)         # a truncated file is recomputed
    with pytest.raises(CacheCorruptError, match=r"cannot write manifest.json: 1 of 4 shard\(s\) not computed "
                                                r"\(train-000001\)"):
        rerun.write_manifest(rehash=True)


def test_damaged_files_and_edited_manifest_are_refused(ds: Path) -> None:
    writer = _cache(ds)
    path = writer.cache_dir / "train-000000.latent_t.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF                                                    # same size, other bytes
    path.write_bytes(bytes(data))
    with pytest.raises(CacheCorruptError, match="train-000000.latent_t.npy: sha256 .* differs from manifest.json"):
        VectorStore(writer.cache_dir, writer.components)               # sizes match: opening re-hashes anyway
    with pytest.raises(CacheCorruptError, match="train-000000.latent_t.npy: differs from the record written with it"):
        VectorWriter(ds, writer.components, FIELDS, name="mpn", fsync=False).write_manifest(rehash=True)
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))                                       # back as cached
    keys = writer.cache_dir / "train-000003.keys.json"
    keys.write_text(keys.read_text().replace("ep2_000001", "ep2_00000X"))
    with pytest.raises(CacheCorruptError, match="train-000003.keys.json: sha256 .*differs from manifest.json"):
        VectorStore(writer.cache_dir, writer.components)
    m = json.loads((writer.cache_dir / MANIFEST_FILE).read_text())
    m["components"]["weights"] = "0" * 64
    (writer.cache_dir / MANIFEST_FILE).write_text(json.dumps(m))
    with pytest.raises(CacheCorruptError, match="is not the key of its own components.*manifest was edited"):
        read_manifest(writer.cache_dir)
    (writer.cache_dir / MANIFEST_FILE).write_text('{"format": "datakit-vect')
    with pytest.raises(CacheCorruptError,
                       match=r"manifest.json: not valid JSON .*\(the cache manifest\); truncated or edited"):
        read_manifest(writer.cache_dir)
    with pytest.raises(InputNotFoundError, match="no manifest, no such cache directory"):
        read_manifest(writer.cache_dir.parent / "absent")


def test_writer_checks_keys_shapes_and_values(ds: Path) -> None:
    writer = VectorWriter(ds, _components(ds), FIELDS, name="mpn", fsync=False)
    shard = "shards/train-000000.tar"
    keys = _shard_keys(ds, shard)
    ok = {f: _vectors(keys, f) for f in FIELDS}
    with pytest.raises(SchemaError, match=r"row 0 must be sample 'ep0_000000' \(the order of "
                                          r"train-000000.offsets.json\), got 'ep0_000001'"):
        writer.write(shard, keys[1:] + keys[:1], ok)
    with pytest.raises(SchemaError, match=r"field latent_t: expected shape \(4, 8\), got \(4, 7\)"):
        writer.write(shard, keys, {**ok, "latent_t": ok["latent_t"][:, :7]})
    with pytest.raises(SchemaError, match="vectors of field.s. latent_t1 missing"):
        writer.write(shard, keys, {"latent_t": ok["latent_t"]})
    bad = ok["latent_t"].copy()
    bad[2, 0] = 1e5                                                     # beyond fp16's ±65504
    with pytest.raises(SchemaError, match="sample 'ep0_000002' is not finite in fp16"):
        writer.write(shard, keys, {**ok, "latent_t": bad})
    with pytest.raises(SchemaError, match="2 of 4 rows written"):
        with writer.open_shard(shard) as w:
            w.add(keys[:2], {f: v[:2] for f, v in ok.items()})
    assert not list(writer.cache_dir.glob("*.partial")) and not list(writer.cache_dir.glob("*.npy"))
    with pytest.raises(ConfigError, match="not among the shards of the cache key"):
        writer.open_shard("shards/val-000000.tar")


def test_writer_refuses_foreign_places(ds: Path, tmp_path: Path) -> None:
    comps = _components(ds)
    with pytest.raises(ConfigError, match="the cache directory .* lies inside the dataset"):
        VectorWriter(ds, comps, FIELDS, cache_dir=ds / "shards" / "mine")
    user = tmp_path / "user"
    user.mkdir()
    (user / "thesis.tex").write_text("x")
    with pytest.raises(OutputNotWritableError, match=r"refusing to write a cache there: it holds 1 file\(s\) datakit "
                                                     r"did not write .*thesis.tex"):
        VectorWriter(ds, comps, FIELDS, cache_dir=user)
    there = tmp_path / "cache"
    VectorWriter(ds, comps, FIELDS, cache_dir=there)
    with pytest.raises(OutputNotWritableError, match="holds another cache .checkpoint weights differ"):
        VectorWriter(ds, {**comps, "weights": "1" * 64}, FIELDS, cache_dir=there)
    with pytest.raises(ConfigError, match="fields: expected"):
        VectorWriter(ds, comps, {"latent.t": 8}, cache_dir=there)


# ---- verify tolerance -------------------------------------------------------------------------------

@settings(max_examples=50)
@given(st.lists(st.floats(-6e4, 6e4, allow_nan=False, width=32), min_size=1, max_size=64))
def test_fp16_storage_is_within_its_tolerance(values: list[float]) -> None:
    x = np.asarray(values, np.float32).reshape(1, -1)
    assert compare_vectors(x.astype(np.float16), x, "fp16").ok
    assert compare_vectors(x, x, "fp32").ok


def test_check_vectors_names_the_samples_beyond_tolerance() -> None:
    rtol, atol = tolerance("fp16")
    x = np.random.default_rng(0).normal(size=(5, D)).astype(np.float32)
    y = x.copy()
    y[3, 1] += 10 * (atol + rtol * abs(x[3, 1]))
    y[4, 0] = np.nan
    cmp = compare_vectors(y, x, "fp16")
    assert cmp.bad == (3, 4) and not cmp.ok
    with pytest.raises(CacheCorruptError, match=r"mpn: latent_t: 2 of 5 verified samples differ from their "
                                                r"recomputation beyond the fp16 tolerance .*'k3', 'k4'"):
        check_vectors(y, x, "fp16", [f"k{i}" for i in range(5)], "mpn: latent_t")
    assert check_vectors(x.astype(np.float16), x, "fp16", ["k"] * 5, "mpn").ok
    with pytest.raises(ConfigError, match="dtype must be one of fp16, fp32"):
        tolerance("int8")
