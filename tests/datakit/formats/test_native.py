"""Tests of the native-layout reader on small handmade episodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from datakit.errors import InputNotFoundError
from datakit.formats.base import Reader
from datakit.formats.native import NativeReader
from datakit.ingest.validation import validate_episode
from datakit.schema import CAMERAS, SEG_MEMBER
from tests.datakit.factories import write_native_episode

READER = NativeReader()


@pytest.fixture
def raw(tmp_path: Path) -> Path:
    root = tmp_path / "raw_logs"
    write_native_episode(root, "ep_b", frames=4, size=16, seed=1)
    write_native_episode(root, "ep_a", frames=3, size=16, seed=2, image_ext="png")
    (root / "notes").mkdir()  # not an episode: no episode.json, no measurements/
    return root


def test_is_a_reader():
    reader: Reader = READER
    assert reader.name == "native"


def test_detect(raw, tmp_path):
    d = READER.detect(raw)
    assert d.matched and d.format == "native" and "2 episode folder(s)" in d.reason
    single = READER.detect(raw / "ep_a")
    assert single.matched and "is an episode folder" in single.reason
    (tmp_path / "empty").mkdir()
    miss = READER.detect(tmp_path / "empty")
    assert not miss.matched
    assert miss.reason == f"no episode.json or measurements/ in {tmp_path / 'empty'} or its subfolders"
    (tmp_path / "file.txt").write_text("x")
    assert not READER.detect(tmp_path / "file.txt").matched


def test_list_episodes_sorted(raw):
    assert READER.list_episodes(raw) == ["ep_a", "ep_b"]
    assert READER.list_episodes(raw / "ep_b") == ["ep_b"]
    assert [ep.episode for ep in READER.iter_episodes(raw)] == ["ep_a", "ep_b"]


def test_read_episode(raw):
    ep = READER.read_episode(raw, "ep_b")
    assert ep.episode == "ep_b" and ep.source == str(raw / "ep_b") and ep.problems == [] and ep.missing == []
    assert ep.meta == json.loads((raw / "ep_b/episode.json").read_text())
    assert [f.frame for f in ep.frames] == [0, 1, 2, 3]
    f = ep.frames[2]
    assert f.source == "ep_b/measurements/000002.json" and f.problems == []
    assert f.measurement == json.loads((raw / "ep_b/measurements/000002.json").read_text())
    assert list(f.images) == [*CAMERAS, SEG_MEMBER]
    ref = f.images["rgb_left"]
    assert ref.data is None and ref.path == raw / "ep_b/rgb_left/000002.jpg"  # lazy
    assert ref.ext == "jpg" and ref.source == "ep_b/rgb_left/000002.jpg"
    assert ref.read() == (raw / "ep_b/rgb_left/000002.jpg").read_bytes()
    assert READER.read_episode(raw, "ep_a").frames[0].images["rgb_front"].ext == "png"


def test_single_episode_root(raw):
    ep = READER.read_episode(raw / "ep_a", "ep_a")
    assert len(ep.frames) == 3 and ep.source == str(raw / "ep_a")


def test_missing_episode_folder(raw):
    with pytest.raises(InputNotFoundError, match=r"ep_c: episode folder not found \(episodes in .*: ep_a, ep_b\)"):
        READER.read_episode(raw, "ep_c")


def test_image_without_measurement_becomes_a_frame(raw):
    (raw / "ep_b/measurements/000002.json").unlink()
    (raw / "ep_b/rgb_front/000009.jpg").write_bytes((raw / "ep_b/rgb_front/000000.jpg").read_bytes())
    ep = READER.read_episode(raw, "ep_b")
    assert [f.frame for f in ep.frames] == [0, 1, 2, 3, 9]
    f2 = ep.frames[2]
    assert f2.measurement is None and f2.problems == [
        "ep_b/measurements/000002.json: missing measurement (the frame has rgb_front/000002.jpg, "
        "rgb_left/000002.jpg, rgb_right/000002.jpg, rgb_rear/000002.jpg, seg_front/000002.png)"]
    f9 = ep.frames[4]
    assert f9.problems == ["ep_b/measurements/000009.json: missing measurement (the frame has rgb_front/000009.jpg)"]
    bad = {f.frame: f for f in validate_episode(ep).frames if not f.ok}
    assert sorted(bad) == [2, 9]
    assert "ep_b/seg_front/000009.png: missing file" in bad[9].reason
    assert bad[9].file == "ep_b/measurements/000009.json"


def test_measurement_with_missing_camera_image_is_kept(raw):
    (raw / "ep_b/rgb_right/000001.jpg").unlink()
    ep = READER.read_episode(raw, "ep_b")
    f1 = ep.frames[1]
    assert f1.measurement is not None and "rgb_right" not in f1.images
    (bad,) = [f for f in validate_episode(ep).frames if not f.ok]
    assert bad.frame == 1
    assert bad.reason == "ep_b/rgb_right/000001.jpg: missing file (other frames of the episode have one)"


def test_unparseable_measurement(raw):
    (raw / "ep_b/measurements/000003.json").write_bytes(b"\xff\xfe not json")
    (raw / "ep_b/measurements/000001.json").write_text("[1, 2")
    ep = READER.read_episode(raw, "ep_b")
    assert ep.frames[3].measurement is None
    assert ep.frames[3].problems[0].startswith("ep_b/measurements/000003.json: not UTF-8 text (")
    assert ep.frames[1].problems[0].startswith("ep_b/measurements/000001.json: not valid JSON (")
    (raw / "ep_b/measurements/000001.json").write_text("[1, 2]")  # valid JSON, not an object
    (bad,) = [f for f in validate_episode(READER.read_episode(raw, "ep_b")).frames if not f.ok and f.frame == 1]
    assert bad.reason == "ep_b/measurements/000001.json: record must be an object, got array"


@pytest.mark.parametrize("content, expected", [
    (None, "ep_b/episode.json: missing (every episode folder needs one)"),
    ("{\"town\": ", "ep_b/episode.json: not valid JSON ("),
    ("[]", "ep_b/episode.json: must be a JSON object, got list"),
])
def test_bad_episode_json_is_an_episode_problem(raw, content, expected):
    path = raw / "ep_b/episode.json"
    path.unlink() if content is None else path.write_text(content)
    assert READER.list_episodes(raw) == ["ep_a", "ep_b"]  # still listed: measurements/ is there
    ep = READER.read_episode(raw, "ep_b")
    assert len(ep.problems) == 1 and ep.problems[0].startswith(expected) and ep.meta == {}
    assert len(ep.frames) == 4  # every frame still accounted for
    v = validate_episode(ep)
    assert not v.ok and v.frames_seen == 4 and v.problems == ep.problems


def test_episode_json_schema_problems(raw):
    path = raw / "ep_b/episode.json"
    meta = json.loads(path.read_text())
    del meta["town"]
    meta["cameras"]["rgb_front"]["fov"] = "wide"
    path.write_text(json.dumps(meta))
    v = validate_episode(READER.read_episode(raw, "ep_b"))
    assert v.problems == ["ep_b/episode.json: town is required but missing",
                          "ep_b/episode.json: cameras.rgb_front.fov must be a number, got string 'wide'"]


def test_missing_measurements_folder_and_stray_files(raw):
    (raw / "ep_b/rgb_front/notes.txt").write_text("x")
    (raw / "ep_b/rgb_front/.DS_Store").write_text("x")  # hidden: ignored
    ep = READER.read_episode(raw, "ep_b")
    assert ep.problems == ["ep_b/rgb_front/notes.txt: unexpected entry, expected files named NNNNNN.jpg|png"]
    for f in (raw / "ep_a/measurements").iterdir():
        f.unlink()
    (raw / "ep_a/measurements").rmdir()
    ep = READER.read_episode(raw, "ep_a")
    assert ep.problems == ["ep_a/measurements/: missing folder (one JSON record per frame)"]
    assert len(ep.frames) == 3 and all(f.measurement is None for f in ep.frames)


def test_unknown_sensor_folder_is_reported_not_dropped_silently(raw):
    (raw / "ep_b/seg_left").mkdir()
    (raw / "ep_b/.cache").mkdir()   # hidden: not part of the log
    ep = READER.read_episode(raw, "ep_b")
    assert ep.meta["unmapped_sensors"] == ["seg_left"] and ep.problems == []
    assert "unmapped_sensors" not in READER.read_episode(raw, "ep_a").meta


def test_two_images_for_one_frame(raw):
    (raw / "ep_b/rgb_front/000001.png").write_bytes(b"x")
    f1 = READER.read_episode(raw, "ep_b").frames[1]
    assert f1.images["rgb_front"].path.name == "000001.jpg"
    assert f1.problems == ["ep_b/rgb_front/000001.jpg: several rgb_front images for frame 1: 000001.jpg, 000001.png"]


def test_missing_member_folder_is_listed(raw):
    for f in (raw / "ep_b/rgb_rear").iterdir():
        f.unlink()
    (raw / "ep_b/rgb_rear").rmdir()
    ep = READER.read_episode(raw, "ep_b")
    assert ep.missing == ["rgb_rear"] and ep.problems == []
    assert validate_episode(ep).problems == [
        "ep_b/rgb_rear/: camera declared in episode.json has no image in any frame"]


# ---- hostile input: every failure of a frame is a problem record ---------------------

import shutil  # noqa: E402

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from datakit.formats.native import NativeReader as _Native  # noqa: E402
from tests.datakit.hostile import SMALL_LIMITS, json_values, only_problems, set_path  # noqa: E402

_FIELDS = [("frame",), ("timestamp",), ("location",), ("rotation", "yaw"), ("speed",), ("control", "brake"),
           ("control",), ("command",), ("route",), ("imu", "compass"), ("gnss",), ("traffic_light", "state"),
           ("lead_vehicle", "distance"), ("events", "collision"), ("target_point",), ("extra",), ("schema_version",)]
_META = [("dt",), ("fps",), ("cameras",), ("cameras", "rgb_front", "width"), ("cameras", "rgb_front", "fov"),
         ("episode_id",), ("town",), ("geo_reference",), ("frames",), ("schema_version",), ("x",)]


@pytest.fixture(scope="module")
def template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("native_fuzz") / "raw"
    write_native_episode(root, "ep_0", frames=3, size=16, seed=3)
    return root


def _copy(template: Path, tmp: Path) -> Path:
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(template, tmp)
    return tmp


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from(_FIELDS), value=json_values)
def test_any_value_at_any_measurement_field_is_a_problem_record(template: Path, tmp_path: Path, field: tuple,
                                                                value: object) -> None:
    root = _copy(template, tmp_path / "raw")
    path = root / "ep_0/measurements/000001.json"
    path.write_text(json.dumps(set_path(json.loads(path.read_text()), field, value)))
    (res,) = only_problems(_Native(SMALL_LIMITS), root)
    assert res.frames_seen == 3


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from(_META), value=json_values)
def test_any_value_at_any_episode_json_field_is_a_problem_record(template: Path, tmp_path: Path, field: tuple,
                                                                 value: object) -> None:
    import math

    root = _copy(template, tmp_path / "raw")
    path = root / "ep_0/episode.json"
    path.write_text(json.dumps(set_path(json.loads(path.read_text()), field, value)))
    (res,) = only_problems(_Native(SMALL_LIMITS), root)
    json.dumps(res.meta, allow_nan=False)       # what reaches the journal and index.json is always valid JSON
    assert all(not isinstance(v, float) or math.isfinite(v) for v in res.meta.values())


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["ep_0/measurements/000001.json", "ep_0/episode.json", "ep_0/rgb_front/000001.jpg",
                              "ep_0/seg_front/000002.png"]), data=st.binary(max_size=200))
def test_any_bytes_in_any_file_are_a_problem_record(template: Path, tmp_path: Path, which: str, data: bytes) -> None:
    root = _copy(template, tmp_path / "raw")
    (root / which).write_bytes(data)
    (res,) = only_problems(_Native(SMALL_LIMITS), root)
    assert res.frames_seen == 3


def test_non_ascii_digits_and_huge_frame_numbers_are_not_frames(tmp_path: Path) -> None:
    root = tmp_path / "raw"
    write_native_episode(root, "ep_0", frames=2, size=16)
    m = root / "ep_0/measurements"
    (m / "٠٠٠٠٠١.json").write_text((m / "000001.json").read_text())       # Arabic-Indic digits
    (m / "99999999999.json").write_text((m / "000001.json").read_text())
    ep = _Native().read_episode(root, "ep_0")
    assert [f.frame for f in ep.frames] == [0, 1]                           # no frame 1 collides with "٠٠٠٠٠١"
    assert ep.problems == [
        "ep_0/measurements/99999999999.json: frame number 99999999999 is beyond the largest frame index 99999999",
        "ep_0/measurements/٠٠٠٠٠١.json: unexpected entry, expected files named NNNNNN.json"]
