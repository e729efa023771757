"""Benchmark of ``datakit synth``: frames/s on one core with four cameras + front segmentation.

Prints one JSON object. ``frames_per_s`` is wall-clock throughput of ``synthesize`` (one worker,
including JPEG/PNG encoding and writing); ``frames_per_cpu_s`` divides by the CPU time of the process
and its workers, which is what one core delivers when the machine is shared (``frames_per_s`` then
depends on the load; ``load_average_1m`` is reported with it). ``ms_per_frame`` (CPU ms) splits one episode
into simulation (autopilot + World.step), rendering, encoding and writing.

``closed_loop`` measures what closed-loop evaluation costs per step (CPU ms): ``World.step`` on the first
evaluation scenario (20 vehicles + 20 pedestrians), the front camera alone at 64 px without
segmentation (what a policy sees), and the autopilot (a stand-in for the policy, not counted in
``steps_per_cpu_s`` = 1000 / (step + render)).

    .venv/bin/python bench/synth.py --quick        # < 1 min
    .venv/bin/python bench/synth.py --size 256 --episodes 2 --frames 500
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import cv2

from datakit.schema import CAMERAS, SEG_MEMBER
from datakit.synth import Autopilot, EvalScenarioConfig, SynthConfig, eval_scenarios, make_episode, synthesize
from datakit.synth.writer import encode_image

TARGET_FPS = 50.0


def _cpu() -> float:
    """CPU seconds of this process and its reaped children (the --workers pool)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _breakdown(cfg: SynthConfig, frames: int, tmp: Path) -> dict[str, float]:
    """Per-stage milliseconds per frame over one episode (same work as synthesize does)."""
    cv2.setNumThreads(1)
    world, pilot, renderer, _ = make_episode(cfg, 0)
    stages = dict(sim=0.0, render=0.0, encode=0.0, write=0.0)
    tmp.mkdir(parents=True, exist_ok=True)
    for t in range(frames):
        t0 = time.process_time()
        control = pilot(world)
        world.step(control)
        record = world.observation.to_measurement()
        t1 = time.process_time()
        images = renderer.render(world)
        t2 = time.process_time()
        blobs = {cam: encode_image(images[cam], "jpg", cfg.jpeg_quality) for cam in CAMERAS}
        blobs[SEG_MEMBER] = encode_image(images[SEG_MEMBER], "png", 0)
        text = json.dumps(record, separators=(",", ":"))
        t3 = time.process_time()
        for name, data in blobs.items():
            (tmp / f"{name}_{t % 8}.bin").write_bytes(data)
        (tmp / f"m_{t % 8}.json").write_text(text)
        t4 = time.process_time()
        for key, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            stages[key] += dt
    return {k: round(v / frames * 1000, 3) for k, v in stages.items()}


def _closed_loop(frames: int, size: int = 64) -> dict[str, float]:
    """CPU ms per step of World.step (20 vehicles + 20 pedestrians), of the front camera, of the autopilot."""
    cv2.setNumThreads(1)
    scenario = eval_scenarios(EvalScenarioConfig(routes=1, seed=0, size=size))[0]
    world, renderer, pilot = scenario.world(), scenario.renderer(), Autopilot()
    step = render = control = 0.0
    for _ in range(frames):
        t0 = time.process_time()
        c = pilot(world)
        t1 = time.process_time()
        world.step(c)
        t2 = time.process_time()
        renderer.render(world)
        t3 = time.process_time()
        control, step, render = control + t1 - t0, step + t2 - t1, render + t3 - t2
    ms = lambda v: round(v / frames * 1000, 3)  # noqa: E731
    return {"size": size, "vehicles": scenario.vehicles, "pedestrians": scenario.pedestrians, "frames": frames,
            "ms_per_step": ms(step), "ms_per_render": ms(render), "ms_per_autopilot": ms(control),
            "steps_per_cpu_s": round(frames / (step + render), 1)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 episode × 150 frames (< 1 min)")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--closed-loop-frames", type=int, default=1500, help="steps of the closed-loop measurement")
    args = ap.parse_args(argv)
    episodes, frames = (1, 150) if args.quick else (args.episodes, args.frames)
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        out = Path(tmp) / "raw"
        cfg = SynthConfig(out=out, episodes=episodes, frames=frames, size=args.size, seed=0, workers=args.workers)
        make_episode(cfg, 0)  # build the town layouts outside the timed run (cached per process)
        if cfg.towns > 1 and episodes > 1:
            make_episode(cfg, 1)
        cpu0, wall0 = _cpu(), time.perf_counter()
        summary = synthesize(cfg)
        cpu, wall = _cpu() - cpu0, time.perf_counter() - wall0
        total_bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        breakdown = _breakdown(cfg, min(frames, 150), Path(tmp) / "stages")
    closed_loop = _closed_loop(300 if args.quick else args.closed_loop_frames)
    n = summary.frames
    result = {
        "frames_per_s": round(n / wall, 1),
        "frames_per_cpu_s": round(n / cpu, 1),
        "size": args.size,
        "cameras": len(CAMERAS),
        "segmentation": 1,
        "episodes": episodes,
        "frames": n,
        "workers": args.workers,
        "seconds": round(wall, 2),
        "cpu_seconds": round(cpu, 2),
        "bytes_per_frame": round(total_bytes / n),
        "ms_per_frame": breakdown,
        "closed_loop": closed_loop,
        "target_frames_per_s": TARGET_FPS,
        "meets_target_per_core": n / cpu >= TARGET_FPS,
        "load_average_1m": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
