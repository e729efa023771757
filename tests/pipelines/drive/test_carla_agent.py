"""The CARLA leaderboard agent, fed ``input_data`` in the leaderboard's form built from the synthetic town."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from datakit.errors import ConfigError
from datakit.schema import F
from datakit.synth import Control, EvalScenarioConfig, Renderer, eval_scenarios, weather_named
from datakit.synth.scenario import town_by_name
from datakit.synth.world import EARTH_RADIUS, GEO_REFERENCE
from pipelines.drive import carla_agent
from pipelines.drive.agent import Agent, AgentConfig, AgentInput
from pipelines.drive.carla_agent import CarlaAgentConfig, CommandPlanner, DatakitAgent, camera_sensor, get_entry_point
from pipelines.drive.rollout import front_camera_spec
from pipelines.policy import FrontCamera


def _gps(xy: np.ndarray) -> list[dict[str, float]]:
    """The synthetic town's GNSS projection (world.py) of world points, as the leaderboard's plan holds them."""
    lat0 = GEO_REFERENCE["lat"]
    lat = lat0 + np.degrees(xy[:, 1] / EARTH_RADIUS)
    lon = GEO_REFERENCE["lon"] + np.degrees(xy[:, 0] / (EARTH_RADIUS * math.cos(math.radians(lat0))))
    return [{"lat": float(a), "lon": float(o), "z": 0.0} for a, o in zip(lat, lon)]


def _input_data(record: dict, image_bgr: np.ndarray, frame: int) -> dict:
    """What the leaderboard's sensor interface hands run_step: CARLA's left-handed IMU, BGRA camera."""
    (ax, ay, az), (gx, gy, gz) = record[F.IMU]["accelerometer"], record[F.IMU]["gyroscope"]
    imu = np.array([ax, -ay, az, -gx, gy, -gz, record[F.IMU]["compass"]], np.float64)
    gnss = np.array([record[F.GNSS]["lat"], record[F.GNSS]["lon"], record[F.GNSS]["alt"]], np.float64)
    return {"rgb_front": (frame, cv2.cvtColor(image_bgr, cv2.COLOR_BGR2BGRA)), "imu": (frame, imu),
            "gnss": (frame, gnss), "speed": (frame, {"speed": record[F.SPEED]})}


def test_the_leaderboard_interface() -> None:
    assert get_entry_point() == "DatakitAgent" and hasattr(carla_agent, "VehicleControl")
    for name in ("setup", "sensors", "run_step", "destroy", "set_global_plan"):
        assert callable(getattr(DatakitAgent, name))
    cam = camera_sensor(FrontCamera(width=64, height=48, fov=100.0, x=1.3, y=0.5, z=2.3, roll=1.0, pitch=-10.0,
                                    yaw=30.0))
    assert cam == {"type": "sensor.camera.rgb", "x": 1.3, "y": -0.5, "z": 2.3, "roll": -1.0, "pitch": -10.0,
                   "yaw": -30.0, "width": 64, "height": 48, "fov": 100.0, "id": "rgb_front"}


def test_the_route_planner_gives_the_plan_commands() -> None:
    sc = eval_scenarios(EvalScenarioConfig(routes=1, seed=2, route_length_m=300.0, vehicles=0, pedestrians=0))[0]
    route = sc.world().route
    s = np.arange(0.0, route.length, 2.0)
    plan = np.array([route.point_at(v) for v in s])
    planner = CommandPlanner(plan, [route.command_at(v) for v in s])
    truth = [route.command_at(v + 4.0) for v in np.arange(0.0, route.length - 10.0, 1.0)]
    got = [planner.command(route.point_at(v)) for v in np.arange(0.0, route.length - 10.0, 1.0)]
    assert {1, 2, 3} & set(got) and np.mean(np.array(got) == np.array(truth)) > 0.9


def test_it_drives_the_policy_as_the_drive_agent_does(policy_run: Path, tmp_path: Path) -> None:
    config = tmp_path / "agent.json"
    config.write_text(json.dumps({"run": str(policy_run), "target_speed": 2.78, "fps": 10.0}))
    agent = DatakitAgent()
    agent.setup(str(config))
    sensors = agent.sensors()
    assert [s["type"] for s in sensors] == ["sensor.camera.rgb", "sensor.other.imu", "sensor.other.gnss",
                                            "sensor.speedometer"]
    assert len({s["id"] for s in sensors}) == 4 and sensors[0]["width"] == agent.policy.camera.width
    sc = eval_scenarios(EvalScenarioConfig(routes=1, seed=1, route_length_m=150.0, vehicles=2, pedestrians=2))[0]
    world = sc.world()
    s = np.arange(0.0, world.route.length, 2.0)
    plan_xy = np.array([world.route.point_at(v) for v in s])
    agent.set_global_plan(list(zip(_gps(plan_xy), [world.route.command_at(v) for v in s])), [])
    renderer = Renderer(town_by_name(sc.town), [front_camera_spec(agent.policy.camera)], weather_named(sc.weather),
                        seg_camera=None)
    reference = None
    for frame in range(25):
        record, image = world.observation.to_measurement(), renderer.render(world)["rgb_front"]
        control = agent.run_step(_input_data(record, image, frame), record[F.TIMESTAMP])
        if reference is None:         # the drive's agent with the same GNSS origin: the same numbers, bit for bit
            reference = Agent(agent.policy, AgentConfig(dt=0.1, target_speed=2.78), slots=1)
            reference.reset(0, agent.origin)
        ref = reference.step({0: AgentInput(image, record, agent.last_command)})[0]
        assert np.array_equal(agent.last_output.waypoints, ref.waypoints)
        assert (control.steer, control.throttle, control.brake) == (ref.steer, ref.throttle, ref.brake)
        world.step(Control(control.steer, control.throttle, control.brake))
    assert world.distance_m > 1.0
    agent.destroy()


def test_agent_config_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"run": "x", "speed": 3}))
    with pytest.raises(ConfigError, match="unknown option"):
        CarlaAgentConfig.read(bad)
    assert CarlaAgentConfig.read(tmp_path).run == str(tmp_path)


def test_a_policy_of_a_nominal_camera_is_refused_naming_the_flags(policy_run: Path, tmp_path: Path) -> None:
    from tests.pipelines.policy.policies import nominal_camera_copy

    run = nominal_camera_copy(policy_run, tmp_path / "nominal")
    with pytest.raises(ConfigError, match="CARLA cannot be given the camera .* --camera-preset lbc-2020"):
        DatakitAgent().setup(str(run))
