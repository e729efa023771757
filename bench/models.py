"""Benchmark the networks: forward+backward samples/s at 256×256, and the batched APN against a per-sample loop.

Prints one JSON object. ``--quick`` uses a smaller batch and fewer iterations (< 1 min on 2 CPU cores).

    .venv/bin/python bench/models.py               # batch 32 at 256×256, 1 torch thread (< 3 min on 2 cores)
    .venv/bin/python bench/models.py --quick
    .venv/bin/python bench/models.py --threads 2   # both cores, when nothing else runs on them
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

# run as a script, this file's folder comes first on sys.path and its name would shadow the `models` package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import torch  # noqa: E402

from models import (  # noqa: E402
    APN,
    APNConfig,
    BRNConfig,
    DPNConfig,
    EncoderConfig,
    EnsembleConfig,
    MergeConfig,
    MPNConfig,
    build,
)

T = 2  # frames per MPN / ensemble window: one sample = one window


def _inputs(name: str, batch: int, size: int) -> tuple[Any, dict[str, Any]]:
    """Default config at ``size`` and random inputs of ``batch`` samples for network ``name``."""
    enc = EncoderConfig(image_size=size)
    mpn = MPNConfig(encoder=enc)
    image = torch.rand(batch, 1, size, size)  # (B, C, H, W)
    frames = torch.rand(batch, T, 1, size, size)  # (B, T, C, H, W)
    ego = torch.randn(batch, T, mpn.ego_dim)  # (B, T, S)
    command = torch.randint(0, 4, (batch,))
    if name == "encoder":
        return enc, {"image": image}
    if name == "decoder":
        return enc, {"latent": torch.randn(batch, enc.latent_dim)}
    if name == "mpn":
        return mpn, {"frames": frames, "ego": ego}
    if name == "dpn":
        return DPNConfig(encoder=enc), {"image": image}
    if name == "brn":
        return BRNConfig(), {"image": image}
    if name == "merge":
        return MergeConfig(kind="attention"), {"embeddings": torch.randn(batch, 4, 128)}
    if name == "apn":
        return APNConfig(), {"alpha": torch.randn(batch, 128), "command": command}
    cfg = EnsembleConfig(mpn=mpn, dpn=DPNConfig(encoder=enc))
    if name == "ensemble":
        return cfg, {"images": frames, "ego": ego, "command": command}
    if name == "ensemble_cached":  # MPN/DPN latents precomputed, as from the embedding cache
        given = {"images": frames, "latent_t": torch.randn(batch, 128), "latent_next": torch.randn(batch, 128),
                 "dpn_latent": torch.randn(batch, 128)}
        return cfg, {"images": given, "ego": None, "command": command}
    raise ValueError(f"unknown benchmark network {name!r}")


def _scalar(out: Any) -> torch.Tensor:
    """A scalar that depends on every floating output, to backpropagate through all heads."""
    values = out.values() if isinstance(out, dict) else [out]
    return sum(v.float().mean() for v in values if v.requires_grad)


def _time(step: Callable[[], None], warmup: int, iters: int, budget: float,
          warm_step: Callable[[], None] | None = None) -> tuple[float, float, int]:
    """Wall and CPU seconds per call of ``step`` (medians of up to ``iters`` calls, none started after ``budget`` s).

    ``warm_step`` (default ``step``) runs ``warmup`` times first, untimed; a small-batch one warms the
    kernels and allocator without paying for a full batch. CPU time (all of this process's threads) is what
    the cores delivered, the figure to compare when other jobs share the machine.
    """
    for _ in range(warmup):
        (warm_step or step)()
    wall: list[float] = []
    cpu: list[float] = []
    start = time.perf_counter()
    while len(wall) < iters and (not wall or time.perf_counter() - start < budget):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    wall.sort()
    cpu.sort()
    return wall[len(wall) // 2], cpu[len(cpu) // 2], len(wall)


def bench_network(name: str, batch: int, size: int, warmup: int, iters: int, budget: float) -> dict[str, float]:
    """Forward + backward (with an SGD step) of one network in train mode."""
    cfg, inputs = _inputs(name, batch, size)
    _, warm_inputs = _inputs(name, 2, size)  # batch 2: batch norm needs more than one sample in train mode
    net = build("ensemble" if name.startswith("ensemble") else name, cfg).train()
    params = [p for p in net.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=1e-4)

    def step(given: dict[str, Any] = inputs) -> None:
        opt.zero_grad(set_to_none=True)
        _scalar(net(*given.values())).backward()
        opt.step()

    sec, cpu, n = _time(step, warmup, iters, budget, warm_step=lambda: step(warm_inputs))
    return {"samples_per_s": round(batch / sec, 2), "samples_per_cpu_s": round(batch / cpu, 2),
            "sec_per_iter": round(sec, 4), "iters": n}


def bench_apn_speedup(batch: int, warmup: int, iters: int, budget: float) -> dict[str, float]:
    """Batched branch selection vs running each sample alone through its own branch (forward + backward)."""
    apn = APN(APNConfig()).train()
    alpha = torch.randn(batch, 128)
    command = torch.randint(0, 4, (batch,))
    branches = command.tolist()

    def batched() -> None:
        apn.zero_grad(set_to_none=True)
        _scalar(apn(alpha, command)).backward()

    def loop() -> None:
        apn.zero_grad(set_to_none=True)
        outs = [apn.forward_branch(alpha[i : i + 1], c)["waypoints"] for i, c in enumerate(branches)]
        torch.cat(outs).mean().backward()

    t_batched, c_batched, _ = _time(batched, warmup, max(iters, 5), budget)
    t_loop, c_loop, _ = _time(loop, warmup, iters, budget)
    return {"apn_batched_speedup": round(t_loop / t_batched, 1),
            "apn_batched_speedup_cpu": round(c_loop / c_batched, 1), "apn_batch": batch,
            "apn_batched_ms": round(1e3 * t_batched, 2), "apn_loop_ms": round(1e3 * t_loop, 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="batch 4, fewer iterations (< 1 min)")
    parser.add_argument("--size", type=int, default=256, help="image side, px")
    # one intra-op thread by default: on the shared 2 cores, 2 threads oversubscribe and run several times slower
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    batch, warmup, iters, budget = (4, 1, 2, 3.0) if args.quick else (32, 1, 3, 10.0)
    torch.manual_seed(0)
    started = time.perf_counter()
    result: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
                    "python": platform.python_version(), "load_average_1min": round(os.getloadavg()[0], 2)},
        "size": args.size,
        "batch": batch,
        "window_frames": T,
        "quick": args.quick,
        "forward_backward": {},
    }
    for name in ("encoder", "decoder", "mpn", "dpn", "brn", "merge", "apn", "ensemble", "ensemble_cached"):
        result["forward_backward"][name] = bench_network(name, batch, args.size, warmup, iters, budget)
    result.update(bench_apn_speedup(128, warmup, 3 if args.quick else 5, budget))
    result["seconds"] = round(time.perf_counter() - started, 1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
