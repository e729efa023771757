"""Reader of the paper's CARLA collector output: WebDataset shards ``{Town}_{Weather}_{behavior}_{NNNNNN}.tar``.

Layout (``docs/formats.md``)::

    root/[{navigation_type}/]{Town}_{Weather}_{behavior}_{NNNNNN}.tar   plain or gzip tar (by content)
    root/[{navigation_type}/]{Town}_configuration.json                 optional collector settings
      sampleNNNNNN.jpeg | .front.jpeg .back.jpeg .left.jpeg .right.jpeg
      sampleNNNNNN.json  plain JSON or jsonpickle (numpy arrays/scalars), CARLA (left-handed) frame

The data has no episode boundaries; :func:`segment` cuts a shard series into episodes at shard-name
series changes, shard-number gaps, sample-key gaps, collision resets and location jumps, and records
which rule fired in ``RawEpisode.boundaries``. Measurements are mapped to the native schema
(right-handed: ``y → −y``, ``yaw → −yaw``; the routing command to RoadOption); validation,
quarantine and targets are ingest's job.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import cv2
import numpy as np

from datakit.errors import ConfigError, InputNotFoundError, NameCollisionError
from datakit.formats.base import Detection, ImageRef, RawEpisode, RawFrame
from datakit.formats.cameras import check_camera_options, resolve_cameras
from datakit.formats.carla import (
    COLLECTOR_KEYS,
    CONVENTIONS,
    SPEED_NOISE_MPS,
    collector_to_native,
    command_value,
    decide_convention,
    estimate_geo_reference,
    missing_of,
    rotate_image,
    seg_list_png,
    truthy,
)
from datakit.formats.jsondecode import GZIP_MAGIC, JSONDecodeProblem, decode_jsonpickle, load_json_bytes, loads_lenient
from datakit.formats.tarstream import (
    STREAM_ERRORS,
    GzipCursor,
    Window,
    is_gzip,
    iter_shard_samples,
    open_maybe_gzip,
    printable,
)
from datakit.imagesize import declared_size, pixels_problem
from datakit.limits import DEFAULT_LIMITS, MAX_FRAME, LimitExceeded, Limits, read_bytes_limited
from datakit.schema import CAMERAS, RAW_SCHEMA_VERSION, SEG_MEMBER

__all__ = ["CollectorConfig", "CollectorReader", "SHARD_NAME", "parse_shard_name", "segment", "iter_shard_samples"]

NAME = "collector"
SHARD_NAME = re.compile(r"^(?P<town>Town[0-9A-Za-z]+)_(?P<weather>[0-9A-Za-z]+)_(?P<behavior>[0-9A-Za-z]+)"
                        r"_(?P<index>\d{6})\.tar$")
_SAMPLE_KEY = re.compile(r"^sample(?P<tick>[0-9]{1,8})$")    # ASCII digits, tick <= MAX_FRAME
_CONFIG_SUFFIX = "_configuration.json"

# Tar member suffix → schema member. The single-camera variant logs only ``jpeg`` (front).
_FRONT, _LEFT, _RIGHT, _REAR = CAMERAS
_IMAGE_MEMBERS = {**{ext: _FRONT for ext in ("jpeg", "jpg", "png")},
                  **{f"{view}.{ext}": member
                     for view, member in (("front", _FRONT), ("left", _LEFT), ("right", _RIGHT), ("back", _REAR))
                     for ext in ("jpeg", "jpg", "png")}}
_JSON = "json"


@dataclass
class CollectorConfig:
    """How to read collector shards (``datakit ingest --format collector``)."""

    jump_m: float = 20.0            # m, a location jump larger than this between samples starts an episode
    split_on_collision: bool = True  # start a new episode after a sample whose ``collision`` is set
    rotate_images: int = 0          # deg counter-clockwise applied to every image and the segmentation to
                                    # undo a rolled camera (camera rolled −90° → 90); 0, 90, 180 or 270
    command_convention: str = "auto"  # "auto" | "roadoption" | "carla08" (2 follow 3 left 4 right 5 straight)
    tick_s: float = 0.1             # s per simulator tick (``fixed_delta_seconds`` in the configuration wins)
    ticks_per_sample: int = 3       # ticks between samples (``ticks_per_sample`` in the configuration wins)
    fov_deg: float = 90.0           # deg, camera FOV when the configuration has none (CARLA's default)
    camera_preset: str = ""         # the collector's camera mount (datakit.formats.cameras.PRESETS); "" → nominal
    cameras: dict[str, Any] = field(default_factory=dict)   # camera → [x, y, z, roll, pitch, yaw, fov] (CARLA
    #                                 frame, --camera): wins over the preset
    speed_noise_mps: float = SPEED_NOISE_MPS   # m/s, |speed| below this is standstill noise → 0.0 (signed otherwise)

    def __post_init__(self) -> None:
        if not (self.jump_m > 0 and math.isfinite(self.jump_m)):
            raise ConfigError(f"jump_m must be a positive number of metres, got {self.jump_m!r}")
        if self.rotate_images not in (0, 90, 180, 270):
            raise ConfigError(f"rotate_images must be 0, 90, 180 or 270 (deg counter-clockwise), "
                              f"got {self.rotate_images!r}")
        if self.command_convention not in CONVENTIONS:
            raise ConfigError(f"command_convention must be one of {', '.join(CONVENTIONS)}, "
                              f"got {self.command_convention!r}")
        if not self.tick_s > 0:
            raise ConfigError(f"tick_s must be > 0 s, got {self.tick_s!r}")
        if not (isinstance(self.ticks_per_sample, int) and self.ticks_per_sample >= 1):
            raise ConfigError(f"ticks_per_sample must be an integer >= 1, got {self.ticks_per_sample!r}")
        if not 0 < self.fov_deg <= 180:
            raise ConfigError(f"fov_deg must be in (0, 180] deg, got {self.fov_deg!r}")
        if not (isinstance(self.speed_noise_mps, (int, float)) and 0 <= self.speed_noise_mps < 1):
            raise ConfigError(f"speed_noise_mps must be in [0, 1) m/s, got {self.speed_noise_mps!r}")
        check_camera_options(self.camera_preset, self.cameras, NAME)


def parse_shard_name(name: str) -> dict[str, Any] | None:
    """Town, weather, behaviour and shard number from ``{Town}_{Weather}_{behavior}_{NNNNNN}.tar``, or None."""
    m = SHARD_NAME.match(name)
    if not m:
        return None
    return {"town": m["town"], "weather": m["weather"], "behavior": m["behavior"], "index": int(m["index"])}


@dataclass
class _Series:
    """Consecutive shards of one (navigation type, town, weather, behaviour)."""

    sid: str                          # series id, used as the episode-id prefix
    folder: Path
    name: dict[str, Any]              # town, weather, behavior (index dropped)
    navigation_type: str | None
    shards: list[Path] = field(default_factory=list)
    configuration: dict[str, Any] | None = None
    configuration_problem: str | None = None


def _sanitise(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "-", s).strip("-") or "x"


def _find_series(root: Path, limits: Limits = DEFAULT_LIMITS) -> list[_Series]:
    """The shard series under ``root``, shards in number order.

    Raises:
        NameCollisionError: two series map to one id (``nav a/`` and ``nav-a/`` both become ``nav-a``).
    """
    series: dict[str, _Series] = {}
    for path in sorted(root.rglob("*.tar")):
        parsed = parse_shard_name(path.name)
        if parsed is None or not path.is_file():
            continue
        rel = path.parent.relative_to(root)
        nav = None if rel == Path(".") else rel.as_posix()
        parts = ([_sanitise(nav)] if nav else []) + [parsed["town"], parsed["weather"], parsed["behavior"]]
        sid = "_".join(parts)
        s = series.get(sid)
        if s is None:
            s = series[sid] = _Series(sid, path.parent, {k: parsed[k] for k in ("town", "weather", "behavior")}, nav)
            cfg_path = path.parent / f"{parsed['town']}{_CONFIG_SUFFIX}"
            if cfg_path.exists():
                s.configuration, s.configuration_problem = _load_configuration(cfg_path, limits)
        elif s.folder != path.parent:
            raise NameCollisionError(f"{root}: shard folders {s.folder.relative_to(root).as_posix()!r} and "
                                     f"{rel.as_posix()!r} both map to series id {sid!r} (characters other than "
                                     f"A-Z a-z 0-9 _ - become '-'); rename one of them")
        s.shards.append(path)
    for s in series.values():
        s.shards.sort(key=lambda p: parse_shard_name(p.name)["index"])  # type: ignore[index]
    return list(series.values())


def _load_configuration(path: Path, limits: Limits = DEFAULT_LIMITS) -> tuple[dict[str, Any] | None, str | None]:
    """``{Town}_configuration.json``: the settings, or a problem (which quarantines the series' episodes)."""
    try:
        value, _ = loads_lenient(read_bytes_limited(path, limits.max_json_bytes, path.name, "max_json_bytes")
                                 .decode("utf-8-sig"), path.name, limits)
    except (JSONDecodeProblem, LimitExceeded) as e:
        return None, str(e)
    except UnicodeDecodeError as e:
        return None, f"{path.name}: not UTF-8 text ({e})"
    except OSError as e:
        return None, f"{path.name}: cannot be read ({e.strerror or e})"
    if not isinstance(value, dict):
        return None, f"{path.name}: expected a JSON object, got {type(value).__name__}"
    ticks, tick_s = value.get("ticks_per_sample", 1), value.get("fixed_delta_seconds", 1.0)
    if isinstance(ticks, bool) or not isinstance(ticks, int) or not 1 <= ticks <= MAX_FRAME:
        return None, f"{path.name}: ticks_per_sample must be an integer in [1, {MAX_FRAME}], got {ticks!r:.40}"
    if isinstance(tick_s, bool) or not isinstance(tick_s, (int, float)) or not (0 < tick_s <= 3600):
        return None, f"{path.name}: fixed_delta_seconds must be a number of seconds in (0, 3600], got {tick_s!r:.40}"
    fov = value.get("fov", 90.0)
    if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 0 < fov <= 180:
        return None, f"{path.name}: fov must be a number of degrees in (0, 180], got {fov!r:.40}"
    return value, None


@dataclass
class _Sample:
    """One shard sample with its JSON decoded (CARLA frame), before segmentation and mapping."""

    shard: Path
    key: str
    tick: int | None
    raw: dict[str, Any] | None
    members: dict[str, bytes]
    problems: list[str]
    span: tuple[int, int] | None = None   # byte span in the (decompressed) tar; None for an unreadable tail

    @property
    def source(self) -> str:
        return f"{self.shard.name}:{self.key}"


# Segmentation needs only ``location`` and ``collision``; pulling them out of the JSON text avoids
# decoding the large ``semseg`` list twice. Anything the patterns do not match exactly once is
# decoded in full instead.
_PEEK = {k: re.compile(rb'"' + k.encode() + rb'"\s*:\s*(\[[^\[\]{}]*\]|\{[^{}]*\}|true|false|null|-?[0-9][0-9.eE+-]*)')
         for k in ("location", "collision")}


def _peek(data: bytes, limits: Limits = DEFAULT_LIMITS) -> dict[str, Any] | None:
    """``{location, collision}`` of a JSON member (those present), or None when it does not decode."""
    if data[:2] != GZIP_MAGIC and len(data) <= limits.max_json_bytes:
        out: dict[str, Any] = {}
        try:
            for k, pattern in _PEEK.items():
                found = pattern.findall(data)
                if len(found) > 1 or (not found and k.encode() in data):   # ambiguous, or non-strict quoting
                    raise ValueError(k)
                if found:
                    out[k] = decode_jsonpickle(json.loads(found[0]))
            return out
        except (ValueError, RecursionError, JSONDecodeProblem):
            pass
    try:
        value, _ = load_json_bytes(data, "", limits)
    except JSONDecodeProblem:
        return None
    return value if isinstance(value, dict) else None


def _load_sample(shard: Path, key: str, members: dict[str, bytes], notes: list[str],
                 limits: Limits = DEFAULT_LIMITS) -> _Sample:
    m = _SAMPLE_KEY.match(key)
    problems = list(notes)
    if not m:
        problems.append(f"{shard.name}:{printable(key)}: sample key does not match sampleNNNNNN "
                        f"(ASCII digits, at most {MAX_FRAME})")
    raw = None
    if _JSON not in members:
        problems.append(f"{shard.name}:{printable(key)}: sample has no json member")
    else:
        try:
            value, _ = load_json_bytes(members[_JSON], f"{shard.name}:{printable(key)}.json", limits)
            if isinstance(value, dict):
                raw = value
            else:
                problems.append(f"{shard.name}:{printable(key)}.json: expected a JSON object, "
                                f"got {type(value).__name__}")
        except JSONDecodeProblem as e:
            problems.append(str(e))
    return _Sample(shard, key, int(m["tick"]) if m else None, raw, members, problems)


def _xyz(raw: dict[str, Any] | None) -> np.ndarray | None:
    if raw is None or "location" not in raw:
        return None
    try:
        v = np.asarray(raw["location"], dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return v[:3] if v.size >= 3 and np.all(np.isfinite(v[:3])) else None


def _boundary(prev: _Sample | None, cur: _Sample, prev_index: int | None, cur_index: int,
              step: int, cfg: CollectorConfig) -> list[dict[str, Any]]:
    """Why ``cur`` starts a new episode (empty list: it continues ``prev``'s)."""
    if prev is None:
        return [{"rule": "series_start"}]
    found: list[dict[str, Any]] = []
    if prev.shard != cur.shard and prev_index is not None and cur_index != prev_index + 1:
        found.append({"rule": "shard_gap", "from": prev.shard.name, "to": cur.shard.name})
    if prev.tick is not None and cur.tick is not None and cur.tick - prev.tick != step:
        found.append({"rule": "key_gap", "from": prev.key, "to": cur.key, "expected_step": step})
    if cfg.split_on_collision and prev.raw is not None and truthy(prev.raw.get("collision", False)):
        found.append({"rule": "collision_reset", "after": prev.source})
    a, b = _xyz(prev.raw), _xyz(cur.raw)
    if a is not None and b is not None:
        jump = float(np.linalg.norm(b[:2] - a[:2]))
        if jump > cfg.jump_m:
            found.append({"rule": "location_jump", "distance_m": round(jump, 3), "threshold_m": cfg.jump_m})
    return found


def segment(samples: Iterator[tuple[_Sample, int]], step: int,
            cfg: CollectorConfig) -> Iterator[tuple[list[dict[str, Any]], list[_Sample]]]:
    """Cut one series' sample stream into episodes.

    Args:
        samples: ``(sample, shard_number)`` in shard then tar order.
        step: expected tick difference between consecutive samples.
        cfg: the reader config (``jump_m``, ``split_on_collision``).

    Yields:
        ``(start_boundary, samples)`` per episode; ``start_boundary`` lists every rule that fired.
    """
    prev: _Sample | None = None
    prev_index: int | None = None
    current: list[_Sample] = []
    start: list[dict[str, Any]] = []
    for s, index in samples:
        found = _boundary(prev, s, prev_index, index, step, cfg)
        if found:
            if current:
                yield start, current
            current, start = [], found
        for b in found:
            b.setdefault("at", s.source)
        current.append(s)
        prev, prev_index = s, index
    if current:
        yield start, current


@dataclass
class _Plan:
    """Where one episode's samples are: byte spans of shards (or the error of an unreadable tail)."""

    episode: str
    series: _Series
    start: list[dict[str, Any]]                     # the boundary rules that started it
    items: list[tuple[Path, Any]]                   # (shard, (start, end)) spans or (shard, error message)
    samples: int                                    # number of samples (frames)
    end: dict[str, Any] = field(default_factory=lambda: {"rule": "series_end"})


def _config_files(s: _Series) -> list[Path]:
    path = s.folder / f"{s.name['town']}{_CONFIG_SUFFIX}"
    return [path] if path.exists() else []


_SHARED_PLANS: dict[tuple[Any, ...], dict[str, _Plan]] = {}


class CollectorReader:
    """:class:`~datakit.formats.base.Reader` for collector WebDataset shards."""

    name = NAME

    def __init__(self, config: CollectorConfig | None = None, limits: Limits | None = None) -> None:
        self.config = config or CollectorConfig()
        self.limits = limits or DEFAULT_LIMITS
        self._plan_cache: dict[Path, dict[str, _Plan]] = {}
        self._gz: GzipCursor | None = None     # the open gzip shard being read, positioned after its last span

    def __getstate__(self) -> dict[str, Any]:   # workers open their own files
        return {**self.__dict__, "_gz": None}

    def detect(self, root: Path) -> Detection:
        """Matches when ``root`` holds at least one ``{Town}_{Weather}_{behavior}_{NNNNNN}.tar``."""
        root = Path(root)
        if not root.is_dir():
            return Detection(NAME, False, f"{root} is not a directory")
        series = _find_series(root, self.limits)
        if not series:
            return Detection(NAME, False,
                             "no {Town}_{Weather}_{behavior}_{NNNNNN}.tar shard found (searched recursively)")
        shards = [p for s in series for p in s.shards]
        gz = sum(1 for p in shards if is_gzip(p))
        # a .tar not named like a shard carries no town/weather/behaviour and is not read: say so
        others = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.tar")
                        if parse_shard_name(p.name) is None)
        ignored = (f"; {len(others)} other .tar file(s) not named like a shard are NOT read, e.g. {others[0]}"
                   if others else "")
        return Detection(NAME, True, f"{len(shards)} collector shard(s) named {{Town}}_{{Weather}}_{{behavior}}_"
                                     f"{{NNNNNN}}.tar in {len(series)} series ({gz} gzip-compressed), "
                                     f"e.g. {shards[0].relative_to(root)}{ignored}")

    def _step(self, s: _Series) -> tuple[int, float]:
        cfg = s.configuration or {}
        ticks = cfg.get("ticks_per_sample", self.config.ticks_per_sample)
        tick_s = cfg.get("fixed_delta_seconds", self.config.tick_s)
        return int(ticks), float(tick_s)

    def _plan_series(self, s: _Series) -> list[_Plan]:
        """Segment one series (one pass over its shards, JSON peeked, not decoded)."""
        step, _ = self._step(s)

        def stream() -> Iterator[tuple[_Sample, int]]:
            for shard in s.shards:
                index = parse_shard_name(shard.name)["index"]  # type: ignore[index]
                with open_maybe_gzip(shard) as f:
                    for key, members, span, error, _ in iter_shard_samples(f, shard.name, self.limits):
                        if error is not None:
                            yield _Sample(shard, "unreadable", None, None, {}, [error]), index
                            continue
                        m = _SAMPLE_KEY.match(key)
                        raw = _peek(members[_JSON], self.limits) if _JSON in members else None
                        yield _Sample(shard, key, int(m["tick"]) if m else None, raw, {}, [], span), index

        plans = []
        for n, (start, samples) in enumerate(segment(stream(), step, self.config)):
            items: list[tuple[Path, Any]] = []
            for smp in samples:
                last = items[-1] if items else None
                if smp.span is None:
                    items.append((smp.shard, smp.problems[0]))
                elif last is not None and last[0] == smp.shard and isinstance(last[1], tuple) \
                        and last[1][1] == smp.span[0]:
                    items[-1] = (smp.shard, (last[1][0], smp.span[1]))
                else:
                    items.append((smp.shard, smp.span))
            plans.append(_Plan(f"{s.sid}_e{n:04d}", s, start, items, len(samples)))
        for a, b in zip(plans, plans[1:]):
            a.end = {"rule": "next_episode", "next": b.episode}
        return plans

    def _plans(self, root: Path) -> dict[str, _Plan]:
        """The segmentation of ``root``, computed once per process for the same shards and config.

        The process-wide cache is keyed by every shard's path, size and mtime and by the config, so
        ingest's per-episode readers (and forked workers, which inherit it) never segment twice.
        """
        root = Path(root)
        if root not in self._plan_cache:
            series = _find_series(root, self.limits)
            if not series:
                raise InputNotFoundError(f"{root}: no collector shard {{Town}}_{{Weather}}_{{behavior}}_{{NNNNNN}}.tar")
            key = (repr(self.config), repr(self.limits),
                   tuple((str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns)
                         for s in series for p in [*s.shards, *_config_files(s)]))
            if key not in _SHARED_PLANS:
                _SHARED_PLANS.clear()     # one root at a time: bounded memory
                _SHARED_PLANS[key] = {p.episode: p for s in series for p in self._plan_series(s)}
            self._plan_cache[root] = _SHARED_PLANS[key]
        return self._plan_cache[root]

    def _open_span(self, shard: Path, start: int, end: int) -> BinaryIO:
        """The bytes ``[start, end)`` of a shard's (decompressed) tar stream as a file to stream from.

        A plain shard is seeked; a gzip shard cannot seek, so one decompressing cursor is kept open
        and moved forward (episodes are read in order), reopened only to go back. Nothing is
        decompressed whole: memory stays bounded by what the tar reader keeps.
        """
        if not is_gzip(shard):
            f = open(shard, "rb")
            f.seek(start)
            return Window(f, end - start, close=True)
        if self._gz is None or self._gz.path != shard or self._gz.pos > start:
            if self._gz is not None:
                self._gz.close()
            self._gz = GzipCursor(shard)
        self._gz.skip_to(start)
        return Window(self._gz, end - start, close=False)

    def _samples(self, plan: _Plan) -> list[_Sample]:
        out = []
        for shard, item in plan.items:
            if isinstance(item, str):
                out.append(_Sample(shard, "unreadable-tail", None, None, {}, [item]))
                continue
            try:
                window = self._open_span(shard, *item)
            except (*STREAM_ERRORS, ValueError) as e:
                out.append(_Sample(shard, "unreadable-span", None, None, {},
                                   [f"{shard.name}: cannot be re-read ({e})"]))
                continue
            with window:
                for key, members, _, error, notes in iter_shard_samples(window, shard.name, self.limits):
                    if error is not None:   # the bytes changed since segmentation
                        out.append(_Sample(shard, "unreadable-span", None, None, {}, [error]))
                    else:
                        out.append(_load_sample(shard, key, members, notes, self.limits))
        if len(out) != plan.samples:
            out.append(_Sample(plan.series.shards[0], "changed", None, None, {},
                               [f"{plan.series.sid}: shards changed since they were listed "
                                f"({plan.samples} samples expected, {len(out)} read)"]))
        return out

    def _episode(self, plan: _Plan, samples: list[_Sample], step: int, tick_s: float, convention: str,
                 conv_reason: str) -> RawEpisode:
        s, ep_id = plan.series, plan.episode
        shape: dict[str, tuple[int, int] | None] = {}
        frames: list[RawFrame] = []
        heading: list[float] = []
        unmapped: set[str] = set()
        for i, smp in enumerate(samples):
            frame = RawFrame(ep_id, i, smp.source, None, problems=list(smp.problems))
            try:
                self._frame(frame, smp, shape, heading, unmapped, tick_s, convention)
            except Exception as e:  # noqa: BLE001 - the one place a frame's failure becomes its problem
                frame.measurement = None
                frame.problems.append(f"{smp.source}: could not be read ({type(e).__name__}: {e}); if the sample "
                                      f"is valid, this is a datakit bug: please report it")
            frames.append(frame)
        meta = self._meta(s, ep_id, len(frames), step, tick_s, convention, conv_reason, shape, frames, unmapped)
        problems = [f"{s.sid}: {p}" for p in meta.pop("camera_problems", [])]
        return RawEpisode(ep_id, meta, s.sid, frames,
                          missing=missing_of(frames), boundaries=[{"side": "start", "found": plan.start},
                                                                                 {"side": "end", **plan.end}],
                          problems=problems + ([s.configuration_problem] if s.configuration_problem else []))

    def _frame(self, frame: RawFrame, smp: _Sample, shape: dict[str, tuple[int, int] | None],
               heading: list[float], unmapped: set[str], tick_s: float, convention: str) -> None:
        """Map one sample into ``frame``: its images (judged by their headers first) and measurement."""
        where, k = smp.source, self.config.rotate_images // 90
        for suffix, data in smp.members.items():
            member = _IMAGE_MEMBERS.get(suffix)
            if member is None:
                if suffix != _JSON:
                    unmapped.add(printable(suffix))
                continue
            header = declared_size(data)
            if member not in shape:
                shape[member] = None if header is None else (header.height, header.width)
            ext = "png" if suffix.endswith("png") else "jpg"
            if not k:
                frame.images[member] = ImageRef(ext, data=data, source=f"{where}.{suffix}")
                continue
            bomb = pixels_problem(header, len(data), self.limits.max_image_pixels)
            if bomb is not None:
                frame.problems.append(f"{where}.{suffix}: {bomb}, cannot rotate it")
                continue
            try:
                frame.images[member] = ImageRef("png", data=rotate_image(data, k, cv2.IMREAD_UNCHANGED),
                                                source=f"{where}.{suffix}")
            except ValueError:
                frame.problems.append(f"{where}.{suffix}: image does not decode, cannot rotate it")
        if smp.raw is not None and smp.tick is not None:
            frame.measurement, probs = collector_to_native(smp.raw, frame.frame, smp.tick, tick_s, convention, where,
                                                           heading, self.config.speed_noise_mps)
            frame.problems += probs
            unmapped.update(printable(key) for key in set(smp.raw) - COLLECTOR_KEYS)
            if "semseg" in smp.raw:
                png, prob = seg_list_png(smp.raw["semseg"], shape.get(_FRONT), k, where, self.limits.max_image_pixels)
                if prob:
                    frame.problems.append(prob)
                else:
                    frame.images[SEG_MEMBER] = ImageRef("png", data=png, source=f"{where}.json:semseg")

    def _meta(self, s: _Series, ep_id: str, n: int, step: int, tick_s: float, convention: str, reason: str,
              shape: dict[str, tuple[int, int] | None], frames: list[RawFrame], unmapped: set[str]) -> dict[str, Any]:
        cfg = s.configuration or {}
        rot = self.config.rotate_images in (90, 270)
        sizes = {}
        for cam in CAMERAS:
            hw = shape.get(cam)
            if hw is None or not any(cam in f.images for f in frames):
                continue
            h, w = (hw[1], hw[0]) if rot else hw
            if 0 < w <= 65535 and 0 < h <= 65535:
                sizes[cam] = (w, h)
        # the images were rotated counter-clockwise by rotate_images: that much of a rolled mount is undone
        cameras, problems = resolve_cameras(sizes, self.config.camera_preset, self.config.cameras,
                                            float(cfg.get("fov", self.config.fov_deg)), self.config.rotate_images)
        meta: dict[str, Any] = {
            "schema_version": RAW_SCHEMA_VERSION, "episode_id": ep_id, **s.name, "dt": round(step * tick_s, 9),
            "cameras": cameras, "collector": {"name": "paper-collector-webdataset", "version": "unknown"},
            "frames": n, "source_format": NAME, "shards": sorted({f.source.split(":")[0] for f in frames}),
            "command_convention": {"name": convention, "reason": reason},
            "rotate_images": self.config.rotate_images,
        }
        if problems:
            meta["camera_problems"] = problems
        if s.navigation_type:
            meta["navigation_type"] = s.navigation_type
        if s.configuration is not None:
            meta["configuration"] = s.configuration
        if unmapped:
            meta["unmapped_keys"] = sorted(unmapped)
        geo = cfg.get("geo_reference") or estimate_geo_reference(frames)
        if geo is not None:
            meta["geo_reference"] = geo
        return meta

    def list_episodes(self, root: Path) -> list[str]:
        """Episode ids after segmentation (one pass over every shard; cached per root).

        Raises:
            InputNotFoundError: ``root`` holds no collector shard.
        """
        return list(self._plans(root))

    def read_episode(self, root: Path, episode: str) -> RawEpisode:
        """Read one episode: only the byte spans of its samples are re-read and decoded.

        Raises:
            InputNotFoundError: no such episode (ids come from :meth:`list_episodes`).
        """
        plan = self._plans(root).get(episode)
        if plan is None:
            raise InputNotFoundError(f"{root}: no collector episode {episode!r} (see `datakit inspect {root}`)")
        s = plan.series
        step, tick_s = self._step(s)
        samples = self._samples(plan)
        convention = self.config.command_convention
        conv_reason = "set by the reader option command_convention"
        if convention == "auto":
            convention, conv_reason = decide_convention([command_value(x.raw) for x in samples if x.raw is not None])
        return self._episode(plan, samples, step, tick_s, convention, conv_reason)

    def iter_episodes(self, root: Path) -> Iterator[RawEpisode]:
        """All episodes, series by series, one in memory at a time."""
        for episode in self.list_episodes(root):
            yield self.read_episode(root, episode)
