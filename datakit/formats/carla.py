"""Conversions shared by the readers of CARLA-recorded logs: left-handed CARLA frame → native frame,
CARLA 0.8 / 0.9 command conventions → RoadOption, segmentation lists → PNG, per-episode absences.

CARLA's world frame is left-handed (x east, y south); the native frame is right-handed (x east,
y north), so positions and velocities flip y, yaw flips sign, and angular rates (a pseudovector)
flip x and z (``docs/formats.md``). Nothing here reads files.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, Mapping

import cv2
import numpy as np

from datakit.formats.base import RawFrame
from datakit.imagesize import declared_size
from datakit.limits import DEFAULT_LIMITS
from datakit.schema import CAMERAS, IMAGE_MEMBERS, ROAD_OPTION, F

__all__ = ["CARLA08_TO_ROAD_OPTION", "CONVENTIONS", "COLLECTOR_KEYS", "decide_convention", "command_of",
           "collector_to_native", "truthy", "rotate_image", "image_shape", "seg_list_png",
           "estimate_geo_reference", "missing_of", "mount_from_carla", "mount_to_carla", "number_field", "brake_field",
           "flag_field",
           "signed_speed", "EARTH_R", "NOMINAL_CAMERA_YAW", "SPEED_NOISE_MPS"]

EARTH_R = 6378137.0   # m, as in docs/raw-log-format.md
# m/s: CARLA's speedometer at standstill (measured on LBC's public sample route: |v| from 1e-10 to
# 4e-5 m/s while stopped, of either sign). Readings below this are numerical noise and become 0.0;
# anything larger is kept with its sign (negative: reversing or rolling back), docs/formats.md.
SPEED_NOISE_MPS = 1e-4
# Camera yaw in the body frame (deg, counter-clockwise) recorded when a format logs no mount (nominal).
NOMINAL_CAMERA_YAW = dict(zip(CAMERAS, (0.0, 90.0, -90.0, 180.0)))   # front, left, right, rear

# CARLA 0.8 planner directions (2 follow, 3 left, 4 right, 5 straight, 0 reach goal) → RoadOption.
CARLA08_TO_ROAD_OPTION = {0: ROAD_OPTION["VOID"], 2: ROAD_OPTION["LANEFOLLOW"], 3: ROAD_OPTION["LEFT"],
                          4: ROAD_OPTION["RIGHT"], 5: ROAD_OPTION["STRAIGHT"]}
CONVENTIONS = ("auto", "roadoption", "carla08")

# Collector JSON keys mapped by collector_to_native (others are listed as unmapped_keys).
COLLECTOR_KEYS = frozenset({"throttle", "steer", "brake", "speed", "location", "moving_direction", "velocity",
                            "waypoints", "direction", "modified_direction", "traffic_light_state",
                            "affected_by_traffic_light", "dist_to_vehicle", "collision", "imu", "gnss", "semseg"})


def truthy(v: Any) -> bool:
    """A logged flag: bools, numbers (-1 is the collector's "none"), or any non-zero element of a list.

    Never raises: a value that is none of these is False here (segmentation uses this), and
    :func:`collector_to_native` reports it as a problem.
    """
    if isinstance(v, (list, tuple, np.ndarray)):
        try:
            return bool(np.any(np.asarray(v, dtype=float) != 0))
        except (TypeError, ValueError, OverflowError):
            return False
    if isinstance(v, bool) or (isinstance(v, (int, float)) and math.isfinite(v)):
        return bool(v) and v != -1
    return False


def _flag_problem(v: Any) -> bool:
    """True when a logged flag is none of the kinds :func:`truthy` understands (→ a frame problem)."""
    if isinstance(v, bool) or (isinstance(v, (int, float)) and math.isfinite(v)):
        return False
    if isinstance(v, (list, tuple, np.ndarray)):
        try:
            arr = np.asarray(v, dtype=float)
        except (TypeError, ValueError, OverflowError):
            return True
        return not bool(np.all(np.isfinite(arr)))
    return True


def command_value(raw: dict[str, Any]) -> Any:
    """The routing command of a collector record: ``modified_direction`` (used for training), else ``direction``."""
    return raw.get("modified_direction", raw.get("direction"))


def decide_convention(values: list[Any]) -> tuple[str, str]:
    """Choose the command convention of an episode from its command values.

    RoadOption uses -1, 1..6 with LANEFOLLOW = 4 most common; CARLA 0.8 uses 0, 2..5 with follow = 2 most
    common. Values only one convention has decide; otherwise the most frequent of 2 and 4 decides.

    Returns:
        ``(convention, reason)``.
    """
    ints = Counter(int(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)
                   and math.isfinite(v) and float(v).is_integer())
    only_road = sorted(v for v in ints if v in (-1, 1, 6))
    if only_road:
        return "roadoption", f"values {only_road} exist only in RoadOption"
    if 0 in ints:
        return "carla08", "value 0 (REACH_GOAL) exists only in the CARLA 0.8 planner"
    if ints[2] != ints[4]:
        conv = "carla08" if ints[2] > ints[4] else "roadoption"
        return conv, f"most frequent follow-lane candidate: 2 x{ints[2]} vs 4 x{ints[4]}"
    return "roadoption", "ambiguous (no 0/-1/1/6 and as many 2 as 4): assumed RoadOption"


def command_of(v: Any, convention: str, where: str) -> tuple[int | None, str | None]:
    """One command value (number or ``"RoadOption.X"`` string) → RoadOption int, or ``(None, problem)``."""
    if isinstance(v, str):                                  # e.g. "RoadOption.LANEFOLLOW" or "LANEFOLLOW"
        name = v.rsplit(".", 1)[-1].upper()
        return (ROAD_OPTION[name], None) if name in ROAD_OPTION else (None, f"{where}: unknown command {v!r}")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not float(v).is_integer():
        return None, f"{where}: command must be an integer, got {v!r}"
    c = int(v)
    if convention == "carla08":
        if c not in CARLA08_TO_ROAD_OPTION:
            return None, f"{where}: command {c} is not a CARLA 0.8 direction (0, 2, 3, 4, 5)"
        return CARLA08_TO_ROAD_OPTION[c], None
    if c not in ROAD_OPTION.values():
        return None, f"{where}: command {c} is not a RoadOption value (-1, 1..6)"
    return c, None


def _vec(raw: dict[str, Any], key: str, n: int, where: str, problems: list[str]) -> list[float] | None:
    if key not in raw:
        return None
    try:
        v = np.asarray(raw[key], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        problems.append(f"{where}: {key} must be a list of {n} numbers, got {raw[key]!r}")
        return None
    if v.size < n:
        problems.append(f"{where}: {key} must have {n} numbers, got {v.size}")
        return None
    return [float(x) for x in v[:n]]


def number_field(raw: dict[str, Any], key: str, where: str, problems: list[str]) -> float | None:
    """``raw[key]`` as a float; None when absent, or (with a problem naming ``where``) when not a number."""
    if key not in raw:
        return None
    v = raw[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        problems.append(f"{where}: {key} must be a number, got {_shown(v)}")
        return None
    return float(v)


def brake_field(raw: dict[str, Any], key: str, where: str, problems: list[str]) -> float | None:
    """A brake command as logged: a number in [0, 1], or the boolean TransFuser's and LBC's experts
    write (``brake = self._should_brake()``; CARLA applies ``float(brake)``), mapped to 1.0 / 0.0."""
    if key in raw and isinstance(raw[key], bool):
        return 1.0 if raw[key] else 0.0
    if key in raw and raw[key] is not None and not isinstance(raw[key], (int, float)):
        problems.append(f"{where}: {key} must be a number in [0, 1] or a boolean, got {_shown(raw[key])}")
        return None
    return number_field(raw, key, where, problems)


def flag_field(raw: dict[str, Any], key: str, where: str, problems: list[str]) -> bool | None:
    """A logged flag: a boolean, or the integer 0/1 some loggers write; None when absent, a problem otherwise."""
    if key not in raw:
        return None
    v = raw[key]
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and v in (0, 1):
        return bool(v)
    problems.append(f"{where}: {key} must be a boolean (true/false or 0/1), got {_shown(v)}")
    return None


def signed_speed(v: float, noise_mps: float = SPEED_NOISE_MPS) -> float:
    """A signed forward speed with CARLA's standstill noise (``|v| < noise_mps``) set to 0.0."""
    return 0.0 if abs(v) < noise_mps else v


def _shown(v: Any) -> str:
    if isinstance(v, (dict, list, tuple, np.ndarray)):
        return f"a {type(v).__name__}"
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def collector_to_native(raw: dict[str, Any], frame: int, tick: int, tick_s: float, convention: str, where: str,
              heading: list[float] | None = None,
              speed_noise_mps: float = SPEED_NOISE_MPS) -> tuple[dict[str, Any], list[str]]:
    """Map one collector JSON record (CARLA frame) to a native measurement (right-handed, SI).

    Args:
        raw: the decoded JSON member.
        frame: frame index within the episode.
        tick: simulator tick of the sample (its key).
        tick_s: seconds per tick.
        convention: "roadoption" or "carla08" for ``direction``/``modified_direction``.
        where: source name for problems.
        heading: one-element list carrying the last valid yaw (deg) across frames; used while the
            heading vector is zero (standing still), updated otherwise.
        speed_noise_mps: |speed| below this is standstill noise and becomes 0.0 (signed otherwise).

    Returns:
        ``(measurement, problems)``; fields absent from ``raw`` stay absent.
    """
    p: list[str] = []
    m: dict[str, Any] = {F.FRAME: frame, F.TIMESTAMP: round(tick * tick_s, 9)}
    loc = _vec(raw, "location", 3, where, p)
    if loc is not None:
        m[F.LOCATION] = [loc[0], -loc[1], loc[2]]
    fwd = _vec(raw, "moving_direction", 3, where, p)
    if fwd is not None:
        norm = math.hypot(*fwd)
        if norm > 1e-6:
            yaw = math.degrees(math.atan2(-fwd[1], fwd[0]))
            pitch = math.degrees(math.asin(max(-1.0, min(1.0, fwd[2] / norm))))
            if heading is not None:
                heading[:] = [yaw]
            m[F.ROTATION] = {"roll": 0.0, "pitch": pitch, "yaw": yaw}
        elif heading:
            m[F.ROTATION] = {"roll": 0.0, "pitch": 0.0, "yaw": heading[0]}
        else:
            p.append(f"{where}: moving_direction is zero and no earlier heading: yaw unknown")
    speed = number_field(raw, "speed", where, p)
    if speed is not None:
        m[F.SPEED] = signed_speed(speed, speed_noise_mps) if math.isfinite(speed) else speed
    vel = _vec(raw, "velocity", 3, where, p)
    if vel is not None:
        m[F.VELOCITY] = [vel[0], -vel[1], vel[2]]
    control = {k: v for k in ("steer", "throttle") if (v := number_field(raw, k, where, p)) is not None}
    brake = brake_field(raw, "brake", where, p)
    if brake is not None:
        control["brake"] = brake
    if control:
        m[F.CONTROL] = control
    cmd = command_value(raw)
    if cmd is not None:
        c, prob = command_of(cmd, convention, where)
        if prob:
            p.append(prob)
        else:
            m[F.COMMAND] = c
    if "waypoints" in raw and loc is not None:
        try:
            wps = np.asarray(raw["waypoints"], dtype=float).reshape(-1, 3)
            m[F.ROUTE] = [[float(x), -float(y), loc[2]] for x, y, _ in wps]
        except (TypeError, ValueError):
            p.append(f"{where}: waypoints must be a list of [x, y, yaw], got {raw['waypoints']!r}")
    if "traffic_light_state" in raw:
        state = raw["traffic_light_state"]
        state = "none" if state in (-1, None, "-1", "none", "None") else str(state).lower()
        if state not in ("red", "yellow", "green", "none"):
            p.append(f"{where}: traffic_light_state must be red, yellow, green or -1, "
                     f"got {raw['traffic_light_state']!r}")
        else:
            affects = raw.get("affected_by_traffic_light", state != "none")
            if _flag_problem(affects):
                p.append(f"{where}: affected_by_traffic_light must be a boolean, got {_shown(affects)}")
            else:
                m[F.TRAFFIC_LIGHT] = {"state": state, "affects_ego": truthy(affects)}
    if "dist_to_vehicle" in raw:
        d = number_field(raw, "dist_to_vehicle", where, p)
        if d is not None:
            m[F.LEAD_VEHICLE] = {"distance": None if d < 0 else d}
    if "collision" in raw:
        if _flag_problem(raw["collision"]):
            p.append(f"{where}: collision must be a boolean, a number or a list of numbers, "
                     f"got {_shown(raw['collision'])}")
        else:
            m[F.EVENTS] = {"collision": truthy(raw["collision"])}
    imu = _vec(raw, "imu", 7, where, p)
    if imu is not None:
        ax, ay, az, gx, gy, gz, compass = imu
        # Reflection y → −y: accelerations flip y; angular rates (a pseudovector) flip x and z.
        m[F.IMU] = {"accelerometer": [ax, -ay, az], "gyroscope": [-gx, gy, -gz], "compass": compass}
    gnss = _vec(raw, "gnss", 3, where, p)
    if gnss is not None:
        m[F.GNSS] = {"lat": gnss[0], "lon": gnss[1], "alt": gnss[2]}
    return m, p


def rotate_image(data: bytes, k: int, flags: int) -> bytes:
    """Decode, rotate by ``k`` × 90° counter-clockwise and re-encode as PNG (lossless).

    Raises:
        ValueError: the bytes do not decode.
    """
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise ValueError("image does not decode")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(np.rot90(img, k)))
    assert ok
    return buf.tobytes()


def image_shape(data: bytes) -> tuple[int, int] | None:
    """(H, W) of an encoded image from its header (never decoded), or None when it has none."""
    header = declared_size(data)
    return None if header is None else (header.height, header.width)


def seg_list_png(values: Any, shape: tuple[int, int] | None, k: int, where: str,
                 max_pixels: int = DEFAULT_LIMITS.max_image_pixels) -> tuple[bytes | None, str | None]:
    """Encode a flat list of class ids as a uint8 PNG of ``shape`` (else a square), rotated by ``k`` × 90°.

    Returns:
        ``(png, None)`` or ``(None, problem)``; never raises for any value.
    """
    if not isinstance(values, (list, tuple, np.ndarray)):
        return None, f"{where}: semseg must be a flat list of integer class ids, got {_shown(values)}"
    try:
        flat = np.asarray(values).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        return None, f"{where}: semseg must be a flat list of integers"
    if flat.size == 0:
        return None, f"{where}: semseg is empty (expected H*W class ids)"
    if flat.size > max_pixels:
        return None, f"{where}: semseg has {flat.size:,} values, more than max_image_pixels ({max_pixels:,})"
    if flat.dtype.kind not in "iuf" or (flat.dtype.kind == "f" and not np.all(np.mod(flat, 1) == 0)):
        return None, f"{where}: semseg must be a list of integer class ids"
    if shape is None or shape[0] * shape[1] != flat.size:
        side = math.isqrt(flat.size)
        if side * side != flat.size:
            return None, (f"{where}: semseg has {flat.size} values, which is not H*W of the front image "
                          f"{shape} nor a square")
        shape = (side, side)
    if flat.min() < 0 or flat.max() > 255:
        return None, f"{where}: semseg class ids must be in 0..255 to fit a uint8 PNG, got {flat.min()}..{flat.max()}"
    img = np.ascontiguousarray(np.rot90(flat.astype(np.uint8).reshape(shape), k))
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        return None, f"{where}: semseg could not be encoded as a PNG"
    return buf.tobytes(), None


def estimate_geo_reference(frames: list[RawFrame]) -> dict[str, float] | None:
    """Origin of the native GNSS projection implied by the first frame with location and GNSS.

    CARLA does not log its map's geo reference; inverting ``docs/raw-log-format.md``'s projection at one
    frame recovers it, so GNSS stays usable downstream (documented in docs/formats.md).
    """
    for f in frames:
        m = f.measurement or {}
        if F.GNSS in m and F.LOCATION in m:
            g, (x, y, z) = m[F.GNSS], m[F.LOCATION]
            lat0 = g["lat"] - math.degrees(y / EARTH_R)
            lon0 = g["lon"] - math.degrees(x / (EARTH_R * math.cos(math.radians(lat0))))
            if all(math.isfinite(v) for v in (lat0, lon0, g["alt"] - z)):
                return {"lat": lat0, "lon": lon0, "alt": g["alt"] - z}
    return None


def missing_of(frames: list[RawFrame]) -> list[str]:
    """Sensors and optional fields no frame of the episode has (reported once per episode)."""
    missing = [m for m in IMAGE_MEMBERS if not any(m in f.images for f in frames)]
    missing += [k for k in F.OPTIONAL if not any(k in (f.measurement or {}) for f in frames)]
    return missing


def mount_from_carla(x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> dict[str, float]:
    """A camera mount as a CARLA agent declares it (left-handed vehicle frame: y right, yaw clockwise) → the
    native ``episode.json`` mount (right-handed: y left, yaw counter-clockwise): y, roll and yaw flip; x, z
    and pitch (positive up in both) stay. Its own inverse: :func:`mount_to_carla`."""
    return {"x": float(x), "y": -float(y) + 0.0, "z": float(z), "roll": -float(roll) + 0.0, "pitch": float(pitch),
            "yaw": -float(yaw) + 0.0}


def mount_to_carla(mount: Mapping[str, float]) -> dict[str, float]:
    """A native mount → CARLA's ``sensors()`` fields ``x, y, z, roll, pitch, yaw`` (inverse of
    :func:`mount_from_carla`)."""
    return mount_from_carla(mount["x"], mount["y"], mount["z"], mount["roll"], mount["pitch"], mount["yaw"])
