"""Writers of the external raw-log formats for tests: collector WebDataset shards and TransFuser route folders.

Independent of the readers (plain ``tarfile``, ``gzip``, ``json``, OpenCV): they write what the
real collectors write, including the awkward variants (gzip tar named ``.tar``, jsonpickle values,
a rolled camera, position jumps, collision resets, key gaps, missing sensors, ``.json.gz``,
non-strict JSON). Records are in CARLA's left-handed frame, as the collectors log them.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = ["CollectorSample", "collector_record", "encode_jsonpickle", "write_collector_shard", "LBC_SAMPLE_SPEEDS",
           "expert_drive", "write_lbc_route", "write_transfuser2021_route", "write_transfuser2022_route",
           "write_collector_series", "nonstrict_dumps", "write_transfuser_route", "transfuser_record",
           "make_image", "rotate_stored"]

TICK_S = 0.1
TICKS_PER_SAMPLE = 3


def make_image(h: int, w: int, seed: int, channels: int = 3) -> np.ndarray:
    """A smooth deterministic image (compresses like a photo; JPEG keeps it recognisable)."""
    yy, xx = np.mgrid[0:h, 0:w]
    chans = [((xx * (3 + c) + yy * (5 + seed % 7) + seed * 11 + c * 40) % 256) for c in range(channels)]
    img = np.stack(chans, axis=-1).astype(np.uint8)
    return img[:, :, 0] if channels == 1 else img


def rotate_stored(img: np.ndarray) -> np.ndarray:
    """How a camera rolled by −90° stores an upright view: rotated 90° clockwise."""
    return np.ascontiguousarray(np.rot90(img, -1))


def encode_jsonpickle(value: Any) -> Any:
    """Encode numpy arrays and scalars the way jsonpickle's numpy extension does."""
    if isinstance(value, np.ndarray):
        return {"py/object": "numpy.ndarray", "dtype": str(value.dtype), "values": value.tolist()}
    if isinstance(value, np.generic):
        return {"py/object": f"numpy.{value.dtype}", "value": value.item()}
    if isinstance(value, dict):
        return {k: encode_jsonpickle(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [encode_jsonpickle(v) for v in value]
    return value


def collector_record(tick: int, x: float, y: float, yaw_deg: float, speed: float, *, direction: int = 2,
                     seg: np.ndarray | None = None, collision: bool = False, drop: tuple[str, ...] = (),
                     light: Any = -1, dist_to_vehicle: float = -1.0) -> dict[str, Any]:
    """One collector JSON record in CARLA's frame (left-handed, yaw clockwise seen from above).

    ``direction`` is written to both ``direction`` and ``modified_direction``; keys in ``drop`` are left
    out (older collector versions); values are numpy types so jsonpickle encoding has work to do.
    """
    yr = math.radians(yaw_deg)
    fwd = np.array([math.cos(yr), math.sin(yr), 0.0])
    rec: dict[str, Any] = {
        "throttle": np.float64(0.5), "steer": np.float64(-0.1 + 0.3 * math.sin(0.01 * tick)), "brake": 0.0,
        "speed": np.float64(speed), "acceleration": [0.1, 0.0, 0.0],
        "location": np.array([x, y, 0.5]), "moving_direction": fwd, "velocity": fwd * speed,
        "waypoints": np.array([[x + 2.0 * k * fwd[0], y + 2.0 * k * fwd[1], yaw_deg] for k in range(1, 6)]),
        "direction": float(direction), "modified_direction": float(direction),
        "traffic_light_state": light, "affected_by_traffic_light": light != -1,
        "vehicle_state": dist_to_vehicle >= 0, "dist_to_vehicle": dist_to_vehicle,
        "walker_state": False, "dist_to_walker": -1, "collision": collision, "obstacle": False,
        "imu": [0.2, 0.3, 9.81, 0.01, 0.02, 0.05, (math.pi / 2 + yr) % (2 * math.pi)],
        "gnss": [49.0 - y / 111000.0, 8.0 + x / 73000.0, 0.5],
    }
    if seg is not None:
        rec["semseg"] = seg.reshape(-1).tolist()
    for k in drop:
        rec.pop(k, None)
    return rec


@dataclass
class CollectorSample:
    """One shard sample: its tick, JSON record and encoded images by member suffix."""

    tick: int
    record: dict[str, Any]
    images: dict[str, bytes] = field(default_factory=dict)   # "jpeg" or "front.jpeg", ...
    json_text: str | None = None                             # overrides the encoded record (corruptions)

    @property
    def key(self) -> str:
        return f"sample{self.tick:06d}"


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    tar.addfile(info, io.BytesIO(data))


def write_collector_shard(path: Path, samples: list[CollectorSample], *, gzip_compress: bool = False,
                          jsonpickle: bool = True) -> Path:
    """Write one shard; gzip-compressed content keeps the ``.tar`` name (as the collector does)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for s in samples:
            for suffix, data in s.images.items():
                _add(tar, f"{s.key}.{suffix}", data)
            rec = encode_jsonpickle(s.record) if jsonpickle else json.loads(json.dumps(s.record, default=_plain))
            text = s.json_text if s.json_text is not None else json.dumps(rec)
            _add(tar, f"{s.key}.json", text.encode())
    data = buf.getvalue()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress(data, mtime=0) if gzip_compress else data)
    return path


def _plain(v: Any) -> Any:
    if isinstance(v, (np.ndarray, np.generic)):
        return v.tolist()
    raise TypeError(type(v))


def write_collector_series(folder: Path, prefix: str, samples: list[CollectorSample], per_shard: int,
                           first_index: int = 0, **kwargs: Any) -> list[Path]:
    """Split samples into consecutive shards ``{prefix}_{NNNNNN}.tar`` of ``per_shard`` samples."""
    paths = []
    for n, start in enumerate(range(0, len(samples), per_shard)):
        paths.append(write_collector_shard(folder / f"{prefix}_{first_index + n:06d}.tar",
                                           samples[start:start + per_shard], **kwargs))
    return paths


def nonstrict_dumps(obj: dict[str, Any]) -> str:
    """JSON as sloppy loggers write it: single quotes, Python literals, comments, trailing commas, NaN."""
    def q(text: str) -> str:
        return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "True" if v else "False"
        if v is None:
            return "None"
        if isinstance(v, float) and math.isnan(v):
            return "NaN"
        if isinstance(v, str):
            return q(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + ",]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{q(k)}: {val(x)}" for k, x in v.items()) + ",}"
        return json.dumps(v)
    body = "".join(f"  {q(k)}: {val(v)},  // a comment\n" for k, v in obj.items())
    return "/* written by a sloppy logger */\n{\n" + body + "}\n"


def transfuser_record(frame: int, *, x: float, y: float, theta: float, speed: float, command: int = 4,
                      light_hazard: bool | None = False) -> dict[str, Any]:
    """One TransFuser measurement (x north, y east GPS metres; theta compass rad)."""
    rec: dict[str, Any] = {"x": x, "y": y, "theta": theta, "speed": speed, "target_speed": 6.0,
                           "x_command": x + 30.0, "y_command": y, "command": command,
                           "steer": 0.05, "throttle": 0.6, "brake": 0.0, "vehicle_hazard": False,
                           "waypoints": [[x + 1.0, y], [x + 2.0, y]]}
    if light_hazard is not None:
        rec["light_hazard"] = light_hazard
    return rec


def write_transfuser_route(route: Path, n: int, *, cameras: tuple[str, ...] = ("rgb_front", "rgb_left"),
                           size: tuple[int, int] = (48, 64), seg_folder: str | None = "semantics",
                           seg_channels: int = 1, gz_frames: tuple[int, ...] = (),
                           nonstrict_frames: tuple[int, ...] = (), broken_frames: tuple[int, ...] = (),
                           light_hazard: bool | None = False, extra_folders: tuple[str, ...] = ("topdown",),
                           digits: int = 4) -> list[dict[str, Any]]:
    """Write one route folder of ``n`` frames; returns the measurement records written.

    ``size`` is (H, W) px. ``gz_frames`` are written as ``NNNN.json.gz``, ``nonstrict_frames`` in
    non-strict JSON, ``broken_frames`` as text no JSON variant parses.
    """
    h, w = size
    records = []
    (route / "measurements").mkdir(parents=True, exist_ok=True)
    for folder in (*cameras, *([seg_folder] if seg_folder else []), *extra_folders):
        (route / folder).mkdir(exist_ok=True)
    for i in range(n):
        stem = f"{i:0{digits}d}"
        rec = transfuser_record(i, x=10.0 + 2.0 * i, y=-5.0 + 0.5 * i, theta=0.1 * i, speed=4.0 + 0.1 * i,
                                command=4 if i % 5 else 1, light_hazard=light_hazard)
        records.append(rec)
        text = nonstrict_dumps(rec) if i in nonstrict_frames else json.dumps(rec)
        if i in broken_frames:
            text = "{'x': 1.0, 'y': [1, 2"
        if i in gz_frames:
            (route / "measurements" / f"{stem}.json.gz").write_bytes(gzip.compress(text.encode(), mtime=0))
        else:
            (route / "measurements" / f"{stem}.json").write_text(text)
        for k, cam in enumerate(cameras):
            cv2.imwrite(str(route / cam / f"{stem}.png"), make_image(h, w, seed=i * 10 + k))
        if seg_folder:
            tags = (make_image(h, w, seed=i, channels=1) % 23).astype(np.uint8)
            img = tags if seg_channels == 1 else np.stack([np.zeros_like(tags), np.zeros_like(tags), tags], -1)
            cv2.imwrite(str(route / seg_folder / f"{stem}.png"), img)
        for folder in extra_folders:
            cv2.imwrite(str(route / folder / f"{stem}.png"), make_image(16, 16, seed=i))
    return records


# ---- TransFuser / LBC as their experts write them --------------------------------
# Reproduced from the producers' public source, not from datakit's own conventions:
# - LBC, 2020_CARLA_challenge leaderboard/team_code/auto_pilot.py AutoPilot.save:
#   ``(self.save_path / 'measurements' / ('%04d.json' % frame)).write_text(str(data))`` — a Python
#   literal: single quotes, ``'brake': False`` (the bool of ``_should_brake``), ``'target_speed': 4``
#   (an int when slowing), numpy float64 values (printed as ``np.float64(0.75)`` under numpy >= 2);
#   sensor folders rgb/, rgb_left/, rgb_right/ (256x144 RGB) and topdown/ (512x512 tags).
# - TransFuser 2021, leaderboard/team_code/auto_pilot.py AutoPilot.save: ``json.dump(data, f, indent=4)``
#   with the same keys plus ``'weather'`` (a preset name); every camera sensor saved as
#   ``{id}/%04d.png`` (rgb_front, seg_front as RGB with the tag in red, depth_front, _left, _right, _rear),
#   lidar/%04d.npy.
# - TransFuser 2022, team_code_autopilot/autopilot.py AutoPilot.save + data_agent.py save_sensors:
#   ``json.dump(data, f, indent=4)`` adding waypoints (tuples → lists), junction, vehicle_hazard and
#   walker_hazard (lists of 80 bools), light_hazard, stop_sign_hazard (bools), angle, ego_matrix;
#   rgb/ (left|front|right stitched), semantics/ (tags, 1 channel), depth/, lidar/*.npy,
#   topdown/encoded_%04d.png, label_raw/%04d.json.
# ``speed`` is the speedometer's forward speed ``np.dot(velocity, heading)``: signed. The values
# below are from LBC's public sample route_00 (frames 0-12, 48, 120, 312, 384): standstill noise
# of either sign and a car rolling back after a hard stop.
LBC_SAMPLE_SPEEDS = (3.3797341881785896e-08, -4.4254745117890757e-08, 1.1073648751585912, 3.2242275164501613,
                     4.484101990680977, 5.548496461942215, 3.7197551879255757, -0.01753278274022307,
                     -0.0041927202363261145, -0.00022642588155692982, -3.757994374547926e-05,
                     -1.9669654469562847e-06, -7.710912178132837e-10, 0.6541252962001288, 2.5728384660417736,
                     -0.008093485756507148, -0.0006202991844464668, -2.3941392536350224e-06,
                     -0.0066611673616035596, 6.30618984123666)


def expert_drive(n: int, speeds: tuple[float, ...] = LBC_SAMPLE_SPEEDS) -> list[dict[str, Any]]:
    """``n`` expert frames in TransFuser/LBC units (x north, y east GPS metres; theta compass rad):
    a drive north with the sample's speeds, braking (brake True, throttle 0, target_speed 0) while
    the speed is below 1 m/s, slowing (the int target_speed 4) now and then."""
    out, x, y = [], -226.468, 338.763
    for i in range(n):
        v = speeds[i % len(speeds)]
        brake = abs(v) < 1.0 and i % len(speeds) > 2
        x += 0.5 * max(v, 0.0)
        slow = i % 7 == 3
        out.append({"x": np.float64(x), "y": np.float64(y + 0.001 * i), "theta": np.float64(0.0005980199784971774),
                    "speed": np.float64(v), "target_speed": 0.0 if brake else (4 if slow else 7.0),
                    "x_command": np.float64(x + 17.3), "y_command": np.float64(y), "command": 4 if i % 9 else 1,
                    "steer": np.float64(round(0.0085 * (i % 5 - 2), 3)), "throttle": 0.0 if brake else np.float64(0.75),
                    "brake": bool(brake)})
    return out


def _plain_floats(data: dict[str, Any]) -> dict[str, Any]:
    return {k: float(v) if isinstance(v, np.floating) else v for k, v in data.items()}


def write_lbc_route(route: Path, records: list[dict[str, Any]], *, numpy2: bool = False,
                    size: tuple[int, int] = (36, 64)) -> None:
    """A route folder exactly as LBC's AutoPilot.save writes it: ``write_text(str(data))``.

    ``numpy2``: values stay numpy scalars, as ``str(dict)`` prints them under numpy >= 2
    (``np.float64(0.75)``); otherwise plain floats, as under the numpy 1.x LBC ran with.
    ``size`` is (H, W) of the three cameras (LBC: 144x256).
    """
    for folder in ("rgb", "rgb_left", "rgb_right", "topdown", "measurements"):
        (route / folder).mkdir(parents=True, exist_ok=True)
    for frame, data in enumerate(records):
        text = str(data if numpy2 else _plain_floats(data))
        (route / "measurements" / ("%04d.json" % frame)).write_text(text)
        for k, cam in enumerate(("rgb", "rgb_left", "rgb_right")):
            cv2.imwrite(str(route / cam / ("%04d.png" % frame)), make_image(*size, seed=frame * 3 + k))
        cv2.imwrite(str(route / "topdown" / ("%04d.png" % frame)), make_image(32, 32, seed=frame, channels=1) % 26)


def write_transfuser2021_route(route: Path, records: list[dict[str, Any]], *, size: tuple[int, int] = (30, 40),
                               weathers: tuple[str, ...] = ("ClearNoon", "WetSunset")) -> None:
    """A route folder as TransFuser's 2021 AutoPilot.save writes it: ``json.dump(data, f, indent=4)``
    with ``weather``; every camera as ``{sensor id}/%04d.png``, segmentation RGB with the tag in red."""
    cams = [f"{kind}_{view}" for view in ("front", "left", "rear", "right") for kind in ("rgb", "seg", "depth")]
    for folder in (*cams, "lidar", "measurements"):
        (route / folder).mkdir(parents=True, exist_ok=True)
    h, w = size
    for frame, data in enumerate(records):
        data = {**_plain_floats(data), "weather": weathers[(frame // 10) % len(weathers)]}
        with open(route / "measurements" / ("%04d.json" % frame), "w") as f:
            json.dump(data, f, indent=4)
        for k, cam in enumerate(cams):
            if cam.startswith("seg_"):
                tags = (make_image(h, w, seed=frame + k, channels=1) % 23).astype(np.uint8)
                img = np.stack([np.zeros_like(tags), np.zeros_like(tags), tags], -1)   # BGR: tag in red
            else:
                img = make_image(h, w, seed=frame * 12 + k)
            cv2.imwrite(str(route / cam / ("%04d.png" % frame)), img)
        np.save(route / "lidar" / ("%04d.npy" % frame), np.zeros((4, 4), np.float32), allow_pickle=True)


def write_transfuser2022_route(route: Path, records: list[dict[str, Any]], *, size: tuple[int, int] = (16, 24)) -> None:
    """A route folder as TransFuser's 2022 autopilot + data agent write it (``json.dump(indent=4)``):
    hazards as bools and lists of bools, waypoints, ego_matrix; rgb/ is left|front|right stitched."""
    for folder in ("rgb", "semantics", "depth", "lidar", "topdown", "label_raw", "measurements"):
        (route / folder).mkdir(parents=True, exist_ok=True)
    h, w = size
    for frame, data in enumerate(records):
        data = _plain_floats(data)
        x, y = data["x"], data["y"]
        data.update({"waypoints": [list((x + k, y, 1.57)) for k in range(1, 5)], "junction": frame % 5 == 0,
                     "vehicle_hazard": [False] * 80, "light_hazard": bool(data["brake"]) and frame % 2 == 0,
                     "walker_hazard": [False] * 80, "stop_sign_hazard": False, "angle": 0.01 * frame,
                     "ego_matrix": [[1.0, 0.0, 0.0, y], [0.0, 1.0, 0.0, -x], [0.0, 0.0, 1.0, 0.0],
                                    [0.0, 0.0, 0.0, 1.0]]})
        order = ["x", "y", "theta", "speed", "target_speed", "x_command", "y_command", "command", "waypoints",
                 "steer", "throttle", "brake", "junction", "vehicle_hazard", "light_hazard", "walker_hazard",
                 "stop_sign_hazard", "angle", "ego_matrix"]
        with open(route / "measurements" / ("%04d.json" % frame), "w") as f:
            json.dump({k: data[k] for k in order}, f, indent=4)
        cv2.imwrite(str(route / "rgb" / ("%04d.png" % frame)), make_image(h, 3 * w, seed=frame))
        cv2.imwrite(str(route / "semantics" / ("%04d.png" % frame)),
                    (make_image(h, 3 * w, seed=frame, channels=1) % 23).astype(np.uint8))
        cv2.imwrite(str(route / "depth" / ("%04d.png" % frame)), make_image(h, 3 * w, seed=frame + 1))
        cv2.imwrite(str(route / "topdown" / ("encoded_%04d.png" % frame)), make_image(8, 8, seed=frame))
        np.save(route / "lidar" / ("%04d.npy" % frame), np.zeros((4, 4), np.float32), allow_pickle=True)
        (route / "label_raw" / ("%04d.json" % frame)).write_text(json.dumps([{"class": "Car", "brake": 0.0}], indent=4))
