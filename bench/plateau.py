"""Does train-apn leave its initial plateau on every seed? The APN's step prior on and off, three seeds each.

A BRN-only policy (the tiny preset's narrow BRN, its APN with the speed head reading the measured speed) trains on
one small synthetic dataset with ``APNConfig.step_prior_m`` = 5 m (the default: each GRU step starts at "one
waypoint spacing straight ahead") and = 0 (the raw offset from the origin), seeds 1337, 1338, 1339. Per run:
the validation w10 L1 (m) after every epoch, the first epoch at or below ``--threshold`` (null: never) and the
last value. A run that never gets there is the plateau the prior is meant to remove. Prints one JSON object.

    .venv/bin/python bench/plateau.py             # 8 epochs × 6 runs (~10 min on 2 cores)
    .venv/bin/python bench/plateau.py --quick     # 2 epochs × 2 runs on a smaller dataset (< 2 min)
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# run as a script, this file's folder comes first on sys.path and its name would shadow packages
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from datakit.ingest import IngestConfig, ingest  # noqa: E402
from datakit.synth import SynthConfig, synthesize  # noqa: E402
from models import APNConfig, BRNConfig  # noqa: E402
from pipelines.train.apn import TrainAPNConfig, run as run_apn  # noqa: E402
from pipelines.train.config import TrainConfig  # noqa: E402

SIZE = 64


def _dataset(root: Path, episodes: int, frames: int) -> Path:
    raw, out = root / "raw", root / "ds"
    synthesize(SynthConfig(out=raw, episodes=episodes, frames=frames, size=SIZE, seed=1, towns=2, turn_bias=0.6,
                           vehicles=4, lead_start=0.5, workers=2))
    ingest(IngestConfig(raw=raw, out=out, val_fraction=0.2, split_seed=0, fsync=False, workers=2))
    return out


def _val_curve(run: Path) -> list[float]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [round(float(r["w10_l1"]), 4) for r in rows if r.get("split") == "val" and "w10_l1" in r]


def _train(dataset: Path, out: Path, prior: float, seed: int, epochs: int) -> dict[str, Any]:
    train = TrainConfig(dataset=str(dataset), out=str(out), size=SIZE, epochs=epochs, batch_size=64, lr=1e-3,
                        seed=seed, workers=1, log_every=10)
    cfg = TrainAPNConfig(train=train, combo="brn", brn=BRNConfig(frames=1, stem_channels=16,
                                                                 widths=(32, 64, 128, 256)),
                         apn=APNConfig(speed_head=True, speed_input=True, stop_weight=5.0, step_prior_m=prior))
    t0 = time.perf_counter()
    run_apn(cfg)
    return {"step_prior_m": prior, "seed": seed, "seconds": round(time.perf_counter() - t0, 1),
            "val_w10_l1": _val_curve(out)}


def _summary(runs: list[dict[str, Any]], threshold: float) -> dict[str, Any]:
    for r in runs:
        hit = [i + 1 for i, v in enumerate(r["val_w10_l1"]) if v <= threshold]
        r["epochs_to_threshold"] = hit[0] if hit else None
        r["last"] = r["val_w10_l1"][-1] if r["val_w10_l1"] else None
    out: dict[str, Any] = {}
    for prior in sorted({r["step_prior_m"] for r in runs}):
        mine = [r for r in runs if r["step_prior_m"] == prior]
        last = [r["last"] for r in mine if r["last"] is not None]
        out[f"prior_{prior:g}m"] = {
            "seeds_reaching_threshold": sum(r["epochs_to_threshold"] is not None for r in mine),
            "seeds": len(mine),
            "epochs_to_threshold": [r["epochs_to_threshold"] for r in mine],
            "last_val_w10_l1_median": round(statistics.median(last), 4) if last else None,
            "last_val_w10_l1_range": [min(last), max(last)] if last else None,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 epochs, one seed per setting, a smaller dataset")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--threshold", type=float, default=0.8, help="m, the validation w10 L1 that counts as 'left'")
    args = ap.parse_args()
    epochs, seeds = (2, (1337,)) if args.quick else (args.epochs, (1337, 1338, 1339))
    episodes, frames = (6, 100) if args.quick else (16, 200)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dataset = _dataset(root, episodes, frames)
        runs = [_train(dataset, root / f"run-{prior:g}-{seed}", prior, seed, epochs)
                for prior in (0.0, 5.0) for seed in seeds]
    print(json.dumps({"dataset": {"episodes": episodes, "frames": frames, "px": SIZE}, "epochs": epochs,
                      "threshold_m": args.threshold, "summary": _summary(runs, args.threshold), "runs": runs},
                     indent=1))


if __name__ == "__main__":
    main()
