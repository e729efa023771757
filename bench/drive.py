"""Benchmark of ``datakit drive``: closed-loop throughput, batching, workers, and where a step's time goes.

Prints one JSON object. The policy is the paper's full ensemble (MPN + DPN + BRN, conv merge, speed head,
a window of 4 frames), untrained — throughput does not depend on the weights — at 64 and at 128 px, on
datasets whose front camera is logged at the same size; it drives the held-out evaluation routes (20
vehicles + 20 pedestrians) at a fixed 2.78 m/s with the episode-end rules relaxed (no stop at off-road or
collision, no route-deviation end), so every route runs exactly ``--steps`` steps and every configuration
does the same work.

- ``px64``/``px128``: ``route_steps_per_s`` with K = 8 routes stepping together in one process (wall
  clock, and per CPU-second of this process: ``route_steps_per_cpu_s``, what one core delivers when the
  machine is shared), and ``routes_per_min_paper``: the same rate in routes of the paper's protocol
  (0.65 km at 10 km/h = 2,340 steps at 10 Hz);
- ``batched_speedup``: K = 8 against one route at a time (K = 1), at 64 px (target ≥ 3), wall clock;
  ``batched_speedup_cpu`` the same per CPU-second (what other jobs on the machine disturb less);
- ``workers_speedup``: ``datakit drive`` with 2 worker processes against 1 on twice the routes with the same
  K (so both do the same work, in full batches), wall clock, the workers' start included but not the fork
  server's (once per process, ``first_drive_with_workers_s``) (target ≥ 1.7; needs two free cores: see
  ``load_average``);
- ``forward_ms_per_route``: the ensemble alone, CPU ms per route of a forward at K = 1 and K = 8 — its ratio
  bounds what batching can give;
- ``profile_ms_per_route_step``: one step of K = 8 routes at 64 px split into render, JPEG encode, decode
  (the run's preprocessing), EKF + normalisation, history window, batched forward (per route), PID,
  ``to_measurement`` and ``World.step``, CPU ms per route.

    .venv/bin/python bench/drive.py --quick        # about 2–3 min
    .venv/bin/python bench/drive.py --steps 300 --routes 16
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
from typing import Any

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from datakit.ingest import IngestConfig, ingest  # noqa: E402
from datakit.synth import EvalScenarioConfig, SynthConfig, eval_scenarios, synthesize  # noqa: E402
from datakit.synth.world import GEO_REFERENCE  # noqa: E402
from pipelines.drive.agent import AgentConfig  # noqa: E402
from pipelines.drive.rollout import EndRules, PolicyDriver, RouteJob, drive_routes  # noqa: E402
from pipelines.drive.run import DriveConfig, run  # noqa: E402
from pipelines.policy import load_policy  # noqa: E402
from tests.pipelines.policy.policies import make_policy_run  # noqa: E402

PAPER_ROUTE_STEPS = 2340       # 650 m at 2.78 m/s, 10 Hz
SPEED = 10.0 / 3.6             # m/s
TARGETS = {"batched_speedup": 3.0, "workers_speedup": 1.7}


def _cpu() -> float:
    return time.process_time()


def _policy(root: Path, size: int) -> Path:
    """A dataset logged at ``size`` px (one short episode: the camera and targets facts) and an untrained run."""
    raw, data = root / f"raw{size}", root / f"data{size}"
    synthesize(SynthConfig(out=raw, episodes=1, frames=8, size=size, seed=0, workers=1, vehicles=0, pedestrians=0))
    ingest(IngestConfig(raw=raw, out=data, val_fraction=0.0, split_seed=0, fsync=False))
    return make_policy_run(data, root / f"full-{size}", combo="mpn+dpn+brn", size=size, history=4, frame_skip=1)


def _scenarios(n: int, steps: int) -> list[Any]:
    return eval_scenarios(EvalScenarioConfig(routes=n, seed=0, route_length_m=650.0))


RULES = dict(stop_on_terminal=False, end_on_route_deviation=False, blocked_s=1e9)


def _stepping(run_dir: Path, scenarios: list[Any], steps: int, k: int, out: Path) -> dict[str, float]:
    """route-steps/s of drive_routes with K slots (one process, one thread)."""
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    policy = load_policy(run_dir)
    driver = PolicyDriver(policy, AgentConfig(dt=scenarios[0].dt, target_speed=SPEED), k)
    jobs = [RouteJob(sc, f"r{i:02d}", 0, out / f"k{k}" / f"r{i:02d}_s0") for i, sc in enumerate(scenarios)]
    t0, c0 = time.perf_counter(), _cpu()
    done = drive_routes(driver, jobs, k, EndRules(max_frames=steps, **RULES))
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    n = sum(r.steps for r in done)
    return {"route_steps": n, "route_steps_per_s": round(n / wall, 1), "route_steps_per_cpu_s": round(n / cpu, 1),
            "routes_per_min_paper": round(60 * n / wall / PAPER_ROUTE_STEPS, 2), "batch": k}


def _workers(run_dir: Path, routes: int, steps: int, workers: int, batch: int, out: Path) -> float:
    cfg = DriveConfig(run=str(run_dir), out=str(out), routes=routes, max_frames=steps, target_speed=SPEED,
                      baselines=False, workers=workers, batch=batch, n_boot=10, **RULES)
    t0 = time.perf_counter()
    run(cfg)
    return time.perf_counter() - t0


def _profile(run_dir: Path, scenario_list: list[Any], steps: int, k: int = 8) -> dict[str, float]:
    """CPU ms per route and step of each part of the closed loop (K routes stepping together)."""
    from datakit.synth import Control, Renderer, weather_named
    from datakit.synth.scenario import town_by_name
    from pipelines.drive.agent import Agent, encode_jpeg
    from pipelines.drive.rollout import front_camera_spec

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    policy = load_policy(run_dir)
    agent = Agent(policy, AgentConfig(dt=scenario_list[0].dt, target_speed=SPEED), slots=k)
    worlds = [sc.world() for sc in scenario_list[:k]]
    renderers = [Renderer(town_by_name(sc.town), [front_camera_spec(policy.camera)], weather_named(sc.weather),
                          seg_camera=None) for sc in scenario_list[:k]]
    for s in range(len(worlds)):
        agent.reset(s, GEO_REFERENCE)
    parts = dict.fromkeys(("render", "jpeg_encode", "decode_preprocess", "ekf", "window", "forward", "pid",
                           "to_measurement", "world_step"), 0.0)
    clock = time.process_time
    for _ in range(steps):
        for s, (w, r) in enumerate(zip(worlds, renderers)):
            t = clock()
            image = r.render(w)["rgb_front"]
            t1 = clock()
            data = encode_jpeg(image, 90)
            t2 = clock()
            frame = np.ascontiguousarray(policy.preprocess.image(data).transpose(2, 0, 1))
            t3 = clock()
            m = w.observation.to_measurement()
            t4 = clock()
            ego = agent.ego_state(s, m)
            t5 = clock()
            agent.push(s, frame, ego, w.observation.command)
            t6 = clock()
            for key, dt in zip(("render", "jpeg_encode", "decode_preprocess", "to_measurement", "ekf", "window"),
                               (t1 - t, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
                parts[key] += dt
        t = clock()
        waypoints, speed = agent.forward(range(k))
        parts["forward"] += clock() - t
        for s, w in enumerate(worlds):
            t = clock()
            out = agent.control(s, waypoints[s], None, w.ego.speed)
            t1 = clock()
            w.step(Control(out.steer, out.throttle, out.brake))
            parts["pid"] += t1 - t
            parts["world_step"] += clock() - t1
    n = steps * k
    out = {name: round(v / n * 1000, 3) for name, v in parts.items()}
    out["total"] = round(sum(out.values()), 3)
    return out


def _forward_only(run_dir: Path, repeats: int = 10) -> dict[str, float]:
    """The ensemble alone: ms per route of one forward at K = 1 and K = 8 (what bounds the batched speedup)."""
    torch.set_num_threads(1)
    policy = load_policy(run_dir)
    out = {}
    for k in (1, 8):
        x = torch.rand(k, policy.history, 1, policy.size, policy.size)
        ego, cmd = torch.zeros(k, policy.history, 6), torch.zeros(k, dtype=torch.long)
        with torch.inference_mode():
            policy.network(x, ego, cmd)
            t = time.process_time()
            for _ in range(repeats):
                policy.network(x, ego, cmd)
        out[f"k{k}"] = round((time.process_time() - t) / repeats / k * 1000, 2)
    out["ratio"] = round(out["k1"] / out["k8"], 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 routes × 60 steps (about 2–3 min)")
    ap.add_argument("--routes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    routes, steps = (8, 60) if args.quick else (args.routes, args.steps)
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        runs = {size: _policy(root, size) for size in (64, 128)}
        scenarios = _scenarios(routes, steps)
        res: dict[str, Any] = {}
        for size, run_dir in runs.items():
            res[f"px{size}"] = _stepping(run_dir, scenarios, steps, 8, root / f"step{size}")
        one = _stepping(runs[64], scenarios[: max(2, routes // 4)], steps, 1, root / "one")
        res["px64_one_at_a_time"] = one
        res["batched_speedup"] = round(res["px64"]["route_steps_per_s"] / one["route_steps_per_s"], 2)
        res["batched_speedup_cpu"] = round(res["px64"]["route_steps_per_cpu_s"] / one["route_steps_per_cpu_s"], 2)
        # K = routes / 4: one worker drives four full waves, each of two workers two (the same K, the same work)
        batch = max(1, (2 * routes) // 4)
        t1 = _workers(runs[64], 2 * routes, steps, 1, batch, root / "w1")
        # the fork server starts once per process (torch import, the held-out town): paid by the first drive
        # with workers, measured here on 2 routes × 5 steps, then excluded from the comparison
        t_start = _workers(runs[64], 2, 5, 2, 1, root / "w0")
        t2 = _workers(runs[64], 2 * routes, steps, 2, batch, root / "w2")
        res["workers"] = {"one_s": round(t1, 2), "two_s": round(t2, 2), "routes": 2 * routes, "steps": steps,
                          "batch": batch, "first_drive_with_workers_s": round(t_start, 2)}
        res["workers_speedup"] = round(t1 / t2, 2)
        res["forward_ms_per_route"] = {f"px{size}": _forward_only(run_dir) for size, run_dir in runs.items()}
        res["profile_ms_per_route_step"] = _profile(runs[64], scenarios, max(10, steps // 3))
        res["profile_ms_per_route_step_128"] = _profile(runs[128], scenarios, max(10, steps // 6))
    res["targets"] = TARGETS
    res["load_average"] = {"start": round(load, 2), "end": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    res["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
