"""Benchmark of the embedding cache's data layer (``datakit.store.vectors``); prints one JSON object.

On synthetic data (``datakit synth`` + ingest, four 256×256 cameras + segmentation logged; default
8 episodes × 250 frames, shards of ``--shard-samples`` samples so that a shuffled batch touches many
shard files, as it does at 1,000 samples per shard on a dataset of a million frames), two fp16
caches are written beside the shards: ``mpn`` with fields ``latent_t`` and ``latent_t1`` and
``dpn`` with ``delta``, 128 floats each (random vectors: the store does not care what they mean).

- ``side_data_ratio[config]``: loader samples/s with the three cached fields of the two stores
  attached (``Loader(cfg, side=...)``) over the same loader without them, 2 workers, whole epochs
  after the first for at least ``--seconds``, interleaved best of ``--repeats`` (target ≥ 0.95).
  ``images``: the policy preset reading images (front camera, gray 128², ``history`` 4,
  waypoint/branch/speed/ego-state targets);
  ``vectors_only``: the same without images (a frozen BRN: cached vectors and targets only), where
  side data is the largest share of the work. ``cpu_side_data_ratio`` is the same in CPU time of
  the process tree (less disturbed by other jobs; ``load_average`` is reported beside it).
  ``ratio_to_trivial_side``: the same loader with the caches over the same loader with stores that
  look nothing up (``ZeroSide``, zeros of the same shape): what the store itself costs, apart from
  the loader's own work of joining side data (building B·L keys per batch, reshaping, sending the
  arrays from the worker).
- ``get_cpu_us_per_batch``: CPU µs, in process, warm, over the loader's own shuffled batches, of
  ``get`` with one batch's B·L keys: ``all_fields`` the three fields in turn as the loader asks
  them (one key lookup, shared by the two stores), and each field alone with a fresh lookup.
- ``bytes_per_sample[cache]``: the vector files' bytes per sample (header included) and the keys
  sidecars' bytes per sample.
- ``write_s``, ``manifest_s``; ``rerun``: a second caching run on the unchanged dataset (its plan
  summary and seconds, plan + manifest); ``open_s``: opening each store (index of every key).

``--quick`` (< 1 min once ``--data`` holds the generated data) uses 4 episodes × 150 frames and
2 repeats. Usage: ``.venv/bin/python bench/cache.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import psutil

from datakit.ingest import IngestConfig, ingest
from datakit.load.config import LoaderConfig
from datakit.load.loader import Loader
from datakit.load.preprocess import Preprocess
from datakit.schema import CAMERAS, T
from datakit.store.cachekey import dataset_shards, hash_arrays, make_components, preprocess_component
from datakit.store.index import load_index
from datakit.store.shards import load_offsets
from datakit.store.vectors import MANIFEST_FILE, VectorStore, open_cache
from datakit.store.vectorwriter import VectorWriter
from datakit.synth import SynthConfig, synthesize

BATCH, HISTORY, SIZE, DIM = 64, 4, 128, 128
TARGETS = (T.WAYPOINTS, T.WAYPOINTS_VALID, T.BRANCH, T.SPEED, T.EGO_STATE)
CACHES = {"mpn": ("latent_t", "latent_t1"), "dpn": ("delta",)}


def _ensure_data(base: Path, episodes: int, frames: int, shard_samples: int) -> Path:
    tag = base / f"e{episodes}-f{frames}-n{shard_samples}"
    raw, ds = tag / "raw", tag / "ds"
    if not (ds / "index.json").exists():
        shutil.rmtree(tag, ignore_errors=True)
        synthesize(SynthConfig(out=raw, episodes=episodes, frames=frames, size=256, workers=2))
        ingest(IngestConfig(raw=raw, out=ds, workers=2, shard_samples=shard_samples, val_fraction=0.0, fsync=False))
    return ds


def _loader_cfg(ds: Path, images: bool, workers: int) -> LoaderConfig:
    return LoaderConfig(dataset=str(ds), cameras=(CAMERAS[0],) if images else (),
                        preprocess=Preprocess(color="gray", resize=(SIZE, SIZE)), history=HISTORY,
                        targets=TARGETS, batch_size=BATCH, workers=workers, seed=1)


def _components(ds: Path, network: str) -> dict[str, Any]:
    pre = Preprocess(color="gray", resize=(SIZE, SIZE))
    return make_components(network={"class": network, "config": {"latent": DIM}},
                           weights=hash_arrays({"w": np.arange(DIM, dtype=np.float32)}),
                           preprocess=preprocess_component(pre.fingerprint(), pre.to_dict()),
                           window={"history": HISTORY, "frame_skip": 1}, dtype="fp16",
                           shards=dataset_shards(load_index(ds)))


def write_caches(ds: Path) -> dict[str, Any]:
    """Write both caches from scratch (random vectors); seconds of the shard files and of the manifests."""
    shutil.rmtree(ds / "cache", ignore_errors=True)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    writers = {}
    for name, fields in CACHES.items():
        w = writers[name] = VectorWriter(ds, _components(ds, name), {f: DIM for f in fields}, name=name, fsync=False)
        for shard in w.plan().compute:
            keys = [s["key"] for s in load_offsets(ds / shard)]
            w.write(shard, keys, {f: rng.normal(size=(len(keys), DIM)).astype(np.float32) for f in fields})
    t1 = time.perf_counter()
    for w in writers.values():
        w.write_manifest()
    t2 = time.perf_counter()
    return {"write_s": round(t1 - t0, 3), "manifest_s": round(t2 - t1, 3)}


def rerun(ds: Path) -> dict[str, Any]:
    """A caching run on the unchanged dataset: plan (nothing to compute) and manifest (kept)."""
    t0 = time.perf_counter()
    summaries = {}
    for name, fields in CACHES.items():
        w = VectorWriter(ds, _components(ds, name), {f: DIM for f in fields}, name=name, fsync=False)
        plan = w.plan()
        summaries[name] = plan.summary()
        w.write_manifest()
    return {"plans": summaries, "seconds": round(time.perf_counter() - t0, 3)}


def _stores(ds: Path) -> tuple[dict[str, VectorStore], float]:
    t0 = time.perf_counter()
    stores = {name: open_cache(ds, name, _components(ds, name)) for name in CACHES}
    return stores, (time.perf_counter() - t0) / len(stores)


def _side(stores: Mapping[str, VectorStore]) -> dict[str, Any]:
    return {f"{name}_{field}": stores[name].side(field) for name, fields in CACHES.items() for field in fields}


class ZeroSide:
    """A side store that looks nothing up: the loader's own cost of joining side data (keys, arrays, transfer)."""

    def get(self, keys: Any) -> np.ndarray:
        return np.zeros((len(keys), DIM), np.float16)


def _tree_cpu() -> float:
    me = psutil.Process()
    return sum(t.user + t.system for t in [me.cpu_times()] + [c.cpu_times() for c in me.children(recursive=True)])


def loader_rate(ds: Path, images: bool, side: Mapping[str, Any] | None, seconds: float) -> tuple[float, float]:
    """Samples/s and CPU ms per sample over whole epochs after the first (persistent workers: the
    steady rate of training), at least two of them and at least ``seconds`` long."""
    n = epochs = 0
    with Loader(_loader_cfg(ds, images, workers=2), side=side) as loader:
        sum(len(b["key"]) for b in loader)                       # first epoch: worker start, maps opened
        t0, c0 = time.perf_counter(), _tree_cpu()
        while epochs < 2 or time.perf_counter() - t0 < seconds:
            n += sum(len(b["key"]) for b in loader)
            epochs += 1
        return n / (time.perf_counter() - t0), (_tree_cpu() - c0) / n * 1e3


def get_us(ds: Path, stores: Mapping[str, VectorStore]) -> dict[str, float]:
    """CPU µs per batch of ``get`` with the B·L keys of the loader's own batches (warm)."""
    batches = [[f"{k.rsplit('_', 1)[0]}_{int(f):06d}" for k, row in zip(b["key"], b["frame"].tolist()) for f in row]
               for b in Loader(_loader_cfg(ds, images=False, workers=0))]
    side = _side(stores)

    def cpu_us(calls: Any, rounds: int = 20) -> float:
        calls()                                        # warm: maps open, pages in cache
        t0 = time.process_time()
        for _ in range(rounds):
            calls()
        return round((time.process_time() - t0) / rounds / len(batches) * 1e6, 1)

    out = {"all_fields": cpu_us(lambda: [s.get(k) for keys in batches for k in [list(keys)] for s in side.values()])}
    for name, s in side.items():
        out[name] = cpu_us(lambda s=s: [s.get(list(keys)) for keys in batches])
    return out


def bytes_per_sample(ds: Path, stores: Mapping[str, VectorStore]) -> dict[str, dict[str, float]]:
    out = {}
    for name, store in stores.items():
        m = json.loads((store.cache_dir / MANIFEST_FILE).read_text())
        vec = sum(f["bytes"] for f in m["files"] if f["field"] is not None)
        keys = sum(f["bytes"] for f in m["files"] if f["field"] is None)
        out[name] = {"vectors": round(vec / m["rows"], 1), "keys": round(keys / m["rows"], 1),
                     "fields": len(m["fields"]), "dim": DIM, "dtype": m["dtype"]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 episodes × 150 frames, 2 repeats")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--frames", type=int, default=250, help="frames per episode")
    ap.add_argument("--shard-samples", type=int, default=32, help="samples per shard of the generated dataset")
    ap.add_argument("--data", type=Path, default=Path("/tmp/datakit-bench-cache"))
    ap.add_argument("--repeats", type=int, default=3, help="interleaved runs per measurement (best kept)")
    ap.add_argument("--seconds", type=float, default=3.0, help="least time of each measured run")
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.frames, args.repeats, args.seconds = 4, 150, 2, 1.0
    t_start = time.perf_counter()
    load_before = os.getloadavg()[0]
    ds = _ensure_data(args.data, args.episodes, args.frames, args.shard_samples)
    written = write_caches(ds)
    again = rerun(ds)
    stores, open_s = _stores(ds)
    side = _side(stores)

    configs = {"images": True, "vectors_only": False}
    zero = {name: ZeroSide() for name in side}
    contenders = {"without": None, "with": side, "trivial_side": zero}
    rate = {c: {k: 0.0 for k in contenders} for c in configs}
    cpu = {c: {k: math.inf for k in contenders} for c in configs}
    for _ in range(args.repeats):                      # interleaved: the contenders see the same machine
        for c, images in configs.items():
            for label, s in contenders.items():
                r, ms = loader_rate(ds, images, s, args.seconds)
                rate[c][label], cpu[c][label] = max(rate[c][label], r), min(cpu[c][label], ms)
    result = {
        "frames": load_index(ds)["frames_ingested"], "shards": len(load_index(ds)["shards"]),
        "batch": BATCH, "history": HISTORY, "workers": 2, "stores": {n: list(f) for n, f in CACHES.items()},
        "side_data_ratio": {c: round(rate[c]["with"] / rate[c]["without"], 3) for c in configs},
        "cpu_side_data_ratio": {c: round(cpu[c]["without"] / cpu[c]["with"], 3) for c in configs},
        "ratio_to_trivial_side": {c: round(rate[c]["with"] / rate[c]["trivial_side"], 3) for c in configs},
        "cpu_ratio_to_trivial_side": {c: round(cpu[c]["trivial_side"] / cpu[c]["with"], 3) for c in configs},
        "loader_sps": {c: {k: round(v, 1) for k, v in rate[c].items()} for c in configs},
        "cpu_ms_per_sample": {c: {k: round(v, 3) for k, v in cpu[c].items()} for c in configs},
        "get_cpu_us_per_batch": get_us(ds, stores),
        "bytes_per_sample": bytes_per_sample(ds, stores),
        **written, "rerun": again, "open_s": round(open_s, 3),
        "load_average": {"start": round(load_before, 2), "end": round(os.getloadavg()[0], 2)},
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
