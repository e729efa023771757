"""The cache's Ray scenarios, run inside the session's one Ray cluster by tests/raysession.py: a pool of two
actors writes the cache a local run writes, and an actor killed during its shard loses only that shard."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def _same_vectors(a: Path, b: Path, components: dict) -> bool:
    from datakit.vectors import VectorStore, check_vectors

    one, two = VectorStore(a, components), VectorStore(b, components)
    keys = one.sample_keys(len(one))
    if one.key != two.key or set(keys) != set(two.sample_keys(len(two))):
        return False
    for f in one.fields:
        check_vectors(two.get(keys, f), one.get(keys, f).astype("float32"), "fp16", keys, str(b))
    return True


def cache_scenarios(tmp: Path) -> dict[str, Any]:
    from datakit.store.index import load_index
    from pipelines.cache import CacheConfig, expected_components, load_frozen, run
    from pipelines.cache.rayactors import RayCacheOptions
    from pipelines.cache.run import run_with_ray
    from pipelines.train.dpn import TrainDPNConfig, run as run_dpn
    from tests.pipelines.conftest import apn_options, make_tiny_dataset

    dataset = make_tiny_dataset(tmp / "tiny", episodes=2, frames=20)
    run_dpn(TrainDPNConfig(train=apn_options(dataset, tmp / "dpn", max_steps=1), samples=0))
    base = dict(dataset=str(dataset), model="dpn", checkpoint=str(tmp / "dpn"), fsync=False, loader_workers=0,
                threads=1)
    local = run(CacheConfig(out=str(tmp / "local"), **base))
    on_ray = run(CacheConfig(out=str(tmp / "ray"), engine="ray", actors=2, **base))
    net = load_frozen("dpn", str(tmp / "dpn"))
    components = expected_components(net, net.preprocess, "fp16", load_index(dataset))
    faults = tmp / "faults"
    faults.mkdir()
    killed = run_with_ray(CacheConfig(out=str(tmp / "killed"), actors=2, **base),
                          options=RayCacheOptions(faults={0: "crash"}, fault_dir=str(faults)))
    return {"shards": local.shards, "ray": {"computed": on_ray.computed, "manifest": on_ray.manifest,
                                            "processes": on_ray.processes,
                                            "same": _same_vectors(tmp / "local", tmp / "ray", components)},
            "killed": {"computed": killed.computed, "manifest": killed.manifest,
                       "marker": (faults / "actor-0").exists(),
                       "same": _same_vectors(tmp / "local", tmp / "killed", components)}}
