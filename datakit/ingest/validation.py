"""Frame and episode validation shared by every raw format: schema, images, timestamps, duplicates.

Ingest calls :func:`validate_episode` (or streams :func:`iter_validate`) on each
:class:`~datakit.formats.base.RawEpisode` a reader yields. Every problem of a frame is collected
(not only the first); each is one string ``"<file>: <what was expected>, got <what was found>"``,
e.g. ``ep_0001/measurements/000123.json: speed must be finite, got NaN``.

Checks (``docs/raw-log-format.md`` § Validation defines them precisely):

- measurement record against ``schemas/measurement.schema.json`` by the checker of
  :mod:`datakit.ingest.schemacheck` (compiled from the schema file itself), which also requires every
  number to be finite; plus ``frame`` equal to the file stem and ``speed <= max_speed_mps``;
- every image read and decoded once (:func:`datakit.media.check_image`; a camera JPEG is
  entropy-decoded at 1/8 scale and judged by its header, a PNG decoded in full): 0-byte, content
  not matching the extension, truncated (JPEG without the FFD9 end-of-image marker, PNG without
  its IEND chunk; OpenCV decodes a truncated JPEG partially without error), undecodable, corrupt
  JPEG data (libjpeg's warnings), wrong size versus ``episode.json`` cameras, wrong channel count
  or dtype, segmentation ids > 22;
- missing files: a frame lacking a member that other frames of its episode have;
- timestamps strictly increasing and duplicate frames (same timestamp and location as the
  previous frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from datakit.errors import ConfigError
from datakit.formats.base import ImageRef, RawEpisode, RawFrame
from datakit.ingest.schemacheck import check_episode_meta, check_measurement, format_value, is_json_type
from datakit.limits import DEFAULT_LIMITS, LimitExceeded, Limits
from datakit.media import check_image
from datakit.schema import (
    CAMERAS,
    EPISODE_FILE,
    IMAGE_MEMBERS,
    SEG_MEMBER,
    F,
)

__all__ = [
    "ValidationConfig",
    "FrameValidation",
    "EpisodeValidation",
    "validate_episode",
    "iter_validate",
    "check_episode",
    "check_measurement",
    "check_episode_meta",
    "check_image",
]


@dataclass
class ValidationConfig:
    """Options of frame validation; the hard ranges live in the JSON Schemas."""

    # Members every episode must have; an episode lacking one entirely is quarantined whole.
    # Members an episode has are required in every one of its frames regardless.
    required_members: tuple[str, ...] = (CAMERAS[0],)
    check_images: bool = True            # decode every image once (False: presence checks only)
    check_image_size: bool = True        # compare H×W with episode.json cameras (px)
    max_speed_mps: float = 100.0         # m/s, plausibility bound on |speed| (the schema's speed is signed)
    min_timestamp_step_s: float = 0.0    # s, a frame's timestamp must exceed the previous one by more
    duplicate_location_tol_m: float = 1e-6  # m, locations closer than this count as the same
    keep_bytes: bool = False             # return the encoded bytes read (FrameValidation.data)
    keep_segmentation: bool = False      # return the decoded segmentation (FrameValidation.segmentation)
    limits: Limits = DEFAULT_LIMITS      # file sizes and image pixels (ingest passes IngestConfig.limits)

    def __post_init__(self) -> None:
        if isinstance(self.limits, dict):
            self.limits = Limits.from_dict(self.limits)
        self.required_members = tuple(self.required_members)
        for m in self.required_members:
            if m not in IMAGE_MEMBERS:
                raise ConfigError(f"ValidationConfig.required_members: unknown member {m!r}, "
                                  f"expected some of {', '.join(IMAGE_MEMBERS)}")
        for name in ("max_speed_mps", "min_timestamp_step_s", "duplicate_location_tol_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"ValidationConfig.{name} must be a finite number >= 0, got {value!r}")


class _Verdict:
    """``ok`` and ``reason`` of a verdict that holds its problems in ``problems``."""

    problems: list[str]

    @property
    def ok(self) -> bool:
        """True when there is no problem (for an episode: the episode itself is usable, frames may be bad)."""
        return not self.problems

    @property
    def reason(self) -> str:
        """Every problem joined by ``"; "`` (empty when ok)."""
        return "; ".join(self.problems)


@dataclass
class FrameValidation(_Verdict):
    """The verdict on one frame.

    ``problems[i]`` is a full message ``"<file>: <what>"`` and ``files[i]`` the file it is about
    (relative ``<episode>/<folder>/<name>``). A frame with any problem is quarantined with
    ``file`` and ``reason``.
    """

    episode: str
    frame: int
    source: str                                   # the frame's measurement file (RawFrame.source)
    problems: list[str] = field(default_factory=list)
    files: list[str] = field(default_factory=list)  # aligned with problems
    data: dict[str, bytes] = field(default_factory=dict)  # member → encoded bytes (cfg.keep_bytes)
    segmentation: np.ndarray | None = None        # (H, W) uint8 tags (cfg.keep_segmentation, when valid)

    @property
    def file(self) -> str:
        """The offending file: the file of the first problem (the measurement file when ok)."""
        return self.files[0] if self.files else self.source

    def add(self, file: str, what: str) -> None:
        """Record one problem about ``file``."""
        self.files.append(file)
        self.problems.append(f"{file}: {what}")


@dataclass
class EpisodeValidation(_Verdict):
    """The verdict on one episode.

    When ``problems`` is non-empty the whole episode is unusable: quarantine it once with
    ``reason`` and count all ``frames_seen`` frames as quarantined; ``frames`` is then empty
    (frames are not checked). Otherwise ``frames`` has one entry per ``RawEpisode.frames``, same
    order.
    """

    episode: str
    source: str
    frames_seen: int                              # len(RawEpisode.frames)
    problems: list[str] = field(default_factory=list)
    frames: list[FrameValidation] = field(default_factory=list)

    @property
    def frames_ok(self) -> int:
        """Number of frames without any problem."""
        return sum(1 for f in self.frames if f.ok)


# ---- images -------------------------------------------------------------------------------------

def _ext(ref: ImageRef) -> str:
    ext = ref.ext.lower().lstrip(".")
    return "jpg" if ext == "jpeg" else ext



# ---- episodes ------------------------------------------------------------------------------------


def _camera_of(member: str) -> str:
    return "rgb_" + member.removeprefix("seg_") if member.startswith("seg_") else member


def _sizes(meta: dict[str, Any]) -> dict[str, tuple[int, int]]:
    """Expected (width, height) px per member from episode.json cameras (seg_X shares rgb_X's)."""
    cams = meta.get("cameras") if isinstance(meta, dict) else None
    sizes: dict[str, tuple[int, int]] = {}
    if not isinstance(cams, dict):
        return sizes
    for member in IMAGE_MEMBERS:
        cam = cams.get(member) or cams.get(_camera_of(member))
        if isinstance(cam, dict) and all(is_json_type(cam.get(k), "integer") for k in ("width", "height")):
            sizes[member] = (int(cam["width"]), int(cam["height"]))
    return sizes


def _members(ep: RawEpisode) -> list[str]:
    present = {m for f in ep.frames for m in f.images}
    return [m for m in IMAGE_MEMBERS if m in present] + sorted(present - set(IMAGE_MEMBERS))


def check_episode(ep: RawEpisode, cfg: ValidationConfig) -> list[str]:
    """Episode-level problems (any one quarantines the whole episode).

    The reader's own episode problems, ``episode.json`` against its schema and its
    ``episode_id``, a required member (``cfg.required_members``) or a camera declared in
    ``episode.json`` with no image in any frame, and an episode with no frame at all.
    """
    problems = list(ep.problems)
    meta_file = f"{ep.episode}/{EPISODE_FILE}"
    if ep.meta or not ep.problems:  # empty meta with a problem: the reader could not read it, and said so
        problems += [f"{meta_file}: {p}" for p in check_episode_meta(ep.meta)]
        meta_id = ep.meta.get("episode_id") if isinstance(ep.meta, dict) else None
        if isinstance(meta_id, str) and meta_id != ep.episode:
            problems.append(f"{meta_file}: episode_id must equal the folder name {ep.episode!r}, got {meta_id!r}")
    if not ep.frames:
        problems.append(f"{ep.source}: episode has no frames")
        return problems
    present = set(_members(ep))
    for member in cfg.required_members:
        if member not in present:
            problems.append(f"{ep.episode}/{member}/: required member {member} has no image in any frame")
    cams = ep.meta.get("cameras") if isinstance(ep.meta, dict) else None
    if isinstance(cams, dict):
        for cam in cams:
            if cam in IMAGE_MEMBERS and cam not in present:
                problems.append(f"{ep.episode}/{cam}/: camera declared in {EPISODE_FILE} has no image in any frame")
    return problems


def _location(m: dict[str, Any]) -> list[float] | None:
    loc = m.get(F.LOCATION)
    if type(loc) is list and len(loc) == 3 and all(type(c) in (int, float) and math.isfinite(c) for c in loc):
        return loc
    return None


def _same_place(a: list[float], b: list[float], tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b))


def iter_validate(ep: RawEpisode, cfg: ValidationConfig) -> Iterator[FrameValidation]:
    """Validate the frames of one episode in order, one :class:`FrameValidation` per frame.

    A generator, so ingest can stream (with ``cfg.keep_bytes`` it gets the bytes it must write
    without reading them twice). Call :func:`check_episode` first: it assumes the episode itself
    is usable. Each image is read and decoded exactly once.

    Args:
        ep: the episode as a reader produced it.
        cfg: validation options.

    Yields:
        The verdict on each frame of ``ep.frames``, same order.
    """
    members = _members(ep)
    sizes = _sizes(ep.meta) if cfg.check_image_size else {}
    seen_ext: dict[str, str] = {}
    prev: tuple[int, float, list[float] | None, dict[str, Any]] | None = None  # frame, t, location, record
    for raw in ep.frames:
        v = FrameValidation(episode=ep.episode, frame=raw.frame, source=raw.source)
        for p in raw.problems:
            v.files.append(p.split(": ", 1)[0])
            v.problems.append(p)
        m = raw.measurement
        if m is not None:
            for p in check_measurement(m):
                v.add(raw.source, p)
            if type(m) is dict:
                prev = _check_sequence(raw, m, prev, v, cfg)
        _check_images(raw, members, sizes, seen_ext, v, cfg)
        yield v


def _check_sequence(raw: RawFrame, m: dict[str, Any], prev: Any, v: FrameValidation,
                    cfg: ValidationConfig) -> Any:
    """Frame index, plausibility, monotonic timestamps and duplicates; returns the new 'previous'."""
    idx = m.get(F.FRAME)
    if is_json_type(idx, "integer") and idx != raw.frame:
        v.add(raw.source, f"frame must equal the file stem {raw.frame}, got {format_value(idx)}")
    speed = m.get(F.SPEED)
    if type(speed) in (int, float) and math.isfinite(speed) and abs(speed) > cfg.max_speed_mps:
        v.add(raw.source, f"speed must be within ±{cfg.max_speed_mps} m/s (max_speed_mps; negative: reversing), "
                          f"got {format_value(speed)}")
    t = m.get(F.TIMESTAMP)
    if type(t) not in (int, float) or not math.isfinite(t):
        return prev  # reported by the schema check; the next frame compares with the last good one
    loc = _location(m)
    if prev is not None:
        p_frame, p_t, p_loc, p_rec = prev
        if t == p_t and loc is not None and p_loc is not None and _same_place(loc, p_loc, cfg.duplicate_location_tol_m):
            same = {k: x for k, x in m.items() if k != F.FRAME} == {k: x for k, x in p_rec.items() if k != F.FRAME}
            what = "identical measurement" if same else f"same timestamp {format_value(t)} s and location"
            v.add(raw.source, f"duplicate of frame {p_frame:06d} ({what})")
        elif not t > p_t + cfg.min_timestamp_step_s:
            v.add(raw.source, f"timestamp must increase, got {format_value(t)} s after {format_value(p_t)} s "
                              f"at frame {p_frame:06d}")
    return raw.frame, t, loc, m


def _check_images(raw: RawFrame, members: list[str], sizes: dict[str, tuple[int, int]],
                  seen_ext: dict[str, str], v: FrameValidation, cfg: ValidationConfig) -> None:
    folder = raw.source.rsplit("/", 2)[0] if raw.source.count("/") >= 2 else raw.episode
    for member in members:
        ref = raw.images.get(member)
        if ref is None:
            ext = seen_ext.get(member, "png" if member.startswith("seg_") else "jpg")
            v.add(f"{folder}/{member}/{raw.frame:06d}.{ext}", "missing file (other frames of the episode have one)")
            continue
        source = ref.source or f"{folder}/{member}/{raw.frame:06d}.{ref.ext}"
        try:
            data = ref.read(cfg.limits.max_member_bytes)
        except LimitExceeded as e:
            v.files.append(source)
            v.problems.append(str(e) if str(e).startswith(source) else f"{source}: {e}")
            continue
        except OSError as e:
            v.add(source, f"cannot be read ({e.strerror or e})")
            continue
        ext = _ext(ref)
        seen_ext.setdefault(member, ext)
        if cfg.keep_bytes:
            v.data[member] = data
        if not cfg.check_images:
            continue
        size = sizes.get(member)
        checked = check_image(data, ext, member, size, cfg.limits.max_image_pixels)
        for p in checked.problems:
            v.add(source, p)
        if checked.size is not None and size is None and cfg.check_image_size:
            # no size in episode.json: the first decoded image of a member fixes it for the rest
            sizes[member] = checked.size
        if cfg.keep_segmentation and member == SEG_MEMBER and checked.array is not None and not checked.problems:
            v.segmentation = checked.array


def validate_episode(ep: RawEpisode, cfg: ValidationConfig | None = None) -> EpisodeValidation:
    """Validate one episode: episode-level checks, then every frame.

    Args:
        ep: the episode as a reader produced it (``NativeReader().read_episode(...)``).
        cfg: validation options (defaults when None).

    Returns:
        An :class:`EpisodeValidation`. If ``.problems`` is non-empty quarantine the whole episode
        with ``.reason`` (``.frames`` is empty, ``.frames_seen`` frames are lost); otherwise
        ``.frames[i]`` is the verdict on ``ep.frames[i]``: quarantine those with problems with
        ``(episode, frame, file, reason)``, keep the rest.
    """
    cfg = cfg or ValidationConfig()
    result = EpisodeValidation(episode=ep.episode, source=ep.source, frames_seen=len(ep.frames),
                               problems=check_episode(ep, cfg))
    if result.ok:
        result.frames = list(iter_validate(ep, cfg))
    return result
