"""The controller's ceiling: the PID fed ideal waypoints (the route 5 and 10 m ahead) on the held-out routes.

For each aim mode (``PIDConfig.hold``: all | far | none) and speed, drives every route of the evaluation set with
no traffic and prints JSON: completion, and the largest lateral offset from the lane centre inside right and
left turns (m; positive = inside the turn) and on straights — the error budget a learned policy has left.

With ``--traffic N`` (vehicles and pedestrians each, as ``drive --vehicles/--pedestrians``) the same car drives
among the evaluation traffic without ever braking — what a policy that steers perfectly completes under the
fixed-speed protocol, whose routes also end in collisions it cannot avoid (``ends`` counts each route's end).

    python bench/controller.py [--routes 8] [--seeds 0,1] [--speeds 2.78,5.0] [--traffic 0] [--length 250]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datakit.schema import ROAD_OPTION
from datakit.synth import Control
from datakit.synth.scenario import EvalScenarioConfig, eval_scenarios
from models.pid import HOLD_MODES, PIDConfig, PIDController
from pipelines.drive.rollout import EndMonitor, EndRules


def ideal_waypoints(world, ahead=(5.0, 10.0)) -> np.ndarray:
    """(2, 2) ego-frame points of the route ``ahead`` m past the ego's projection (x forward, y left)."""
    s, route, e = world.route_s, world.route, world.ego
    pts = np.array([route.point_at(min(s + d, route.length)) for d in ahead])        # (2, 2) world m
    dx, dy = pts[:, 0] - e.x, pts[:, 1] - e.y
    c, sn = math.cos(e.yaw), math.sin(e.yaw)
    return np.stack([c * dx + sn * dy, -sn * dx + c * dy], axis=1)


def drive(sc, hold: str, speed: float, reach: float) -> dict:
    """One route; returns its end and the largest inside offsets (m) per manoeuvre."""
    world = sc.world()
    pid = PIDController(PIDConfig(dt=sc.dt, hold=hold, reach_m=reach))
    monitor = EndMonitor(world, EndRules(), sc.max_frames)
    worst = {"right": 0.0, "left": 0.0, "straight": 0.0}
    end = None
    while end is None:
        e = world.ego
        steer, throttle, brake = pid.step(ideal_waypoints(world), e.speed, speed, (e.x, e.y, e.yaw))
        world.step(Control(steer, throttle, brake))
        c = world.route.crossing_at(world.route_s)
        if c is not None and c.junction:
            lateral = world.route_lateral          # left of the lane centre is positive
            if c.command == ROAD_OPTION["RIGHT"]:
                worst["right"] = max(worst["right"], -lateral)       # inside a right turn = right of centre
            elif c.command == ROAD_OPTION["LEFT"]:
                worst["left"] = max(worst["left"], lateral)
            else:
                worst["straight"] = max(worst["straight"], abs(lateral))
        end = monitor.check()
    return {"end": end[0], "completion": world.completion, **worst,
            "infractions": [ev.kind for ev in world.event_log]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--routes", type=int, default=8)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--speeds", default="2.78,5.0")
    ap.add_argument("--reach", type=float, default=PIDConfig().reach_m)
    ap.add_argument("--modes", default=",".join(HOLD_MODES))
    ap.add_argument("--traffic", type=int, default=0, help="vehicles and pedestrians each (drive's defaults: 8 in "
                    "tiny, 12 in small)")
    ap.add_argument("--length", type=float, default=250.0, help="route length, m (tiny 250, small 400)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    scenarios = [sc for seed in map(int, a.seeds.split(",")) for sc in eval_scenarios(
        EvalScenarioConfig(routes=a.routes, seed=seed, route_length_m=a.length, vehicles=a.traffic,
                           pedestrians=a.traffic, size=32))]
    out = {"routes": len(scenarios), "reach_m": a.reach, "traffic": a.traffic, "route_length_m": a.length,
           "modes": {}}
    for hold in a.modes.split(","):
        for speed in map(float, a.speeds.split(",")):
            runs = [drive(sc, hold, speed, a.reach) for sc in scenarios]
            out["modes"][f"{hold}@{speed:g}"] = {
                "goal": sum(r["end"] == "goal" for r in runs),
                "rc_mean_pct": round(100 * np.mean([r["completion"] for r in runs]), 1),
                "max_inside_right_m": round(max(r["right"] for r in runs), 3),
                "mean_worst_inside_right_m": round(float(np.mean([r["right"] for r in runs])), 3),
                "max_inside_left_m": round(max(r["left"] for r in runs), 3),
                "max_straight_m": round(max(r["straight"] for r in runs), 3),
                "infractions": sum(len(r["infractions"]) for r in runs),
                "ends": dict(sorted(Counter(r["end"] for r in runs).items()))}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
