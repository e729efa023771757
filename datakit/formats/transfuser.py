"""Reader of TransFuser / LBC-style route folders: per-sensor image folders plus ``measurements/NNNN.json[.gz]``.

Layout (``docs/formats.md``)::

    root/**/<route>/                   any folder holding measurements/ (and no episode.json: that is native)
      rgb/ | rgb_front/ rgb_left/ rgb_right/ rgb_rear/   NNNN.png|.jpg, sizes vary, not always square
      seg_front/ | semantics/          NNNN.png CARLA tags (single channel, or the tag in the red channel)
      topdown/ lidar/ depth*/ ...      not mapped (listed in the episode's ``unmapped_sensors``)
      measurements/NNNN.json           or .json.gz (gzip by content); non-strict JSON tolerated

Positions follow TransFuser/LBC: ``x``/``y`` are GPS-derived metres (x north, y east) and ``theta`` the
compass (rad, clockwise from north) — ``xy_frame="gps"``; datasets that log CARLA world coordinates
and CARLA yaw in radians use ``xy_frame="carla"``. Both are mapped to the native right-handed frame.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from datakit.errors import ConfigError, InputNotFoundError, NameCollisionError
from datakit.formats.base import Detection, ImageRef, RawEpisode, RawFrame
from datakit.formats.cameras import PRESETS, check_camera_options, resolve_cameras
from datakit.formats.carla import SPEED_NOISE_MPS, brake_field, flag_field, missing_of, number_field, signed_speed
from datakit.formats.jsondecode import JSONDecodeProblem, load_json_bytes
from datakit.imagesize import declared_size, pixels_problem
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, Limits, read_bytes_limited
from datakit.schema import CAMERAS, EPISODE_FILE, MEASUREMENTS_DIR, RAW_SCHEMA_VERSION, ROAD_OPTION, SEG_MEMBER, F

__all__ = ["TransfuserConfig", "TransfuserReader", "SENSOR_FOLDERS", "PRODUCER_KEYS", "to_native", "find_routes"]

NAME = "transfuser"
# Source folder → schema member (first folder found wins for a member).
_FRONT, _LEFT, _RIGHT, _REAR = CAMERAS
SENSOR_FOLDERS = {"rgb": _FRONT, "rgb_front": _FRONT, "rgb_left": _LEFT, "rgb_right": _RIGHT,
                  "rgb_rear": _REAR, "rgb_back": _REAR,
                  "seg_front": SEG_MEMBER, "semantics": SEG_MEMBER, "semantics_front": SEG_MEMBER}
_IMAGE_EXT = {".png": "png", ".jpg": "jpg", ".jpeg": "jpg"}
# What the producers write, key → Python type as written (read each field as the
# producing code writes it). Sources, all ``measurements/%04d.json`` every 10th tick at 20 Hz:
# - LBC, 2020_CARLA_challenge ``leaderboard/team_code/auto_pilot.py`` ``AutoPilot.save``:
#   ``(save_path/'measurements'/...).write_text(str(data))`` — a Python literal (``'brake': False``),
#   read here by the non-strict decoder (``datakit/formats/jsondecode.py``);
# - TransFuser 2021, ``leaderboard/team_code/auto_pilot.py`` ``AutoPilot.save``: ``json.dump(data, f,
#   indent=4)`` with the same keys plus ``weather`` (a preset name);
# - TransFuser 2022, ``team_code_autopilot/autopilot.py`` ``AutoPilot.save``: ``json.dump(data, f,
#   indent=4)`` adding ``waypoints``, ``junction``, the hazards and ``angle``, ``ego_matrix``.
# ``speed`` is the speedometer's forward speed, ``np.dot(velocity, heading)``: signed.
PRODUCER_KEYS: dict[str, str] = {
    "x": "float m (GPS north)", "y": "float m (GPS east)", "theta": "float rad (compass)",
    "speed": "float m/s (signed)", "target_speed": "float m/s (LBC: also the int 4)",
    "x_command": "float m", "y_command": "float m", "command": "int RoadOption",
    "steer": "float", "throttle": "float", "brake": "bool",
    "weather": "str (TransFuser 2021)", "waypoints": "list of [x, y, theta] (2022)", "junction": "bool (2022)",
    "vehicle_hazard": "list of bool (2022)", "light_hazard": "bool (2022)", "walker_hazard": "list of bool (2022)",
    "stop_sign_hazard": "bool (2022)", "angle": "float (2022)", "ego_matrix": "4x4 list of float (2022)",
}
# Keys mapped to the schema; every other key is listed per episode as not read (unmapped_keys).
_KNOWN_KEYS = frozenset({"x", "y", "theta", "speed", "steer", "throttle", "brake", "command", "light_hazard",
                         "target_speed", "x_command", "y_command"})
_FRAMES = ("gps", "carla")
_PNG_GRAY = 0   # IHDR colour type of a single-channel PNG


@dataclass
class TransfuserConfig:
    """How to read TransFuser/LBC route folders (``datakit ingest --format transfuser``)."""

    dt: float = 0.5          # s between saved frames (TransFuser: every 10th tick of a 20 Hz simulation)
    xy_frame: str = "gps"    # "gps": x north, y east, theta compass; "carla": CARLA x, y, yaw (rad)
    fov_deg: float = 90.0    # deg, FOV recorded for a camera of unknown (nominal) mount
    camera_preset: str = ""  # the producer's camera mounts (datakit.formats.cameras.PRESETS); "" → nominal
    cameras: dict[str, Any] = field(default_factory=dict)   # camera → [x, y, z, roll, pitch, yaw, fov] (CARLA
    #                          frame, --camera): wins over the preset
    town: str = ""           # town when the route folder name has no "townNN"; empty: "unknown"
    weather: str = ""        # weather when the folder name has no "_wNN"; empty: "unknown"
    speed_noise_mps: float = SPEED_NOISE_MPS   # m/s, |speed| below this is CARLA's standstill noise → 0.0

    def __post_init__(self) -> None:
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ConfigError(f"dt must be a positive number of seconds, got {self.dt!r}")
        if self.xy_frame not in _FRAMES:
            raise ConfigError(f"xy_frame must be one of {', '.join(_FRAMES)}, got {self.xy_frame!r}")
        if not 0 < self.fov_deg <= 180:
            raise ConfigError(f"fov_deg must be in (0, 180] deg, got {self.fov_deg!r}")
        if not (isinstance(self.speed_noise_mps, (int, float)) and 0 <= self.speed_noise_mps < 1):
            raise ConfigError(f"speed_noise_mps must be in [0, 1) m/s, got {self.speed_noise_mps!r}")
        check_camera_options(self.camera_preset, self.cameras, NAME)


_STEM = re.compile(r"[0-9]{1,8}")     # ASCII digits only ("٣".isdigit() is True); at most MAX_FRAME


def _stem(name: str) -> int | None:
    head = name.split(".", 1)[0]
    return int(head) if _STEM.fullmatch(head) else None


def _is_measurement(p: Path) -> bool:
    return p.is_file() and (p.name.endswith(".json") or p.name.endswith(".json.gz")) and _stem(p.name) is not None


def find_routes(root: Path) -> list[Path]:
    """Route folders under ``root`` (``root`` itself included): folders with measurement files and no episode.json."""
    root = Path(root)
    found = []
    for meas in sorted([root / MEASUREMENTS_DIR, *root.rglob(MEASUREMENTS_DIR)]):
        route = meas.parent
        if meas.is_dir() and not (route / EPISODE_FILE).exists() and route not in found \
                and any(_is_measurement(p) for p in meas.iterdir()):
            found.append(route)
    return found


def _episode_id(root: Path, route: Path) -> str:
    rel = route.relative_to(root).as_posix() if route != root else route.name
    return re.sub(r"[^A-Za-z0-9_-]+", "_", rel).strip("_") or "route"


def route_ids(root: Path) -> dict[str, Path]:
    """Episode id → route folder, in sorted order.

    Raises:
        NameCollisionError: two folders map to the same id (``a b/`` and ``a_b/`` both become
            ``a_b``); the message names both.
    """
    root = Path(root)
    ids: dict[str, Path] = {}
    for route in find_routes(root):
        episode = _episode_id(root, route)
        if episode in ids:
            raise NameCollisionError(f"{root}: route folders {ids[episode].relative_to(root).as_posix() or '.'!r} and "
                                     f"{route.relative_to(root).as_posix()!r} both map to episode id {episode!r} "
                                     f"(characters other than A-Z a-z 0-9 _ - become '_'); rename one of them")
        ids[episode] = route
    return ids


def to_native(src: dict[str, Any], frame: int, dt: float, xy_frame: str, where: str,
              speed_noise_mps: float = SPEED_NOISE_MPS) -> tuple[dict[str, Any], list[str]]:
    """Map one TransFuser/LBC measurement record to a native measurement (right-handed, SI).

    The producers' conventions (see :data:`PRODUCER_KEYS`): numbers for positions, angles, speeds
    and steer/throttle; a boolean ``brake`` (1.0/0.0 here) and ``light_hazard``; ``command`` a
    RoadOption value; ``speed`` CARLA's signed forward speed (noise below ``speed_noise_mps`` → 0).

    Args:
        src: the decoded measurement file.
        frame: frame index (the file stem).
        dt: s between frames (timestamp = frame × dt).
        xy_frame: "gps" (x north, y east, theta compass) or "carla" (CARLA x, y, yaw rad).
        where: file name for problems.
        speed_noise_mps: |speed| below this is standstill noise and becomes 0.0.

    Returns:
        ``(measurement, problems)``; fields absent from ``src`` stay absent.
    """
    p: list[str] = []
    m: dict[str, Any] = {F.FRAME: frame, F.TIMESTAMP: round(frame * dt, 9)}
    x, y, theta = (number_field(src, k, where, p) for k in ("x", "y", "theta"))
    if x is not None and y is not None:
        m[F.LOCATION] = _world(x, y, xy_frame)
    if theta is not None:
        if not math.isfinite(theta):
            p.append(f"{where}: theta must be finite, got {theta}")
        else:
            yaw = 90.0 - math.degrees(theta) if xy_frame == "gps" else -math.degrees(theta)
            m[F.ROTATION] = {"roll": 0.0, "pitch": 0.0, "yaw": (yaw + 180.0) % 360.0 - 180.0}
    speed = number_field(src, "speed", where, p)
    if speed is not None:
        m[F.SPEED] = signed_speed(speed, speed_noise_mps) if math.isfinite(speed) else speed
    control = {k: v for k in ("steer", "throttle") if (v := number_field(src, k, where, p)) is not None}
    brake = brake_field(src, "brake", where, p)
    if brake is not None:
        control["brake"] = brake
    if control:
        m[F.CONTROL] = control
    if "command" in src:
        c = src["command"]
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) or not float(c).is_integer() \
                or int(c) not in ROAD_OPTION.values():
            p.append(f"{where}: command must be a RoadOption value (-1, 1..6), got {c!r:.40}")
        else:
            m[F.COMMAND] = int(c)
    target_speed = number_field(src, "target_speed", where, p)
    if target_speed is not None:
        m[F.TARGET_SPEED] = target_speed
    xc, yc = number_field(src, "x_command", where, p), number_field(src, "y_command", where, p)
    if xc is not None and yc is not None:
        m[F.TARGET_POINT] = _world(xc, yc, xy_frame)
    hazard = flag_field(src, "light_hazard", where, p)
    if hazard is not None:
        # TransFuser's light_hazard is "a red or yellow light stops the ego"; "red" stands for both.
        m[F.TRAFFIC_LIGHT] = {"state": "red" if hazard else "none", "affects_ego": hazard}
    return m, p


def _world(x: float, y: float, xy_frame: str) -> list[float]:
    """A logged (x, y) → native world [east, north, z=0] (z is not logged: nominal)."""
    return [y, x, 0.0] if xy_frame == "gps" else [x, -y, 0.0]


def _seg_ref(path: Path, where: str, limits: Limits) -> tuple[ImageRef | None, str | None]:
    """Single-channel PNGs are kept as logged; otherwise the red channel (the CARLA tag) is re-encoded.

    The header is judged first: an image too large to decode (``max_image_pixels``) or a file too
    large to read (``max_member_bytes``) is a problem, never decoded.
    """
    try:
        data = read_bytes_limited(path, limits.max_member_bytes, where)
    except LimitExceeded as e:
        return None, str(e)
    except OSError as e:
        return None, f"{where}: cannot be read ({e.strerror or e})"
    header = declared_size(data)
    if header is not None and header.kind == "png" and header.channels == 1 and header.bit_depth == 8:
        return ImageRef("png", path=path, source=where), None       # kept as logged; validated by ingest
    bomb = pixels_problem(header, len(data), limits.max_image_pixels)
    if bomb is not None:
        return None, f"{where}: {bomb}"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None, f"{where}: segmentation image does not decode"
    tags = img if img.ndim == 2 else img[:, :, 2]              # BGR(A): index 2 is red
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(tags))
    if not ok:
        return None, f"{where}: segmentation image could not be re-encoded as a PNG"
    return ImageRef("png", data=buf.tobytes(), source=where), None


def _tile_refs(path: Path, where: str, limits: Limits, tiles: tuple[str, ...],
               seg: bool) -> tuple[dict[str, ImageRef], str | None]:
    """One logged image of cameras side by side (TransFuser 2022's ``rgb/``: left|front|right) → a PNG per
    camera (lossless: the tiles' pixels as logged); a segmentation image → its front tile's tags only.

    The header is judged first (``max_image_pixels``, a width that is a whole number of tiles).
    """
    try:
        data = read_bytes_limited(path, limits.max_member_bytes, where)
    except LimitExceeded as e:
        return {}, str(e)
    except OSError as e:
        return {}, f"{where}: cannot be read ({e.strerror or e})"
    header = declared_size(data)
    bomb = pixels_problem(header, len(data), limits.max_image_pixels)
    if bomb is not None:
        return {}, f"{where}: {bomb}"
    if header is None or header.width % len(tiles):
        return {}, (f"{where}: expected {len(tiles)} camera images side by side ({', '.join(tiles)}), but the width "
                    f"{getattr(header, 'width', '?')} px is not a multiple of {len(tiles)}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return {}, f"{where}: image does not decode"
    if seg and img.ndim == 3:
        img = img[:, :, 2]                                     # BGR(A): the CARLA tag is in red
    w = img.shape[1] // len(tiles)
    out = {}
    for i, member in enumerate(tiles):
        if seg and member != _FRONT:
            continue
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, i * w:(i + 1) * w]))
        if not ok:
            return {}, f"{where}: tile {member} could not be encoded as a PNG"
        out[SEG_MEMBER if seg else member] = ImageRef("png", data=buf.tobytes(), source=f"{where}[{member}]")
    return out, None


def _header(ref: ImageRef) -> Any:
    """The declared size of an image file (its first 64 KiB suffice for PNG and JPEG headers)."""
    try:
        if ref.data is not None:
            return declared_size(ref.data)
        assert ref.path is not None
        with open(ref.path, "rb") as f:
            return declared_size(f.read(65536))
    except OSError:
        return None


class TransfuserReader:
    """:class:`~datakit.formats.base.Reader` for TransFuser/LBC-style route folders."""

    name = NAME

    def __init__(self, config: TransfuserConfig | None = None, limits: Limits | None = None) -> None:
        self.config = config or TransfuserConfig()
        self.limits = limits or DEFAULT_LIMITS

    def detect(self, root: Path) -> Detection:
        """Matches when some folder under ``root`` has ``measurements/NNNN.json[.gz]`` and no episode.json."""
        root = Path(root)
        if not root.is_dir():
            return Detection(NAME, False, f"{root} is not a directory")
        routes = find_routes(root)
        if not routes:
            return Detection(NAME, False, "no route folder with measurements/NNNN.json or .json.gz "
                                          "(and without episode.json) found")
        sensors = sorted({d.name for r in routes for d in r.iterdir() if d.is_dir() and d.name in SENSOR_FOLDERS})
        return Detection(NAME, True, f"{len(routes)} route folder(s) with measurements/NNNN.json[.gz] and no "
                                     f"episode.json; sensor folders {sensors or 'none'}, "
                                     f"e.g. {_episode_id(root, routes[0])}")

    def list_episodes(self, root: Path) -> list[str]:
        """One episode per route folder, ids from the folder path relative to ``root``.

        Raises:
            InputNotFoundError: no route folder.
            NameCollisionError: two route folders map to one id.
        """
        root = Path(root)
        ids = route_ids(root)
        if not ids:
            raise InputNotFoundError(f"{root}: no route folder with measurements/NNNN.json[.gz]")
        return list(ids)

    def read_episode(self, root: Path, episode: str) -> RawEpisode:
        """Read one route folder: every measurement file becomes a frame; images matched by number."""
        root = Path(root)
        route = route_ids(root).get(episode)
        if route is None:
            raise InputNotFoundError(f"{root}: no route folder for episode {episode!r}")
        return self._read(route, episode)

    def iter_episodes(self, root: Path) -> Iterator[RawEpisode]:
        """All route folders in sorted order."""
        root = Path(root)
        for ep in self.list_episodes(root):
            yield self.read_episode(root, ep)

    def _sensors(self, route: Path) -> tuple[dict[str, dict[int, Path]], list[str]]:
        sensors: dict[str, dict[int, Path]] = {}
        unmapped = []
        for d in sorted(p for p in route.iterdir() if p.is_dir() and p.name != MEASUREMENTS_DIR):
            member = SENSOR_FOLDERS.get(d.name)
            if member is None:
                unmapped.append(d.name)
            elif member in sensors:
                unmapped.append(f"{d.name} (a second {member} folder; the first one found is used)")
            else:
                sensors[member] = {n: f for f in sorted(d.iterdir())
                                   if f.suffix.lower() in _IMAGE_EXT and (n := _stem(f.name)) is not None
                                   and f.is_file()}
        return sensors, unmapped

    @staticmethod
    def _ignored(route: Path) -> list[str]:
        """Files in ``measurements/`` and the sensor folders not named like a frame (reported in the metadata)."""
        ignored = [f for f in (route / MEASUREMENTS_DIR).iterdir() if not _is_measurement(f)]
        for d in (p for p in route.iterdir() if p.is_dir() and p.name in SENSOR_FOLDERS):
            ignored += [f for f in d.iterdir()
                        if f.suffix.lower() not in _IMAGE_EXT or _stem(f.name) is None or not f.is_file()]
        return sorted(f"{route.name}/{f.parent.name}/{f.name}" for f in ignored if not f.name.startswith("."))

    def _read(self, route: Path, episode: str) -> RawEpisode:
        sensors, unmapped_sensors = self._sensors(route)
        files = sorted((n, f) for f in (route / MEASUREMENTS_DIR).iterdir()
                       if _is_measurement(f) and (n := _stem(f.name)) is not None)
        frames, unmapped_keys, notes = [], set(), set()
        # Images whose number has no measurement file are frames too (quarantined with a reason below),
        # so every input file is accounted for rather than dropped.
        measured = {n for n, _ in files}
        orphans = sorted({n for by_frame in sensors.values() for n in by_frame} - measured)
        entries = sorted([(n, path) for n, path in files] + [(n, None) for n in orphans],
                         key=lambda e: (e[0], e[1] is None, str(e[1])))
        for n, path in entries:
            if path is None:
                where = f"{route.name}/{MEASUREMENTS_DIR}/{n:04d}.json"
                frame = RawFrame(episode, n, where, None)
                frame.problems.append(f"{where}: missing file (images numbered {n} exist without a measurement)")
            else:
                where = f"{route.name}/{MEASUREMENTS_DIR}/{path.name}"
                frame = RawFrame(episode, n, where, None)
                try:
                    self._measurement(frame, path, where, notes, unmapped_keys)
                except Exception as e:  # noqa: BLE001 - the one place a frame's failure becomes its problem
                    frame.measurement = None
                    frame.problems.append(f"{where}: could not be read ({type(e).__name__}: {e}); if the file "
                                          f"is valid, this is a datakit bug: please report it")
            self._images(frame, n, route, sensors)
            frames.append(frame)
        meta = self._meta(route, episode, frames, unmapped_sensors, unmapped_keys, notes)
        problems = [f"{route}: {p}" for p in meta.pop("camera_problems", [])]
        return RawEpisode(episode, meta, str(route), frames, missing=missing_of(frames),
                          problems=problems + ([] if frames else [f"{route}: measurements/ holds no readable frame"]),
                          boundaries=[{"side": "start", "found": [{"rule": "route_folder", "at": str(route)}]}])

    def _measurement(self, frame: RawFrame, path: Path, where: str, notes: set[str], unmapped_keys: set[str]) -> None:
        """Decode one measurement file into ``frame`` (its problems too); raises nothing but bugs."""
        try:
            data = read_bytes_limited(path, self.limits.max_json_bytes, where, "max_json_bytes")
            src, how = load_json_bytes(data, where, self.limits)
        except (JSONDecodeProblem, LimitExceeded) as e:
            frame.problems.append(str(e))
            return
        except OSError as e:
            frame.problems.append(f"{where}: cannot be read ({e.strerror or e})")
            return
        notes.update(how)
        if not isinstance(src, dict):
            frame.problems.append(f"{where}: expected a JSON object, got {type(src).__name__}")
            return
        frame.measurement, frame.problems = to_native(src, frame.frame, self.config.dt, self.config.xy_frame,
                                                      where, self.config.speed_noise_mps)
        unmapped_keys.update(k if len(k) <= 64 else k[:61] + "..." for k in set(src) - _KNOWN_KEYS)

    def _images(self, frame: RawFrame, n: int, route: Path, sensors: dict[str, dict[int, Path]]) -> None:
        tiles = PRESETS[self.config.camera_preset].tiles if self.config.camera_preset else ()
        for member, by_frame in sensors.items():
            img = by_frame.get(n)
            if img is None:
                continue
            src_name = f"{route.name}/{img.parent.name}/{img.name}"
            if tiles and member in (_FRONT, SEG_MEMBER):
                refs, prob = _tile_refs(img, src_name, self.limits, tiles, seg=member == SEG_MEMBER)
                if prob:
                    frame.problems.append(prob)
                frame.images.update(refs)
            elif member == SEG_MEMBER:
                ref, prob = _seg_ref(img, src_name, self.limits)
                if prob:
                    frame.problems.append(prob)
                if ref is not None:
                    frame.images[member] = ref
            else:
                frame.images[member] = ImageRef(_IMAGE_EXT[img.suffix.lower()], path=img, source=src_name)

    def _meta(self, route: Path, episode: str, frames: list[RawFrame], unmapped_sensors: list[str],
              unmapped_keys: set[str], notes: set[str]) -> dict[str, Any]:
        town = re.search(r"town(\d+[A-Za-z]*)", f"{route.parent.name}/{route.name}", re.IGNORECASE)
        weather = re.search(r"_w(\d+)(?:_|$)", route.name)
        sizes = {}
        for cam in CAMERAS:
            # the first frame's image header gives the size (never decoded here: it may be a bomb)
            header = next((h for f in frames if cam in f.images and (h := _header(f.images[cam])) is not None), None)
            if header is not None and 0 < header.width <= 65535 and 0 < header.height <= 65535:
                sizes[cam] = (header.width, header.height)
        cameras, problems = resolve_cameras(sizes, self.config.camera_preset, self.config.cameras, self.config.fov_deg)
        meta: dict[str, Any] = {
            "schema_version": RAW_SCHEMA_VERSION, "episode_id": episode,
            "town": f"Town{town.group(1)}" if town else (self.config.town or "unknown"),
            "weather": f"w{weather.group(1)}" if weather else (self.config.weather or "unknown"),
            "dt": self.config.dt, "cameras": cameras, "collector": {"name": "transfuser-lbc", "version": "unknown"},
            "frames": len(frames), "source_format": NAME, "xy_frame": self.config.xy_frame,
        }
        if problems:
            meta["camera_problems"] = problems
        if unmapped_sensors:
            meta["unmapped_sensors"] = unmapped_sensors
        if unmapped_keys:
            meta["unmapped_keys"] = sorted(unmapped_keys)
        if ignored := self._ignored(route):
            meta["ignored_files"] = ignored
        if notes:
            meta["decoding"] = sorted(notes)
        return meta
