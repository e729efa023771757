"""The GPU path, stage by stage: train-mpn, train-dpn, cache-embeddings, train-apn and drive on one CUDA device at
the paper's 256 px, a few hundred steps each; prints one JSON object with samples/s and peak GPU memory per stage.

Run it through ``bench/gpu.sh`` (which bounds it to 8 minutes). Without CUDA it says so in the JSON
(``"cuda": false``) and exits 0. ``--tiny`` runs the same stages on the CPU at 32 px for two steps each: the
smoke test (by hand: about a minute on 2 cores; the suite runs the no-CUDA path), which proves the script is
correct, not fast.

Every stage is the library function its command calls (``datakit train-mpn …``), with ``device="cuda"`` and the
loader's workers from ``--workers``; peak memory is ``torch.cuda.max_memory_allocated`` over that stage alone.
The dataset is the synthetic town's (``datakit synth``), logged at the networks' size so the decode is the
loader's own cost.

    bash bench/gpu.sh                       # on a CUDA machine: ≤ 8 min
    bash bench/gpu.sh --steps 100 --workers 8
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from datakit.ingest import IngestConfig, ingest  # noqa: E402
from datakit.synth import SynthConfig, synthesize  # noqa: E402
from models import APNConfig, BRNConfig  # noqa: E402
from pipelines.cache import CacheConfig, run as run_cache  # noqa: E402
from pipelines.drive.run import DriveConfig, run as run_drive  # noqa: E402
from pipelines.train.apn import TrainAPNConfig, run as run_apn  # noqa: E402
from pipelines.train.config import TrainConfig  # noqa: E402
from pipelines.train.dpn import TrainDPNConfig, run as run_dpn  # noqa: E402
from pipelines.train.mpn import TrainMPNConfig, run as run_mpn  # noqa: E402


def _measure(device: str, fn: Callable[[], Any]) -> tuple[Any, float | None, float]:
    """(fn's result, peak GPU memory in MiB over the call or None on the CPU, wall s)."""
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    result = fn()
    if device == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    peak = round(torch.cuda.max_memory_allocated() / 2**20, 1) if device == "cuda" else None
    return result, peak, round(seconds, 2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300, help="optimiser steps of each training stage")
    ap.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1), help="loader workers (-j)")
    ap.add_argument("--tiny", action="store_true", help="CPU smoke test: 32 px, 2 steps, a few frames")
    ap.add_argument("--out", default="", help="work folder (default: a temporary one, removed)")
    a = ap.parse_args()
    cuda = torch.cuda.is_available()
    if not cuda and not a.tiny:
        print(json.dumps({"cuda": False, "reason": f"torch {torch.__version__} sees no CUDA device (CUDA build: "
                                                   f"{torch.version.cuda or 'no'}); nothing measured"}))
        return 0
    device = "cuda" if cuda and not a.tiny else "cpu"
    size = 32 if a.tiny else 256
    steps = 2 if a.tiny else a.steps
    batch = 4 if a.tiny else 64
    workers = 0 if a.tiny else a.workers
    tmp = tempfile.TemporaryDirectory(prefix="datakit-gpu-")
    root = Path(a.out or tmp.name)
    stages: dict[str, dict[str, Any]] = {}
    doc: dict[str, Any] = {"cuda": cuda, "device": torch.cuda.get_device_name(0) if device == "cuda" else "cpu",
                           "torch": torch.__version__, "size_px": size, "steps": steps, "batch_size": batch,
                           "loader_workers": workers, "stages": stages}

    t0 = time.perf_counter()
    raw, ds = root / "raw", root / "dataset"
    synthesize(SynthConfig(out=raw, episodes=4 if a.tiny else 16, frames=40 if a.tiny else 150, size=size, seed=0,
                           towns=2, workers=1 if a.tiny else max(1, min(8, os.cpu_count() or 1)), overwrite=True))
    ingest(IngestConfig(raw=raw, out=ds, split_by="town", holdout="SynthTown02",
                        workers=1 if a.tiny else min(8, os.cpu_count() or 1), overwrite=True, fsync=False))
    doc["data_s"] = round(time.perf_counter() - t0, 1)

    def train(out: str, **kw: Any) -> TrainConfig:
        return TrainConfig(dataset=str(ds), out=str(root / out), size=size, epochs=1000, max_steps=steps,
                           batch_size=batch, workers=workers, device=device, val_every=10**6, log_every=10,
                           keep=1, schedule="constant", overwrite=True, **kw)

    s, peak, wall = _measure(device, lambda: run_mpn(TrainMPNConfig(train=train("mpn"), history=4, samples=0)))
    stages["train-mpn"] = {"samples_per_s": s.steady_samples_per_s, "peak_gpu_mib": peak, "seconds": wall}
    s, peak, wall = _measure(device, lambda: run_dpn(TrainDPNConfig(train=train("dpn"), samples=0)))
    stages["train-dpn"] = {"samples_per_s": s.steady_samples_per_s, "peak_gpu_mib": peak, "seconds": wall}
    for model in ("mpn", "dpn"):
        s, peak, wall = _measure(device, lambda: run_cache(CacheConfig(
            dataset=str(ds), model=model, checkpoint=str(root / model), which="latest", batch_size=batch * 2,  # noqa: B023 - run now
            loader_workers=workers, device=device, fsync=False)))
        stages[f"cache-embeddings {model}"] = {"samples_per_s": s.samples_per_s, "peak_gpu_mib": peak,
                                               "seconds": wall}
    brn = BRNConfig(stem_channels=8, widths=(16, 32, 64, 128)) if a.tiny else None     # None: the paper's BRN
    s, peak, wall = _measure(device, lambda: run_apn(TrainAPNConfig(
        train=train("policy", lr=1e-4), combo="mpn+dpn+brn", merge="conv", mpn=str(root / "mpn"),
        dpn=str(root / "dpn"), which="latest", brn=brn, apn=APNConfig(speed_head=True))))
    stages["train-apn"] = {"samples_per_s": s.steady_samples_per_s, "peak_gpu_mib": peak, "seconds": wall}
    routes = 2 if a.tiny else 8
    s, peak, wall = _measure(device, lambda: run_drive(DriveConfig(
        run=str(root / "policy"), checkpoint="latest", routes=routes, batch=routes, workers=1, device=device,
        max_frames=10 if a.tiny else 300, route_length_m=100.0 if a.tiny else 650.0, vehicles=2 if a.tiny else 20,
        pedestrians=2 if a.tiny else 20, target_speed=2.78, baselines=False, n_boot=20)))
    stages["drive"] = {"samples_per_s": round(s.steps / s.seconds, 1) if s.seconds > 0 else None,
                       "unit": "route-steps", "peak_gpu_mib": peak, "seconds": wall, "routes": routes}
    doc["total_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(doc, indent=1))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
