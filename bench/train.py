"""Benchmark the training stages against a bare PyTorch loop of the same model, optimiser and batch.

For MPN and DPN at 64 and 128 px (batch 32, one torch thread): training samples/s through the whole
stage (``pipelines.train.*.run``: loader with one worker, adapter, step, logging, a checkpoint at every
epoch as by default; validation time excluded) against a bare loop over batches already in memory
(forward, loss, zero_grad, backward, step — nothing else). ``ratio_to_bare_loop`` = stage ÷ bare
(target ≥ 0.9), both without their first step; ``cpu_ratio_to_bare_loop`` is the same with the CPU time
of the training process (its loader worker runs beside it), which other jobs on the machine disturb
less. Also: samples/s at 256 px, the checkpoint save time, and the speedup of a 2-process DDP run
(``torchrun``-style launch through ``python -m torch.distributed.run``) over one process at the same
per-process batch (bounded by the machine's 2 cores). Prints one JSON object.

    .venv/bin/python bench/train.py            # all figures (~6 min on 2 cores)
    .venv/bin/python bench/train.py --quick    # 64 px, few steps, DDP speedup (< 1 min)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# run as a script, this file's folder comes first on sys.path and its name would shadow packages
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import torch  # noqa: E402

from datakit.ingest import IngestConfig, ingest  # noqa: E402
from datakit.load import Loader  # noqa: E402
from datakit.synth import SynthConfig, synthesize  # noqa: E402
from pipelines.common.device import seed_everything  # noqa: E402
from pipelines.train.config import TrainConfig  # noqa: E402
from pipelines.train.dpn import DPNStage, TrainDPNConfig, run as run_dpn  # noqa: E402
from pipelines.train.mpn import MPNStage, TrainMPNConfig, run as run_mpn  # noqa: E402

BATCH = 32
ROOT = Path(__file__).resolve().parent.parent


def _dataset(root: Path, size: int, episodes: int, frames: int) -> Path:
    raw, out = root / f"raw{size}", root / f"ds{size}"
    synthesize(SynthConfig(out=raw, episodes=episodes, frames=frames, size=size, seed=1, workers=2))
    ingest(IngestConfig(raw=raw, out=out, val_fraction=1 / episodes, split_seed=0, fsync=False, workers=2))
    return out


def _config(net: str, dataset: Path, out: Path, size: int, epochs: int, workers: int = 1) -> Any:
    train = TrainConfig(dataset=str(dataset), out=str(out), size=size, epochs=epochs,
                        batch_size=BATCH, workers=workers, threads=1, log_every=10, schedule="constant")
    if net == "mpn":
        return TrainMPNConfig(train=train, samples=0)
    return TrainDPNConfig(train=train, samples=0)


def _stage(net: str, cfg: Any) -> dict[str, Any]:
    summary = (run_mpn if net == "mpn" else run_dpn)(cfg)
    t = summary.timings
    cpu = (summary.steps - 1) * BATCH / max(t["train_cpu_s"] - t["first_step_cpu_s"], 1e-9)
    saving = (t["checkpoint_mean_s"] or 0.0) * t["checkpoints"]
    bare_loop_like = (summary.steps - 1) * BATCH / max(t["train_s"] - t["first_step_s"] - saving, 1e-9)
    return {"samples_per_s": summary.steady_samples_per_s, "samples_per_s_with_first_step": summary.samples_per_s,
            "samples_per_cpu_s": round(cpu, 2), "samples_per_s_without_checkpoints": round(bare_loop_like, 2),
            "steps": summary.steps, "train_s": summary.timings["train_s"],
            "checkpoint_mean_s": summary.timings["checkpoint_mean_s"], "checkpoints": summary.timings["checkpoints"]}


def _bare(net: str, cfg: Any, steps: int) -> tuple[float, float]:
    """samples/s of forward + loss + backward + Adam step over batches already in memory (same model, batch)."""
    stage = (MPNStage if net == "mpn" else DPNStage)(cfg)
    lc = stage.loader_config("train", training=True)
    with Loader(lc) as loader:
        batches = []
        for batch in loader:
            batches.append(stage.inputs({k: (v.clone() if isinstance(v, torch.Tensor) else v)
                                         for k, v in batch.items()}))
            if len(batches) == 4:
                break
    seed_everything(cfg.train.seed)
    model = stage.build_model()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    model.train()
    for i in range(steps + 1):
        if i == 1:                                   # the first step (allocations) is left out, as in the stage's
            t0, c0 = time.perf_counter(), time.process_time()                                   # steady rate
        terms = stage.loss(model, batches[i % len(batches)])
        opt.zero_grad(set_to_none=True)
        terms["total"].backward()
        opt.step()
    return steps * BATCH / (time.perf_counter() - t0), steps * BATCH / (time.process_time() - c0)


def _ddp(dataset: Path, root: Path, steps: int) -> dict[str, Any]:
    """DPN at 64 px, batch 32 per process, 0 loader workers: 2 processes (torchrun) against 1 (steady rates)."""
    args = ["train-dpn", str(dataset), "--size", "64", "-b", str(BATCH), "--max-steps", str(steps), "--epochs",
            "1000", "-j", "0", "--threads", "1", "--no-progress", "--schedule", "constant"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    rates = {}
    for n in (1, 2):
        out = root / f"ddp{n}"
        launch = ([sys.executable, "-m", "pipelines.cli"] if n == 1 else
                  [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={n}", "-m",
                   "pipelines.cli"])
        subprocess.run([*launch, *args, "--out", str(out)], check=True, cwd=ROOT, env=env, capture_output=True)
        rates[n] = json.loads((out / "summary.json").read_text())["steady_samples_per_s"]
    return {"samples_per_s_1": rates[1], "samples_per_s_2": rates[2],
            "speedup_2_processes": round(rates[2] / rates[1], 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="64 px only, few steps (< 1 min)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    os.environ["OMP_NUM_THREADS"] = "1"
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    result: dict[str, Any] = {"batch": BATCH, "threads": 1, "loader_workers": 1, "quick": args.quick,
                              "machine": f"{os.cpu_count()} cores, {'CUDA' if torch.cuda.is_available() else 'CPU'}"}
    sizes = (64,) if args.quick else (64, 128)
    epochs = {"mpn": 1, "dpn": 2}
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        root = Path(tmp)
        # 3 episodes: 2 train, 1 val; an epoch (and so the default checkpoint interval) is 4 (quick) or
        # 13 batches of 32 — a real dataset's epochs are far longer, so checkpoints weigh less there
        ds = _dataset(root, 64 if args.quick else 128, episodes=3, frames=60 if args.quick else 200)
        rows = {}
        for net in ("mpn", "dpn"):
            for size in sizes:
                cfg = _config(net, ds, root / f"{net}{size}", size, epochs[net])
                stage = _stage(net, cfg)
                bare, bare_cpu = _bare(net, cfg, stage["steps"] - 1)
                rows[f"{net}_{size}"] = {**stage, "bare_samples_per_s": round(bare, 2),
                                         "bare_samples_per_cpu_s": round(bare_cpu, 2),
                                         "ratio_to_bare_loop": round(stage["samples_per_s"] / bare, 3),
                                         "cpu_ratio_to_bare_loop": round(stage["samples_per_cpu_s"] / bare_cpu, 3),
                                         "ratio_without_checkpoints": round(
                                             stage["samples_per_s_without_checkpoints"] / bare, 3)}
        result["stages"] = rows
        result["ratio_to_bare_loop"] = {k: v["ratio_to_bare_loop"] for k, v in rows.items()}
        result["cpu_ratio_to_bare_loop"] = {k: v["cpu_ratio_to_bare_loop"] for k, v in rows.items()}
        result["meets_target"] = all(v >= 0.9 for v in result["ratio_to_bare_loop"].values())
        if not args.quick:
            ds256 = _dataset(root, 256, episodes=3, frames=36)
            result["samples_per_s_256"] = {}
            for net in ("mpn", "dpn"):
                r = _stage(net, _config(net, ds256, root / f"{net}256", 256, 1))
                result["samples_per_s_256"][net] = r["samples_per_s"]
                result.setdefault("checkpoint_save_s_256", {})[net] = r["checkpoint_mean_s"]
        result["ddp"] = _ddp(ds, root, 8 if args.quick else 24)
    result["load_average_start"] = round(load_start, 2)
    result["load_average_end"] = round(os.getloadavg()[0], 2)
    result["seconds"] = round(time.perf_counter() - t_start, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
