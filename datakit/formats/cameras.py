"""Camera mounts of the producers whose logs datakit reads: presets from their public agent code,
``--camera`` overrides, and the *nominal* marker of a mount nobody knows.

Neither TransFuser/LBC route folders nor the paper's collector shards log where their cameras sat; the
agent that recorded them declared it in code (its ``sensors()`` list or its configuration file). A
:class:`CameraPreset` holds those numbers exactly as the producer wrote them — in CARLA's left-handed
vehicle frame (x forward, y right, z up; yaw clockwise seen from above) — and :func:`resolve_cameras`
turns them, or explicit overrides, into the native ``episode.json`` camera entries (right-handed: y
left, yaw counter-clockwise; :func:`datakit.formats.carla.mount_from_carla`). Each entry says where its
mount came from in ``mount_source``: ``preset NAME``, ``--camera``, or ``nominal`` — the origin with
the nominal yaw, which ``datakit show``, ``datakit drive`` and the CARLA agent refuse (no picture or
closed loop can be right about a camera at ground level). Sources are cited in ``docs/formats.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from datakit.errors import ConfigError
from datakit.formats.carla import NOMINAL_CAMERA_YAW, mount_from_carla
from datakit.schema import CAMERAS

__all__ = ["CarlaCamera", "CameraPreset", "PRESETS", "MOUNT_SOURCE", "NOMINAL", "CAMERA_FLAGS",
           "parse_camera", "check_camera_options", "resolve_cameras", "is_nominal", "nominal_reason"]

MOUNT_SOURCE = "mount_source"      # key of a camera entry: where its mount came from
NOMINAL = "nominal"                # ... not known: origin, nominal yaw (refused where the mount matters)
CAMERA_FLAGS = "--camera-preset or --camera"
_FRONT, _LEFT, _RIGHT, _REAR = CAMERAS


@dataclass(frozen=True)
class CarlaCamera:
    """One camera as a CARLA agent declares it: CARLA's vehicle frame (m; deg, yaw clockwise), fov, size."""

    x: float                       # m forward of the vehicle origin
    y: float                       # m right (CARLA)
    z: float                       # m up
    roll: float = 0.0              # deg (CARLA)
    pitch: float = 0.0             # deg, positive looks up
    yaw: float = 0.0               # deg, clockwise (CARLA)
    fov: float = 90.0              # deg, horizontal (CARLA's blueprint default when a producer sets none)
    width: int | None = None       # px the producer logs; None: whatever the files hold
    height: int | None = None

    def entry(self, width: int, height: int, source: str, roll_offset: float = 0.0) -> dict[str, Any]:
        """The native ``episode.json`` camera entry of logged ``width``×``height`` images.

        ``roll_offset`` (deg, native) is subtracted from the roll: images rotated counter-clockwise by
        that much on reading (the collector's ``rotate_images``) undo that much of a rolled mount.
        """
        mount = mount_from_carla(self.x, self.y, self.z, self.roll, self.pitch, self.yaw)
        mount["roll"] = (mount["roll"] - roll_offset + 180.0) % 360.0 - 180.0
        return {"width": width, "height": height, "fov": self.fov, "mount": mount, MOUNT_SOURCE: source}


@dataclass(frozen=True)
class CameraPreset:
    """The cameras one producer's agent declares, and where that code is (``docs/formats.md`` cites lines)."""

    name: str
    format: str                                     # the datakit reader its logs are read by
    cameras: dict[str, CarlaCamera]                 # schema member → mount as declared
    source: str                                     # repository@commit file:lines
    tiles: tuple[str, ...] = ()                     # members side by side in one logged image (left to right)
    notes: str = ""


def _cam(x: float, y: float, z: float, yaw: float, fov: float, w: int, h: int, roll: float = 0.0) -> CarlaCamera:
    return CarlaCamera(x, y, z, roll, 0.0, yaw, fov, w, h)


PRESETS: dict[str, CameraPreset] = {p.name: p for p in (
    # bradyz/leaderboard (the 2020_CARLA_challenge submodule) team_code/base_agent.py, BaseAgent.sensors:
    # rgb / rgb_left / rgb_right, 256×144 px, fov 90; saved by auto_pilot.py as rgb/, rgb_left/, rgb_right/.
    CameraPreset("lbc-2020", "transfuser", {
        _FRONT: _cam(1.3, 0.0, 1.3, 0.0, 90.0, 256, 144),
        _LEFT: _cam(1.2, -0.25, 1.3, -45.0, 90.0, 256, 144),
        _RIGHT: _cam(1.2, 0.25, 1.3, 45.0, 90.0, 256, 144)},
        "bradyz/leaderboard@7104247 team_code/base_agent.py:30-52"),
    # autonomousvision/transfuser branch cvpr2021, leaderboard/team_code/base_agent.py: _sensor_data 400×300
    # fov 100 (setup), sensors(): front (1.3, 0, 2.3), rear (-1.3, 0, 2.3) yaw 180, left/right yaw ∓60.
    CameraPreset("transfuser-2021", "transfuser", {
        _FRONT: _cam(1.3, 0.0, 2.3, 0.0, 100.0, 400, 300),
        _LEFT: _cam(1.3, 0.0, 2.3, -60.0, 100.0, 400, 300),
        _RIGHT: _cam(1.3, 0.0, 2.3, 60.0, 100.0, 400, 300),
        _REAR: _cam(-1.3, 0.0, 2.3, 180.0, 100.0, 400, 300)},
        "autonomousvision/transfuser@9a90951 (cvpr2021) leaderboard/team_code/base_agent.py:28-32,83-154"),
    # autonomousvision/transfuser branch 2022, team_code_autopilot/data_agent.py: cam_config 320×160 fov 60
    # (setup), sensors(): rgb_front/left/right at (1.3, 0, 2.3) yaw 0/-60/60; tick() concatenates left,
    # front, right into one image saved as rgb/NNNN.png (960×160), semantics/ likewise.
    CameraPreset("transfuser-2022", "transfuser", {
        _LEFT: _cam(1.3, 0.0, 2.3, -60.0, 60.0, 320, 160),
        _FRONT: _cam(1.3, 0.0, 2.3, 0.0, 60.0, 320, 160),
        _RIGHT: _cam(1.3, 0.0, 2.3, 60.0, 60.0, 320, 160)},
        "autonomousvision/transfuser@22b3ccd (2022) team_code_autopilot/data_agent.py:24-28,87-111,170-187",
        tiles=(_LEFT, _FRONT, _RIGHT),
        notes="rgb/ and semantics/ hold left|front|right side by side; read as three cameras"),
    # HemuManju/carla-data-collector experiment_config.yaml vehicle.sensors.rgb: 256×256, no fov (90, the
    # blueprint's default), transform '1.25,0,1.85,-90,0,0' = x, y, z, roll, pitch, yaw
    # (core/sensors/sensor.py: carla.Rotation(t[4], t[5], t[3])): a camera rolled by -90°.
    CameraPreset("collector", "collector", {
        _FRONT: _cam(1.25, 0.0, 1.85, 0.0, 90.0, 256, 256, roll=-90.0)},
        "HemuManju/carla-data-collector@cc692dc experiment_config.yaml:54-58, core/sensors/sensor.py:60-73",
        notes="the camera is rolled: read with --rotate-images 90 for upright frames"),
)}


def parse_camera(text: str) -> tuple[str, CarlaCamera]:
    """``NAME:x,y,z,roll,pitch,yaw,fov`` (CARLA's vehicle frame, as an agent's ``sensors()`` writes it).

    Raises:
        ConfigError: not of that form, an unknown camera name, or a value out of range.
    """
    name, sep, values = str(text).partition(":")
    parts = values.split(",") if sep else []
    try:
        numbers = [float(v) for v in parts]
    except ValueError:
        numbers = []
    if len(numbers) != 7 or not all(math.isfinite(v) for v in numbers):
        raise ConfigError(f"--camera {text!r}: expected NAME:x,y,z,roll,pitch,yaw,fov (m, deg; CARLA's vehicle frame "
                          f"as the agent's sensors() declares it), e.g. {_FRONT}:1.3,0,2.3,0,0,0,100")
    if name not in CAMERAS:
        raise ConfigError(f"--camera {text!r}: camera must be one of {', '.join(CAMERAS)}, got {name!r}")
    x, y, z, roll, pitch, yaw, fov = numbers
    if not 0 < fov <= 180:
        raise ConfigError(f"--camera {text!r}: fov must be in (0, 180] deg, got {fov:g}")
    if z <= 0:
        raise ConfigError(f"--camera {text!r}: z must be above the ground (> 0 m), got {z:g}")
    return name, CarlaCamera(x, y, z, roll, pitch, yaw, fov)


def check_camera_options(preset: str, cameras: Mapping[str, Any], reader: str) -> None:
    """Validate a reader's ``camera_preset`` and ``cameras`` options (its config's ``__post_init__``).

    Raises:
        ConfigError: an unknown preset, one for another reader, or an override that does not parse.
    """
    if preset:
        p = PRESETS.get(preset)
        if p is None:
            raise ConfigError(f"--camera-preset: expected one of {', '.join(PRESETS)}, got {preset!r}")
        if p.format != reader:
            raise ConfigError(f"--camera-preset {preset}: a preset of {p.format} logs, but the input is read as "
                              f"{reader} (presets of {reader}: "
                              f"{', '.join(n for n, q in PRESETS.items() if q.format == reader) or 'none'})")
    if not isinstance(cameras, Mapping):
        raise ConfigError(f"cameras: expected {{camera: [x, y, z, roll, pitch, yaw, fov]}}, got {cameras!r:.60}")
    for name, values in cameras.items():
        parse_camera(f"{name}:{','.join(str(v) for v in values)}" if isinstance(values, (list, tuple)) else str(values))


def resolve_cameras(sizes: Mapping[str, tuple[int, int]], preset: str, overrides: Mapping[str, Any],
                    fov_default: float, roll_offset: float = 0.0) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """The ``episode.json`` camera entries of the cameras a reader found, and problems with them.

    Args:
        sizes: member → (width, height) px of the images as read.
        preset: a :data:`PRESETS` name, or "".
        overrides: member → ``[x, y, z, roll, pitch, yaw, fov]`` (CARLA's frame), from ``--camera``.
        fov_default: deg recorded for a nominal camera.
        roll_offset: deg the reader rotated every image counter-clockwise (see :meth:`CarlaCamera.entry`).

    Returns:
        ``(cameras, problems)``: an override wins, then the preset, else the nominal entry; a preset whose
        size disagrees with the logged images is a problem (the wrong preset), naming both sizes.
    """
    p = PRESETS.get(preset) if preset else None
    out: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    for member, (w, h) in sizes.items():
        if member in overrides:
            values = overrides[member]
            _, cam = parse_camera(f"{member}:{','.join(str(v) for v in values)}")
            out[member] = cam.entry(w, h, "--camera", roll_offset)
        elif p is not None and member in p.cameras:
            cam = p.cameras[member]
            if cam.width is not None and (cam.width, cam.height) != (w, h):
                problems.append(f"{member} images are {w}×{h} px, but --camera-preset {p.name} declares "
                                f"{cam.width}×{cam.height} px ({p.source}): logs of another producer? pass the "
                                f"matching preset or --camera {member}:x,y,z,roll,pitch,yaw,fov")
            out[member] = cam.entry(w, h, f"preset {p.name}", roll_offset)
        else:
            out[member] = {"width": w, "height": h, "fov": fov_default,
                           "mount": {"x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0,
                                     "yaw": NOMINAL_CAMERA_YAW[member]}, MOUNT_SOURCE: NOMINAL}
    return out, problems


def is_nominal(camera: Mapping[str, Any]) -> bool:
    """Whether a camera entry's mount is not known: marked nominal, or (datasets ingested before the marker)
    at or below the ground, where no producer mounts a camera."""
    mount = camera.get("mount") or {}
    z = mount.get("z")
    return camera.get(MOUNT_SOURCE) == NOMINAL or not isinstance(z, (int, float)) or z <= 0


def nominal_reason(camera: str, where: str, what: str) -> str:
    """The one-line refusal of a nominal mount: what cannot be done, and the flags that fix it."""
    names = "|".join(PRESETS)
    return (f"{where}: the {camera} camera's mount is nominal (the raw logs do not record it), so {what}; "
            f"re-ingest the raw logs with --camera-preset {names} (the producer's mount) or --camera "
            f"{camera}:x,y,z,roll,pitch,yaw,fov (docs/formats.md § Camera mounts)")
