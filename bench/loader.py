"""Benchmark of ``datakit.load.loader``; prints one JSON object.

On synthetic data (``datakit synth``: four 256×256 cameras + front segmentation; default
8 episodes × 250 = 2,000 frames), batch 64, members = the four cameras, the segmentation and the
sample JSON (one measurement field and two targets):

- ``decode_limit_sps[P]``: P processes, each decoding its share of exactly those members
  (``cv2.imdecode`` to RGB / unchanged, ``json.loads``) from bytes already in memory, no pipeline;
- ``loader_sps[W]``: a full shuffled epoch of :class:`datakit.load.loader.Loader` with W persistent
  workers, the best epoch after the first (steady training rate); ``loader_first_epoch_sps[W]``
  is the first epoch, worker start-up included;
- ``per_file_sps[W]``: a straightforward per-file ``torch.utils.data.Dataset`` over the raw native
  layout (``cv2.imread`` of each image and ``json.load`` of each measurement file per sample,
  default collate), same members, W persistent workers, shuffled, best epoch after the first;
- ``ratio_to_decode_limit[W]`` = loader / decode limit with W = P (target ≥ 0.85);
  ``speedup_2_workers`` = loader 2 workers / 1 worker (target ≥ 1.7);
  ``vs_per_file[W]`` = loader / per-file (target ≥ 1);
- ``cpu_ratio_to_decode_limit[W]`` = decode-limit CPU ms per sample / loader CPU ms per sample
  (main process + workers): the same efficiency measured in CPU time, which other jobs on a shared
  machine disturb far less than wall-clock rates (``load_average`` is reported beside it);
  ``cpu_vs_per_file[W]`` likewise against the per-file Dataset;
- ``reduced_decode_speedup``: loader samples/s (1 worker) of the four cameras decoded for the
  networks (gray, 64 px, ``Preprocess(decode="auto")``: direct gray + libjpeg DCT scaling) over the
  same loader with ``decode="full"`` (full-resolution colour decode → gray → area resize), no
  segmentation, no JSON (target ≥ 3); ``reduced_decode_sps`` gives both rates;
  ``reduced_decode_image_ratio`` is the same two decodes bare, one camera JPEG at a time in one
  process (``cv2.imdecode`` colour → gray → area resize against ``IMREAD_REDUCED_GRAYSCALE_4``): the
  machine's ceiling for ``reduced_decode_speedup`` (libjpeg-turbo's SIMD makes it differ by machine);
- ``rss_growth``: peak RSS of the loading process tree (a subprocess and its 2 workers, sampled
  every 20 ms, one full epoch) on a dataset with 8× the frames / on the 1× dataset (target ≤ 1.2).
  The 8× raw input repeats the episodes under new ids (hard links), then is ingested normally.

Each rate is the best of ``--repeats`` interleaved runs (the machine is shared).
``--quick`` (< 1 min once ``--data`` holds the generated data; the first run also synthesises and
ingests it) uses 4 episodes × 150 frames and 2 repeats. Data is generated once into ``--data``
(default ``/tmp/datakit-bench-loader``) and reused.
Usage: ``.venv/bin/python bench/loader.py [--quick] [--episodes N --frames M --size PX]``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import psutil
import torch
from _rss import peak_rss
from torch.utils.data import DataLoader, Dataset

from datakit.ingest import IngestConfig, ingest
from datakit.load.config import LoaderConfig
from datakit.load.loader import Loader
from datakit.load.preprocess import Preprocess
from datakit.schema import CAMERAS, EPISODE_FILE, JSON_MEMBER, MEASUREMENTS_DIR, SEG_MEMBER, F, T
from datakit.store.index import load_index
from datakit.store.shards import load_offsets
from datakit.synth import SynthConfig, synthesize

BATCH = 64
MEASUREMENTS = (F.SPEED,)
TARGETS = (T.WAYPOINTS, T.BRANCH)
IMAGES = (*CAMERAS, SEG_MEMBER)


# ---- data ----------------------------------------------------------------------------------------

def _ensure_data(base: Path, episodes: int, frames: int, size: int) -> tuple[Path, Path]:
    """Raw logs and their ingested dataset for this shape, generated once and reused."""
    tag = base / f"e{episodes}-f{frames}-s{size}"
    raw, ds = tag / "raw", tag / "ds"
    if not (ds / "index.json").exists():
        shutil.rmtree(tag, ignore_errors=True)
        synthesize(SynthConfig(out=raw, episodes=episodes, frames=frames, size=size, workers=2))
        ingest(IngestConfig(raw=raw, out=ds, workers=2, shard_samples=256, val_fraction=0.0, fsync=False))
    return raw, ds


def _ensure_repeated(raw: Path, base: Path, times: int) -> Path:
    """A dataset with ``times`` × the frames: the raw episodes repeated under new ids (hard links)."""
    big_raw, big = base / f"x{times}-raw", base / f"x{times}-ds"
    if (big / "index.json").exists():
        return big
    shutil.rmtree(big_raw, ignore_errors=True)
    shutil.rmtree(big, ignore_errors=True)
    for ep in sorted(p for p in raw.iterdir() if (p / EPISODE_FILE).exists()):
        for k in range(times):
            new = big_raw / f"{ep.name}-r{k}"
            for src in ep.rglob("*"):
                dst = new / src.relative_to(ep)
                if src.is_dir():
                    dst.mkdir(parents=True, exist_ok=True)
                elif src.name == EPISODE_FILE:
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    meta = json.loads(src.read_text())
                    meta["episode_id"] = new.name
                    dst.write_text(json.dumps(meta))
                else:
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    os.link(src, dst)
    ingest(IngestConfig(raw=big_raw, out=big, workers=2, shard_samples=256, val_fraction=0.0, fsync=False))
    return big


def _loader_cfg(ds: Path, workers: int) -> LoaderConfig:
    return LoaderConfig(dataset=str(ds), cameras=CAMERAS, seg=True, measurements=MEASUREMENTS, targets=TARGETS,
                        batch_size=BATCH, workers=workers, seed=1)


def _network_cfg(ds: Path, decode: str) -> LoaderConfig:
    return LoaderConfig(dataset=str(ds), cameras=CAMERAS, batch_size=BATCH, workers=1, seed=1,
                        preprocess=Preprocess(color="gray", resize=(64, 64), decode=decode))


def reduced_image_ratio(raw: Path, size: int, images: int = 200, repeats: int = 5) -> float:
    """Full colour decode → gray → area resize to 64 px, over the reduced gray decode, per camera JPEG (bare)."""
    files = sorted(raw.glob(f"*/{CAMERAS[0]}/*.jpg"))[:images]
    data = [np.frombuffer(f.read_bytes(), np.uint8) for f in files]
    factor = size // 64
    flag = {2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4, 8: cv2.IMREAD_REDUCED_GRAYSCALE_8}
    if factor not in flag:
        return float("nan")

    def full(b: np.ndarray) -> np.ndarray:
        gray = cv2.cvtColor(cv2.imdecode(b, cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY)
        return cv2.resize(gray, (64, 64), interpolation=cv2.INTER_AREA)

    def reduced(b: np.ndarray) -> np.ndarray:
        return cv2.imdecode(b, flag[factor])

    best = {"full": math.inf, "reduced": math.inf}
    for _ in range(repeats):
        for name, fn in (("full", full), ("reduced", reduced)):
            t0 = time.perf_counter()
            for b in data:
                fn(b)
            best[name] = min(best[name], time.perf_counter() - t0)
    return best["full"] / best["reduced"]


def network_rate(ds: Path, decode: str, epochs: int = 2) -> float:
    """Samples/s of the loader reading the four cameras as the networks want them (best later epoch)."""
    loader = Loader(_network_cfg(ds, decode))
    rates = []
    for _ in range(epochs):
        t0 = time.perf_counter()
        n = sum(len(b["key"]) for b in loader)
        rates.append(n / (time.perf_counter() - t0))
    loader.close()
    return max(rates[1:] or rates)


# ---- the decode limit ----------------------------------------------------------------------------

def _decode_share(args: tuple[str, int, int, Any, Any]) -> tuple[int, float]:
    ds, part, parts, barrier, _ = args
    cv2.setNumThreads(1)
    root = Path(ds)
    blobs: list[tuple[str, bytes]] = []
    n = 0
    for s in load_index(root)["shards"]:
        shard = root / s["path"]
        with open(shard, "rb") as f:
            for entry in load_offsets(shard):
                n += 1
                if n % parts != part:
                    continue
                for suffix, (off, size) in entry["members"].items():
                    f.seek(off)
                    blobs.append((suffix, f.read(size)))
    barrier.wait()
    t0, c0 = time.perf_counter(), time.process_time()
    for suffix, data in blobs:
        if suffix == JSON_MEMBER:
            json.loads(data)
        elif suffix.startswith(SEG_MEMBER):
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        else:
            cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    return sum(1 for s, _ in blobs if s == JSON_MEMBER), time.perf_counter() - t0, time.process_time() - c0


def decode_limit(ds: Path, processes: int) -> tuple[float, float]:
    """Plain OpenCV decoding of the same members in ``processes`` processes: (samples/s, CPU ms/sample)."""
    ctx = mp.get_context("fork")
    with ctx.Manager() as manager:
        barrier = manager.Barrier(processes)
        with ctx.Pool(processes) as pool:
            out = pool.map(_decode_share, [(str(ds), p, processes, barrier, None) for p in range(processes)])
    n = sum(o[0] for o in out)
    return n / max(o[1] for o in out), sum(o[2] for o in out) / n * 1e3


def _tree_cpu() -> float:
    me = psutil.Process()
    times = [me.cpu_times()] + [c.cpu_times() for c in me.children(recursive=True)]
    return sum(t.user + t.system for t in times)


# ---- the loader and the per-file baseline --------------------------------------------------------

def loader_rate(ds: Path, workers: int, epochs: int = 2) -> tuple[float, float, float]:
    """Samples/s of the loader: (first epoch, worker start-up included; best later epoch) and the
    CPU ms per sample of the whole process tree (main + workers) in the best later epoch.

    Workers are persistent (the default), so later epochs show the steady rate of training.
    """
    loader = Loader(_loader_cfg(ds, workers))
    rates, cpu = [], []
    for _ in range(epochs):
        t0, c0 = time.perf_counter(), _tree_cpu()
        n = sum(len(b["key"]) for b in loader)
        rates.append(n / (time.perf_counter() - t0))
        cpu.append((_tree_cpu() - c0) / n * 1e3)
    return rates[0], max(rates[1:] or rates), min(cpu[1:] or cpu)


class PerFileDataset(Dataset):
    """The usual CARLA-repository loader: one sample = open every image and the measurement file."""

    def __init__(self, raw: Path) -> None:
        self.items = [(ep, int(p.stem)) for ep in sorted(d for d in raw.iterdir() if (d / EPISODE_FILE).exists())
                      for p in sorted((ep / MEASUREMENTS_DIR).glob("*.json"))]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        ep, frame = self.items[i]
        out: dict[str, Any] = {}
        for cam in CAMERAS:
            img = cv2.imread(str(ep / cam / f"{frame:06d}.jpg"), cv2.IMREAD_COLOR_RGB)
            out[cam] = torch.from_numpy(img).permute(2, 0, 1)
        out[SEG_MEMBER] = torch.from_numpy(cv2.imread(str(ep / SEG_MEMBER / f"{frame:06d}.png"), cv2.IMREAD_UNCHANGED))
        with open(ep / MEASUREMENTS_DIR / f"{frame:06d}.json") as f:
            m = json.load(f)
        out["speed"] = torch.tensor(m[F.SPEED], dtype=torch.float32)
        return out


def _per_file_init(_: int) -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def per_file_rate(raw: Path, workers: int, epochs: int = 2) -> tuple[float, float]:
    """Per-file Dataset (persistent workers, shuffled): best samples/s after the first epoch and
    the lowest CPU ms per sample of the process tree."""
    cv2.setNumThreads(1)
    dl = DataLoader(PerFileDataset(raw), batch_size=BATCH, shuffle=True, num_workers=workers,
                    worker_init_fn=_per_file_init, multiprocessing_context="fork" if workers else None,
                    persistent_workers=workers > 0)
    rates, cpu = [], []
    for _ in range(epochs):
        t0, c0 = time.perf_counter(), _tree_cpu()
        n = sum(len(b["speed"]) for b in dl)
        rates.append(n / (time.perf_counter() - t0))
        cpu.append((_tree_cpu() - c0) / n * 1e3)
    return max(rates[1:] or rates), min(cpu[1:] or cpu)


# ---- memory --------------------------------------------------------------------------------------

def peak_rss_mb(ds: Path) -> float:
    """Peak RSS (MiB) of a subprocess (+ its 2 workers) reading one full epoch of ``ds``."""
    cmd = [sys.executable, __file__, "--rss-child", str(ds)]
    return peak_rss(cmd) / 2**20


def _rss_child(ds: str) -> None:
    for _ in Loader(_loader_cfg(Path(ds), 2)):
        pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 episodes × 150 frames, 2 repeats")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--frames", type=int, default=250, help="frames per episode")
    ap.add_argument("--size", type=int, default=256, help="camera width = height, px")
    ap.add_argument("--data", type=Path, default=Path("/tmp/datakit-bench-loader"))
    ap.add_argument("--repeats", type=int, default=3, help="interleaved runs per measurement (best kept)")
    ap.add_argument("--rss-child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.rss_child:
        _rss_child(args.rss_child)
        return 0
    if args.quick:
        args.episodes, args.frames, args.repeats = 4, 150, 2
    t_start = time.perf_counter()
    raw, ds = _ensure_data(args.data, args.episodes, args.frames, args.size)
    big = _ensure_repeated(raw, args.data / f"e{args.episodes}-f{args.frames}-s{args.size}", 8)
    prepared = time.perf_counter() - t_start
    cv2.setNumThreads(1)
    image_ratio = reduced_image_ratio(raw, args.size)

    # Interleaved, best of `repeats`: the machine is shared, and the best run is the one least
    # disturbed by other processes (for every contender alike).
    limit: dict[int, float] = {1: 0.0, 2: 0.0}
    loader: dict[int, float] = {1: 0.0, 2: 0.0}
    first_epoch: dict[int, float] = {1: 0.0, 2: 0.0}
    per_file: dict[int, float] = {1: 0.0, 2: 0.0}
    limit_cpu: dict[int, float] = {1: math.inf, 2: math.inf}
    loader_cpu: dict[int, float] = {1: math.inf, 2: math.inf}
    per_file_cpu: dict[int, float] = {1: math.inf, 2: math.inf}
    network = {"auto": 0.0, "full": 0.0}
    for _ in range(args.repeats):
        for mode in network:
            network[mode] = max(network[mode], network_rate(ds, mode))
        for w in (1, 2):
            rate, cpu = decode_limit(ds, w)
            limit[w], limit_cpu[w] = max(limit[w], rate), min(limit_cpu[w], cpu)
            first, steady, cpu = loader_rate(ds, w)
            loader[w], first_epoch[w] = max(loader[w], steady), max(first_epoch[w], first)
            loader_cpu[w] = min(loader_cpu[w], cpu)
            rate, cpu = per_file_rate(raw, w)
            per_file[w], per_file_cpu[w] = max(per_file[w], rate), min(per_file_cpu[w], cpu)
    rss_small, rss_big = peak_rss_mb(ds), peak_rss_mb(big)
    result = {
        "frames": Loader(_loader_cfg(ds, 0)).windows,
        "frames_8x": load_index(big)["frames_ingested"],
        "size": args.size, "batch": BATCH, "members": [*IMAGES, JSON_MEMBER],
        "machine": f"{os.cpu_count()} cores, CPU",
        "decode_limit_sps": {w: round(v, 1) for w, v in limit.items()},
        "loader_sps": {w: round(v, 1) for w, v in loader.items()},
        "loader_first_epoch_sps": {w: round(v, 1) for w, v in first_epoch.items()},
        "per_file_sps": {w: round(v, 1) for w, v in per_file.items()},
        "ratio_to_decode_limit": {w: round(loader[w] / limit[w], 3) for w in (1, 2)},
        "speedup_2_workers": round(loader[2] / loader[1], 3),
        "decode_limit_speedup_2_processes": round(limit[2] / limit[1], 3),
        "cpu_ms_per_sample": {"decode_limit": {w: round(v, 3) for w, v in limit_cpu.items()},
                              "loader": {w: round(v, 3) for w, v in loader_cpu.items()},
                              "per_file": {w: round(v, 3) for w, v in per_file_cpu.items()}},
        "cpu_ratio_to_decode_limit": {w: round(limit_cpu[w] / loader_cpu[w], 3) for w in (1, 2)},
        "load_average": round(os.getloadavg()[0], 2),
        "vs_per_file": {w: round(loader[w] / per_file[w], 3) for w in (1, 2)},
        "cpu_vs_per_file": {w: round(per_file_cpu[w] / loader_cpu[w], 3) for w in (1, 2)},
        "reduced_decode_sps": {m: round(v, 1) for m, v in network.items()},
        "reduced_decode_speedup": round(network["auto"] / network["full"], 3),
        "reduced_decode_image_ratio": round(image_ratio, 3),
        "rss_peak_mb": {"1x": round(rss_small, 1), "8x": round(rss_big, 1)},
        "rss_growth": round(rss_big / rss_small, 3),
        "prepare_s": round(prepared, 1),
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
