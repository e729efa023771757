"""Frame and episode validation shared by every raw format: schema, images, timestamps, duplicates.

Ingest calls :func:`validate_episode` (or streams :func:`iter_validate`) on each
:class:`~datakit.formats.base.RawEpisode` a reader yields. Every problem of a frame is collected
(not only the first); each is one string ``"<file>: <what was expected>, got <what was found>"``,
e.g. ``ep_0001/measurements/000123.json: speed must be finite, got NaN``.

Checks (``docs/raw-log-format.md`` § Validation defines them precisely):

- measurement record against ``schemas/measurement.schema.json`` by a checker compiled from the
  schema file itself (fast closures, no jsonschema per frame), plus finiteness of every number,
  ``frame`` equal to the file stem, and ``speed <= max_speed_mps``;
- every image decoded exactly once with ``cv2.imdecode(IMREAD_UNCHANGED)``: 0-byte, content not
  matching the extension, truncated (JPEG without the FFD9 end-of-image marker, PNG without its
  IEND chunk; OpenCV decodes a truncated JPEG partially without error), undecodable, wrong
  size versus ``episode.json`` cameras, wrong channel count or dtype, segmentation ids > 22;
- missing files: a frame lacking a member that other frames of its episode have;
- timestamps strictly increasing and duplicate frames (same timestamp and location as the
  previous frame).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import cv2
import numpy as np

from datakit.errors import ConfigError
from datakit.formats.base import ImageRef, RawEpisode, RawFrame
from datakit.schema import (
    CAMERAS,
    EPISODE_FILE,
    NUM_SEG_CLASSES,
    SEG_MEMBER,
    F,
    load_json_schema,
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

MEMBERS: tuple[str, ...] = (*CAMERAS, SEG_MEMBER)


@dataclass
class ValidationConfig:
    """Options of frame validation; the hard ranges live in the JSON Schemas."""

    # Members every episode must have; an episode lacking one entirely is quarantined whole.
    # Members an episode has are required in every one of its frames regardless.
    required_members: tuple[str, ...] = (CAMERAS[0],)
    check_images: bool = True            # decode every image (False: presence checks only)
    check_image_size: bool = True        # compare H×W with episode.json cameras (px)
    max_speed_mps: float = 100.0         # m/s, plausibility bound on top of the schema's speed >= 0
    min_timestamp_step_s: float = 0.0    # s, a frame's timestamp must exceed the previous one by more
    duplicate_location_tol_m: float = 1e-6  # m, locations closer than this count as the same
    keep_bytes: bool = False             # return the encoded bytes read (FrameValidation.data)
    keep_segmentation: bool = False      # return the decoded segmentation (FrameValidation.segmentation)

    def __post_init__(self) -> None:
        self.required_members = tuple(self.required_members)
        for m in self.required_members:
            if m not in MEMBERS:
                raise ConfigError(f"required_members: unknown member {m!r}, expected some of {', '.join(MEMBERS)}")
        for name in ("max_speed_mps", "min_timestamp_step_s", "duplicate_location_tol_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass
class FrameValidation:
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
    def ok(self) -> bool:
        """True when the frame has no problem."""
        return not self.problems

    @property
    def reason(self) -> str:
        """Every problem joined by ``"; "`` (empty when ok)."""
        return "; ".join(self.problems)

    @property
    def file(self) -> str:
        """The offending file: the file of the first problem (the measurement file when ok)."""
        return self.files[0] if self.files else self.source

    def add(self, file: str, what: str) -> None:
        """Record one problem about ``file``."""
        self.files.append(file)
        self.problems.append(f"{file}: {what}")


@dataclass
class EpisodeValidation:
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
    def ok(self) -> bool:
        """True when the episode itself is usable (individual frames may still be bad)."""
        return not self.problems

    @property
    def reason(self) -> str:
        """Every episode-level problem joined by ``"; "``."""
        return "; ".join(self.problems)

    @property
    def frames_ok(self) -> int:
        """Number of frames without any problem."""
        return sum(1 for f in self.frames if f.ok)


# ---- a fast checker compiled from the JSON Schema files ----------------------------------------

# problems of a checked value are (field path, what) pairs; the caller prefixes the file
Check = Callable[[Any, str, list], None]
_ANNOTATIONS = {"$schema", "$id", "title", "description", "$comment", "default", "examples", "$defs"}
_JSON_TYPE = {dict: "object", list: "array", str: "string", bool: "boolean", int: "integer",
              float: "number", type(None): "null"}


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, (dict, list)):
        return _JSON_TYPE[type(value)]
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _got(value: Any) -> str:
    if type(value) is float and not math.isfinite(value):
        return _fmt(value)  # "got NaN" says it all
    kind = _JSON_TYPE.get(type(value), type(value).__name__)
    return kind if isinstance(value, (dict, list)) else f"{kind} {_fmt(value)}"


def _is_type(value: Any, name: str) -> bool:
    t = type(value)
    if name == "number":
        return t is float or t is int
    if name == "integer":
        return t is int or (t is float and value.is_integer())
    return _JSON_TYPE.get(t) == name or (name == "null" and value is None)


def _field(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _all_finite(v: Any) -> bool:
    """True when no number anywhere inside ``v`` is NaN or infinite (fields the schema leaves open)."""
    t = type(v)
    if t is float:
        return math.isfinite(v)
    if t is list:
        return all(_all_finite(x) for x in v)
    if t is dict:
        return all(_all_finite(x) for x in v.values())
    return True


def _explain_finite(v: Any, path: str, out: list) -> None:
    t = type(v)
    if t is float and not math.isfinite(v):
        out.append((path, f"must be finite, got {_fmt(v)}"))
    elif t is list:
        for i, x in enumerate(v):
            _explain_finite(x, f"{path}[{i}]", out)
    elif t is dict:
        for k, x in v.items():
            _explain_finite(x, _field(path, k), out)


def _compile(node: dict[str, Any], root: dict[str, Any]) -> Check:
    """Turn one schema node into a closure; unknown keywords are an error, so schema and checker agree."""
    node = dict(node)
    if "$ref" in node:
        ref = node.pop("$ref")
        assert ref.startswith("#/$defs/"), f"unsupported $ref {ref}"
        node = {**root["$defs"][ref.removeprefix("#/$defs/")], **node}
    unknown = set(node) - _ANNOTATIONS - {
        "type", "properties", "required", "additionalProperties", "minProperties", "items",
        "prefixItems", "minItems", "maxItems", "minimum", "maximum", "exclusiveMinimum", "enum",
        "const", "pattern", "anyOf"}
    assert not unknown, f"schema keywords not supported by the checker: {sorted(unknown)}"
    checks: list[Check] = []                  # value checks (enum, const, pattern)
    by_kind: dict[type, Check] = {}           # container checks, run when the value is a dict / list

    types = node.get("type")
    types = [types] if isinstance(types, str) else types
    if types:
        allowed = " or ".join("a number" if t == "number" else f"an {t}" if t[0] in "aeio" else f"a {t}"
                              for t in types)

        def check_type(v: Any, path: str, out: list, types: list = types, allowed: str = allowed) -> bool:
            for t in types:
                if _is_type(v, t):
                    return True
            out.append((path, f"must be {allowed}, got {_got(v)}"))
            return False
    else:
        check_type = None  # type: ignore[assignment]

    lo, hi, xlo = node.get("minimum"), node.get("maximum"), node.get("exclusiveMinimum")
    if lo is not None and hi is not None:
        bound, ok_range = f"in [{lo}, {hi}]", (lambda v: lo <= v <= hi)
    elif lo is not None:
        bound, ok_range = f">= {lo}", (lambda v: v >= lo)
    elif xlo is not None:
        bound, ok_range = (f"> {xlo}" + (f" and <= {hi}" if hi is not None else ""),
                           (lambda v: v > xlo and (hi is None or v <= hi)))
    elif hi is not None:
        bound, ok_range = f"<= {hi}", (lambda v: v <= hi)
    else:
        bound, ok_range = "", None

    def check_number(v: Any, path: str, out: list) -> None:
        # every number must be finite (JSON has no NaN, Python's json parser accepts it)
        if type(v) is float and not math.isfinite(v):
            out.append((path, f"must be finite, got {_fmt(v)}"))
        elif ok_range is not None and not ok_range(v):
            out.append((path, f"must be {bound}, got {_fmt(v)}"))

    if "enum" in node:
        options = node["enum"]
        listed = ", ".join(_fmt(o) for o in options)

        def check_enum(v: Any, path: str, out: list) -> None:
            if type(v) is float and not math.isfinite(v):
                return  # check_number said so
            if not any(v == o and type(v) is not bool for o in options):
                out.append((path, f"must be one of {listed}, got {_fmt(v)}"))
        checks.append(check_enum)
    if "const" in node:
        const = node["const"]

        def check_const(v: Any, path: str, out: list) -> None:
            if v != const or type(v) is not type(const):
                out.append((path, f"must be {_fmt(const)}, got {_got(v)}"))
        checks.append(check_const)
    if "pattern" in node:
        regex = re.compile(node["pattern"])

        def check_pattern(v: Any, path: str, out: list) -> None:
            if not regex.search(v):
                out.append((path, f"must match {regex.pattern}, got {_fmt(v)}"))
        checks.append(check_pattern)

    props = {k: _compile(v, root) for k, v in node.get("properties", {}).items()}
    required = tuple(node.get("required", ()))
    extra = node.get("additionalProperties", True)
    extra_check = _compile(extra, root) if isinstance(extra, dict) else None
    min_props = node.get("minProperties")
    any_required = [tuple(alt["required"]) for alt in node.get("anyOf", ())]
    assert all(set(alt) == {"required"} for alt in node.get("anyOf", ())), "anyOf supports only required"
    if props or required or extra is not True or min_props or any_required:
        def check_object(v: dict, path: str, out: list) -> None:
            for key in required:
                if key not in v:
                    out.append((_field(path, key), "is required but missing"))
            if any_required and not any(all(k in v for k in alt) for alt in any_required):
                out.append((path, f"needs {' or '.join('+'.join(alt) for alt in any_required)}, found none of them"))
            if min_props and len(v) < min_props:
                entries = "entry" if min_props == 1 else "entries"
                out.append((path, f"must have at least {min_props} {entries}, got {len(v)}"))
            for key, value in v.items():
                sub = props.get(key)
                if sub is not None:
                    sub(value, _field(path, key), out)
                elif extra is False:
                    out.append((_field(path, key), "is not a known field"))
                elif extra_check is not None:
                    extra_check(value, _field(path, key), out)
                else:
                    _explain_finite(value, _field(path, key), out)
        by_kind[dict] = check_object

    prefix = [_compile(p, root) for p in node.get("prefixItems", ())]
    items = _compile(node["items"], root) if "items" in node else None
    n_min, n_max = node.get("minItems"), node.get("maxItems")
    if prefix or items or n_min is not None or n_max is not None:
        count = (f"exactly {n_min}" if n_min == n_max else
                 f"at least {n_min}" if n_max is None else f"{n_min} to {n_max}")

        def check_array(v: list, path: str, out: list) -> None:
            n = len(v)
            if (n_min is not None and n < n_min) or (n_max is not None and n > n_max):
                out.append((path, f"must have {count} items, got {n}"))
            for i, value in enumerate(v):
                sub = prefix[i] if i < len(prefix) else items
                if sub is not None:
                    sub(value, f"{path}[{i}]", out)
                else:
                    _explain_finite(value, f"{path}[{i}]", out)
        by_kind[list] = check_array

    def check(v: Any, path: str, out: list) -> None:
        if check_type is not None and not check_type(v, path, out):
            return
        t = type(v)
        if t is float or t is int:
            check_number(v, path, out)
        for c in checks:
            c(v, path, out)
        container = by_kind.get(t)
        if container is not None:
            container(v, path, out)
    return check


def _compile_valid(node: dict[str, Any], root: dict[str, Any]) -> Callable[[Any], bool]:
    """The same schema node as a bare predicate: the fast path taken for every frame.

    Only a record it rejects goes through the explaining checker of :func:`_compile`; the
    property tests hold the two to the same verdict.
    """
    if "$ref" in node:
        node = {**root["$defs"][node["$ref"].removeprefix("#/$defs/")],
                **{k: v for k, v in node.items() if k != "$ref"}}
    preds: list[Callable[[Any], bool]] = []
    types = node.get("type")
    types = [types] if isinstance(types, str) else (types or [])
    nullable = "null" in types
    types = [t for t in types if t != "null"]
    lo, hi, xlo = node.get("minimum"), node.get("maximum"), node.get("exclusiveMinimum")
    lo = -math.inf if lo is None else lo
    hi = math.inf if hi is None else hi
    xlo = -math.inf if xlo is None else xlo
    isfinite = math.isfinite

    def number(v: Any) -> bool:
        t = type(v)
        if t is float:
            return isfinite(v) and lo <= v <= hi and v > xlo
        return t is int and lo <= v <= hi and v > xlo

    if types == ["number"]:
        preds.append(number)
    elif types == ["integer"]:
        preds.append(lambda v: number(v) and (type(v) is int or v.is_integer()))
    elif types:
        pytypes = {"string": (str,), "boolean": (bool,), "object": (dict,), "array": (list,)}
        allowed = tuple(t for name in types for t in pytypes[name])
        assert len(allowed) == len(types), f"type combination not supported by the fast path: {types}"
        preds.append(lambda v: type(v) in allowed)
    if "enum" in node:
        options = tuple(node["enum"])
        preds.append(lambda v: type(v) is not bool and v in options)  # NaN is in no tuple
    if "const" in node:
        const = node["const"]
        preds.append(lambda v: v == const and type(v) is type(const))
    if "pattern" in node:
        search = re.compile(node["pattern"]).search
        preds.append(lambda v: search(v) is not None)
    if "properties" in node or "required" in node or "additionalProperties" in node \
            or "minProperties" in node or "anyOf" in node:
        props = tuple((k, _compile_valid(v, root)) for k, v in node.get("properties", {}).items())
        known = {k for k, _ in props}
        required = tuple(node.get("required", ()))
        extra = node.get("additionalProperties", True)
        extra_pred = _compile_valid(extra, root) if isinstance(extra, dict) else None
        min_props = node.get("minProperties", 0)
        alts = tuple(tuple(alt["required"]) for alt in node.get("anyOf", ()))
        missing = object()

        def obj(v: Any) -> bool:
            if type(v) is not dict or len(v) < min_props:
                return False
            for k in required:
                if k not in v:
                    return False
            if alts and not any(all(k in v for k in alt) for alt in alts):
                return False
            for k, pred in props:
                x = v.get(k, missing)
                if x is not missing and not pred(x):
                    return False
            for k, x in v.items():
                if k not in known:
                    if extra is True:
                        if not _all_finite(x):
                            return False
                    elif extra is False or not extra_pred(x):  # type: ignore[misc]
                        return False
            return True
        preds.append(obj)
    if "prefixItems" in node or "items" in node or "minItems" in node or "maxItems" in node:
        prefix = tuple(_compile_valid(p, root) for p in node.get("prefixItems", ()))
        items = _compile_valid(node["items"], root) if "items" in node else None
        n_min, n_max = node.get("minItems", 0), node.get("maxItems", math.inf)

        def arr(v: Any) -> bool:
            if type(v) is not list or not n_min <= len(v) <= n_max:
                return False
            for pred, x in zip(prefix, v):
                if not pred(x):
                    return False
            rest = items or _all_finite
            for x in v[len(prefix):]:
                if not rest(x):
                    return False
            return True
        preds.append(arr)

    if len(preds) > 1 and types in (["object"], ["array"]):
        preds = preds[1:]  # the object/array predicate checks the container type itself
    if not preds:
        # no constraint but still: every number anywhere must be finite
        return lambda v: not (type(v) is float and not isfinite(v))
    if len(preds) == 1:
        (only,) = preds
    elif len(preds) == 2:
        first, second = preds
        only = lambda v: first(v) and second(v)  # noqa: E731
    else:
        chain = tuple(preds)
        only = lambda v: all(p(v) for p in chain)  # noqa: E731
    return (lambda v: v is None or only(v)) if nullable else only


_CHECKERS: dict[str, tuple[Callable[[Any], bool], Check]] = {}


def _checker(name: str) -> tuple[Callable[[Any], bool], Check]:
    if name not in _CHECKERS:
        schema = load_json_schema(name)
        _CHECKERS[name] = (_compile_valid(schema, schema), _compile(schema, schema))
    return _CHECKERS[name]


def _run(name: str, record: Any) -> list[str]:
    if type(record) is not dict:
        return [f"record must be an object, got {_got(record)}"]
    valid, explain = _checker(name)
    if valid(record):
        return []
    out: list[tuple[str, str]] = []
    explain(record, "", out)
    return [f"{path} {what}" if path else what for path, what in out]


def check_measurement(record: Any) -> list[str]:
    """Check a measurement record against ``schemas/measurement.schema.json``.

    Args:
        record: the parsed measurement (any JSON value).

    Returns:
        Every problem, each naming its field, e.g. ``"control.steer must be in [-1, 1], got 1.5"``
        (no file prefix); empty when the record is valid. Numbers must also be finite.
    """
    return _run("measurement", record)


def check_episode_meta(meta: Any) -> list[str]:
    """Check episode metadata against ``schemas/episode.schema.json`` (same message style)."""
    return _run("episode", meta)


# ---- images -------------------------------------------------------------------------------------

_MAGIC = {"jpg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
_KIND = {"jpg": "JPEG", "png": "PNG"}
_PNG_IEND = b"IEND\xaeB`\x82"          # IEND chunk type + its fixed CRC: the last 8 bytes of a PNG
_JPEG_EOI = b"\xff\xd9"


def _ext(ref: ImageRef) -> str:
    ext = ref.ext.lower().lstrip(".")
    return "jpg" if ext == "jpeg" else ext


def check_image(data: bytes, ext: str, member: str,
                size: tuple[int, int] | None) -> tuple[list[str], np.ndarray | None]:
    """Decode one encoded image once and check it.

    Args:
        data: the encoded bytes as logged.
        ext: ``"jpg"`` or ``"png"`` (what the file name claims).
        member: ``rgb_*`` (must be 3-channel uint8) or ``seg_*`` (single-channel uint8 PNG, ids
            0..22).
        size: expected ``(width, height)`` in px, or None to skip the size check.

    Returns:
        ``(problems, array)``: problems without file prefix, and the decoded array (None when it
        could not be decoded or the bytes are not what the extension says).
    """
    if not data:
        return ["file is empty (0 bytes)"], None
    magic = _MAGIC.get(ext)
    if magic is None:
        return [f"unsupported image type .{ext}, expected .jpg or .png"], None
    if not data.startswith(magic):
        return [f"is not a {_KIND[ext]} file (starts with {data[:8].hex()})"], None
    is_seg = member.startswith("seg_")
    if is_seg and ext != "png":
        return ["segmentation must be a PNG (lossless), got a JPEG"], None
    if ext == "jpg":
        # OpenCV decodes a truncated JPEG partially without error: require the end-of-image marker
        # (it cannot occur inside entropy-coded data thanks to 0xFF byte stuffing)
        if not (data.endswith(_JPEG_EOI) or data.rstrip(b"\x00").endswith(_JPEG_EOI)):
            return [f"truncated JPEG: no end-of-image marker FFD9 ({len(data)} bytes)"], None
    elif not data.endswith(_PNG_IEND):
        return [f"truncated PNG: no IEND chunk at the end ({len(data)} bytes)"], None
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:
        return [f"cannot be decoded by OpenCV ({str(e).strip().splitlines()[-1]})"], None
    if arr is None:
        return [f"cannot be decoded by OpenCV ({len(data)} bytes)"], None
    problems = []
    channels = 1 if arr.ndim == 2 else arr.shape[2]
    if is_seg:
        if channels != 1:
            problems.append(f"segmentation must be single-channel, got {channels} channels")
    elif channels != 3:
        problems.append(f"must have 3 channels (BGR), got {channels}")
    if arr.dtype != np.uint8:
        problems.append(f"must be 8-bit (uint8), got {arr.dtype}")
    if size is not None and (arr.shape[1], arr.shape[0]) != size:
        problems.append(f"size must be {size[0]}x{size[1]} (episode.json cameras), got {arr.shape[1]}x{arr.shape[0]}")
    if is_seg and channels == 1 and arr.dtype == np.uint8:
        top = int(arr.max())
        if top >= NUM_SEG_CLASSES:
            bad = np.unique(arr[arr >= NUM_SEG_CLASSES])
            problems.append(f"segmentation ids must be in 0..{NUM_SEG_CLASSES - 1} (CARLA tags), "
                            f"got {', '.join(str(int(b)) for b in bad[:5])}{' ...' if len(bad) > 5 else ''}")
    return problems, arr


# ---- episodes ------------------------------------------------------------------------------------


def _camera_of(member: str) -> str:
    return "rgb_" + member.removeprefix("seg_") if member.startswith("seg_") else member


def _sizes(meta: dict[str, Any]) -> dict[str, tuple[int, int]]:
    """Expected (width, height) px per member from episode.json cameras (seg_X shares rgb_X's)."""
    cams = meta.get("cameras") if isinstance(meta, dict) else None
    sizes: dict[str, tuple[int, int]] = {}
    if not isinstance(cams, dict):
        return sizes
    for member in MEMBERS:
        cam = cams.get(member) or cams.get(_camera_of(member))
        if isinstance(cam, dict) and _is_type(cam.get("width"), "integer") and _is_type(cam.get("height"), "integer"):
            sizes[member] = (int(cam["width"]), int(cam["height"]))
    return sizes


def _members(ep: RawEpisode) -> list[str]:
    present = {m for f in ep.frames for m in f.images}
    return [m for m in MEMBERS if m in present] + sorted(present - set(MEMBERS))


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
            if cam in MEMBERS and cam not in present:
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
    if _is_type(idx, "integer") and idx != raw.frame:
        v.add(raw.source, f"frame must equal the file stem {raw.frame}, got {_fmt(idx)}")
    speed = m.get(F.SPEED)
    if type(speed) in (int, float) and math.isfinite(speed) and speed > cfg.max_speed_mps:
        v.add(raw.source, f"speed must be <= {cfg.max_speed_mps} m/s (max_speed_mps), got {_fmt(speed)}")
    t = m.get(F.TIMESTAMP)
    if type(t) not in (int, float) or not math.isfinite(t):
        return prev  # reported by the schema check; the next frame compares with the last good one
    loc = _location(m)
    if prev is not None:
        p_frame, p_t, p_loc, p_rec = prev
        if t == p_t and loc is not None and p_loc is not None and _same_place(loc, p_loc, cfg.duplicate_location_tol_m):
            same = {k: x for k, x in m.items() if k != F.FRAME} == {k: x for k, x in p_rec.items() if k != F.FRAME}
            what = "identical measurement" if same else f"same timestamp {_fmt(t)} s and location"
            v.add(raw.source, f"duplicate of frame {p_frame:06d} ({what})")
        elif not t > p_t + cfg.min_timestamp_step_s:
            v.add(raw.source, f"timestamp must increase, got {_fmt(t)} s after {_fmt(p_t)} s at frame {p_frame:06d}")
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
            data = ref.read()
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
        problems, arr = check_image(data, ext, member, size)
        for p in problems:
            v.add(source, p)
        if arr is not None and size is None and cfg.check_image_size:
            # no size in episode.json: the first decoded image of a member fixes it for the rest
            sizes[member] = (arr.shape[1], arr.shape[0])
        if cfg.keep_segmentation and member == SEG_MEMBER and arr is not None and not problems:
            v.segmentation = arr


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
