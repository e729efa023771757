"""Small, fast writers of test data: native-layout episodes, their corruptions, a processed dataset.

Independent of ``datakit synth`` and of ingest: plain numpy + OpenCV (+ tarfile/pyarrow for the
dataset), deterministic for a seed, tiny by default. ``write_native_episode`` writes one valid
episode and ``write_native_root`` a root of them; ``corrupt_frame`` damages one frame in a named way
and returns the text its quarantine reason must contain; ``write_processed_dataset`` writes a
dataset by the contract of ``docs/architecture.md`` for the verify/stats/show tests.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import tarfile
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from datakit.schema import (
    CAMERAS,
    DATASET_SCHEMA_VERSION,
    EPISODE_FILE,
    JSON_MEMBER,
    MEASUREMENTS_DIR,
    SEG_MEMBER,
    F,
    T,
    sample_key,
)

__all__ = ["write_native_episode", "write_native_root", "steady_light_and_lead", "make_episode_meta",
           "make_measurement", "corrupt_frame", "CORRUPTIONS", "write_processed_dataset", "DATASET_SIZE",
           "DATASET_FRONT_CAMERA"]

DT_S = 0.1  # s between frames


def make_episode_meta(episode_id: str, size: int = 32, cameras: tuple[str, ...] = CAMERAS,
                      **overrides: Any) -> dict[str, Any]:
    """A valid ``episode.json`` document; ``overrides`` replace top-level fields."""
    yaw = {"rgb_front": 0.0, "rgb_left": 90.0, "rgb_right": -90.0, "rgb_rear": 180.0}
    meta: dict[str, Any] = {
        "schema_version": "1.0",
        "episode_id": episode_id,
        "town": "Town01",
        "weather": "ClearNoon",
        "agent": "autopilot",
        "behavior": "normal",
        "dt": DT_S,
        "geo_reference": {"lat": 49.0, "lon": 8.0, "alt": 0.0},
        "cameras": {c: {"width": size, "height": size, "fov": 90.0,
                        "mount": {"x": 1.5, "y": 0.0, "z": 2.0, "roll": 0.0, "pitch": 0.0, "yaw": yaw.get(c, 0.0)}}
                    for c in cameras},
        "collector": {"name": "tests.factories", "version": "1.0"},
    }
    meta.update(overrides)
    return meta


def make_measurement(frame: int, rng: np.random.Generator, optional: bool = True) -> dict[str, Any]:
    """A valid measurement record of a vehicle driving a gentle arc (frame ``frame``, t = frame·dt)."""
    t = frame * DT_S
    speed = 5.0 + float(rng.uniform(0, 1))
    yaw = 0.2 * t                                          # rad, counter-clockwise from east
    x, y = 10.0 + 5.0 * t * math.cos(yaw), -3.0 + 5.0 * t * math.sin(yaw)
    m: dict[str, Any] = {
        F.FRAME: frame,
        F.TIMESTAMP: round(t, 6),
        F.LOCATION: [x, y, 0.0],
        F.ROTATION: {"roll": 0.0, "pitch": 0.0, "yaw": math.degrees(yaw)},
        F.SPEED: speed,
        F.CONTROL: {"steer": float(rng.uniform(-0.3, 0.3)), "throttle": float(rng.uniform(0, 1)),
                    "brake": 0.0},
        F.COMMAND: int(rng.choice([-1, 1, 2, 3, 4, 5, 6])),
    }
    if optional:
        m[F.VELOCITY] = [speed * math.cos(yaw), speed * math.sin(yaw), 0.0]
        m[F.IMU] = {"accelerometer": [float(rng.normal(0, 0.1)), float(rng.normal(0, 0.1)), 9.81],
                    "gyroscope": [0.0, 0.0, 0.2], "compass": (math.pi / 2 - yaw) % (2 * math.pi)}
        m[F.GNSS] = {"lat": 49.0 + y / 6378137.0 * 180 / math.pi,
                     "lon": 8.0 + x / (6378137.0 * math.cos(math.radians(49.0))) * 180 / math.pi, "alt": 0.0}
        m[F.ROUTE] = [[x + 2.0 * k, y, 0.0] for k in range(1, 6)]
        m[F.TRAFFIC_LIGHT] = {"state": str(rng.choice(["red", "yellow", "green", "none"])),
                              "affects_ego": bool(rng.integers(0, 2))}
        m[F.LEAD_VEHICLE] = {"distance": None if rng.uniform() < 0.3 else float(rng.uniform(2, 90))}
        m[F.EVENTS] = {"collision": False, "lane_invasion": False, "red_light": False, "off_road": False}
    return m


def _rgb(frame: int, size: int, k: int, rng: np.random.Generator) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = rng.integers(40, 200, 3, dtype=np.uint8)
    cv2.rectangle(img, (frame % size, size // 4), ((frame % size) + size // 4, size // 2), (255, 255, 255), -1)
    cv2.circle(img, (size // 2, size // 2 + k), size // 8, (0, 0, 255), -1)
    return img


def _seg(size: int, rng: np.random.Generator) -> np.ndarray:
    seg = np.zeros((size, size), np.uint8)
    seg[size // 2:] = 7                                    # road
    seg[: size // 2] = rng.integers(0, 23, dtype=np.uint8)
    seg[size // 4: size // 2, : size // 3] = 10            # a vehicle
    return seg


def _write(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode("." + path.suffix.lstrip("."), img)
    assert ok, path
    path.write_bytes(buf.tobytes())


def write_native_episode(root: Path, episode_id: str, frames: int = 10, size: int = 32,
                         cameras: tuple[str, ...] = CAMERAS, seed: int = 0, *, seg: bool = True,
                         image_ext: str = "jpg", optional: bool = True,
                         mutate: Callable[[int, dict[str, Any]], None] | None = None,
                         **overrides: Any) -> Path:
    """Write one valid native-layout episode and return its folder ``root/episode_id``.

    Args:
        root: the raw-logs folder (created if needed).
        episode_id: folder name and ``episode_id`` (no dots).
        frames: number of frames.
        size: image width = height, px.
        cameras: camera folders to write (each gets an ``episode.json`` cameras entry).
        seed: everything is deterministic for a seed.
        seg: also write ``seg_front/`` (uint8 PNG, ids 0..22).
        image_ext: ``"jpg"`` or ``"png"`` for the RGB cameras.
        optional: include the optional measurement fields (velocity, imu, gnss, route, ...).
        mutate: called as ``mutate(frame, record)`` before each record is written, to edit it.
        **overrides: replace top-level ``episode.json`` fields (``town=``, ``weather=``, ``dt=``).
    """
    rng = np.random.default_rng(seed)
    folder = Path(root) / episode_id
    (folder / MEASUREMENTS_DIR).mkdir(parents=True, exist_ok=True)
    meta = make_episode_meta(episode_id, size, cameras, frames=frames, **overrides)
    (folder / EPISODE_FILE).write_text(json.dumps(meta, indent=1))
    for c in (*cameras, *((SEG_MEMBER,) if seg else ())):
        (folder / c).mkdir(exist_ok=True)
    for i in range(frames):
        stem = f"{i:06d}"
        record = make_measurement(i, rng, optional)
        if mutate is not None:
            mutate(i, record)
        (folder / MEASUREMENTS_DIR / f"{stem}.json").write_text(json.dumps(record))
        for k, c in enumerate(cameras):
            _write(folder / c / f"{stem}.{image_ext}", _rgb(i, size, k, rng))
        if seg:
            _write(folder / SEG_MEMBER / f"{stem}.png", _seg(size, rng))
    return folder


def write_native_root(root: Path, episodes: int = 2, frames: int = 6, **kwargs: Any) -> Path:
    """Write a raw-logs root of ``episodes`` valid episodes ``ep00``, ``ep01``, ... and return ``root``.

    Episode ``e`` has ``town = Town0{e+1}`` and ``seed = e``; ``kwargs`` go to :func:`write_native_episode`
    (e.g. ``size=``, ``mutate=``).
    """
    for e in range(episodes):
        write_native_episode(root, f"ep{e:02d}", frames, seed=e, town=f"Town0{e + 1}", **kwargs)
    return Path(root)


def steady_light_and_lead(state: str = "green", distance: float | None = 25.0) -> Callable[[int, dict[str, Any]], None]:
    """A ``mutate`` for the writers that replaces the random light and lead of every record by fixed ones."""
    def mutate(frame: int, record: dict[str, Any]) -> None:
        record[F.TRAFFIC_LIGHT] = {"state": state, "affects_ego": True}
        record[F.LEAD_VEHICLE] = {"distance": distance}
    return mutate


# ---- corruptions: each damages one frame and returns the text its reason must contain ----------


def _image(folder: Path, member: str, frame: int) -> Path:
    (path,) = sorted((folder / member).glob(f"{frame:06d}.*"))
    return path


def _measurement(folder: Path, frame: int) -> Path:
    return folder / MEASUREMENTS_DIR / f"{frame:06d}.json"


def _edit(folder: Path, frame: int, fn: Callable[[dict[str, Any]], None]) -> None:
    path = _measurement(folder, frame)
    record = json.loads(path.read_text())
    fn(record)
    path.write_text(json.dumps(record))  # json writes NaN/Infinity tokens, as a buggy logger would


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])


def _flip_scan(path: Path, n: int = 40) -> None:
    """Invert ``n`` bytes in the middle of a JPEG's entropy-coded data (after its last SOS header)."""
    data = bytearray(path.read_bytes())
    sos = data.rindex(b"\xff\xda")
    start, end = sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big"), len(data) - 2
    n = min(n, (end - start) // 2)
    first = (start + end - n) // 2
    data[first:first + n] = bytes(b ^ 0xFF for b in data[first:first + n])
    path.write_bytes(bytes(data))


def _resize(path: Path, factor: int = 2) -> None:
    img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    _write(path, cv2.resize(img, (img.shape[1] * factor, img.shape[0]), interpolation=cv2.INTER_NEAREST))


def _seg_3ch(path: Path) -> None:
    seg = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    _write(path, np.dstack([seg, seg, seg]))


def _seg_id(path: Path, value: int = 30) -> None:
    seg = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    seg[0, 0] = value
    _write(path, seg)


def _set(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    return lambda r: r.__setitem__(key, value)


def _copy_previous(folder: Path, frame: int) -> None:
    previous = json.loads(_measurement(folder, frame - 1).read_text())
    previous[F.FRAME] = frame
    _measurement(folder, frame).write_text(json.dumps(previous))


def _timestamp_back(folder: Path, frame: int) -> None:
    previous = json.loads(_measurement(folder, frame - 1).read_text())
    _edit(folder, frame, _set(F.TIMESTAMP, previous[F.TIMESTAMP] - 0.05))


# kind → (damage(folder, frame), expected reason text)
CORRUPTIONS: dict[str, tuple[Callable[[Path, int], None], str]] = {
    "empty_jpg": (lambda d, i: _image(d, CAMERAS[0], i).write_bytes(b""), "file is empty (0 bytes)"),
    "truncated_jpg": (lambda d, i: _truncate(_image(d, CAMERAS[0], i)), "truncated JPEG"),
    "truncated_png": (lambda d, i: _truncate(_image(d, SEG_MEMBER, i)), "truncated PNG"),
    # OpenCV decodes this without an error; libjpeg reports the corrupt data
    "corrupt_jpg": (lambda d, i: _flip_scan(_image(d, CAMERAS[0], i)), "corrupt JPEG data"),
    "garbage_jpg": (lambda d, i: _image(d, CAMERAS[0], i).write_bytes(b"\x00garbage" * 50), "is not a JPEG file"),
    "wrong_size": (lambda d, i: _resize(_image(d, CAMERAS[0], i)), "size must be"),
    "seg_3ch": (lambda d, i: _seg_3ch(_image(d, SEG_MEMBER, i)), "segmentation must be single-channel, got 3"),
    "seg_id_30": (lambda d, i: _seg_id(_image(d, SEG_MEMBER, i)), "segmentation ids must be in 0..22"),
    "missing_image": (lambda d, i: _image(d, CAMERAS[-1], i).unlink(), "missing file"),
    "missing_measurement": (lambda d, i: _measurement(d, i).unlink(), "missing measurement"),
    "bad_json": (lambda d, i: _measurement(d, i).write_text("{\"frame\": 1,"), "not valid JSON"),
    "nan_speed": (lambda d, i: _edit(d, i, _set(F.SPEED, float("nan"))), "speed must be finite, got NaN"),
    "steer_out_of_range": (lambda d, i: _edit(d, i, lambda r: r[F.CONTROL].__setitem__("steer", 1.5)),
                           "control.steer must be in [-1, 1], got 1.5"),
    "bad_command": (lambda d, i: _edit(d, i, _set(F.COMMAND, 7)), "command must be one of"),
    "missing_field": (lambda d, i: _edit(d, i, lambda r: r.pop(F.CONTROL)), "control is required but missing"),
    "timestamp_back": (_timestamp_back, "timestamp must increase"),
    "duplicate": (_copy_previous, "duplicate of frame"),
}


def corrupt_frame(folder: Path, frame: int, kind: str) -> str:
    """Damage frame ``frame`` of the episode at ``folder`` in the way ``kind`` names.

    Args:
        folder: an episode folder written by :func:`write_native_episode` (RGB as JPEG).
        frame: the frame to damage (≥ 1 for ``timestamp_back`` and ``duplicate``).
        kind: a key of :data:`CORRUPTIONS`.

    Returns:
        Text the frame's quarantine reason must contain.
    """
    damage, expected = CORRUPTIONS[kind]
    damage(Path(folder), frame)
    return expected


DATASET_SIZE = 32  # px, image side of write_processed_dataset
DATASET_FRONT_CAMERA = {"width": DATASET_SIZE, "height": DATASET_SIZE, "fov": 90.0,
                "mount": {"x": 1.3, "y": 0.0, "z": 2.3, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}}


# ---- a processed dataset written by hand, following docs/architecture.md -------------------------

def _dataset_measurement(frame: int, x: float, light: str | None, lead: float | None) -> dict[str, Any]:
    m: dict[str, Any] = {F.FRAME: frame, F.TIMESTAMP: frame * DT_S, F.LOCATION: [x, 0.0, 0.0],
                         F.ROTATION: {"roll": 0.0, "pitch": 0.0, "yaw": 0.0}, F.SPEED: 10.0,
                         F.CONTROL: {"steer": 0.0, "throttle": 0.5, "brake": 0.0}, F.COMMAND: 4,
                         F.LEAD_VEHICLE: {"distance": lead}}
    if light is not None:
        m[F.TRAFFIC_LIGHT] = {"state": light, "affects_ego": True}
    return m


def _noise_image(seed: int, ext: str) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (DATASET_SIZE, DATASET_SIZE, 3), dtype=np.uint8)
    return cv2.imencode(f".{ext}", img)[1].tobytes()


def _striped_seg(seed: int) -> bytes:
    seg = np.full((DATASET_SIZE, DATASET_SIZE), 7, np.uint8)
    seg[: DATASET_SIZE // 2] = 13
    seg[seed % DATASET_SIZE, :] = 10
    return cv2.imencode(".png", seg)[1].tobytes()


def _add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = len(data), 0, 0o644, 0, 0, "", ""
    tar.addfile(info, io.BytesIO(data))


def write_processed_dataset(root: Path, shard_samples: int = 3) -> Path:
    """Write a contract-conformant dataset by hand (plain tarfile/json/pyarrow, ``docs/architecture.md``).

    2 train episodes × 4 frames, 1 val episode × 3 frames; ep0 red light + lead at 5 m, ep1 green + no lead
    vehicle, ep2 no light logged + lead at 35 m; ``index.json`` counts one quarantined frame. Independent of
    ingest, so verify/stats/show are tested against the contract rather than against ingest's own output.
    """
    import pyarrow as pa  # lazy: only this writer needs pyarrow and the processed-dataset modules
    import pyarrow.parquet as pq

    from datakit.ingest.targets import compute_targets
    from datakit.store.frames import FRAME_COLUMNS

    episodes = {"ep0": ("train", "Town01", "ClearNoon", 4), "ep1": ("train", "Town02", "WetSunset", 4),
                "ep2": ("val", "Town01", "ClearNoon", 3)}
    (root / "shards").mkdir(parents=True)
    samples: dict[str, list[tuple[str, str, list[tuple[str, bytes]], dict[str, Any]]]] = {"train": [], "val": []}
    for e, (ep, (split, town, weather, n)) in enumerate(episodes.items()):
        ms = [_dataset_measurement(i, 10.0 * i, ("red", "green", None)[e], (5.0, None, 35.0)[e]) for i in range(n)]
        for m, tg in zip(ms, compute_targets(ms, DT_S)):
            key = sample_key(ep, m[F.FRAME])
            doc = {"schema_version": DATASET_SCHEMA_VERSION, "key": key, "episode": ep, "frame": m[F.FRAME],
                   "measurement": m, "targets": tg}
            seed = 100 * e + m[F.FRAME]
            members = [(f"{cam}.jpg", _noise_image(seed + 7 * c, "jpg")) for c, cam in enumerate(CAMERAS)]
            members += [(f"{SEG_MEMBER}.png", _striped_seg(seed)), (JSON_MEMBER, json.dumps(doc).encode())]
            row = {"key": key, "episode": ep, "frame": m[F.FRAME], "split": split, "town": town,
                   "weather": weather, "command": m[F.COMMAND], "branch": tg[T.BRANCH], "speed": tg[T.SPEED],
                   "light": tg.get(T.LIGHT), "lead_class": tg.get(T.LEAD_CLASS)}
            samples[split].append((key, ep, members, row))
    shards, rows = [], []
    for split, items in samples.items():
        for s in range(math.ceil(len(items) / shard_samples)):
            chunk = items[s * shard_samples:(s + 1) * shard_samples]
            rel = f"shards/{split}-{s:06d}.tar"
            with tarfile.open(root / rel, "w", format=tarfile.USTAR_FORMAT) as tar:
                for key, _, members, _ in chunk:
                    for suffix, data in members:
                        _add_member(tar, f"{key}.{suffix}", data)
            with tarfile.open(root / rel) as tar:   # offsets of the member data, read back
                offsets: dict[str, dict[str, list[int]]] = {}
                for info in tar:
                    k, _, suffix = info.name.partition(".")
                    offsets.setdefault(k, {})[suffix] = [info.offset_data, info.size]
            side = rel.removesuffix(".tar") + ".offsets.json"
            (root / side).write_text(json.dumps({"shard": Path(rel).name, "samples": [
                {"key": k, "members": v} for k, v in offsets.items()]}))
            data = (root / rel).read_bytes()
            shards.append({"path": rel, "split": split, "samples": len(chunk), "bytes": len(data),
                           "sha256": hashlib.sha256(data).hexdigest(),
                           "episodes": list(dict.fromkeys(ep for _, ep, _, _ in chunk)), "offsets": side})
            rows += [{**row, "shard": rel, "position": p} for p, (_, _, _, row) in enumerate(chunk)]
    total = len(rows)
    index = {"schema_version": DATASET_SCHEMA_VERSION, "config": {}, "frames_seen": total + 1,
             "frames_ingested": total, "frames_quarantined": 1,
             "episodes": {ep: {"split": sp, "town": t, "weather": w, "source": f"raw/{ep}",
                               "frames_seen": n + (i == 0), "frames_ingested": n, "frames_quarantined": int(i == 0),
                               "quarantined": None, "missing": [], "cameras": {CAMERAS[0]: DATASET_FRONT_CAMERA}}
                          for i, (ep, (sp, t, w, n)) in enumerate(episodes.items())},
             "splits": {sp: {"episodes": sum(1 for v in episodes.values() if v[0] == sp),
                             "frames": sum(1 for r in rows if r["split"] == sp)} for sp in samples},
             "shards": shards}
    (root / "index.json").write_text(json.dumps(index, indent=1))
    first = next(iter(episodes))
    (root / "quarantine.jsonl").write_text(json.dumps({"episode": first, "frame": 999, "file": f"{first}/x.json",
                                                       "reason": "r", "problems": ["r"]}) + "\n")
    (root / "stats.json").write_text(json.dumps({
        "schema_version": DATASET_SCHEMA_VERSION, "frames": total, "fields": {}, "histograms": {},
        "splits": {sp: {"frames": index["splits"][sp]["frames"], "fields": {}, "histograms": {}} for sp in samples}}))
    types = {"frame": pa.int64(), "command": pa.int64(), "branch": pa.int64(), "speed": pa.float64(),
             "light": pa.int64(), "lead_class": pa.int64(), "position": pa.int64()}
    table = pa.table({c: pa.array([r[c] for r in rows], type=types.get(c, pa.string())) for c in FRAME_COLUMNS})
    pq.write_table(table, root / "frames.parquet")
    return root
