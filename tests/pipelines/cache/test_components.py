"""The expected key of a cache, computed by one function for the writer and every reader: a stale cache is
refused for each component, naming what changed; the ensemble's own sub-networks give the same key."""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from datakit.errors import CheckpointError, InputNotFoundError, StaleCacheError
from datakit.store.index import load_index
from datakit.vectors.key import cache_key
from datakit.vectors.store import VectorStore, read_manifest
from pipelines.cache import expected_components, frozen_from_ensemble, load_frozen, open_frozen_cache, window_component
from pipelines.common.adapter import gray
from tests.pipelines.conftest import APN_SIZE, PolicySources


def _open(src: PolicySources, net, pre=None, dtype="fp16", index=None):
    return open_frozen_cache(src.dataset, net.model, pre or gray(APN_SIZE), dtype, index or load_index(src.dataset),
                             net=net)


def test_the_reader_finds_the_cache_from_its_manifest_and_rehashes_the_checkpoint(policy_sources) -> None:
    src = policy_sources
    index = load_index(src.dataset)
    store, net = open_frozen_cache(src.dataset, "mpn", gray(APN_SIZE), "fp16", index)   # nothing named: found
    assert store.cache_dir == src.mpn_cache and net.run == str(src.mpn.resolve())
    assert (net.history, net.frame_skip, net.size) == (2, 2, APN_SIZE)
    assert window_component(net) == {"history": 2, "frame_skip": 2, "future": 0, "pad_history": "repeat-first"}
    m = read_manifest(src.mpn_cache)
    assert m["key"] == cache_key(expected_components(net, gray(APN_SIZE), "fp16", index)) == store.key
    assert m["info"] == {"model": "mpn", "run": net.run, "which": "best", "step": 2}
    assert set(m["fields"]) == {"latent_t", "latent_next"}
    for how in (dict(run=src.mpn), dict(cache_dir=src.mpn_cache), dict(run=src.mpn, cache_dir=src.mpn_cache)):
        assert open_frozen_cache(src.dataset, "mpn", gray(APN_SIZE), "fp16", index, **how)[0].key == store.key


def _perturbed(net):
    module = copy.deepcopy(net.module)
    with torch.no_grad():
        next(module.parameters()).add_(1e-3)
    return dataclasses.replace(net, module=module)


def _other_config(net):
    module = copy.deepcopy(net.module)
    module.cfg = dataclasses.replace(module.cfg, latent_weight=0.5)
    return dataclasses.replace(net, module=module)


@pytest.mark.parametrize(("change", "message"), [
    ("weights", "stale cache.*checkpoint weights differ"),
    ("network", r"network: config.latent_weight 0.0 → 0.5"),
    ("preprocess", r"preprocessing: resize \[32, 32\] → \[16, 16\]"),
    ("decoder", r"preprocessing: decoder opencv-imdecode [0-9.]+ → a-gpu-decoder 1\.0"),
    ("window", r"window: history 2 → 3"),
    ("frame_skip", r"window: frame_skip 2 → 1"),
    ("dtype", r"dtype fp16 → fp32"),
    ("shard", r"shard train-000001 changed since caching"),
    ("added", r"shard train-000009 added since caching"),
    ("dataset", r"the cache was made from another dataset \(none of its 6 shard\(s\) is among this dataset's 6\)"),
    ("format", r"cache format version 1 → 2"),
])
def test_a_stale_cache_is_refused_naming_the_component(policy_sources, change: str, message: str,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    src = policy_sources
    if change == "decoder":      # a cache made from another decoder's pixels does not pass the key check
        import pipelines.cache.components as components
        from datakit.load import preprocess

        for module in (components, preprocess):
            monkeypatch.setattr(module, "decoder_identity", lambda: "a-gpu-decoder 1.0")
    net = load_frozen("mpn", src.mpn)
    index, pre, dtype = load_index(src.dataset), gray(APN_SIZE), "fp16"
    if change == "weights":
        net = _perturbed(net)
    elif change == "network":
        net = _other_config(net)
    elif change == "preprocess":
        pre = gray(16)
    elif change == "window":
        net = dataclasses.replace(net, history=3)
    elif change == "frame_skip":
        net = dataclasses.replace(net, frame_skip=1)
    elif change == "dtype":
        dtype = "fp32"
    elif change in ("shard", "added", "dataset"):
        index = json.loads(json.dumps(index))
        for s in index["shards"]:
            if change == "dataset" or s["path"].endswith("train-000001.tar"):
                s["sha256"] = s["sha256"][::-1]
        if change == "added":
            index["shards"].append({**index["shards"][0], "path": "shards/train-000009.tar"})
    if change == "format":
        expected = {**expected_components(net, pre, dtype, index), "format_version": 2}
        with pytest.raises(StaleCacheError, match=message):
            VectorStore(src.mpn_cache, expected)
        return
    with pytest.raises(StaleCacheError, match=message):
        open_frozen_cache(src.dataset, "mpn", pre, dtype, index, net=net)
    with pytest.raises(StaleCacheError, match=message):          # an explicit cache directory: the same refusal
        open_frozen_cache(src.dataset, "mpn", pre, dtype, index, net=net, cache_dir=src.mpn_cache)


def test_a_policy_s_own_sub_networks_give_the_key_of_the_caches_it_was_trained_on(policy_sources, policy_run) -> None:
    from pipelines.common.checkpoint import load_network

    src = policy_sources
    name, ens, stage_cfg = load_network(policy_run)
    index = load_index(src.dataset)
    for model, cache in (("mpn", src.mpn_cache), ("dpn", src.dpn_cache)):
        net = frozen_from_ensemble(ens, stage_cfg, model, run=str(policy_run))
        store, _ = open_frozen_cache(src.dataset, model, gray(APN_SIZE), "fp16", index, net=net)
        assert store.cache_dir == cache and stage_cfg["sources"][model]["cache_key"] == store.key


def test_wrong_network_and_no_cache_are_named(policy_sources, tmp_path: Path) -> None:
    src = policy_sources
    with pytest.raises(CheckpointError, match="holds a dpn network; --model mpn needs a train-mpn run"):
        load_frozen("mpn", src.dpn)
    with pytest.raises(CheckpointError, match="holds a mpn network; --model brn needs a train-apn --combo brn run"):
        load_frozen("brn", src.mpn)
    # A copy without caches: the shared dataset gains a brn cache when another test's brn_run fixture runs first
    # (found by running the suite in random order).
    bare = tmp_path / "bare"
    shutil.copytree(src.dataset, bare, ignore=shutil.ignore_patterns("cache"))
    with pytest.raises(InputNotFoundError, match="no brn cache; create it with datakit cache-embeddings"):
        open_frozen_cache(bare, "brn", gray(APN_SIZE), "fp16", load_index(bare))
