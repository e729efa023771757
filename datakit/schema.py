"""The schema of datakit's records: versions, field names, member names and units, defined once.

Every other module refers to these constants instead of repeating string literals. The JSON
Schemas in ``schemas/`` are the normative description; this module mirrors their names.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

__all__ = [
    "RAW_SCHEMA_VERSION",
    "DATASET_SCHEMA_VERSION",
    "RAW_SCHEMA_VERSIONS",
    "DATASET_SCHEMA_VERSIONS",
    "CAMERAS",
    "SEG_MEMBER",
    "IMAGE_MEMBERS",
    "JSON_MEMBER",
    "NUM_SEG_CLASSES",
    "ROAD_OPTION",
    "BRANCHES",
    "BRANCH_OF_ROAD_OPTION",
    "LIGHT_STATES",
    "LEAD_BINS_M",
    "NUM_LEAD_CLASSES",
    "COMMAND_NAMES",
    "LIGHT_NAMES",
    "LEAD_CLASS_NAMES",
    "F",
    "S",
    "T",
    "load_json_schema",
    "sample_key",
    "parse_sample_key",
]

RAW_SCHEMA_VERSION = "1.2"      # schemas/measurement.schema.json, schemas/episode.schema.json
DATASET_SCHEMA_VERSION = "1.2"  # schemas/sample.schema.json, index.json layout
# Versions this datakit reads: each is additive to the one before (1.1: signed speed, target_speed,
# target_point; 1.2: route_options, and in samples the lane-centre targets of every branch;
# docs/raw-log-format.md § Versions), so every older record is a valid newer record.
RAW_SCHEMA_VERSIONS: tuple[str, ...] = ("1.0", "1.1", "1.2")
DATASET_SCHEMA_VERSIONS: tuple[str, ...] = ("1.0", "1.1", "1.2")

# Camera folder names in the native layout == member names in the shards (extension appended).
CAMERAS: tuple[str, ...] = ("rgb_front", "rgb_left", "rgb_right", "rgb_rear")
SEG_MEMBER = "seg_front"        # uint8 PNG of CARLA semantic tags
# Every image member of a frame, in sample order: native folder names == shard member names.
IMAGE_MEMBERS: tuple[str, ...] = (*CAMERAS, SEG_MEMBER)
JSON_MEMBER = "json"            # normalised measurement + derived targets
MEASUREMENTS_DIR = "measurements"
EPISODE_FILE = "episode.json"
NUM_SEG_CLASSES = 23            # CARLA tags 0..22

# CARLA's RoadOption enum (agents.navigation.local_planner.RoadOption).
ROAD_OPTION = {"VOID": -1, "LEFT": 1, "RIGHT": 2, "STRAIGHT": 3, "LANEFOLLOW": 4,
               "CHANGELANELEFT": 5, "CHANGELANERIGHT": 6}
# APN branches (paper: follow lane, straight, left, right) and the RoadOption → branch map;
# VOID and lane changes drive like lane following.
BRANCHES: tuple[str, ...] = ("follow", "straight", "left", "right")
BRANCH_OF_ROAD_OPTION = {-1: 0, 4: 0, 5: 0, 6: 0, 3: 1, 1: 2, 2: 3}

LIGHT_STATES: tuple[str, ...] = ("red", "yellow", "green", "none")
# Lead-vehicle distance classes (paper): [0,10) [10,20) [20,30) [30,40) [40,100] m; none → last.
LEAD_BINS_M: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0)
NUM_LEAD_CLASSES = 5

# Readable names of class values (stats tables, `datakit show`, reports).
COMMAND_NAMES = {v: k for k, v in ROAD_OPTION.items()}             # RoadOption int → name
LIGHT_NAMES: tuple[str, ...] = ("red/yellow", "green/none")        # light target 0, 1 (paper: 0 red/yellow,
#                                                                   1 green; no light → 1 is the authors' code)
LEAD_CLASS_NAMES: tuple[str, ...] = ("0-10 m", "10-20 m", "20-30 m", "30-40 m", "40-100 m/none")  # lead_class 0..4


class F:
    """Field names of the raw measurement record (``schemas/measurement.schema.json``)."""

    FRAME = "frame"                  # int, frame index within the episode
    TIMESTAMP = "timestamp"          # s, simulation time
    LOCATION = "location"            # [x, y, z] m, world frame
    ROTATION = "rotation"            # {roll, pitch, yaw} deg
    SPEED = "speed"                  # m/s, signed: negative while reversing
    VELOCITY = "velocity"            # [vx, vy, vz] m/s, world frame
    IMU = "imu"                      # {accelerometer [3] m/s², gyroscope [3] rad/s, compass rad}
    GNSS = "gnss"                    # {lat, lon, alt} deg, deg, m
    CONTROL = "control"              # {steer [-1,1], throttle [0,1], brake [0,1]}
    COMMAND = "command"              # int, CARLA RoadOption
    TARGET_SPEED = "target_speed"    # m/s, the speed the driving agent aimed for (1.1)
    TARGET_POINT = "target_point"    # [x, y, z] m, world frame: next sparse route target (1.1)
    ROUTE = "route"                  # [[x, y, z], ...] m, upcoming route waypoints, world frame
    ROUTE_OPTIONS = "route_options"  # {straight|left|right: [[x, y, z], ...]} m, world frame: the lane centre
    #                                  of each manoeuvre the next junction allows; {} = none within reach (1.2)
    TRAFFIC_LIGHT = "traffic_light"  # {state: red|yellow|green|none, affects_ego: bool}
    LEAD_VEHICLE = "lead_vehicle"    # {distance: m or null}
    EVENTS = "events"                # {collision: bool, lane_invasion: bool, red_light: bool, off_road: bool}
    DRIVER = "driver"                # "expert" | "policy": who drove from this frame in an on-policy episode (1.2)

    REQUIRED = (FRAME, TIMESTAMP, LOCATION, ROTATION, SPEED, CONTROL, COMMAND)
    OPTIONAL = (VELOCITY, IMU, GNSS, ROUTE, ROUTE_OPTIONS, TRAFFIC_LIGHT, LEAD_VEHICLE, EVENTS, TARGET_SPEED,
                TARGET_POINT)
    PROVENANCE = (DRIVER,)           # how the frame was made, not what was sensed (never reported missing)


class S:
    """Top-level fields of a processed sample's ``{key}.json`` (``schemas/sample.schema.json``)."""

    SCHEMA_VERSION = "schema_version"  # DATASET_SCHEMA_VERSION
    KEY = "key"                        # sample key, ``sample_key(episode, frame)``
    EPISODE = "episode"                # episode id
    FRAME = "frame"                    # frame index within the episode
    MEASUREMENT = "measurement"        # the raw measurement record (F names), as validated
    TARGETS = "targets"                # derived targets (T names)


class T:
    """Field names of the derived targets inside a processed sample's JSON (``targets``)."""

    WAYPOINTS = "waypoints"              # [[x, y] near, [x, y] far] m, ego frame (x forward, y left)
    WAYPOINTS_VALID = "waypoints_valid"  # [bool, bool]; False where the future path is too short
    WAYPOINTS_SOURCE = "waypoints_source"  # "route" (the logged route's lane centre) | "driven" (the driven path)
    BRANCH_WAYPOINTS = "branch_waypoints"  # 4 × [[x, y] near, [x, y] far] m, ego frame: every APN branch (1.2)
    BRANCH_WAYPOINTS_VALID = "branch_waypoints_valid"  # 4 × [bool, bool]
    LEAD_CLASS = "lead_class"            # int 0..4, or absent when the source has no lead info
    LIGHT = "light"                      # int: 0 red/yellow, 1 green or no light (the authors' code); absent
                                         # when unknown
    BRANCH = "branch"                    # int 0..3 (BRANCHES)
    EGO_STATE = "ego_state"              # [px, py, vx, vy, cos(yaw), sin(yaw)] normalised EKF output
    SPEED = "speed"                      # m/s (copy of the measurement speed)
    SPEED_AHEAD = "speed_ahead"          # m/s, logged speed speed_ahead_s later (the policy's target
    #                                      speed); absent where the episode ends first or a gap cuts it


_SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"


@cache
def load_json_schema(name: str) -> dict[str, Any]:
    """Load one of the versioned JSON Schemas shipped in ``schemas/``.

    Args:
        name: file stem, e.g. ``"measurement"`` for ``schemas/measurement.schema.json``.

    Returns:
        The parsed schema document.
    """
    path = _SCHEMA_DIR / f"{name}.schema.json"
    if not path.exists():  # installed non-editable: fall back to the packaged copy
        path = Path(__file__).resolve().parent / "_schemas" / f"{name}.schema.json"
    return json.loads(path.read_text())


def sample_key(episode: str, frame: int) -> str:
    """The WebDataset key of one frame: ``{episode}_{frame:06d}`` (no dots allowed)."""
    if "." in episode:
        raise ValueError(f"episode id {episode!r} must not contain '.' (WebDataset splits keys at dots)")
    return f"{episode}_{frame:06d}"


def parse_sample_key(key: str) -> tuple[str, int]:
    """Inverse of :func:`sample_key`."""
    episode, _, frame = key.rpartition("_")
    return episode, int(frame)
