"""The controller chain of the closed loop on the held-out town: the PID fed the waypoints a perfect APN would
predict (the route's own points 5 and 10 m ahead, in the ego frame) must complete every route. A policy cannot
drive better than its controller lets it; this is the ceiling the learned policies are measured under."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datakit.synth import Control
from datakit.synth.scenario import EvalScenarioConfig, eval_scenarios
from models.pid import PIDConfig, PIDController
from pipelines.drive.rollout import EndMonitor, EndRules


def _ideal_waypoints(world, ahead=(5.0, 10.0)) -> np.ndarray:
    """(2, 2) ego-frame points of the route ``ahead`` m past the ego's projection (x forward, y left)."""
    s, route, e = world.route_s, world.route, world.ego
    pts = np.array([route.point_at(min(s + d, route.length)) for d in ahead])        # (2, 2) world m
    dx, dy = pts[:, 0] - e.x, pts[:, 1] - e.y
    c, sn = math.cos(e.yaw), math.sin(e.yaw)
    return np.stack([c * dx + sn * dy, -sn * dx + c * dy], axis=1)


@pytest.mark.parametrize("speed", [2.5, 5.0])
def test_the_pid_on_ideal_waypoints_completes_every_held_out_route(speed: float) -> None:
    scenarios = eval_scenarios(EvalScenarioConfig(routes=4, seed=3, route_length_m=250.0, vehicles=0,
                                                  pedestrians=0, size=32))
    ends = []
    for sc in scenarios:
        world = sc.world()
        pid = PIDController(PIDConfig(dt=sc.dt))          # the paper's (CARLA's) gains, unchanged
        monitor = EndMonitor(world, EndRules(), sc.max_frames)
        end = None
        while end is None:
            steer, throttle, brake = pid.step(_ideal_waypoints(world), world.ego.speed, speed)
            world.step(Control(steer, throttle, brake))
            end = monitor.check()
        ends.append((end[0], round(world.completion, 3), [ev.kind for ev in world.event_log]))
    assert all(kind == "goal" for kind, _, _ in ends), ends
    assert not any("off_road" in kinds or "lane_invasion" in kinds for _, _, kinds in ends), ends
