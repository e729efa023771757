"""Tests of datakit.ingest.validation: schema checker (property tests), images, sequence checks, episodes."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import cv2
import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from datakit.errors import ConfigError
from datakit.formats.base import ImageRef, RawEpisode, RawFrame
from datakit.formats.native import NativeReader
from datakit.ingest.schemacheck import _checker
from datakit.ingest.validation import (
    ValidationConfig,
    check_episode_meta,
    check_measurement,
    iter_validate,
    validate_episode,
)
from datakit.media import check_image
from datakit.schema import CAMERAS, LIGHT_STATES, ROAD_OPTION, SEG_MEMBER, F, load_json_schema
from tests.datakit.factories import (
    CORRUPTIONS,
    corrupt_frame,
    make_episode_meta,
    make_measurement,
    write_native_episode,
)

SCHEMA = load_json_schema("measurement")
SOURCE = "ep_0001/measurements/000005.json"
PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---- hypothesis: records generated from the schema itself --------------------------------------

def _resolve(node: dict[str, Any]) -> dict[str, Any]:
    if "$ref" in node:
        return {**SCHEMA["$defs"][node["$ref"].rsplit("/", 1)[1]], **{k: v for k, v in node.items() if k != "$ref"}}
    return node


def from_schema(node: dict[str, Any]) -> st.SearchStrategy[Any]:
    """A strategy of JSON values valid under one node of the measurement schema."""
    node = _resolve(node)
    if "enum" in node:
        return st.sampled_from(node["enum"])
    if "const" in node:
        return st.just(node["const"])
    t = node.get("type")
    if isinstance(t, list):
        return st.one_of([from_schema({**node, "type": x}) for x in t])
    if t == "number":
        lo, hi = node.get("minimum", -1e6), node.get("maximum", 1e6)
        return st.floats(lo, hi, allow_nan=False, allow_infinity=False) | st.integers(math.ceil(lo), math.floor(hi))
    if t == "integer":
        return st.integers(node.get("minimum", -1000), node.get("maximum", 100_000))
    if t == "string":
        return st.text(max_size=6)
    if t == "boolean":
        return st.booleans()
    if t == "null":
        return st.none()
    if t == "array":
        if "prefixItems" in node:
            return st.tuples(*[from_schema(p) for p in node["prefixItems"]]).map(list)
        return st.lists(from_schema(node["items"]), min_size=node.get("minItems", 0), max_size=4)
    if t == "object":
        props = node.get("properties", {})
        required = set(node.get("required", ()))
        return st.fixed_dictionaries({k: from_schema(v) for k, v in props.items() if k in required},
                                     optional={k: from_schema(v) for k, v in props.items() if k not in required})
    raise AssertionError(f"no strategy for {node}")


records = from_schema(SCHEMA).map(lambda r: {**r, F.FRAME: 5})  # frame must equal the stem 000005


def _leaves(value: Any, node: dict[str, Any], path: str = "") -> list[tuple[str, Any, dict[str, Any], list]]:
    """(field path, value, schema node, [container, key]) of every value in a valid record."""
    node = _resolve(node)
    out = []
    if path:
        out.append((path, value, node))
    if isinstance(value, dict):
        for k, v in value.items():
            out += _leaves(v, node.get("properties", {}).get(k, {}), f"{path}.{k}" if path else k)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            sub = node["prefixItems"][i] if i < len(node.get("prefixItems", ())) else node.get("items", {})
            out += _leaves(v, sub, f"{path}[{i}]")
    return out


def _set_path(record: dict[str, Any], path: str, value: Any, delete: bool = False) -> None:
    parts = path.replace("[", ".[").split(".")
    target: Any = record
    for p in parts[:-1]:
        target = target[int(p[1:-1])] if p.startswith("[") else target[p]
    last = parts[-1]
    key: Any = int(last[1:-1]) if last.startswith("[") else last
    if delete:
        del target[key]
    else:
        target[key] = value


def _mutations(record: dict[str, Any]) -> list[tuple[str, str, Any, str]]:
    """Every single mutation of a valid record: (kind, field path, new value or DELETE, expected message)."""
    out = []
    for path, value, node in _leaves(record, SCHEMA):
        t = node.get("type")
        types = t if isinstance(t, list) else [t]
        numeric = "number" in types or "integer" in types
        if numeric and isinstance(value, (int, float)) and not isinstance(value, bool):
            expect = "must be finite" if "number" in types else "must be an integer"
            out.append(("nan", path, float("nan"), f"{path} {expect}, got NaN"))
            out.append(("inf", path, float("-inf"), f"{path} {expect}, got -inf"))
            if "maximum" in node:
                out.append(("range", path, node["maximum"] + 0.5, f"{path} must be "))
            elif "minimum" in node:
                out.append(("range", path, node["minimum"] - 1, f"{path} must be >= {node['minimum']}"))
        if t is not None:
            wrong = 12345 if "string" in types else "oops"
            out.append(("type", path, wrong, f"{path} must be "))
        if isinstance(value, dict):
            for req in node.get("required", ()):
                out.append(("missing", f"{path}.{req}", "DELETE", f"{path}.{req} is required but missing"))
    for req in SCHEMA["required"]:
        out.append(("missing", req, "DELETE", f"{req} is required but missing"))
    out.append(("command", F.COMMAND, 7, "command must be one of -1, 1, 2, 3, 4, 5, 6, got 7"))
    return out


def _mutate(record: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    record = copy.deepcopy(record)
    _set_path(record, path, None, delete=True) if value == "DELETE" else _set_path(record, path, value)
    return record


def _one_frame(record: Any, frame: int = 5) -> RawEpisode:
    ep = RawEpisode(episode="ep_0001", meta=make_episode_meta("ep_0001"), source="mem")
    ep.frames.append(RawFrame(episode="ep_0001", frame=frame, source=f"ep_0001/measurements/{frame:06d}.json",
                              measurement=record))
    return ep


def _frame_problems(record: Any) -> list[str]:
    # the plausibility bound on speed is a config option on top of the schema: lifted here
    (v,) = iter_validate(_one_frame(record), ValidationConfig(required_members=(), max_speed_mps=1e9))
    return v.problems


@PROPS
@given(records)
def test_valid_records_from_the_schema_pass(record):
    assert check_measurement(record) == []
    assert _frame_problems(record) == []
    jsonschema.validate(record, SCHEMA)  # the generator itself is faithful to the schema


@PROPS
@given(records, st.data())
def test_any_single_mutation_is_reported_naming_field_and_file(record, data):
    kind, path, value, expected = data.draw(st.sampled_from(_mutations(record)))
    problems = _frame_problems(_mutate(record, path, value))
    assert any(p.startswith(f"{SOURCE}: ") and expected in p for p in problems), (kind, path, problems)


@PROPS
@given(records, st.data())
def test_multiple_problems_are_all_reported(record, data):
    candidates = [m for m in _mutations(record) if m[0] != "missing" or "." not in m[1]]
    picked: list[tuple[str, str, Any, str]] = []
    for m in data.draw(st.permutations(candidates))[:8]:
        # independent fields only: no picked path is a prefix of another
        if all(not (m[1].startswith(p[1]) or p[1].startswith(m[1])) for p in picked):
            picked.append(m)
        if len(picked) == 3:
            break
    mutated = record
    for _, path, value, _ in picked:
        mutated = _mutate(mutated, path, value)
    problems = _frame_problems(mutated)
    for kind, path, _, expected in picked:
        assert any(expected in p for p in problems), (kind, path, problems)


@PROPS
@given(records, st.data())
def test_fast_path_agrees_with_explaining_checker_and_jsonschema(record, data):
    valid, explain = _checker("measurement")
    if data.draw(st.booleans()):
        _, path, value, _ = data.draw(st.sampled_from(_mutations(record)))
        record = _mutate(record, path, value)
    out: list = []
    explain(record, "", out)
    assert valid(record) == (not out)
    if not json.dumps(record).count("NaN") and "Infinity" not in json.dumps(record):
        # jsonschema accepts NaN as a number; without non-finite values the verdicts must agree
        assert jsonschema.Draft202012Validator(SCHEMA).is_valid(record) == (not out)


# ---- the measurement checker, by example ---------------------------------------------------------

def test_nan_inside_nested_lists_is_found():
    record = make_measurement(5, np.random.default_rng(0))
    record[F.ROUTE][3][1] = float("inf")
    record[F.IMU]["gyroscope"][2] = float("nan")
    assert check_measurement(record) == ["imu.gyroscope[2] must be finite, got NaN",
                                         "route[3][1] must be finite, got inf"]


def test_command_and_light_values():
    record = make_measurement(5, np.random.default_rng(0))
    for command in ROAD_OPTION.values():
        assert check_measurement({**record, F.COMMAND: command}) == []
    assert check_measurement({**record, F.COMMAND: 0}) == ["command must be one of -1, 1, 2, 3, 4, 5, 6, got 0"]
    assert check_measurement({**record, F.COMMAND: True}) == ["command must be an integer, got boolean True"]
    for state in LIGHT_STATES:
        assert check_measurement({**record, F.TRAFFIC_LIGHT: {"state": state, "affects_ego": False}}) == []
    assert check_measurement({**record, F.TRAFFIC_LIGHT: {"state": "blue", "affects_ego": 1}}) == [
        "traffic_light.state must be one of 'red', 'yellow', 'green', 'none', got 'blue'",
        "traffic_light.affects_ego must be a boolean, got integer 1"]


def test_extra_fields_are_allowed_but_must_be_finite():
    record = make_measurement(5, np.random.default_rng(0))
    assert check_measurement({**record, "weather_params": {"fog": [0.5, 1.0]}}) == []
    assert check_measurement({**record, "weather_params": {"fog": [0.5, float("nan")]}}) == [
        "weather_params.fog[1] must be finite, got NaN"]


def test_non_object_record_and_frame_stem_and_speed_bound():
    assert check_measurement([1, 2]) == ["record must be an object, got array"]
    record = make_measurement(4, np.random.default_rng(0))
    assert _frame_problems(record) == [f"{SOURCE}: frame must equal the file stem 5, got 4"]
    record[F.FRAME] = 5
    record[F.SPEED] = 120.0
    (v,) = iter_validate(_one_frame(record), ValidationConfig())
    assert v.problems == [f"{SOURCE}: speed must be within ±100.0 m/s (max_speed_mps; negative: reversing), got 120.0"]


def test_episode_meta_checks():
    meta = make_episode_meta("ep_0001")
    assert check_episode_meta(meta) == []
    del meta["dt"]
    meta["cameras"]["rgb_front"]["width"] = 0
    meta["episode_id"] = "ep.1"
    assert check_episode_meta(meta) == [
        "needs dt or fps, found none of them",
        "episode_id must match ^[A-Za-z0-9_-]{1,72}$, got 'ep.1'",
        "cameras.rgb_front.width must be in [1, 65535], got 0"]
    assert check_episode_meta({**make_episode_meta("e"), "fps": 10.0}) == []


# ---- images ----------------------------------------------------------------------------------------

def _encode(img: np.ndarray, ext: str) -> bytes:
    ok, buf = cv2.imencode("." + ext, img)
    assert ok
    return buf.tobytes()


RGB = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
SEG = np.random.default_rng(1).integers(0, 23, (24, 32), dtype=np.uint8)


@pytest.mark.parametrize("keep", [0.5, 0.9, -2])
def test_truncated_jpeg_is_reported_before_decoding(keep):
    # OpenCV 4.x decodes a truncated JPEG partially without error, so the marker is checked first
    data = _encode(RGB, "jpg")
    cut = data[: int(len(data) * keep) if keep > 0 else keep]
    problems, size, arr = check_image(cut, "jpg", "rgb_front", (32, 24))
    assert problems == [f"truncated JPEG: no end-of-image marker FFD9 ({len(cut)} bytes)"] and size is arr is None


@pytest.mark.parametrize("data, ext, member, expected", [
    (b"", "jpg", "rgb_front", "file is empty (0 bytes)"),
    (_encode(SEG, "png")[:-20], "png", SEG_MEMBER, "truncated PNG: no IEND chunk at the end"),
    (b"\xff\xd8\xff" + bytes(range(256)) * 4 + b"\xff\xd9", "jpg", "rgb_front", "has no readable image header"),
    (b"GIF89a" + bytes(100), "jpg", "rgb_front", "is not a JPEG file (starts with 474946383961"),
    (_encode(RGB, "png"), "jpg", "rgb_front", "is not a JPEG file (starts with 89504e470d0a1a0a)"),
    (_encode(RGB[:, :16], "jpg"), "jpg", "rgb_front", "size must be 32x24 (episode.json cameras), got 16x24"),
    (_encode(np.dstack([SEG] * 3), "png"), "png", SEG_MEMBER, "segmentation must be single-channel, got 3 channels"),
    (_encode(np.where(SEG == 3, 30, SEG).astype(np.uint8), "png"), "png", SEG_MEMBER,
     "segmentation ids must be in 0..22 (CARLA tags), got 30"),
    (_encode(SEG, "jpg"), "jpg", SEG_MEMBER, "segmentation must be a PNG (lossless), got a JPEG"),
    (_encode(SEG, "png"), "png", "rgb_front", "must have 3 channels (BGR), got 1"),
    (_encode(np.dstack([RGB, RGB[..., :1]]), "png"), "png", "rgb_left", "must have 3 channels (BGR), got 4"),
    (_encode(RGB.astype(np.uint16) * 200, "png"), "png", "rgb_front", "must be 8-bit (uint8), got uint16"),
    (_encode(RGB, "jpg"), "bmp", "rgb_front", "unsupported image type .bmp"),
])
def test_image_corruptions(data, ext, member, expected):
    problems = check_image(data, ext, member, (32, 24)).problems
    assert any(expected in p for p in problems), problems


def test_good_images_pass_and_return_the_array():
    problems, size, arr = check_image(_encode(SEG, "png"), "png", SEG_MEMBER, (32, 24))
    assert problems == [] and size == (32, 24) and np.array_equal(arr, SEG)
    # a JPEG camera image is judged from its header and an entropy decode: no pixels come back (zero padding ok)
    problems, size, arr = check_image(_encode(RGB, "jpg") + b"\x00\x00", "jpg", "rgb_front", (32, 24))
    assert problems == [] and size == (32, 24) and arr is None


# ---- episodes on disk: every corruption kind ---------------------------------------------------------

@pytest.fixture
def episode_dir(tmp_path: Path) -> Path:
    return write_native_episode(tmp_path, "ep_0001", frames=6, size=16)


def _validate(folder: Path, cfg: ValidationConfig | None = None):
    return validate_episode(NativeReader().read_episode(folder.parent, folder.name), cfg)


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_each_corruption_quarantines_only_its_frame(episode_dir, kind):
    expected = corrupt_frame(episode_dir, 3, kind)
    v = _validate(episode_dir)
    assert v.ok, v.problems
    bad = [f for f in v.frames if not f.ok]
    assert [f.frame for f in bad] == [3], [f.reason for f in bad]
    assert expected in bad[0].reason
    assert bad[0].file.startswith("ep_0001/") and bad[0].reason.startswith(bad[0].file + ": ")
    assert v.frames_ok == 5 and v.frames_seen == 6


def test_every_problem_of_a_frame_is_reported_with_its_file(episode_dir):
    corrupt_frame(episode_dir, 2, "nan_speed")
    corrupt_frame(episode_dir, 2, "truncated_jpg")
    corrupt_frame(episode_dir, 2, "seg_id_30")
    corrupt_frame(episode_dir, 2, "missing_image")
    (v,) = [f for f in _validate(episode_dir).frames if not f.ok]
    assert v.files == ["ep_0001/measurements/000002.json", "ep_0001/rgb_front/000002.jpg",
                       "ep_0001/rgb_rear/000002.jpg", "ep_0001/seg_front/000002.png"]
    assert v.file == "ep_0001/measurements/000002.json"
    assert v.reason == "; ".join(v.problems) and len(v.problems) == 4
    assert "ep_0001/rgb_rear/000002.jpg: missing file" in v.reason


def test_timestamps_compare_with_the_previous_finite_one(episode_dir):
    def mutate(i, r):
        r[F.TIMESTAMP] = {0: 0.0, 1: 0.1, 2: float("nan"), 3: 0.05, 4: 0.3, 5: 0.3}[i]
    folder = write_native_episode(episode_dir.parent, "ep_0002", frames=6, size=16, mutate=mutate)
    reasons = {f.frame: f.reason for f in _validate(folder).frames if not f.ok}
    assert reasons == {
        2: "ep_0002/measurements/000002.json: timestamp must be finite, got NaN",
        3: "ep_0002/measurements/000003.json: timestamp must increase, got 0.05 s after 0.1 s at frame 000001",
        5: "ep_0002/measurements/000005.json: timestamp must increase, got 0.3 s after 0.3 s at frame 000004",
    }


def test_duplicates_same_timestamp_and_location(episode_dir):
    def mutate(i, r):
        if i == 4:  # same tick as frame 3, but other fields differ
            r[F.TIMESTAMP] = 0.3
            r[F.LOCATION] = list(make_measurement(3, np.random.default_rng(0))[F.LOCATION])
    folder = write_native_episode(episode_dir.parent, "ep_0002", frames=6, size=16, mutate=mutate, seed=0)
    loc3 = json.loads((folder / "measurements/000003.json").read_text())[F.LOCATION]
    r4 = json.loads((folder / "measurements/000004.json").read_text())
    r4[F.LOCATION] = loc3
    (folder / "measurements/000004.json").write_text(json.dumps(r4))
    corrupt_frame(folder, 2, "duplicate")
    reasons = {f.frame: f.reason for f in _validate(folder).frames if not f.ok}
    assert reasons == {
        2: "ep_0002/measurements/000002.json: duplicate of frame 000001 (identical measurement)",
        4: "ep_0002/measurements/000004.json: duplicate of frame 000003 (same timestamp 0.3 s and location)",
    }


def test_missing_members_and_required_members(episode_dir):
    for f in (episode_dir / SEG_MEMBER).iterdir():
        f.unlink()
    (episode_dir / SEG_MEMBER).rmdir()
    assert _validate(episode_dir).ok  # seg_front is optional by default
    v = _validate(episode_dir, ValidationConfig(required_members=("rgb_front", SEG_MEMBER)))
    assert v.problems == ["ep_0001/seg_front/: required member seg_front has no image in any frame"]
    assert v.frames == [] and v.frames_seen == 6
    for f in (episode_dir / "rgb_rear").iterdir():
        f.unlink()
    assert _validate(episode_dir).problems == [
        "ep_0001/rgb_rear/: camera declared in episode.json has no image in any frame"]


def test_episode_level_problems(tmp_path):
    folder = write_native_episode(tmp_path, "ep_0001", frames=3, size=16)
    meta = json.loads((folder / "episode.json").read_text())
    (folder / "episode.json").write_text(json.dumps({**meta, "episode_id": "other"}))
    assert _validate(folder).problems == [
        "ep_0001/episode.json: episode_id must equal the folder name 'ep_0001', got 'other'"]
    (folder / "episode.json").unlink()
    v = _validate(folder)
    assert v.problems == ["ep_0001/episode.json: missing (every episode folder needs one)"]
    assert not v.ok and v.reason == v.problems[0]
    empty = RawEpisode(episode="e", meta=make_episode_meta("e"), source="/x/e")
    assert validate_episode(empty).problems == ["/x/e: episode has no frames"]


def test_image_size_learned_when_episode_json_has_no_entry(tmp_path):
    folder = write_native_episode(tmp_path, "ep_0001", frames=4, size=16, cameras=("rgb_front", "rgb_left"))
    corrupt_frame(folder, 2, "wrong_size")
    corrupt_frame(folder, 3, "seg_id_30")
    reasons = [f.reason for f in _validate(folder).frames if not f.ok]
    assert reasons == ["ep_0001/rgb_front/000002.jpg: size must be 16x16 (episode.json cameras), got 32x16",
                       "ep_0001/seg_front/000003.png: segmentation ids must be in 0..22 (CARLA tags), got 30"]
    ep = NativeReader().read_episode(tmp_path, "ep_0001")
    ep.meta["cameras"] = {"rgb_left": ep.meta["cameras"]["rgb_left"]}  # no entry for rgb_front now
    # the first decoded image of each member fixes its size (16x16 here)
    assert [f.reason for f in validate_episode(ep).frames if not f.ok] == reasons


def test_keep_bytes_and_segmentation(episode_dir):
    ep = NativeReader().read_episode(episode_dir.parent, "ep_0001")
    v = validate_episode(ep, ValidationConfig(keep_bytes=True, keep_segmentation=True))
    first = v.frames[0]
    assert set(first.data) == {*CAMERAS, SEG_MEMBER}
    assert first.data["rgb_left"] == (episode_dir / "rgb_left/000000.jpg").read_bytes()
    seg = cv2.imread(str(episode_dir / "seg_front/000000.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(first.segmentation, seg)
    lean = validate_episode(ep)
    assert lean.frames[0].data == {} and lean.frames[0].segmentation is None


def test_unreadable_image_ref_is_a_problem():
    ep = _one_frame(make_measurement(5, np.random.default_rng(0)))
    ep.frames[0].images["rgb_front"] = ImageRef(ext="jpg", path=Path("/nonexistent/x.jpg"),
                                                source="ep_0001/rgb_front/000005.jpg")
    (v,) = iter_validate(ep, ValidationConfig())
    assert v.problems == ["ep_0001/rgb_front/000005.jpg: cannot be read (No such file or directory)"]


@pytest.mark.parametrize("kwargs, message", [
    ({"required_members": ("rgb_top",)}, "ValidationConfig.required_members: unknown member 'rgb_top'"),
    ({"max_speed_mps": -1.0}, "ValidationConfig.max_speed_mps must be a finite number >= 0, got -1.0"),
    ({"duplicate_location_tol_m": float("nan")},
     "ValidationConfig.duplicate_location_tol_m must be a finite number >= 0, got nan"),
])
def test_config_errors_name_the_option(kwargs, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        ValidationConfig(**kwargs)


def test_each_image_is_decoded_exactly_once(episode_dir, monkeypatch):
    # a JPEG camera image is entropy-decoded once at 1/8 scale (simplejpeg), a PNG decoded
    # once in full (OpenCV); a good JPEG never reaches OpenCV
    import datakit.media as media
    calls = []
    real_cv, real_sj = media.cv2.imdecode, media.simplejpeg.decode_jpeg

    def counting_cv(buf, flags):
        calls.append(("cv", flags))
        return real_cv(buf, flags)

    def counting_sj(data, **kw):
        calls.append(("sj", kw["min_factor"]))
        return real_sj(data, **kw)
    monkeypatch.setattr(media.cv2, "imdecode", counting_cv)
    monkeypatch.setattr(media.simplejpeg, "decode_jpeg", counting_sj)
    v = _validate(episode_dir)
    assert v.frames_ok == 6
    assert sorted(set(calls)) == [("cv", cv2.IMREAD_UNCHANGED), ("sj", 8)]
    assert calls.count(("sj", 8)) == 6 * len(CAMERAS) and calls.count(("cv", cv2.IMREAD_UNCHANGED)) == 6


def test_streaming_gives_the_same_verdicts(episode_dir):
    corrupt_frame(episode_dir, 1, "seg_3ch")
    corrupt_frame(episode_dir, 4, "timestamp_back")
    ep = NativeReader().read_episode(episode_dir.parent, "ep_0001")
    streamed = [(f.frame, f.problems) for f in iter_validate(ep, ValidationConfig())]
    assert streamed == [(f.frame, f.problems) for f in validate_episode(ep).frames]
    assert [i for i, p in streamed if p] == [1, 4]
