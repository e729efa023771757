"""Benchmark of the closed loop's CPU cost per route-step, split by part, for this tree and a baseline commit.

Prints one JSON object. The drive is the tiny preset's (``make demo``): a BRN-only policy (narrow BRN, 64 px,
a window of 3 frames 2 apart, trained a few hundred steps on a small synthetic dataset, fixed 10 km/h) over
``EvalScenarioConfig(routes=8, vehicles=8, pedestrians=8, size=64)``, the 8 routes stepping together (K = 8)
with the default end rules, one thread. Each measurement runs in a fresh process importing one tree's code:

- ``drive``: CPU ms per route-step of the whole ``drive_routes`` call, split into ``setup`` (each route's
  world and renderer), ``render`` (the front camera), ``jpeg`` (JPEG encode + the run's decode),
  ``to_measurement``, ``ekf``, ``window`` (history + batch row), ``forward`` (the batched network, per
  route), ``control`` (PID), ``world_step`` and ``other`` (the rest: end checks, route files, glue);
- ``synth``: CPU ms per frame of ``synthesize`` (one worker, four cameras + segmentation, JPEG/PNG and files)
  at the tiny preset's 64 px and at 256 px (``bench/synth.py``'s size);
- ``identical``: whether the route logs, every image the policy saw, and every synth file (but the run's
  ``config.json``, which records its temporary folder) have the same sha256 in every run of both trees (the
  speed-up must not move a byte).

With ``--baseline REF`` the commit ``REF`` is exported (``git archive``) and measured in the same run,
alternating with this tree ``--repeats`` times; ``speedup`` is the baseline's median CPU ms per route-step over
this tree's, with the spread of the per-repeat ratios.

    .venv/bin/python bench/closedloop.py --baseline 4786354 --repeats 5     # about 5 min
    .venv/bin/python bench/closedloop.py --quick                            # this tree only, < 1 min
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parent.parent
ROUTES, VEHICLES, PEDESTRIANS, SIZE = 8, 8, 8, 64
SPEED = 10.0 / 3.6            # m/s, the tiny preset's fixed target speed
TARGET_SPEEDUP = 1.7
PARTS = ("setup", "render", "jpeg", "to_measurement", "ekf", "window", "forward", "control", "world_step")


# ---- the policy (built once, by this tree) -------------------------------------------------------------------
def _policy(root: Path, steps: int) -> Path:
    """The tiny preset's BRN-only policy, trained ``steps`` Adam steps on 6 short synthetic episodes at 64 px."""
    sys.path.insert(0, str(ROOT))
    from datakit.ingest import IngestConfig, ingest
    from datakit.synth import SynthConfig, synthesize
    from models import BRNConfig
    from tests.pipelines.policy.policies import make_policy_run

    synthesize(SynthConfig(out=root / "raw", episodes=6, frames=150, size=SIZE, seed=0, workers=1, vehicles=4,
                           pedestrians=20, turn_bias=0.6, steer_noise=0.3))
    ingest(IngestConfig(raw=root / "raw", out=root / "data", val_fraction=0.0, split_seed=0, fsync=False))
    return make_policy_run(root / "data", root / "brn", combo="brn", size=SIZE, history=3, frame_skip=2,
                           steps=steps, brn=BRNConfig(stem_channels=16, widths=(32, 64, 128, 256)))


def _export(ref: str, dest: Path) -> Path:
    """The tree of commit ``ref`` under ``dest`` (``git archive``, no checkout touched)."""
    dest.mkdir(parents=True)
    archive = dest.with_suffix(".tar")
    with archive.open("wb") as f:
        subprocess.run(["git", "-C", str(ROOT), "archive", ref], stdout=f, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(dest, filter="data")
    archive.unlink()
    return dest


# ---- one measurement (a fresh process importing ``tree``) -------------------------------------------------------
class _Timers:
    """CPU seconds per part, timing the outermost timed call only (a part inside another counts once)."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(PARTS, 0.0)
        self._inside = False

    def wrap(self, owner: Any, name: str, part: str, after: Callable[[Any], None] | None = None) -> None:
        real = getattr(owner, name)
        clock = time.process_time

        def timed(*args: Any, **kwargs: Any) -> Any:
            if self._inside:
                return real(*args, **kwargs)
            self._inside = True
            t = clock()
            try:
                out = real(*args, **kwargs)
            finally:
                self.seconds[part] += clock() - t
                self._inside = False
            if after is not None:
                after(out)
            return out

        setattr(owner, name, timed)


def _digest_files(root: Path, names: tuple[str, ...] | None = None, skip: tuple[str, ...] = ()) -> str:
    """sha256 over the files under ``root`` (relative path, then bytes), those called ``names`` or all but ``skip``."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and (names is None or p.name in names) and p.relative_to(root).as_posix() not in skip:
            h.update(p.relative_to(root).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def _measure_drive(policy_dir: Path, out: Path) -> dict[str, Any]:
    import cv2
    import torch

    from datakit.synth import EvalScenarioConfig, Observation, Renderer, World, eval_scenarios
    from datakit.synth.scenario import Scenario
    from pipelines.drive import rollout
    from pipelines.drive.agent import Agent, AgentConfig
    from pipelines.drive.rollout import PolicyDriver, RouteJob, drive_routes
    from pipelines.policy import load_policy

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    timers, seen = _Timers(), hashlib.sha256()

    def look(images: dict) -> None:
        for name, image in sorted(images.items()):
            seen.update(name.encode())
            seen.update(image.tobytes())

    def look_all(frames: list) -> None:
        for images in frames:
            look(images)

    for owner, name, part, after in ((Scenario, "world", "setup", None), (Renderer, "__init__", "setup", None),
                                     (Renderer, "render", "render", look), (World, "step", "world_step", None),
                                     (Observation, "to_measurement", "to_measurement", None),
                                     (Agent, "frame", "jpeg", None), (Agent, "ego_state", "ekf", None),
                                     (Agent, "push", "window", None), (Agent, "forward", "forward", None),
                                     (Agent, "control", "control", None)):
        timers.wrap(owner, name, part, after)
    if hasattr(rollout, "render_many"):          # the closed loop renders its K routes together
        timers.wrap(rollout, "render_many", "render", look_all)
    scenarios = eval_scenarios(EvalScenarioConfig(routes=ROUTES, vehicles=VEHICLES, pedestrians=PEDESTRIANS,
                                                  size=SIZE))
    policy = load_policy(policy_dir)
    driver = PolicyDriver(policy, AgentConfig(dt=scenarios[0].dt, target_speed=SPEED), ROUTES)
    jobs = [RouteJob(sc, f"r{i:02d}", 0, out / f"r{i:02d}_s0") for i, sc in enumerate(scenarios)]
    cpu0, wall0 = time.process_time(), time.perf_counter()
    done = drive_routes(driver, jobs, ROUTES)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    n = sum(r.steps for r in done)
    ms = {part: 1000 * s / n for part, s in timers.seconds.items()}
    ms["other"] = 1000 * cpu / n - sum(ms.values())
    return {"route_steps": n, "cpu_ms_per_route_step": 1000 * cpu / n, "wall_ms_per_route_step": 1000 * wall / n,
            "parts_ms": ms, "ends": sorted(r.end for r in done),
            "digests": {"route_logs": _digest_files(out, ("route.json", "events.jsonl")), "images": seen.hexdigest()}}


def _measure_synth(out: Path, size: int, frames: int) -> dict[str, Any]:
    import resource

    from datakit.synth import SynthConfig, make_episode, synthesize

    cfg = SynthConfig(out=out, episodes=2, frames=frames, size=size, seed=0, workers=1, vehicles=4,
                      turn_bias=0.6, steer_noise=0.3)
    make_episode(cfg, 0)
    make_episode(cfg, 1)           # the town layouts, cached per process, outside the timed run
    cpu0 = time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime
    summary = synthesize(cfg)
    cpu = time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime - cpu0
    return {"size": size, "frames": summary.frames, "cpu_ms_per_frame": 1000 * cpu / summary.frames,
            "digest": _digest_files(out, skip=("config.json",))}      # config.json records the (temporary) out


def _measure(tree: Path, policy_dir: Path, synth_frames: int) -> dict[str, Any]:
    sys.path.insert(0, str(tree))
    import datakit

    if not Path(datakit.__file__).resolve().is_relative_to(tree.resolve()):
        raise RuntimeError(f"imported datakit from {datakit.__file__}, not from {tree}")
    with tempfile.TemporaryDirectory(prefix="bench_closedloop_") as tmp:
        res: dict[str, Any] = {"drive": _measure_drive(policy_dir, Path(tmp) / "drive")}
        if synth_frames:
            res["synth"] = {f"px{size}": _measure_synth(Path(tmp) / f"synth{size}", size, synth_frames)
                            for size in (SIZE, 256)}
    return res


# ---- the comparison ---------------------------------------------------------------------------------------------
def _spread(values: list[float]) -> dict[str, float]:
    return {"median": round(statistics.median(values), 3), "min": round(min(values), 3),
            "max": round(max(values), 3)}


def _summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    drive = [r["drive"] for r in runs]
    out: dict[str, Any] = {
        "cpu_ms_per_route_step": _spread([d["cpu_ms_per_route_step"] for d in drive]),
        "parts_ms": {p: _spread([d["parts_ms"][p] for d in drive]) for p in (*PARTS, "other")},
        "route_steps": drive[0]["route_steps"], "ends": drive[0]["ends"],
    }
    if "synth" in runs[0]:
        out["synth_cpu_ms_per_frame"] = {k: _spread([r["synth"][k]["cpu_ms_per_frame"] for r in runs])
                                         for k in runs[0]["synth"]}
    return out


def _fingerprint(run: dict[str, Any]) -> dict[str, Any]:
    synth = {k: v["digest"] for k, v in run.get("synth", {}).items()}
    return {**run["drive"]["digests"], "steps": run["drive"]["route_steps"], "synth": synth}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default="", help="a commit to measure against in the same run (git archive)")
    ap.add_argument("--repeats", type=int, default=3, help="measurements of each tree, alternating")
    ap.add_argument("--train-steps", type=int, default=300, help="Adam steps of the policy (it drives better)")
    ap.add_argument("--synth-frames", type=int, default=100, help="frames per synth episode (2 episodes); 0: none")
    ap.add_argument("--quick", action="store_true", help="this tree once, a policy of 100 steps, synth 40 frames")
    ap.add_argument("--measure", nargs=2, metavar=("TREE", "POLICY"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        print(json.dumps(_measure(Path(args.measure[0]), Path(args.measure[1]), args.synth_frames)))
        return
    if args.quick:
        args.repeats, args.train_steps, args.synth_frames = 1, 100, 40
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_closedloop_") as tmp:
        root = Path(tmp)
        policy = _policy(root / "policy", args.train_steps)
        trees = {"after": ROOT}
        if args.baseline:
            trees = {"before": _export(args.baseline, root / "baseline"), **trees}
        runs: dict[str, list[dict[str, Any]]] = {label: [] for label in trees}
        for i in range(args.repeats):
            for label in (list(trees) if i % 2 == 0 else list(trees)[::-1]):   # alternate the order
                cmd = [sys.executable, str(Path(__file__).resolve()), "--measure", str(trees[label]), str(policy),
                       "--synth-frames", str(args.synth_frames)]
                proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp,
                                      env={**os.environ, "PYTHONPATH": str(trees[label])})
                if proc.returncode:
                    raise RuntimeError(f"{label} measurement failed:\n{proc.stderr}")
                runs[label].append(json.loads(proc.stdout.splitlines()[-1]))
    res: dict[str, Any] = {label: _summary(r) for label, r in runs.items()}
    prints = [_fingerprint(r) for rs in runs.values() for r in rs]
    res["identical"] = all(p == prints[0] for p in prints)
    res["digests"] = prints[0]
    if "before" in runs:
        before = [r["drive"]["cpu_ms_per_route_step"] for r in runs["before"]]
        after = [r["drive"]["cpu_ms_per_route_step"] for r in runs["after"]]
        res["speedup"] = {"median": round(statistics.median(before) / statistics.median(after), 3),
                          **{k: v for k, v in _spread([b / a for b, a in zip(before, after)]).items() if k != "median"},
                          "target": TARGET_SPEEDUP}
        if "synth" in runs["before"][0]:
            res["synth_speedup"] = {
                k: round(statistics.median([r["synth"][k]["cpu_ms_per_frame"] for r in runs["before"]])
                         / statistics.median([r["synth"][k]["cpu_ms_per_frame"] for r in runs["after"]]), 3)
                for k in runs["before"][0]["synth"]}
        res["baseline"] = args.baseline
    res["repeats"] = args.repeats
    res["load_average"] = {"start": round(load, 2), "end": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
