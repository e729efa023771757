"""`datakit show`: render one processed sample to an image — cameras, segmentation, waypoints, labels.

Layout (every tile has the front camera's size W×H; other cameras are resized to it)::

    +--------------+------------------------+--------------+
    | rgb_left     | rgb_front + waypoints  | rgb_right    |
    +--------------+------------------------+--------------+
    | rgb_rear     | seg_front over front   | text panel   |
    +--------------+------------------------+--------------+

so the rendering is ``(2·H, 3·W, 3)`` BGR. The two target waypoints (ego frame, on the ground
plane z = 0) are projected into the front view with a pinhole model built from the front camera's
``width``, ``height``, ``fov`` and ``mount`` in the episode metadata (``index.json: episodes``);
when the dataset carries no camera metadata the default in :data:`DEFAULT_FRONT_CAMERA` is used and
the text panel says so (``docs/targets.md``). :func:`check_sample` says what ``datakit verify`` would say about
the sample shown — its images judged by ingest's own check, its shard against ``index.json`` — so a damaged
frame (a flipped bit that OpenCV decodes through) is never shown without a word (issue 20 §2).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import pyarrow.compute as pc

from datakit.errors import ConfigError, MissingKeyError, OutputNotWritableError, ShardCorruptError
from datakit.formats.cameras import is_nominal, nominal_reason
from datakit.imagesize import declared_size, pixels_problem
from datakit.limits import DEFAULT_LIMITS
from datakit.media import check_image
from datakit.outputs import write_atomic
from datakit.schema import (
    BRANCHES,
    CAMERAS,
    COMMAND_NAMES,
    JSON_MEMBER,
    LEAD_CLASS_NAMES,
    NUM_SEG_CLASSES,
    SEG_MEMBER,
    F,
    S,
    T,
    parse_sample_key,
)
from datakit.store.frames import Col, load_frames
from datakit.store.index import load_index
from datakit.store.shards import ShardFile

__all__ = ["CARLA_PALETTE", "DEFAULT_FRONT_CAMERA", "load_sample", "project_ground_points",
           "render_sample", "show_frame", "check_sample"]

# CARLA's semantic-segmentation palette (CityScapes colours), tag → RGB, tags 0..22.
CARLA_PALETTE = np.array([
    (0, 0, 0), (70, 70, 70), (100, 40, 40), (55, 90, 80), (220, 20, 60), (153, 153, 153),
    (157, 234, 50), (128, 64, 128), (244, 35, 232), (107, 142, 35), (0, 0, 142), (102, 102, 156),
    (220, 220, 0), (70, 130, 180), (81, 0, 81), (150, 100, 100), (230, 150, 140), (180, 165, 180),
    (250, 170, 30), (110, 190, 160), (170, 120, 50), (45, 60, 150), (145, 170, 100)], dtype=np.uint8)
assert len(CARLA_PALETTE) == NUM_SEG_CLASSES

# Assumed front camera when a dataset has no camera metadata: the roof camera common to CARLA
# collectors (LBC, TransFuser), level; mount in the vehicle frame (x forward, y left, z up, m;
# yaw counter-clockwise, pitch positive looking up, deg).
DEFAULT_FRONT_CAMERA: dict[str, Any] = {
    "fov": 90.0, "mount": {"x": 1.3, "y": 0.0, "z": 2.3, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}}

_SEG_ALPHA = 0.55                      # weight of the palette colour in the segmentation overlay
_WAYPOINT_COLOURS = ((0, 255, 255), (255, 0, 255))   # BGR: near yellow, far magenta


# ---- reading one sample -------------------------------------------------------------------------

def load_sample(dataset: Path | str, key: str) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Fetch one sample's members by key through ``frames.parquet`` and the offsets sidecar.

    Args:
        dataset: the dataset directory.
        key: the sample key ``{episode}_{frame:06d}``.

    Returns:
        ``(members {suffix: bytes}, index.json)``.

    Raises:
        MissingKeyError: the key is not in the dataset (the message suggests existing keys).
        ShardCorruptError: the shard cannot be read.
    """
    root = Path(dataset)
    index = load_index(root)
    frames = load_frames(root)
    row = pc.index(frames.column(Col.KEY), key).as_py()
    if row < 0:
        hint = ", ".join(frames.column(Col.KEY).slice(0, 3).to_pylist())
        raise MissingKeyError(f"{root}: no sample with key {key!r} (keys look like {hint}, ...; "
                              f"`datakit stats {root}` lists the episodes)")
    shard = str(frames.column(Col.SHARD)[row].as_py())
    entry = next((e for e in index["shards"] if e["path"] == shard or Path(e["path"]).name == Path(shard).name),
                 None)
    if entry is None:
        raise ShardCorruptError(f"{root}: frames.parquet puts {key} in shard {shard!r}, which index.json does not list")
    with ShardFile(root / entry["path"]) as shard:
        try:
            sample = shard.samples[shard.position(key)]
        except KeyError:
            raise ShardCorruptError(f"{entry['path']}: offsets sidecar lacks {key}; "
                                    f"run `datakit verify {root}`") from None
        shard.check_headers(sample)       # the sidecar's offsets really point at this sample's members
        return shard.read_sample(key), index


def _member(members: Mapping[str, bytes], name: str) -> bytes | None:
    return next((data for suffix, data in members.items() if suffix.partition(".")[0] == name), None)


# ---- geometry -----------------------------------------------------------------------------------

def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def project_ground_points(points_ego: np.ndarray, camera: Mapping[str, Any], width: int, height: int) -> np.ndarray:
    """Project ego-frame ground points into a pinhole camera.

    Args:
        points_ego: (K, 2) [x forward, y left] m on the ground plane z = 0.
        camera: ``{"fov": deg, "mount": {x, y, z m, roll, pitch, yaw deg}}`` in the vehicle frame
            (yaw counter-clockwise, pitch positive looking up, roll about the optical axis — the synthetic
            town renderer's convention, ``datakit/synth/render.py``).
        width: image width in px.
        height: image height in px.

    Returns:
        (K, 2) pixel coordinates [u, v]; NaN for points behind the camera.
    """
    mount = {**DEFAULT_FRONT_CAMERA["mount"], **(camera.get("mount") or {})}
    fov = math.radians(float(camera.get("fov", DEFAULT_FRONT_CAMERA["fov"])))
    focal = width / (2.0 * math.tan(fov / 2.0))                       # px
    d = np.column_stack([points_ego[:, 0] - mount["x"], points_ego[:, 1] - mount["y"],
                         np.full(len(points_ego), -float(mount["z"]))])  # (K, 3) camera → point, vehicle frame
    yaw, pitch, roll = (math.radians(float(mount.get(k, 0.0))) for k in ("yaw", "pitch", "roll"))
    body = d @ (_rot_z(yaw) @ _rot_y(-pitch) @ _rot_x(roll))          # (K, 3) in the camera's x fwd, y left, z up
    depth, left, up = body[:, 0], body[:, 1], body[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack([width / 2.0 - focal * left / depth, height / 2.0 - focal * up / depth])
    uv[depth <= 1e-6] = np.nan
    return uv


def _front_camera(index: Mapping[str, Any], episode: str) -> tuple[dict[str, Any], bool]:
    """The front camera's metadata from index.json (``episodes[ep].cameras`` or ``.meta.cameras``)."""
    ep = (index.get("episodes") or {}).get(episode) or {}
    cameras = ep.get("cameras") or (ep.get("meta") or {}).get("cameras") or {}
    cam = cameras.get(CAMERAS[0])
    return (dict(cam), True) if cam else (dict(DEFAULT_FRONT_CAMERA), False)


# ---- drawing ------------------------------------------------------------------------------------

def _decode(data: bytes | None, flags: int) -> np.ndarray | None:
    if not data:
        return None
    bomb = pixels_problem(declared_size(data), len(data), DEFAULT_LIMITS.max_image_pixels)
    if bomb is not None:       # judged by its header: never decode what would not fit in memory
        raise ShardCorruptError(f"an image member {bomb}; run `datakit verify`")
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def _label(img: np.ndarray, text: str) -> None:
    cv2.putText(img, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(img, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)


def _tile(img: np.ndarray | None, name: str, w: int, h: int) -> np.ndarray:
    if img is None:
        tile = np.full((h, w, 3), 64, np.uint8)
        _label(tile, f"{name}: absent")
        return tile
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[:2] != (h, w):
        tile = cv2.resize(img[..., :3], (w, h), interpolation=cv2.INTER_AREA)
    else:
        tile = img[..., :3].copy()
    _label(tile, name)
    return tile


def _text_lines(doc: Mapping[str, Any], mount_known: bool) -> list[str]:
    m, t = doc.get(S.MEASUREMENT, {}), doc.get(S.TARGETS, {})
    cmd = m.get(F.COMMAND)
    branch = t.get(T.BRANCH)
    lines = [str(doc.get("key", "")),
             f"command {COMMAND_NAMES.get(cmd, cmd)} -> {BRANCHES[branch] if branch is not None else '?'}",
             f"speed {float(t.get(T.SPEED, m.get(F.SPEED, float('nan')))):.2f} m/s"]
    tl = m.get(F.TRAFFIC_LIGHT)
    lines.append(f"light {tl.get('state')} -> {t.get(T.LIGHT)}" if tl is not None else "light: not logged")
    lead = m.get(F.LEAD_VEHICLE)
    if lead is not None:
        dist = lead.get("distance")
        cls = t.get(T.LEAD_CLASS)
        lines.append(f"lead {'none' if dist is None else f'{dist:.1f} m'} -> "
                     f"{cls} ({LEAD_CLASS_NAMES[cls] if cls is not None else '?'})")
    else:
        lines.append("lead: not logged")
    for i, (wp, ok) in enumerate(zip(t.get(T.WAYPOINTS, []), t.get(T.WAYPOINTS_VALID, []))):
        lines.append(f"w{i} ({wp[0]:.2f}, {wp[1]:.2f}) m" + ("" if ok else " invalid"))
    if not mount_known:
        lines.append("camera mount: assumed")
    return lines


def render_sample(members: Mapping[str, bytes], index: Mapping[str, Any], scale: int = 1) -> np.ndarray:
    """Render one sample (its encoded members) as the mosaic described in the module docstring.

    Args:
        members: ``{suffix: bytes}`` of the sample (as a shard holds them).
        index: the dataset's ``index.json`` (for the front camera's metadata).
        scale: every tile is drawn at ``scale`` times the front camera's size (pixels repeated), so small
            frames stay readable; waypoints and text are drawn at the scaled size.

    Returns:
        (2·H·scale, 3·W·scale, 3) uint8 BGR image, W×H the front camera's size.

    Raises:
        ShardCorruptError: the JSON member is missing or does not parse, or the front image does
            not decode (the message ends in "run `datakit verify`").
        ConfigError: the front camera's mount is nominal (not logged; waypoints cannot be projected).
    """
    raw = members.get(JSON_MEMBER)
    try:
        doc = json.loads(bytes(raw).decode("utf-8")) if raw is not None else None
    except (ValueError, RecursionError) as e:
        raise ShardCorruptError(f"the {JSON_MEMBER} member does not parse ({e}); run `datakit verify`") from e
    if not isinstance(doc, dict):
        raise ShardCorruptError(f"the {JSON_MEMBER} member is missing or not a JSON object; run `datakit verify`")
    key = str(doc.get("key", ""))
    front = _decode(_member(members, CAMERAS[0]), cv2.IMREAD_COLOR)
    if front is None:
        raise ShardCorruptError(f"the {CAMERAS[0]} image is missing or undecodable; run `datakit verify`")
    if scale > 1:
        front = cv2.resize(front, (front.shape[1] * scale, front.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    h, w = front.shape[:2]
    episode = doc.get("episode") or parse_sample_key(key)[0]
    camera, mount_known = _front_camera(index, episode)
    if mount_known and is_nominal(camera):
        raise ConfigError(nominal_reason(CAMERAS[0], f"episode {episode}", "the waypoints cannot be projected into "
                                                                          "its image"))

    # Front view with the target waypoints projected onto the ground.
    view = front.copy()
    t = doc.get(S.TARGETS, {})
    wps = np.asarray(t.get(T.WAYPOINTS, []), dtype=np.float64).reshape(-1, 2)
    valid = list(t.get(T.WAYPOINTS_VALID, [True] * len(wps)))
    uv = project_ground_points(wps, camera, w, h)
    drawn = [(i, (int(round(p[0])), int(round(p[1])))) for i, (p, ok) in enumerate(zip(uv, valid))
             if ok and np.isfinite(p).all()]
    path = [(w // 2, h - 1)] + [pt for _, pt in drawn]      # from the bottom centre through the waypoints
    for (i, _), a, b in zip(drawn, path, path[1:]):
        cv2.line(view, a, b, _WAYPOINT_COLOURS[i % len(_WAYPOINT_COLOURS)], 1, cv2.LINE_AA)
    for i, pt in drawn:                                      # markers last, on top of the lines
        cv2.circle(view, pt, max(2, w // 64), _WAYPOINT_COLOURS[i % len(_WAYPOINT_COLOURS)], -1, cv2.LINE_AA)

    # Segmentation overlay on the front view.
    seg = _decode(_member(members, SEG_MEMBER), cv2.IMREAD_UNCHANGED)
    if seg is not None:
        if seg.ndim == 3:
            seg = seg[..., 0]
        colours = CARLA_PALETTE[np.clip(seg, 0, NUM_SEG_CLASSES - 1)][..., ::-1]   # RGB → BGR
        colours = cv2.resize(colours, (w, h), interpolation=cv2.INTER_NEAREST) if seg.shape[:2] != (h, w) else colours
        overlay = cv2.addWeighted(front, 1.0 - _SEG_ALPHA, np.ascontiguousarray(colours), _SEG_ALPHA, 0.0)
    else:
        overlay = None

    panel = np.zeros((h, w, 3), np.uint8)
    lines = _text_lines(doc, mount_known)
    scale = min(0.5, h / (len(lines) + 1) / 24.0)       # font scale that fits the panel height
    while scale > 0.1 and max(cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
                              for line in lines) > w - 8:
        scale *= 0.9                                      # … and its width
    step = h / (len(lines) + 1)
    for n, line in enumerate(lines):
        cv2.putText(panel, line, (4, int(step * (n + 1))), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)

    tiles = {cam: _tile(_decode(_member(members, cam), cv2.IMREAD_COLOR), cam, w, h) for cam in CAMERAS[1:]}
    top = [tiles[CAMERAS[1]], _tile(view, f"{CAMERAS[0]} + waypoints", w, h), tiles[CAMERAS[2]]]
    bottom = [tiles[CAMERAS[3]], _tile(overlay, SEG_MEMBER, w, h), panel]
    return np.vstack([np.hstack(top), np.hstack(bottom)])


def show_frame(dataset: Path | str, key: str, out: Path | str, scale: int = 1) -> tuple[int, int]:
    """Render the sample ``key`` of a dataset to an image file (PNG by the extension of ``out``).

    Args:
        dataset: the dataset directory.
        key: the sample key.
        out: output image path; its parent directory is created.
        scale: integer magnification of every tile (1 to 16; see :func:`render_sample`).

    Returns:
        (width, height) of the written image in px.

    Raises:
        MissingKeyError: the dataset has no sample ``key``.
        InputNotFoundError: ``dataset`` is not a dataset (no index.json or frames.parquet).
        ShardCorruptError: the sample's shard or members are damaged (names the dataset and key).
        OutputNotWritableError: the image cannot be written.
        ConfigError: ``scale`` out of range, or the front camera's mount is nominal (the message names the
            ingest flags that record the producer's mount).
    """
    if isinstance(scale, bool) or not isinstance(scale, int) or not 1 <= scale <= 16:
        raise ConfigError(f"--scale: expected an integer from 1 to 16, got {scale!r}")
    members, index = load_sample(dataset, key)
    try:
        img = render_sample(members, index, scale)
    except ShardCorruptError as e:  # say which dataset and sample, so the fix can be found
        raise ShardCorruptError(f"{dataset}: sample {key}: {e} {dataset}") from e
    except ConfigError as e:
        raise ConfigError(f"{dataset}: {e}") from e
    except (TypeError, ValueError, KeyError, IndexError, AttributeError, OverflowError) as e:
        # a JSON member that parses but is not a datakit sample (wrong types): say so, not a traceback
        raise ShardCorruptError(f"{dataset}: sample {key}: the {JSON_MEMBER} member is not a datakit sample "
                                f"({type(e).__name__}: {e}); run `datakit verify {dataset}`") from e
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        try:
            ok, buf = cv2.imencode(out.suffix or ".png", img)
        except cv2.error:
            ok = False
        if not ok:
            raise OutputNotWritableError(f"{out}: cannot encode an image with extension {out.suffix!r}; use .png")
        write_atomic(out, buf.tobytes())           # replaces the name: never written through a link
    except OutputNotWritableError:
        raise
    except OSError as e:
        raise OutputNotWritableError(f"{out}: cannot write the rendering ({e})") from e
    return img.shape[1], img.shape[0]


def check_sample(dataset: Path | str, key: str) -> list[str]:
    """What ``datakit verify`` would say about the sample ``key`` and its shard (empty when nothing).

    Each image member is judged by ingest's check (:func:`datakit.media.check_image`: magic bytes,
    truncation, undecodable or corrupt data, channels, tag range), and the sample's shard is hashed against
    its ``index.json`` entry (size, sha256) — a flipped bit that every decoder reads through still changes it.

    Raises:
        MissingKeyError, ShardCorruptError: as :func:`load_sample`.
    """
    root = Path(dataset)
    members, index = load_sample(root, key)
    problems = []
    for suffix, data in members.items():
        member, _, ext = suffix.partition(".")
        if ext.lower() in ("jpg", "jpeg", "png"):
            problems += [f"{key}.{suffix}: {p}" for p in check_image(bytes(data), ext.lower(), member, None).problems]
    frames = load_frames(root)
    row = pc.index(frames.column(Col.KEY), key).as_py()
    shard = str(frames.column(Col.SHARD)[row].as_py())
    entry = next((e for e in index["shards"] if e["path"] == shard or Path(e["path"]).name == Path(shard).name), None)
    if entry is not None:
        sha, size = hashlib.sha256(), 0
        fd = os.open(root / entry["path"], os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                return [*problems, f"{entry['path']}: not a regular file"]
            while chunk := f.read(1 << 20):
                sha.update(chunk)
                size += len(chunk)
        if size != entry.get("bytes"):
            problems.append(f"{entry['path']}: size is {size:,} bytes, index.json says {entry.get('bytes')!r}")
        if sha.hexdigest() != entry.get("sha256"):
            problems.append(f"{entry['path']}: sha256 is {sha.hexdigest()}, index.json says {entry.get('sha256')!r}")
    return problems
