"""The controller chain of the closed loop on the held-out town: the PID fed the waypoints a perfect APN would
predict (the route's own points 5 and 10 m ahead, in the ego frame) must complete every route, and stay near the
lane centre through the turns: a policy cannot drive better than its controller lets it, and whatever margin the
controller uses up is error budget the policy no longer has."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from datakit.schema import ROAD_OPTION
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


@functools.cache
def _drive_all(speed: float, hold: str) -> tuple[list, float, float]:
    """Every route of a held-out set: (ends, largest offset inside a right turn m, inside a left turn m)."""
    scenarios = eval_scenarios(EvalScenarioConfig(routes=4, seed=3, route_length_m=250.0, vehicles=0,
                                                  pedestrians=0, size=32))
    ends, right, left = [], 0.0, 0.0
    for sc in scenarios:
        world = sc.world()
        pid = PIDController(PIDConfig(dt=sc.dt, hold=hold))       # the paper's (CARLA's) gains, unchanged
        monitor = EndMonitor(world, EndRules(), sc.max_frames)
        end = None
        while end is None:
            e = world.ego
            steer, throttle, brake = pid.step(_ideal_waypoints(world), e.speed, speed, (e.x, e.y, e.yaw))
            world.step(Control(steer, throttle, brake))
            c = world.route.crossing_at(world.route_s)
            if c is not None and c.command == ROAD_OPTION["RIGHT"]:
                right = max(right, -world.route_lateral)          # right of the lane centre = inside a right turn
            elif c is not None and c.command == ROAD_OPTION["LEFT"]:
                left = max(left, world.route_lateral)
            end = monitor.check()
        ends.append((end[0], round(world.completion, 3), [ev.kind for ev in world.event_log]))
    return ends, right, left


@pytest.mark.parametrize("speed", [2.78, 5.0])
def test_the_pid_on_ideal_waypoints_completes_every_route_near_the_lane_centre(speed: float) -> None:
    ends, right, left = _drive_all(speed, "all")
    assert all(kind == "goal" for kind, _, _ in ends), ends
    assert not any("off_road" in kinds or "lane_invasion" in kinds for _, _, kinds in ends), ends
    # measured 0.36-0.44 m inside right turns (radius ≈ 5 m) and ≤ 0.4 m inside left turns on 16 routes
    # (bench/controller.py); the lane's half width less the car's is 0.8 m
    assert right <= 0.6 and left <= 0.6, (right, left)


def test_re_aiming_every_step_runs_inside_right_turns() -> None:
    """Why the waypoints are held: re-aimed at w5 every step, the car pursues a point sliding along the curve."""
    ends, right, _ = _drive_all(2.78, "none")
    assert all(kind == "goal" for kind, _, _ in ends), ends
    held = _drive_all(2.78, "all")[1]
    assert right > 0.8 and right > 2 * held, (right, held)      # measured 0.99 m vs 0.42 m
