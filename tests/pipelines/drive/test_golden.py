"""Pinned bytes: a short closed-loop drive's route logs, against digests of the code before the closed-loop
speed-up (the perf brief: "every output byte unchanged").

The driver follows the route's lane centre with a nudge from its front camera (the brightness balance of
the image's lower left and right halves), so every rendered pixel feeds back into where the car goes; the
images it saw are pinned as well (a pixel that moves the car less than the logs' millimetres still shows
there). It is torch-free, PID-free and autopilot-free, so only the world, the renderer and the rollout can
move these bytes. A change meant to move them recomputes the digests: the assertion message prints them.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Mapping

import numpy as np

from datakit.synth import Control, EvalScenarioConfig, World, eval_scenarios, front_camera
from pipelines.drive.baselines import Decision, Driver
from pipelines.drive.rollout import RouteJob, drive_routes

PINNED = {"route_logs": "83b59a230b3be9c0212fae6b9f091fd1b2bfc87aff6a02490ef76b63821dbc44",   # + route.json place
          "images": "28582bb442bcfacec2d8eb1701d896605d10ff14102bfa95550e3b9e23b15eb8"}


class _Eyes(Driver):
    """Pure pursuit 6 m ahead on the route, nudged towards the brighter half of the image below the horizon."""

    name = "eyes"

    def __init__(self, size: int) -> None:
        self.camera = front_camera(size)
        self.seen = hashlib.sha256()          # every image it was given, in order

    def act(self, worlds: Mapping[int, World], images: Mapping[int, np.ndarray]) -> dict[int, Decision | Exception]:
        out: dict[int, Decision | Exception] = {}
        for slot, world in worlds.items():
            self.seen.update(images[slot].tobytes())
            low = images[slot][images[slot].shape[0] // 2:].astype(np.int64)
            half = low.shape[1] // 2
            balance = (low[:, half:].sum() - low[:, :half].sum()) / low.size / 255.0
            e, (x, y) = world.ego, world.observation.route[3]
            c, s = math.cos(e.yaw), math.sin(e.yaw)
            err = math.atan2(-(x - e.x) * s + (y - e.y) * c, (x - e.x) * c + (y - e.y) * s)   # rad, left +
            steer = float(np.clip(-1.5 * err + 2.0 * balance, -1.0, 1.0))                  # CARLA's sign: right +
            out[slot] = Decision(Control(steer, 0.5 if e.speed < 5.0 else 0.0))
        return out


def drive_digests(out: Path) -> tuple[dict[str, str], list[str]]:
    """sha256 of the route logs (path, then bytes, sorted by path) and of the images the driver saw; the ends."""
    scenarios = eval_scenarios(EvalScenarioConfig(routes=3, seed=1, route_length_m=150.0, vehicles=8, pedestrians=8))
    jobs = [RouteJob(sc, f"r{i:02d}", 1, out / f"r{i:02d}_s1") for i, sc in enumerate(scenarios)]
    driver = _Eyes(64)
    done = drive_routes(driver, jobs, slots=2)
    h = hashlib.sha256()
    for path in sorted(out.rglob("*")):
        if path.name in ("route.json", "events.jsonl"):
            h.update(path.relative_to(out).as_posix().encode())
            h.update(path.read_bytes())
    return {"route_logs": h.hexdigest(), "images": driver.seen.hexdigest()}, sorted(f"{r.end}:{r.steps}" for r in done)


def test_a_short_drive_s_route_logs_are_pinned(tmp_path: Path) -> None:
    digests, ends = drive_digests(tmp_path)
    assert digests == PINNED, f"the route logs or the frames the driver saw moved ({ends}): {digests}"
