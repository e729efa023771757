"""Benchmark of the embedding cache: the caching stage, train-apn with and without caches, the data layer.

Prints one JSON object. On synthetic data (``datakit synth`` + ingest, four 256×256 cameras +
segmentation logged; default 8 episodes × 250 frames, a quarter of the episodes in ``val``, shards
of ``--shard-samples`` samples so that a shuffled batch touches many shard files, as it does at 1,000
samples per shard on a dataset of a million frames). One torch thread per process throughout.

The stage, at each ``--sizes`` px (default 64 and 128), with the paper's networks
(MPN history 4, DPN, BRN 2048 wide) whose runs are made with one training step (the speed depends
on the shapes only):

- ``cache_ratio_to_forward[size][model]``: ``datakit cache-embeddings`` samples/s (the whole run:
  network load, plan, one loader worker decoding, forward, fp16 files, manifest) over the bare
  forward pass of the same frozen network on tensors already in memory, batch 64 (target ≥ 0.85);
  ``steady_ratio_to_forward`` the same between the first and the last shard written (no start-up;
  shards of 200 samples); ``cpu_ratio_to_forward`` in CPU time of the caching process (its decoder
  runs beside it), which other jobs disturb less. ``cache_sps`` has the rates, and ``decode_sps``
  the caching loader alone: a network cheaper than decoding its input cannot reach its bare rate.
- ``cached_vs_images_frozen_brn[size]``: train-apn steps/s with ``--freeze-brn`` (merge + APN on
  the cached ℓ_t, ℓ_{t+1}, δ_t, η_t: no image read) over the same model running the MPN, DPN and
  BRN forward on the images every step (target ≥ 20).
- ``ensemble_overhead[size]``: train-apn step time of MPN+DPN+BRN over BRN alone (both train the
  BRN on the images), ``cached`` with the MPN/DPN vectors from their caches (target ≤ 1.15) and
  ``images`` with the MPN and DPN run on the images every step.
  Training rates: batch ``--batch`` (32), one loader worker, ``--steps`` timed steps after the first
  (``--fast-steps`` on vectors only), from the loop's own per-step callback (validation and the final
  checkpoint are outside), the five settings interleaved, best of ``--repeats``.
- ``stage_bytes_per_sample[size][model]``: bytes per sample of each cache's files (vectors with
  their ``.npy`` headers; ``keys``: the keys sidecars).

The data layer (``datakit.vectors.store``; random vectors, the store does not care what they mean),
two fp16 caches ``mpn`` (``latent_t``, ``latent_t1``) and ``dpn`` (``delta``), D = 128:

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

Checking cache contents on read (issue 20 §2: every listed file re-hashed against the manifest's sha256 when a
store opens), at the tiny preset's sizes (``pipelines.study.presets``: 16 episodes × 200 frames at 64 px, MPN
window 3 frames 2 apart, narrow BRN, batch 64, its grid's frozen BRN), with the three caches train-apn opens
(``mpn``, ``dpn``, ``brn``, fp16, from one-step runs: only the shapes matter):

- ``verify.open_verify_s``: re-hashing every file of the three caches (best of ``--repeats``, warm page cache
  as in training); ``verify.open_s``: opening them as train-apn does (index + hashing);
- ``verify.epoch_s``: one train-apn epoch (the training loop's own ``train_s``: validation excluded) of
  MPN+DPN+BRN conv with the preset's frozen BRN (vectors only, the fastest epoch) and with the BRN trained on
  the images;
- ``verify.open_verify_share_of_epoch``: ``open_verify_s`` over each epoch (target ≤ 0.05).

``--quick`` (a few minutes once ``--data`` holds the generated data) uses 4 episodes × 150 frames,
64 px only, fewer training steps and 2 repeats (and 4 of the preset's 16 episodes for ``verify``).
``--only stage|data|verify`` runs one part. Usage: ``.venv/bin/python bench/cache.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

# run as a script, this file's folder comes first on sys.path and bench/models.py would shadow models/
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import numpy as np  # noqa: E402
import psutil  # noqa: E402
import torch  # noqa: E402

from datakit.ingest import IngestConfig, ingest  # noqa: E402
from datakit.load.config import LoaderConfig  # noqa: E402
from datakit.load.loader import Loader  # noqa: E402
from datakit.load.preprocess import Preprocess  # noqa: E402
from datakit.schema import CAMERAS, T  # noqa: E402
from datakit.store.index import load_index  # noqa: E402
from datakit.store.shards import load_offsets  # noqa: E402
from datakit.synth import SynthConfig, synthesize  # noqa: E402
from datakit.vectors import VectorStore, open_cache  # noqa: E402
from datakit.vectors.key import dataset_shards, hash_arrays, make_components, preprocess_component  # noqa: E402
from datakit.vectors.store import MANIFEST_FILE  # noqa: E402
from datakit.vectors.writer import VectorWriter  # noqa: E402
from pipelines.train.config import TrainConfig  # noqa: E402

BATCH, HISTORY, SIZE, DIM = 64, 4, 128, 128
TARGETS = (T.WAYPOINTS, T.WAYPOINTS_VALID, T.BRANCH, T.SPEED, T.EGO_STATE)
CACHES = {"mpn": ("latent_t", "latent_t1"), "dpn": ("delta",)}


def _ensure_data(base: Path, episodes: int, frames: int, shard_samples: int) -> tuple[Path, Path]:
    """The dataset of the data layer (small shards) and of the stage (``STAGE_SHARD`` samples per shard)."""
    tag = base / f"e{episodes}-f{frames}-v25"
    raw, ds, ds1000 = tag / "raw", tag / f"ds-n{shard_samples}", tag / f"ds-n{STAGE_SHARD}"
    if not (raw / ".done").exists():
        shutil.rmtree(tag, ignore_errors=True)
        synthesize(SynthConfig(out=raw, episodes=episodes, frames=frames, size=256, workers=2))
        (raw / ".done").touch()
    for out, n in ((ds, shard_samples), (ds1000, STAGE_SHARD)):
        if not (out / "index.json").exists():
            ingest(IngestConfig(raw=raw, out=out, workers=2, shard_samples=n, val_fraction=0.25, fsync=False))
    return ds, ds1000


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



# ---- the stage: cache-embeddings and train-apn ------------------------------------------------------

STAGE_BATCH = 64                   # windows per forward pass of cache-embeddings and of the bare forward
STAGE_SHARD = 200                  # samples per shard of the stage's dataset: a few shards even in --quick, so the
#                                    rate between the first and the last shard written (no start-up) is measured
MPN_HISTORY = 4                    # the authors' window


def _runs(ds: Path, size: int, work: Path) -> dict[str, Path]:
    """train-mpn, train-dpn and a BRN-only train-apn run at ``size``, one step each (only the shapes matter)."""
    from pipelines.train.apn import TrainAPNConfig, run as run_apn
    from pipelines.train.dpn import TrainDPNConfig, run as run_dpn
    from pipelines.train.mpn import TrainMPNConfig, run as run_mpn

    def opts(out: Path) -> TrainConfig:
        return TrainConfig(dataset=str(ds), out=str(out), size=size, max_steps=1, batch_size=4, workers=0,
                           threads=1, schedule="constant", val_every=1)

    runs = {m: work / f"{m}{size}" for m in ("mpn", "dpn", "brn")}
    if not (runs["mpn"] / "summary.json").exists():
        run_mpn(TrainMPNConfig(train=opts(runs["mpn"]), history=MPN_HISTORY, samples=0))
    if not (runs["dpn"] / "summary.json").exists():
        run_dpn(TrainDPNConfig(train=opts(runs["dpn"]), samples=0))
    if not (runs["brn"] / "summary.json").exists():
        run_apn(TrainAPNConfig(train=opts(runs["brn"]), combo="brn"))
    return runs


def _bare_forward_sps(net: Any, samples: int, size: int) -> tuple[float, float]:
    """Samples/s and samples per CPU-second of the frozen network's forward alone on batches already in memory."""
    t = net.history
    frames = torch.rand(STAGE_BATCH, t, 1, size, size)                         # (B, T, 1, H, W) in [0, 1]
    ego = torch.randn(STAGE_BATCH, t, 6)                                       # (B, T, S)
    module = net.module

    def step() -> None:
        if net.model == "mpn":
            module.embed(frames, ego)
        elif net.model == "dpn":
            module.embed(frames[:, -1])
        else:
            module(frames[:, -1:].flatten(1, 2))

    with torch.inference_mode():
        step()                                                                 # warm-up
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while n < samples:
            step()
            n += STAGE_BATCH
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def _decode_sps(net: Any, ds: Path) -> float:
    """Samples/s of the caching loader alone (one worker): the windows of every split, decoded, nothing else."""
    from pipelines.cache import loader_config

    n, t0 = 0, time.perf_counter()
    for split in load_index(ds)["splits"]:
        with Loader(loader_config(net, str(ds), split, STAGE_BATCH, workers=1)) as loader:
            n += sum(len(b["key"]) for b in loader)
    return n / (time.perf_counter() - t0)


def cache_stage(ds: Path, runs: Mapping[str, Path], size: int, work: Path) -> dict[str, Any]:
    """cache-embeddings of each network over the dataset against its bare forward pass."""
    from pipelines.cache import CacheConfig, load_frozen, run as run_cache

    out: dict[str, Any] = {}
    for model in ("mpn", "dpn", "brn"):
        where = work / f"cache-{model}{size}"
        shutil.rmtree(where, ignore_errors=True)
        stamps: list[tuple[float, int]] = []
        c0 = time.process_time()
        summary = run_cache(CacheConfig(dataset=str(ds), model=model, checkpoint=str(runs[model]), out=str(where),
                                        batch_size=STAGE_BATCH, threads=1, loader_workers=1, fsync=False),
                            progress=lambda done, total, samples: stamps.append((time.perf_counter(), samples)))  # noqa: B023 - called inside run_cache
        cpu = time.process_time() - c0                  # this process: setup, forward, writing (not the decoder)
        stamps = [s for s in stamps if s[1] > 0]
        steady = (stamps[-1][1] - stamps[0][1]) / max(stamps[-1][0] - stamps[0][0], 1e-9) if len(stamps) > 2 else 0
        net = load_frozen(model, runs[model])
        bare, bare_cpu = _bare_forward_sps(net, summary.samples, size)
        decode = _decode_sps(net, ds)
        out[model] = {"stage_sps": summary.samples_per_s, "steady_sps": round(steady, 1), "bare_sps": round(bare, 1),
                      "decode_sps": round(decode, 1), "ratio": round(summary.samples_per_s / bare, 3),
                      "cpu_ratio": round(summary.samples / cpu / bare_cpu, 3),
                      "steady_ratio": round(steady / bare, 3),
                      "steady_ratio_to_limit": round(steady / min(bare, decode), 3),
                      "samples": summary.samples, "seconds": summary.seconds,
                      "bytes_per_sample": summary.bytes_per_sample, "cache": str(where)}
    return out


def _images_stage(cfg: Any) -> Any:
    """The same policy with every network run on the images each step (what the caches remove)."""
    from pipelines.common.adapter import policy_inputs, policy_loader_config
    from pipelines.train.apn import APNStage

    class ImagesStage(APNStage):
        def check_data(self) -> None:
            super().check_data()                    # resolves the runs and the model (caches opened, unused)
            self.stores = {}

        def loader_config(self, split: str, training: bool) -> LoaderConfig:
            t, w = self.train, self.cfg.sources["window"]
            return policy_loader_config(t.dataset, split, t.size, history=w["history"], frame_skip=w["frame_skip"],
                                        pad_history=True, batch_size=t.batch_size, workers=t.workers, seed=t.seed,
                                        shuffle=training)

        def inputs(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
            return policy_inputs(batch)

        def _forward(self, model: Any, inputs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            return model(inputs["images"], inputs["ego"], inputs["command"])

    return ImagesStage(cfg)


def _train_sps(ds: Path, runs: Mapping[str, Path], caches: Mapping[str, Any], size: int, work: Path, combo: str,
               frozen: bool, images: bool, steps: int, batch: int) -> float:
    """train-apn samples/s over ``steps`` steps after the first (the loop's per-step callback)."""
    from pipelines.train.apn import APNStage, TrainAPNConfig
    from pipelines.train.loop import train

    out = work / f"train-{combo.replace('+', '_')}{'-frozen' if frozen else ''}{'-images' if images else ''}{size}"
    shutil.rmtree(out, ignore_errors=True)
    uses = {m: m in combo.split("+") for m in ("mpn", "dpn")}
    cfg = TrainAPNConfig(
        train=TrainConfig(dataset=str(ds), out=str(out), size=size, max_steps=steps + 1, epochs=1000,
                          batch_size=batch, workers=1, threads=1, schedule="constant", log_every=1000,
                          val_every=10**6),          # validation and the checkpoint only after the last step
        combo=combo, mpn=str(runs["mpn"]) if uses["mpn"] else "", dpn=str(runs["dpn"]) if uses["dpn"] else "",
        mpn_cache=caches["mpn"]["cache"] if uses["mpn"] else "",
        dpn_cache=caches["dpn"]["cache"] if uses["dpn"] else "",
        freeze_brn=str(runs["brn"]) if frozen else "", brn_cache=caches["brn"]["cache"] if frozen else "")
    stage = _images_stage(cfg) if images else APNStage(cfg)
    stamps: list[float] = []
    train(stage, on_step=lambda step, net: stamps.append(time.perf_counter()))
    shutil.rmtree(out, ignore_errors=True)
    return batch * (len(stamps) - 1) / (stamps[-1] - stamps[0])


def train_stage(ds: Path, runs: Mapping[str, Path], caches: Mapping[str, Any], size: int, work: Path,
                steps: int, fast_steps: int, batch: int, repeats: int) -> dict[str, Any]:
    """train-apn rates of the five settings, interleaved ``repeats`` times (best kept: the same machine for all)."""
    settings = (("brn", "brn", False, False, steps), ("ensemble_cached", "mpn+dpn+brn", False, False, steps),
                ("ensemble_images", "mpn+dpn+brn", False, True, steps),
                ("frozen_cached", "mpn+dpn+brn", True, False, fast_steps),
                ("frozen_images", "mpn+dpn+brn", True, True, steps))
    sps = {label: 0.0 for label, *_ in settings}
    for _ in range(repeats):
        for label, combo, frozen, images, n in settings:
            rate = _train_sps(ds, runs, caches, size, work, combo, frozen, images, n, batch)
            sps[label] = round(max(sps[label], rate), 2)
    return {"samples_per_s": sps,
            "cached_vs_images_frozen_brn": round(sps["frozen_cached"] / sps["frozen_images"], 2),
            "ensemble_overhead": {"cached": round(sps["brn"] / sps["ensemble_cached"], 3),
                                  "images": round(sps["brn"] / sps["ensemble_images"], 3)}}


def stage(ds: Path, sizes: Sequence[int], work: Path, steps: int, fast_steps: int, batch: int,
          repeats: int) -> dict[str, Any]:
    torch.set_num_threads(1)
    out: dict[str, Any] = {"cache_ratio_to_forward": {}, "steady_ratio_to_forward": {}, "cpu_ratio_to_forward": {},
                           "cached_vs_images_frozen_brn": {}, "ensemble_overhead": {}, "stage_bytes_per_sample": {},
                           "cache_sps": {}, "train_sps": {}}
    for size in sizes:
        runs = _runs(ds, size, work)
        caches = cache_stage(ds, runs, size, work)
        trained = train_stage(ds, runs, caches, size, work, steps, fast_steps, batch, repeats)
        key = str(size)
        out["cache_ratio_to_forward"][key] = {m: c["ratio"] for m, c in caches.items()}
        out["steady_ratio_to_forward"][key] = {m: c["steady_ratio"] for m, c in caches.items()}
        out["cpu_ratio_to_forward"][key] = {m: c["cpu_ratio"] for m, c in caches.items()}
        out["stage_bytes_per_sample"][key] = {m: c["bytes_per_sample"] for m, c in caches.items()}
        out["cache_sps"][key] = {m: {k: c[k] for k in ("stage_sps", "steady_sps", "bare_sps", "decode_sps",
                                                        "steady_ratio_to_limit", "samples", "seconds")}
                                 for m, c in caches.items()}
        out["cached_vs_images_frozen_brn"][key] = trained["cached_vs_images_frozen_brn"]
        out["ensemble_overhead"][key] = trained["ensemble_overhead"]
        out["train_sps"][key] = trained["samples_per_s"]
    return out


def data_layer(ds: Path, repeats: int, seconds: float) -> dict[str, Any]:
    """The vector store and the loader's side data, with random vectors (module docstring)."""
    written = write_caches(ds)
    again = rerun(ds)
    stores, open_s = _stores(ds)
    side = _side(stores)
    configs = {"images": True, "vectors_only": False}
    zero = {name: ZeroSide() for name in side}
    contenders = {"without": None, "with": side, "trivial_side": zero}
    rate = {c: {k: 0.0 for k in contenders} for c in configs}
    cpu = {c: {k: math.inf for k in contenders} for c in configs}
    for _ in range(repeats):                           # interleaved: the contenders see the same machine
        for c, images in configs.items():
            for label, s in contenders.items():
                r, ms = loader_rate(ds, images, s, seconds)
                rate[c][label], cpu[c][label] = max(rate[c][label], r), min(cpu[c][label], ms)
    return {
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
    }


# ---- checking cache contents on read, against a train-apn epoch at the tiny preset's sizes -------------------

def verify_part(base: Path, episodes: int, repeats: int) -> dict[str, Any]:
    """The cost of re-hashing the caches train-apn opens, over one train-apn epoch (module docstring)."""
    from models import APNConfig, BRNConfig
    from pipelines.cache import CacheConfig, run as run_cache
    from pipelines.cache.components import open_frozen_cache
    from pipelines.common.adapter import gray
    from pipelines.study.presets import preset
    from pipelines.train.apn import TrainAPNConfig, run as run_apn
    from pipelines.train.dpn import TrainDPNConfig, run as run_dpn
    from pipelines.train.mpn import TrainMPNConfig, run as run_mpn

    torch.set_num_threads(1)
    p = preset("tiny")
    root = base / f"tiny-preset-e{episodes}"
    raw, ds, runs = root / "raw", root / "dataset", root / "runs"
    if not (raw / ".done").exists():
        shutil.rmtree(root, ignore_errors=True)
        synthesize(SynthConfig(out=raw, episodes=episodes, frames=p.frames, size=p.camera_px, seed=0, towns=p.towns,
                               turn_bias=p.turn_bias, steer_noise=p.steer_noise, vehicles=p.vehicles, workers=2))
        (raw / ".done").touch()
    if not (ds / "index.json").exists():
        ingest(IngestConfig(raw=raw, out=ds, workers=2, val_fraction=p.val_fraction, fsync=False))
    brn = BRNConfig(stem_channels=16, widths=(32, 64, 128, 256))

    def opts(out: Path, **kw: Any) -> TrainConfig:
        base_opts: dict[str, Any] = dict(dataset=str(ds), out=str(out), size=p.size, max_steps=1,
                                         batch_size=2 * p.batch_size, workers=2, threads=1, schedule="constant",
                                         lr=p.policy_lr)
        return TrainConfig(**{**base_opts, **kw})

    if not (runs / "mpn" / "summary.json").exists():
        run_mpn(TrainMPNConfig(train=opts(runs / "mpn", batch_size=8), history=p.history, frame_skip=p.frame_skip,
                               samples=0))
    if not (runs / "dpn" / "summary.json").exists():
        run_dpn(TrainDPNConfig(train=opts(runs / "dpn", batch_size=8), samples=0))
    if not (runs / "brn" / "summary.json").exists():
        run_apn(TrainAPNConfig(train=opts(runs / "brn", batch_size=8), combo="brn", brn=brn,
                               apn=APNConfig(speed_head=True), frame_skip=p.frame_skip))
    for m in ("mpn", "dpn", "brn"):
        run_cache(CacheConfig(dataset=str(ds), model=m, checkpoint=str(runs / m), fsync=False, loader_workers=1))
    index = load_index(ds)
    stores = {m: open_frozen_cache(ds, m, gray(p.size), "fp16", index, run=runs / m)[0] for m in ("mpn", "dpn", "brn")}
    cache_bytes = sum(f["bytes"] for s in stores.values() for f in s.manifest["files"])
    verify_s = open_s = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for store in stores.values():
            store.verify_files()
        verify_s = min(verify_s, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for m in stores:
            open_frozen_cache(ds, m, gray(p.size), "fp16", index, run=runs / m)
        open_s = min(open_s, time.perf_counter() - t0)
    epoch: dict[str, float] = {}
    for label, extra in (("frozen_brn", {"freeze_brn": str(runs / "brn")}), ("trained_brn", {"brn": brn})):
        out = root / f"epoch-{label}"
        shutil.rmtree(out, ignore_errors=True)
        s = run_apn(TrainAPNConfig(train=opts(out, max_steps=0, epochs=1), combo="mpn+dpn+brn", merge="conv",
                                   mpn=str(runs / "mpn"), dpn=str(runs / "dpn"), apn=APNConfig(speed_head=True),
                                   frame_skip=p.frame_skip, **extra))
        epoch[label] = float(s.timings["train_s"])
    return {"verify": {"preset": "tiny", "episodes": episodes, "frames": index["frames_ingested"],
                       "cache_bytes": cache_bytes, "open_verify_s": round(verify_s, 4), "open_s": round(open_s, 4),
                       "hash_mb_per_s": round(cache_bytes / verify_s / 1e6, 1),
                       "epoch_s": {k: round(v, 3) for k, v in epoch.items()},
                       "open_verify_share_of_epoch": {k: round(verify_s / v, 4) for k, v in epoch.items()},
                       "target": 0.05}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 episodes × 150 frames, 64 px, few steps, 2 repeats")
    ap.add_argument("--only", choices=("stage", "data", "verify"), help="run one part")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--frames", type=int, default=250, help="frames per episode")
    ap.add_argument("--shard-samples", type=int, default=32, help="samples per shard of the generated dataset")
    ap.add_argument("--sizes", default="64,128", help="px the stage is measured at")
    ap.add_argument("--steps", type=int, default=12, help="timed train-apn steps reading images")
    ap.add_argument("--fast-steps", type=int, default=200, help="timed train-apn steps on cached vectors only")
    ap.add_argument("--batch", type=int, default=32, help="train-apn batch")
    ap.add_argument("--data", type=Path, default=Path("/tmp/datakit-bench-cache"))
    ap.add_argument("--repeats", type=int, default=3, help="interleaved runs per measurement (best kept)")
    ap.add_argument("--seconds", type=float, default=3.0, help="least time of each measured run")
    args = ap.parse_args(argv)
    if args.quick:
        args.episodes, args.frames, args.repeats, args.seconds = 4, 150, 2, 1.0
        args.sizes, args.steps, args.fast_steps = "64", 8, 100
    t_start = time.perf_counter()
    load_before = os.getloadavg()[0]
    if args.only == "verify":
        result = verify_part(args.data, 4 if args.quick else 16, args.repeats)
        result["load_average"] = {"start": round(load_before, 2), "end": round(os.getloadavg()[0], 2)}
        result["seconds"] = round(time.perf_counter() - t_start, 1)
        print(json.dumps(result))
        return 0
    ds, ds1000 = _ensure_data(args.data, args.episodes, args.frames, args.shard_samples)
    index = load_index(ds)
    result: dict[str, Any] = {"frames": index["frames_ingested"], "shards": len(index["shards"]),
                              "stage_shards": len(load_index(ds1000)["shards"]),
                              "splits": {k: v["frames"] for k, v in index["splits"].items()}, "threads": 1}
    if args.only in (None, "stage"):
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        work = args.data / f"stage-e{args.episodes}-f{args.frames}"
        result.update(stage(ds1000, sizes, work, args.steps, args.fast_steps, args.batch, args.repeats))
    if args.only in (None, "data"):
        result.update(data_layer(ds, args.repeats, args.seconds))
    if args.only is None:
        result.update(verify_part(args.data, 4 if args.quick else 16, args.repeats))
    result["load_average"] = {"start": round(load_before, 2), "end": round(os.getloadavg()[0], 2)}
    result["seconds"] = round(time.perf_counter() - t_start, 1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
