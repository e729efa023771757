"""A CARLA leaderboard agent running a datakit policy: the same agent, camera mount, conversions and EKF.

For users with CARLA (``docs/carla.md``)::

    python leaderboard/leaderboard_evaluator.py --agent pipelines/drive/carla_agent.py --agent-config RUN …

It follows the leaderboard's ``AutonomousAgent`` interface (``leaderboard/autoagents/autonomous_agent.py``):
``setup(path_to_conf_file)`` loads the policy (the config is a run directory, or a JSON file
``{"run": RUN, "target_speed": 2.78, …}``); ``sensors()`` asks for the front camera exactly as the training
data logged it (size, fov, mount converted to CARLA's left-handed frame), an IMU, a GNSS and the speedometer;
``run_step(input_data, timestamp)`` turns ``input_data[id] = (frame, data)`` — camera BGRA uint8 (H, W, 4),
IMU ``[accel x, y, z, gyro x, y, z, compass]``, GNSS ``[lat, lon, alt]``, speedometer ``{"speed": m/s}`` —
into the native measurement record with ``datakit.formats.carla`` (y and yaw flip; angular rates flip x and
z), feeds :class:`~pipelines.drive.agent.Agent` (K = 1: JPEG at the logged quality, the run's
preprocessing, the ingest EKF, the PID) and returns a ``carla.VehicleControl``. The route comes from
``set_global_plan``; the command is the leaderboard's RoadOption of the plan point ahead (a route planner as
LBC and TransFuser use: pop the points within 4 m, take the next one's option).

``carla`` and ``leaderboard`` are imported only when present: without them the module still imports (a
stand-in ``VehicleControl`` and base class), so the project installs without CARLA and the agent is tested
by feeding it ``input_data`` built from the synthetic town.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from datakit.errors import ConfigError, InputNotFoundError, refuse_unknown_options
from datakit.formats.carla import collector_to_native, mount_to_carla
from datakit.ingest.kalman import geodetic_to_local
from datakit.runfiles import Obj, read_record
from datakit.schema import ROAD_OPTION, F
from pipelines.drive.agent import MAX_SPEED_MPS, Agent, AgentConfig, AgentInput
from pipelines.policy import FRONT, FrontCamera, Policy, load_policy

try:                                              # the CARLA Python API, when installed
    import carla  # type: ignore[import-not-found]

    VehicleControl: Any = carla.VehicleControl
except ImportError:
    carla = None

    class VehicleControl:  # type: ignore[no-redef]
        """Stand-in for ``carla.VehicleControl`` (the fields the leaderboard reads)."""

        def __init__(self, throttle: float = 0.0, steer: float = 0.0, brake: float = 0.0, hand_brake: bool = False,
                     reverse: bool = False, manual_gear_shift: bool = False, gear: int = 0) -> None:
            self.throttle, self.steer, self.brake = throttle, steer, brake
            self.hand_brake, self.reverse = hand_brake, reverse
            self.manual_gear_shift, self.gear = manual_gear_shift, gear

try:                                              # the leaderboard's agent base class, when installed
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent, Track  # type: ignore[import-not-found]
except ImportError:
    from enum import Enum

    class Track(Enum):  # type: ignore[no-redef]
        SENSORS = "SENSORS"
        MAP = "MAP"

    class AutonomousAgent:  # type: ignore[no-redef]
        """Stand-in for the leaderboard's base class: stores the plan as given (no downsampling)."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            self.track = Track.SENSORS
            self._global_plan: list[Any] | None = None
            self._global_plan_world_coord: list[Any] | None = None

        def set_global_plan(self, global_plan_gps: list[Any], global_plan_world_coord: list[Any]) -> None:
            self._global_plan = list(global_plan_gps)
            self._global_plan_world_coord = list(global_plan_world_coord)

__all__ = ["get_entry_point", "DatakitAgent", "CarlaAgentConfig", "CommandPlanner", "VehicleControl",
           "camera_sensor", "native_measurement", "LEADERBOARD_FPS"]

LEADERBOARD_FPS = 20.0        # the leaderboard's fixed simulation rate (frames/s)
SENSOR_IDS = {"camera": FRONT, "imu": "imu", "gnss": "gnss", "speed": "speed"}


def get_entry_point() -> str:
    """The agent class the leaderboard instantiates (its ``get_entry_point`` convention)."""
    return "DatakitAgent"


@dataclass
class CarlaAgentConfig:
    """``--agent-config``: a run directory, or a JSON file with these fields."""

    run: str = ""                          # the policy's run directory (datakit train-apn)
    checkpoint: str = "best"               # best | latest
    dataset: str = ""                      # the training dataset, if it moved
    target_speed: float | None = None      # m/s, fixed speed; None → the APN speed head
    max_speed: float = MAX_SPEED_MPS       # m/s, clamp of the speed head
    jpeg_quality: int = 90                 # JPEG quality of the camera (as the training data was logged)
    fps: float = LEADERBOARD_FPS           # simulation frames per s (the PID's period is 1 / fps)
    device: str = "cpu"                    # where the policy's network runs: cpu | cuda | auto

    @classmethod
    def read(cls, path: str | Path) -> "CarlaAgentConfig":
        """From a run directory (defaults otherwise) or a JSON file; unknown keys are an error."""
        p = Path(path)
        if p.is_dir():
            return cls(run=str(p))
        try:                                # bounded, regular files only, an object (datakit.runfiles)
            doc = read_record(p, "the agent config (a run directory or a JSON file)", Obj(), ConfigError)
        except InputNotFoundError as e:
            raise ConfigError(f"--agent-config {path}: neither a run directory nor a JSON file ({e})") from e
        refuse_unknown_options(cls, doc, f"--agent-config {path}")
        cfg = cls(**doc)
        if cfg.run and not Path(cfg.run).is_absolute():
            cfg.run = str((p.parent / cfg.run).resolve())
        return cfg


def camera_sensor(camera: FrontCamera, sensor_id: str = FRONT) -> dict[str, Any]:
    """The leaderboard sensor entry of a logged front camera: CARLA's frame is left-handed (y right, yaw
    clockwise), so y, roll and yaw flip; x, z and pitch (positive up in both) stay."""
    return {"type": "sensor.camera.rgb", **mount_to_carla(camera.to_dict()["mount"]), "width": camera.width,
            "height": camera.height, "fov": camera.fov, "id": sensor_id}


def native_measurement(frame: int, timestamp: float, imu: Sequence[float], gnss: Sequence[float], speed: float,
                       origin: Mapping[str, float]) -> dict[str, Any]:
    """The native measurement record of one leaderboard tick (what the EKF reads).

    IMU and GNSS go through :func:`datakit.formats.carla.collector_to_native` (the readers' conversion of CARLA
    records); the sensor track has no pose, so ``location`` is the GNSS fix projected around ``origin`` and
    ``rotation.yaw`` the compass heading — the EKF uses both only as fallbacks for a missing GNSS or IMU.
    """
    raw = {"imu": [float(v) for v in imu], "gnss": [float(v) for v in gnss], "speed": float(speed)}
    m, problems = collector_to_native(raw, frame, 0, 0.0, "roadoption", "input_data")
    if problems:
        raise ValueError("; ".join(problems))
    m[F.TIMESTAMP] = float(timestamp)
    x, y = geodetic_to_local(np.array([m[F.GNSS]["lat"]]), np.array([m[F.GNSS]["lon"]]), origin["lat"],
                             origin["lon"])[0]
    m[F.LOCATION] = [float(x), float(y), 0.0]
    m[F.ROTATION] = {"roll": 0.0, "pitch": 0.0, "yaw": math.degrees(math.pi / 2 - m[F.IMU]["compass"])}
    return m


def _road_option(option: Any) -> int:
    """A RoadOption (the leaderboard's enum, its name, or an int) as its int value."""
    value = getattr(option, "value", option)
    if isinstance(value, str):
        value = ROAD_OPTION[value.rsplit(".", 1)[-1].upper()]
    return int(value)


class CommandPlanner:
    """The route planner of the command: pops plan points the ego has come within ``min_distance`` of and
    reports the RoadOption of the next one (LBC's and TransFuser's ``RoutePlanner`` rule).

    Args:
        points: (N, 2) m, the plan in the local frame.
        commands: (N,) RoadOption ints of the points.
    """

    def __init__(self, points: np.ndarray, commands: Sequence[int], min_distance: float = 4.0,
                 max_distance: float = 50.0) -> None:
        self.route = deque(zip(np.asarray(points, np.float64).tolist(), [int(c) for c in commands]))
        self.min_distance, self.max_distance = min_distance, max_distance

    def command(self, xy: Sequence[float]) -> int:
        """The command at ego position ``xy`` (m, local frame)."""
        route = self.route
        if len(route) == 1:
            return route[0][1]
        pos = np.asarray(xy, np.float64)
        to_pop, farthest, along = 0, -math.inf, 0.0
        for i in range(1, len(route)):
            if along > self.max_distance:
                break
            along += math.dist(route[i][0], route[i - 1][0])
            d = math.dist(route[i][0], pos)
            if d <= self.min_distance and d > farthest:
                farthest, to_pop = d, i
        for _ in range(to_pop):
            if len(route) > 2:
                route.popleft()
        return route[1][1]


class DatakitAgent(AutonomousAgent):
    """The leaderboard agent (SENSORS track) driving a datakit policy."""

    def setup(self, path_to_conf_file: str) -> None:
        """Load the policy named by the agent config (a run directory or a JSON file)."""
        self.configure(CarlaAgentConfig.read(path_to_conf_file))

    def configure(self, config: CarlaAgentConfig) -> None:
        """Load the policy of ``config`` (what :meth:`setup` does with the file; ``datakit serve-policy`` calls
        it with the options its client sent).

        Raises:
            ConfigError: a nominal camera mount, or a frame period that is not a whole number of steps.
        """
        self.track = Track.SENSORS
        self.config = config
        self.policy: Policy = load_policy(self.config.run, self.config.checkpoint, self.config.dataset or None,
                                           device=self.config.device)
        self.policy.camera.require_mount(self.config.run,
                                         "CARLA cannot be given the camera the policy was trained on")
        dt = 1.0 / self.config.fps
        ratio = self.policy.dt / dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(f"the policy was trained on frames {self.policy.dt:g} s apart, which is not a whole "
                              f"number of {dt:g} s simulation steps")
        self.agent = Agent(self.policy, AgentConfig(dt=dt, target_speed=self.config.target_speed,
                                                    max_speed=self.config.max_speed,
                                                    jpeg_quality=self.config.jpeg_quality,
                                                    steps_per_frame=int(round(ratio))), slots=1)
        self._step = -1
        self._origin: dict[str, float] | None = None
        self._planner: CommandPlanner | None = None
        self._compass = 0.0
        self.last_command: int | None = None      # what the planner chose at the last tick (for overlays, tests)
        self.last_output: Any = None

    @classmethod
    def standalone(cls, config: CarlaAgentConfig) -> "DatakitAgent":
        """The agent outside the leaderboard (``datakit serve-policy``): configured, no base-class setup, the plan
        given with :meth:`set_plan`."""
        agent = cls.__new__(cls)
        agent._global_plan = agent._global_plan_world_coord = None
        agent.configure(config)
        return agent

    def set_plan(self, plan_gps: list[Any]) -> None:
        """The route as the leaderboard's ``set_global_plan`` leaves it (GPS points with RoadOptions, already
        downsampled): what a thin agent on the leaderboard's side forwards."""
        self._global_plan = list(plan_gps)

    @property
    def origin(self) -> dict[str, float] | None:
        """The GNSS origin of the EKF and the planner (the plan's first point), once the first tick ran."""
        return self._origin

    def sensors(self) -> list[dict[str, Any]]:
        """The front camera as logged for training, IMU, GNSS and speedometer at the simulation rate."""
        tick = 1.0 / self.config.fps
        return [camera_sensor(self.policy.camera, SENSOR_IDS["camera"]),
                {"type": "sensor.other.imu", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                 "sensor_tick": tick, "id": SENSOR_IDS["imu"]},
                {"type": "sensor.other.gnss", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0,
                 "sensor_tick": tick, "id": SENSOR_IDS["gnss"]},
                {"type": "sensor.speedometer", "reading_frequency": self.config.fps, "id": SENSOR_IDS["speed"]}]

    def _start(self) -> None:
        """First tick: the GNSS origin (the plan's first point) for the EKF and the planner."""
        plan = self._global_plan or []
        if not plan:
            raise ConfigError("DatakitAgent: no route (set_global_plan was not called)")
        gps = [p[0] for p in plan]
        self._origin = {"lat": float(gps[0]["lat"]), "lon": float(gps[0]["lon"])}
        xy = geodetic_to_local(np.array([g["lat"] for g in gps], np.float64),
                               np.array([g["lon"] for g in gps], np.float64), self._origin["lat"], self._origin["lon"])
        self._planner = CommandPlanner(xy, [_road_option(p[1]) for p in plan])
        self.agent.reset(0, self._origin)

    def run_step(self, input_data: Mapping[str, Any], timestamp: float) -> Any:
        """One tick: sensors → measurement record → agent → ``VehicleControl``."""
        self._step += 1
        if self._step == 0:
            self._start()
        assert self._origin is not None and self._planner is not None
        image = np.ascontiguousarray(input_data[SENSOR_IDS["camera"]][1][:, :, :3])         # BGRA → BGR
        imu = np.array(input_data[SENSOR_IDS["imu"]][1], np.float64)
        if not math.isfinite(imu[6]):          # CARLA's compass can be NaN on the first ticks: keep the last one
            imu[6] = self._compass
        self._compass = float(imu[6])
        speed = input_data[SENSOR_IDS["speed"]][1].get("speed") or 0.0
        m = native_measurement(self._step, timestamp, imu, input_data[SENSOR_IDS["gnss"]][1], speed, self._origin)
        command = self._planner.command(m[F.LOCATION][:2])
        out = self.agent.step({0: AgentInput(image, m, command)})[0]
        self.last_command, self.last_output = command, out
        return VehicleControl(throttle=float(out.throttle), steer=float(out.steer), brake=float(out.brake))

    def destroy(self) -> None:
        """Release the network."""
        self.agent = None  # type: ignore[assignment]
        self.policy = None  # type: ignore[assignment]
